"""Build the diffusion prior's training set from run bags (the paper's conditioning + filters).

Each evaluated design of every run becomes one example: the design, its energy, its task and
task parameter c (Contain's goal; NaN for tasks without one) and its **cost percentile**: the
fraction of the designs generated for the same task and c (all runs, all methods) whose
energy is lower, in [0, 1), 0 = the best (the paper conditions on it: "c contains the design
cost percentile and target goal destination"). Filters, as in the paper's dataset-quality
study: a cost cutoff (absolute energy and/or percentile within its c) and which tasks to keep
relative to a target task: ``matching``, ``non-matching`` or ``both``.

Every bag is read completely and checked (:func:`~diffdesign_ros.bags.reader.read_run`); a
truncated, foreign or inconsistent bag raises BagError naming it. Nothing is skipped silently:
``allow_incomplete`` must be set to use runs that were killed (no result recorded), and the
summary counts what each filter removed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from diffdesign_ros.bags.reader import RunLog, read_run
from diffdesign_ros.bags.recorder import BagError

TASK_FILTERS = ('both', 'matching', 'non-matching')


@dataclass(frozen=True)
class DatasetFilter:
    """Which examples to keep.

    Attributes:
        max_energy: keep energies <= this (None: no absolute cutoff).
        max_percentile: keep cost percentiles <= this, in [0, 1] (None: no cutoff).
        tasks: ``'both'``, ``'matching'`` (only ``target_task``) or ``'non-matching'``
            (every task but ``target_task``).
        target_task: the task the prior is for (needed unless ``tasks == 'both'``).
        allow_incomplete: use runs without a recorded result (killed runs).

    """

    max_energy: float | None = None
    max_percentile: float | None = None
    tasks: str = 'both'
    target_task: str | None = None
    allow_incomplete: bool = False

    def validate(self) -> None:
        """Raise ValueError for an unusable filter."""
        if self.tasks not in TASK_FILTERS:
            raise ValueError(f'tasks must be one of {TASK_FILTERS}, got {self.tasks!r}')
        if self.tasks != 'both' and not self.target_task:
            raise ValueError(f"tasks={self.tasks!r} needs a target task")
        if self.max_percentile is not None and not 0 <= self.max_percentile <= 1:
            raise ValueError(f'max_percentile must be in [0, 1], got {self.max_percentile}')


@dataclass
class Dataset:
    """Training examples, one row per evaluated design.

    Attributes:
        designs: float64 ``[M, D]``.
        energies: float64 ``[M]``.
        percentiles: float64 ``[M]``, cost percentile within (task, c), 0 = best.
        task_index: int64 ``[M]`` into ``task_names``.
        goals: float64 ``[M, 2]`` task parameter c (NaN where the task has none).
        run_index: int64 ``[M]`` into ``runs``.
        iteration: int64 ``[M]`` optimiser iteration of the design.
        task_names: the tasks, sorted.
        runs: per run: bag path, run id, method.
        summary: counts of what was read and what each filter removed.
        task_definitions: per task of ``task_names``, the definition its runs recorded
            (canonical JSON; ``''`` = the table entry of that name).

    """

    designs: np.ndarray
    energies: np.ndarray
    percentiles: np.ndarray
    task_index: np.ndarray
    goals: np.ndarray
    run_index: np.ndarray
    iteration: np.ndarray
    task_names: list[str]
    runs: list[dict]
    summary: dict = field(default_factory=dict)
    task_definitions: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        """Default every task's definition to the table's (``''``)."""
        if not self.task_definitions:
            self.task_definitions = [''] * len(self.task_names)
        if len(self.task_definitions) != len(self.task_names):
            raise ValueError(f'{len(self.task_definitions)} task definitions for '
                             f'{len(self.task_names)} tasks')

    def tasks(self) -> list:
        """Rebuild the dataset's tasks from their definitions or the table (``task_names``)."""
        from diffdesign_ros.physics.tasks import resolve_task  # noqa: PLC0415

        return [resolve_task(n, None, d)
                for n, d in zip(self.task_names, self.task_definitions, strict=True)]

    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` (no pickles: strings as unicode arrays)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path, designs=self.designs, energies=self.energies, percentiles=self.percentiles,
            task_index=self.task_index, goals=self.goals, run_index=self.run_index,
            iteration=self.iteration, task_names=np.asarray(self.task_names, dtype=str),
            task_definitions=np.asarray(self.task_definitions, dtype=str),
            run_bags=np.asarray([r['bag'] for r in self.runs], dtype=str),
            run_ids=np.asarray([r['run_id'] for r in self.runs], dtype=str),
            run_methods=np.asarray([r['method'] for r in self.runs], dtype=str))
        return path

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Read a dataset written by :meth:`save`; ValueError if it is not one."""
        try:
            with np.load(path, allow_pickle=False) as z:
                runs = [{'bag': b, 'run_id': i, 'method': m} for b, i, m in
                        zip(z['run_bags'].tolist(), z['run_ids'].tolist(),
                            z['run_methods'].tolist(), strict=True)]
                defs = z['task_definitions'].tolist() if 'task_definitions' in z else []
                return cls(z['designs'], z['energies'], z['percentiles'], z['task_index'],
                           z['goals'], z['run_index'], z['iteration'],
                           z['task_names'].tolist(), runs, task_definitions=defs)
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f'{path}: not a diffdesign dataset ({exc})') from None


def cost_percentiles(energies: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Fraction of the same group's energies strictly below each energy, ``[M]`` in [0, 1).

    Args:
        energies: float ``[M]``.
        groups: ``[M]`` hashable group keys (one group per task and c).

    """
    out = np.empty(len(energies), np.float64)
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        e = energies[idx]
        out[idx] = np.searchsorted(np.sort(e), e, side='left') / len(e)
    return out


def _group_key(task: str, goal: tuple[float, ...]) -> str:
    return task + '@' + ','.join(f'{g:.9g}' for g in goal)


def build_dataset(bags: list[str | Path], flt: DatasetFilter | None = None) -> Dataset:
    """Read ``bags`` (run bag directories) into a :class:`Dataset`, percentiles then filters.

    Percentiles are computed over every design read (before filtering), so the cutoff means
    what it says for the c each design was generated with. Raises BagError for an unreadable
    bag, ValueError for an empty result or mixed design sizes.
    """
    flt = flt or DatasetFilter()
    flt.validate()
    if not bags:
        raise ValueError('no bags given')
    logs: list[RunLog] = []
    incomplete = []
    for bag in bags:
        log = read_run(bag)
        if not log.complete:
            incomplete.append(str(bag))
            if not flt.allow_incomplete:
                raise BagError(f'{bag}: run has no recorded result (killed?); pass '
                               'allow_incomplete (--allow-incomplete) to use its '
                               f'{len(log.iterations)} completed iteration(s)')
        logs.append(log)
    ds = dataset_from_runs(logs, flt)
    ds.summary = {'bags': len(logs), 'incomplete_runs': len(incomplete), **ds.summary}
    return ds


def dataset_from_runs(logs: list[RunLog], flt: DatasetFilter | None = None) -> Dataset:
    """Make a :class:`Dataset` of runs read back (:func:`build_dataset`, the prior trainer).

    One row per evaluated design. Cost percentiles are within (task, c) over every design of
    ``logs``, before filtering. ValueError for no evaluated design, mixed design sizes or
    nothing left after the filters.
    """
    flt = flt or DatasetFilter()
    flt.validate()
    dims = {log.designs().shape[1] for log in logs if log.iterations}
    if len(dims) > 1:
        raise ValueError(f'runs mix design sizes {sorted(dims)}; build one dataset per design '
                         'space (filter the bags by task)')
    task_names = sorted({log.task for log in logs})
    definitions = {}
    for log in logs:
        if definitions.setdefault(log.task, log.definition) != log.definition:
            raise ValueError(f'runs of task {log.task!r} recorded different definitions '
                             f'(e.g. {log.path}); one name must mean one scene')
    rows = {k: [] for k in ('designs', 'energies', 'task', 'goal', 'run', 'iteration', 'key')}
    for r, log in enumerate(logs):
        goal = np.full(2, np.nan)
        goal[:len(log.goal)] = log.goal[:2]
        for it in log.iterations:
            n = len(it.energies)
            rows['designs'].append(it.designs)
            rows['energies'].append(it.energies)
            rows['task'].append(np.full(n, task_names.index(log.task)))
            rows['goal'].append(np.tile(goal, (n, 1)))
            rows['run'].append(np.full(n, r))
            rows['iteration'].append(np.full(n, it.iteration))
            rows['key'].append(np.full(n, _group_key(log.task, log.goal)))
    if not rows['energies']:
        raise ValueError('the runs hold no evaluated designs')
    cat = {k: np.concatenate(v) for k, v in rows.items()}
    pct = cost_percentiles(cat['energies'], cat['key'])
    keep = np.ones(len(pct), bool)
    summary = {'read': int(len(pct))}
    if flt.tasks != 'both':
        is_target = np.asarray([task_names[t] == flt.target_task for t in cat['task']])
        task_keep = is_target if flt.tasks == 'matching' else ~is_target
        summary['removed_by_task_filter'] = int((keep & ~task_keep).sum())
        keep &= task_keep
    if flt.max_energy is not None:
        e_keep = cat['energies'] <= flt.max_energy
        summary['removed_by_energy_cutoff'] = int((keep & ~e_keep).sum())
        keep &= e_keep
    if flt.max_percentile is not None:
        p_keep = pct <= flt.max_percentile
        summary['removed_by_percentile_cutoff'] = int((keep & ~p_keep).sum())
        keep &= p_keep
    summary['kept'] = int(keep.sum())
    if not keep.any():
        raise ValueError(f'every example was filtered out ({summary})')
    runs = [{'bag': str(log.path), 'run_id': log.run_id, 'method': log.method} for log in logs]
    return Dataset(cat['designs'][keep], cat['energies'][keep], pct[keep],
                   cat['task'][keep].astype(np.int64), cat['goal'][keep],
                   cat['run'][keep].astype(np.int64), cat['iteration'][keep].astype(np.int64),
                   task_names, runs, summary, [definitions[n] for n in task_names])
