"""The prior handed to a local search against the peers, goal by goal: the "fewer calls" claim.

For each task of a cost-vs-calls study it prints, paired by goal (mean +- standard error, and
on how many goals the prior's method is lower), ``PRIOR`` after 64 and after 256 calls minus
each search (``cmaes``, ``bo``, ``cem``, ``random``) after its full budget, minus the
strongest of them (the search measured on every goal whose paired difference is largest: the
peer a user would pick), and minus the best of those searches on each goal (an oracle that
runs all of them, their budgets summed); and the calls CMA-ES needs to reach ``PRIOR``'s
64-call level (median over goals, an unreached goal counting as never; the goals it never
reaches). With ``--per-goal FILE`` it also writes where the prior's method falls short, goal by
goal: the prior's samples (its best after 16 calls) and its best after 64 and 256 calls beside
every search's best after its full budget, sorted by the shortfall at 256. With ``--versus
A:B`` it also prints label A's best after its full budget minus B's, paired on the goals both
ran (a search measured on some goals only, such as BO, against another). Reads
``<study>/runs/*.json``; runs nothing.

Usage:
    python bench/peer_claims.py docs/figures/cost_vs_calls
    python bench/peer_claims.py docs/figures/contain_32_goals --prior diffusion_refine --json x
    python bench/peer_claims.py docs/figures/contain_32_goals --per-goal per_goal.md
    python bench/peer_claims.py docs/figures/cost_vs_calls --versus bo:cmaes
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from diffdesign_ros.experiments.efficiency import best_at, reach_summary
from diffdesign_ros.experiments.records import runs_by_label

SEARCHES = ('cmaes', 'bo', 'cem', 'random')


def paired(a: list[float], b: list[float]) -> dict:
    """Return mean, standard error and the goals where ``a`` is lower, of ``a - b``."""
    d = np.asarray(a, float) - np.asarray(b, float)
    se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float('nan')
    return {'mean': float(d.mean()), 'se': se, 'lower': int((d < 0).sum()), 'n': int(d.size)}


def paired_goals(by: dict, prior: str) -> list[int]:
    """Return the goals of ``prior`` that every search measured on all of them covers.

    A search measured on fewer goals (one still running) is paired on those and joins the best
    where it ran.
    """
    searches = [s for s in SEARCHES if s in by]
    core = [s for s in searches if set(by[prior]) <= set(by[s])] or searches
    return sorted(set(by[prior]).intersection(*(by[s] for s in core)))


def task_claims(by: dict, prior: str, at: tuple[int, ...]) -> dict:
    """Return one task's figures: differences by (calls, search) and CMA-ES's calls to reach."""
    searches = [s for s in SEARCHES if s in by]
    goals = paired_goals(by, prior)
    if not goals:
        return {}
    out = {'goals': len(goals), 'searches': searches, 'budgets': {
        s: max(r['calls'][-1] for r in by[s].values()) for s in searches}, 'diff': {},
        'goals_of': {s: len(set(goals) & set(by[s])) for s in searches}}
    best_of = [min(by[s][g]['best'][-1] for s in searches if g in by[s]) for g in goals]
    full = [s for s in searches if set(goals) <= set(by[s])]  # peers: those on every goal
    for calls in at:
        if any(by[prior][g]['calls'][-1] < calls for g in goals):
            continue
        mine = {g: best_at(by[prior][g], calls) for g in goals}
        row = {}
        for s in searches:
            on = [g for g in goals if g in by[s]]
            if on:
                row[s] = paired([mine[g] for g in on], [by[s][g]['best'][-1] for g in on])
        row['best of them'] = paired(list(mine.values()), best_of)
        if full:
            peer = max(full, key=lambda s: row[s]['mean'])
            row['strongest peer'] = {**row[peer], 'peer': peer}
        out['diff'][calls] = row
    if 'cmaes' in by:
        level = {g: best_at(by[prior][g], 64) for g in goals}
        reach = []
        for g in goals:
            r = by['cmaes'][g]
            hit = [c for c, b in zip(r['calls'], r['best'], strict=True) if b <= level[g] + 1e-12]
            reach.append(hit[0] if hit else None)
        out['cmaes_calls_to_prior64'] = reach
    return out


def versus(by_task: dict, a: str, b: str) -> dict:
    """Return ``a``'s best after its full budget minus ``b``'s, paired by goal where both ran.

    ``by_task``: task -> :func:`runs_by_label`'s label -> goal -> run. One :func:`paired`
    figure a task, and ``'all'`` over every task's goals together (a paired difference is
    taken within its goal, so the tasks' different energy scales do not enter it).
    """
    diffs: dict[str, tuple[list, list]] = {}
    for task, by in by_task.items():
        goals = sorted(set(by.get(a, {})) & set(by.get(b, {})))
        if goals:
            diffs[task] = ([by[a][g]['best'][-1] for g in goals],
                           [by[b][g]['best'][-1] for g in goals])
    out = {task: paired(*d) for task, d in diffs.items()}
    if out:
        out['all'] = paired(sum((d[0] for d in diffs.values()), []),
                            sum((d[1] for d in diffs.values()), []))
    return out


def shortfall_rows(by: dict, prior: str, goals: list[int]) -> list[str]:
    """Return Markdown rows, one a goal: the prior's bests beside each search's, worst first.

    Columns: goal index, goal c (``-`` for a task without one), the prior's best after 16, 64
    and 256 calls, each search's best after its full budget, the search that is best on the
    goal, and the prior's best after its most calls (of 16, 64 and 256) minus that search's
    (positive: short of it).
    """
    searches = [s for s in SEARCHES if s in by]
    rows = []
    for g in goals:
        run = by[prior][g]
        mine = [best_at(run, c) if run['calls'][-1] >= c else float('nan') for c in (16, 64, 256)]
        theirs = {s: by[s][g]['best'][-1] for s in searches if g in by[s]}
        winner = min(theirs, key=theirs.get)
        c = run.get('goal')
        where = '-' if c is None else '(' + ', '.join(f'{x:.3f}' for x in c) + ')'
        cells = [f'{x:+.3f}' if np.isfinite(x) else '-' for x in mine] + [
            f'{theirs[s]:+.3f}' if s in theirs else '-' for s in searches]
        last = next((x for x in reversed(mine) if np.isfinite(x)), float('nan'))
        rows.append((last - theirs[winner], f'| {g} | {where} | ' + ' | '.join(cells)
                     + f' | {winner} | {last - theirs[winner]:+.3f} |'))
    head = (f'| goal | c | {prior} @16 | @64 | @256 | '
            + ' | '.join(f'{s} (full)' for s in searches)
            + ' | best search | @256 minus it |')
    return [head, '| ' + ' | '.join(['---'] * 2 + ['---:'] * (3 + len(searches)) + ['---', '---:'])
            + ' |'] + [r for _, r in sorted(rows, key=lambda x: -x[0])]


def main(argv: list[str] | None = None) -> int:
    """Print the figures of every task of the study; exit 2 without records.

    Also exit 2, before any output, for a ``--versus`` label no task holds, or two labels
    that share no goal.
    """
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('study', type=Path, help='study folder (holding runs/)')
    p.add_argument('--prior', default='diffusion_refine', help='the prior method\'s label')
    p.add_argument('--calls', type=int, nargs='+', default=[64, 256])
    p.add_argument('--json', help="write the figures here too: {'tasks': {task: figures}, "
                   "'versus': {'A:B': {task or 'all': paired}}}")
    p.add_argument('--markdown', action='store_true', help='print one table (BENCHMARKS.md)')
    p.add_argument('--per-goal', type=Path, metavar='FILE',
                   help='write the per-goal tables (where the prior falls short) here')
    p.add_argument('--versus', metavar='A:B', action='append', default=[],
                   help='also print label A minus label B after their full budgets, paired '
                   'on the goals both ran, per task and over all (e.g. bo:cmaes); repeatable')
    args = p.parse_args(argv)
    pairs = [tuple(v.split(':')) for v in args.versus]
    if any(len(x) != 2 or not all(x) for x in pairs):
        p.error(f'--versus takes A:B (two labels), got {args.versus}')
    variants = sorted({json.loads(f.read_text())['settings']['variant']
                       for f in (args.study / 'runs').glob('*.json')})
    if not variants:
        print(f'peer_claims: no run records in {args.study}/runs', file=sys.stderr)
        return 2
    by_task = {v: runs_by_label(args.study, v) for v in variants}
    against = {}
    for a, b in pairs:
        unknown = [x for x in (a, b) if not any(x in by for by in by_task.values())]
        if unknown:
            print(f'peer_claims: --versus {a}:{b}: no run of {" or ".join(unknown)} in '
                  f'{args.study}/runs', file=sys.stderr)
            return 2
        against[a, b] = versus(by_task, a, b)
        if not against[a, b]:
            print(f'peer_claims: --versus {a}:{b}: no goal has runs of both', file=sys.stderr)
            return 2
    blob, where = {}, []
    for v in variants:
        by = by_task[v]
        if args.prior not in by:
            continue
        c = task_claims(by, args.prior, tuple(args.calls))
        if not c:
            continue
        blob[v] = c
        where += [f'\n## {v}\n'] + shortfall_rows(by, args.prior, paired_goals(by, args.prior))
        print(f'== {v}: {c["goals"]} goals; searches at their budgets '
              + ', '.join(f'{s} {n}' for s, n in c['budgets'].items()))
        for calls, row in c['diff'].items():
            cells = '; '.join(f'{s} {d["mean"]:+.4f} +- {d["se"]:.4f} ({d["lower"]}/{d["n"]})'
                              for s, d in row.items())
            print(f'  {args.prior}@{calls} minus: {cells}')
        if 'cmaes_calls_to_prior64' in c:
            reach = c['cmaes_calls_to_prior64']
            median, never = reach_summary(reach)
            per_goal = ' '.join('-' if x is None else str(x) for x in reach)
            print(f'  cmaes calls to reach {args.prior}@64: median {median}, never {never} '
                  f'({per_goal})')
    for (a, b), d in against.items():
        print(f'== {a} minus {b} (full budgets, paired by goal): ' + '; '.join(
            f'{t} {x["mean"]:+.3f} +- {x["se"]:.3f} ({x["lower"]}/{x["n"]})'
            for t, x in d.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(
            {'tasks': blob, 'versus': {f'{a}:{b}': d for (a, b), d in against.items()}},
            indent=1))
    if args.per_goal:
        args.per_goal.write_text(f'# Where {args.prior} falls short, goal by goal\n'
                                 + '\n'.join(where) + '\n')
    if args.markdown:
        print(markdown(blob, args.prior))
    return 0


def markdown(blob: dict, prior: str) -> str:
    """Return the claims of every task as one Markdown table."""
    def cell(d: dict | None) -> str:
        if d is None:
            return '-'
        peer = f', {d["peer"]}' if 'peer' in d else ''
        return f'{d["mean"]:+.3f} +- {d["se"]:.3f} ({d["lower"]}/{d["n"]}{peer})'

    lines = [f'| task | goals | {prior}@64 minus the best search | @256 minus the best search | '
             '@64 minus the strongest peer | @256 minus the strongest peer | CMA-ES calls to '
             '@64 (median; never) |', '| --- | ---: | ---: | ---: | ---: | ---: | ---: |']
    for v, c in blob.items():
        d64, d256 = c['diff'].get(64, {}), c['diff'].get(256, {})
        reach = c.get('cmaes_calls_to_prior64')
        r = '-' if reach is None else '{} ({})'.format(*reach_summary(reach))
        lines.append(f'| {v} | {c["goals"]} | {cell(d64.get("best of them"))} | '
                     f'{cell(d256.get("best of them"))} | {cell(d64.get("strongest peer"))} | '
                     f'{cell(d256.get("strongest peer"))} | {r} |')
    return '\n'.join(lines)


if __name__ == '__main__':
    sys.exit(main())
