"""How accurate a surrogate's steps must be: the ground truth's ranking under per-frame errors.

`eval gns` compares the learned energy ranking with the ground truth's. The learned model makes
an error at every one of its 150 steps (one-step position MSE about 2e-7 per coordinate, an
r.m.s. of 4.5e-4). This script asks what random errors of that size do to the ground truth
itself: it rolls out the held-out designs of each task with the shipped MLS-MPM, once clean and
once with every particle's position moved by ``N(0, sigma^2)`` per coordinate after every frame,
and reports the Spearman correlation of the perturbed energies with the clean ones, next to the
final particle error and Chamfer distance.

``--mode posvel`` (default) also adds ``e / frame_dt`` to the particle's velocity, so the error
persists in the motion as a learned step's error does (the learned model's next velocity is
the difference of its positions); ``--mode pos`` moves the positions only, which the MPM's
pressure then partly undoes. Both are random, unbiased errors: a ranking that survives them
but not the learned model says the learned model's errors are systematic.

``--window START STEPS`` asks the same over a short horizon, and of the learned model too: from
the true state at frame ``START``, the mean particle error against the true frames after each
of ``STEPS`` frames, of the ground truth with the errors and of the learned model (``--weights``,
default the shipped file) rolled out from the true history. If the learned error grows faster
than random errors of its one-step size, its errors are correlated from step to step.

Usage: ``.venv/bin/python bench/gt_step_noise.py [--tasks contain ramp] [--n 64]
[--sigmas 1e-4 4.5e-4 1e-3] [--mode posvel] [--frames 40 150] [--window 60 50] [--json]``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from tqdm import tqdm

from diffdesign_ros.learned.dataset import load_split
from diffdesign_ros.learned.evaluate import chamfer, spearman, window_errors
from diffdesign_ros.learned.simulator import LearnedSimulator
from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm_taichi import TaichiMPMSolver
from diffdesign_ros.physics.tasks import available_tasks

MODES = ('posvel', 'pos')


def noisy_rollout(task, designs: np.ndarray, sigma: float, mode: str = 'posvel',
                  seed: int = 0, frames: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Return the final positions ``[B, N, 2]`` of a rollout with per-frame errors ``sigma``.

    After every frame ``f`` with ``frames[0] < f <= frames[1]`` (``frames[1] = 0``: to the end)
    each position coordinate moves by ``e ~ N(0, sigma^2)`` (kept inside the particle bounds)
    and, with ``mode='posvel'``, its velocity by ``e / frame_dt``. ``sigma = 0`` is the plain
    ground-truth rollout (bit-equal to the simulator's).
    """
    _check(sigma, mode)
    solver, state, col = ground_truth_scene(task, designs)
    rng = np.random.default_rng(seed)
    first, last = frames[0], frames[1] or task.sim.frames
    for f in range(1, task.sim.frames + 1):
        solver.advance(state, col, task.sim.substeps_per_frame)
        if sigma > 0 and first < f <= last:
            state = _perturb(solver, state, task.sim, sigma, mode, rng)
    return state.positions()


def _check(sigma: float, mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
    if sigma < 0:
        raise ValueError(f'sigma must be >= 0, got {sigma}')


def ground_truth_scene(task, designs: np.ndarray):
    """Solver, state at rest and colliders of ``designs`` ``[B, D]``."""
    pos0 = task.initial_positions()
    solver = TaichiMPMSolver(task.sim, designs.shape[0], pos0.shape[0], task.particle_volume())
    return solver, solver.init_state(pos0), solver.colliders(collider_segments(task, designs))


def _perturb(solver, state, sim, sigma: float, mode: str, rng: np.random.Generator):
    """Return ``state`` with positions (and, for ``posvel``, velocities) moved by the errors."""
    x, v = state.positions(), state.velocities()
    e = (sigma * rng.standard_normal(x.shape)).astype(np.float32)
    moved = np.clip(x + e, *sim.particle_bounds)
    if mode == 'posvel':
        v = v + (moved - x) / np.float32(sim.frame_dt)
    return solver.state_from_arrays(moved, v, state.affine(), state.volume_ratios())


def gt_window_errors(task, designs: np.ndarray, frames: np.ndarray, start: int, steps: int,
                     sigma: float, mode: str = 'posvel', seed: int = 0) -> np.ndarray:
    """Return the mean particle errors ``[steps]`` of the ground truth with errors ``sigma``.

    From its own state at frame ``start``, after frames ``start + 1 .. start + steps``,
    against the true frames ``[B, F + 1, N, 2]`` of ``designs`` ``[B, D]``.
    """
    _check(sigma, mode)
    _check_window(frames, start, steps)
    solver, state, col = ground_truth_scene(task, designs)
    for _ in range(start):  # frame by frame, as the simulator's rollout: bit-equal states
        solver.advance(state, col, task.sim.substeps_per_frame)
    rng = np.random.default_rng(seed)
    err = []
    for i in range(1, steps + 1):
        solver.advance(state, col, task.sim.substeps_per_frame)
        state = _perturb(solver, state, task.sim, sigma, mode, rng)
        err.append(np.linalg.norm(state.positions() - frames[:, start + i], axis=-1).mean())
    return np.array(err)


def learned_window_errors(task, designs: np.ndarray, frames: np.ndarray, start: int,
                          steps: int, weights: str | None = None) -> np.ndarray:
    """Return the same errors ``[steps]`` of the learned model from the true history."""
    _check_window(frames, start, steps)
    model = LearnedSimulator(weights).model
    if model.cfg.frame_stride != 1:
        raise ValueError('the window compares frame by frame: needs a frame_stride 1 model')
    err = window_errors(model, task, torch.as_tensor(designs, dtype=torch.float32),
                        torch.as_tensor(frames, dtype=torch.float32), start, steps)
    return err.numpy().astype(np.float64)


def _check_window(frames: np.ndarray, start: int, steps: int) -> None:
    if not (0 <= start and steps >= 1 and start + steps <= frames.shape[1] - 1):
        raise ValueError(f'the window {start}..{start + steps} is outside the '
                         f'{frames.shape[1] - 1} frames')


def task_rows(name: str, data_dir: str, n: int, sigmas: list[float], mode: str,
              seed: int, frames: tuple[int, int] = (0, 0)) -> list[dict]:
    """Per sigma: Spearman against the clean energies, final error and Chamfer, one task."""
    d = load_split(data_dir, name, 'heldout')
    x = d.designs[:n].astype(np.float64)
    clean = noisy_rollout(d.task, x, 0.0)
    e_clean = energy(d.task, clean)
    rows = [{'task': name, 'sigma': 0.0, 'mode': mode, 'n': len(x),
             'stored_energy_max_abs_diff': float(np.abs(e_clean - d.energies[:n]).max())}]
    for s in sigmas:
        final = noisy_rollout(d.task, x, s, mode, seed, frames)
        rows.append({'task': name, 'sigma': s, 'mode': mode, 'n': len(x),
                     'frames': list(frames),
                     'spearman': spearman(energy(d.task, final), e_clean),
                     'final_pos_err': float(np.linalg.norm(final - clean, axis=-1).mean()),
                     'chamfer': float(chamfer(final, clean).mean())})
    return rows


def window_rows(name: str, data_dir: str, n: int, sigmas: list[float], mode: str, seed: int,
                window: tuple[int, int], weights: str | None) -> list[dict]:
    """Per sigma: the window's error growth of the noisy ground truth and the learned model."""
    d = load_split(data_dir, name, 'heldout')
    x, frames = d.designs[:n].astype(np.float64), d.frames[:n]
    learned = learned_window_errors(d.task, x, frames, *window, weights).tolist()
    return [{'task': name, 'sigma': s, 'mode': mode, 'n': len(x), 'window': list(window),
             'gt_noise_err': gt_window_errors(d.task, x, frames, *window, s, mode,
                                              seed).tolist(),
             'learned_err': learned} for s in sigmas]


def main(argv=None) -> int:
    """Print (or ``--json``) the rows of every task."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--tasks', nargs='*', default=None, help='default: every task with data')
    p.add_argument('--n', type=int, default=64, help='held-out designs per task')
    p.add_argument('--sigmas', type=float, nargs='+', default=[1e-4, 4.5e-4, 1e-3],
                   help='per-frame error std per coordinate (domain size 1)')
    p.add_argument('--mode', choices=MODES, default='posvel')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--frames', type=int, nargs=2, default=[0, 0], metavar=('AFTER', 'UNTIL'),
                   help='add the errors after frames AFTER < f <= UNTIL only (0 0: every frame)')
    p.add_argument('--window', type=int, nargs=2, default=None, metavar=('START', 'STEPS'),
                   help='error growth over STEPS frames from the true state at START, of the '
                        'noisy ground truth and of the learned model')
    p.add_argument('--weights', default=None, help='learned weights for --window (default: '
                                                   'the shipped file)')
    p.add_argument('--data-dir', default='out/gns_data')
    p.add_argument('--json', action='store_true')
    a = p.parse_args(argv)
    rows = []
    try:
        for name in tqdm(a.tasks or available_tasks(), desc='gt step noise', unit='task'):
            if a.window:
                rows += window_rows(name, a.data_dir, a.n, a.sigmas, a.mode, a.seed,
                                    tuple(a.window), a.weights)
            else:
                rows += task_rows(name, a.data_dir, a.n, a.sigmas, a.mode, a.seed,
                                  tuple(a.frames))
    except (ValueError, FileNotFoundError) as exc:
        p.error(str(exc))
    if a.json:
        print(json.dumps(rows, indent=1))
        return 0
    if a.window:
        marks = [m for m in (1, 3, 10, 25, 50, 100) if m <= a.window[1]]
        print(f"{'task':14s} {'sigma':>8s}  error after frames {marks}: noisy GT | learned")
        for r in rows:
            pick = [r['gt_noise_err'][m - 1] for m in marks] + [r['learned_err'][m - 1]
                                                                 for m in marks]
            print(f"{r['task']:14s} {r['sigma']:8.1e}  " + ' '.join(f'{v:.4f}' for v in pick))
        return 0
    print(f"{'task':14s} {'sigma':>8s} {'Spearman':>9s} {'final err':>10s} {'Chamfer':>8s}")
    for r in rows:
        if r['sigma'] == 0:
            print(f"{r['task']:14s} {'clean':>8s}  (stored energies reproduced to "
                  f"{r['stored_energy_max_abs_diff']:.1e})")
        else:
            print(f"{r['task']:14s} {r['sigma']:8.1e} {r['spearman']:9.3f} "
                  f"{r['final_pos_err']:10.4f} {r['chamfer']:8.4f}")
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
