"""How close the prior's samples come to a search's best design, against random designs.

For goals of a study folder, draw ``--n`` designs from the prior (no simulator call) and as
many random designs, and report the distance in the unit cube over the task's bounds from each
set to the best design of ``--search``'s record and to ``--own``'s. A prior that never comes
nearer to the search's best than random designs do has no mass in that basin, so sampling it
longer or refining its samples locally will not find it. Usage::

    python bench/prior_coverage.py docs/figures/contain_32_goals --goals 24 26 --search bo
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from diffdesign_ros.diffusion.prior import load_prior
from diffdesign_ros.experiments.efficiency import run_id_of
from diffdesign_ros.optim.peers import to_unit
from diffdesign_ros.physics import load_task


def distances(task, designs: np.ndarray, ref) -> np.ndarray:
    """Euclidean distances ``[n]`` in the unit cube from ``designs [n, D]`` to ``ref [D]``."""
    return np.linalg.norm(to_unit(task, designs) - to_unit(task, ref), axis=1)


def main(argv=None) -> int:
    """Print one line a goal: the nearest and median distances of each set to each best."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('study', type=Path, help='a study folder with runs/<task>-<label>-cNN.json')
    ap.add_argument('--task', default='contain')
    ap.add_argument('--goals', type=int, nargs='+', required=True, help='goal indices')
    ap.add_argument('--search', default='bo', help="the label whose best design is the target")
    ap.add_argument('--own', default='diffusion_refine', help="the prior method's label")
    ap.add_argument('--weights', default='', help="prior (default: the task's shipped one)")
    ap.add_argument('--n', type=int, default=4096, help='prior and random designs a goal')
    args = ap.parse_args(argv)
    prior = load_prior(args.weights, args.task)
    for gi in args.goals:
        recs = {}
        for label in (args.search, args.own):
            path = args.study / 'runs' / f'{run_id_of(args.task, label, gi)}.json'
            if not path.is_file():
                ap.error(f'no record {path}')
            recs[label] = json.loads(path.read_text())
        task = load_task(args.task, goal=tuple(recs[args.search]['settings']['goal']))
        sets = {'prior': prior.sample(task, args.n, seed=gi),
                'random': task.random_design(args.n, seed=gi)}
        cells = []
        for label, rec in recs.items():
            best = rec['run']['best_design']
            for name, x in sets.items():
                d = distances(task, x, best)
                cells.append(f'{name} to {label} {d.min():.2f} / {np.median(d):.2f}')
        print(f'c{gi:02d} (nearest / median of {args.n}): ' + '; '.join(cells))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
