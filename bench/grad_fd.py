"""Ground-truth design gradients on full rollouts against central finite differences.

For every task and a few random designs: the reverse-mode gradient of
``GroundTruthSimulator.energy_and_grad`` (full backward, truncated windows, adjoint clipping,
the mean gradient over antithetic perturbations) and central differences of the Taichi
energy over every design coordinate at steps 1e-4, 1e-3 and 1e-2. Reports the cosine of each
gradient with each finite-difference gradient and writes JSON.

    .venv/bin/python bench/grad_fd.py --out docs/grad/fd_full.json [--tasks contain ramp]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from diffdesign_ros.physics.simulator import GradOptions, GroundTruthSimulator
from diffdesign_ros.physics.tasks import available_tasks, load_task

STEPS = (1e-4, 1e-3, 1e-2)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine of two vectors (0 if either is zero)."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 0 and nb > 0 else 0.0


def fd_gradients(sim: GroundTruthSimulator, task, x: np.ndarray) -> dict:
    """Central differences of the Taichi energy, ``{step: [B, D]}``, in one batch per step."""
    b, d = x.shape
    out = {}
    for h in STEPS:
        eye = np.eye(d) * h
        xs = np.concatenate([x[:, None] + eye[None], x[:, None] - eye[None]], axis=1)
        e = sim.energy(task, xs.reshape(-1, d)).reshape(b, 2, d)
        out[h] = (e[:, 0] - e[:, 1]) / (2 * h)
    return out


def smoothed(sim, task, x: np.ndarray, m: int, sigma: float, seed: int) -> np.ndarray:
    """Mean reverse-mode gradient over ``m`` antithetic perturbations of each design."""
    rng = np.random.default_rng(seed)
    b, d = x.shape
    eps = rng.standard_normal((b, m // 2, d))
    eps = np.concatenate([eps, -eps], axis=1)
    xs = np.clip(x[:, None] + sigma * eps, task.lower, task.upper).reshape(-1, d)
    _, g = sim.energy_and_grad(task, xs)
    return g.reshape(b, m, d).mean(1)


def main(argv=None) -> int:
    """Run the comparison and write the JSON record."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--tasks', nargs='*', default=None)
    ap.add_argument('--designs', type=int, default=2)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--out', default='docs/grad/fd_full.json')
    args = ap.parse_args(argv)
    sim = GroundTruthSimulator()
    variants = {'full': GradOptions(), 'window_1': GradOptions(window=1),
                'window_5': GradOptions(window=5), 'window_20': GradOptions(window=20),
                'window_50': GradOptions(window=50),
                'clip_1': GradOptions(clip=1.0), 'clip_10': GradOptions(clip=10.0)}
    record = {'steps': list(STEPS), 'designs_per_task': args.designs, 'seed': args.seed,
              'note': 'designs: 0.8 x task.random_design(seed); cosine of each reverse-mode '
                      'gradient with central differences of the Taichi energy', 'tasks': {}}
    for name in args.tasks or available_tasks():
        task = load_task(name)
        x = task.random_design(args.designs, seed=args.seed) * 0.8
        t0 = time.time()
        fd = fd_gradients(sim, task, x)
        grads, times = {}, {}
        failed = {}
        jobs = {key: (lambda o=opt, t=task, x=x: sim.energy_and_grad(t, x, options=o)[1])
                for key, opt in variants.items()}
        for m, sigma in ((8, 0.01), (8, 0.03)):
            jobs[f'mean{m}_sigma{sigma}'] = (lambda m=m, s=sigma, t=task, x=x: smoothed(
                sim, t, x, m, s, args.seed))
        for key, job in jobs.items():
            t = time.time()
            try:
                grads[key] = job()
            except RuntimeError as exc:  # a non-finite gradient is a result too
                failed[key] = str(exc)
            times[key] = time.time() - t
        res = {'cosine': {key: {str(h): [cosine(g[i], fd[h][i]) for i in range(len(x))]
                                for h in STEPS} for key, g in grads.items()},
               'fd_agreement': {f'{a}_vs_{b}': [cosine(fd[a][i], fd[b][i])
                                                for i in range(len(x))]
                                for a, b in ((1e-4, 1e-3), (1e-3, 1e-2))},
               'grad_norm': {key: np.linalg.norm(g, axis=1).tolist() for key, g in grads.items()},
               'fd_norm': {str(h): np.linalg.norm(fd[h], axis=1).tolist() for h in STEPS},
               'failed': failed, 'seconds': times, 'total_seconds': time.time() - t0}
        record['tasks'][name] = res
        print(name, json.dumps({k: {h: round(float(np.mean(v)), 3) for h, v in c.items()}
                                for k, c in res['cosine'].items()}), file=sys.stderr, flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(record, indent=1) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
