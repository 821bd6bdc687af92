"""The node graph under load and faults: a pool's speed-up, many goals, kills, a soak.

Brings a graph up on its own ROS_DOMAIN_ID (discovery on this host): two simulator
processes, the evaluator over both (``evaluate``) and a second evaluator over the first
simulator only (``evaluate_one``), and the design server. Then, from one client process:

* ``pool``: a batch of ``--batch`` Contain designs through ``evaluate_one`` and through
  ``evaluate``, alternating, ``--repeats`` times each (same designs, energies compared);
  the figure is the ratio of the medians, one simulator over two, in the same run;
* ``goals``: ``--goals`` CEM goals (budget ``--budget``) sent at once; how many succeeded,
  were refused BUSY or failed, and the wall time until the last result;
* ``faults``: a goal whose only simulator is SIGKILLed after its first iteration (seconds
  from the kill to the goal's result), then a cancel sent while an evaluation is pending
  (seconds from the cancel to the result); the killed simulator is started again;
* ``soak``: ``--soak`` small goals one after another; every node's RSS after the first
  ``--soak // 5`` goals and at the end.

Usage: ``diffdesign bench reliability --json`` (or ``python -m
diffdesign_ros.benchmarks.reliability``). Runs for several minutes on two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULT_MARK = '__RESULT__ '


def _rss_kib(pid: int) -> int:
    with open(f'/proc/{pid}/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    raise RuntimeError(f'no VmRSS for pid {pid}')


class _Client:
    """rclpy client of the benchmark (runs in the child, inside the ROS environment)."""

    def __init__(self) -> None:
        import rclpy  # noqa: PLC0415
        from diffdesign_msgs.action import Optimize  # noqa: PLC0415
        from diffdesign_msgs.srv import Evaluate  # noqa: PLC0415
        from rclpy.action import ActionClient  # noqa: PLC0415
        from rclpy.executors import MultiThreadedExecutor  # noqa: PLC0415

        from diffdesign_ros.nodes.common import service_qos  # noqa: PLC0415

        rclpy.init()
        self.node = rclpy.create_node('bench_reliability_client')
        self.executor = MultiThreadedExecutor(num_threads=4)
        self.executor.add_node(self.node)
        deep = service_qos()
        self.Optimize, self.Evaluate = Optimize, Evaluate
        self.action = ActionClient(self.node, Optimize, 'optimize',
                                   goal_service_qos_profile=deep,
                                   result_service_qos_profile=deep)
        self.evaluators = {name: self.node.create_client(Evaluate, name)
                           for name in ('evaluate', 'evaluate_one')}
        self._wait(lambda: self.action.server_is_ready() and all(
            c.service_is_ready() for c in self.evaluators.values()), 180, 'the graph')
        self._wait(lambda: False, 2.0, '')  # discovery the other way

    def _wait(self, done, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            if time.monotonic() > deadline:
                if what:
                    raise TimeoutError(f'timed out waiting for {what}')
                return
            self.executor.spin_once(timeout_sec=0.05)

    def evaluate(self, name: str, req):
        future = self.evaluators[name].call_async(req)
        self._wait(future.done, 600, f'{name} response')
        resp = future.result()
        if resp.error_code != 0:
            raise RuntimeError(f'{name}: {resp.error_msg}')
        return list(resp.energies)

    def goal(self, budget: int, seed: int = 0, population: int = 16):
        msg = self.Optimize.Goal(method='cem', budget=budget, seed=seed,
                                 options_json=json.dumps({'population': population}))
        msg.task.name = 'contain'
        return msg

    def send(self, goals: list, feedback=None) -> list:
        sends = [self.action.send_goal_async(g, feedback_callback=feedback) for g in goals]
        self._wait(lambda: all(s.done() for s in sends), 120, 'goal responses')
        return [s.result() for s in sends]

    def results(self, handles: list, timeout: float = 1800, finished: list | None = None) -> list:
        """Wait for every result; ``finished`` gets each one's monotonic finish time."""
        futures = [h.get_result_async() for h in handles]
        times = [None] * len(futures)

        def pending() -> bool:
            now = time.monotonic()
            for i, f in enumerate(futures):
                if times[i] is None and f.done():
                    times[i] = now
            return all(t is not None for t in times)
        self._wait(pending, timeout, 'results')
        if finished is not None:
            finished.extend(times)
        return [f.result().result for f in futures]


def _theil_sen(x: list, y: list) -> float:
    """Median of the pairwise slopes: a growth rate one jump of RSS cannot fake."""
    slopes = [(y[j] - y[i]) / (x[j] - x[i]) for i in range(len(x)) for j in range(i + 1, len(x))
              if x[j] != x[i]]
    return float(statistics.median(slopes)) if slopes else 0.0


def _child(args) -> dict:
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    ensure_ros_environment()
    import numpy as np  # noqa: PLC0415

    from diffdesign_ros.bags.fields import designs_fields  # noqa: PLC0415
    from diffdesign_ros.nodes.common import fill  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    c = _Client()
    out: dict = {}
    pids = json.loads(args.pids)
    if 'pool' in args.what:
        task = load_task('contain')
        req = c.Evaluate.Request()
        req.task.name = 'contain'
        fill(req.designs, designs_fields(task.random_design(args.batch, seed=0)))
        energies = {name: c.evaluate(name, req) for name in c.evaluators}  # warm-up
        times: dict[str, list[float]] = {name: [] for name in c.evaluators}
        for _ in range(args.repeats):
            for name in ('evaluate_one', 'evaluate'):
                start = time.perf_counter()
                c.evaluate(name, req)
                times[name].append(time.perf_counter() - start)
        med = {k: statistics.median(v) for k, v in times.items()}
        out['pool'] = {'batch': args.batch, 'repeats': args.repeats, 'seconds': times,
                       'median_seconds': {'one_simulator': med['evaluate_one'],
                                          'two_simulators': med['evaluate']},
                       'speedup': med['evaluate_one'] / med['evaluate'],
                       'energies_equal': bool(np.array_equal(energies['evaluate'],
                                                             energies['evaluate_one']))}
    if 'goals' in args.what:
        start = time.monotonic()
        handles = c.send([c.goal(args.budget, seed=s) for s in range(args.goals)])
        finished: list[float] = []
        res = c.results([h for h in handles if h.accepted], finished=finished)
        codes = [int(r.error_code) for r in res]
        latency = sorted(t - start for t in finished)
        out['goals'] = {'goals': args.goals, 'budget': args.budget,
                        'accepted': sum(h.accepted for h in handles),
                        'succeeded': codes.count(0),
                        'busy': codes.count(c.Optimize.Result.BUSY),
                        'other_errors': sorted({r.error_msg for r in res if r.error_code
                                                not in (0, c.Optimize.Result.BUSY)}),
                        'calls': sum(int(r.calls_used) for r in res),
                        'wall_seconds': time.monotonic() - start,
                        # first come, first served across goals: early goals finish early
                        'first_latency_s': latency[0] if latency else None,
                        'median_latency_s': statistics.median(latency) if latency else None,
                        'last_latency_s': latency[-1] if latency else None,
                        'first_over_last': latency[0] / latency[-1] if latency else None}
    if 'soak' in args.what:
        rss: list[dict] = []
        every = max(1, args.soak // 20)
        at: list[int] = []
        for k in range(args.soak):
            (h,) = c.send([c.goal(args.soak_budget, seed=k, population=args.soak_population)])
            (r,) = c.results([h])
            if r.error_code != 0:
                raise RuntimeError(f'soak goal {k}: {r.error_msg}')
            if (k + 1) % every == 0:
                at.append(k + 1)
                rss.append({name: _rss_kib(pid) for name, pid in pids.items()})
        # growth from the first sample at or after 10 % of the soak (goal 100 of 1000)
        first = next(i for i, g in enumerate(at) if g >= args.soak // 10)
        out['soak'] = {
            'goals': args.soak, 'budget': args.soak_budget, 'population': args.soak_population,
            'sampled_at': at, 'rss_kib': rss,
            'growth': {n: rss[-1][n] / rss[first][n] - 1 for n in pids},
            'slope_kib_per_goal': {n: _theil_sen(at[first:], [s[n] for s in rss[first:]])
                                   for n in pids}}
    if 'faults' in args.what:
        seen = []
        (h,) = c.send([c.goal(4000, population=16)], feedback=lambda fb: seen.append(fb))
        c._wait(lambda: bool(seen), 300, 'first feedback')
        os.kill(pids['simulator_2'], 9)
        os.kill(pids['simulator'], 9)
        killed = time.monotonic()
        (r,) = c.results([h], timeout=900)
        out['faults'] = {'kill_to_result_seconds': time.monotonic() - killed,
                         'kill_error_code': int(r.error_code), 'kill_error': r.error_msg}
    c.node.destroy_node()
    return out


def _cancel(args) -> dict:
    """Second child: a cancel while an evaluation is pending (after the simulators are back)."""
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    ensure_ros_environment()
    c = _Client()
    seen = []
    (h,) = c.send([c.goal(6400, population=64)], feedback=lambda fb: seen.append(fb))
    c._wait(lambda: bool(seen), 300, 'first feedback')
    future = h.cancel_goal_async()
    start = time.monotonic()
    (r,) = c.results([h], timeout=900)
    c._wait(future.done, 10, '')
    c.node.destroy_node()
    return {'cancel_to_result_seconds': time.monotonic() - start,
            'error_code': int(r.error_code), 'iterations': int(r.iterations)}


def _run_child(mode: str, argv: list[str], env: dict, prefix: list[str] = ()) -> dict:
    proc = subprocess.run([*prefix, sys.executable, '-m',
                           'diffdesign_ros.benchmarks.reliability', mode, *argv], env=env,
                          capture_output=True, text=True, timeout=3600)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_MARK)]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f'benchmark client failed:\n{proc.stdout[-3000:]}'
                           f'{proc.stderr[-3000:]}')
    return json.loads(lines[-1][len(RESULT_MARK):])


def _child_argv(args, pids: dict) -> list[str]:
    return ['--what', ','.join(args.what), '--pids', json.dumps(pids),
            '--batch', str(args.batch), '--repeats', str(args.repeats),
            '--goals', str(args.goals), '--budget', str(args.budget),
            '--soak', str(args.soak), '--soak-budget', str(args.soak_budget),
            '--soak-population', str(args.soak_population)]


def _evaluator_one(prefix: list[str] = ()) -> list[str]:
    """Return the command of the second evaluator, over the first simulator only."""
    return [*prefix, sys.executable, '-m', 'diffdesign_ros.nodes.evaluator_node', '--ros-args',
            '-r', '__node:=evaluator_one', '-r', 'evaluate:=evaluate_one',
            '-p', "simulators:=['/simulate']"]


def _bench_env(tmp: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ('_ROS_WHEELS_BOOTSTRAP_COMPLETE',)}
    env.update(ROS_DOMAIN_ID=env.get('BENCH_ROS_DOMAIN_ID', '96'),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_LOG_DIR=str(tmp / 'log'))
    return env


def run_netns(args) -> dict:
    """Run the sections with the graph on two "hosts" that meet through a Discovery Server.

    The discovery server, both evaluators, the design server and the client in one network
    namespace, the two simulators in another (:mod:`diffdesign_ros.benchmarks.netns`): every
    message between them crosses the veth pair. Sections pool, goals and soak.
    """
    from diffdesign_ros.benchmarks import netns  # noqa: PLC0415
    from diffdesign_ros.nodes.discovery import DiscoveryServer, client_env  # noqa: PLC0415
    from diffdesign_ros.nodes.launcher import NodeGraph  # noqa: PLC0415

    if not netns.available():
        raise RuntimeError('--netns needs root and ip netns')
    if 'faults' in args.what:
        raise ValueError('--netns runs the sections pool, goals and soak')
    tmp = Path(tempfile.mkdtemp(prefix='bench_reliability_netns_'))
    env = _bench_env(tmp)
    with netns.two_hosts(int(env['ROS_DOMAIN_ID']) % 256) as hosts:
        (ns_g, ip_g), (ns_s, _) = hosts['graph'], hosts['sims']
        at_g, at_s = netns.exec_prefix(ns_g), netns.exec_prefix(ns_s)
        server = DiscoveryServer(f'{ip_g}:11811', prefix=at_g, log=tmp / 'discovery.log')
        common = dict(env=env, cwd=tmp, echo=False, discovery_server=server.address)
        graph = NodeGraph(only=('evaluator', 'design_server'), prefix=at_g,
                          log_dir=tmp / 'logs', **common, extra_ros_args={
                              'design_server': ['-p', f'bag_dir:={tmp / "bags"}'],
                              'evaluator': ['-p', f'scheduling:={args.scheduling}']})
        sims = NodeGraph(only=('simulator',), simulators=2, prefix=at_s,
                         log_dir=tmp / 'logs_sims', **common, extra_ros_args={
                             'simulator': ['-p', 'publish_states:='
                                           f'{str(args.publish_states).lower()}']})
        with server, graph, sims:
            second = subprocess.Popen(_evaluator_one(at_g), cwd=tmp,
                                      env=client_env(env, server.address, 'evaluator'),
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                pids = {name: p.pid for g in (graph, sims) for name, p in g.procs.items()}
                out = _run_child('--child', _child_argv(args, pids),
                                 client_env(env, server.address, 'client'), at_g)
            finally:
                second.terminate()
                second.wait(timeout=30)
    out.update(netns=True, cpu_count=os.cpu_count(), load_average=os.getloadavg())
    return out


def run(args) -> dict:
    """Bring the graph up, run the clients, return the figures."""
    from diffdesign_ros.nodes.launcher import NodeGraph  # noqa: PLC0415

    if args.netns:
        return run_netns(args)
    tmp = Path(tempfile.mkdtemp(prefix='bench_reliability_'))
    env = _bench_env(tmp)
    graph = NodeGraph(echo=False, env=env, cwd=tmp, log_dir=tmp / 'logs', simulators=2,
                      extra_ros_args={'simulator': ['-p', f'publish_states:='
                                                    f'{str(args.publish_states).lower()}'],
                                      'design_server': ['-p', f'bag_dir:={tmp / "bags"}'],
                                      'evaluator': ['-p', f'scheduling:={args.scheduling}']})
    with graph:
        second = subprocess.Popen(_evaluator_one(), env=env, cwd=tmp, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        try:
            pids = {name: p.pid for name, p in graph.procs.items()}
            argv = _child_argv(args, pids)
            out = _run_child('--child', argv, env)
            if 'faults' in args.what:
                for name in ('simulator', 'simulator_2'):
                    graph.procs[name].wait(timeout=30)
                    graph.restart(name)
                out['faults'].update(_run_child('--cancel-child', argv, env))
        finally:
            second.terminate()
            second.wait(timeout=30)
    out.update(cpu_count=os.cpu_count(), load_average=os.getloadavg())
    return out


WHAT = ('pool', 'goals', 'soak', 'faults')


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(
        description=__doc__.split('\n\n')[0],
        epilog='Sections: pool (speed-up of two simulators over one), goals (many at once), '
        'soak (memory over goals), faults (SIGKILL of the simulators, cancel).')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--what', default=','.join(WHAT),
                        help=f'comma-separated sections (default: {",".join(WHAT)})')
    parser.add_argument('--batch', type=int, default=32, help='designs of the pool batch')
    parser.add_argument('--repeats', type=int, default=5, help='timed pool batches per path')
    parser.add_argument('--goals', type=int, default=32, help='goals sent at once')
    parser.add_argument('--budget', type=int, default=64, help='budget of each of those goals')
    parser.add_argument('--soak', type=int, default=100, help='goals of the soak')
    parser.add_argument('--soak-budget', type=int, default=32,
                        help='budget of each soak goal (CEM; default 32)')
    parser.add_argument('--soak-population', type=int, default=16,
                        help='CEM population (the batch size) of the soak goals (default 16)')
    parser.add_argument('--publish-states', action='store_true',
                        help="the simulators' publish_states (the node default; off here)")
    parser.add_argument('--scheduling', default='goals', choices=['goals', 'batches'],
                        help="the evaluator's scheduling (goals: first come, first served "
                        'across goals; batches: FIFO)')
    parser.add_argument('--netns', action='store_true',
                        help='the simulators in a network namespace of their own, the rest in '
                        'another, found through a Fast DDS Discovery Server (root; sections '
                        'pool, goals, soak)')
    parser.add_argument('--pids', default='{}', help=argparse.SUPPRESS)
    parser.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--cancel-child', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.what = [w for w in args.what.split(',') if w]
    unknown = sorted(set(args.what) - set(WHAT))
    if unknown:
        parser.error(f'unknown section(s) {unknown}; known: {", ".join(WHAT)}')
    if args.child or args.cancel_child:
        out = _child(args) if args.child else _cancel(args)
        print(RESULT_MARK + json.dumps(out), flush=True)
        return 0
    out = run(args)
    if args.json:
        print(json.dumps(out))
        return 0
    if 'pool' in out:
        p, med = out['pool'], out['pool']['median_seconds']
        print(f'pool: {p["batch"]} designs, one simulator {med["one_simulator"]:.2f} s, '
              f'two {med["two_simulators"]:.2f} s, speed-up '
              f'{p["speedup"]:.2f}x (energies equal: {p["energies_equal"]})')
    if 'goals' in out:
        g = out['goals']
        print(f'goals: {g["goals"]} at once (budget {g["budget"]}): {g["succeeded"]} succeeded, '
              f'{g["busy"]} busy, errors {g["other_errors"]}, {g["wall_seconds"]:.0f} s')
    if 'soak' in out:
        print('soak: RSS growth ' + ', '.join(f'{k} {100 * v:+.1f}%'
                                              for k, v in out['soak']['growth'].items()))
    if 'faults' in out:
        f = out['faults']
        print(f'faults: kill -> result {f["kill_to_result_seconds"]:.1f} s (code '
              f'{f["kill_error_code"]}), cancel -> result {f["cancel_to_result_seconds"]:.1f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
