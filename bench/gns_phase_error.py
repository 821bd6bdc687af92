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
from diffdesign_ros.learned.simulator import LearnedSimulator, scene_geometry, walls

PHASES = (('free fall', 3, 12), ('impact', 12, 30), ('spreading', 30, 60), ('late', 60, 150))


def phase_errors(sim: LearnedSimulator, task_name: str, n: int, data_dir: str) -> list[dict]:
    """Return per phase the mean one-step position error and mean true acceleration size."""
    model, cfg = sim.model, sim.config
    if cfg.frame_stride != 1:
        raise SystemExit('this diagnostic assumes frame_stride 1')
    d = load_split(data_dir, task_name, 'heldout')
    x = torch.as_tensor(d.designs[:n], dtype=torch.float32)
    f = torch.as_tensor(d.frames[:n], dtype=torch.float32)  # [R, F + 1, N, 2]
    kin, kt, segs = scene_geometry(d.task, x, cfg.kinematic_spacing)
    err, acc = [], []
    with torch.no_grad():
        for t in range(d.task.sim.frames):
            idx = [max(t - j, 0) for j in range(cfg.history, -1, -1)]
            hist = f[:, idx].permute(0, 2, 1, 3)
            nv = torch.full((len(x),), min(t, cfg.history), dtype=torch.long)
            out = model.step(hist, kin, kt, segs, walls(d.task), d.task.sim.tool_radius, nv)
            err.append(float((out[:, :, -1] - f[:, t + 1]).norm(dim=-1).mean()))
            a = f[:, t + 1] - 2 * f[:, t] + f[:, max(t - 1, 0)]
            acc.append(float(a.norm(dim=-1).mean()))
    rows = []
    for name, lo, hi in PHASES:
        e, a = sum(err[lo:hi]) / (hi - lo), sum(acc[lo:hi]) / (hi - lo)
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
