"""Ground-truth MLS-MPM environment: invariants of the batched simulator."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from diffdesign_ros.physics import GroundTruthSimulator, available_tasks, load_task
from diffdesign_ros.physics.designs import cup_design
from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.mpm_warp import MPMSolver


@pytest.fixture(scope='module')
def sim():
    return GroundTruthSimulator()


def _segment_distance(p, a, b):
    """Distance of points ``p [..., 2]`` to segments ``a, b [..., 2]`` (broadcast)."""
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _cross(o, a, b):
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - \
        (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def _crossings(p0, p1, a, b):
    """Whether paths ``p0 -> p1`` properly intersect segments ``a -> b`` (broadcast)."""
    d1, d2 = _cross(a, b, p0), _cross(a, b, p1)
    d3, d4 = _cross(p0, p1, a), _cross(p0, p1, b)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


@pytest.mark.parametrize('name', available_tasks())
def test_every_task_runs_keeps_all_particles_and_stays_in_the_domain(sim, name):
    task = load_task(name)
    designs = np.concatenate([task.flat_design(1), task.random_design(1, seed=7)])
    roll = sim.rollout(task, designs, return_frames=True)
    n = len(task.initial_positions())
    assert roll.frames.shape == (task.sim.frames + 1, 2, n, 2)
    assert roll.final_positions.shape == (2, n, 2)
    assert np.isfinite(roll.frames).all()
    assert roll.frames.min() > 0 and roll.frames.max() < 1
    e = energy(task, roll.final_positions)
    assert e.shape == (2,) and np.all((-1 <= e) & (e <= 0))
    # the fluid did move: it fell from its box
    assert (roll.final_positions[..., 1].mean(1) < roll.frames[0, :, :, 1].mean(1) - 0.05).all()


def test_mass_is_conserved_on_the_grid():
    task = load_task('contain')
    pos = task.initial_positions()
    solver = MPMSolver(task.sim, 2, len(pos), task.particle_volume())
    state = solver.init_state(pos)
    col = solver.colliders(np.zeros((2, 0, 2, 2)))
    for _ in range(3):
        solver.advance(state, col, 40)
        total = solver.grid_m.numpy().sum(axis=(1, 2))
        np.testing.assert_allclose(total, len(pos) * solver.p_mass, rtol=1e-5)


def test_fluid_never_passes_through_a_tool_at_substep_resolution(sim):
    """Record every substep; no particle path may cross a tool segment or end inside one."""
    task = load_task('contain_shift')
    task = replace(task, sim=replace(task.sim, substeps_per_frame=1, frame_dt=task.sim.dt,
                                     frames=1200))
    designs = np.concatenate([task.random_design(4, seed=11),
                              cup_design(task, 2, 5, shift=(-0.05, 0.1))[None]])
    roll = sim.rollout(task, designs, return_frames=True)
    k = roll.n_tool_segments
    a = roll.segments[:, None, :k, 0].astype(np.float64)  # [B, 1, K, 2]
    b = roll.segments[:, None, :k, 1].astype(np.float64)
    r = task.sim.tool_radius
    frames = roll.frames.astype(np.float64)
    touched = 0
    for f in range(0, len(frames) - 1, 100):
        p0 = frames[f:f + 100][:, :, :, None, :]  # [F, B, N, 1, 2]
        p1 = frames[f + 1:f + 101][:, :, :, None, :]
        m = min(len(p0), len(p1))
        assert not _crossings(p0[:m], p1[:m], a, b).any()
        dist = _segment_distance(p1[:m], a, b)
        assert dist.min() >= r * (1 - 1e-3)
        touched += int((dist < 2 * r).sum())
    assert touched > 0  # the fluid did meet the tools


def test_cups_hold_water(sim):
    """Fluid poured into 10 random cups ends inside every one of them (no leak)."""
    task = load_task('contain_shift')
    rng = np.random.default_rng(0)
    designs = np.stack([
        cup_design(task, int(rng.integers(1, 4)), int(rng.integers(4, 8)),
                   shift=(rng.uniform(-0.08, -0.04), rng.uniform(0.05, 0.1)))
        for _ in range(10)])
    roll = sim.rollout(task, designs)
    for seg, pos in zip(roll.segments, roll.final_positions, strict=True):
        vertical = np.isclose(seg[:, 0, 0], seg[:, 1, 0])
        flat = np.isclose(seg[:, 0, 1], seg[:, 1, 1])
        left, right = seg[vertical, 0, 0].min(), seg[vertical, 0, 0].max()
        bottom = seg[flat, 0, 1].min()
        inside = (pos[:, 0] > left) & (pos[:, 0] < right) & (pos[:, 1] > bottom)
        assert inside.all(), f'{(~inside).sum()} particles left the cup'


def test_same_seed_same_result(sim):
    task = load_task('obstacle')
    r1 = sim.rollout(task, task.random_design(2, seed=5)).final_positions
    r2 = GroundTruthSimulator().rollout(task, task.random_design(2, seed=5)).final_positions
    np.testing.assert_array_equal(r1, r2)


def test_batch_equals_loop(sim):
    task = load_task('contain_shift')
    designs = task.random_design(3, seed=2)
    batched = sim.rollout(task, designs).final_positions
    for i in range(3):
        single = sim.rollout(task, designs[i:i + 1]).final_positions[0]
        np.testing.assert_allclose(batched[i], single, atol=1e-6)


def test_a_cup_under_the_goal_beats_the_flat_tool(sim):
    task = load_task('contain')
    cup = cup_design(task, n_down=1, n_bottom=3, n_lead=5, lead_heading=-0.5)
    e = sim.energy(task, np.stack([task.flat_design(1)[0], cup]))
    assert e[1] < e[0] - 0.1


def test_bad_input_is_rejected_before_simulating(sim):
    task = load_task('contain')
    with pytest.raises(ValueError, match='design length 18'):
        sim.rollout(task, np.zeros((1, 18)))
    with pytest.raises(ValueError, match='NaN or inf'):
        sim.rollout(task, np.full((2, 16), np.nan))
    with pytest.raises(ValueError, match='outside its bounds'):
        sim.rollout(task, np.full((1, 16), 1.0))


#: Energy of the flat tool on Contain's default goal c = (0.5, 0.2), from the Taichi engine
#: (150 frames, float32) when the physics was last changed on purpose. It pins the physics: a
#: change of grid, substeps, material, tool collision or energy that moves this number is a
#: change of the environment, and whoever makes it on purpose records the new value here.
FLAT_CONTAIN_ENERGY = -0.12486207077977196


def test_the_simulation_settings_are_the_task_tables():
    import yaml

    root = Path(__file__).resolve().parents[1]
    table = yaml.safe_load((root / 'config' / 'tasks.yaml').read_text())['simulation']
    assert table == {'frames': 150, 'substeps_per_frame': 25, 'frame_dt': 0.01, 'n_grid': 64,
                     'particles_per_box_side': 16, 'bulk_modulus': 400.0, 'gravity': 9.8,
                     'wall_cells': 3, 'tool_radius': 0.008, 'goal_points': 64}
    for name in available_tasks():
        task = load_task(name)
        for key, value in table.items():
            assert getattr(task.sim, key) == value, (name, key)
        assert task.sim.tool_friction == 0.5  # not in the table: the code's value, pinned
        assert task.seed == 0  # the goal points' seed
    pts = load_task('contain').goal_points()
    np.testing.assert_array_equal(pts, load_task('contain').goal_points())
    assert pts.shape == (64, 2)


def test_the_flat_tool_energy_is_the_recorded_value_on_both_engines():
    task = load_task('contain')
    x = np.concatenate([task.flat_design(1), task.random_design(1, seed=3)])
    taichi = GroundTruthSimulator('taichi').energy(task, x)
    assert abs(taichi[0] - FLAT_CONTAIN_ENERGY) < 1e-6, taichi
    warp = GroundTruthSimulator('warp').energy(task, x)  # end to end through the other engine
    np.testing.assert_allclose(warp, taichi, atol=1e-6)
