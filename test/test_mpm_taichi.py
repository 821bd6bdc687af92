"""The Taichi MLS-MPM solver (``physics/mpm_taichi.py``) agrees with the Warp solver.

Both run the same algorithm in float32 in the same order; on x86-64 they agree bit for bit, but
the tolerances only assume agreement to rounding (see ``test_mpm_reference.py`` for how a
one-ulp difference grows): positions to 1e-5 after 50 substeps and 1e-4 after 300, starting
once the fluid lies on the tool (LEAD Warp substeps from the task's initial state), so that the
collider band, friction and walls are all in play. The Taichi kernels take ndarrays, so solvers
of several batch sizes and particle counts share one compilation in this process.
"""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm_warp import MPMSolver
from diffdesign_ros.physics.tasks import load_task

pytest.importorskip('taichi')
from diffdesign_ros.physics.mpm_taichi import TaichiMPMSolver  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
B = 2
LEAD = 500  # substeps (0.2 s): the fluid has fallen onto the tool
SHORT, LONG = 50, 300
ATOL_SHORT, ATOL_LONG = 1e-5, 1e-4


def _pair(task, batch, n=None):
    n = task.initial_positions().shape[0] if n is None else n
    args = (task.sim, batch, n, task.particle_volume())
    return MPMSolver(*args), TaichiMPMSolver(*args)


def _assert_agree(w_state, t_state, atol, what):
    got = {'x': t_state.positions(), 'v': t_state.velocities(), 'J': t_state.volume_ratios()}
    for field, value in got.items():
        want = getattr(w_state, field).numpy()
        tol = atol if field == 'x' else atol * 100  # v ~ x / dt in size; J ~ 1
        np.testing.assert_allclose(value, want, rtol=0, atol=tol, err_msg=f'{what}: {field}')


def _compare(warp, w_col, w_state, tai, t_col, t_state, what):
    for done, horizon, atol in ((0, SHORT, ATOL_SHORT), (SHORT, LONG, ATOL_LONG)):
        warp.advance(w_state, w_col, horizon - done)
        tai.advance(t_state, t_col, horizon - done)
        _assert_agree(w_state, t_state, atol, f'{what} after {horizon} substeps')
    assert np.isfinite(t_state.positions()).all()


@pytest.mark.parametrize('name', ['contain', 'obstacle'])
def test_taichi_agrees_with_warp_with_fluid_on_the_tool(name):
    task = load_task(name)
    seg = collider_segments(task, task.random_design(B, seed=0))
    warp, tai = _pair(task, B)
    w_col, t_col = warp.colliders(seg), tai.colliders(seg)
    np.testing.assert_allclose(t_col.node_distance(), w_col.node_d.numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(t_col.node_normal(), w_col.node_n.numpy(), rtol=0, atol=1e-6)
    w_state = warp.init_state(task.initial_positions())
    warp.advance(w_state, w_col, LEAD)
    start = w_state.positions()
    t_state = tai.state_from_arrays(*(getattr(w_state, f).numpy() for f in 'xvCJ'))
    _compare(warp, w_col, w_state, tai, t_col, t_state, name)
    assert np.abs(t_state.positions() - start).max() > 0.1  # the fluid really moved


def test_taichi_agrees_with_warp_from_rest_and_without_colliders():
    task = load_task('contain')
    warp, tai = _pair(task, B)
    for seg in (collider_segments(task, task.random_design(B, seed=1)), np.zeros((B, 0, 2, 2))):
        w_col, t_col = warp.colliders(seg), tai.colliders(seg)
        assert t_col.n_segments == w_col.n_segments
        w_state = warp.init_state(task.initial_positions())
        t_state = tai.init_state(task.initial_positions())
        _compare(warp, w_col, w_state, tai, t_col, t_state, f'contain/K={seg.shape[1]}')


def test_taichi_agrees_with_warp_in_a_stress_scene():
    # The stress scene of test_mpm_reference.py: segment on grid row 22 (stopped nodes), a
    # narrow V whose apex capsules overlap (second projection sweep), particles starting inside
    # capsules, and a start speed of 12 > vmax (speed cap); scene 1 lists the segments reversed.
    task = load_task('contain')
    s = (np.arange(16) + 0.5) / 16 * 0.08
    gx, gy = np.meshgrid(0.46 + s, 0.45 + s)
    apex = np.stack([0.5 + np.linspace(-0.004, 0.004, 16), np.linspace(0.401, 0.43, 16)], 1)
    pos = np.concatenate([np.stack([gx.ravel(), gy.ravel()], axis=1), apex]).astype(np.float32)
    row = 22 / task.sim.n_grid
    seg0 = np.array([[[0.3, row], [0.7, row]], [[0.46, 0.5], [0.5, 0.4]],
                     [[0.5, 0.4], [0.54, 0.5]]])
    seg = np.stack([seg0, seg0[::-1]])
    warp, tai = _pair(task, B, n=len(pos))
    w_col, t_col = warp.colliders(seg), tai.colliders(seg)
    assert (np.square(t_col.node_normal()).sum(-1) < 0.25).sum() > 0  # nodes on a centre line
    v0 = np.zeros((B, len(pos), 2), np.float32)
    v0[..., 1] = -12.0
    v0[1, :, 0] = 3.0
    assert np.hypot(v0[..., 0], v0[..., 1]).min() > tai.vmax
    w_state = warp.init_state(pos)
    w_state.v.assign(v0)
    x0 = np.broadcast_to(pos, (B, len(pos), 2))
    t_state = tai.state_from_arrays(x0, v0, np.zeros((B, len(pos), 2, 2), np.float32),
                                    np.ones((B, len(pos)), np.float32))
    _compare(warp, w_col, w_state, tai, t_col, t_state, 'stress scene')


@pytest.mark.parametrize(('n_grid', 'n'), [(48, 250), (80, 13)])
def test_taichi_agrees_with_warp_off_the_fast_paths(n_grid, n):
    # A grid size that is no power of two (divisions instead of exact multiplications by dx),
    # more than 64 columns (two words per row of the occupancy bitmask) and particle counts
    # that leave the last packet of LANES part empty (its padding lanes must not scatter).
    task = load_task('contain')
    sim = dataclasses.replace(task.sim, n_grid=n_grid)
    args = (sim, B, n, task.particle_volume())
    warp, tai = MPMSolver(*args), TaichiMPMSolver(*args)
    seg = collider_segments(task, task.random_design(B, seed=4))
    w_col, t_col = warp.colliders(seg), tai.colliders(seg)
    pos = task.initial_positions()[:n]
    w_state, t_state = warp.init_state(pos), tai.init_state(pos)
    _compare(warp, w_col, w_state, tai, t_col, t_state, f'G={n_grid}, N={n}')
    assert t_state.positions().shape == (B, n, 2)
    assert np.abs(t_state.positions() - pos).max() > 0.05  # the fluid fell

    mass = tai.grid_mass()
    np.testing.assert_allclose(mass.sum(axis=(1, 2)), n * tai.p_mass, rtol=1e-5)


def test_grid_mass_is_conserved():
    task = load_task('obstacle')
    n = task.initial_positions().shape[0]
    warp, tai = _pair(task, B)
    seg = collider_segments(task, task.random_design(B, seed=2))
    w_col, t_col = warp.colliders(seg), tai.colliders(seg)
    w_state = warp.init_state(task.initial_positions())
    t_state = tai.init_state(task.initial_positions())
    for steps in (1, 400):
        warp.advance(w_state, w_col, steps)
        tai.advance(t_state, t_col, steps)
        mass = tai.grid_mass()
        assert mass.shape == (B, task.sim.n_grid, task.sim.n_grid)
        assert (mass >= 0).all()
        np.testing.assert_allclose(mass.sum(axis=(1, 2)), n * tai.p_mass, rtol=1e-5)
        np.testing.assert_allclose(mass, warp.grid_m.numpy(), rtol=0, atol=1e-7)


def test_a_batch_of_three_equals_three_single_runs():
    task = load_task('contain')
    designs = task.random_design(3, seed=3)
    seg = collider_segments(task, designs)
    n = task.initial_positions().shape[0]
    batched = TaichiMPMSolver(task.sim, 3, n, task.particle_volume())
    state = batched.advance(batched.init_state(task.initial_positions()),
                            batched.colliders(seg), 700)
    single = TaichiMPMSolver(task.sim, 1, n, task.particle_volume())
    for b in range(3):
        one = single.advance(single.init_state(task.initial_positions()),
                             single.colliders(seg[b:b + 1]), 700)
        np.testing.assert_array_equal(state.positions()[b], one.positions()[0])
    assert np.abs(state.positions()[0] - state.positions()[1]).max() > 1e-2  # designs differ


def test_invalid_arguments_are_refused():
    task = load_task('contain')
    tai = TaichiMPMSolver(task.sim, 2, 4, task.particle_volume())
    with pytest.raises(ValueError, match='segments must have shape'):
        tai.colliders(np.zeros((3, 1, 2, 2)))
    with pytest.raises(ValueError, match='initial positions'):
        tai.init_state(np.zeros((4, 2)))
    with pytest.raises(ValueError, match='batch'):
        TaichiMPMSolver(task.sim, 0, 4, task.particle_volume())
    x, v = np.full((2, 4, 2), 0.5, np.float32), np.zeros((2, 4, 2), np.float32)
    c, j = np.zeros((2, 4, 2, 2), np.float32), np.ones((2, 4), np.float32)
    assert np.array_equal(tai.state_from_arrays(x, v, c, j).positions(), x)
    bad_c = c.copy()
    bad_c[1, 2, 0, 1] = np.nan
    for args, match in [((x[:1], v, c, j), 'x must have shape'), ((x, v, bad_c, j), 'C contains'),
                        ((x, v + np.inf, c, j), 'v contains'), ((x * 0, v, c, j), 'lie in'),
                        ((x, v, c, j * 0), 'J .* > 0')]:
        with pytest.raises(ValueError, match=match):
            tai.state_from_arrays(*args)


def test_stdout_stays_clean():
    # The CLI prints JSON on stdout: Taichi's import banner and init line must not reach it.
    code = ('import json, numpy as np\n'
            'from diffdesign_ros.physics.mpm_taichi import TaichiMPMSolver\n'
            'from diffdesign_ros.physics.tasks import load_task\n'
            "t = load_task('contain')\n"
            's = TaichiMPMSolver(t.sim, 1, 4, t.particle_volume())\n'
            'st = s.init_state(np.full((4, 2), 0.5))\n'
            's.advance(st, s.colliders(np.zeros((1, 0, 2, 2))), 2)\n'
            "print(json.dumps({'y': float(st.positions()[0, 0, 1])}))\n")
    proc = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)['y'] < 0.5, proc.stdout
