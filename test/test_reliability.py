"""Reliability over real DDS: load above every thread count, nodes killed mid-run, bad goals.

One graph for the module: two simulator processes (a pool), the evaluator and a design server
that runs at most 12 goals at once. The kill tests come last and restart what they kill.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from rosutil import ROOT, run_domain
from test_nodes import CHILD, Graph, _parse, run_child

from diffdesign_ros.bags import read_run

MAX_GOALS = 12
R_NONE, R_UNKNOWN_TASK, R_INVALID_OPTIONS, R_SIMULATION_FAILED = 0, 1, 4, 5
R_CANCELED, R_BUSY = 6, 9
DESIGN_SERVER_THREADS, EVALUATOR_THREADS = 16, 8  # run_node(threads=...) of the nodes


SHARD, SIM_MAX_BATCH = 8, 32  # evaluator shard_size, simulator max_batch (both -p)


@pytest.fixture(scope='module')
def pool_graph(install_prefix, tmp_path_factory):
    """Two simulators, the evaluator, a design server limited to MAX_GOALS goals.

    The limit comes from a params file of our own (the shipped one, edited); the evaluator's
    shard size and the simulators' max_batch from ``-p`` on the command line.
    """
    tmp = tmp_path_factory.mktemp('pool_graph')
    shipped = (ROOT / 'config' / 'nodes.yaml').read_text()
    assert 'max_concurrent_goals: 64 ' in shipped
    params = tmp / 'nodes.yaml'
    params.write_text(shipped.replace('max_concurrent_goals: 64 ',
                                      f'max_concurrent_goals: {MAX_GOALS} '))
    g = Graph(tmp, run_domain(3), simulators=2,
              evaluator=['-p', f'shard_size:={SHARD}'],
              simulator=['-p', 'publish_states:=false', '-p', f'max_batch:={SIM_MAX_BATCH}'])
    g.graph.params_file = params
    g.graph.start()
    wait_for_log(g, 'evaluator', 'simulator /simulator_2/simulate joined the pool', 120)
    wait_for_log(g, 'evaluator', 'simulator /simulate joined the pool', 120)
    yield g
    codes = g.graph.stop()
    assert all(c == 0 for c in codes.values()), f'unclean exit {codes}\n{g.logs()}'


def log_of(g: Graph, name: str) -> str:
    path = g.tmp / 'logs' / f'{name}.log'
    return path.read_text() if path.is_file() else ''


def wait_for_log(g: Graph, name: str, text: str, timeout: float, count: int = 1) -> None:
    deadline = time.monotonic() + timeout
    while log_of(g, name).count(text) < count:
        assert time.monotonic() < deadline, f'{name} never logged {text!r}\n{g.logs()}'
        assert not g.graph.dead() or name not in g.graph.dead(), g.logs()
        time.sleep(0.2)


def start_optimize(payload: dict, env: dict) -> subprocess.Popen:
    """Start a client child that sends one goal and prints its feedback as it comes."""
    proc = subprocess.Popen([sys.executable, str(CHILD), 'optimize'], env=env, cwd=ROOT,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdin.write(json.dumps(payload))
    proc.stdin.close()
    proc.stdin = None  # communicate() must not flush it again
    return proc


def wait_feedback(proc: subprocess.Popen, n: int, timeout: float = 240) -> list[str]:
    """Read the child's lines until its n-th feedback; return the lines read."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while sum(ln.startswith('FEEDBACK ') for ln in lines) < n:
        assert time.monotonic() < deadline, f'no feedback: {lines}'
        line = proc.stdout.readline()
        assert line, f'the client ended before feedback {n}: {lines}\n{proc.stderr.read()}'
        lines.append(line)
    return lines


def finish(proc: subprocess.Popen, lines: list[str], timeout: float = 240) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f'client failed:\n{out[-3000:]}\n{err[-6000:]}'
    return _parse(''.join(lines) + out, err)['result']


def rss_kib(pid: int) -> int:
    for line in open(f'/proc/{pid}/status'):
        if line.startswith('VmRSS:'):
            return int(line.split()[1])
    raise AssertionError(f'no VmRSS for {pid}')


def test_goals_beyond_every_thread_count_all_run_or_are_refused_busy_at_once(pool_graph):
    """More goals than executor threads of any node: none waits on a timeout."""
    n = 20
    assert n > DESIGN_SERVER_THREADS > EVALUATOR_THREADS and n > MAX_GOALS
    goals = [{'method': 'cem', 'budget': 4, 'seed': s, 'options_json': '{"population": 2}'}
             for s in range(n)]
    res = run_child('goals', {'goals': goals, 'timeout': 300}, pool_graph.env,
                    timeout=400)['results']
    ok = [r for r in res if r['error_code'] == R_NONE]
    busy = [r for r in res if r['error_code'] == R_BUSY]
    assert len(ok) + len(busy) == n, [(r['error_code'], r['error_msg']) for r in res]
    assert len(ok) >= MAX_GOALS and busy, (len(ok), len(busy))
    assert all(r['calls_used'] == 4 and not r['aborted'] for r in ok)
    assert all(r['aborted'] and r['calls_used'] == 0 and not r['bag_path']
               and f'{MAX_GOALS} goals are running' in r['error_msg'] for r in busy)
    assert len({r['bag_path'] for r in ok}) == len(ok)
    logs = [read_run(r['bag_path']) for r in ok]
    assert all(log.complete for log in logs)
    # They ran at the same time: the most runs in flight at one instant (first candidate
    # batch to the end of the last evaluation) is far above the 1 of a serial server.
    spans = [(log.iterations[0].stamp_ns,
              log.iterations[-1].stamp_ns + int(log.iterations[-1].compute_seconds * 1e9))
             for log in logs]
    in_flight = max(sum(a <= t < b for a, b in spans) for t, _ in spans)
    assert in_flight >= 4, spans
    # both simulators of the pool did work
    for name in ('simulator', 'simulator_2'):
        assert 'simulated' in log_of(pool_graph, name), pool_graph.logs()


def test_the_real_nodes_obey_their_command_line_parameters(pool_graph):
    """shard_size (evaluator) and max_batch (simulator) given with -p, not their defaults."""
    sizes = [int(line.split('simulated ')[1].split()[0])
             for name in ('simulator', 'simulator_2')
             for line in log_of(pool_graph, name).splitlines() if 'simulated ' in line]
    assert sizes and max(sizes) <= SHARD, sizes
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    x = task.random_design(SIM_MAX_BATCH + 1, seed=0)
    out = run_child('simulate', {'task': 'contain', 'batch_size': len(x),
                                 'dim': task.design_dim, 'data': x.reshape(-1).tolist()},
                    pool_graph.env)
    assert out['error_code'] == 3 and f'max_batch {SIM_MAX_BATCH}' in out['error_msg'], out


def test_goals_refused_up_front_by_the_table_of_checks(pool_graph):
    """Each check of the design server's table answers with its code; none leaves a bag."""
    before = set(pool_graph.bags.iterdir()) if pool_graph.bags.is_dir() else set()
    nested = '{"a": ' * 1000 + '1' + '}' * 1000
    goals = [
        {'method': 'cem', 'backend': 'no_such_backend'},
        {'method': 'cem', 'options_json': '{"population": 300}'},  # over max_batch 256
        {'method': 'cem', 'options_json': '{"init": "bogus"}'},
        {'method': 'cem', 'options_json': nested},
        {'method': 'cem', 'options_json': json.dumps({'population': 'x' * 200_000})},
        {'method': 'random', 'options_json': '{"batch": 4096}'},
    ]
    res = run_child('goals', {'goals': goals}, pool_graph.env)['results']
    codes = [r['error_code'] for r in res]
    assert codes == [R_UNKNOWN_TASK] + [R_INVALID_OPTIONS] * 5, [
        (r['error_code'], r['error_msg'][:200]) for r in res]
    assert 'no_such_backend' in res[0]['error_msg']
    assert 'max_batch' in res[1]['error_msg'] and 'max_batch' in res[5]['error_msg']
    assert 'bogus' in res[2]['error_msg']
    assert all(len(r['error_msg']) <= 500 and r['aborted'] and r['calls_used'] == 0
               for r in res)
    after = set(pool_graph.bags.iterdir()) if pool_graph.bags.is_dir() else set()
    assert after == before  # refused before a run began: no bag
    # the services do not echo a huge input back either
    huge = 'x' * 100_000
    bad = {'task': huge, 'batch_size': 1, 'dim': 16, 'data': [0.0] * 16}
    (ev,) = run_child('evaluate', {'requests': [bad]}, pool_graph.env)['responses']
    sim = run_child('simulate', bad, pool_graph.env)
    for r in (ev, sim):
        assert r['error_code'] == 1 and 0 < len(r['error_msg']) <= 500, r['error_msg'][:80]


def simulated_designs(g: Graph) -> int:
    """Designs both simulators have rolled out so far (their ``simulated B design(s)`` lines)."""
    return sum(int(n) for name in ('simulator', 'simulator_2')
               for n in re.findall(r'simulated (\d+) design', log_of(g, name)))


def test_cancel_takes_effect_while_an_evaluation_is_pending(pool_graph):
    """Cancel right after the first iteration: the second iteration's evaluation is dropped.

    The simulators' logs show the evaluator's side: the second batch was dispatched (its 256
    designs are simulated in the end: the evaluation was in flight) and was still being
    simulated when the canceled result came back (the run did not wait for it), without a
    third batch. A batch takes 32 shards of 8 designs, a cancel one poll of the pending call.
    """
    g = pool_graph
    before = simulated_designs(g)
    proc = start_optimize({'task': 'contain', 'method': 'cem', 'budget': 2560,
                           'options': {'population': 256}, 'cancel_after': 1}, g.env)
    res = finish(proc, wait_feedback(proc, 1))
    at_result = simulated_designs(g) - before
    assert res['status'] == 'canceled' and res['error_code'] == R_CANCELED, res
    assert res['iterations'] == 1 and res['calls_used'] == 256, res
    log = read_run(res['bag_path'])
    assert log.complete and len(log.iterations) == 1
    assert log.result['error_code'] == R_CANCELED
    assert at_result < 512, at_result  # the answer did not wait for the second batch
    deadline = time.monotonic() + 120  # a hang guard: the shards finish in seconds
    while simulated_designs(g) - before < 512:
        assert time.monotonic() < deadline, (at_result, simulated_designs(g) - before)
        time.sleep(0.2)
    time.sleep(1.0)  # nothing more comes: a third batch would add 256
    assert simulated_designs(g) - before == 512, (at_result, g.logs())


#: Largest growth of a node's RSS per goal (Theil-Sen slope over the rounds after settling).
#: Measured without a leak: 4-88 KiB a goal, the design server's falling as its caches fill
#: (rclpy keeps finished goals' results for its result timeout); with a planted leak of
#: 512 KiB a goal the design server's slope is 477. One allocator step of a few MiB does not
#: move the median of the pairwise slopes.
MAX_KIB_PER_GOAL = 256
#: Rounds of 4 goals before the measured ones. Each goal ends with its best design's rollout,
#: 310 kB of frames through two DDS hops: the design server's receive buffers grow to the
#: number of such responses in flight, about 7 MB over the first 9 rounds of 4 goals, then
#: stay (measured; record_rollout off: flat from the start; 1000 goals one at a time: +0.16 %
#: from goal 100 to 1000, BENCHMARKS.md). A leak keeps growing after them.
SETTLING_ROUNDS = 10


def test_node_memory_stays_flat_over_goals(pool_graph):
    """A soak of 32 goals of batch 16 after 40 settling ones: RSS slope < MAX_KIB_PER_GOAL."""
    from scipy.stats import theilslopes

    procs = pool_graph.graph.procs
    goal = {'method': 'cem', 'budget': 32, 'options_json': '{"population": 16}'}

    def round_of(k: int) -> None:
        res = run_child('goals', {'goals': [dict(goal, seed=100 + 4 * k + s)
                                            for s in range(4)]}, pool_graph.env)['results']
        assert all(r['error_code'] == R_NONE for r in res), res

    for k in range(SETTLING_ROUNDS):  # imports, caches, first bags, DDS receive buffers
        round_of(k)
    rss = {name: [rss_kib(p.pid)] for name, p in procs.items()}
    rounds = 8
    for k in range(rounds):
        round_of(SETTLING_ROUNDS + k)
        for name, p in procs.items():
            rss[name].append(rss_kib(p.pid))
    goals = 4 * np.arange(rounds + 1)
    slope = {name: float(theilslopes(v, goals)[0]) for name, v in rss.items()}
    assert all(s < MAX_KIB_PER_GOAL for s in slope.values()), (slope, rss)


def test_a_simulator_killed_mid_run_its_shards_go_to_the_other_and_it_rejoins(pool_graph):
    g = pool_graph
    proc = start_optimize({'task': 'contain', 'method': 'cem', 'budget': 96,
                           'options': {'population': 16}}, g.env)
    lines = wait_feedback(proc, 1)
    g.graph.kill('simulator_2')  # SIGKILL, mid-batch
    res = finish(proc, lines)
    assert res['status'] == 'succeeded' and res['calls_used'] == 96, (res, g.logs())
    log = read_run(res['bag_path'])
    assert log.complete and len(log.iterations) == 6
    assert 'go to another worker' in log_of(g, 'evaluator'), g.logs()
    # restarted, it is used again
    restart(g, 'simulator_2')
    before = log_of(g, 'simulator_2').count('simulated')
    deadline = time.monotonic() + 60
    while log_of(g, 'simulator_2').count('simulated') == before:
        assert time.monotonic() < deadline, g.logs()
        res = run_child('goals', {'goals': [{'method': 'cem', 'budget': 8,
                                             'options_json': '{"population": 8}'}]},
                        g.env)['results']
        assert res[0]['error_code'] == R_NONE, res


def test_all_simulators_killed_the_goal_is_answered_without_waiting_for_a_timeout(pool_graph):
    """simulate_timeout is 600 s: an answer inside the child's 120 s is the fault path."""
    g = pool_graph
    proc = start_optimize({'task': 'contain', 'method': 'cem', 'budget': 4000,
                           'options': {'population': 8}}, g.env)
    lines = wait_feedback(proc, 1)
    for name in ('simulator', 'simulator_2'):
        os.kill(g.graph.procs[name].pid, signal.SIGKILL)
    for name in ('simulator', 'simulator_2'):
        g.graph.procs[name].wait(timeout=30)
    res = finish(proc, lines, timeout=120)
    assert res['status'] == 'aborted' and res['error_code'] == R_SIMULATION_FAILED, res
    # the fault path, not a timeout: the pool's watchdog (no simulator up), or the shard's
    # every attempt (the pool's max_attempts, 3) ended by a simulator that left the graph
    assert re.search(r'no simulator reachable for 5 s \(2 known\)', res['error_msg']) or \
        re.search(r'3 attempts failed, the last on /\S+: (/\S+ disappeared while the call was '
                  r'pending|service /\S+ is not available)', res['error_msg']), res
    assert 'timed out' not in res['error_msg'], res
    log = read_run(res['bag_path'])
    assert log.complete and len(log.iterations) == res['iterations'] >= 1
    restart(g, 'simulator', 'simulator_2')


def restart(g: Graph, *names: str) -> None:
    """Restart killed processes and wait until each is ready again."""
    ready = {name: log_of(g, name).count('simulator ready') for name in names}
    for name in names:
        g.graph.restart(name)
    for name in names:
        wait_for_log(g, name, 'simulator ready', 120, count=ready[name] + 1)


def test_an_evaluator_killed_mid_run_ends_the_goal_fast_and_is_used_again(pool_graph):
    """evaluate_timeout is 600 s: an answer inside the child's 120 s is the fault path."""
    g = pool_graph
    proc = start_optimize({'task': 'contain', 'method': 'cem', 'budget': 4000,
                           'options': {'population': 8}}, g.env)
    lines = wait_feedback(proc, 1)
    joined = log_of(g, 'evaluator').count('joined the pool')
    asked = log_of(g, 'design_server').count('asking again when it is back')
    g.graph.kill('evaluator')
    res = finish(proc, lines, timeout=120)
    assert res['status'] == 'aborted' and res['error_code'] == R_SIMULATION_FAILED, res
    # the fault path, not a timeout: the evaluator left the graph mid-call, the design server
    # asked once more, and the evaluator was not there (or left again)
    assert re.fullmatch(r'iteration \d+: (service /?evaluate is not available|/?evaluate '
                        r'disappeared while the call was pending)', res['error_msg']), res
    assert log_of(g, 'design_server').count('asking again when it is back') == asked + 1
    log = read_run(res['bag_path'])
    assert log.complete and len(log.iterations) == res['iterations'] >= 1
    g.graph.restart('evaluator')
    wait_for_log(g, 'evaluator', 'joined the pool', 120, count=joined + 2)
    res = run_child('goals', {'goals': [{'method': 'cem', 'budget': 8,
                                         'options_json': '{"population": 8}'}]},
                    g.env)['results']
    assert res[0]['error_code'] == R_NONE, (res, g.logs())


def test_a_restarted_design_server_serves_a_client_at_once(pool_graph):
    """The client sends its goal while discovery still shows the killed server."""
    g = pool_graph
    g.graph.kill('design_server')
    g.graph.restart('design_server')
    res = run_child('optimize', {'task': 'contain', 'method': 'cem', 'budget': 8,
                                 'options': {'population': 4}}, g.env, timeout=300)['result']
    assert res['status'] == 'succeeded' and res['calls_used'] == 8, (res, g.logs())
