"""Evaluation of the learned simulator on held-out designs (``diffdesign eval gns``).

Per task, on the held-out designs of ``{data_dir}/{task}_heldout.npz`` (uniform random designs
never used in training):

* ``one_step_mse``: mean squared position error of one learned step from ground-truth history
  (every ``one_step_every``-th learned step of every held-out rollout);
* ``rollout_pos_err``: mean particle position error ``|x_learned - x_true|`` over all learned
  steps of the full rollout; ``final_pos_err``: the same at the last frame;
* ``final_chamfer``: symmetric mean nearest-neighbour distance between the learned and the
  true final particle *sets* (permutation invariant: what the RBF energy sees);
* ``energy_mae``: mean absolute error of the energy; ``spearman``: rank correlation of learned
  vs ground-truth energies over the held-out designs; ``energies_learned`` and
  ``energies_true``: the per-design energies themselves (in held-out order), so rankings of
  several weights files can be compared or combined afterwards;
* ``gt_floor_*``: the same position figures and rank correlation for the *ground truth itself*
  when every design parameter is moved by a tiny ``floor_eps`` (default 1e-3, i.e. 0.06 deg):
  the splashing water is chaotic, so per-particle errors grow even between two ground-truth
  runs; no surrogate can be expected below this floor.

Optionally writes a GIF per task: ground truth and learned rollout of one design side by side.

``split='train'`` computes the same figures on the uniform random designs of the training
split instead (``{task}_train.npz``, its structured designs left out, so both splits come from
the same distribution): how well the model fits the rollouts it was trained on, against how
well it generalises to the held-out ones.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from diffdesign_ros.learned.dataset import load_split
from diffdesign_ros.learned.model import GNS
from diffdesign_ros.learned.simulator import LearnedSimulator, scene_geometry, walls
from diffdesign_ros.physics.energy import energy as task_energy
from diffdesign_ros.physics.tasks import Task


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two 1D arrays (average ranks for ties)."""
    def ranks(x):
        x = np.asarray(x, np.float64)
        order = np.argsort(x, kind='stable')
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for v in np.unique(x):  # average ranks of ties
            tie = x == v
            if tie.sum() > 1:
                r[tie] = r[tie].mean()
        return r
    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / den) if den > 0 else float('nan')


def chamfer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetric mean nearest-neighbour distance of point sets ``[R, N, 2]`` and ``[R, M, 2]``.

    Returns ``[R]``: ``(mean_i min_j |a_i - b_j| + mean_j min_i |a_i - b_j|) / 2``.
    """
    d = np.linalg.norm(a[:, :, None] - b[:, None], axis=-1)  # [R, N, M]
    return 0.5 * (d.min(2).mean(1) + d.min(1).mean(1))


def perturbed(task: Task, designs: np.ndarray, eps: float, seed: int = 0) -> np.ndarray:
    """``designs + eps * N(0, 1)`` per parameter, kept inside the task's bounds."""
    rng = np.random.default_rng(seed)
    x = designs + eps * rng.standard_normal(designs.shape)
    return np.clip(x, task.lower, task.upper)


def ground_truth_floor(task: Task, designs: np.ndarray, final: np.ndarray, energies: np.ndarray,
                       eps: float = 1e-3, ground_truth=None) -> dict:
    """Ground truth vs itself under a tiny design perturbation (see the module docstring)."""
    if ground_truth is None:
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        ground_truth = GroundTruthSimulator()
    roll = ground_truth.rollout(task, perturbed(task, designs, eps))
    e = task_energy(task, roll.final_positions)
    return {'gt_floor_eps': eps,
            'gt_floor_final_pos_err': float(
                np.linalg.norm(roll.final_positions - final, axis=-1).mean()),
            'gt_floor_final_chamfer': float(chamfer(roll.final_positions, final).mean()),
            'gt_floor_spearman': spearman(e, energies)}


def true_history(frames: torch.Tensor, t: int, k: int, c: int) -> torch.Tensor:
    """Return the model input ``[B, N, C + 1, 2]``: the true frames ``t - k C .. t``.

    ``frames`` ``[B, F + 1, N, 2]``; frames before the start are the initial frame (the
    padding the model sees at rest).
    """
    return frames[:, [max(t - k * j, 0) for j in range(c, -1, -1)]].permute(0, 2, 1, 3)


def window_errors(model: GNS, task: Task, designs: torch.Tensor, frames: torch.Tensor,
                  start: int, steps: int) -> torch.Tensor:
    """Return the mean particle error ``[steps]`` after each learned step from a true state.

    The error growth from the true history at frame ``start`` (a multiple of the model's
    ``frame_stride`` k) against the true frames ``start + k i``: how fast the learned errors
    add up, measured over ``B x N`` particles, so much steadier than a rank correlation over a
    few designs (docs/decisions/gns-selection.md). ``designs`` ``[B, D]``; ``frames``
    ``[B, F + 1, N, 2]`` their ground-truth rollouts.
    """
    k, c = model.cfg.frame_stride, model.cfg.history
    if start % k or start < 0 or steps < 1 or start + k * steps > frames.shape[1] - 1:
        raise ValueError(f'a window of {steps} steps of {k} frames from frame {start} must '
                         f'start on the step grid and end by frame {frames.shape[1] - 1}')
    kin, kt, segs = scene_geometry(task, designs, model.cfg.kinematic_spacing)
    hist = true_history(frames, start, k, c)
    err = []
    with torch.no_grad():
        for i in range(steps):
            valid = torch.full((len(designs),), min(start // k + i, c))
            hist = model.step(hist, kin, kt, segs, walls(task), task.sim.tool_radius, valid)
            err.append((hist[:, :, -1] - frames[:, start + k * (i + 1)]).norm(dim=-1).mean())
    return torch.stack(err)


def one_step_predictions(sim: LearnedSimulator, task: Task, designs: np.ndarray,
                         frames: np.ndarray, every: int = 1, batch: int = 16):
    """Yield ``(s, predicted, true)`` for learned steps ``s = 0, every, ..`` from true history.

    ``frames`` ``[R, F + 1, N, 2]`` are the ground-truth rollouts of ``designs`` ``[R, D]``;
    ``predicted`` and ``true`` are the fluid positions one learned step after step ``s``,
    ``[b, N, 2]`` tensors per chunk of ``batch`` designs.
    """
    cfg, model = sim.config, sim.model
    k, c = cfg.frame_stride, cfg.history
    with torch.no_grad():
        for i in range(0, len(designs), batch):
            d = torch.as_tensor(designs[i:i + batch], dtype=sim.dtype)
            kin, kt, segs = scene_geometry(task, d, cfg.kinematic_spacing)
            f = torch.as_tensor(frames[i:i + batch], dtype=sim.dtype)
            for s in range(0, task.sim.frames // k, every):
                t = s * k
                hist = true_history(f, t, k, c)
                nv = torch.full((len(d),), min(s, c), dtype=torch.long)
                out = model.step(hist, kin, kt, segs, walls(task), task.sim.tool_radius, nv)
                yield s, out[:, :, -1], f[:, t + k]


def one_step_mse(sim: LearnedSimulator, task: Task, designs: np.ndarray, frames: np.ndarray,
                 every: int = 5, batch: int = 16) -> float:
    """One-step position MSE from ground-truth history; ``frames`` ``[R, F + 1, N, 2]``."""
    return float(np.mean([float(((pred - true) ** 2).mean()) for _s, pred, true in
                          one_step_predictions(sim, task, designs, frames, every, batch)]))


SPLITS = ('heldout', 'train')


def evaluate_task(sim: LearnedSimulator, data_dir: str | Path, task_name: str,
                  n: int = 64, gif: str | Path | None = None, one_step_every: int = 5,
                  floor_eps: float | None = 1e-3, ground_truth=None,
                  split: str = 'heldout') -> dict:
    """Figures of one task (see the module docstring); writes ``gif`` if given.

    ``ground_truth`` (a GroundTruthSimulator, default a new one) rolls out the floor designs;
    ``split`` is ``'heldout'`` or ``'train'`` (its random designs only).
    """
    if split not in SPLITS:
        raise ValueError(f'split must be one of {SPLITS}, got {split!r}')
    data = load_split(data_dir, task_name, split)
    task, k = data.task, sim.config.frame_stride
    rows = np.flatnonzero(data.kinds == 'random')[:n]
    if not len(rows):
        raise ValueError(f'the {split} split of {task_name} in {data_dir} has no random designs')
    x, gt = data.designs[rows], data.frames[rows]
    t0 = time.perf_counter()
    roll = sim.rollout(task, x, return_frames=True)
    wall = time.perf_counter() - t0
    learned = np.swapaxes(roll.frames, 0, 1)  # [R, S + 1, N, 2]
    true = gt[:, ::k]
    err = np.linalg.norm(learned - true, axis=-1)  # [R, S + 1, N]
    e_learned = task_energy(task, roll.final_positions)
    e_true = data.energies[rows]
    out = {'task': task_name, 'split': split, 'designs': len(x),
           'one_step_mse': one_step_mse(sim, task, x, gt, every=one_step_every),
           'rollout_pos_err': float(err.mean()), 'final_pos_err': float(err[:, -1].mean()),
           'final_chamfer': float(chamfer(roll.final_positions, true[:, -1]).mean()),
           'energy_mae': float(np.abs(e_learned - e_true).mean()),
           'spearman': spearman(e_learned, e_true),
           'energy_true_mean': float(e_true.mean()), 'energy_true_std': float(e_true.std()),
           'rollout_seconds': round(wall, 2),
           'energies_learned': e_learned.tolist(), 'energies_true': e_true.tolist()}
    if floor_eps:
        out.update(ground_truth_floor(task, x, true[:, -1], e_true, floor_eps, ground_truth))
    if gif:
        out['gif'] = str(save_comparison_gif(gif, task, true[0], learned[0], roll.segments[0],
                                             roll.n_tool_segments, k))
    return out


def save_comparison_gif(path: str | Path, task: Task, true: np.ndarray, learned: np.ndarray,
                        segments: np.ndarray, n_tool_segments: int, stride: int,
                        fps: int = 12) -> Path:
    """GIF of ground truth (left) and learned (right) rollouts, frames ``[S + 1, N, 2]`` each."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    from diffdesign_ros.physics.render import (  # noqa: PLC0415
        draw_state,
        figure_frame,
        write_gif,
    )

    fig, axes = plt.subplots(1, 2, figsize=(7.2, 3.8), dpi=100)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.02, top=0.9, wspace=0.04)
    images = []
    idx = list(range(0, len(true), 2)) + ([len(true) - 1] if (len(true) - 1) % 2 else [])
    e_t = task_energy(task, true[-1:])[0]
    e_l = task_energy(task, learned[-1:])[0]
    for s in idx:
        draw_state(axes[0], task, true[s], segments, n_tool_segments,
                   f'ground truth  frame {s * stride}  E={e_t:.3f}')
        draw_state(axes[1], task, learned[s], segments, n_tool_segments,
                   f'learned GNS  frame {s * stride}  E={e_l:.3f}')
        images.append(figure_frame(fig))
    plt.close(fig)
    return write_gif(path, images, fps)


def evaluate(weights: str | Path | None, data_dir: str | Path, tasks: tuple[str, ...],
             n: int = 64, gif_dir: str | Path | None = None, threads: int = 2,
             floor_eps: float | None = 1e-3, density_limit: float | None = None,
             split: str = 'heldout') -> dict:
    """Evaluate every task; returns ``{'tasks': [per-task dicts], 'weights': ..., ...}``.

    ``density_limit`` overrides the weights' own (see :class:`LearnedSimulator`); ``split``
    see :func:`evaluate_task` (which checks it).
    """
    torch.set_num_threads(max(1, threads))
    sim = LearnedSimulator(weights, density_limit=density_limit)
    ground_truth = None
    if floor_eps:
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        ground_truth = GroundTruthSimulator()
    rows = []
    for name in tasks:
        gif = Path(gif_dir) / f'gns_{name}.gif' if gif_dir else None
        rows.append(evaluate_task(sim, data_dir, name, n=n, gif=gif, floor_eps=floor_eps,
                                  ground_truth=ground_truth, split=split))
    return {'weights': str(sim.weights_path), 'config': sim.config.to_dict(),
            'meta': sim.meta, 'tasks': rows}
