"""The diffusion methods and SampleDesigns through the node graph over real DDS.

The three nodes run as separate processes on this test run's own ROS_DOMAIN_ID (the
:class:`test_nodes.Graph` helper); clients are child processes (test/ros_child.py). The prior
is the small two-mode Contain prior of the session fixture, passed as a file. Ground-truth
rollouts are kept few (about 5 per second here).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosutil import run_domain
from test_nodes import Graph, run_child
from test_rollout import assert_viewable_rollout

from diffdesign_ros.bags import read_run
from diffdesign_ros.bags.dataset import build_dataset

# Optimize.Result and SampleDesigns.Response error codes (msg_defs/), checked in
# test_interfaces.
R_NONE, R_INVALID_PRIOR = 0, 8
S_NONE, S_UNKNOWN_TASK, S_INVALID_REQUEST, S_INVALID_PRIOR = 0, 1, 2, 3


@pytest.fixture(scope='module')
def graph(install_prefix, tmp_path_factory):
    """Bring the three nodes up for the module (ground truth; evaluator calls simulator)."""
    g = Graph(tmp_path_factory.mktemp('graph_diffusion'), run_domain(2),
              simulator=['-p', 'publish_states:=false'],  # the session's priors are allowed
              design_server=['-p', f'weights_dirs:={tmp_path_factory.getbasetemp()}'])
    g.graph.start()
    yield g
    codes = g.graph.stop()
    assert all(c == 0 for c in codes.values()), f'unclean exit {codes}\n{g.logs()}'


def _goal(method: str, budget: int, weights, **options) -> dict:
    return {'task': 'contain', 'method': method, 'budget': budget, 'seed': 1,
            'backend': 'ground_truth',
            'options_json': json.dumps({'weights': str(weights), **options})}


def _bags(graph) -> set[str]:
    return {p.name for p in graph.bags.iterdir()} if graph.bags.is_dir() else set()


def test_diffusion_goals_spend_their_budget_and_are_recorded(graph, two_mode_prior_file):
    """diffusion_ps (4 rounds of 8 particles), diffusion (batches 16, 16, 8), guided diffusion."""
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    guided = _goal('diffusion', 2, two_mode_prior_file, batch=1, steps=1, guidance='linear')
    goals = [_goal('diffusion_ps', 32, two_mode_prior_file, particles=8, steps=8),
             _goal('diffusion', 40, two_mode_prior_file, batch=16, steps=8), guided]
    ps, plain, guided = run_child('goals', {'goals': goals}, graph.env)['results']
    for res in (ps, plain, guided):
        assert res['error_code'] == R_NONE and not res['aborted'], (res, graph.logs())
        assert res['bag_path']
        x = np.asarray(res['best_design'])
        assert x.shape == (task.design_dim,) and np.isfinite(res['best_energy'])
        assert (x >= task.lower).all() and (x <= task.upper).all()

    assert ps['calls_used'] == 32 and ps['iterations'] == 4
    assert ps['rollout_calls'] == 1  # the best design once more, outside the budget
    assert_viewable_rollout(Path(ps['bag_path']), task)  # an independent reader
    log = read_run(ps['bag_path'])
    assert log.complete and log.method == 'diffusion_ps' and log.backend == 'ground_truth'
    assert [it.simulator_calls for it in log.iterations] == [8, 8, 8, 8]
    data = build_dataset([ps['bag_path']])
    assert data.designs.shape == (32, task.design_dim) and data.energies.shape == (32,)
    assert data.task_names == ['contain']
    assert min(data.energies) == ps['best_energy']

    assert plain['calls_used'] == 40 and plain['iterations'] == 3
    log = read_run(plain['bag_path'])
    assert log.complete and log.method == 'diffusion'
    assert [it.simulator_calls for it in log.iterations] == [16, 16, 8]
    assert [len(it.designs) for it in log.iterations] == [16, 16, 8]
    assert sum(it.simulator_calls for it in log.iterations) == 40
    assert ps['gradient_calls'] == plain['gradient_calls'] == 0

    # 2 designs: x-hat with gradients at each of 2 steps, then the final designs
    assert guided['calls_used'] == 2 and guided['gradient_calls'] == 1
    log = read_run(guided['bag_path'])
    assert log.backend == 'ground_truth'  # exact gradients of the ground truth
    assert [(it.simulator_calls, it.gradient_calls) for it in log.iterations] == [(1, 1), (1, 0)]


def test_bad_priors_are_refused_without_a_bag(graph, two_mode_prior_file, tmp_path):
    missing = tmp_path / 'no_such_prior.pt'
    goals = [
        _goal('diffusion', 8, missing),                                   # no file
        {**_goal('diffusion_ps', 8, two_mode_prior_file), 'task': 'contain_shift'},
        {**_goal('diffusion', 8, two_mode_prior_file), 'goal': [0.36, 0.16]},  # c out of range
        _goal('diffusion', 8, '/etc/passwd'),                             # not allowed ...
        _goal('diffusion', 8, '/no/such/folder/prior.pt'),                # ... exists or not
        _goal('diffusion', 8, str(two_mode_prior_file.parent / '..' / '..' / '..' / 'x.pt')),
        _goal('diffusion', 4, two_mode_prior_file, batch=4, steps=4),     # still serving
    ]
    before = _bags(graph)
    res = run_child('goals', {'goals': goals}, graph.env)['results']
    assert [r['error_code'] for r in res] == [R_INVALID_PRIOR] * 6 + [R_NONE], (res, graph.logs())
    assert all(r['aborted'] and r['bag_path'] == '' for r in res[:6])
    assert len({r['error_msg'] for r in res[3:6]}) == 1  # exists or not: one answer
    assert 'allowed folders' in res[3]['error_msg']
    assert 'no diffusion prior' in res[0]['error_msg'] and str(missing) in res[0]['error_msg']
    assert "'contain_shift'" in res[1]['error_msg']
    assert 'outside the range' in res[2]['error_msg']
    assert all(0 < len(r['error_msg']) <= 500 for r in res[:3])
    assert res[6]['calls_used'] == 4
    # only the served goal left a bag
    assert _bags(graph) - before == {res[6]['bag_path'].rsplit('/', 1)[-1]}


def test_sample_designs_equals_the_prior_in_process(graph, two_mode_prior_file, top5_prior_file,
                                                     tmp_path):
    from diffdesign_ros.diffusion.prior import Prior
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    args = {'percentile': 0.1, 'cfg_scale': 1.5, 'sampler': 'ddim', 'steps': 8, 'seed': 7}
    good = {'task': 'contain', 'n': 12, 'weights': str(two_mode_prior_file), **args}
    reqs = [
        good,
        good,                                                   # same seed: same designs
        {**good, 'seed': 8},
        {**good, 'sampler': '', 'steps': 0, 'n': 2},            # default: dpm2m, 12 steps
        {**good, 'sampler': 'dpm2m', 'steps': 6, 'n': 2},
        {**good, 'n': 0},
        {**good, 'n': 5000},
        {**good, 'percentile': 2.0},
        {**good, 'cfg_scale': float('nan')},
        {**good, 'cfg_scale': -1.0},
        {**good, 'steps': 1001},
        {**good, 'sampler': 'euler'},
        {**good, 'task': 'no_such_task'},
        {**good, 'goal': [5.0, 5.0]},                           # not a goal of the task
        {**good, 'weights': str(tmp_path / 'missing.pt')},
        {**good, 'task': 'contain_shift'},                      # prior of another task
        {**good, 'goal': [0.36, 0.16]},                         # outside the prior's range
        {**good, 'weights': str(top5_prior_file)},              # a percentile it never saw
        {**good, 'weights': '/etc/hostname'},                   # outside the allowed folders
        good,                                                   # still serving
    ]
    via = {'task': 'contain', 'n': 3, 'weights': str(two_mode_prior_file), **args}
    out = run_child('sample', {'requests': reqs, 'via_client': via}, graph.env)
    got = out['responses']
    assert [r['error_code'] for r in got] == [S_NONE] * 5 + [S_INVALID_REQUEST] * 7 + [
        S_UNKNOWN_TASK] * 2 + [S_INVALID_PRIOR] * 5 + [S_NONE], (got, graph.logs())
    assert 'allowed folders' in got[-2]['error_msg']
    assert all(0 < len(r['error_msg']) <= 500 for r in got[5:-1])
    assert all(r['error_msg'] == '' for r in got[:5] + got[-1:])
    assert "unknown sampler 'euler'" in got[11]['error_msg']
    assert 'percentile 0.1 is outside the cost percentiles' in got[-3]['error_msg']

    def designs(r) -> np.ndarray:
        d = r['designs']
        assert d['task']['name'] == 'contain' and d['dim'] == task.design_dim
        return np.reshape(d['data'], (d['batch_size'], d['dim']))

    prior = Prior.load(two_mode_prior_file)
    # Server and test process sample in float32 with their own torch threads: the same numbers
    # up to float32 rounding (a CI run differed by 2.7e-6), not bit for bit. Within one server
    # a repeated request is exact.
    tol = {'atol': 1e-5, 'rtol': 0}
    want = prior.sample(task, 12, **args)
    first = designs(got[0])
    assert first.shape == (12, task.design_dim)
    np.testing.assert_allclose(first, want, **tol)
    np.testing.assert_array_equal(designs(got[1]), first)       # repeats exactly
    np.testing.assert_array_equal(designs(got[-1]), first)
    assert not np.allclose(designs(got[2]), first)
    dpm12 = prior.sample(task, 2, **{**args, 'sampler': 'dpm2m', 'steps': 12})
    np.testing.assert_allclose(designs(got[3]), dpm12, **tol)
    dpm6 = prior.sample(task, 2, **{**args, 'sampler': 'dpm2m', 'steps': 6})
    np.testing.assert_allclose(designs(got[4]), dpm6, **tol)
    assert not np.allclose(dpm6, dpm12, **tol)
    assert 'no diffusion prior' in got[14]['error_msg']
    # the Python client function
    via_out = out['via_client']
    assert via_out['error_code'] == S_NONE
    # the server's compute time is a part of the client's round trip (a field that reported
    # another clock, or the two swapped, breaks it)
    assert 0 < via_out['seconds'] <= via_out['round_trip_seconds'], via_out
    np.testing.assert_allclose(via_out['designs'], prior.sample(task, 3, **args), **tol)


def test_scenes_sent_as_data_get_the_shipped_prior_of_their_family(graph):
    """A generated scene of each family, never trained on: its family's prior, over DDS."""
    from diffdesign_ros.diffusion.prior import load_prior_for
    from diffdesign_ros.physics.definitions import task_to_definition
    from diffdesign_ros.physics.scenes import CHAIN16, CHAIN16_SHIFT, draw_scenes

    scenes = [draw_scenes(1, seed=2718, fam=fam)[0] for fam in (CHAIN16, CHAIN16_SHIFT)]
    args = {'n': 4, 'sampler': 'ddim', 'steps': 8, 'seed': 3, 'cfg_scale': 2.0}
    reqs = [{'task': '', 'definition': task_to_definition(s), **args} for s in scenes]
    got = run_child('sample', {'requests': reqs}, graph.env)['responses']
    assert [r['error_code'] for r in got] == [S_NONE] * 2, (got, graph.logs())
    for r, scene in zip(got, scenes, strict=True):
        d = r['designs']
        assert d['dim'] == scene.design_dim  # 16 joint angles; 18 with the shift
        want = load_prior_for('', scene).sample(scene, 4, **{k: v for k, v in args.items()
                                                             if k != 'n'})
        np.testing.assert_allclose(np.reshape(d['data'], (4, d['dim'])), want, atol=1e-5,
                                   rtol=0)


def test_bootstrap_gives_a_new_scene_a_prior_that_is_served_without_a_restart(
        install_prefix, tmp_path):
    """An unknown scene: INVALID_PRIOR, `diffdesign bootstrap`, then served by the same server.

    Bootstrap runs goals over the graph, trains a prior and writes a version to prior_dir.
    """
    import subprocess
    import sys

    from rosutil import ROOT

    from diffdesign_ros.diffusion.versions import latest_version

    scene = {'name': 'boot_scene', 'fluid_boxes': [[0.2, 0.3, 0.55, 0.65]],
             'reward_boxes': [[0.6, 0.8, 0.0, 0.2]], 'sigma': 0.1,
             'tool': {'kind': 'chain', 'n_tools': 1, 'segments': 6, 'length': 0.6,
                      'anchor': [0.15, 0.4]},
             'obstacles': [{'name': 'wall', 'points': [[0.5, 0.0], [0.5, 0.1]]}],
             'simulation': {'frames': 20}}
    path = tmp_path / 'scene.json'
    path.write_text(json.dumps(scene))
    priors = tmp_path / 'priors'
    g = Graph(tmp_path / 'g', run_domain(3), design_server=['-p', f'prior_dir:={priors}'],
              simulator=['-p', 'publish_states:=false'])
    g.graph.start()
    try:
        goal = {'task': '', 'definition': json.dumps(scene), 'method': 'diffusion_ps',
                'budget': 16, 'options_json': '{"particles": 8, "steps": 4}'}
        before = run_child('goals', {'goals': [goal]}, g.env)['results'][0]
        assert before['error_code'] == R_INVALID_PRIOR, before
        assert 'train prior' in before['error_msg'] and not before['bag_path']
        proc = subprocess.run(
            [sys.executable, '-m', 'diffdesign_ros.cli', 'bootstrap', '--task-file', str(path),
             '--runs', '2', '--budget', '16', '--options', '{"population": 8}', '--steps',
             '200', '--prior-dir', str(priors), '--json', '--quiet'],
            env=g.env, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:] + g.logs()
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        assert out['runs'] == 2 and out['calls'] == 32 and out['version'] == 1
        assert all(read_run(b).method == 'cmaes' for b in out['bags'])
        assert latest_version(priors, 'boot_scene').path == Path(out['weights'])
        after = run_child('goals', {'goals': [goal]}, g.env)['results'][0]
        assert after['error_code'] == R_NONE and after['calls_used'] == 16, (after, g.logs())
        assert json.loads(read_run(after['bag_path']).options_json)['weights'] == out['weights']
    finally:
        codes = g.graph.stop()
    assert all(c == 0 for c in codes.values()), f'unclean exit {codes}\n{g.logs()}'
