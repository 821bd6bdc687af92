"""The diagnostics of the prior's gap: perturbed re-evaluation and nearest-goal transfer."""

import numpy as np
import pytest
from benchscripts import load


@pytest.fixture(scope='module')
def robustness():
    return load('best_design_robustness')


def test_an_unmoved_lattice_is_the_ground_truth_and_a_moved_one_stays_in_the_domain(
        robustness, short_contain):
    from diffdesign_ros.physics import GroundTruthSimulator

    task, designs, _ = short_contain
    rng = np.random.default_rng(0)
    same = robustness.jitter_lattice(task, 2, 0.0, rng)
    assert np.array_equal(same[0], task.initial_positions())
    e = robustness.lattice_energy(task, designs[0], same)
    assert np.array_equal(e, np.repeat(GroundTruthSimulator().energy(task, designs[:1]), 2))
    moved = robustness.jitter_lattice(task, 3, 0.05, rng)
    lo, hi = task.sim.particle_bounds
    assert moved.min() >= lo and moved.max() <= hi
    spacing = (task.fluid_boxes[0][1] - task.fluid_boxes[0][0]) / task.sim.particles_per_box_side
    assert 0 < np.abs(moved - task.initial_positions()).max() <= 0.05 * spacing + 1e-12


def test_design_jitters_are_seeded_in_unit_coordinates_and_within_the_bounds(robustness):
    from diffdesign_ros.physics import load_task

    task = load_task('contain')
    x = task.upper.copy()  # on the bound: half the moves are clipped back onto it
    a = robustness.jitter_designs(task, x, 0.01, 64, np.random.default_rng(1))
    assert np.array_equal(a, robustness.jitter_designs(task, x, 0.01, 64,
                                                       np.random.default_rng(1)))
    task.validate_designs(a)
    step = 2 * (a - x) / (task.upper - task.lower)  # the move in unit coordinates
    assert step.max() == 0 and 0.005 < -step[step < 0].mean() < 0.02


def test_the_nearest_goals_give_their_best_designs_in_order():
    from diffdesign_ros.bags.dataset import Dataset

    transfer = load('nearest_goal_transfer')
    rng = np.random.default_rng(0)
    goals = np.repeat([[0.3, 0.2], [0.6, 0.2]], 5, axis=0)
    energies = rng.permutation(10).astype(float)
    designs = rng.uniform(-0.5, 0.5, (10, 16))
    ds = Dataset(designs, energies, np.zeros(10), np.zeros(10, np.int64), goals,
                 np.zeros(10, np.int64), np.arange(10), ['contain'], [])
    g, best = transfer.top_by_goal(ds, 'contain', 2)
    assert g.tolist() == [[0.3, 0.2], [0.6, 0.2]] and best.shape == (2, 2, 16)
    for k in range(2):
        mine = np.flatnonzero(np.all(goals == g[k], axis=1))
        order = mine[np.argsort(energies[mine])[:2]]
        assert np.array_equal(best[k], designs[order])
    with pytest.raises(ValueError, match='fewer than --top'):
        transfer.top_by_goal(ds, 'contain', 6)


def test_a_studys_records_are_read_by_label_with_their_goals(tmp_path):
    from diffdesign_ros.experiments.records import runs_by_label, save_record

    run = {'calls': [16], 'best': [-0.3], 'best_design': [0.0] * 16}
    for variant, label, gi, goal in (('contain', 'random', 0, [0.4, 0.2]),
                                     ('contain', 'random', 1, [0.5, 0.2]),
                                     ('ramp', 'random', 0, None)):
        save_record(tmp_path / 'runs' / f'{variant}-{label}-c{gi:02d}.json',
                    {'variant': variant, 'label': label, 'goal': goal}, run)
    by = runs_by_label(tmp_path, 'contain')
    assert sorted(by['random']) == [0, 1] and by['random'][1]['goal'] == [0.5, 0.2]
    assert by['random'][0]['best'] == [-0.3]
    assert runs_by_label(tmp_path, 'ramp')['random'][0]['goal'] is None
    with pytest.raises(ValueError, match='several variants'):
        runs_by_label(tmp_path)
    with pytest.raises(ValueError, match='no run records'):
        runs_by_label(tmp_path, 'obstacle')


def test_records_of_two_goal_seeds_in_one_folder_are_not_paired(tmp_path):
    from diffdesign_ros.experiments.records import runs_by_label, save_record

    run = {'calls': [16], 'best': [-0.3], 'best_design': [0.0] * 16}
    for label, goal in (('random', [0.4, 0.2]), ('cmaes', [0.6, 0.1])):
        save_record(tmp_path / 'runs' / f'contain-{label}-c00.json',
                    {'variant': 'contain', 'label': label, 'goal': goal}, run)
    with pytest.raises(ValueError, match='contain goal 0: .* one --goal-seed'):
        runs_by_label(tmp_path, 'contain')
    with pytest.raises(ValueError, match='one --goal-seed'):
        runs_by_label(tmp_path)
