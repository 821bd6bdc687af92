"""Pair runs recorded in bags by (task, goal c, seed) and compare their best energies.

Each ``--pair A@N:B@M`` compares method A's best ground-truth energy after N calls with
method B's after M calls on every (task, c, seed) both ran: mean +- standard error of A - B
(lower is better) and on how many A is at least as good. Used by bench/scene_prior.sh (held-out
scenes) and bench/bootstrap_scenes.sh (bootstrapped priors on scenes outside the family).
Writes OUT (JSON: every run's bests and the pairs) and prints a markdown table.

Usage: python bench/paired_bags.py BAGS_DIR OUT.json --pair diffusion_ps@16:cmaes@64 ...
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from diffdesign_ros.bags import read_run
from diffdesign_ros.bags.plot import best_curve


def best_after(log, calls: int) -> float:
    """Best energy of a run after at most ``calls`` simulator calls (NaN before any)."""
    used, best = best_curve(log)
    k = int(np.searchsorted(used, calls, side='right')) - 1
    return float(best[k]) if k >= 0 else float('nan')


def _side(text: str) -> tuple[str, int]:
    method, _, calls = text.partition('@')
    if not method or not calls.isdigit():
        raise argparse.ArgumentTypeError(f'expected METHOD@CALLS, got {text!r}')
    return method, int(calls)


def main(argv: list[str]) -> int:
    """Collect the bags, print the table, write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('bags', type=Path)
    p.add_argument('out', type=Path)
    p.add_argument('--pair', action='append', required=True, metavar='A@N:B@M')
    args = p.parse_args(argv)
    runs: dict[tuple, dict] = {}
    for bag in sorted(b for b in args.bags.iterdir() if (b / 'metadata.yaml').is_file()):
        log = read_run(bag)
        if log.complete:
            runs.setdefault((log.task, tuple(log.goal), log.seed), {})[log.method] = log
    table, rows = [], {}
    for item in args.pair:
        a, _, b = item.partition(':')
        (ma, na), (mb, nb) = _side(a), _side(b)
        keys = sorted(k for k, m in runs.items() if ma in m and mb in m)
        if len(keys) < 2:
            print(f'{item}: fewer than two (task, c, seed) with both {ma} and {mb}')
            return 1
        ea = np.array([best_after(runs[k][ma], na) for k in keys])
        eb = np.array([best_after(runs[k][mb], nb) for k in keys])
        d = ea - eb
        table.append({'pair': item, 'n': len(keys), 'a': float(ea.mean()), 'b': float(eb.mean()),
                      'mean': float(d.mean()), 'sem': float(d.std(ddof=1) / np.sqrt(len(d))),
                      'wins': int((d <= 0).sum())})
        for k, x, y in zip(keys, ea, eb, strict=True):
            rows.setdefault(f'{k[0]} c={list(k[1])} seed {k[2]}', {}).update(
                {f'{ma}@{na}': x, f'{mb}@{nb}': y})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({'pairs': table, 'runs': rows}, indent=1) + '\n')
    print('| A - B (paired) | n | mean A | mean B | A - B | A at least as good |')
    print('| --- | ---: | ---: | ---: | ---: | ---: |')
    for t in table:
        print(f'| {t["pair"]} | {t["n"]} | {t["a"]:.3f} | {t["b"]:.3f} | '
              f'{t["mean"]:+.3f} +- {t["sem"]:.3f} | {t["wins"]}/{t["n"]} |')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
