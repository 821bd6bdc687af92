"""What Adam's learned gradients are worth, at the exact starts of the baseline runs.

The paper (section "Simple task") says Adam fails on Contain with the x/y shift because for
many shifts the tool never meets the fluid, so the energy has no gradient. This script checks
that mechanism, and the quality of the gradient where there is one, for the starts of the
baseline runs (``diffdesign baselines``: Adam, batch 8, random init, run seed = goal index,
held-out goals of seed 4242):

* **ground-truth contact**: a design touches the water if, at some frame of its ground-truth
  rollout, a fluid particle comes within ``--contact`` of a tool segment;
* **learned gradient**: the norm of ``dE/dx`` of the learned simulator (what Adam steps on);
  it is exactly zero when no fluid particle ever comes within the model's reach of the tool;
* **descent**: the share of designs whose energy (learned, and ground truth) drops after a
  step of length ``eta`` (radians / design units, Adam's ``lr`` is 0.03) along ``-dE/dx``,
  against a step along a random direction (about half drop by chance);
* **finite differences** (first ``--fd-goals`` goals): the cosine between ``dE/dx`` and the
  central difference of the learned energy with step ``--fd-h`` per coordinate, which says
  whether the autograd gradient describes the energy at the scale Adam moves on.

Usage: ``.venv/bin/python bench/adam_gradients.py [--goals 8] [--fd-goals 2] [--weights W]
[--json]``
(about 10 min per variant on one thread, most of it the finite differences).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from diffdesign_ros.experiments.baselines import BaselineConfig, heldout_goals
from diffdesign_ros.learned.model import closest_points
from diffdesign_ros.learned.simulator import LearnedSimulator
from diffdesign_ros.optim.methods import AdamOptions, adam_init
from diffdesign_ros.physics.simulator import GroundTruthSimulator
from diffdesign_ros.physics.tasks import load_task


def tool_distance(frames: np.ndarray, tool: np.ndarray) -> np.ndarray:
    """Distance of every fluid particle ``[F, N, 2]`` to the nearest tool segment ``[K, 2, 2]``.

    The model's own closest-point query (:func:`diffdesign_ros.learned.model.closest_points`),
    with the frames as its batch.
    """
    seg = torch.as_tensor(tool, dtype=torch.float64).expand(len(frames), -1, -1, -1)
    return closest_points(torch.as_tensor(frames, dtype=torch.float64), seg)[1].numpy()


def fd_gradient(learned, task, x: np.ndarray, h: float) -> np.ndarray:
    """Central differences of the learned energy, ``[B, D]`` (2 D rollouts per design)."""
    b, d = x.shape
    eye = np.eye(d) * h
    probes = np.concatenate([x[:, None] + eye[None], x[:, None] - eye[None]], 1)  # [B, 2D, D]
    e = learned.energy(task, np.clip(probes.reshape(-1, d), task.lower, task.upper))
    e = e.reshape(b, 2, d)
    return (e[:, 0] - e[:, 1]) / (2 * h)


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine similarity (0 where a row is zero)."""
    den = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return np.where(den > 0, (a * b).sum(1) / np.where(den > 0, den, 1.0), 0.0)


def measure(variant: str, goals: int, contact: float, etas: tuple[float, ...], fd_goals: int,
            fd_h: float, learned, gt) -> dict:
    """Contact, descent and finite-difference figures of the Adam starts of ``goals`` runs."""
    batch = BaselineConfig().options['adam']['batch']
    rng = np.random.default_rng(0)
    rows, drops, cosines = [], {}, []
    for gi, goal in enumerate(heldout_goals(variant, goals, BaselineConfig().seed)):
        task = load_task(variant, goal=goal)
        x = adam_init(task, AdamOptions(batch=batch, init='random'), gi).x.detach().numpy()
        roll = gt.rollout(task, x, return_frames=True)
        e_l, g = learned.energy_and_grad(task, x)
        e_gt = gt.energy(task, x)
        norm = np.linalg.norm(g, axis=1)
        for j in range(len(x)):
            d = tool_distance(roll.frames[:, j], roll.segments[j, :roll.n_tool_segments])
            rows.append({'goal': gi, 'touch': bool((d < contact).any()),
                         'closest': float(d.min()), 'grad_norm': float(norm[j])})
        unit = g / np.where(norm > 0, norm, 1.0)[:, None]
        rand = rng.normal(size=g.shape)
        rand /= np.linalg.norm(rand, axis=1, keepdims=True)
        for name, direction in (('gradient', unit), ('random', rand)):
            for eta in etas:
                step = np.clip(x - eta * direction, task.lower, task.upper)
                for kind, model, e0 in (('learned', learned, e_l), ('ground_truth', gt, e_gt)):
                    drop = model.energy(task, step) < e0
                    drops.setdefault(f'{name}/{kind}/{eta:g}', []).extend(drop.tolist())
        if gi < fd_goals:
            cosines.extend(cosine(g, fd_gradient(learned, task, x, fd_h)).tolist())
    touch = np.array([r['touch'] for r in rows])
    zero = np.array([r['grad_norm'] == 0.0 for r in rows])
    return {'variant': variant, 'designs': len(rows), 'touch': int(touch.sum()),
            'zero_grad': int(zero.sum()), 'zero_grad_and_no_touch': int((zero & ~touch).sum()),
            'median_grad_norm': float(np.median([r['grad_norm'] for r in rows])),
            'drop_share': {k: float(np.mean(v)) for k, v in drops.items()},
            'fd_h': fd_h, 'fd_cosine': cosines, 'rows': rows}


def main() -> None:
    """Measure both Contain variants and print a table (or JSON)."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--goals', type=int, default=8, help='held-out goals per variant')
    ap.add_argument('--contact', type=float, default=0.02,
                    help='fluid-to-tool distance that counts as contact')
    ap.add_argument('--etas', type=float, nargs='+', default=[0.003, 0.01, 0.03],
                    help='step lengths of the descent test')
    ap.add_argument('--fd-goals', type=int, default=2,
                    help='goals whose 8 starts get a finite-difference gradient')
    ap.add_argument('--fd-h', type=float, default=0.01, help='finite-difference step')
    ap.add_argument('--weights', help='learned simulator weights (default: the shipped file)')
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    learned, gt = LearnedSimulator(args.weights), GroundTruthSimulator()
    etas = tuple(args.etas)
    out = [measure(v, args.goals, args.contact, etas, args.fd_goals, args.fd_h, learned, gt)
           for v in ('contain', 'contain_shift')]
    if args.json:
        print(json.dumps(out))
        return
    print('| variant | Adam starts | touch the water (GT) | dE/dx = 0 (learned) | '
          'zero gradient and no contact | median abs(dE/dx) |')
    print('| --- | ---: | ---: | ---: | ---: | ---: |')
    for r in out:
        print(f'| {r["variant"]} | {r["designs"]} | {r["touch"]} | {r["zero_grad"]} | '
              f'{r["zero_grad_and_no_touch"]} | {r["median_grad_norm"]:.3g} |')
    print('\nShare of starts whose energy drops after a step of length eta:\n')
    print('| variant | direction | energy | ' + ' | '.join(f'eta {e:g}' for e in etas) + ' |')
    print('| --- | --- | --- |' + ' ---: |' * len(etas))
    for r in out:
        for name in ('gradient', 'random'):
            for kind in ('learned', 'ground_truth'):
                cells = [f'{r["drop_share"][f"{name}/{kind}/{e:g}"]:.2f}' for e in etas]
                print(f'| {r["variant"]} | {name} | {kind} | ' + ' | '.join(cells) + ' |')
    print(f'\nCosine of dE/dx and the finite-difference gradient (h = {args.fd_h:g}):\n')
    for r in out:
        c = np.asarray(r['fd_cosine'])
        if len(c):
            print(f'- {r["variant"]}: {len(c)} starts, median {np.median(c):.2f}, '
                  f'min {c.min():.2f}, max {c.max():.2f}')


if __name__ == '__main__':
    main()
