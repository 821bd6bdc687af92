"""Training the diffusion prior on a dataset of optimisation runs (DSM, Eq. 5).

Each example of a :class:`~diffdesign_ros.bags.dataset.Dataset` is a design with its task, goal
c and cost percentile. Training minimises the eps-prediction loss at ``t ~ U(t_min, 1)`` with
condition dropout (the null condition with probability ``p_uncond``, for classifier-free
guidance), Adam with a cosine learning-rate decay, gradient clipping and an exponential moving
average of the weights, which is what the prior file holds. Validation: the goals c of
``val_goals`` randomly chosen (task, c) groups are held out of training and their DSM loss
(fixed noise) is reported, so the figure is on goals the model never saw.

Resumable: ``<run_dir>/checkpoint.pt`` holds model, EMA, optimiser, step and generator states;
``resume=True`` continues from it (refused if the settings or the data differ).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from diffdesign_ros.bags.dataset import Dataset
from diffdesign_ros.diffusion.denoiser import Cond, MLPConfig, MLPDenoiser
from diffdesign_ros.diffusion.normalize import DesignScaler, goal_features
from diffdesign_ros.diffusion.prior import Prior
from diffdesign_ros.diffusion.sde import VPSDE, dsm_loss


@dataclass(frozen=True)
class PriorTrainConfig:
    """Settings of a training run.

    Attributes:
        steps: optimiser steps.
        batch: examples per step.
        lr: initial learning rate (cosine decay to ``lr_final``).
        lr_final: final learning rate.
        ema: decay of the weights' moving average.
        p_uncond: probability of the null condition (classifier-free guidance dropout).
        grad_clip: clip of the gradient norm.
        hidden: width of the MLP.
        layers: residual blocks of the MLP.
        embed: width of the embeddings.
        val_goals: (task, c) groups held out for validation (0: none).
        val_every: steps between validations and checkpoints.
        seed: seed of initialisation, batches, noise and the validation split.
        top_percentile: with ``top_share``, the cost percentile at or below which an example
            is one of the top designs of its goal (0: every example is drawn alike).
        top_share: expected share of the top designs in each batch (0: their share in the
            data; see :func:`top_weights`).
        family: a scene family (:mod:`diffdesign_ros.physics.scenes`): train one scene
            prior for every member, conditioned on each run's scene features in place of the
            task embedding and goal c; every task of the data must be a member. ``''``: a
            prior of the data's tasks.

    """

    steps: int = 20000
    batch: int = 256
    lr: float = 1e-3
    lr_final: float = 1e-5
    ema: float = 0.999
    p_uncond: float = 0.15
    grad_clip: float = 1.0
    hidden: int = 256
    layers: int = 3
    embed: int = 64
    val_goals: int = 4
    val_every: int = 1000
    seed: int = 0
    top_percentile: float = 0.0
    top_share: float = 0.0
    family: str = ''

    def validate(self) -> None:
        """Raise ValueError for settings a run cannot use."""
        for name in ('steps', 'batch', 'hidden', 'layers', 'embed', 'val_every'):
            if int(getattr(self, name)) < 1:
                raise ValueError(f'{name} must be >= 1, got {getattr(self, name)}')
        if not 0 < self.lr_final <= self.lr:
            raise ValueError('need 0 < lr_final <= lr')
        if not 0 <= self.ema < 1 or not 0 <= self.p_uncond < 1:
            raise ValueError('ema and p_uncond must be in [0, 1)')
        if self.val_goals < 0:
            raise ValueError(f'val_goals must be >= 0, got {self.val_goals}')
        check_top(self.top_percentile, self.top_share)
        if self.family:
            from diffdesign_ros.physics.scenes import family_of  # noqa: PLC0415

            family_of(self.family)


def check_top(top_percentile: float, top_share: float) -> None:
    """Raise ValueError unless both are off (0) or both in (0, 1)."""
    if not (0 <= top_percentile < 1 and 0 <= top_share < 1):
        raise ValueError(f'top_percentile and top_share must be in [0, 1), got '
                         f'{top_percentile} and {top_share}')
    if (top_percentile > 0) != (top_share > 0):
        raise ValueError('top_percentile and top_share go together (--top-percentile, '
                         '--top-share): set both or neither')


def top_weights(percentiles: np.ndarray, top_percentile: float,
                top_share: float) -> torch.Tensor | None:
    """Batch-sampling weights ``[M]`` that give the top designs ``top_share`` of a batch.

    Examples with a cost percentile ``<= top_percentile`` (the best designs of their goal c)
    get weight ``f``, the others 1, with ``f`` chosen so that they make up ``top_share`` of the
    draws in expectation: ``f n_top / (f n_top + n_rest) = top_share``. A prior conditioned on
    percentile 0 is asked for these designs, yet uniform batches show it a percentile below
    0.01 in 1 % of its examples. None (uniform draws) when ``top_share`` is 0. ValueError when
    no example, or every example, is a top design. The comparison is made in the dtype of
    ``percentiles`` (float32 in the training examples), so "at or below" holds as stored.
    """
    check_top(top_percentile, top_share)
    if top_share == 0:
        return None
    p = np.asarray(percentiles)
    top = p <= np.asarray(top_percentile, p.dtype)  # "at or below" in the percentiles' dtype
    n_top, n_rest = int(top.sum()), int((~top).sum())
    if n_top == 0:
        raise ValueError(f'no design is at or below cost percentile {top_percentile}: raise '
                         'the top percentile')
    if n_rest == 0:
        raise ValueError(f'every design is at or below cost percentile {top_percentile} (a '
                         'dataset cut to the top?): nothing to weight them against')
    f = top_share * n_rest / ((1 - top_share) * n_top)
    return torch.as_tensor(np.where(top, f, 1.0), dtype=torch.float64)


def draw_batch(n: int, batch: int, gen: torch.Generator,
               weights: torch.Tensor | None) -> torch.Tensor:
    """Draw ``batch`` indices of ``n`` examples, uniformly or by ``weights`` ``[n]``."""
    if weights is None:
        return torch.randint(n, (batch,), generator=gen)
    return torch.multinomial(weights, batch, replacement=True, generator=gen)


def config_record(cfg) -> dict:
    """Return a training config's settings as a dict, the top-design sampling only where on.

    Files trained without it keep their earlier records (and bytes) this way.
    """
    d = asdict(cfg)
    if not d.get('top_share'):
        d.pop('top_percentile', None)
        d.pop('top_share', None)
    if not d.get('family'):
        d.pop('family', None)
    return d


@dataclass
class Examples:
    """Training examples as tensors.

    Attributes:
        x: designs in ``[-1, 1]`` units ``[M, D]``.
        cond: their conditions (``null`` all False).
        group: ``[M]`` index of the (task, c) group of each example.

    """

    x: torch.Tensor
    cond: Cond
    group: np.ndarray

    def take(self, idx) -> Examples:
        """Return the examples at ``idx``."""
        idx = torch.as_tensor(idx, dtype=torch.int64)
        c = self.cond
        return Examples(self.x[idx], Cond(c.task[idx], c.goal[idx], c.has_goal[idx],
                                          c.percentile[idx], c.null[idx]),
                        self.group[idx.numpy()])


def scene_keys_of(ds: Dataset) -> dict[str, str]:
    """Scene keys of the dataset's defined tasks (not the table's), by task name.

    A prior keeps them (``meta['scene_keys']``) so that it serves a name only for the scene
    it learned (:meth:`~diffdesign_ros.diffusion.prior.Prior.check_task`).
    """
    from diffdesign_ros.physics.definitions import scene_key  # noqa: PLC0415

    return {n: scene_key(t) for n, d, t in
            zip(ds.task_names, ds.task_definitions, ds.tasks(), strict=True) if d}


def examples_from(ds: Dataset, family: str = '') -> tuple[Examples, DesignScaler, np.ndarray]:
    """Normalise a dataset; return the examples, the design scaler and goal features ``[M, G]``.

    All tasks of one prior share one design space (same D and bounds): ValueError otherwise.
    With a scene ``family`` every example is of task row 0 and its goal features are its
    scene's features (ValueError for a task outside the family).
    """
    tasks = ds.tasks()
    keys = [f'{t}@{g[0]:.9g},{g[1]:.9g}' for t, g in zip(ds.task_index, ds.goals, strict=True)]
    _, group = np.unique(np.asarray(keys), return_inverse=True)
    conditions = _scene_conditions if family else _task_conditions
    scaler, task_index, feats, has = conditions(ds, tasks, group, family)
    cond = Cond(torch.as_tensor(task_index, dtype=torch.int64),
                torch.as_tensor(feats, dtype=torch.float32),
                torch.as_tensor(has, dtype=torch.float32),
                torch.as_tensor(ds.percentiles, dtype=torch.float32),
                torch.zeros(len(ds.designs), dtype=torch.bool))
    x = torch.as_tensor(scaler.to_unit(ds.designs), dtype=torch.float32)
    return Examples(x, cond, group), scaler, feats


def _task_conditions(ds: Dataset, tasks: list, _group, _family):
    """Return a task prior's conditions: each example's task row and goal c (normalised)."""
    scaler = DesignScaler.of(tasks[0])
    for t in tasks[1:]:
        if t.design_dim != tasks[0].design_dim or not (
                np.allclose(t.lower, scaler.lower) and np.allclose(t.upper, scaler.upper)):
            raise ValueError(f'tasks {tasks[0].name!r} and {t.name!r} have different design '
                             'spaces; train one prior per design space')
    if ds.designs.shape[1] != tasks[0].design_dim:
        raise ValueError(f'dataset designs have {ds.designs.shape[1]} parameters, task '
                         f'{tasks[0].name!r} has {tasks[0].design_dim}')
    feats = np.zeros((len(ds.designs), 2))
    has = np.zeros(len(ds.designs))
    for ti, t in enumerate(tasks):
        rows = np.flatnonzero(ds.task_index == ti)
        if t.goal_range is None:
            continue
        for r in rows:  # goal features per example (c differs per run)
            f, h = goal_features(t.with_goal(tuple(ds.goals[r])))
            feats[r], has[r] = f, h
    return scaler, ds.task_index, feats, has


def _scene_conditions(ds: Dataset, tasks: list, group: np.ndarray, family: str):
    """Return a scene prior's conditions: row 0 and each example's scene features."""
    from diffdesign_ros.physics.scenes import FEATURES, family_of, scene_features  # noqa: PLC0415

    fam = family_of(family)
    scaler = DesignScaler.of(fam.template())
    for t in tasks:
        if t.design_dim != scaler.lower.size or not (
                np.allclose(t.lower, scaler.lower) and np.allclose(t.upper, scaler.upper)):
            raise ValueError(f'task {t.name!r} has another design space than family {family}')
    per_group = np.zeros((int(group.max()) + 1, len(FEATURES)))
    for k in range(len(per_group)):  # one scene (task and c) a group
        r = int(np.flatnonzero(group == k)[0])
        t, g = tasks[ds.task_index[r]], ds.goals[r]
        per_group[k] = scene_features(t.with_goal(tuple(g)) if t.goal is not None else t, fam)
    n = len(ds.designs)
    return scaler, np.zeros(n, np.int64), per_group[group], np.ones(n)


def split_groups(group: np.ndarray, n_val: int, seed: int) -> np.ndarray:
    """Boolean ``[M]``: True for examples of ``n_val`` groups drawn under ``seed``."""
    groups = np.unique(group)
    if n_val >= len(groups):
        raise ValueError(f'val_goals={n_val} leaves no training goals ({len(groups)} in all)')
    val = np.random.default_rng(seed).choice(groups, size=n_val, replace=False)
    return np.isin(group, val)


def _loss(model, sde: VPSDE, ex: Examples, gen: torch.Generator, p_uncond: float):
    n = len(ex.x)
    t = sde.t_min + (1 - sde.t_min) * torch.rand(n, generator=gen)
    eps = torch.randn(ex.x.shape, generator=gen)
    null = torch.rand(n, generator=gen) < p_uncond
    return dsm_loss(model(sde.noise(ex.x, t, eps), t, ex.cond.with_null(null)), eps)


@torch.no_grad()
def validation_loss(model, sde: VPSDE, ex: Examples, seed: int = 12345,
                    repeats: int = 4) -> float:
    """Conditional DSM loss on ``ex`` with fixed noise (the same draws at every validation)."""
    gen = torch.Generator().manual_seed(seed)
    return float(np.mean([_loss(model, sde, ex, gen, 0.0).item() for _ in range(repeats)]))


def percentile_range(percentiles: np.ndarray) -> list[float]:
    """Lowest and highest cost percentile of a dataset ``[M]`` (what a prior can be asked for).

    A dataset built with a cost cutoff (``dataset build --max-percentile``) holds only the best
    designs of each goal, so the prior it trains knows only those percentiles.
    """
    p = np.asarray(percentiles, np.float64)
    if p.size == 0 or not np.isfinite(p).all():
        raise ValueError('the dataset has no (finite) cost percentiles')
    return [float(p.min()), float(p.max())]


def _data_hash(ex: Examples) -> str:
    h = hashlib.sha256(ex.x.numpy().tobytes())
    h.update(ex.cond.percentile.numpy().tobytes())
    h.update(ex.cond.goal.numpy().tobytes())
    return h.hexdigest()[:16]


def train_prior(ds: Dataset, cfg: PriorTrainConfig, run_dir: str | Path, *,
                resume: bool = False, progress: bool = True, sde: VPSDE | None = None) -> Prior:
    """Train a prior on ``ds``; checkpoints in ``run_dir``; returns the EMA prior."""
    cfg.validate()
    sde = sde or VPSDE()
    sde.validate()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ex, scaler, feats = examples_from(ds, cfg.family)
    is_val = split_groups(ex.group, cfg.val_goals, cfg.seed) if cfg.val_goals else \
        np.zeros(len(ex.x), bool)
    train_ex, val_ex = ex.take(np.flatnonzero(~is_val)), ex.take(np.flatnonzero(is_val))
    torch.manual_seed(cfg.seed)
    mcfg = MLPConfig(dim=ex.x.shape[1], n_tasks=1 if cfg.family else len(ds.task_names),
                     hidden=cfg.hidden, layers=cfg.layers, embed=cfg.embed,
                     goal_dim=feats.shape[1])
    model, ema = MLPDenoiser(mcfg), MLPDenoiser(mcfg)
    ema.load_state_dict(model.state_dict())
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    step, history = 0, []
    ident = {'config': config_record(cfg), 'sde': asdict(sde), 'data': _data_hash(ex)}
    ckpt = run_dir / 'checkpoint.pt'
    if resume:
        if not ckpt.is_file():
            raise ValueError(f'--resume: no checkpoint in {run_dir}')
        blob = torch.load(ckpt, map_location='cpu', weights_only=True)
        stored = json.loads(blob['ident'])
        if stored != json.loads(json.dumps(ident)):
            diff = sorted(k for k in ident if stored.get(k) != json.loads(json.dumps(ident))[k])
            raise ValueError(f'{ckpt} was made with other settings or data ({", ".join(diff)})')
        model.load_state_dict(blob['model'])
        ema.load_state_dict(blob['ema'])
        opt.load_state_dict(blob['opt'])
        gen.set_state(blob['gen'])
        step, history = int(blob['step']), json.loads(blob['history'])
    bar = None
    if progress:
        from tqdm import tqdm  # noqa: PLC0415

        bar = tqdm(total=cfg.steps, initial=step, desc='train prior', unit='step')
    n_train = len(train_ex.x)
    weights = top_weights(train_ex.cond.percentile.numpy(), cfg.top_percentile, cfg.top_share)
    while step < cfg.steps:
        frac = step / max(1, cfg.steps - 1)
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))
        for group in opt.param_groups:
            group['lr'] = lr
        idx = draw_batch(n_train, cfg.batch, gen, weights)
        loss = _loss(model, sde, train_ex.take(idx), gen, cfg.p_uncond)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        with torch.no_grad():
            for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
                pe.mul_(cfg.ema).add_(pm, alpha=1 - cfg.ema)
        step += 1
        if bar is not None:
            bar.update(1)
        if step % cfg.val_every == 0 or step == cfg.steps:
            entry = {'step': step, 'train_loss': float(loss.item())}
            if len(val_ex.x):
                entry['val_loss_ema'] = validation_loss(ema, sde, val_ex)
            history.append(entry)
            if bar is not None:
                bar.set_postfix({k: f'{v:.4f}' for k, v in entry.items() if k != 'step'})
            torch.save({'ident': json.dumps(ident), 'model': model.state_dict(),
                        'ema': ema.state_dict(), 'opt': opt.state_dict(), 'gen': gen.get_state(),
                        'step': step, 'history': json.dumps(history)}, run_dir / 'ckpt.tmp')
            (run_dir / 'ckpt.tmp').replace(ckpt)
    if bar is not None:
        bar.close()
    has_goal = ex.cond.has_goal.numpy() > 0
    lo = feats[has_goal].min(0) if has_goal.any() else np.full(2, np.nan)
    hi = feats[has_goal].max(0) if has_goal.any() else np.full(2, np.nan)
    val_groups = sorted({str(k) for k in np.unique(ex.group[is_val])})
    meta = {'train': config_record(cfg), 'examples': int(n_train),
            'val_examples': int(len(val_ex.x)), 'val_groups': val_groups, 'history': history,
            'data': ident['data'], 'runs': len(ds.runs),
            'percentile_range': percentile_range(ds.percentiles)}
    names = list(ds.task_names)
    keys = {} if cfg.family else scene_keys_of(ds)
    if cfg.family:  # serves every member of the family: no per-scene keys
        meta['family'], names = cfg.family, [cfg.family]
    elif keys:
        meta['scene_keys'] = keys
    for p in ema.parameters():
        p.requires_grad_(False)
    return Prior(ema.eval(), sde, names, scaler.lower, scaler.upper, lo, hi, meta)
