r"""One table of paired gaps from scored scenes: priors side by side, and their differences.

Reads records of ``bench/paired_bags.py`` (``{'runs': {scene: {'METHOD@CALLS': best}}}``).
Each ``--pair A:B`` is a row: the gap A - B on every scene (lower: A is better). Each column is
either ``--column NAME=FILE[,FILE...]`` (the scenes of those records together, the mean +-
standard error of the row's gap over them, and on how many scenes it is at most 0) or
``--diff NAME=X:Y`` (column X's gap minus column Y's, paired by scene; both columns must hold
the same scenes). Columns are printed in the order given. Used by the scene-prior scripts
(``bench/scene_prior_round.sh``, ``scene_prior_members.sh``, ``scene_prior_shift.sh``) to set
a prior's round beside the prior before it; runs nothing.

Usage:
    python bench/paired_gaps.py --title 'on 32 scenes' --pair diffusion_ps@16:cmaes@64 \
        --column before=old.json --column round=new.json --diff 'round - before=round:before'
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def merged_runs(paths: list[Path]) -> dict[str, dict[str, float]]:
    """Return the runs of several records by scene; ValueError if a scene is in two or none."""
    runs: dict[str, dict[str, float]] = {}
    for path in paths:
        try:
            scored = json.loads(path.read_text())['runs'].items()
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f'{path}: not a record of bench/paired_bags.py ({exc!r})') from None
        for scene, bests in scored:
            if scene in runs:
                raise ValueError(f'scene {scene!r} is in two records of one column ({path})')
            runs[scene] = bests
    if not runs:
        raise ValueError(f'no scored scene in {", ".join(map(str, paths))}')
    return runs


def gaps(runs: dict[str, dict[str, float]], a: str, b: str) -> dict[str, float]:
    """Return ``a - b`` on every scene; ValueError names a scene that lacks ``a`` or ``b``."""
    for scene, r in runs.items():
        if a not in r or b not in r:
            raise ValueError(f'scene {scene!r} has no {a if a not in r else b!r} (it holds '
                             f'{sorted(r)})')
    return {s: r[a] - r[b] for s, r in runs.items()}


def cell(values) -> str:
    """Return ``mean +- standard error (scenes at most 0/scenes)`` of ``values``."""
    x = np.asarray(list(values), float)
    se = x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float('nan')  # none for 1 scene
    return f'{x.mean():+.3f} +- {se:.3f} ({(x <= 0).sum()}/{len(x)})'


def table(title: str, pairs: list[tuple[str, str]], columns: list[tuple[str, str, object]]
          ) -> str:
    """Return the Markdown table; ``columns``: ``(kind, name, files or (x, y))`` in order."""
    rows = []
    for a, b in pairs:
        by_name: dict[str, dict[str, float]] = {}
        cells = []
        for kind, name, what in columns:
            if kind == 'column':
                by_name[name] = gaps(merged_runs(what), a, b)
                cells.append(cell(by_name[name].values()))
                continue
            x, y = what
            if x not in by_name or y not in by_name:
                raise ValueError(f'--diff {name}: {x!r} and {y!r} must be --columns given '
                                 'before it')
            if by_name[x].keys() != by_name[y].keys():
                raise ValueError(f'--diff {name}: columns {x!r} and {y!r} hold different '
                                 'scenes; a paired difference needs the same ones')
            cells.append(cell(by_name[x][s] - by_name[y][s] for s in by_name[x]))
        rows.append(f'| {a} - {b} | ' + ' | '.join(cells) + ' |')
    head = [f'| {title} | ' + ' | '.join(name for _, name, _ in columns) + ' |',
            '| --- |' + ' ---: |' * len(columns)]
    return '\n'.join(head + rows)


def _named(text: str) -> tuple[str, str]:
    name, sep, value = text.partition('=')
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f'expected NAME=VALUE, got {text!r}')
    return name, value


def _column(text: str) -> tuple[str, str, list[Path]]:
    name, files = _named(text)
    paths = [Path(f) for f in files.split(',')]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise argparse.ArgumentTypeError(f'{name}: no record at {", ".join(missing)}')
    return 'column', name, paths


def _diff(text: str) -> tuple[str, str, tuple[str, str]]:
    name, xy = _named(text)
    x, sep, y = xy.partition(':')
    if not sep or not x or not y:
        raise argparse.ArgumentTypeError(f'expected NAME=X:Y (two column names), got {text!r}')
    return 'diff', name, (x, y)


def _pair(text: str) -> tuple[str, str]:
    a, sep, b = text.partition(':')
    if not sep or '@' not in a or '@' not in b:
        raise argparse.ArgumentTypeError(f'expected METHOD@CALLS:METHOD@CALLS, got {text!r}')
    return a, b


def main(argv: list[str] | None = None) -> int:
    """Print the table; exit 2 on records that cannot be paired."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--title', required=True, help="the table's first heading")
    p.add_argument('--pair', type=_pair, action='append', required=True,
                   help='a row: A@N:B@M, the gap A - B (repeatable)')
    p.add_argument('--column', type=_column, action='append', dest='columns', default=[],
                   help='NAME=FILE[,FILE...]: the gap over these records\' scenes')
    p.add_argument('--diff', type=_diff, action='append', dest='columns',
                   help='NAME=X:Y: column X minus column Y, paired by scene')
    args = p.parse_args(argv)
    if not args.columns:
        p.error('give at least one --column')
    try:
        print(table(args.title, args.pair, args.columns))
    except ValueError as exc:
        print(f'paired_gaps: {exc}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
