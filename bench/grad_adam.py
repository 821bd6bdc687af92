"""Adam on the ground truth's own gradients from random designs, on held-out Contain goals.

The baselines' run loop and records (:mod:`diffdesign_ros.experiments.baselines`): 8 held-out goals
of seed 4242, Adam (batch 8, lr 0.03) on ``GroundTruthSimulator.energy_and_grad`` with a small
budget, best designs re-scored on the learned model. Counts the runs whose ground-truth best
fell below their random start (the best of the first batch), and by at least the baselines'
``fail_margin``.

    .venv/bin/python bench/grad_adam.py --budget 64 --out docs/grad/adam
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from diffdesign_ros.experiments.baselines import BaselineConfig, run_baselines, save
from diffdesign_ros.learned import LearnedSimulator
from diffdesign_ros.physics.simulator import GroundTruthSimulator


def main(argv=None) -> int:
    """Run the campaign (resumable) and write the summary and the improvement counts."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--budget', type=int, default=64)
    ap.add_argument('--n-tasks', type=int, default=8)
    ap.add_argument('--out', default='docs/grad/adam')
    args = ap.parse_args(argv)
    b = args.budget
    cfg = BaselineConfig(variants=('contain',), methods=('adam',), n_tasks=args.n_tasks,
                         budget=b, checkpoints=tuple(sorted({8, b // 4, b // 2, b})),
                         options={'adam': {'batch': 8, 'lr': 0.03}},
                         backends={'adam': 'ground_truth'})
    out = Path(args.out)
    summary = run_baselines(cfg, LearnedSimulator(), GroundTruthSimulator(),
                            runs_dir=out / 'runs', progress=False)
    save(summary, out)
    runs = summary['runs']
    gains = [r['initial_ground_truth'] - r['ground_truth'][-1] for r in runs]
    counts = {'runs': len(runs), 'fell_below_start': sum(g > 0 for g in gains),
              'fell_by_fail_margin': sum(g >= cfg.fail_margin for g in gains),
              'gains': gains}
    (out / 'improvement.json').write_text(json.dumps(counts, indent=1) + '\n')
    print(json.dumps(counts))
    return 0


if __name__ == '__main__':
    sys.exit(main())
