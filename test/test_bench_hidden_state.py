"""bench/gt_hidden_state.py: its estimators are exact where they should be, and resets matter."""

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from diffdesign_ros.physics import GroundTruthSimulator, load_task

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'bench'))
import gt_hidden_state as ghs  # noqa: E402


@pytest.fixture(scope='module')
def short():
    """Contain cut to 20 frames, two random designs and their clean frames ``[B, F + 1, N, 2]``."""
    task = load_task('contain')
    task = replace(task, sim=replace(task.sim, frames=20))
    designs = task.random_design(2, seed=4)
    roll = GroundTruthSimulator().rollout(task, designs, return_frames=True)
    return task, designs, np.transpose(roll.frames, (1, 0, 2, 3))


def test_estimators_are_exact_on_quadratic_motion_and_affine_fields():
    rng = np.random.default_rng(0)
    x0, v0, acc, dt = rng.random((3, 5, 2)), rng.random((3, 5, 2)), rng.random((3, 5, 2)), 0.01
    pos = [x0 + v0 * t + 0.5 * acc * t * t for t in (0.0, dt, 2 * dt)]
    assert np.allclose(ghs.velocity_from_positions(*pos, dt), v0 + acc * 2 * dt)
    g = np.array([[0.3, -1.2], [0.7, 0.1]])
    side = np.linspace(0.0, 0.2, 12)
    x = np.stack(np.meshgrid(side, side), -1).reshape(1, -1, 2)
    v = x @ g.T + np.array([0.5, -0.2])
    est = ghs.velocity_gradient(x, v, h=0.05, ridge=0.0)
    assert np.allclose(est, g, atol=1e-9)
    # the ridge shrinks a full neighbourhood's gradient by about a percent, a lone particle's
    # to zero instead of a blow-up
    shrunk = ghs.velocity_gradient(x, v, h=0.05)
    assert np.allclose(shrunk, g, rtol=0.05) and not np.allclose(shrunk, g, atol=1e-6)
    lone = ghs.velocity_gradient(np.array([[[0.1, 0.1], [0.9, 0.9]]]), np.ones((1, 2, 2)), 0.05)
    assert np.array_equal(lone, np.zeros((1, 2, 2, 2)))


def test_advancing_without_a_reset_is_the_ground_truth_and_a_reset_moves_the_water(short):
    task, designs, frames = short
    sim = ghs._Forgetful(task, designs, 'vCJ', 2 / 64)
    for f in range(1, 11):
        assert np.array_equal(sim.advance(), frames[:, f])
    for reset in ('v', 'C', 'vCJ'):
        err = ghs.window_errors(task, designs, frames, 10, 5, reset, 2 / 64)
        assert err.shape == (5,) and 0 < err[0] < err[-1] < 0.05
    every = ghs.window_errors(task, designs, frames, 10, 5, 'vCJ', 2 / 64, every_frame=True)
    assert every[-1] > 0
    final = ghs.forgetful_rollout(task, designs, 'C', 2 / 64)
    lo, hi = task.sim.particle_bounds
    assert final.min() >= lo and final.max() <= hi
    assert 0 < np.abs(final - frames[:, -1]).mean() < 0.1


def test_bad_input_is_a_clear_error(short, capsys):
    task, designs, frames = short
    with pytest.raises(ValueError, match='letters'):
        ghs.forgetful_rollout(task, designs, 'x', 2 / 64)
    with pytest.raises(ValueError, match='h must'):
        ghs.forgetful_rollout(task, designs, 'v', 0.0)
    with pytest.raises(ValueError, match='window'):
        ghs.window_errors(task, designs, frames, 1, 5, 'v', 2 / 64)
    with pytest.raises(ValueError, match='window'):
        ghs.window_errors(task, designs, frames, 18, 5, 'v', 2 / 64)
    with pytest.raises(SystemExit):
        ghs.main(['--reset', 'q'])
    assert 'letters' in capsys.readouterr().err
