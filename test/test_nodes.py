"""The node graph over real DDS: simulator, evaluator and design_server as separate processes.

Every process runs on this test run's own ROS_DOMAIN_ID with discovery on the local host.
Clients are child processes too (test/ros_child.py); the pytest process reads the bags.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosutil import ROOT, dds_env, run_domain

from diffdesign_ros.bags import read_run
from diffdesign_ros.bags.typestore import build_typestore
from diffdesign_ros.nodes.launcher import NodeGraph

CHILD = ROOT / 'test' / 'ros_child.py'
RESULT_MARK = '__RESULT__ '
# Optimize.Result / Evaluate.Response error codes (msg_defs/), checked in test_interfaces.
R_NONE, R_UNKNOWN_TASK, R_UNKNOWN_METHOD, R_INVALID_BUDGET, R_INVALID_OPTIONS = 0, 1, 2, 3, 4
R_CANCELED = 6
E_NONE, E_UNKNOWN_TASK, E_INVALID_DESIGN, E_INVALID_REQUEST = 0, 1, 2, 3


def _parse(stdout: str, stderr: str) -> dict:
    for line in reversed(stdout.splitlines()):
        if line.startswith(RESULT_MARK):
            return json.loads(line[len(RESULT_MARK):])
    raise AssertionError(f'child printed no result:\n{stdout[-4000:]}\n{stderr[-6000:]}')


def run_child(mode: str, payload: dict, env: dict, timeout: float = 600) -> dict:
    proc = subprocess.run([sys.executable, str(CHILD), mode], input=json.dumps(payload),
                          env=env, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (
        f'{mode} child failed:\n{proc.stdout[-4000:]}{proc.stderr[-8000:]}')
    return _parse(proc.stdout, proc.stderr)


class Graph:
    """A NodeGraph with its environment, bag folder and logs under a tmp dir."""

    def __init__(self, tmp: Path, domain: int, simulators: int = 1, **ros_args) -> None:
        """Configure (not start) the graph; ``ros_args``: extra --ros-args per node."""
        self.tmp = tmp
        self.env = dds_env(tmp, domain)
        self.bags = tmp / 'bags'
        ds = ['-p', f'bag_dir:={self.bags}', *ros_args.pop('design_server', [])]
        extra = {'design_server': ds, **ros_args}
        self.graph = NodeGraph(log_dir=tmp / 'logs', echo=False, env=self.env, cwd=tmp,
                               extra_ros_args=extra, simulators=simulators)

    def logs(self) -> str:
        """Return the tails of the node logs (for assertion messages)."""
        return '\n'.join(f'--- {p.name}\n{p.read_text()[-3000:]}'
                         for p in sorted((self.tmp / 'logs').glob('*.log')))


@pytest.fixture(scope='module')
def graph(install_prefix, tmp_path_factory):
    """Bring the three nodes up for the module (ground truth; evaluator calls simulator)."""
    g = Graph(tmp_path_factory.mktemp('graph'), run_domain(0))
    g.graph.start()
    yield g
    codes = g.graph.stop()
    assert all(c == 0 for c in codes.values()), f'unclean exit {codes}\n{g.logs()}'


def _flat_energy(task_name: str = 'contain') -> float:
    from diffdesign_ros.physics.simulator import GroundTruthSimulator
    from diffdesign_ros.physics.tasks import load_task

    task = load_task(task_name)
    return float(GroundTruthSimulator().energy(task, task.flat_design(1))[0])


def test_cem_over_dds_beats_flat_and_bag_equals_published(graph):
    """CEM on Contain from the flat tool, 256 calls, three processes over DDS."""
    out = run_child('optimize', {'task': 'contain', 'method': 'cem', 'budget': 256,
                                 'seed': 3, 'options': {'init': 'flat'}}, graph.env)
    res = out['result']
    assert res['status'] == 'succeeded' and res['error_code'] == R_NONE, (res, graph.logs())
    assert res['calls_used'] == 256
    assert res['best_energy'] < _flat_energy(), res['best_energy']
    assert [f['calls_used'] for f in res['feedback']] == list(range(16, 257, 16))

    log = read_run(res['bag_path'])
    assert log.complete and log.method == 'cem' and log.budget == 256 and log.task == 'contain'
    assert len(log.iterations) == res['iterations'] == 16
    assert log.result['best_energy'] == res['best_energy']
    np.testing.assert_array_equal(log.result['best_design'], res['best_design'])
    pub_c, pub_e = out['published']['candidates'], out['published']['energies']
    assert len(pub_c) == len(pub_e) == len(log.iterations)  # one of each per iteration
    for it, c, e in zip(log.iterations, pub_c, pub_e, strict=True):
        assert c['iteration'] == e['iteration'] == it.iteration
        assert c['run_id'] == e['run_id'] == log.run_id
        np.testing.assert_array_equal(np.reshape(c['data'], (c['batch_size'], c['dim'])),
                                      it.designs)
        np.testing.assert_array_equal(e['energies'], it.energies)
        assert e['simulator_calls'] == it.simulator_calls == len(it.energies)
        stamp = c['header']['stamp']
        assert stamp['sec'] * 10**9 + stamp['nanosec'] == it.stamp_ns
    assert min(float(it.energies.min()) for it in log.iterations) == res['best_energy']
    # it learned: the last population as a whole beats the first population's best design
    # (measured in process on this goal: -0.342 against -0.154; a CEM that never moves its
    # mean gets -0.107, more samples around the flat tool, and fails here)
    assert res['best_energy'] < float(log.iterations[0].energies.min())
    assert log.iterations[-1].energies.mean() < float(log.iterations[0].energies.min())
    # the recorded type hashes are the ones rclpy reports for the live publisher
    meta = (Path(res['bag_path']) / 'metadata.yaml').read_text()
    assert out['candidate_hashes'] == [build_typestore().hash_rihs01(
        'diffdesign_msgs/msg/DesignBatch')]
    assert out['candidate_hashes'][0] in meta


def test_bad_requests_get_error_codes_and_nodes_keep_serving(graph):
    d = 16
    good = {'task': 'contain', 'batch_size': 1, 'dim': d, 'data': [0.0] * d}
    reqs = [
        {**good, 'task': 'no_such_task'},
        {**good, 'dim': d - 1, 'data': [0.0] * (d - 1)},                  # wrong length
        {**good, 'data': [float('nan')] + [0.0] * (d - 1)},                 # NaN
        {**good, 'data': [5.0] + [0.0] * (d - 1)},                          # out of bounds
        {**good, 'batch_size': 0, 'data': []},                              # empty batch
        {**good, 'batch_size': 2},                                          # sizes disagree
        {**good, 'backend': 'quantum'},                                     # unknown backend
        {**good, 'backend': 'quantum', 'want_gradient': True},              # ... with gradient
        {**good, 'want_gradient': True, 'data': [float('nan')] + [0.0] * (d - 1)},  # NaN, grad
        good,                                                               # still serving
    ]
    got = run_child('evaluate', {'requests': reqs}, graph.env)['responses']
    codes = [r['error_code'] for r in got]
    assert codes == [E_UNKNOWN_TASK, E_INVALID_DESIGN, E_INVALID_DESIGN, E_INVALID_DESIGN,
                     E_INVALID_DESIGN, E_INVALID_DESIGN, E_INVALID_REQUEST, E_INVALID_REQUEST,
                     E_INVALID_DESIGN, E_NONE], got
    assert all(r['error_msg'] for r in got[:-1])
    assert 'design length 15' in got[1]['error_msg'] and 'NaN' in got[2]['error_msg']
    assert len(got[-1]['energies']) == 1 and got[-1]['simulator_calls'] == 1

    goals = [
        {'task': 'no_such_task'},
        {'method': 'gradient_descent_by_hand'},
        {'budget': 0},
        {'budget': 10**8},
        {'options_json': '{"population": "many"}'},
        {'options_json': 'not json'},
        {'options_json': '{"no_such_option": 1}'},
        {'task': 'contain', 'goal': [5.0, 5.0]},
        {'method': 'random', 'budget': 4, 'options_json': '{"batch": 4}'},  # still serving
    ]
    res = run_child('goals', {'goals': goals}, graph.env)['results']
    assert [r['error_code'] for r in res] == [
        R_UNKNOWN_TASK, R_UNKNOWN_METHOD, R_INVALID_BUDGET, R_INVALID_BUDGET,
        R_INVALID_OPTIONS, R_INVALID_OPTIONS, R_INVALID_OPTIONS, R_UNKNOWN_TASK, R_NONE], res
    assert all(r['aborted'] and r['error_msg'] for r in res[:-1])
    assert res[-1]['calls_used'] == 4 and res[-1]['bag_path']


SCENE = {  # a scene no table holds: 20 frames, a wall, an 8-segment tool
    'name': 'dds_scene', 'fluid_boxes': [[0.2, 0.3, 0.55, 0.65]],
    'reward_boxes': [[0.7, 0.8, 0.05, 0.15]], 'sigma': 0.1, 'shift': False,
    'tool': {'kind': 'chain', 'n_tools': 1, 'segments': 8, 'length': 0.6, 'anchor': [0.15, 0.4]},
    'obstacles': [{'name': 'wall', 'points': [[0.55, 0.0], [0.55, 0.2]]}],
    'simulation': {'frames': 20}}
R_INVALID_PRIOR = 8


def _malformed_definitions() -> list[str]:
    """Missing fields, NaN, huge counts, a degenerate polygon, a tool outside, no mapping."""
    import copy

    def mut(f):
        d = copy.deepcopy(SCENE)
        f(d)
        return json.dumps(d)
    return [
        mut(lambda d: d.pop('reward_boxes')),
        json.dumps(SCENE).replace('"sigma": 0.1', '"sigma": NaN'),
        mut(lambda d: d['tool'].update(segments=10**9)),
        mut(lambda d: d['simulation'].update(frames=10**7, particles_per_box_side=10**4)),
        mut(lambda d: d['obstacles'][0].update(points=[[0.5, 0.1], [0.5, 0.1], [0.5, 0.1]])),
        mut(lambda d: d['tool'].update(anchor=[0.95, 0.4])),
        mut(lambda d: d.update(name='contain')),  # a table name with other content
        '{"name": "dds_scene", "fluid_boxes": [', '[1, 2, 3]', 'x' * 40000,
    ]


def test_a_scene_sent_as_data_runs_over_dds_and_its_bag_rebuilds_it(graph):
    """A definition the nodes never saw: evaluated, optimised, recorded, rebuilt.

    Malformed ones get UNKNOWN_TASK with a message, leave no bag and the nodes serving.
    """
    from diffdesign_ros.physics.definitions import task_from_definition
    from diffdesign_ros.physics.simulator import GroundTruthSimulator

    text = json.dumps(SCENE)
    task = task_from_definition(text)
    designs = task.random_design(2, seed=5)
    bad = _malformed_definitions()
    base = {'task': '', 'batch_size': 2, 'dim': 8, 'data': designs.reshape(-1).tolist()}
    reqs = [{**base, 'definition': text}] + [{**base, 'definition': b} for b in bad]
    got = run_child('evaluate', {'requests': reqs}, graph.env)['responses']
    assert [r['error_code'] for r in got] == [E_NONE] + [E_UNKNOWN_TASK] * len(bad), got
    np.testing.assert_allclose(got[0]['energies'], GroundTruthSimulator().energy(task, designs),
                               rtol=0, atol=1e-12)
    assert all(r['error_msg'] for r in got[1:])
    assert 'tool.segments' in got[3]['error_msg'] and 'zero length' in got[5]['error_msg']

    goals = [{'task': '', 'definition': text, 'method': 'cem', 'budget': 16, 'seed': 2,
              'options_json': '{"population": 8, "init": "flat"}'}]
    goals += [{'task': '', 'definition': b, 'method': 'cem', 'budget': 8} for b in bad]
    goals += [{'task': '', 'definition': text, 'method': 'diffusion_ps', 'budget': 16},
              {'method': 'random', 'budget': 4, 'options_json': '{"batch": 4}'}]
    bags_before = set(graph.bags.iterdir()) if graph.bags.is_dir() else set()
    res = run_child('goals', {'goals': goals}, graph.env)['results']
    codes = [r['error_code'] for r in res]
    assert len(set(graph.bags.iterdir()) - bags_before) == 2  # the two runs that ran
    assert codes == [R_NONE] + [R_UNKNOWN_TASK] * len(bad) + [R_INVALID_PRIOR, R_NONE], res
    assert all(r['error_msg'] and not r['bag_path'] for r in res[1:-1])
    assert 'dds_scene' in res[-2]['error_msg'], res[-2]['error_msg']
    log = read_run(res[0]['bag_path'])
    assert log.complete and log.task == 'dds_scene' and log.budget == 16
    assert log.task_object() == task
    assert min(float(it.energies.min()) for it in log.iterations) == res[0]['best_energy']


def test_evaluator_topic_interface(graph):
    """Candidate designs in on /evaluator/designs, their energies out on /evaluator/energies."""
    from diffdesign_ros.physics.simulator import GroundTruthSimulator
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    designs = task.random_design(2, seed=5)
    out = run_child('topic_evaluate', {'task': 'contain', 'run_id': 'topic-run', 'iteration': 7,
                                       'batch_size': 2, 'dim': task.design_dim,
                                       'data': designs.reshape(-1).tolist()}, graph.env)
    reply = out['reply']
    assert reply['run_id'] == 'topic-run' and reply['iteration'] == 7
    assert reply['simulator_calls'] == 2 and reply['task']['name'] == 'contain'
    np.testing.assert_array_equal(reply['energies'], GroundTruthSimulator().energy(task, designs))


def test_concurrent_goals_all_finish(graph):
    goals = [{'method': 'random', 'budget': 24, 'seed': s, 'options_json': '{"batch": 8}'}
             for s in range(3)]
    goals.append({'method': 'cem', 'budget': 16, 'options_json': '{"population": 8}'})
    res = run_child('goals', {'goals': goals}, graph.env)['results']
    assert [r['error_code'] for r in res] == [R_NONE] * 4, res
    assert [r['calls_used'] for r in res] == [24, 24, 24, 16]
    assert len({r['bag_path'] for r in res}) == 4  # one bag each
    for r in res:
        assert read_run(r['bag_path']).complete


@pytest.mark.parametrize('method', ['cem', 'cmaes'])
def test_cancel_ends_within_one_iteration_and_is_recorded(graph, method):
    out = run_child('optimize', {'task': 'contain', 'method': method, 'budget': 2000,
                                 'options': {'population': 8}, 'cancel_after': 2}, graph.env)
    res = out['result']
    assert res['status'] == 'canceled' and res['error_code'] == R_CANCELED, res
    # cancelled after the 2nd feedback: the 3rd iteration may have been in flight, no more
    assert 2 <= res['iterations'] <= 3 and res['calls_used'] == 8 * res['iterations']
    log = read_run(res['bag_path'])
    assert log.complete and log.result['error_code'] == R_CANCELED
    assert len(log.iterations) == res['iterations']


@pytest.mark.parametrize('method, options, sizes', [
    ('cmaes', {'population': 8}, [8, 8, 4]),
    ('bo', {'init_points': 8, 'batch': 8}, [8, 8, 4]),
])
def test_peers_over_dds_spend_the_budget_repeat_under_a_seed_and_refuse_bad_options(
        graph, method, options, sizes):
    """CMA-ES and BO through the Optimize action: exact budget, seeded, INVALID_OPTIONS."""
    good = {'task': 'contain', 'method': method, 'budget': 20, 'seed': 4,
            'options_json': json.dumps(options)}
    goals = [good, good, {**good, 'seed': 5},
             {**good, 'options_json': json.dumps({**options, 'init': 'centre'})}]
    res = run_child('goals', {'goals': goals}, graph.env)['results']
    assert [r['error_code'] for r in res] == [R_NONE] * 3 + [R_INVALID_OPTIONS], res
    assert [r['calls_used'] for r in res[:3]] == [20] * 3
    assert res[0]['best_design'] == res[1]['best_design'] != res[2]['best_design']
    assert res[3]['aborted'] and "init must be 'flat' or 'random'" in res[3]['error_msg']
    assert res[3]['calls_used'] == 0 and not res[3]['bag_path']  # refused before any call
    log = read_run(res[0]['bag_path'])
    assert log.complete and log.method == method and log.budget == 20
    assert [len(it.energies) for it in log.iterations] == sizes


def test_every_frame_is_returned_only_for_small_batches(graph):
    """``return_frames`` for more than ``max_frames_batch`` designs is refused, not simulated."""
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    out = run_child('simulate', {'task': 'contain', 'batch_size': 17, 'dim': task.design_dim,
                                 'data': task.flat_design(17).reshape(-1).tolist()}, graph.env)
    assert out['error_code'] == 3  # INVALID_REQUEST
    assert 'exceeds max_frames_batch 16' in out['error_msg']


def test_simulator_publishes_states_for_rviz(graph):
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    designs = np.concatenate([task.flat_design(1), task.random_design(1, seed=2)])
    out = run_child('simulate', {'task': 'contain', 'batch_size': 2, 'dim': task.design_dim,
                                 'data': designs.reshape(-1).tolist()}, graph.env)
    assert out['error_code'] == 0, out['error_msg']
    n = out['n_particles']
    assert n == len(task.initial_positions())
    assert out['final_len'] == 2 * n * 2
    assert out['n_frames'] == task.sim.frames + 1
    assert out['frames_len'] == 2 * out['n_frames'] * n * 2
    assert out['cloud_fields'] == ['x', 'y', 'z', 'design'] and out['cloud_width'] == 2 * n
    assert out['cloud_frame'] == 'world' and out['clouds'] >= 2
    assert {'tool', 'goal_region', 'goal_points'} <= set(out['marker_namespaces'])
    # the last cloud is the final state: design d shifted by d * design_spacing in x
    pts = np.frombuffer(bytes.fromhex(out['cloud_data']), np.float32).reshape(2, n, 4)
    final = np.asarray(out['final_positions'], np.float32).reshape(2, n, 2)
    np.testing.assert_allclose(pts[1, :, 0] - 1.1, final[1, :, 0], atol=1e-6)
    np.testing.assert_array_equal(pts[..., 1], final[..., 1])
    np.testing.assert_array_equal(pts[:, 0, 3], [0.0, 1.0])


def test_gradients_over_dds_equal_in_process_and_adam_runs_on_them(graph):
    """The learned backend over DDS; Evaluate gradients of both backends; Adam over DDS."""
    from diffdesign_ros.learned import LearnedSimulator
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    x = task.random_design(1, seed=4)
    out = run_child('simulate', {'task': 'contain', 'backend': 'learned', 'batch_size': 1,
                                 'dim': task.design_dim, 'data': x.reshape(-1).tolist()},
                    graph.env)
    assert out['error_code'] == 0, out['error_msg']
    np.testing.assert_allclose(out['energies'], LearnedSimulator().energy(task, x), atol=1e-6)

    # Evaluate's gradients over DDS are energy_and_grad's in process, row-major B x D
    xs = task.random_design(2, seed=5)
    req = {'task': 'contain', 'backend': 'learned', 'want_gradient': True, 'batch_size': 2,
           'dim': task.design_dim, 'data': xs.reshape(-1).tolist()}
    (got,) = run_child('evaluate', {'requests': [req]}, graph.env)['responses']
    assert got['error_code'] == E_NONE, got['error_msg']
    e, g = LearnedSimulator().energy_and_grad(task, xs)
    np.testing.assert_allclose(got['energies'], e, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.reshape(got['gradients'], xs.shape), g, rtol=1e-4, atol=1e-6)
    assert np.abs(g).max() > 0 and got['simulator_calls'] == 2

    # and the ground truth's exact gradients, through its differentiable MPM
    from diffdesign_ros.physics.simulator import GroundTruthSimulator

    (gt,) = run_child('evaluate', {'requests': [{**req, 'backend': 'ground_truth'}]},
                      graph.env)['responses']
    assert gt['error_code'] == E_NONE, gt['error_msg']
    e, g = GroundTruthSimulator().energy_and_grad(task, xs)
    np.testing.assert_allclose(gt['energies'], e, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.reshape(gt['gradients'], xs.shape), g, rtol=1e-5, atol=1e-7)

    # Adam over DDS on the ground truth's exact gradients (the learned ones are checked above)
    goals = [{'method': 'adam', 'budget': 4, 'seed': 1, 'backend': 'ground_truth',
              'options_json': '{"batch": 2, "lr": 0.05}'}]
    res = run_child('goals', {'goals': goals}, graph.env)['results'][0]
    assert res['error_code'] == R_NONE, res
    assert res['calls_used'] == res['gradient_calls'] == 4 and res['iterations'] == 2
    log = read_run(res['bag_path'])
    assert log.backend == 'ground_truth' and log.method == 'adam'
    assert [it.gradient_calls for it in log.iterations] == [2, 2]
    # the second batch is the first after one projected Adam step: it moved
    assert not np.array_equal(log.iterations[0].designs, log.iterations[1].designs)


def test_command_line_parameters_override_the_shipped_params_file(install_prefix, tmp_path):
    """`ros2 run diffdesign_ros design_server --ros-args -p bag_dir:=...` is obeyed."""
    from diffdesign_ros.nodes.common import ros_args_with_defaults

    shipped = ROOT / 'config' / 'nodes.yaml'
    assert ros_args_with_defaults(['x', '--ros-args', '-p', 'a:=1'], shipped) == [
        'x', '--ros-args', '--params-file', str(shipped), '-p', 'a:=1']
    assert ros_args_with_defaults(['x'], shipped) == ['x', '--ros-args', '--params-file',
                                                     str(shipped)]
    own = ['x', '--ros-args', '--params-file', 'mine.yaml']
    assert ros_args_with_defaults(own, shipped) == own  # the caller's file replaces ours
    env = dds_env(tmp_path, run_domain(5))  # a lone node: it talks to nobody
    argv = ['design_server', '--ros-args', '-p', 'bag_dir:=/from/the/command/line']
    got = run_child('params', {'node': 'design_server', 'argv': argv}, env, timeout=120)
    assert got['bag_dir'] == '/from/the/command/line'
    assert got['evaluate_service'] == 'evaluate' and got['max_budget'] == 100000  # shipped
    plain = run_child('params', {'node': 'design_server', 'argv': ['design_server']}, env,
                      timeout=120)
    assert plain['bag_dir'] == 'bags'


def test_sigkill_of_design_server_leaves_every_completed_iteration(install_prefix, tmp_path):
    g = Graph(tmp_path, run_domain(1), evaluator=['-p', 'mode:=in_process'])
    g.graph.start()
    client = None
    try:
        payload = {'task': 'contain', 'method': 'cem', 'budget': 5000,
                   'options': {'population': 4}}
        client = subprocess.Popen([sys.executable, str(CHILD), 'optimize'], env=g.env,
                                  cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True)
        client.stdin.write(json.dumps(payload))
        client.stdin.close()
        seen = []
        deadline = time.monotonic() + 240
        while len(seen) < 3 and time.monotonic() < deadline:
            line = client.stdout.readline()
            if not line:
                break
            if line.startswith('FEEDBACK '):
                seen.append(json.loads(line[len('FEEDBACK '):]))
        assert len(seen) >= 3, f'no feedback from the run\n{g.logs()}'
        os.kill(g.graph.procs['design_server'].pid, signal.SIGKILL)
        g.graph.procs['design_server'].wait(timeout=30)
    finally:
        if client is not None:
            client.kill()
            client.wait()
        g.graph.stop(grace=20)
    bags = list(g.bags.iterdir())
    assert len(bags) == 1
    log = read_run(bags[0])
    assert not log.complete  # killed: no result
    assert len(log.iterations) >= len(seen) >= 3
    for k, it in enumerate(log.iterations):
        assert it.iteration == k and it.designs.shape == (4, 16) and it.energies.shape == (4,)
    for fb in seen:  # what the client saw is in the bag
        it = log.iterations[fb['iteration'] - 1]
        assert fb['calls_used'] == 4 * fb['iteration']
        assert fb['mean_energy'] == pytest.approx(float(it.energies.mean()), abs=1e-12)
    # the second reader: mcap + mcap-ros2-support decode every file the metadata lists
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from diffdesign_ros.bags.recorder import DESIGNS_TYPE

    decoded = []
    for name in _metadata_files(bags[0]):
        with open(bags[0] / name, 'rb') as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            decoded += [(s.name, m) for s, _c, _m, m in reader.iter_decoded_messages()]
    batches = [m for name, m in decoded if name == DESIGNS_TYPE]
    assert [b.iteration for b in batches] == list(range(len(log.iterations)))
    np.testing.assert_array_equal(np.reshape(batches[-1].data, (4, 16)),
                                  log.iterations[-1].designs)


def _metadata_files(bag: Path) -> list[str]:
    import yaml

    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())
    return meta['rosbag2_bagfile_information']['relative_file_paths']


def _procs_in(cwd: Path) -> list[int]:
    """PIDs of processes whose working directory is ``cwd``."""
    pids = []
    for p in Path('/proc').iterdir():
        if p.name.isdigit():
            try:
                if Path(os.readlink(p / 'cwd')) == cwd:
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def _wait_gone(cwd: Path, timeout: float) -> list[int]:
    deadline = time.monotonic() + timeout
    while _procs_in(cwd) and time.monotonic() < deadline:
        time.sleep(0.2)
    return _procs_in(cwd)


def test_optimize_up_brings_the_graph_up_and_down_with_no_orphans(install_prefix, tmp_path):
    """`diffdesign optimize --up` from a process without the ROS environment (re-executes)."""
    env = dds_env(tmp_path, run_domain(4))
    proc = subprocess.run(
        [sys.executable, '-m', 'diffdesign_ros.cli', 'optimize', '--up', '--task', 'contain',
         '--method', 'random', '--budget', '8', '--options', '{"batch": 8}', '--json',
         '--quiet', '--log-dir', str(tmp_path / 'logs'), '--vs', 'cmaes', '--vs-options',
         '{"population": 4}'],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    both = json.loads(proc.stdout.strip().splitlines()[-1])
    res, vs = both['method'], both['vs']  # the method, then the --vs method at its budget
    assert res['error_code'] == vs['error_code'] == 0 and res['calls_used'] == 8
    assert vs['calls_used'] == 8 and vs['iterations'] == 2  # population 4
    assert read_run(vs['bag_path']).method == 'cmaes'
    assert Path(res['bag_path']).parent == tmp_path / 'bags'
    assert _wait_gone(tmp_path, 30) == []  # every node stopped; none orphaned
    assert len(list((tmp_path / 'bags').iterdir())) == 2  # one design server served both
    bad = subprocess.run(  # a --vs method that does not exist: refused before anything runs
        [sys.executable, '-m', 'diffdesign_ros.cli', 'optimize', '--up', '--task', 'contain',
         '--vs', 'annealing'], env=env, cwd=tmp_path, capture_output=True, text=True,
        timeout=300)
    assert bad.returncode == 2 and "unknown method 'annealing'" in bad.stderr, bad.stderr
    assert len(list((tmp_path / 'bags').iterdir())) == 2


def test_nodes_stop_when_the_launcher_is_killed(install_prefix, tmp_path):
    env = dds_env(tmp_path, run_domain(5))
    up = subprocess.Popen([sys.executable, '-m', 'diffdesign_ros.cli', 'up', '--log-dir',
                           str(tmp_path / 'logs')], env=env, cwd=tmp_path,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    logs = tmp_path / 'logs'
    while time.monotonic() < deadline and not all(
            (logs / f'{n}.log').is_file() and 'ready' in (logs / f'{n}.log').read_text()
            for n in ('simulator', 'evaluator', 'design_server')):
        time.sleep(0.3)
    assert len(_procs_in(tmp_path)) == 4  # launcher + three nodes
    up.kill()
    up.wait()
    assert _wait_gone(tmp_path, 60) == []
