"""``evaluate`` over DDS versus in process, 16 Contain designs (the DDS overhead of a batch).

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
import sys

from diffdesign_ros.benchmarks.over_dds import (
    call,
    connect,
    disconnect,
    print_result,
    run_client,
    time_alternately,
)


def _child(repeats: int, batch: int) -> dict:
    """Client side (inside the ROS environment)."""
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    ensure_ros_environment()
    import numpy as np  # noqa: PLC0415
    from diffdesign_msgs.srv import Evaluate  # noqa: PLC0415

    from diffdesign_ros.bags.fields import designs_fields  # noqa: PLC0415
    from diffdesign_ros.nodes.common import fill  # noqa: PLC0415
    from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    node, client = connect('bench_dds_client', Evaluate, 'evaluate')
    task = load_task('contain')
    designs = task.random_design(batch, seed=0)
    req = Evaluate.Request()
    req.task.name = 'contain'
    fill(req.designs, designs_fields(designs))
    sim = GroundTruthSimulator()

    def over_dds():
        return np.asarray(call(node, client, req, 600, 'evaluate').energies)

    e_dds, e_local = over_dds(), sim.energy(task, designs)  # warm-up (compile) both
    times = time_alternately({'dds': over_dds,
                              'in_process': lambda: sim.energy(task, designs)}, repeats)
    disconnect(node)
    return {'times': times, 'energies_equal': bool(np.array_equal(e_dds, e_local))}


def run(repeats: int = 5, batch: int = 16) -> dict:
    """Bring the graph up, run the client, return the figures."""
    child = run_client('diffdesign_ros.benchmarks.dds',
                       ['--repeats', str(repeats), '--batch', str(batch)],
                       prefix='bench_dds_', domain='97')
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
        print_result(_child(args.repeats, args.batch))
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
