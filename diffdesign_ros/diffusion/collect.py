"""Collecting examples for the diffusion prior from runs, live or replayed (no ROS).

:class:`ExampleCollector` is fed the design server's messages one by one, as fields (goal,
candidate batches, energy batches, result; the ``prior_trainer`` node converts them) or whole
bags (:meth:`ExampleCollector.add_bag`, which reads them with
:func:`~diffdesign_ros.bags.reader.read_run`, the reader of ``dataset build``). An example is
one evaluated design of a run; a run's examples are learned from once its result arrived and
every iteration the result counts is there. Duplicates (key: run id + iteration, so a bag
replayed twice adds nothing) are counted once; energies of other backends than the accepted
ones (default: ground truth only) are not kept; a foreign, truncated or mismatched run (a
task or design size the prior cannot learn) raises :class:`RunRejected` naming the run and
the problem, and nothing of it is learned. Fine-tuning on them: :mod:`.finetune`; the
versions it writes: :mod:`.versions`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from diffdesign_ros.bags.dataset import Dataset, DatasetFilter, dataset_from_runs
from diffdesign_ros.bags.reader import IterationLog, RunLog, read_run
from diffdesign_ros.diffusion.prior import Prior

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
