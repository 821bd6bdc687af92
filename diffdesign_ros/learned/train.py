"""Training of the GNS on ground-truth rollouts (``diffdesign train gns``), on the CPU.

One model for all tasks: the physics (water, walls, capsule colliders) is the same in every
task, only the tool geometry and the fluid boxes differ, so pooling the data of all tasks gives
the model every kind of contact (cups, ramps, obstacles, sixteen small tools) at once.

Each optimisation step draws one task (round robin), ``batch`` training rollouts of it and a
time per rollout, builds the input history of ``history + 1`` positions ``frame_stride``
frames apart, adds GNS random-walk noise to the fluid history and regresses the normalised
acceleration that takes the noisy state to the true next state (Sanchez-Gonzalez et al. 2020,
section "Training noise"). Checkpoints (model, optimiser, step) are written atomically every
``checkpoint_every`` steps and at the end; ``resume`` continues from the checkpoint.

Model selection by rollouts (``val_dir``): a lower one-step loss does not mean better
150-step rollouts here (docs/decisions/gns-selection.md), so with a validation data set the
model rolls out its first ``val_designs`` held-out designs per task every ``val_every`` steps
and the weights file receives the best state by ``val_metric`` (final Chamfer distance to the
ground truth, the Spearman correlation of learned and true energies, or the error growth over
short windows of learned steps from true states), not the last one.

Training through short rollouts (``rollout_share``): that share of the steps rolls the model
``rollout_steps`` learned steps forward from a (noised) true state, with gradients through
every step and its hard constraints, and regresses each step's positions on the true ones, in
the units of the one-step loss: the position error after ``i`` steps is divided by ``acc_std``
and by ``i (i + 1) / 2``, the growth of the error of a constant acceleration error, so every
step weighs alike (with one step and no constraint active the two losses are equal). Unlike
pushforward, the gradient reaches the earlier steps, so the model is trained on how its errors
grow.

Weight averaging (``weight_ema``): the rollout quality of single states jumps by up to 4x
between checkpoints 2,500 steps apart (docs/decisions/gns-selection.md), so an exponential moving
average of the weights (Polyak averaging, ``torch.optim.swa_utils.AveragedModel``) is kept
next to the trained state. With validation both are scored and the weights file gets the best
of either; without it, the average.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from diffdesign_ros.learned.dataset import TaskData, load_split
from diffdesign_ros.learned.evaluate import chamfer, spearman, window_errors
from diffdesign_ros.learned.model import GNS, GNSConfig, grow, same_architecture
from diffdesign_ros.learned.simulator import (
    DEFAULT_WEIGHTS,
    WEIGHTS_FORMAT,
    WEIGHTS_VERSION,
    load_weights,
    rollout_tensor,
    save_weights,
    scene_geometry,
    walls,
)
from diffdesign_ros.physics.energy import energy as task_energy
from diffdesign_ros.physics.energy import kernel_mmd2
from diffdesign_ros.physics.tasks import available_tasks


@dataclass(frozen=True)
class TrainConfig:
    """Settings of ``diffdesign train gns``."""

    model: GNSConfig = field(default_factory=GNSConfig)
    data_dir: str = 'out/gns_data'
    run_dir: str = 'out/gns_train'  # checkpoint.pt lives here
    weights: str = str(DEFAULT_WEIGHTS)  # final weights file
    tasks: tuple[str, ...] = ()  # empty: every task with data
    steps: int = 80000
    minutes: float = 0.0  # stop (and checkpoint) after this wall time; 0: no limit
    # stop (and checkpoint) after this many steps, keeping the schedule of ``steps``; 0: no
    # stop. What ``minutes`` does by the clock, by the step: it replays a run that a time limit
    # stopped, e.g. the shipped file's last leg
    stop_at: int = 0
    batch: int = 4  # rollouts (scenes) per step
    early_fraction: float = 0.1  # share of samples from the first history + 1 learned steps
    lr: float = 1e-3
    lr_final: float = 1e-4  # exponential decay from lr to lr_final over ``steps``
    seed: int = 0
    checkpoint_every: int = 500
    threads: int = 1
    resume: bool = False
    # Pushforward (Brandstetter et al. 2022, "Message passing neural PDE solvers"): this share
    # of the steps starts ``1..unroll`` learned steps earlier and rolls the model forward
    # without gradient, so the model learns to correct its own errors, not only random noise.
    pushforward: float = 0.0
    unroll: int = 3
    # Training through short rollouts: this share of the steps is a ``rollout_steps``-step
    # rollout with gradients through all of it (see the module docstring).
    rollout_share: float = 0.0
    rollout_steps: int = 4
    # Those rollouts start no later than this frame (0: anywhere). The shipped model loses the
    # water's speed in its own rollouts through the impact on the tool, frames ~17-40
    # (docs/decisions/gns-grid-branch.md), which uniform starts reach rarely.
    rollout_start_max: int = 0
    # Weight of a set distance in those rollouts' loss: the squared MMD of the learned and true
    # fluid under the task's energy kernel (rollout_loss), 0: off. The position loss asks the
    # chaotic flow for every particle's place; the energy only sees the density. Measured
    # (docs/decisions/gns-rollout-training.md): 1.0 gave the closest final sets of any model
    # but a worse energy ranking; the shipped weights do not use it.
    rollout_mmd: float = 0.0
    # Model selection by held-out rollouts: ``val_dir`` holds data of other designs than
    # ``data_dir``'s (``diffdesign data gns --seed S --out DIR``); its held-out split is rolled
    # out every ``val_every`` steps. Empty: no validation, the last state is written.
    val_dir: str = ''
    val_every: int = 5000
    val_designs: int = 8
    # 'chamfer': mean final Chamfer distance to the ground truth; 'spearman': 1 - mean over
    # tasks of the Spearman correlation of learned and true energies (what eval gns targets;
    # noisy with few designs, so use more ``val_designs``); 'window': the mean particle error
    # over ``val_window_frames`` frames of learned steps from the true states at the frames
    # ``val_window_starts`` (evaluate.window_errors; how fast the errors add up, steadier than
    # a Spearman over few designs and ordering models like it, docs/decisions/gns-selection.md).
    # Lower is better for all.
    val_metric: str = 'chamfer'
    val_window_starts: tuple[int, ...] = (20, 60)
    val_window_frames: int = 50
    # Exponential moving average of the weights with this decay per step (0: off); 0.9995
    # averages over roughly the last 2,000 steps.
    weight_ema: float = 0.0
    # Start a new run from a weights file instead of the data statistics and a random
    # initialisation (fine-tuning, with its own --steps/--lr schedule and a fresh optimiser).
    # The model config must match the file's except for more mp_steps (the extra steps start
    # as ``grow_init`` says, see model.grow), the density bound, the training noise and a
    # grid branch added to a file without one.
    init_from: str = ''
    grow_init: str = 'identity'  # how extra message-passing steps start (model.grow)


@dataclass
class _TaskTensors:
    data: TaskData
    frames: torch.Tensor  # [R, F + 1, N, 2]
    kin: torch.Tensor  # [R, Nk, 2]
    kin_type: torch.Tensor  # [Nk]
    segments: torch.Tensor  # [R, K, 2, 2]


def _prepare(cfg: TrainConfig) -> list[_TaskTensors]:
    names = cfg.tasks or available_tasks()
    out = []
    for name in names:
        d = load_split(cfg.data_dir, name, 'train')
        with torch.no_grad():
            x = torch.as_tensor(d.designs, dtype=torch.float32)
            kin, kt, segs = scene_geometry(d.task, x, cfg.model.kinematic_spacing)
        out.append(_TaskTensors(d, torch.from_numpy(d.frames), kin, kt, segs))
    return out


def statistics(tasks: list[_TaskTensors], cfg: GNSConfig) -> dict[str, torch.Tensor]:
    """Velocity and acceleration mean/std per axis over the training data (GNS style).

    The velocity variance includes the training noise, as in GNS.
    """
    k = cfg.frame_stride
    vs, acc = [], []
    for t in tasks:
        f = t.frames
        vs.append((f[:, k:] - f[:, :-k]).reshape(-1, 2))
        acc.append((f[:, 2 * k:] - 2 * f[:, k:-k] + f[:, :-2 * k]).reshape(-1, 2))
    v, a = torch.cat(vs).double(), torch.cat(acc).double()
    vel_std = torch.sqrt(v.var(0) + cfg.noise_std ** 2)
    return {'vel_mean': v.mean(0).float(), 'vel_std': vel_std.float(),
            'acc_mean': a.mean(0).float(), 'acc_std': a.std(0).clamp(min=1e-8).float()}


def _history(t: _TaskTensors, r: torch.Tensor, time_: torch.Tensor, k: int, c: int
             ) -> torch.Tensor:
    """Return the true positions ``[B, N, C + 1, 2]`` of rollouts ``r``, ``time_ - k C .. time_``.

    Frames before the start are the initial frame (the padding the model sees at rest).
    """
    idx = (time_[:, None] - k * torch.arange(c, -1, -1)[None]).clamp(min=0)  # [B, C + 1]
    return t.frames[r[:, None], idx].permute(0, 2, 1, 3)


def sample_batch(t: _TaskTensors, cfg: GNSConfig, batch: int, gen: torch.Generator,
                 noise: bool = True, early_fraction: float = 0.1) -> tuple[torch.Tensor, ...]:
    """One training batch of a task: history, kinematics, segments, n_valid, target acc."""
    k, c = cfg.frame_stride, cfg.history
    n_roll, n_frames = t.frames.shape[:2]
    r = torch.randint(n_roll, (batch,), generator=gen)
    time_ = torch.randint(n_frames - k, (batch,), generator=gen)
    # The first learned steps (from rest, padded history) are rare but decide the rollout:
    # a fraction ``early_fraction`` of the samples is drawn from them.
    early = torch.rand(batch, generator=gen) < early_fraction
    time_ = torch.where(early, torch.randint(c + 1, (batch,), generator=gen) * k, time_)
    time_ = torch.where(time_ < k * c, time_ - time_ % k, time_)  # early: on the rollout grid
    n_valid = torch.clamp(time_ // k, max=c)
    hist = _history(t, r, time_, k, c)
    nxt = t.frames[r, time_ + k]  # [B, N, 2]
    if noise and cfg.noise_std > 0:
        walk = _noise_walk(hist, cfg, gen)
        hist = hist + walk
        nxt = nxt + walk[:, :, -1]
    acc = nxt - 2 * hist[:, :, -1] + hist[:, :, -2]
    return hist, t.kin[r], t.segments[r], n_valid, acc


def _noise_walk(hist: torch.Tensor, cfg: GNSConfig, gen: torch.Generator) -> torch.Tensor:
    """GNS random-walk noise for a history ``[B, N, C + 1, 2]`` (zero at the oldest position).

    The walk's last position has standard deviation ``noise_std``.
    """
    c = cfg.history
    step = torch.randn(hist[:, :, 1:].shape, generator=gen) * (cfg.noise_std / math.sqrt(c))
    return torch.cat([torch.zeros_like(hist[:, :, :1]), torch.cumsum(step, 2)], 2)


# the MMD term of :func:`rollout_loss` is taken every this many steps (and at the last), to
# bound its cost: each costs one more model step and three N x N pair sums
MMD_EVERY = 5


def rollout_batch(t: _TaskTensors, cfg: GNSConfig, batch: int, steps: int,
                  gen: torch.Generator, noise: bool = True, start_max: int = 0
                  ) -> tuple[torch.Tensor, ...]:
    """Start states and the true positions of the ``steps`` learned steps that follow.

    Starts are uniform over the learned-step grid, or over its frames ``<= start_max`` if that
    is > 0.

    Returns ``hist`` ``[B, N, C + 1, 2]`` (noised like :func:`sample_batch`), kinematic
    positions, segments, ``n_valid`` ``[B]`` of the start and ``future`` ``[B, S, N, 2]``
    (shifted by the noise of the last input position, as the one-step target is).
    """
    k, c = cfg.frame_stride, cfg.history
    n_roll, n_frames = t.frames.shape[:2]
    r = torch.randint(n_roll, (batch,), generator=gen)
    n_starts = (n_frames - 1) // k - steps + 1
    if start_max > 0:
        n_starts = min(n_starts, start_max // k + 1)
    start = torch.randint(n_starts, (batch,), generator=gen) * k
    hist = _history(t, r, start, k, c)
    future = t.frames[r[:, None], start[:, None] + k * torch.arange(1, steps + 1)[None]]
    if noise and cfg.noise_std > 0:
        walk = _noise_walk(hist, cfg, gen)
        hist = hist + walk
        future = future + walk[:, None, :, -1]
    return hist, t.kin[r], t.segments[r], torch.clamp(start // k, max=c), future


def rollout_loss(model: GNS, t: _TaskTensors, hist: torch.Tensor, kin: torch.Tensor,
                 segs: torch.Tensor, n_valid: torch.Tensor, future: torch.Tensor,
                 mmd_weight: float = 0.0) -> torch.Tensor:
    """Mean over steps ``i = 1..S`` of ``|x_pred - x_true|^2 / (acc_std i (i + 1) / 2)^2``.

    Differentiable through every step. ``future`` ``[B, S, N, 2]``; the model steps with its
    hard constraints, as in a rollout. A constant acceleration error ``e`` moves the position
    by ``e i (i + 1) / 2`` after ``i`` steps, so each term is the acceleration error it
    implies, in the units of the one-step loss.

    With ``mmd_weight`` > 0, plus that weight times the mean over every ``MMD_EVERY``-th step
    (and the last) of the squared MMD of the predicted and true fluid under the task's energy
    kernel (:func:`~diffdesign_ros.physics.energy.kernel_mmd2`): a term that does not care
    which particle is where, only where the water is, at the scale the energy sees, and that
    bounds the energy error of the state for any goal. Its gradient goes through that one
    step only, from the model's own (detached) state before it, as in pushforward: through
    all the steps before, without the position terms' ``1 / growth^2`` damping, it made
    training diverge (docs/decisions/gns-rollout-training.md).
    """
    task = t.data.task
    box, tool_radius = walls(task), task.sim.tool_radius
    c, steps = model.cfg.history, future.shape[1]
    losses, mmds = [], []
    for i in range(steps):
        prev, valid = hist, torch.clamp(n_valid + i, max=c)
        with_mmd = mmd_weight > 0 and ((i + 1) % MMD_EVERY == 0 or i == steps - 1)
        edges = model.graph(prev, kin) if with_mmd else None  # one radius query for both
        hist = model.step(prev, kin, t.kin_type, segs, box, tool_radius, valid, edges)
        growth = (i + 1) * (i + 2) / 2
        err = (hist[:, :, -1] - future[:, i]) / (model.acc_std * growth)
        losses.append((err ** 2).mean())
        if with_mmd:
            one = model.step(prev.detach(), kin, t.kin_type, segs, box, tool_radius, valid,
                             edges)
            mmds.append(kernel_mmd2(one[:, :, -1], future[:, i], task.sigma).mean())
    loss = torch.stack(losses).mean()
    return loss + mmd_weight * torch.stack(mmds).mean() if mmds else loss


@torch.no_grad()
def pushforward_batch(t: _TaskTensors, model: GNS, batch: int, unroll: int,
                      gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    """Return a batch whose last ``u`` (1..``unroll``) inputs are the model's own rollout.

    Same outputs as :func:`sample_batch`; the target acceleration takes the rolled-out state
    to the true next state, as the noise target does for the injected noise.
    """
    cfg = model.cfg
    k, c = cfg.frame_stride, cfg.history
    n_roll, n_frames = t.frames.shape[:2]
    u = int(torch.randint(1, unroll + 1, (1,), generator=gen))
    r = torch.randint(n_roll, (batch,), generator=gen)
    # start (the last true frame) on the rollout grid, so the history is always defined
    start = torch.randint((n_frames - 1) // k - u, (batch,), generator=gen) * k
    hist = _history(t, r, start, k, c)
    kin, segs = t.kin[r], t.segments[r]
    box, tool_radius = walls(t.data.task), t.data.task.sim.tool_radius
    was_training = model.training
    model.eval()
    for i in range(u):
        n_valid = torch.clamp(start // k + i, max=c)
        hist = model.step(hist, kin, t.kin_type, segs, box, tool_radius, n_valid)
    model.train(was_training)
    nxt = t.frames[r, start + (u + 1) * k]
    acc = nxt - 2 * hist[:, :, -1] + hist[:, :, -2]
    return hist, kin, segs, torch.clamp(start // k + u, max=c), acc


VAL_METRICS = ('chamfer', 'spearman', 'window')


def _window_steps(cfg: TrainConfig) -> tuple[list[int], int]:
    """Return the ``window`` metric's start frames (on the step grid) and steps per window."""
    k = cfg.model.frame_stride
    return [s - s % k for s in cfg.val_window_starts], cfg.val_window_frames // k


def _prepare_val(cfg: TrainConfig, names: list[str]) -> list[tuple]:
    """Per task: the task, designs ``[V, D]``, true frames ``[V, F + 1, N, 2]``, energies."""
    if Path(cfg.val_dir).resolve() == Path(cfg.data_dir).resolve():
        raise ValueError(f'val_dir {cfg.val_dir} is the data dir: its held-out split is the '
                         'evaluation set, and selecting on it would bias eval gns; generate '
                         'other designs with `diffdesign data gns --seed S --out DIR`')
    if cfg.val_every < 1 or cfg.val_designs < 1:
        raise ValueError('val_every and val_designs must be >= 1')
    if cfg.val_metric not in VAL_METRICS:
        raise ValueError(f'val_metric must be one of {VAL_METRICS}, got {cfg.val_metric!r}')
    if cfg.val_metric == 'spearman' and cfg.val_designs < 3:
        raise ValueError('a Spearman correlation needs val_designs >= 3')
    out = []
    for name in names:
        d = load_split(cfg.val_dir, name, 'heldout')
        x = torch.as_tensor(d.designs[:cfg.val_designs], dtype=torch.float32)
        out.append((d.task, x, torch.as_tensor(d.frames[:cfg.val_designs]),
                    d.energies[:cfg.val_designs]))
    if cfg.val_metric == 'window':
        starts, steps = _window_steps(cfg)
        n_frames = out[0][2].shape[1] - 1
        if not starts or steps < 1 or min(starts) < 0 or max(starts) + \
                steps * cfg.model.frame_stride > n_frames:
            raise ValueError(f'val_window_starts {list(cfg.val_window_starts)} and '
                             f'val_window_frames {cfg.val_window_frames} must give windows of '
                             f'>= 1 step of {cfg.model.frame_stride} frames within the '
                             f'{n_frames} frames')
    return out


@torch.no_grad()
def rollout_score(model: GNS, val: list[tuple], metric: str = 'chamfer',
                  window: tuple[list[int], int] | None = None) -> float:
    """Score learned rollouts of the validation designs (lower is better).

    ``chamfer``: mean over tasks of the mean final Chamfer distance to the ground truth;
    ``spearman``: 1 - mean over tasks of the Spearman correlation of the learned and true
    energies; ``window``: mean over tasks, window starts and steps of the particle error of
    learned steps from true states (:func:`~diffdesign_ros.learned.evaluate.window_errors`;
    ``window`` = (start frames, learned steps); default: TrainConfig's, on the model's step
    grid).
    """
    if window is None:
        window = _window_steps(replace(TrainConfig(), model=model.cfg))
    was_training = model.training
    model.eval()
    scores = []
    for task, x, frames, true_energy in val:
        if metric == 'window':
            scores.append(float(torch.stack([window_errors(model, task, x, frames, s, window[1])
                                             for s in window[0]]).mean()))
            continue
        final, _ = rollout_tensor(model, task, x)
        if metric == 'spearman':
            scores.append(1.0 - spearman(task_energy(task, final.double()).numpy(), true_energy))
        else:
            scores.append(float(chamfer(final.numpy(), frames[:, -1].numpy()).mean()))
    model.train(was_training)
    return float(np.mean(scores))


def _lr(cfg: TrainConfig, step: int) -> float:
    frac = min(step / max(cfg.steps, 1), 1.0)
    return cfg.lr * (cfg.lr_final / cfg.lr) ** frac


def _save_checkpoint(path: Path, model: GNS, opt, step: int, cfg: TrainConfig,
                     elapsed: float, val: dict | None = None,
                     averaged: AveragedModel | None = None,
                     loss_ema: float | None = None, init: dict | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix('.tmp')
    torch.save({'format': WEIGHTS_FORMAT, 'version': WEIGHTS_VERSION,
                'config': model.cfg.to_dict(), 'state_dict': model.state_dict(),
                'optimizer': opt.state_dict(), 'step': step, 'elapsed_s': elapsed,
                'train_config': {k: v for k, v in asdict(cfg).items() if k != 'model'},
                'val': val, 'loss_ema': loss_ema, 'init': init or {},
                'ema': None if averaged is None else {
                    'decay': cfg.weight_ema, 'n': int(averaged.n_averaged),
                    'state_dict': averaged.module.state_dict()}}, tmp)
    os.replace(tmp, path)


def _validate(model: GNS, val_data: list, val: dict, step: int, cfg: TrainConfig,
              source: str = 'trained') -> None:
    """Score a state; keep it in ``val['best_state_dict']`` if it is the best so far.

    ``source`` is ``'trained'`` (history in ``val['history']``) or ``'ema'`` (the weight
    average, ``val['history_ema']``); the best is taken over both.
    """
    score = rollout_score(model, val_data, cfg.val_metric, _window_steps(cfg))
    val['history' if source == 'trained' else 'history_ema'].append([step, score])
    if val['best_step'] is None or score < val['best_score']:
        val.update(best_step=step, best_score=score, best_source=source,
                   best_state_dict={k: v.detach().clone() for k, v in
                                    model.state_dict().items()})


def _step_loss(cfg: TrainConfig, model: GNS, t: _TaskTensors, gen: torch.Generator
               ) -> torch.Tensor:
    """Loss of one training step on task ``t``: rollout, pushforward or noise (one-step).

    One draw picks the kind (none if neither ``rollout_share`` nor ``pushforward`` is set).
    """
    mixed = cfg.pushforward > 0 or cfg.rollout_share > 0
    draw = float(torch.rand(1, generator=gen)) if mixed else 1.0
    if draw < cfg.rollout_share:
        hist, kin, segs, n_valid, future = rollout_batch(t, cfg.model, cfg.batch,
                                                         cfg.rollout_steps, gen,
                                                         start_max=cfg.rollout_start_max)
        return rollout_loss(model, t, hist, kin, segs, n_valid, future, cfg.rollout_mmd)
    if draw < cfg.rollout_share + cfg.pushforward:
        hist, kin, segs, n_valid, acc = pushforward_batch(t, model, cfg.batch, cfg.unroll, gen)
    else:
        hist, kin, segs, n_valid, acc = sample_batch(t, cfg.model, cfg.batch, gen,
                                                     early_fraction=cfg.early_fraction)
    target = (acc - model.acc_mean) / model.acc_std
    pred = model(hist, kin, t.kin_type, segs, walls(t.data.task), n_valid)
    return ((pred - target) ** 2).mean()


def _validate_all(model: GNS, averaged: AveragedModel | None, val_data: list, val: dict,
                  step: int, cfg: TrainConfig) -> None:
    """Score the trained state and, if kept, the weight average (see :func:`_validate`)."""
    _validate(model, val_data, val, step, cfg)
    if averaged is not None:
        _validate(averaged.module, val_data, val, step, cfg, source='ema')


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    """Train (or resume) and write the weights file; returns a summary dict."""
    from tqdm import tqdm  # noqa: PLC0415

    if not 0 <= cfg.pushforward <= 1:
        raise ValueError(f'pushforward must be in [0, 1], got {cfg.pushforward}')
    if not 0 <= cfg.rollout_share <= 1 or cfg.pushforward + cfg.rollout_share > 1:
        raise ValueError('rollout_share must be in [0, 1] and pushforward + rollout_share <= 1, '
                         f'got {cfg.rollout_share} and {cfg.pushforward}')
    if cfg.stop_at < 0:
        raise ValueError(f'stop_at must be >= 0 (0: no stop), got {cfg.stop_at}')
    if not 0 <= cfg.weight_ema < 1:
        raise ValueError(f'weight_ema must be in [0, 1) (0: off), got {cfg.weight_ema}')
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    tasks = _prepare(cfg)
    if cfg.pushforward > 0:
        shortest = min((t.frames.shape[1] - 1) // cfg.model.frame_stride for t in tasks)
        if not 1 <= cfg.unroll < shortest:
            raise ValueError(f'unroll must be in [1, {shortest - 1}], got {cfg.unroll}')
    if cfg.rollout_share > 0:
        shortest = min((t.frames.shape[1] - 1) // cfg.model.frame_stride for t in tasks)
        if not 1 <= cfg.rollout_steps <= shortest:
            raise ValueError(f'rollout_steps must be in [1, {shortest}], got {cfg.rollout_steps}')
    if not cfg.rollout_mmd >= 0:
        raise ValueError(f'rollout_mmd must be >= 0 (0: off), got {cfg.rollout_mmd}')
    if cfg.rollout_mmd > 0 and cfg.rollout_share == 0:
        raise ValueError('rollout_mmd weighs a term of the rollout loss: set rollout_share > 0')
    if cfg.rollout_start_max < 0:
        raise ValueError(f'rollout_start_max must be >= 0 (0: anywhere), got '
                         f'{cfg.rollout_start_max}')
    names = [t.data.task.name for t in tasks]
    val_data = _prepare_val(cfg, names) if cfg.val_dir else None
    val_key = {'metric': cfg.val_metric, 'designs': cfg.val_designs,
               'dir': str(Path(cfg.val_dir).resolve()) if cfg.val_dir else ''}
    if cfg.weight_ema:
        val_key['ema'] = cfg.weight_ema
    if cfg.val_metric == 'window':
        val_key['window'] = [list(cfg.val_window_starts), cfg.val_window_frames]
    val = {**val_key, 'history': [], 'history_ema': [], 'best_step': None, 'best_score': None,
           'best_source': None, 'best_state_dict': None}
    ckpt_path = Path(cfg.run_dir) / 'checkpoint.pt'
    start, elapsed0, stored_ema, ema = 0, 0.0, None, None
    resuming = cfg.resume and ckpt_path.is_file()
    init_meta: dict = {}
    if not cfg.init_from:
        model = GNS(cfg.model)
    else:
        if resuming:
            raise ValueError(f'--init-from starts a new run, but {ckpt_path} exists and '
                             '--resume continues it: drop --init-from to resume, or use '
                             'another --run-dir')
        src, src_meta = load_weights(cfg.init_from)
        model = grow(src, cfg.model, cfg.grow_init)
        init_meta = {'init_from': str(cfg.init_from), 'init_from_steps': src_meta.get('steps'),
                     'init_from_mp_steps': src.cfg.mp_steps, 'grow_init': cfg.grow_init}
        if progress:
            print(f'new run from {cfg.init_from} (M {src.cfg.mp_steps} -> '
                  f'{cfg.model.mp_steps})')
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    if resuming:
        blob = torch.load(ckpt_path, map_location='cpu', weights_only=True)
        if not same_architecture(GNSConfig.from_dict(blob['config']), cfg.model):
            raise ValueError(f'{ckpt_path} was trained with another model config '
                             f'{blob["config"]}; use the same --latent/--mp-steps/...')
        model.load_state_dict(blob['state_dict'])
        opt.load_state_dict(blob['optimizer'])
        start, elapsed0 = int(blob['step']), float(blob.get('elapsed_s', 0.0))
        stored_val, stored_ema = blob.get('val') or {}, blob.get('ema')
        ema = blob.get('loss_ema')  # None in checkpoints written before it was stored
        init_meta = dict(blob.get('init') or {})  # where a --init-from run started
        if (val_data is not None and all(stored_val.get(k) == v for k, v in val_key.items())
                and stored_val.get('ema') == val_key.get('ema')):
            # same validation: the history and the best state carry over
            val = {'history_ema': [], 'best_source': 'trained', **stored_val}
        gen.manual_seed(cfg.seed + start)
        if progress:
            print(f'resumed from {ckpt_path} at step {start}')
    elif not cfg.init_from:
        for name, value in statistics(tasks, cfg.model).items():
            getattr(model, name).copy_(value)
    averaged = None
    if cfg.weight_ema:
        averaged = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(cfg.weight_ema),
                                 use_buffers=True)
        if stored_ema and stored_ema.get('decay') == cfg.weight_ema:
            averaged.module.load_state_dict(stored_ema['state_dict'])
            averaged.n_averaged.fill_(int(stored_ema['n']))
    model.train()
    t0 = time.perf_counter()
    end = min(cfg.steps, max(cfg.stop_at, start)) if cfg.stop_at else cfg.steps
    bar = tqdm(range(start, end), initial=start, total=cfg.steps, desc='train gns',
               unit='step', disable=not progress, mininterval=2.0)
    step = start
    for step in bar:
        loss = _step_loss(cfg, model, tasks[step % len(tasks)], gen)
        for group in opt.param_groups:
            group['lr'] = _lr(cfg, step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if averaged is not None:
            averaged.update_parameters(model)
        value = float(loss.detach())
        ema = value if ema is None else 0.98 * ema + 0.02 * value
        shown = {'loss': f'{ema:.4f}', 'lr': f'{_lr(cfg, step):.1e}'}
        if val['history']:
            shown['val'] = f'{val["history"][-1][1]:.4f}'
            shown['best'] = f'{val["best_score"]:.4f}@{val["best_step"]}'
        bar.set_postfix(shown, refresh=False)
        done = step + 1
        out_of_time = cfg.minutes > 0 and (time.perf_counter() - t0) / 60 >= cfg.minutes
        if val_data is not None and done % cfg.val_every == 0:
            _validate_all(model, averaged, val_data, val, done, cfg)
        if done % cfg.checkpoint_every == 0 or out_of_time:
            _save_checkpoint(ckpt_path, model, opt, done, cfg,
                             elapsed0 + time.perf_counter() - t0, val, averaged, ema,
                             init_meta)
        if out_of_time:
            break
    bar.close()
    done = step + 1 if end > start else start
    if val_data is not None and (not val['history'] or val['history'][-1][0] != done):
        _validate_all(model, averaged, val_data, val, done, cfg)  # the last too
    elapsed = elapsed0 + time.perf_counter() - t0
    _save_checkpoint(ckpt_path, model, opt, done, cfg, elapsed, val, averaged, ema, init_meta)
    # the loss EMA carries over a resume; None only where no step has ever been recorded
    meta = {'steps': done, 'train_seconds': round(elapsed, 1), 'loss_ema': ema,
            'tasks': ','.join(names),
            'train_rollouts': int(sum(len(t.frames) for t in tasks)), 'batch': cfg.batch,
            'lr': cfg.lr, 'lr_final': cfg.lr_final, 'seed': cfg.seed,
            'target_steps': cfg.steps, 'pushforward': cfg.pushforward, 'unroll': cfg.unroll,
            'weight_ema': cfg.weight_ema, 'rollout_share': cfg.rollout_share,
            'rollout_steps': cfg.rollout_steps, 'rollout_start_max': cfg.rollout_start_max,
            'rollout_mmd': cfg.rollout_mmd, **init_meta}
    if val_data is not None:
        model.load_state_dict(val['best_state_dict'])  # the checkpoint keeps the last state
        meta.update(val_dir=cfg.val_dir, val_designs=cfg.val_designs, val_metric=cfg.val_metric,
                    val_best_step=val['best_step'], val_best_score=val['best_score'],
                    val_best_source=val['best_source'], val_history=val['history'])
        if averaged is not None:
            meta['val_history_ema'] = val['history_ema']
        if cfg.val_metric == 'window':
            meta['val_window'] = val_key['window']
    elif averaged is not None:
        model.load_state_dict(averaged.module.state_dict())
    model.eval()
    save_weights(cfg.weights, model, meta)
    if progress:
        print(f'step {done}/{cfg.steps}, loss(ema) {ema}, {elapsed / 60:.1f} min; '
              f'wrote {cfg.weights}')
    return meta


def config_from_args(**kw) -> TrainConfig:
    """Build a TrainConfig; model fields and training fields come from keyword arguments."""
    model_keys = set(GNSConfig.__dataclass_fields__)
    model = replace(GNSConfig(), **{k: v for k, v in kw.items() if k in model_keys})
    rest = {k: v for k, v in kw.items() if k not in model_keys}
    return replace(TrainConfig(), model=model, **rest)


