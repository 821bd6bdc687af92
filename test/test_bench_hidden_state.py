"""experiments/hidden_state.py: its estimate is exact where it should be, and a reset matters."""

import numpy as np
import pytest

from diffdesign_ros.experiments import hidden_state as ghs


@pytest.fixture(scope='module')
def short(short_contain):
    """Contain cut to 20 frames, two random designs and their clean frames ``[B, F + 1, N, 2]``."""
    task, designs, roll = short_contain
    return task, designs, np.transpose(roll.frames, (1, 0, 2, 3))


def test_the_velocity_estimate_is_exact_on_quadratic_motion():
    rng = np.random.default_rng(0)
    x0, v0, acc, dt = rng.random((3, 5, 2)), rng.random((3, 5, 2)), rng.random((3, 5, 2)), 0.01
    pos = [x0 + v0 * t + 0.5 * acc * t * t for t in (0.0, dt, 2 * dt)]
    assert np.allclose(ghs.velocity_from_positions(*pos, dt), v0 + acc * 2 * dt)


def test_advancing_without_a_reset_is_the_ground_truth_and_a_reset_moves_the_water(short):
    task, designs, frames = short
    sim = ghs._Forgetful(task, designs, 'vJ')
    for f in range(1, 11):
        assert np.array_equal(sim.advance(), frames[:, f])
    for reset in ('v', 'J', 'vJ'):
        err = ghs.window_errors(task, designs, frames, 10, 5, reset)
        assert err.shape == (5,) and 0 < err[0] < err[-1] < 0.05
    once = ghs.window_errors(task, designs, frames, 10, 5, 'v')
    every = ghs.window_errors(task, designs, frames, 10, 5, 'v', every_frame=True)
    assert every[0] == once[0] and not np.array_equal(every, once)
    final = ghs.forgetful_rollout(task, designs, 'v')
    lo, hi = task.sim.particle_bounds
    assert final.min() >= lo and final.max() <= hi
    assert 0 < np.abs(final - frames[:, -1]).mean() < 0.1


def test_an_unstable_state_is_reported_not_a_crash(short):
    task, designs, _ = short
    sim = ghs._Forgetful(task, designs, 'v')
    s = sim.state
    squeeze = np.broadcast_to(-5000 * np.eye(2, dtype=np.float32), s.affine().shape).copy()
    sim.state = sim.solver.state_from_arrays(s.positions(), s.velocities(), squeeze,
                                             s.volume_ratios())
    with pytest.raises(FloatingPointError, match='J <= 0.*frame 1'):
        sim.advance()


def test_bad_input_is_a_clear_error(short, capsys):
    task, designs, frames = short
    for reset in ('C', 'x', ''):
        with pytest.raises(ValueError, match='letters'):
            ghs.forgetful_rollout(task, designs, reset)
    with pytest.raises(ValueError, match='window'):
        ghs.window_errors(task, designs, frames, 1, 5, 'v')
    with pytest.raises(ValueError, match='window'):
        ghs.window_errors(task, designs, frames, 18, 5, 'v')
    with pytest.raises(SystemExit):
        ghs.main(['--reset', 'C'])
    assert 'letters' in capsys.readouterr().err
