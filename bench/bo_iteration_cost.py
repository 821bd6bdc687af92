"""What one BO iteration costs: the GP refit and the q-LogNEI batch, at n points so far.

Times the method's own ``bo_ask`` (BoTorch: ``SingleTaskGP`` fit by ``fit_gpytorch_mll``,
``qLogNoisyExpectedImprovement``, ``optimize_acqf``) on a state holding ``n`` designs with
energies of a smooth stand-in (no simulator), for the plain and the trust-region variant, in
the dimensions of the tasks (16: Contain, Ramp; 18: Contain with shift, Obstacle, Bi-modal;
32: Multitool). Each setting is timed ``--repeats`` times; the median is reported.

Usage:
    python bench/bo_iteration_cost.py --json docs/figures/bo_cost/bo_iteration_cost.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from diffdesign_ros.optim.peers import BOOptions, bo_ask, bo_init, to_unit
from diffdesign_ros.physics.tasks import load_task

TASKS = {16: 'contain', 18: 'contain_shift', 32: 'multitool'}


def seconds_per_ask(task_name: str, n: int, trust_region: bool, repeats: int) -> list[float]:
    """Return the seconds of ``repeats`` asks of a batch of 16 with ``n`` designs told."""
    task = load_task(task_name)
    out = []
    for r in range(repeats):
        state = bo_init(task, BOOptions(trust_region=trust_region), seed=r)
        rng = np.random.default_rng(r)
        x = rng.uniform(task.lower, task.upper, (n, task.design_dim))
        u = to_unit(task, x)
        state.init_u = state.init_u[:0]
        state.u, state.energies = u, ((u - 0.3) ** 2).sum(1) - 1.0
        start = time.perf_counter()
        bo_ask(state, 16)
        out.append(time.perf_counter() - start)
    return out


def main(argv: list[str] | None = None) -> int:
    """Time every (dimension, n, variant); print a table; optionally write JSON."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--points', type=int, nargs='+', default=[100, 500])
    p.add_argument('--dims', type=int, nargs='+', default=[16, 32], choices=sorted(TASKS))
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--json', help='write the measurements here')
    args = p.parse_args(argv)
    rows = []
    for d in args.dims:
        for n in args.points:
            for tr in (False, True):
                s = seconds_per_ask(TASKS[d], n, tr, args.repeats)
                rows.append({'dim': d, 'task': TASKS[d], 'points': n, 'trust_region': tr,
                             'seconds': s, 'median': float(np.median(s))})
                print(f'D={d:2d} n={n:4d} {"trust region" if tr else "plain       "} '
                      f'median {np.median(s):6.2f} s  (runs {", ".join(f"{x:.2f}" for x in s)})',
                      flush=True)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({'load_average_at_start': os.getloadavg()[0],
                                    'cpus': os.cpu_count(), 'rows': rows}, indent=1))
        print('wrote', path)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
