"""``evaluate`` over DDS versus in process, 16 Contain designs (issue 3's overhead target).

Brings the three nodes up on their own ROS_DOMAIN_ID (discovery on this host), then, in one
client process and alternating so that machine load hits both alike:

* ``dds``: the ``evaluate`` service of the evaluator node, which calls the simulator node's
  ``simulate`` service (two DDS round trips, as the design server uses it);
* ``in_process``: ``GroundTruthSimulator().energy`` on the same designs in the client process.

Both are warmed up first (kernel compilation), then timed ``repeats`` times each; the energies
of the two paths are checked to be equal. Reports medians and ``overhead = dds / in_process - 1``.

Usage: ``diffdesign bench dds --json`` (or ``python -m diffdesign_ros.benchmarks.dds``).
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


def _child(repeats: int, batch: int) -> dict:
    """Client side (inside the ROS environment)."""
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    ensure_ros_environment()
    import numpy as np  # noqa: PLC0415
    import rclpy  # noqa: PLC0415
    from diffdesign_msgs.srv import Evaluate  # noqa: PLC0415

    from diffdesign_ros.bags.fields import designs_fields  # noqa: PLC0415
    from diffdesign_ros.nodes.common import fill  # noqa: PLC0415
    from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    rclpy.init()
    node = rclpy.create_node('bench_dds_client')
    client = node.create_client(Evaluate, 'evaluate')
    if not client.wait_for_service(timeout_sec=120):
        raise RuntimeError('no evaluate service')
    task = load_task('contain')
    designs = task.random_design(batch, seed=0)
    req = Evaluate.Request()
    req.task.name = 'contain'
    fill(req.designs, designs_fields(designs))
    sim = GroundTruthSimulator()

    def over_dds():
        future = client.call_async(req)
        rclpy.spin_until_future_complete(node, future, timeout_sec=600)
        resp = future.result()
        if resp is None or resp.error_code != 0:
            raise RuntimeError(f'evaluate failed: {resp}')
        return np.asarray(resp.energies)

    e_dds, e_local = over_dds(), sim.energy(task, designs)  # warm-up (compile) both
    times: dict[str, list[float]] = {'dds': [], 'in_process': []}
    for _ in range(repeats):
        for name, fn in (('dds', over_dds), ('in_process', lambda: sim.energy(task, designs))):
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    node.destroy_node()
    rclpy.try_shutdown()
    return {'times': times, 'energies_equal': bool(np.array_equal(e_dds, e_local))}


def run(repeats: int = 5, batch: int = 16) -> dict:
    """Bring the graph up, run the client, return the figures."""
    from diffdesign_ros.nodes.launcher import NodeGraph  # noqa: PLC0415

    tmp = Path(tempfile.mkdtemp(prefix='bench_dds_'))
    env = {k: v for k, v in os.environ.items() if k not in ('_ROS_WHEELS_BOOTSTRAP_COMPLETE',)}
    env.update(ROS_DOMAIN_ID=env.get('BENCH_ROS_DOMAIN_ID', '97'),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_LOG_DIR=str(tmp / 'log'))
    graph = NodeGraph(echo=False, env=env, cwd=tmp, log_dir=tmp / 'logs',
                      extra_ros_args={'simulator': ['-p', 'publish_states:=false']})
    with graph:
        proc = subprocess.run(
            [sys.executable, '-m', 'diffdesign_ros.benchmarks.dds', '--child',
             '--repeats', str(repeats), '--batch', str(batch)],
            env=env, capture_output=True, text=True, timeout=1800)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_MARK)]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f'benchmark client failed:\n{proc.stdout[-3000:]}{proc.stderr[-3000:]}')
    child = json.loads(lines[-1][len(RESULT_MARK):])
    med = {k: statistics.median(v) for k, v in child['times'].items()}
    return {'task': 'contain', 'batch': batch, 'repeats': repeats,
            'median_seconds': med, 'all_seconds': child['times'],
            'ratio_dds_over_in_process': med['dds'] / med['in_process'],
            'overhead_fraction': med['dds'] / med['in_process'] - 1.0,
            'energies_equal': child['energies_equal'], 'cpu_count': os.cpu_count(),
            'load_average': os.getloadavg()}


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--batch', type=int, default=16)
    parser.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(RESULT_MARK + json.dumps(_child(args.repeats, args.batch)), flush=True)
        return 0
    out = run(args.repeats, args.batch)
    if args.json:
        print(json.dumps(out))
    else:
        med = out['median_seconds']
        print(f'evaluate, {out["batch"]} Contain designs, median of {out["repeats"]}: '
              f'DDS {med["dds"]:.3f} s, in process {med["in_process"]:.3f} s, '
              f'overhead {100 * out["overhead_fraction"]:.1f}% '
              f'(energies equal: {out["energies_equal"]})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
