"""Samplers and step counts: distance to the ODE's solution, ground-truth energy, time.

For the shipped priors of Contain with and without shift, on held-out goals c (seed 4242) and
16 samples a goal (base-point seed = goal index): every (sampler, steps) decodes the same base
points; the distance is the mean over samples of ``|x - x_ref|`` in the prior's unit design
space, ``x_ref`` from DDIM with 1000 steps; the energies are the ground truth's (mean and best
of the 16); the time is ``Prior.sample`` of 16 designs in this process on one torch thread,
timed alternately over the settings (median of ``--repeats``), so load hits all alike.
Usage::

    .venv/bin/python bench/sampler_steps.py --json docs/figures/sampler/sampler_steps.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from diffdesign_ros.diffusion.prior import default_weights, load_prior
from diffdesign_ros.experiments.efficiency import heldout_goals
from diffdesign_ros.experiments.records import file_hash
from diffdesign_ros.physics import GroundTruthSimulator, load_task

SETTINGS = (('ddim', 8), ('ddim', 16), ('ddim', 32), ('dpm2m', 6), ('dpm2m', 8), ('dpm2m', 10),
            ('dpm2m', 12), ('dpm2m', 16))


def main(argv=None) -> int:
    """Measure every setting; print a table; write JSON with ``--json``."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--variants', nargs='+', default=['contain', 'contain_shift'])
    ap.add_argument('--goals', type=int, default=8)
    ap.add_argument('--n', type=int, default=16)
    ap.add_argument('--repeats', type=int, default=30)
    ap.add_argument('--json', help='write the results here')
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sim = GroundTruthSimulator()
    rows = []
    for variant in args.variants:
        prior = load_prior('', variant)
        for gi, g in enumerate(heldout_goals(variant, args.goals)):
            task = load_task(variant, goal=g)
            ref = prior.sample(task, args.n, steps=1000, seed=gi)
            for sampler, steps in SETTINGS:
                x = prior.sample(task, args.n, steps=steps, seed=gi, sampler=sampler)
                e = sim.energy(task, x)
                dist = np.linalg.norm(prior.scaler.to_unit(x) - prior.scaler.to_unit(ref), axis=1)
                rows.append({'variant': variant, 'goal_index': gi, 'sampler': sampler,
                             'steps': steps, 'distance': float(dist.mean()),
                             'mean_energy': float(e.mean()), 'best_energy': float(e.min())})
    task = load_task(args.variants[0], goal=heldout_goals(args.variants[0], 1)[0])
    prior = load_prior('', args.variants[0])
    times = {s: [] for s in SETTINGS}
    for _ in range(args.repeats):
        for sampler, steps in SETTINGS:
            start = time.perf_counter()
            prior.sample(task, args.n, steps=steps, sampler=sampler)
            times[(sampler, steps)].append(time.perf_counter() - start)
    summary = []
    for variant in args.variants:
        for sampler, steps in SETTINGS:
            sel = [r for r in rows if (r['variant'], r['sampler'], r['steps'])
                   == (variant, sampler, steps)]
            summary.append({
                'variant': variant, 'sampler': sampler, 'steps': steps, 'goals': len(sel),
                **{k: float(np.mean([r[k] for r in sel]))
                   for k in ('distance', 'mean_energy', 'best_energy')},
                'sd_mean_energy': float(np.std([r['mean_energy'] for r in sel])),
                'ms_median': 1e3 * float(np.median(times[(sampler, steps)]))})
    print('| task | sampler | steps | distance to ODE | mean energy | best energy | ms (16) |')
    print('| --- | --- | ---: | ---: | ---: | ---: | ---: |')
    for s in summary:
        print(f"| {s['variant']} | {s['sampler']} | {s['steps']} | {s['distance']:.3f} | "
              f"{s['mean_energy']:.3f} +- {s['sd_mean_energy']:.3f} | {s['best_energy']:.3f} | "
              f"{s['ms_median']:.1f} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        priors = {v: file_hash(default_weights(v)) for v in args.variants}  # what was measured
        Path(args.json).write_text(json.dumps({'settings': vars(args), 'priors': priors,
                                               'summary': summary, 'rows': rows}, indent=1))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
