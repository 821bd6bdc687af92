"""Where the prior's samples fall: their ground-truth energies against the training data's.

For training goals c (whose runs are in the dataset) each sample's energy is placed among the
dataset's designs of the same c (its cost percentile there: 0 = better than every training
design of that c); for held-out goals the samples are compared with random designs of the same
count. Usage::

    python bench/prior_samples.py --data data/prior/contain.npz --task contain --n 16 --json
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from diffdesign_ros.bags.dataset import Dataset
from diffdesign_ros.diffusion.prior import load_prior
from diffdesign_ros.experiments.efficiency import heldout_goals
from diffdesign_ros.physics import GroundTruthSimulator, load_task


def main(argv=None) -> int:
    """Run the comparison and print a table (or JSON)."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--data', required=True, help='the dataset the prior was trained on')
    ap.add_argument('--task', default='contain')
    ap.add_argument('--weights', default='', help="prior (default: the task's shipped one)")
    ap.add_argument('--n', type=int, default=16, help='samples per goal')
    ap.add_argument('--train-goals', type=int, default=6, help='training goals to use')
    ap.add_argument('--heldout-goals', type=int, default=8)
    ap.add_argument('--cfg-scale', type=float, default=2.0)
    ap.add_argument('--percentile', type=float, default=0.0)
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args(argv)
    ds = Dataset.load(args.data)
    prior = load_prior(args.weights, args.task)
    sim = GroundTruthSimulator()
    ti = ds.task_names.index(args.task)
    goals = np.unique(ds.goals[ds.task_index == ti], axis=0)[:args.train_goals]
    rows = []
    for kind, gs in (('train', [tuple(g) for g in goals]),
                     ('heldout', heldout_goals(args.task, args.heldout_goals))):
        for gi, g in enumerate(gs):
            task = load_task(args.task, goal=g)
            x = prior.sample(task, args.n, percentile=args.percentile,
                             cfg_scale=args.cfg_scale, seed=gi)
            e = sim.energy(task, x)
            row = {'kind': kind, 'goal': [float(v) for v in g], 'mean': float(e.mean()),
                   'best': float(e.min())}
            if kind == 'train':
                ref = np.sort(ds.energies[(ds.task_index == ti) & (ds.goals == g).all(1)])
                row['train_best'] = float(ref[0])
                row['train_top10'] = float(ref[min(9, len(ref) - 1)])
                row['sample_percentiles'] = (np.searchsorted(ref, e) / len(ref)).round(3).tolist()
            else:
                r = sim.energy(task, task.random_design(args.n, seed=gi))
                row['random_mean'], row['random_best'] = float(r.mean()), float(r.min())
            rows.append(row)
            if not args.json:
                extra = (f"train best {row['train_best']:.3f}, median sample percentile "
                         f"{np.median(row['sample_percentiles']):.2f}" if kind == 'train' else
                         f"random mean {row['random_mean']:.3f} best {row['random_best']:.3f}")
                print(f"{kind:8s} c=({g[0]:.3f}, {g[1]:.3f}) samples mean {row['mean']:.3f} "
                      f"best {row['best']:.3f}; {extra}", flush=True)
    if args.json:
        print(json.dumps({'settings': vars(args), 'rows': rows}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
