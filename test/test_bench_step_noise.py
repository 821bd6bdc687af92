"""experiments/step_noise.py: its perturbed ground truth is the ground truth plus the errors."""

import numpy as np
import pytest

from diffdesign_ros.experiments import step_noise as gsn


@pytest.fixture(scope='module')
def short(short_contain):
    """Contain cut to 20 frames, two random designs and their clean rollout's frames."""
    return short_contain


def test_no_errors_is_the_ground_truth_bit_for_bit(short):
    task, designs, roll = short
    assert np.array_equal(gsn.noisy_rollout(task, designs, 0.0), roll.final_positions)


def test_errors_are_seeded_move_the_water_and_keep_it_in_the_domain(short):
    task, designs, roll = short
    a = gsn.noisy_rollout(task, designs, 1e-3, seed=1)
    assert np.array_equal(a, gsn.noisy_rollout(task, designs, 1e-3, seed=1))
    assert not np.array_equal(a, gsn.noisy_rollout(task, designs, 1e-3, seed=2))
    assert np.abs(a - roll.final_positions).mean() > 1e-4
    lo, hi = task.sim.particle_bounds
    assert a.min() >= lo and a.max() <= hi
    # errors only after frame 20 of 20: none at all
    assert np.array_equal(gsn.noisy_rollout(task, designs, 1e-3, frames=(20, 20)),
                          roll.final_positions)


def test_window_starts_at_the_true_state(short):
    task, designs, roll = short
    frames = np.transpose(roll.frames, (1, 0, 2, 3))  # [B, F + 1, N, 2]
    clean = gsn.gt_window_errors(task, designs, frames, 5, 10, 0.0)
    assert clean.shape == (10,) and clean.max() == 0.0
    noisy = gsn.gt_window_errors(task, designs, frames, 5, 10, 1e-3)
    assert noisy[-1] > noisy[0] > 1e-4
    learned = gsn.learned_window_errors(task, designs, frames, 5, 3)
    assert learned.shape == (3,) and np.isfinite(learned).all() and learned[0] < 5e-3


def test_bad_input_is_a_clear_error(short):
    task, designs, roll = short
    frames = np.transpose(roll.frames, (1, 0, 2, 3))
    with pytest.raises(ValueError, match='mode'):
        gsn.noisy_rollout(task, designs, 1e-3, mode='velocity')
    with pytest.raises(ValueError, match='sigma'):
        gsn.noisy_rollout(task, designs, -1.0)
    with pytest.raises(ValueError, match='outside'):
        gsn.gt_window_errors(task, designs, frames, 15, 10, 1e-3)
    with pytest.raises(ValueError, match='outside'):
        gsn.learned_window_errors(task, designs, frames, 0, 0)
