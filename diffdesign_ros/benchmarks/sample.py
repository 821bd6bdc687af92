"""``sample_designs`` over DDS versus ``Prior.sample`` in process (16 designs by default).

Brings the three nodes up on their own ROS_DOMAIN_ID (discovery on this host), then, in one
client process and alternating so that machine load hits both alike:

* ``dds``: the design server's ``sample_designs`` service, timed at the client (request sent
  to response received); the server's own compute time (``seconds`` of the response) is kept
  too, so ``dds - server`` is what DDS and the node add;
* ``in_process``: :meth:`~diffdesign_ros.diffusion.prior.Prior.sample` with the same prior file
  and arguments in the client process;
* ``in_process_ddim32``: the reference, ``Prior.sample`` with DDIM's 32 steps (the sampler the
  diffusion methods use by default), so the sampler's ratio is measured in the same run.

Both are warmed up first (prior loading), then timed ``repeats`` times each; the designs of the
two paths are checked to agree (``np.allclose``). Reports median and p90 in milliseconds.
``--threads`` sets torch's intra-op threads of every process alike (``OMP_NUM_THREADS``): on
two busy cores, two threads per op made ``Prior.sample`` 4-10x slower than one.

Usage: ``python -m diffdesign_ros.benchmarks.sample --weights PRIOR.pt --json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from diffdesign_ros.benchmarks.over_dds import (
    call,
    connect,
    disconnect,
    print_result,
    run_client,
    time_alternately,
)


def _child(args: argparse.Namespace) -> dict:
    """Client side (inside the ROS environment)."""
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    ensure_ros_environment()
    import numpy as np  # noqa: PLC0415
    import torch  # noqa: PLC0415
    from diffdesign_msgs.srv import SampleDesigns  # noqa: PLC0415

    from diffdesign_ros.diffusion.prior import Prior  # noqa: PLC0415
    from diffdesign_ros.nodes.common import designs_array  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    torch.set_num_threads(args.threads)
    node, client = connect('bench_sample_client', SampleDesigns, 'sample_designs')
    task = load_task(args.task)
    req = SampleDesigns.Request(n=args.n, percentile=args.percentile, cfg_scale=args.cfg_scale,
                                sampler=args.sampler, steps=args.steps, seed=args.seed,
                                weights=args.weights)
    req.task.name = args.task
    prior = Prior.load(args.weights)
    sample_args = {'percentile': args.percentile, 'cfg_scale': args.cfg_scale,
                   'steps': args.steps, 'seed': args.seed, 'sampler': args.sampler}
    reference = {**sample_args, 'steps': 32, 'sampler': 'ddim'}
    server: list[float] = []

    def over_dds():
        resp = call(node, client, req, 120, 'sample_designs')
        server.append(float(resp.seconds))
        return designs_array(resp.designs)

    def in_process():
        return prior.sample(task, args.n, **sample_args)

    def in_process_ddim32():
        return prior.sample(task, args.n, **reference)

    for _ in range(3):  # warm-up: discovery settling, prior loading, first torch calls
        d_dds, d_local = over_dds(), in_process()
    server.clear()
    times = time_alternately({'dds': over_dds, 'in_process': in_process,
                              'in_process_ddim32': in_process_ddim32}, args.repeats)
    disconnect(node)
    return {'times': times, 'server_seconds': server, 'shape': list(d_dds.shape),
            'designs_allclose': bool(np.allclose(d_dds, d_local, atol=1e-5, rtol=0))}


def _stats_ms(values: list[float]) -> dict:
    import numpy as np  # noqa: PLC0415

    ms = 1e3 * np.asarray(values)
    return {'median_ms': float(np.median(ms)), 'p90_ms': float(np.percentile(ms, 90)),
            'min_ms': float(ms.min())}


def run(args: argparse.Namespace) -> dict:
    """Bring the graph up, run the client, return the figures."""
    child = run_client('diffdesign_ros.benchmarks.sample', [
        '--weights', args.weights, '--task', args.task, '--n', str(args.n),
        '--repeats', str(args.repeats), '--steps', str(args.steps), '--sampler', args.sampler,
        '--percentile', str(args.percentile), '--cfg-scale', str(args.cfg_scale),
        '--seed', str(args.seed), '--threads', str(args.threads)],
        prefix='bench_sample_', domain='96', env_extra={'OMP_NUM_THREADS': str(args.threads)})
    dds, local = _stats_ms(child['times']['dds']), _stats_ms(child['times']['in_process'])
    ref = _stats_ms(child['times']['in_process_ddim32'])
    return {'task': args.task, 'n': args.n, 'sampler': args.sampler, 'steps': args.steps,
            'repeats': args.repeats, 'in_process_ddim32': ref,
            'speedup_vs_ddim32': ref['median_ms'] / local['median_ms'],
            'threads': args.threads,
            'weights': str(Path(args.weights).resolve()), 'dds': dds, 'in_process': local,
            'server_compute': _stats_ms(child['server_seconds']),
            'dds_overhead_median_ms': dds['median_ms'] - local['median_ms'],
            'designs_allclose': child['designs_allclose'], 'shape': child['shape'],
            'cpu_count': os.cpu_count(), 'load_average': os.getloadavg()}


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--weights', required=True, help='prior file (.pt) to sample from')
    parser.add_argument('--task', default='contain')
    parser.add_argument('--n', type=int, default=16, help='designs per request')
    parser.add_argument('--repeats', type=int, default=50, help='timed calls of each path')
    parser.add_argument('--sampler', default='dpm2m', choices=['dpm2m', 'ddim'])
    parser.add_argument('--steps', type=int, default=0,
                        help="sampler steps (0: the sampler's default, dpm2m 12, ddim 32)")
    parser.add_argument('--percentile', type=float, default=0.0)
    parser.add_argument('--cfg-scale', type=float, default=2.0)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--threads', type=int, default=1,
                        help='torch intra-op threads of the nodes and the client')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not Path(args.weights).is_file():
        parser.error(f'no prior file at {args.weights}')
    if args.n < 1 or args.repeats < 1 or args.threads < 1 or args.steps < 0:
        parser.error('--n, --repeats and --threads must be >= 1, --steps >= 0')
    from diffdesign_ros.diffusion.sampling import DEFAULT_STEPS  # noqa: PLC0415

    args.steps = args.steps or DEFAULT_STEPS[args.sampler]
    if args.child:
        print_result(_child(args))
        return 0
    out = run(args)
    if args.json:
        print(json.dumps(out))
    else:
        d, p, s = out['dds'], out['in_process'], out['server_compute']
        print(f'sample_designs, {out["n"]} {out["task"]} designs, {out["sampler"]} '
              f'{out["steps"]} steps, '
              f'{out["repeats"]} calls each: DDS median {d["median_ms"]:.2f} ms '
              f'(p90 {d["p90_ms"]:.2f}; server compute {s["median_ms"]:.2f}), in process '
              f'median {p["median_ms"]:.2f} ms (p90 {p["p90_ms"]:.2f}; DDIM 32 steps '
              f'{out["in_process_ddim32"]["median_ms"]:.2f}); designs agree: '
              f'{out["designs_allclose"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
