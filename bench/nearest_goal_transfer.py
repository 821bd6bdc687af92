"""Do the training data's best designs carry to new goals? The prior's data, without the prior.

A diffusion prior conditioned on cost percentile 0 is asked for the best designs of its data,
at goals c it never saw. This script measures what the data alone gives there: for every goal
of a study (``<study>/runs/*.json`` as ``diffdesign study cost-vs-calls`` writes them) it takes
the ``--top`` best designs of each of the ``--nearest`` training goals closest to it (from a
``dataset build`` file) and simulates them at the new goal on the ground truth:
``nearest x top`` calls. It prints, paired by goal (mean +- standard error), the best of
those designs minus the study's labels' bests (random search after 1000 calls, the prior
after 64 by default), and writes every energy to ``--out``.

If the data's best designs, moved to the nearest goals, beat what the prior samples there,
the prior does not reproduce the top of its data, and training that puts more weight on that
top is the lever (``diffdesign train prior --top-percentile --top-share``).

Usage:
    python bench/nearest_goal_transfer.py docs/figures/contain_32_goals data/prior/contain.npz \
        --out docs/figures/contain_32_goals/nearest_goal_transfer.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from diffdesign_ros.bags.dataset import Dataset
from diffdesign_ros.experiments.efficiency import best_at
from diffdesign_ros.experiments.records import runs_by_label
from diffdesign_ros.experiments.reports import mean_se
from diffdesign_ros.physics.simulator import GroundTruthSimulator
from diffdesign_ros.physics.tasks import load_task


def top_by_goal(ds: Dataset, task_name: str, top: int) -> tuple[np.ndarray, np.ndarray]:
    """Training goals ``[G, 2]`` and each one's ``top`` best designs ``[G, top, D]``."""
    rows = ds.task_index == list(ds.task_names).index(task_name)
    goals = np.unique(ds.goals[rows], axis=0)
    best = []
    for g in goals:
        mine = np.flatnonzero(rows & np.all(ds.goals == g, axis=1))
        if len(mine) < top:
            raise ValueError(f'goal {g.tolist()} has {len(mine)} designs, fewer than --top')
        best.append(ds.designs[mine[np.argsort(ds.energies[mine], kind='stable')[:top]]])
    return goals, np.stack(best)


def main(argv=None) -> int:
    """Entry point; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('study', type=Path, help='a study folder with runs/*.json')
    ap.add_argument('data', type=Path, help='the training dataset (.npz of dataset build)')
    ap.add_argument('--variant', default='contain', help='the variant (task) to take')
    ap.add_argument('--nearest', type=int, default=4, help='training goals a new goal takes')
    ap.add_argument('--top', type=int, default=16, help='best designs of each of them')
    ap.add_argument('--against', nargs='+', default=['random@1000', 'diffusion_ps@64'],
                    metavar='LABEL@CALLS', help="the study's bests to compare with")
    ap.add_argument('--out', type=Path, help='JSON of every energy')
    args = ap.parse_args(argv)
    if args.nearest < 1 or args.top < 1:
        ap.error('--nearest and --top must be >= 1')
    against = []
    for item in args.against:
        label, _, calls = item.partition('@')
        if not label or not calls.isdigit() or int(calls) < 1:
            ap.error(f'--against takes LABEL@CALLS with CALLS >= 1, got {item!r}')
        against.append((label, int(calls)))
    by = runs_by_label(args.study, args.variant)
    missing = sorted({lab for lab, _ in against} - set(by))
    if missing:
        ap.error(f'labels {missing} are not in {args.study} (it has {sorted(by)})')
    runs: dict[int, dict] = {}  # goal index -> {'goal', label: run}
    for label, per_goal in by.items():
        for gi, run in per_goal.items():
            runs.setdefault(gi, {'goal': run['goal']})[label] = run
    ds = Dataset.load(args.data)
    if args.variant not in ds.task_names:
        ap.error(f'{args.data} holds {list(ds.task_names)}, not {args.variant}')
    goals, best = top_by_goal(ds, args.variant, args.top)
    sim = GroundTruthSimulator()
    rows = {}
    for gi in tqdm(sorted(runs), desc='goals', unit='goal'):
        goal = np.asarray(runs[gi]['goal'], float)
        dist = np.linalg.norm(goals - goal, axis=1)
        near = np.argsort(dist, kind='stable')[:args.nearest]
        task = load_task(args.variant, goal=tuple(goal))
        e = sim.energy(task, best[near].reshape(-1, best.shape[-1]))
        rows[gi] = {'distances': dist[near].tolist(), 'energies': e.tolist(),
                    **{f'{lab}@{c}': best_at(runs[gi][lab], c) for lab, c in against
                       if lab in runs[gi]}}
    if args.out:
        args.out.write_text(json.dumps({'settings': {
            'study': str(args.study), 'data': str(args.data), 'variant': args.variant,
            'nearest': args.nearest, 'top': args.top}, 'goals': rows}, indent=1) + '\n')
    transfer = {gi: min(r['energies']) for gi, r in rows.items()}
    first = {gi: min(r['energies'][::args.top]) for gi, r in rows.items()}
    print(f'{len(rows)} goals; the data\'s best designs at the {args.nearest} nearest training '
          f'goals (median distance {np.median([r["distances"][0] for r in rows.values()]):.3f}'
          ' to the nearest)\n')
    print('| designs (calls) | best energy | ' + ' | '.join(
        f'minus {lab}@{c}' for lab, c in against) + ' |')
    print('| --- | ---: |' + ' ---: |' * len(against))
    for name, val in ((f'top {args.top} of each ({args.nearest * args.top})', transfer),
                      (f'the best of each ({args.nearest})', first)):
        cells = []
        for lab, c in against:
            gs = [gi for gi in rows if f'{lab}@{c}' in rows[gi]]
            cells.append(mean_se([val[gi] - rows[gi][f'{lab}@{c}'] for gi in gs]))
        print(f'| {name} | {np.mean(list(val.values())):.4f} | ' + ' | '.join(cells) + ' |')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
