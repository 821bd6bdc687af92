"""Report of the scene prior on held-out generated scenes: bags in, paired table out.

Reads the evaluation bags of ``bench/scene_prior.sh`` (one CMA-ES run and one diffusion_ps run
of the scene prior on each held-out scene), takes each run's best ground-truth energy after
16, 64 and 256 calls, and pairs them by scene: scene prior @16 - CMA-ES @64 and scene prior
@64 - CMA-ES @256 (mean +- standard error; lower is better; "wins" counts the scenes where
the prior is at least as good). Writes ``<out>/scene_prior.json`` and prints a markdown table.

Usage: python bench/scene_prior.py BAGS_DIR OUT_DIR
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from diffdesign_ros.bags import read_run


def best_after(log, calls: int) -> float:
    """Best energy of a run after at most ``calls`` simulator calls (NaN before any)."""
    used, best = 0, np.inf
    for it in log.iterations:
        used += it.simulator_calls
        if used > calls:
            break
        best = min(best, float(it.energies.min()))
    return float(best) if np.isfinite(best) else float('nan')


def paired(a: np.ndarray, b: np.ndarray) -> dict:
    """Mean and standard error of ``a - b`` and how often ``a <= b``."""
    d = a - b
    return {'mean': float(d.mean()), 'sem': float(d.std(ddof=1) / np.sqrt(len(d))),
            'wins': int((d <= 0).sum()), 'n': int(len(d))}


def main(argv: list[str]) -> int:
    """Collect the bags, print the table, write the JSON."""
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[-1])
        return 2
    bags, out = Path(argv[0]), Path(argv[1])
    runs: dict[str, dict] = {}
    for bag in sorted(p for p in bags.iterdir() if (p / 'metadata.yaml').is_file()):
        log = read_run(bag)
        if log.complete:
            runs.setdefault(log.task, {})[log.method] = log
    scenes = sorted(s for s, m in runs.items() if {'cmaes', 'diffusion_ps'} <= set(m))
    if not scenes:
        print(f'no scene with both a cmaes and a diffusion_ps run in {bags}')
        return 1
    rows = {s: {'prior@16': best_after(runs[s]['diffusion_ps'], 16),
                'prior@64': best_after(runs[s]['diffusion_ps'], 64),
                'cmaes@16': best_after(runs[s]['cmaes'], 16),
                'cmaes@64': best_after(runs[s]['cmaes'], 64),
                'cmaes@256': best_after(runs[s]['cmaes'], 256)} for s in scenes}
    col = {k: np.array([rows[s][k] for s in scenes]) for k in rows[scenes[0]]}
    claims = {'prior@16 - cmaes@64': paired(col['prior@16'], col['cmaes@64']),
              'prior@64 - cmaes@256': paired(col['prior@64'], col['cmaes@256']),
              'prior@16 - cmaes@16': paired(col['prior@16'], col['cmaes@16'])}
    out.mkdir(parents=True, exist_ok=True)
    (out / 'scene_prior.json').write_text(json.dumps(
        {'scenes': rows, 'means': {k: float(v.mean()) for k, v in col.items()},
         'claims': claims}, indent=1) + '\n')
    print(f'{len(scenes)} held-out scenes; ground truth; mean best energy (lower is better)\n')
    print('| ' + ' | '.join(col) + ' |')
    print('| ' + ' | '.join('---:' for _ in col) + ' |')
    print('| ' + ' | '.join(f'{v.mean():.3f}' for v in col.values()) + ' |\n')
    print('| paired by scene | mean +- s.e. | prior at least as good |')
    print('| --- | ---: | ---: |')
    for k, c in claims.items():
        print(f'| {k} | {c["mean"]:+.3f} +- {c["sem"]:.3f} | {c["wins"]}/{c["n"]} |')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
