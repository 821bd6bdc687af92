"""Paired comparisons of a study's run records, goal by goal (figures the decision records cite).

For each pair ``A:B`` of labels it prints the mean +- standard error over the goals both ran of
A's figure minus B's, and on how many goals A is lower. Figures: the best energy after
``--calls`` calls (``--baseline-calls`` for random search and CEM), and the mean and median
energy of a run's first ``--first`` evaluated designs (its first batches: what a sampler
returns before any search). Reads ``<study>/runs/*.json`` as
``diffdesign study cost-vs-calls`` writes them; runs nothing.

Usage:
    python bench/paired_runs.py docs/figures/contain_32_goals diffusion_ps:random
    python bench/paired_runs.py docs/figures/contain_prior_selection ps_s30000_v4:ps_s10000_v4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from diffdesign_ros.experiments.efficiency import best_at
from diffdesign_ros.experiments.records import runs_by_label

BASELINES = ('random', 'cem', 'cmaes', 'bo')


def figures(run: dict, label: str, args: argparse.Namespace) -> dict[str, float]:
    """Return the run's figures by name."""
    calls = args.baseline_calls if label in BASELINES else args.calls
    first = np.asarray(run.get('energies', [])[:args.first], float)
    nan = float('nan')
    return {f'best@{calls}': best_at(run, calls),
            f'mean of first {args.first}': float(first.mean()) if first.size else nan,
            f'median of first {args.first}': float(np.median(first)) if first.size else nan}


def main(argv: list[str] | None = None) -> int:
    """Print each pair's paired differences; exit 2 for an unknown label."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('study', type=Path, help='study folder (holding runs/)')
    p.add_argument('pairs', nargs='*', metavar='A:B', help='label pairs (none: list labels)')
    p.add_argument('--variant', default='', help="only this variant's runs (task name)")
    p.add_argument('--calls', type=int, default=64, help='calls of the best (default 64)')
    p.add_argument('--baseline-calls', type=int, default=1000,
                   help='calls of the best for random search and CEM (default 1000)')
    p.add_argument('--first', type=int, default=16,
                   help='designs of the first batches for the mean and median (default 16)')
    args = p.parse_intermixed_args(argv)
    try:
        by = runs_by_label(args.study, args.variant)
    except (OSError, ValueError) as exc:
        print(f'paired_runs: {exc}', file=sys.stderr)
        return 2
    for label in sorted(by):
        f = [figures(r, label, args) for r in by[label].values()]
        text = ', '.join(f'{k} {np.nanmean([x[k] for x in f]):.4f}' for k in f[0])
        print(f'{label}: {len(f)} goals; {text}')
    for pair in args.pairs:
        a, sep, b = pair.partition(':')
        if not sep or a not in by or b not in by:
            print(f'paired_runs: {pair!r}: expected A:B of labels in {sorted(by)}',
                  file=sys.stderr)
            return 2
        goals = sorted(set(by[a]) & set(by[b]))
        fa = [figures(by[a][g], a, args) for g in goals]
        fb = [figures(by[b][g], b, args) for g in goals]
        for ka, kb in zip(fa[0], fb[0], strict=True):
            d = np.array([x[ka] - y[kb] for x, y in zip(fa, fb, strict=True)])
            d = d[np.isfinite(d)]
            if d.size < 2:
                continue
            se = d.std(ddof=1) / np.sqrt(d.size)
            print(f'{a} - {b}, {ka}' + (f' vs {kb}' if ka != kb else '')
                  + f': {d.mean():+.4f} +- {se:.4f} ({d.size} goals, lower on {(d < 0).sum()})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
