"""Retraining the diffusion prior from runs, live or replayed (no ROS: the trainer node wraps it).

Three pieces, each usable alone:

* :class:`ExampleCollector` is fed the design server's messages one by one, as fields (goal,
  candidate batches, energy batches, result; the ``prior_trainer`` node converts them) or
  whole bags (:meth:`ExampleCollector.add_bag`, which reads them with
  :func:`~diffdesign_ros.bags.reader.read_run`, the reader of ``dataset build``). An example is
  one evaluated design of a run; a run's examples are learned from once its result arrived and
  every iteration the result counts is there. Duplicates (key: run id + iteration, so a bag
  replayed twice adds nothing) are counted once; energies of other backends than the accepted
  ones (default: ground truth only) are not kept; a foreign, truncated or mismatched run (a
  task or design size the prior cannot learn) raises :class:`RunRejected` naming the run and
  the problem, and nothing of it is learned.
* :func:`finetune_prior` continues training an existing :class:`~.prior.Prior` on a
  :class:`~diffdesign_ros.bags.dataset.Dataset` (the DSM loss of :mod:`.train`, Eq. 5).
* :func:`write_version` / :func:`latest_version` keep numbered weights,
  ``<dir>/prior_<name>_v0003.pt``, and a pointer file ``<dir>/prior_<name>.latest`` naming
  the newest. Both are written atomically (temporary file in the same folder, fsync,
  ``os.replace``, fsync of the folder) and the pointer is written last: it is the commit. A
  process killed at any instant leaves the pointer naming complete weights, and a reader
  (:func:`latest_version`) checks the file's size and SHA-256 against the pointer, so it never
  sees a half-written file.

:class:`PriorTrainer` ties them: collect, fine-tune every ``retrain_every`` new examples (or on
demand), write the next version.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import os
import re
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from diffdesign_ros.bags.dataset import Dataset, DatasetFilter, dataset_from_runs
from diffdesign_ros.bags.reader import IterationLog, RunLog, read_run
from diffdesign_ros.diffusion.prior import Prior, PriorError, default_weights

#: Backends whose energies are the ground truth (the default of what is kept).
GROUND_TRUTH = ('ground_truth',)


class RunRejected(ValueError):
    """A run the collector will learn nothing from.

    Attributes:
        run_id: the run ('' where the message named none).
        kind: ``foreign`` (not a diffdesign run), ``mismatched`` (a task or design size the
            prior cannot learn, inconsistent messages), ``truncated`` (iterations missing),
            or ``backend`` (energies of a backend that is not accepted).

    """

    def __init__(self, kind: str, run_id: str, message: str) -> None:
        """Name the run and the problem in the message."""
        super().__init__(f'run {run_id or "(no run id)"}: {kind}: {message}')
        self.kind, self.run_id = kind, run_id


@dataclass(frozen=True)
class TaskKey:
    """The ``TaskSpec`` a message carries.

    Attributes:
        name: task name.
        goal: goal c (empty tuple = the task's default).
        backend: simulator backend ('' = the evaluator's default).

    """

    name: str
    goal: tuple[float, ...] = ()
    backend: str = ''

    @classmethod
    def of(cls, name: str, goal=(), backend: str = '') -> TaskKey:
        """Build a key from message fields (any float sequence as goal)."""
        return cls(str(name), tuple(float(g) for g in goal), str(backend))


@dataclass
class _Run:
    """What the collector holds of one run while it is open."""

    run_id: str
    task: TaskKey
    goal_msg: dict = field(default_factory=dict)
    candidates: dict = field(default_factory=dict)   # iteration -> (designs [B, D], stamp)
    early: dict = field(default_factory=dict)        # iteration -> energy fields (no batch yet)
    iterations: dict = field(default_factory=dict)   # iteration -> IterationLog
    result: dict | None = None
    last_seen: float = 0.0


@dataclass(frozen=True)
class CollectorConfig:
    """What the collector keeps.

    Attributes:
        task_names: tasks the prior knows (runs of other tasks are mismatched).
        dim: design parameters D of the prior.
        backends: backends whose energies are kept (default: ground truth only).
        default_backend: the backend a run that names none (``''``) was evaluated on, the
            evaluator's ``default_backend``.
        allow_incomplete: also learn from runs that never got a result (killed), once idle
            for ``run_timeout_s``.
        result_wait_s: how long a result may wait for iterations it counts (DDS delivers
            topics independently) before the run is truncated.
        run_timeout_s: an open run idle this long without a result is closed (killed run).

    """

    task_names: tuple[str, ...]
    dim: int
    backends: tuple[str, ...] = GROUND_TRUTH
    default_backend: str = 'ground_truth'
    allow_incomplete: bool = False
    result_wait_s: float = 30.0
    run_timeout_s: float = 3600.0


class ExampleCollector:
    """Collect training examples from the design server's messages (thread safe).

    Every ``on_*`` method takes a message's fields; :meth:`on_candidates` and
    :meth:`on_energies` return how many examples became pending, :meth:`on_result` the run it
    completed (or None). A message that makes its run unusable raises :class:`RunRejected`
    once; later messages of that run are ignored. Counters are in :attr:`stats`.
    """

    def __init__(self, cfg: CollectorConfig) -> None:
        """Start empty."""
        from diffdesign_ros.physics.tasks import available_tasks  # noqa: PLC0415

        self.cfg = cfg
        self.known_tasks = set(available_tasks())
        self._lock = threading.RLock()
        self._open: dict[str, _Run] = {}
        self._done: dict[str, RunLog] = {}         # run id -> completed run, in order
        self._rejected: dict[str, RunRejected] = {}  # run id -> why
        self._goals: deque = deque(maxlen=256)     # goal messages not matched to a run yet
        self._orphans: list[tuple[float, dict]] = []  # results not matched to a run yet
        self._new = 0
        self.stats = {'examples': 0, 'runs': 0, 'duplicates': 0, 'ignored': 0,
                      'rejected': 0}

    @classmethod
    def for_prior(cls, prior: Prior, **kw) -> ExampleCollector:
        """Make a collector for the tasks and design size of ``prior`` (``kw``: the config)."""
        return cls(CollectorConfig(task_names=tuple(prior.task_names), dim=prior.dim, **kw))

    # ------------------------------------------------------------------ counters
    @property
    def new_examples(self) -> int:
        """Examples of completed runs since the last :meth:`mark_trained`."""
        return self._new

    def mark_trained(self, count: int | None = None) -> None:
        """Take ``count`` (default: all) new examples as learned from."""
        with self._lock:
            self._new = 0 if count is None else max(0, self._new - int(count))

    def runs(self) -> list[RunLog]:
        """Return the completed runs, in the order they completed."""
        with self._lock:
            return list(self._done.values())

    def rejected(self) -> dict[str, str]:
        """Return run id -> why it was rejected."""
        with self._lock:
            return {k: str(v) for k, v in self._rejected.items()}

    # ------------------------------------------------------------------ checks
    def _reject(self, run_id: str, kind: str, message: str) -> RunRejected:
        exc = RunRejected(kind, run_id, message)
        if run_id:
            self._rejected[run_id] = exc
            self._open.pop(run_id, None)
        self.stats['rejected'] += 1
        return exc

    def _run_for(self, run_id: str, task: TaskKey, now: float) -> _Run | None:
        """Return the open run of a batch (made on its first batch); None: ignore the batch.

        An ignored batch is counted: a duplicate if its run is done, else ignored (rejected).
        """
        if run_id in self._rejected or run_id in self._done:
            self.stats['duplicates' if run_id in self._done else 'ignored'] += 1
            return None
        run = self._open.get(run_id)
        if run is not None:
            if run.task != task:
                raise self._reject(run_id, 'mismatched', f'its batches name task {task}, '
                                   f'its first batch named {run.task}')
            run.last_seen = now
            return run
        if not run_id:
            raise self._reject('', 'foreign', 'a batch without a run id is not from an '
                               'optimisation run')
        if task.name not in self.known_tasks:
            raise self._reject(run_id, 'foreign', f'unknown task {task.name!r}')
        if task.name not in self.cfg.task_names:
            raise self._reject(run_id, 'mismatched', f'task {task.name!r}; the prior is for '
                               f'{", ".join(self.cfg.task_names)}')
        backend = task.backend or self.cfg.default_backend
        if backend not in self.cfg.backends:
            raise self._reject(run_id, 'backend', f'energies of backend {backend!r} are not '
                               f'kept (accepted: {", ".join(self.cfg.backends)})')
        run = _Run(run_id, task, last_seen=now)
        for i, g in enumerate(self._goals):  # the oldest goal of the same task spec
            if g['task'] == task:
                run.goal_msg = g
                del self._goals[i]
                break
        self._open[run_id] = run
        return run

    # ------------------------------------------------------------------ messages
    def on_goal(self, task: TaskKey, method: str = '', budget: int = 0, seed: int = 0,
                options_json: str = '') -> None:
        """Take an ``Optimize_Goal``: it names the method of the next run of its task spec."""
        with self._lock:
            self._goals.append({'task': task, 'method': str(method), 'budget': int(budget),
                                'seed': int(seed), 'options_json': str(options_json)})

    def on_candidates(self, run_id: str, iteration: int, task: TaskKey, designs: np.ndarray,
                      stamp_ns: int = 0, now: float | None = None) -> int:
        """Take a ``DesignBatch``, ``designs`` float ``[B, D]``; return examples completed."""
        now = time.monotonic() if now is None else now
        with self._lock:
            run = self._run_for(run_id, task, now)
            if run is None:
                return 0
            designs = np.asarray(designs, np.float64)
            if designs.ndim != 2 or designs.shape[0] == 0:
                raise self._reject(run_id, 'mismatched', f'iteration {iteration}: designs of '
                                   f'shape {designs.shape}, not [B, D]')
            if designs.shape[1] != self.cfg.dim:
                raise self._reject(run_id, 'mismatched', f'designs of {designs.shape[1]} '
                                   f'parameters; the prior makes {self.cfg.dim}')
            if not np.isfinite(designs).all():
                raise self._reject(run_id, 'mismatched', f'iteration {iteration}: non-finite '
                                   'design values')
            it = int(iteration)
            if it in run.candidates or it in run.iterations:
                self.stats['duplicates'] += 1
                return 0
            run.candidates[it] = (designs, int(stamp_ns))
            if it in run.early:
                return self._pair(run, it)
            return 0

    def on_energies(self, run_id: str, iteration: int, task: TaskKey, energies: np.ndarray,
                    simulator_calls: int = 0, compute_seconds: float = 0.0,
                    gradient_calls: int = 0, now: float | None = None) -> int:
        """Take an ``EnergyBatch``, ``energies`` float ``[B]``; return examples completed."""
        now = time.monotonic() if now is None else now
        with self._lock:
            run = self._run_for(run_id, task, now)
            if run is None:
                return 0
            it = int(iteration)
            if it in run.iterations or it in run.early:
                self.stats['duplicates'] += 1
                return 0
            run.early[it] = {'energies': np.asarray(energies, np.float64).reshape(-1),
                             'simulator_calls': int(simulator_calls),
                             'compute_seconds': float(compute_seconds),
                             'gradient_calls': int(gradient_calls)}
            if it in run.candidates:
                return self._pair(run, it)
            return 0

    def _pair(self, run: _Run, it: int) -> int:
        """Join iteration ``it``'s designs and energies; complete the run if it can."""
        designs, stamp = run.candidates.pop(it)
        e = run.early.pop(it)
        if e['energies'].shape != (len(designs),):
            raise self._reject(run.run_id, 'mismatched', f'iteration {it}: '
                               f'{e["energies"].size} energies for {len(designs)} designs')
        if not np.isfinite(e['energies']).all():
            raise self._reject(run.run_id, 'mismatched', f'iteration {it}: non-finite energies')
        run.iterations[it] = IterationLog(
            iteration=it, designs=designs, energies=e['energies'],
            simulator_calls=e['simulator_calls'], compute_seconds=e['compute_seconds'],
            stamp_ns=stamp, gradient_calls=e['gradient_calls'])
        if run.result is None:
            self._match_orphans(run)
        return self._try_complete(run) if run.result is not None else 0

    def on_result(self, error_code: int, iterations: int, best_energy: float,
                  best_design=(), bag_path: str = '', calls_used: int = 0,
                  error_msg: str = '', now: float | None = None) -> RunLog | None:
        """Take an ``Optimize_Result``: complete its run (found by its bag's name or best).

        Returns the completed run, or None while the run it belongs to is not known yet or
        still misses iterations (a later batch or :meth:`expire` decides).
        """
        now = time.monotonic() if now is None else now
        res = {'error_code': int(error_code), 'error_msg': str(error_msg),
               'best_design': np.asarray(best_design, np.float64),
               'best_energy': float(best_energy), 'calls_used': int(calls_used),
               'iterations': int(iterations), 'bag_path': str(bag_path)}
        with self._lock:
            run_id = Path(res['bag_path']).name if res['bag_path'] else ''
            if run_id in self._done or run_id in self._rejected:
                self.stats['duplicates' if run_id in self._done else 'ignored'] += 1
                return None
            run = self._open.get(run_id) or self._match(res)
            if run is None:
                self._orphans.append((now, res))
                return None
            run.result, run.last_seen = res, now
            before = len(self._done)
            self._try_complete(run)
            return self._done[run.run_id] if len(self._done) > before else None

    def _match(self, res: dict) -> _Run | None:
        """Find the open run of a result without a known bag name (by its best design)."""
        for run in self._open.values():
            if run.result is None and run.iterations and len(run.iterations) == \
                    res['iterations']:
                best = min(run.iterations.values(), key=lambda i: i.energies.min())
                k = int(np.argmin(best.energies))
                if best.energies[k] == res['best_energy'] and np.array_equal(
                        best.designs[k], res['best_design']):
                    return run
        return None

    def _match_orphans(self, run: _Run) -> None:
        for k, (_t, res) in enumerate(self._orphans):
            if (res['bag_path'] and Path(res['bag_path']).name == run.run_id) or \
                    self._match(res) is run:
                run.result = res
                del self._orphans[k]
                return

    def _try_complete(self, run: _Run) -> int:
        """Complete ``run`` if its result's iterations are all there; examples added."""
        want, have = run.result['iterations'], len(run.iterations)
        if have > want or (have == want and sorted(run.iterations) != list(range(want))):
            raise self._reject(run.run_id, 'mismatched', f'the result counts {want} '
                               f'iterations, the run has {sorted(run.iterations)}')
        if have < want:
            return 0  # the rest may still be on its way
        return self._finish(run, run.result)

    def _finish(self, run: _Run, result: dict | None) -> int:
        g = run.goal_msg
        log = RunLog(path=Path(result['bag_path'] if result else ''), run_id=run.run_id,
                     task=run.task.name, goal=run.task.goal,
                     backend=run.task.backend, method=g.get('method', ''),
                     budget=g.get('budget', 0), seed=g.get('seed', 0),
                     options_json=g.get('options_json', ''),
                     iterations=[run.iterations[i] for i in sorted(run.iterations)],
                     result=result)
        del self._open[run.run_id]
        self._done[run.run_id] = log
        n = int(sum(len(it.energies) for it in log.iterations))
        self._new += n
        self.stats['examples'] += n
        self.stats['runs'] += 1
        return n

    def expire(self, now: float | None = None) -> list[RunRejected]:
        """Close what waited too long; return the reports (nothing of them is learned).

        A result still missing iterations after ``result_wait_s`` truncates its run; a result
        of a run whose batches never arrived (a trainer that joined late) is reported; an
        open run idle for ``run_timeout_s`` without a result (killed) is learned from only
        with ``allow_incomplete``.
        """
        now = time.monotonic() if now is None else now
        out = []
        with self._lock:
            for run in list(self._open.values()):
                idle = now - run.last_seen
                if run.result is not None and idle > self.cfg.result_wait_s:
                    out.append(self._reject(run.run_id, 'truncated', f'the result counts '
                                            f'{run.result["iterations"]} iterations, '
                                            f'{len(run.iterations)} arrived'))
                elif run.result is None and idle > self.cfg.run_timeout_s:
                    if self.cfg.allow_incomplete and run.iterations:
                        self._finish(run, None)
                    else:
                        out.append(self._reject(run.run_id, 'truncated', 'no result '
                                                f'(killed?) after {len(run.iterations)} '
                                                'iteration(s)'))
            keep = []
            for t, res in self._orphans:
                if now - t > self.cfg.result_wait_s:
                    name = Path(res['bag_path']).name if res['bag_path'] else ''
                    out.append(self._reject(name, 'truncated', 'a result whose batches never '
                                            'arrived (recorded before this trainer started?)'))
                else:
                    keep.append((t, res))
            self._orphans = keep
        return out

    # ------------------------------------------------------------------ whole bags
    def add_run(self, log: RunLog) -> int:
        """Feed a run read back from its bag, message by message; returns examples added.

        Raises RunRejected if it cannot be learned from; a run without a result (killed) is
        truncated unless ``allow_incomplete``.
        """
        task = TaskKey(log.task, tuple(log.goal), log.backend)
        if log.run_id in self._rejected:  # the same bag again: the same report
            raise self._rejected[log.run_id]
        if not log.iterations:
            raise RunRejected('truncated', log.run_id, f'{log.path}: no completed iteration')
        with self._lock:
            self.on_goal(task, log.method, log.budget, log.seed, log.options_json)
            before = self.stats['examples']
            for it in log.iterations:
                self.on_candidates(log.run_id, it.iteration, task, it.designs, it.stamp_ns)
                self.on_energies(log.run_id, it.iteration, task, it.energies,
                                 it.simulator_calls, it.compute_seconds, it.gradient_calls)
            if log.result is not None:
                r = log.result
                # the bag's own path names its run (a copied bag's result names the original)
                self.on_result(r['error_code'], r['iterations'], r['best_energy'],
                               r['best_design'], str(log.path.parent / log.run_id),
                               r['calls_used'], r['error_msg'])
            elif log.run_id in self._open:
                if not self.cfg.allow_incomplete:
                    raise self._reject(log.run_id, 'truncated', f'{log.path}: no recorded '
                                       f'result (killed?) after {len(log.iterations)} '
                                       'iteration(s); allow_incomplete to use them')
                self._finish(self._open[log.run_id], None)
            if log.run_id in self._open:  # the result counts iterations the bag lacks
                raise self._reject(log.run_id, 'truncated', f'{log.path}: the result counts '
                                   'iterations the bag does not hold')
            if log.run_id in self._done:
                self._done[log.run_id].path = Path(log.path)
            return self.stats['examples'] - before

    def add_bag(self, path: str | Path) -> int:
        """Read a bag with ``read_run`` (BagError: foreign or truncated) and :meth:`add_run`."""
        return self.add_run(read_run(path))

    # ------------------------------------------------------------------ dataset
    def dataset(self, flt: DatasetFilter | None = None) -> Dataset:
        """Return every completed run as a :class:`Dataset` (``bags.dataset.dataset_from_runs``).

        ValueError until a run with an evaluated design has been collected.
        """
        runs = [log for log in self.runs() if log.iterations]
        if not runs:
            raise ValueError('no run with an evaluated design collected yet')
        return dataset_from_runs(runs, flt)


def bag_dirs(paths) -> list[Path]:
    """Expand bag arguments: a bag directory as is, a folder of bags to its bags, sorted.

    A folder without ``metadata.yaml`` stands for its subfolders that have one (a campaign's
    ``--out``, a design server's ``bag_dir``; ``.partial/`` is skipped); anything else is
    passed on as is, for the reader to report.
    """
    out = []
    for arg in paths:
        path = Path(arg)
        inner = sorted(p for p in path.iterdir() if (p / 'metadata.yaml').is_file()) \
            if path.is_dir() and not (path / 'metadata.yaml').exists() else []
        out.extend(inner or [path])
    return out


# ---------------------------------------------------------------------------- fine-tuning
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
    """Continue training ``prior`` on ``ds`` (every task of ``ds`` must be one of its tasks).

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
    keys, known = scene_keys_of(ds), prior.meta.get('scene_keys', {})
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
    if keys:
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
POINTER_FORMAT = 'diffdesign-prior-pointer-v1'
_VERSION = re.compile(r'^prior_(?P<name>.+)_v(?P<n>\d{4,})\.pt$')


@dataclass(frozen=True)
class PriorVersion:
    """One committed version of a prior's weights.

    Attributes:
        name: the prior's name (its task, ``prior_<name>_v0003.pt``).
        version: version number, from 1.
        path: the weights file.
        size: its size [bytes].
        sha256: its SHA-256 (hex).

    """

    name: str
    version: int
    path: Path
    size: int
    sha256: str

    def to_json(self) -> str:
        """JSON of the version (``path`` as a string): what the trainer publishes."""
        return json.dumps({**asdict(self), 'path': str(self.path)})


def version_path(weights_dir: str | Path, name: str, version: int) -> Path:
    """``<weights_dir>/prior_<name>_v<version:04d>.pt``."""
    return Path(weights_dir) / f'prior_{name}_v{int(version):04d}.pt'


def pointer_path(weights_dir: str | Path, name: str) -> Path:
    """``<weights_dir>/prior_<name>.latest``: JSON naming the newest committed version."""
    return Path(weights_dir) / f'prior_{name}.latest'


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write(path: Path, write) -> None:
    """``write(fh)`` into a temporary file beside ``path``, fsync, replace, fsync the folder.

    The temporary name (``.<name>.<pid>.tmp``) matches no version or pointer name, so no
    reader ever opens it.
    """
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    try:
        with open(tmp, 'wb') as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _versions_on_disk(weights_dir: Path, name: str) -> list[int]:
    out = []
    for p in weights_dir.glob(f'prior_{name}_v*.pt') if weights_dir.is_dir() else ():
        m = _VERSION.match(p.name)
        if m and m.group('name') == name:
            out.append(int(m.group('n')))
    return out


def write_version(weights_dir: str | Path, name: str, prior: Prior) -> PriorVersion:
    """Write ``prior`` as the next version of ``name`` and commit it (pointer last).

    The number is one past every version file and pointer on disk, so a version left
    uncommitted by a kill is never overwritten. Returns the committed version.
    """
    weights_dir = Path(weights_dir)
    weights_dir.mkdir(parents=True, exist_ok=True)
    current = latest_version(weights_dir, name)
    number = max([0, *_versions_on_disk(weights_dir, name),
                  current.version if current else 0]) + 1
    path = version_path(weights_dir, name, number)
    buf = io.BytesIO()
    torch.save(prior.state(), buf)
    data = buf.getvalue()
    _atomic_write(path, lambda fh: fh.write(data))
    version = PriorVersion(name, number, path, len(data), hashlib.sha256(data).hexdigest())
    pointer = {'format': POINTER_FORMAT, 'name': name, 'version': number, 'file': path.name,
               'size': version.size, 'sha256': version.sha256}
    _atomic_write(pointer_path(weights_dir, name),
                  lambda fh: fh.write(json.dumps(pointer).encode()))
    return version


def latest_version(weights_dir: str | Path, name: str, *,
                   verify: bool = True) -> PriorVersion | None:
    """Return the newest committed version of ``name`` in ``weights_dir`` (None: none yet).

    Reads the pointer file; with ``verify`` the weights file's size and SHA-256 must be the
    pointer's (PriorError otherwise: the folder was tampered with, not a half-written file,
    which the write order rules out).
    """
    ptr = pointer_path(weights_dir, name)
    try:
        blob = json.loads(ptr.read_bytes())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise PriorError(f'{ptr}: unreadable version pointer ({exc})') from None
    if not isinstance(blob, dict) or blob.get('format') != POINTER_FORMAT:
        raise PriorError(f'{ptr}: not a prior version pointer')
    path = Path(weights_dir) / blob['file']
    version = PriorVersion(name, int(blob['version']), path, int(blob['size']),
                           str(blob['sha256']))
    if verify:
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise PriorError(f'{ptr} names {path}, which cannot be read ({exc})') from None
        if len(data) != version.size or hashlib.sha256(data).hexdigest() != version.sha256:
            raise PriorError(f'{path} is not the file {ptr} committed (size or SHA-256)')
    return version


# ---------------------------------------------------------------------------- trainer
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
