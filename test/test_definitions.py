"""Task definitions: one validator, canonical round trips, bags and datasets that rebuild them."""

from __future__ import annotations

import copy
import json
from dataclasses import replace

import numpy as np
import pytest

from diffdesign_ros.bags import RunRecorder, read_run
from diffdesign_ros.bags.dataset import Dataset, dataset_from_runs
from diffdesign_ros.optim import run_optimization
from diffdesign_ros.physics.definitions import (
    LIMITS,
    DefinitionError,
    definition_dict,
    read_task_file,
    scene_key,
    task_from_definition,
    task_to_definition,
)
from diffdesign_ros.physics.tasks import (
    available_tasks,
    default_config_path,
    load_task,
    resolve_task,
)

SCENE = {
    'name': 'funnel', 'description': 'pour past a wall into a cup on the right',
    'fluid_boxes': [[0.2, 0.3, 0.55, 0.65]], 'reward_boxes': [[0.7, 0.8, 0.05, 0.15]],
    'sigma': 0.1, 'shift': False,
    'tool': {'kind': 'chain', 'n_tools': 1, 'segments': 8, 'length': 0.6, 'anchor': [0.15, 0.4]},
    'obstacles': [{'name': 'wall', 'points': [[0.55, 0.0], [0.55, 0.2]]}],
    'simulation': {'frames': 20},
}


def _text(d: dict) -> str:
    return json.dumps(d)


@pytest.mark.parametrize('name', available_tasks())
def test_every_table_task_round_trips_through_its_definition(name):
    task = load_task(name)
    text = task_to_definition(task)
    assert task_from_definition(text) == task
    assert resolve_task('', (), text) == task == resolve_task(name, (), text)
    assert task_to_definition(task_from_definition(text)) == text  # canonical: a fixed point
    if task.goal is not None:  # the goal c stays a run parameter
        moved = resolve_task(name, (0.4, 0.18), text)
        assert moved == load_task(name, goal=(0.4, 0.18))
        assert scene_key(moved) == scene_key(task)


def test_table_tasks_give_the_same_energies_through_definitions_as_by_name():
    """The simulator sees nothing of a task but its content: 6 tasks, 20 frames, 2 designs."""
    from diffdesign_ros.physics.simulator import GroundTruthSimulator

    sim = GroundTruthSimulator()
    for name in available_tasks():
        by_name = load_task(name)
        by_name = replace(by_name, sim=replace(by_name.sim, frames=20))
        defined = task_from_definition(task_to_definition(by_name))
        designs = by_name.random_design(2, seed=1)
        np.testing.assert_array_equal(sim.energy(by_name, designs), sim.energy(defined, designs))


def test_a_new_scene_validates_and_the_table_file_is_six_instances():
    task = task_from_definition(_text(SCENE))
    assert task.name == 'funnel' and task.design_dim == 8 and task.sim.frames == 20
    assert len(task.obstacle_segments()) == 1
    assert scene_key(task) != scene_key(load_task('ramp'))
    table = read_task_file(default_config_path())
    assert [t.name for t in table] == list(available_tasks())
    assert all(t == load_task(t.name) for t in table)


def _set(d: dict, path: str, value) -> dict:
    d = copy.deepcopy(d)
    keys = path.split('.')
    node = d
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last = keys[-1]
    if value is KeyError:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return d


BAD = [  # (field path, value, the words the message must hold)
    ('fluid_boxes', KeyError, "missing key 'fluid_boxes'"),
    ('sigma', float('nan'), 'sigma'),
    ('sigma', 'wide', 'sigma: expected a number'),
    ('tool.segments', 10**6, 'tool.segments: must be in [1, 64]'),
    ('tool.n_tools', True, 'tool.n_tools: expected an integer'),
    ('tool.kind', 'tentacle', 'tool.kind'),
    ('tool.anchor', [0.9, 0.4], 'flat tool'),
    ('tool.length', -1.0, 'tool.length'),
    ('fluid_boxes', [[0.2, 0.3, 0.55, 0.65]] * 5, 'fluid_boxes: needs 1 to 4'),
    ('fluid_boxes', [[0.2, 0.3, 0.55, 0.65], [0.5, 0.7, 0.55, 0.65]], 'same size'),
    ('fluid_boxes.0', [0.3, 0.2, 0.55, 0.65], 'fluid_boxes[0]'),
    ('fluid_boxes.0', [0.0, 0.1, 0.55, 0.65], 'fluid_boxes[0]'),  # outside particle bounds
    ('simulation', {'frames': 300}, None),  # frames are a definition's own
    ('simulation', {'particles_per_box_side': 32}, 'simulation.particles_per_box_side'),
    ('simulation', {'substeps_per_frame': 2}, 'only frames may differ'),  # dt 12.5x: a crash
    ('simulation', {'frames': 10**9}, 'simulation.frames'),
    ('simulation', {'n_grid': 4096}, 'simulation.n_grid'),
    ('simulation', {'warp_speed': 9}, 'unknown key'),
    ('obstacles.0.points', [[0.5, 0.1], [0.5, 0.1]], 'zero length'),
    ('obstacles.0.points', [[0.5, 0.1]], 'obstacles[0].points: needs 2 to 32'),
    ('obstacles.0.points', [[0.5, 0.1], [1.5, 0.1]], 'obstacles[0].points[1]'),
    ('obstacles', [{'points': [[0.1, 0.1], [0.2, 0.2]]}] * 9, 'obstacles: needs 0 to 8'),
    ('reward_boxes.0', [0.7, 1.3, 0.05, 0.15], 'reward_boxes[0]'),
    ('goal', [0.97, 0.1], 'goal'),  # moves the reward box out of the domain
    ('name', 'my scene', 'name'),
    ('fluid_box', [[0, 1, 0, 1]], "unknown key(s) ['fluid_box']"),
    ('shift', 'maybe', 'shift'),
    ('design_bounds', {'joint_angle': 0.5, 'shift': [[0.1, 0.2], [-0.1, 0.1]]}, 'hold 0'),
]


@pytest.mark.parametrize('path,value,words', BAD)
def test_a_bad_definition_is_refused_with_a_message_naming_its_field(path, value, words):
    d = _set(SCENE, path, value)
    if words is None:
        assert task_from_definition(_text(d)).sim.frames == 300
        return
    with pytest.raises(DefinitionError) as err:
        task_from_definition(_text(d))
    assert words in str(err.value) and "task 'funnel'" in str(err.value) or \
        words in str(err.value), str(err.value)


@pytest.mark.parametrize('text,words', [
    ('[1, 2]', 'expected a mapping'), ('{name: [', 'not YAML or JSON'),
    ('a' * (LIMITS['definition_bytes'] + 1), 'longer than'), ('name: x\x00', 'NUL'),
    ('', 'mapping'),
])
def test_text_that_is_no_definition_is_refused(text, words):
    with pytest.raises(DefinitionError, match=words):
        task_from_definition(text)


def test_fuzzed_definitions_are_tasks_or_definition_errors_never_anything_else():
    """200 definitions with one leaf replaced by junk: each is a valid task or refused."""
    rng = np.random.default_rng(0)
    junk = [None, -1, 0, 10**12, 1e308, float('inf'), float('nan'), 'x', [], {}, [[]], True,
            [0.5] * 1000, {'a': 1}, -0.5, 2.5]
    leaves = []

    def walk(node, prefix):
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in items:
            p = f'{prefix}.{k}' if prefix else str(k)
            leaves.append(p)
            if isinstance(v, (dict, list)):
                walk(v, p)

    walk(SCENE, '')
    refused = 0
    for _ in range(200):
        d = _set(SCENE, leaves[rng.integers(len(leaves))], junk[rng.integers(len(junk))])
        try:
            task = task_from_definition(_text(d) if rng.random() < 0.5 else
                                        json.dumps(d).replace('NaN', '.nan'))
        except DefinitionError as exc:
            refused += 1
            assert str(exc)
            continue
        task.validate_designs(task.flat_design(1))  # whatever passes is a usable task
        assert len(task.initial_positions()) <= LIMITS['particles']
    assert refused > 100


def test_a_definition_named_like_a_table_task_must_be_that_task():
    contain = definition_dict(load_task('contain'))
    assert resolve_task('contain', (), _text(contain)) == load_task('contain')
    with pytest.raises(DefinitionError, match='differs from the table task .* in sigma'):
        resolve_task('', (), _text({**contain, 'sigma': 0.2}))
    with pytest.raises(DefinitionError, match="'ramp' and the definition's name 'funnel'"):
        resolve_task('ramp', (), _text(SCENE))


def _stub_energy(designs: np.ndarray, iteration: int):
    return -np.cos(designs).mean(1), len(designs)


def test_a_run_of_a_defined_task_records_it_and_its_bag_rebuilds_the_task(tmp_path):
    """Definition through the run spec into the bag; read back by a second reader."""
    from diffdesign_ros.optim.run import check_goal

    spec, task = check_goal('', (), 'ground_truth', 'cem', 16, '{"population": 8}', 3,
                            definition=_text(SCENE))
    assert spec.task == 'funnel' and spec.definition == task_to_definition(task)
    rec = RunRecorder(tmp_path / 'bag', spec, 'scene-run')
    run_optimization(spec, task, _stub_energy, observers=(rec,), run_id='scene-run')
    log = read_run(tmp_path / 'bag')
    assert log.definition == spec.definition and log.task == 'funnel'
    assert log.task_object() == task
    ds = dataset_from_runs([log])
    assert ds.task_definitions == [spec.definition] and ds.tasks() == [task]
    back = Dataset.load(ds.save(tmp_path / 'ds.npz'))
    assert back.task_definitions == ds.task_definitions and back.tasks() == [task]
    # one name, two scenes: the dataset refuses to mix them
    other = {**SCENE, 'sigma': 0.05}
    spec2, task2 = check_goal('', (), '', 'cem', 8, '{"population": 8}', 0,
                              definition=_text(other))
    run_optimization(spec2, task2, _stub_energy, run_id='other',
                     observers=(RunRecorder(tmp_path / 'bag2', spec2, 'other'),))
    with pytest.raises(ValueError, match='different definitions'):
        dataset_from_runs([log, read_run(tmp_path / 'bag2')])


def test_a_table_task_records_no_definition(tmp_path):
    from diffdesign_ros.optim.run import check_goal

    spec, task = check_goal('ramp', (), '', 'cem', 8, '{"population": 8}', 0)
    assert spec.definition == ''
    run_optimization(spec, task, _stub_energy, run_id='r',
                     observers=(RunRecorder(tmp_path / 'bag', spec, 'r'),))
    log = read_run(tmp_path / 'bag')
    assert log.definition == '' and log.task_object() == load_task('ramp')


def test_a_prior_serves_a_name_only_for_the_scene_it_learned():
    from diffdesign_ros.diffusion.prior import PriorError, load_prior

    prior = load_prior('', 'ramp')
    ramp = load_task('ramp')
    assert prior.check_task(ramp) == 0
    prior.meta['scene_keys'] = {'ramp': scene_key(ramp)}
    assert prior.check_task(ramp) == 0
    prior.meta['scene_keys'] = {'ramp': '0' * 16}
    with pytest.raises(PriorError, match='another scene'):
        prior.check_task(ramp)


def test_cli_validates_files_and_simulates_a_task_file(tmp_path, capsys):
    from diffdesign_ros.cli import main

    good, bad = tmp_path / 'good.yaml', tmp_path / 'bad.yaml'
    good.write_text(_text(SCENE))
    bad.write_text(_text(_set(SCENE, 'tool.segments', 500)))
    assert main(['tasks', 'validate', str(good), str(default_config_path())]) == 0
    out = capsys.readouterr().out
    assert 'ok      ' in out and 'funnel D=8' in out and out.count('ok') == 7
    assert main(['tasks', 'validate', str(bad)]) == 1
    assert 'INVALID' in capsys.readouterr().out
    assert main(['simulate', '--task-file', str(good), '--quiet']) == 0
    assert 'design 0: energy' in capsys.readouterr().out
    assert main(['tasks', 'show', 'ramp']) == 0
    shown = tmp_path / 'ramp.yaml'
    shown.write_text(capsys.readouterr().out)
    assert read_task_file(shown) == [load_task('ramp')]
