"""What the recorded rollout costs a run: ``record_rollout`` on against off, over DDS.

Brings the three nodes up on their own ROS_DOMAIN_ID, then in one client process runs pairs of
identical goals (CEM on Contain, the same seed) through the design server, one with the
design server's ``record_rollout`` parameter on and one with it off (set over the node's
parameter service before each goal; the order alternates from pair to pair so that machine
load hits both alike). With it on, each run ends with one more ground-truth rollout of the
best design (every frame), 151 PointCloud2 clouds and a MarkerArray recorded to the bag and
published. After one warm-up pair, reports each mode's median wall time (goal sent to result
received), the paired ratio on/off (mean +- standard error over pairs) and the bag sizes.

Usage: ``diffdesign bench rollout --json`` (or ``python -m diffdesign_ros.benchmarks.rollout``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

from diffdesign_ros.benchmarks.over_dds import print_result, run_client

MODES = ('rollout', 'no_rollout')


def _bag_bytes(path: str) -> int:
    return sum(p.stat().st_size for p in Path(path).glob('*.mcap'))


def _child(pairs: int, budget: int, population: int) -> dict:
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    ensure_ros_environment()
    import rclpy  # noqa: PLC0415
    from diffdesign_msgs.action import Optimize  # noqa: PLC0415
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue  # noqa: PLC0415
    from rcl_interfaces.srv import SetParameters  # noqa: PLC0415
    from rclpy.action import ActionClient  # noqa: PLC0415

    rclpy.init()
    node = rclpy.create_node('bench_rollout_client')
    action = ActionClient(node, Optimize, 'optimize')
    params = node.create_client(SetParameters, '/design_server/set_parameters')

    def wait(future, what: str, timeout: float = 1800):
        rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
        if not future.done():
            raise TimeoutError(f'timed out waiting for {what}')
        return future.result()

    if not (action.wait_for_server(timeout_sec=180) and params.wait_for_service(timeout_sec=60)):
        raise TimeoutError('no design server')

    def run(mode: str, seed: int) -> dict:
        value = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=mode == 'rollout')
        req = SetParameters.Request(parameters=[Parameter(name='record_rollout', value=value)])
        if not wait(params.call_async(req), 'set_parameters').results[0].successful:
            raise RuntimeError('record_rollout was not set')
        goal = Optimize.Goal(method='cem', budget=budget, seed=seed,
                             options_json=json.dumps({'population': population}))
        goal.task.name = 'contain'
        start = time.perf_counter()
        handle = wait(action.send_goal_async(goal), 'goal response', 120)
        res = wait(handle.get_result_async(), 'result').result
        seconds = time.perf_counter() - start
        if res.error_code != 0:
            raise RuntimeError(f'goal failed: {res.error_msg}')
        return {'seconds': seconds, 'calls_used': int(res.calls_used),
                'rollout_calls': int(res.rollout_calls), 'bag_bytes': _bag_bytes(res.bag_path)}

    for mode in MODES:  # warm-up: kernels with and without frames, DDS discovery
        run(mode, 0)
    out = {m: [] for m in MODES}
    for k in range(pairs):
        for mode in (MODES if k % 2 == 0 else MODES[::-1]):
            out[mode].append(run(mode, 1 + k))
    node.destroy_node()
    rclpy.shutdown()
    return out


def run(pairs: int = 6, budget: int = 64, population: int = 16) -> dict:
    """Bring the graph up, run the client, return the figures."""
    child = run_client('diffdesign_ros.benchmarks.rollout',
                       ['--pairs', str(pairs), '--budget', str(budget),
                        '--population', str(population)], prefix='bench_rollout_', domain='95')
    on, off = ([r['seconds'] for r in child[m]] for m in MODES)
    ratios = [a / b for a, b in zip(on, off, strict=True)]
    se = statistics.stdev(ratios) / len(ratios) ** 0.5 if len(ratios) > 1 else float('nan')
    return {'task': 'contain', 'method': 'cem', 'budget': budget, 'population': population,
            'pairs': pairs, 'median_seconds': {'rollout': statistics.median(on),
                                               'no_rollout': statistics.median(off)},
            'paired_ratio_mean': statistics.fmean(ratios), 'paired_ratio_se': se,
            'extra_fraction': statistics.fmean(ratios) - 1.0,
            'calls_used': sorted({r['calls_used'] for m in MODES for r in child[m]}),
            'rollout_calls': {m: sorted({r['rollout_calls'] for r in child[m]}) for m in MODES},
            'median_bag_bytes': {m: statistics.median(r['bag_bytes'] for r in child[m])
                                 for m in MODES},
            'runs': child, 'cpu_count': os.cpu_count(), 'load_average': os.getloadavg()}


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--pairs', type=int, default=6, help='timed pairs of goals')
    parser.add_argument('--budget', type=int, default=64, help='simulator calls a goal')
    parser.add_argument('--population', type=int, default=16, help='CEM population')
    parser.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print_result(_child(args.pairs, args.budget, args.population))
        return 0
    out = run(args.pairs, args.budget, args.population)
    if args.json:
        print(json.dumps(out))
    else:
        med = out['median_seconds']
        print(f'CEM on Contain, {out["budget"]} calls, {out["pairs"]} pairs: median '
              f'{med["rollout"]:.2f} s with the recorded rollout, {med["no_rollout"]:.2f} s '
              f'without; paired ratio {out["paired_ratio_mean"]:.3f} +- '
              f'{out["paired_ratio_se"]:.3f} (+{100 * out["extra_fraction"]:.1f}%); bag '
              f'{out["median_bag_bytes"]["rollout"] / 1e3:.0f} kB against '
              f'{out["median_bag_bytes"]["no_rollout"] / 1e3:.0f} kB')
    return 0


if __name__ == '__main__':
    sys.exit(main())
