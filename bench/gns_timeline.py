"""Where along the rollout the learned energy ranking is lost, and what happens at impact.

Two measurements on held-out designs of ``out/gns_data`` (``diffdesign data gns``):

1. **Timeline of full learned rollouts.** At frames t of the rollout: the Spearman
   correlation of the learned and the true energy *of frame t* (as if the rollout ended
   there), the Spearman of the true energy of frame t with the true *final* energy (how early
   the ground truth's own ranking is decided), the mean Chamfer distance of the particle sets,
   the ratio of the mean particle speed, learned / true, and the mean offset of the water's
   centre of mass, learned - true (x and y).
2. **Short rollouts from true states.** From the true history at ``t0`` (before impact, and
   after it), ``K`` learned steps: mean position error and speed ratio per step. A one-step
   model that is unbiased from true histories can still lose speed in its own rollouts.

Usage: ``.venv/bin/python bench/gns_timeline.py [--weights W] [--tasks contain ramp]
[--n 32] [--png out/gns_timeline.png] [--json]`` (about a minute per task on one thread).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from diffdesign_ros.learned.dataset import TaskData, load_split
from diffdesign_ros.learned.evaluate import chamfer, spearman
from diffdesign_ros.learned.simulator import LearnedSimulator, scene_geometry, walls
from diffdesign_ros.physics.energy import energy

FRAMES = (10, 20, 25, 30, 40, 60, 80, 100, 120, 150)
STARTS = (15, 40)  # before impact on the tool (frames ~17-30), and after it
SHORT_STEPS = 15


def speed(frames: np.ndarray, t: int) -> float:
    """Mean particle displacement per frame at frame ``t``; ``frames`` ``[T + 1, B, N, 2]``."""
    return float(np.linalg.norm(frames[t] - frames[t - 1], axis=-1).mean())


def timeline(sim: LearnedSimulator, d: TaskData, n: int) -> list[dict]:
    """Rows of measurement 1 for the first ``n`` designs of the held-out split ``d``."""
    learned = sim.rollout(d.task, d.designs[:n], return_frames=True).frames
    true = np.transpose(d.frames[:n], (1, 0, 2, 3))
    e_final = energy(d.task, true[-1])
    rows = []
    for t in FRAMES:
        e_l, e_t = energy(d.task, learned[t]), energy(d.task, true[t])
        rows.append({'frame': t, 'spearman_learned_vs_true': round(spearman(e_l, e_t), 3),
                     'spearman_true_vs_true_final': round(spearman(e_t, e_final), 3),
                     'chamfer': round(float(chamfer(learned[t], true[t]).mean()), 4),
                     'speed_ratio': round(speed(learned, t) / speed(true, t), 3),
                     'com_dx': round(float((learned[t, ..., 0] - true[t, ..., 0]).mean()), 4),
                     'com_dy': round(float((learned[t, ..., 1] - true[t, ..., 1]).mean()), 4),
                     'true_energy_std': round(float(e_t.std()), 4)})
    return rows


@torch.no_grad()
def short_rollouts(sim: LearnedSimulator, d: TaskData, n: int) -> dict:
    """Measurement 2 on the held-out split ``d``: ``{t0: [{'frame', 'pos_err', ...}]}``."""
    m, task = sim.model, d.task
    c = m.cfg.history
    x = torch.as_tensor(d.designs[:n], dtype=sim.dtype)
    f = torch.as_tensor(d.frames[:n], dtype=sim.dtype)
    kin, kt, segs = scene_geometry(task, x, m.cfg.kinematic_spacing)
    full = torch.full((n,), c, dtype=torch.long)
    out = {}
    for t0 in STARTS:
        hist = f[:, [t0 - j for j in range(c, -1, -1)]].permute(0, 2, 1, 3)
        rows = []
        for i in range(1, SHORT_STEPS + 1):
            hist = m.step(hist, kin, kt, segs, walls(task), task.sim.tool_radius, full)
            t = t0 + i
            v_l = (hist[:, :, -1] - hist[:, :, -2]).norm(dim=-1).mean()
            v_t = (f[:, t] - f[:, t - 1]).norm(dim=-1).mean()
            rows.append({'frame': t, 'speed_ratio': round(float(v_l / v_t), 3),
                         'pos_err': round(float((hist[:, :, -1] - f[:, t]).norm(dim=-1).mean()),
                                          4)})
        out[t0] = rows
    return out


def plot(results: dict, path: str) -> None:
    """Spearman, speed ratio and Chamfer against the frame, one line per task."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    for name, res in results.items():
        rows = res['timeline']
        t = [r['frame'] for r in rows]
        line, = ax[0].plot(t, [r['spearman_learned_vs_true'] for r in rows], label=name)
        ax[0].plot(t, [r['spearman_true_vs_true_final'] for r in rows], ':',
                   color=line.get_color())
        ax[1].plot(t, [r['speed_ratio'] for r in rows], color=line.get_color(), label=name)
        ax[2].plot(t, [r['chamfer'] for r in rows], color=line.get_color(), label=name)
    ax[0].set_title('energy Spearman at frame t\n(solid: learned vs true, dotted: true vs final)')
    ax[1].set_title('mean speed, learned / true')
    ax[2].set_title('Chamfer distance to the true particles')
    for a in ax:
        a.set_xlabel('frame')
        a.grid(alpha=0.3)
    ax[1].axhline(1.0, color='k', lw=0.5)
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    """Print (or write as JSON) both measurements per task; optionally plot the timeline."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--weights', help='weights file (default: the shipped file)')
    ap.add_argument('--tasks', nargs='*', default=['contain', 'ramp', 'obstacle'])
    ap.add_argument('--n', type=int, default=32, help='held-out designs per task')
    ap.add_argument('--data-dir', default='out/gns_data')
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--png', help='write the timeline plot here')
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sim = LearnedSimulator(args.weights)
    if sim.config.frame_stride != 1:
        raise SystemExit('this diagnostic assumes frame_stride 1')
    results = {}
    for name in args.tasks:
        d = load_split(args.data_dir, name, 'heldout')
        results[name] = {'timeline': timeline(sim, d, args.n)}
        if name == args.tasks[0]:  # the short rollouts once: tasks share the physics
            results[name]['short_rollouts'] = short_rollouts(sim, d, min(args.n, 16))
    if args.png:
        plot(results, args.png)
    if args.json:
        print(json.dumps({'weights': str(sim.weights_path), 'n': args.n, 'results': results}))
        return
    for name, res in results.items():
        for r in res['timeline']:
            print(name, r)
        for t0, rows in res.get('short_rollouts', {}).items():
            print(f'{name} from true state at {t0}:',
                  ' '.join(f"{r['frame']}:{r['speed_ratio']}/{r['pos_err']}" for r in rows))


if __name__ == '__main__':
    main()
