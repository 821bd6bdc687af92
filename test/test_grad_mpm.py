"""The differentiable MLS-MPM: same forward as the Taichi engine, gradients as finite differences.

Short rollouts (20 frames: the fluid starts 0.15 above the tools and needs about 18 frames to
reach them, so fewer frames would check a zero gradient). The finite-difference checks run the
float64 build of the same kernels with step 1e-5: larger steps cross contact switches (a
particle entering or leaving a capsule in some substep), where the energy has kinks, and in
float32 smaller steps drown in rounding (float32 is checked on Contain at step 1e-3).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.simulator import GradOptions, GroundTruthSimulator
from diffdesign_ros.physics.tasks import available_tasks, load_task

FRAMES = 20


@pytest.fixture(scope='module')
def sim() -> GroundTruthSimulator:
    return GroundTruthSimulator()


def short(name: str):
    task = load_task(name)
    return replace(task, sim=replace(task.sim, frames=FRAMES))


def central_fd(sim, task, x: np.ndarray, h: float, dtype: str) -> np.ndarray:
    """Central differences ``[D]`` of the energy of the one design ``x [1, D]``."""
    d = x.shape[1]
    xs = np.concatenate([x + h * np.eye(d), x - h * np.eye(d)])
    e, _ = sim.energy_and_grad(task, xs, options=GradOptions(dtype=dtype, window=0))
    return (e[:d] - e[d:]) / (2 * h)


@pytest.mark.parametrize('name', ['contain', 'obstacle'])
def test_forward_matches_taichi_engine(sim, name):
    """Final positions and energies equal the Taichi engine's (obstacle: 20 segments)."""
    task = short(name)
    x = task.random_design(3, seed=2) * 0.5
    ref = sim.rollout(task, x).final_positions
    from diffdesign_ros.physics.mpm_diff import DiffMPMSolver

    seg = collider_segments(task, x)
    solver = DiffMPMSolver(task.sim, 3, ref.shape[1], task.particle_volume(), seg.shape[1])
    rec = solver.forward(task.initial_positions(), seg, FRAMES)
    np.testing.assert_allclose(rec.final_positions(), ref, rtol=0, atol=1e-6)
    assert rec.overflow == 0
    e, _ = sim.energy_and_grad(task, x)
    np.testing.assert_allclose(e, sim.energy(task, x), rtol=0, atol=1e-9)


@pytest.mark.parametrize('name', available_tasks())
def test_gradient_matches_finite_differences_float64(sim, name):
    """Reverse mode equals central differences (step 1e-5, float64) to 1e-2 relative."""
    task = short(name)
    x = task.random_design(1, seed=1) * 0.5
    _, g = sim.energy_and_grad(task, x, options=GradOptions(dtype='float64'))
    fd = central_fd(sim, task, x, 1e-5, 'float64')
    assert np.linalg.norm(fd) > 1e-4  # the tool has touched the fluid
    assert np.linalg.norm(g[0] - fd) <= 1e-2 * np.linalg.norm(fd)


def test_gradient_matches_finite_differences_float32(sim):
    """In float32 (the default), step 1e-3: within 1e-2 relative on Contain."""
    task = short('contain')
    x = task.random_design(1, seed=1) * 0.5
    _, g = sim.energy_and_grad(task, x)
    fd = central_fd(sim, task, x, 1e-3, 'float32')
    assert np.linalg.norm(fd) > 1e-4
    assert np.linalg.norm(g[0] - fd) <= 1e-2 * np.linalg.norm(fd)


def test_window_and_clip(sim):
    """Window 0 backpropagates nothing; a clip of the state adjoint shrinks the gradient."""
    task = short('contain')
    x = task.random_design(2, seed=1) * 0.5
    _, g = sim.energy_and_grad(task, x)
    _, g0 = sim.energy_and_grad(task, x, options=GradOptions(window=0))
    _, gc = sim.energy_and_grad(task, x, options=GradOptions(clip=1e-3))
    assert np.all(g0 == 0) and np.linalg.norm(g) > 1e-4
    assert np.all(np.linalg.norm(gc, axis=1) < 0.5 * np.linalg.norm(g, axis=1))


def test_invalid_designs_raise_like_energy(sim):
    """NaN and out-of-bounds designs raise the ValueError of ``energy``."""
    task = short('contain')
    for bad in (np.full((1, task.design_dim), np.nan), task.upper[None] + 0.1,
                np.zeros((1, task.design_dim + 1))):
        with pytest.raises(ValueError) as want:
            sim.energy(task, bad)
        with pytest.raises(ValueError) as got:
            sim.energy_and_grad(task, bad)
        assert str(got.value) == str(want.value)


def test_smoothed_gradient_is_the_mean_over_antithetic_perturbations(sim):
    """``samples=2``: the mean of the gradients at x + sigma eps and x - sigma eps."""
    task = short('contain')
    x = task.random_design(1, seed=1) * 0.5
    opt = GradOptions(samples=2, sigma=0.01, seed=3)
    e, g = sim.energy_and_grad(task, x, options=opt)
    eps = np.random.default_rng(3).standard_normal((1, 1, task.design_dim))[:, 0]
    _, gp = sim.energy_and_grad(task, np.concatenate([x + 0.01 * eps, x - 0.01 * eps]))
    np.testing.assert_allclose(g[0], gp.mean(0), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(e, sim.energy(task, x), rtol=0, atol=1e-12)


@pytest.mark.parametrize('options', [GradOptions(), GradOptions(clip=1e-2, window=8),
                                     GradOptions(dtype='float64')])
def test_threads_give_the_one_solver_numbers_bit_for_bit(sim, options):
    """Workers 2 and 3 (threads over slices of the batch) equal one solver exactly."""
    task = short('contain')
    x = task.random_design(3, seed=4) * 0.5
    e1, g1 = sim.energy_and_grad(task, x, options=replace(options, workers=1))
    assert np.linalg.norm(g1) > 1e-4
    for workers in (2, 3):
        e, g = sim.energy_and_grad(task, x, options=replace(options, workers=workers))
        assert np.array_equal(e, e1) and np.array_equal(g, g1)


@pytest.mark.parametrize('name', ['contain', 'obstacle'])
def test_stored_substeps_give_the_recomputed_gradient_bit_for_bit(name):
    """The backward pass from stored substeps equals the one that recomputes G2P per frame."""
    from diffdesign_ros.physics.mpm_diff import DiffMPMSolver

    task = short(name)
    x = task.random_design(2, seed=5) * 0.5
    seg = collider_segments(task, x)
    pos0 = task.initial_positions()
    solver = DiffMPMSolver(task.sim, 2, len(pos0), task.particle_volume(), seg.shape[1])
    adj = np.random.default_rng(0).standard_normal((2, len(pos0), 2))
    kept = solver.forward(pos0, seg, FRAMES, keep_substeps=True)
    redo = solver.forward(pos0, seg, FRAMES, keep_substeps=False)
    assert kept.substeps is not None and redo.substeps is None
    assert np.array_equal(kept.final_positions(), redo.final_positions())
    for kw in ({}, {'clip': 1e-2, 'window': 8}):
        g = solver.backward(kept, adj, **kw)
        assert np.linalg.norm(g) > 0
        assert np.array_equal(g, solver.backward(redo, adj, **kw))
