"""Fine-tuning a diffusion prior on new runs, and the trainer that turns runs into versions.

:func:`finetune_prior` continues training an existing :class:`~.prior.Prior` on a
:class:`~diffdesign_ros.bags.dataset.Dataset` (the DSM loss of :mod:`.train`, Eq. 5).
:class:`PriorTrainer` ties the three pieces of retraining (no ROS: the ``prior_trainer`` node
wraps it): it collects examples (:mod:`.collect`), fine-tunes every ``retrain_every`` new
examples (or on demand) and writes the next version (:mod:`.versions`).
"""

from __future__ import annotations

import copy
import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from diffdesign_ros.bags.dataset import Dataset, DatasetFilter

#: Backends whose energies are the ground truth (the default of what is kept).
from diffdesign_ros.diffusion.collect import ExampleCollector
from diffdesign_ros.diffusion.prior import Prior, PriorError, default_weights
from diffdesign_ros.diffusion.versions import PriorVersion, latest_version, write_version


@dataclass(frozen=True)
class FinetuneConfig:
    """Settings of one fine-tuning round.

    Attributes:
        steps: optimiser steps.
        batch: examples per step.
        lr: initial learning rate (cosine decay to ``lr_final``).
        lr_final: final learning rate.
        ema: decay of the weights' moving average (the EMA starts at the prior's weights).
        p_uncond: probability of the null condition (classifier-free guidance dropout).
        grad_clip: clip of the gradient norm.
        seed: seed of batches and noise.
        top_percentile: with ``top_share``, the cost percentile of the top designs (0: off).
        top_share: their expected share of each batch
            (:func:`~diffdesign_ros.diffusion.train.top_weights`).

    """

    steps: int = 500
    batch: int = 128
    lr: float = 3e-4
    lr_final: float = 3e-5
    ema: float = 0.99
    p_uncond: float = 0.15
    grad_clip: float = 1.0
    seed: int = 0
    top_percentile: float = 0.0
    top_share: float = 0.0

    def validate(self) -> None:
        """Raise ValueError for settings a round cannot use."""
        from diffdesign_ros.diffusion.train import check_top  # noqa: PLC0415

        if self.steps < 1 or self.batch < 1:
            raise ValueError('steps and batch must be >= 1')
        if not 0 < self.lr_final <= self.lr:
            raise ValueError('need 0 < lr_final <= lr')
        if not 0 <= self.ema < 1 or not 0 <= self.p_uncond < 1:
            raise ValueError('ema and p_uncond must be in [0, 1)')
        check_top(self.top_percentile, self.top_share)


def finetune_prior(prior: Prior, ds: Dataset, cfg: FinetuneConfig | None = None) -> Prior:
    """Continue training ``prior`` on ``ds`` (its tasks, or members of its scene family).

    Returns a new Prior (``prior`` is not changed): the EMA weights, the goal and percentile
    ranges widened to those of ``ds``, and ``meta['finetune']`` listing every round.
    PriorError if ``ds`` does not fit the prior.
    """
    from diffdesign_ros.diffusion.train import (  # noqa: PLC0415
        _data_hash,
        _loss,
        config_record,
        draw_batch,
        examples_from,
        percentile_range,
        scene_keys_of,
        top_weights,
    )

    cfg = cfg or FinetuneConfig()
    cfg.validate()
    # a family prior knows a scene by its features, a task prior by name and scene key
    keys = {} if prior.family else scene_keys_of(ds)
    known = prior.meta.get('scene_keys', {})
    clash = sorted(n for n in keys if known.get(n, keys[n]) != keys[n])
    if clash:
        raise PriorError(f'the data hold other scenes under the names {", ".join(clash)} than '
                         'the prior learned')
    missing = sorted(set(ds.task_names) - set(prior.task_names))
    if missing and prior.family is None:
        raise PriorError(f'the prior was trained on {", ".join(prior.task_names)}; the data '
                         f'holds {", ".join(missing)}')
    if ds.designs.shape[1] != prior.dim:
        raise PriorError(f'the data has designs of {ds.designs.shape[1]} parameters; the '
                         f'prior makes {prior.dim}')
    if prior.family is None:  # the prior's task rows, in its order
        remap = np.asarray([prior.task_names.index(t) for t in ds.task_names], np.int64)
        defs = dict(zip(ds.task_names, ds.task_definitions, strict=True))
        ds = Dataset(ds.designs, ds.energies, ds.percentiles, remap[ds.task_index], ds.goals,
                     ds.run_index, ds.iteration, list(prior.task_names), ds.runs, ds.summary,
                     [defs.get(n, '') for n in prior.task_names])
    ex, scaler, feats = examples_from(ds, prior.family or '')
    if not (np.allclose(scaler.lower, prior.lower) and np.allclose(scaler.upper, prior.upper)):
        raise PriorError("the data's design bounds differ from the prior's")
    model = copy.deepcopy(prior.model)
    ema = copy.deepcopy(prior.model)
    for p in model.parameters():
        p.requires_grad_(True)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    n = len(ex.x)
    weights = top_weights(ex.cond.percentile.numpy(), cfg.top_percentile, cfg.top_share)
    loss = torch.zeros(())
    for step in range(cfg.steps):
        frac = step / max(1, cfg.steps - 1)
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))
        for group in opt.param_groups:
            group['lr'] = lr
        idx = draw_batch(n, cfg.batch, gen, weights)
        loss = _loss(model, prior.sde, ex.take(idx), gen, cfg.p_uncond)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        with torch.no_grad():
            for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
                pe.mul_(cfg.ema).add_(pm, alpha=1 - cfg.ema)
    has_goal = ex.cond.has_goal.numpy() > 0
    lo, hi = prior.goal_low.copy(), prior.goal_high.copy()
    if has_goal.any():
        new_lo, new_hi = feats[has_goal].min(0), feats[has_goal].max(0)
        lo = new_lo if not np.isfinite(lo).all() else np.minimum(lo, new_lo)
        hi = new_hi if not np.isfinite(hi).all() else np.maximum(hi, new_hi)
    meta = copy.deepcopy(prior.meta)
    if prior.family:  # keys an older round wrote too
        meta.pop('scene_keys', None)
    elif keys:
        meta['scene_keys'] = {**known, **keys}
    new_lo, new_hi = percentile_range(ds.percentiles)
    old_lo, old_hi = prior.percentile_range
    meta['percentile_range'] = [min(old_lo, new_lo), max(old_hi, new_hi)]
    # the data's hash, not a wall-clock time: the same round on the same data makes the same
    # file, so a script reproduces fine-tuned weights bit for bit
    meta['finetune'] = [*meta.get('finetune', []), {
        **config_record(cfg), 'examples': int(n), 'runs': len(ds.runs),
        'final_loss': float(loss.item()), 'data': _data_hash(ex)}]
    for p in ema.parameters():
        p.requires_grad_(False)
    return Prior(ema.eval(), prior.sde, list(prior.task_names), prior.lower.copy(),
                 prior.upper.copy(), lo, hi, meta)


# ---------------------------------------------------------------------------- versions
class PriorTrainer:
    """Collect examples and turn them into new prior versions (the prior_trainer node's core).

    Args:
        weights_dir: folder of the versions.
        name: the prior's name (its task): files ``prior_<name>_v*.pt``.
        initial_weights: prior to start from when ``weights_dir`` holds no version yet
            ('' = the shipped prior of task ``name``).
        retrain_every: new examples that make a round due (0: on demand only).
        finetune: settings of a round.
        flt: which collected examples a round trains on.
        collector: CollectorConfig fields other than the prior's tasks and size.

    """

    def __init__(self, weights_dir: str | Path, name: str, *, initial_weights: str = '',
                 retrain_every: int = 256, finetune: FinetuneConfig | None = None,
                 flt: DatasetFilter | None = None, **collector) -> None:
        """Load the newest version (or the initial prior); start collecting for it."""
        self.weights_dir, self.name = Path(weights_dir), name
        self.version = latest_version(self.weights_dir, name)
        path = self.version.path if self.version else Path(
            initial_weights or default_weights(name))
        self.prior = Prior.load(path)
        self.base_path = path
        self.retrain_every = int(retrain_every)
        self.finetune = finetune or FinetuneConfig()
        self.flt = flt
        self.collector = ExampleCollector.for_prior(self.prior, **collector)
        self._train_lock = threading.Lock()

    def due(self) -> bool:
        """Whether ``retrain_every`` new examples have arrived since the last round."""
        return self.retrain_every > 0 and self.collector.new_examples >= self.retrain_every

    def retrain(self) -> PriorVersion:
        """Fine-tune the current prior on every collected example; write the next version.

        One round at a time (a second caller waits). ValueError if nothing was collected.
        """
        with self._train_lock:
            pending = self.collector.new_examples
            ds = self.collector.dataset(self.flt)
            prior = finetune_prior(self.prior, ds, self.finetune)
            version = write_version(self.weights_dir, self.name, prior)
            self.prior, self.version = prior, version
            self.collector.mark_trained(pending)
            return version
