"""Where the learned model is wrong: one-step error by phase of the rollout.

From ground-truth history (held-out designs of ``out/gns_data``), every learned step of the
rollout is predicted once. The mean one-step position error is compared with the mean size of
the true per-step acceleration ``x[t+1] - 2 x[t] + x[t-1]`` in four phases of the Contain
rollout (free fall, impact on the tool, spreading, late). A model that had learned the physics
would be nearly exact in free fall, where no neighbour or collider matters.

Usage: ``.venv/bin/python bench/gns_phase_error.py [--task contain] [--n 16] [--weights W]
[--json]`` (a few seconds; needs ``diffdesign data gns``).
"""

from __future__ import annotations

import argparse
import json

import torch

from diffdesign_ros.learned.dataset import load_split
from diffdesign_ros.learned.evaluate import one_step_predictions
from diffdesign_ros.learned.simulator import LearnedSimulator

PHASES = (('free fall', 3, 12), ('impact', 12, 30), ('spreading', 30, 60), ('late', 60, 150))


def phase_errors(sim: LearnedSimulator, task_name: str, n: int, data_dir: str) -> list[dict]:
    """Return per phase the mean one-step position error and mean true acceleration size."""
    if sim.config.frame_stride != 1:
        raise SystemExit('this diagnostic assumes frame_stride 1')
    d = load_split(data_dir, task_name, 'heldout')
    f = torch.as_tensor(d.frames[:n], dtype=sim.dtype)  # [R, F + 1, N, 2]
    err = torch.zeros(d.task.sim.frames)
    for s, pred, true in one_step_predictions(sim, d.task, d.designs[:n], d.frames[:n],
                                              batch=n):
        err[s] = (pred - true).norm(dim=-1).mean()
    t = torch.arange(d.task.sim.frames)  # true acceleration x[t+1] - 2 x[t] + x[t-1]
    acc = (f[:, t + 1] - 2 * f[:, t] + f[:, (t - 1).clamp(min=0)]).norm(dim=-1).mean((0, 2))
    rows = []
    for name, lo, hi in PHASES:
        e, a = float(err[lo:hi].mean()), float(acc[lo:hi].mean())
        rows.append({'phase': name, 'frames': [lo, hi - 1], 'one_step_err': e,
                     'true_acc': a, 'relative': e / a})
    return rows


def main() -> None:
    """Print the table (or JSON)."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--task', default='contain')
    p.add_argument('--n', type=int, default=16, help='held-out designs')
    p.add_argument('--weights', help='weights file (default: shipped)')
    p.add_argument('--data-dir', default='out/gns_data')
    p.add_argument('--json', action='store_true')
    args = p.parse_args()
    rows = phase_errors(LearnedSimulator(args.weights), args.task, args.n, args.data_dir)
    if args.json:
        print(json.dumps({'task': args.task, 'n': args.n, 'phases': rows}))
        return
    for r in rows:
        print(f'{r["phase"]:10s} frames {r["frames"][0]:3d}-{r["frames"][1]:3d}  one-step err '
              f'{r["one_step_err"]:.2e}  |true acc| {r["true_acc"]:.2e}  '
              f'ratio {r["relative"]:.2f}')


if __name__ == '__main__':
    main()
