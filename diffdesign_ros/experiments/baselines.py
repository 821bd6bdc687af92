"""Baseline curves: best energy vs simulator calls for Adam and CEM from random designs.

The paper's baselines (its Figure "simple task"): Adam through a simulator and CEM
(over the learned or the ground-truth backend, ``backends``), started from random designs, on
held-out Contain tasks with and without the tool shift. For every (task variant, method,
held-out goal c) one run of ``budget`` calls (or the method's own entry in ``budgets``) is made
with the same run loop as the design server (optionally recorded to bags); the best design so
far is tracked against the calls spent by the optimiser's own energy, and the best designs at
the checkpoints are re-simulated on the other backend, so each curve exists twice: learned and
ground truth. Held-out goals are drawn from the in-distribution range with a seed (``seed``)
different from the dataset campaign's.

Everything is measured: the curves, the table and the "Adam fails with shift" count (runs
whose ground-truth best never beats their initial design by ``fail_margin``) come from the runs.

Resumable (``runs_dir``): every finished run is written to ``<runs_dir>/<run id>.json`` with
the settings it was measured under; a later call with the same settings reuses it instead of
running it again, so a campaign that takes longer than one sitting (Adam's 1000 gradient calls
cost hours on a CPU) is built up run by run and a killed job loses only the run in progress.
A record measured under other settings is an error, never silently mixed in. With
``report_only`` nothing is run: the summary is built from the finished records alone and names
the runs still missing, so a campaign in progress can be looked at honestly (every cell of the
table says over how many runs it is).
"""

from __future__ import annotations

import json
from contextlib import nullcontext
from dataclasses import dataclass, field
from math import comb
from pathlib import Path

import numpy as np

from diffdesign_ros.experiments.claims import busy_label, claim, claim_path, holder
from diffdesign_ros.experiments.in_process import evaluators, require_gradients
from diffdesign_ros.experiments.records import load_record, save_record
from diffdesign_ros.experiments.reports import save_figure
from diffdesign_ros.optim.run import RunSpec, run_optimization
from diffdesign_ros.physics.tasks import load_task


@dataclass(frozen=True)
class BaselineConfig:
    """What to measure.

    Attributes:
        variants: task names (Contain without and with shift).
        methods: optimisers.
        n_tasks: held-out goals c per variant (the paper's curves average over tasks).
        budget: simulator calls per run.
        checkpoints: calls at which the curves are read (must be <= budget).
        options: method options by method (``init`` is forced to ``'random'``).
        backends: optimiser backend by method (``learned`` or ``ground_truth``; default
            learned; both give Adam its gradients, ``energy_and_grad``).
        budgets: calls per run by method, overriding ``budget`` (checkpoints past a method's
            budget stay empty for it).
        seed: seed of the held-out goals (runs use seeds 0..n_tasks-1).
        fail_margin: a run "fails" if its ground-truth best improves on its initial
            (first-batch) ground-truth best by less than this.

    """

    variants: tuple[str, ...] = ('contain', 'contain_shift')
    methods: tuple[str, ...] = ('adam', 'cem')
    n_tasks: int = 8
    budget: int = 1000
    checkpoints: tuple[int, ...] = (16, 50, 100, 150, 200, 250, 300, 400, 500, 600, 700, 800,
                                    900, 1000)
    options: dict = field(default_factory=lambda: {'adam': {'batch': 8, 'lr': 0.03},
                                                   'cem': {'population': 16}})
    backends: dict = field(default_factory=dict)
    budgets: dict = field(default_factory=dict)
    seed: int = 4242
    fail_margin: float = 0.01

    def backend_of(self, method: str) -> str:
        """Return the backend ``method`` optimises on."""
        return self.backends.get(method, 'learned')

    def budget_of(self, method: str) -> int:
        """Return the simulator calls of one run of ``method``."""
        return int(self.budgets.get(method, self.budget))

    def validate(self) -> None:
        """Raise ValueError for an unusable configuration."""
        if self.n_tasks < 1 or self.budget < 1:
            raise ValueError('n_tasks and budget must be >= 1')
        for what, table_ in (('backends', self.backends), ('budgets', self.budgets),
                             ('options', self.options)):
            if not isinstance(table_, dict):
                raise ValueError(f'{what} must map method names to values')
        for what, table_ in (('backends', self.backends), ('budgets', self.budgets)):
            unknown = set(table_) - set(self.methods)  # options may cover methods not run
            if unknown:
                raise ValueError(f'{what} name methods not run: {sorted(unknown)}')
        for m, opts in self.options.items():
            if not isinstance(opts, dict):
                raise ValueError(f'options of {m} must be a dict of option values, got {opts!r}')
        for m in self.methods:
            if self.backend_of(m) not in ('learned', 'ground_truth'):
                raise ValueError(f'backend of {m} must be learned or ground_truth, '
                                 f'got {self.backend_of(m)!r}')
            if not 1 <= self.budget_of(m) <= self.budget:
                raise ValueError(f'budget of {m} must be in [1, {self.budget}]')
        if not self.checkpoints or max(self.checkpoints) > self.budget:
            raise ValueError('checkpoints must be non-empty and <= budget')
        for m in self.methods:
            if self.budget_of(m) not in self.checkpoints:
                raise ValueError(f'the budget of {m} ({self.budget_of(m)}) must be one of the '
                                 'checkpoints, so its final best is on the curve')


def heldout_goals(task_name: str, n: int, seed: int) -> list[tuple[float, float]]:
    """``n`` goals c drawn uniformly from the task's in-distribution range under ``seed``."""
    return load_task(task_name).draw_goals(n, np.random.default_rng(seed))


class _Tracker:
    """Run observer: best-so-far design and energy after every batch, against calls."""

    def __init__(self) -> None:
        self.calls, self.best_e, self.best_x = [], [], []
        self._pending = None
        self._best = (np.inf, None)

    def on_candidates(self, b) -> None:
        self._pending = b.designs

    def on_energies(self, b) -> None:
        i = int(np.argmin(b.energies))
        if b.energies[i] < self._best[0]:
            self._best = (float(b.energies[i]), self._pending[i].copy())
        total = (self.calls[-1] if self.calls else 0) + b.simulator_calls
        self.calls.append(total)
        self.best_e.append(self._best[0])
        self.best_x.append(self._best[1])

    def on_iteration(self, p) -> None:
        pass

    def on_result(self, r) -> None:
        pass

    def at(self, checkpoint: int) -> int:
        """Index of the last batch finished within ``checkpoint`` calls (-1: none)."""
        return int(np.searchsorted(np.asarray(self.calls), checkpoint, side='right')) - 1


class _RunBar:
    """Run observer: a progress bar over one run's simulator calls (a run can take half an hour).

    The bar is created at the first iteration and closed at the result.
    """

    def __init__(self, label: str, budget: int) -> None:
        self.label, self.budget, self._bar = label, budget, None

    def on_candidates(self, b) -> None:
        pass

    def on_energies(self, b) -> None:
        pass

    def on_iteration(self, p) -> None:
        if self._bar is None:
            from tqdm import tqdm  # noqa: PLC0415

            self._bar = tqdm(total=self.budget, desc=self.label, unit='call', leave=False,
                             position=1)
        self._bar.update(p.calls_used - self._bar.n)
        self._bar.set_postfix(best=f'{p.best_energy:.3f}')

    def on_result(self, r) -> None:
        if self._bar is not None:
            self._bar.close()


def run_id_of(variant: str, method: str, gi: int) -> str:
    """Deterministic id of one baseline run (its bag and record names)."""
    return f'baseline-{variant}-{method}-c{gi:02d}'


def _options(cfg: BaselineConfig, method: str) -> dict:
    """Options of a baseline run of ``method``: the configured ones, from random designs."""
    return {**cfg.options.get(method, {}), 'init': 'random'}


def run_settings(cfg: BaselineConfig, variant: str, method: str, goal, model_tag: str) -> dict:
    """Everything a run's figures depend on, as stored with its record (JSON types only)."""
    return json.loads(json.dumps({
        'variant': variant, 'method': method, 'goal': list(goal),
        'budget': cfg.budget_of(method), 'backend': cfg.backend_of(method),
        'options': _options(cfg, method),
        'checkpoints': list(cfg.checkpoints), 'model': model_tag}))


def run_baselines(cfg: BaselineConfig, simulator, ground_truth=None, *, bag_dir=None,
                  runs_dir=None, model_tag: str = '', progress: bool = True,
                  report_only: bool = False, goals=None) -> dict:
    """Run every (variant, method, goal) and return curves, per-run records and the table.

    ``simulator`` is the learned backend (``energy`` and ``energy_and_grad``); ``ground_truth``
    (``energy``) is the MLS-MPM (default: a new one). Each run optimises on its method's backend
    (``cfg.backend_of``) and its best designs are re-scored on the other one. With ``runs_dir``
    finished runs are stored there and reused by a later call with the same settings
    (``model_tag`` names the learned model, e.g. a hash of its weights file); the bag of a run
    that was interrupted is moved aside to ``<bag_dir>/.partial/`` and the run repeated.
    ``report_only`` (needs ``runs_dir``) runs nothing: the summary covers the stored runs and
    lists the others under ``missing_runs``. ``goals`` (indices into the ``n_tasks`` held-out
    goals of each variant; default all) restricts the call to those runs, so a campaign can be
    split over processes or machines that share ``runs_dir``; the summary then covers them only.
    Each run is claimed in ``runs_dir`` (:mod:`diffdesign_ros.experiments.claims`) while it runs; a
    run another live process has claimed is skipped and named in ``busy_runs`` (with
    ``report_only``: the missing runs that are in progress).
    """
    cfg.validate()
    goals = _goal_selection(goals, cfg.n_tasks)
    if report_only and runs_dir is None:
        raise ValueError('report_only needs runs_dir, the directory of the finished runs')
    if ground_truth is None and not report_only:
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        ground_truth = GroundTruthSimulator()
    models = {'learned': simulator, 'ground_truth': ground_truth}
    for m in cfg.methods if not report_only else ():
        require_gradients((m,), models[cfg.backend_of(m)], cfg.backend_of(m))
    jobs = [(v, m, gi, g) for v in cfg.variants
            for gi, g in enumerate(heldout_goals(v, cfg.n_tasks, cfg.seed)) if gi in goals
            for m in cfg.methods]
    it = jobs
    if progress:
        from tqdm import tqdm  # noqa: PLC0415

        it = tqdm(jobs, desc='baselines', unit='run')
    runs, reused, missing, busy = [], 0, [], []
    for variant, method, gi, goal in it:
        run_id = run_id_of(variant, method, gi)
        settings = run_settings(cfg, variant, method, goal, model_tag)
        record = Path(runs_dir) / f'{run_id}.json' if runs_dir is not None else None
        run = load_record(record, settings) if record is not None else None
        if run is not None:
            reused += 1
        elif report_only:
            missing.append(run_id)
            owner = holder(claim_path(runs_dir, run_id))
            if owner is not None:
                busy.append(busy_label(run_id, owner))
            continue
        else:
            held = claim(claim_path(runs_dir, run_id)) if runs_dir is not None else nullcontext()
            with held as owner:
                if owner is not None:  # another process of a split campaign is running it
                    busy.append(busy_label(run_id, owner))
                    continue
                run = load_record(record, settings) if record is not None else None
                if run is not None:  # it finished in another process since the first look
                    reused += 1
                else:
                    bag = Path(bag_dir) / run_id if bag_dir is not None else None
                    run = _run_one(cfg, models, variant, method, gi, goal, bag, progress)
                    if record is not None:
                        save_record(record, settings, run)
        runs.append(run)
        if progress:
            last = [x for x in run['ground_truth'] if x is not None]
            it.set_postfix(run=f'{variant}/{method}/c{gi}', gt=f'{last[-1]:.3f}', reused=reused)
    summary = summarise(cfg, runs)
    summary['reused_runs'] = reused
    summary['missing_runs'] = missing
    summary['busy_runs'] = busy
    return summary


def _goal_selection(goals, n_tasks: int) -> set[int]:
    """Return the goal indices to run: all of ``range(n_tasks)`` or the given ones, checked."""
    if goals is None:
        return set(range(n_tasks))
    chosen = {int(g) for g in goals}
    bad = sorted(g for g in chosen if not 0 <= g < n_tasks)
    if not chosen or bad:
        raise ValueError(f'goals must be a non-empty selection of 0..{n_tasks - 1} '
                         f'(n_tasks={n_tasks}), got {sorted(chosen) or "none"}')
    return chosen


def _run_one(cfg: BaselineConfig, models: dict, variant: str, method: str, gi: int,
             goal: tuple[float, float], bag: Path | None, progress: bool = False) -> dict:
    """One run on its backend; its best designs at the checkpoints scored on both backends.

    A bag an earlier, killed job left at ``bag`` is moved aside first.
    """
    task = load_task(variant, goal=goal)
    backend = cfg.backend_of(method)
    model = models[backend]
    opts = _options(cfg, method)
    spec = RunSpec(task=variant, goal=goal, backend=backend, method=method,
                   budget=cfg.budget_of(method), seed=gi, options=opts)
    tracker = _Tracker()
    observers = [tracker]
    if progress:
        observers.append(_RunBar(f'{variant}/{method}/c{gi}', spec.budget))
    if bag is not None:
        from diffdesign_ros.bags import RunRecorder, move_aside  # noqa: PLC0415

        if bag.exists():
            move_aside(bag)
        observers.append(RunRecorder(bag, spec, run_id_of(variant, method, gi)))

    evaluate, evaluate_grad = evaluators(model, task)
    result = run_optimization(spec, task, evaluate, evaluate_grad=evaluate_grad,
                              observers=tuple(observers))
    if result.status != 'succeeded':  # a curve of a run cut short is not its method's curve
        raise RuntimeError(f'{variant}/{method}/c{gi}: run failed: {result.status}: '
                           f'{result.message}')
    idx = [tracker.at(c) if c <= spec.budget else -1 for c in cfg.checkpoints]
    first = tracker.best_x[0]
    designs = [tracker.best_x[i] for i in idx if i >= 0]
    uniq = {x.tobytes(): x for x in [first, *designs]}
    other = 'ground_truth' if backend == 'learned' else 'learned'
    scored = dict(zip(uniq, models[other].energy(task, np.stack(list(uniq.values()))),
                      strict=True))
    own = [tracker.best_e[i] if i >= 0 else None for i in idx]
    rescored = [float(scored[tracker.best_x[i].tobytes()]) if i >= 0 else None for i in idx]
    if backend == 'learned':
        initial_gt = float(scored[first.tobytes()])
    else:
        initial_gt = float(tracker.best_e[0])
    return {'variant': variant, 'method': method, 'backend': backend, 'goal': list(goal),
            'budget': spec.budget, backend: own, other: rescored,
            'initial_ground_truth': initial_gt}


def _mean_std(rows: list[list]) -> dict:
    """Mean and std over runs per checkpoint; None where no run reached the checkpoint."""
    if not rows:
        return {'mean': [], 'std': []}
    vals = np.array([[np.nan if x is None else x for x in r] for r in rows], dtype=float)
    seen = ~np.isnan(vals).all(0)
    mean, std = np.full(vals.shape[1], np.nan), np.full(vals.shape[1], np.nan)
    mean[seen], std[seen] = np.nanmean(vals[:, seen], 0), np.nanstd(vals[:, seen], 0)
    return {'mean': [float(x) if ok else None for x, ok in zip(mean, seen, strict=True)],
            'std': [float(x) if ok else None for x, ok in zip(std, seen, strict=True)]}


def _last(values: list) -> float:
    return [x for x in values if x is not None][-1]


def summarise(cfg: BaselineConfig, runs: list[dict]) -> dict:
    """Mean and standard deviation over tasks per (variant, method, energy kind, checkpoint).

    A run fails if its final ground-truth best improves on its initial (first batch) ground
    truth best by less than ``cfg.fail_margin``.
    """
    curves, failures, gains = {}, {}, {}
    for v in cfg.variants:
        for m in cfg.methods:
            sel = [r for r in runs if r['variant'] == v and r['method'] == m]
            curves[f'{v}/{m}'] = {kind: _mean_std([r[kind] for r in sel])
                                  for kind in ('learned', 'ground_truth')}
            gain = [r['initial_ground_truth'] - _last(r['ground_truth']) for r in sel]
            failures[f'{v}/{m}'] = {'failed': int(sum(g < cfg.fail_margin for g in gain)),
                                    'runs': len(sel)}
            gains[f'{v}/{m}'] = ({'mean': float(np.mean(gain)), 'std': float(np.std(gain))}
                                 if gain else {'mean': None, 'std': None})
    shift = {}
    if {'contain', 'contain_shift'} <= set(cfg.variants):
        for m in cfg.methods:
            a, b = failures[f'contain_shift/{m}'], failures[f'contain/{m}']
            shift[m] = {'with_shift': a, 'without_shift': b,
                        'p_one_sided': fisher_greater(a['failed'], a['runs'], b['failed'],
                                                      b['runs'])}
    return {'config': {'variants': list(cfg.variants), 'methods': list(cfg.methods),
                       'n_tasks': cfg.n_tasks, 'budget': cfg.budget,
                       'budgets': {m: cfg.budget_of(m) for m in cfg.methods},
                       'backends': {m: cfg.backend_of(m) for m in cfg.methods},
                       'checkpoints': list(cfg.checkpoints), 'seed': cfg.seed,
                       'options': cfg.options, 'fail_margin': cfg.fail_margin},
            'curves': curves, 'failures': failures, 'gains': gains, 'shift_failures': shift,
            'runs': runs}


def fisher_greater(fail_a: int, n_a: int, fail_b: int, n_b: int) -> float | None:
    """One-sided Fisher exact p-value that group a fails more often than group b.

    P(X >= fail_a) for X hypergeometric: ``n_a`` runs drawn from ``n_a + n_b`` of which
    ``fail_a + fail_b`` failed. None if a group has no runs.
    """
    if n_a < 1 or n_b < 1:
        return None
    k, n = fail_a + fail_b, n_a + n_b
    total = comb(n, n_a)
    return float(sum(comb(k, x) * comb(n - k, n_a - x)
                     for x in range(fail_a, min(k, n_a) + 1)) / total)


def plot(summary: dict, path: str | Path) -> Path:
    """PNG: one panel per variant, mean +- std over tasks, learned (dashed) and ground truth."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    cfg = summary['config']
    x = np.asarray(cfg['checkpoints'])
    fig, axes = plt.subplots(1, len(cfg['variants']), figsize=(6 * len(cfg['variants']), 4.2),
                             squeeze=False)
    colours = {'adam': '#d62728', 'cem': '#1f77b4', 'random': '#7f7f7f'}
    for ax, v in zip(axes[0], cfg['variants'], strict=True):
        counts = []
        for m in cfg['methods']:
            n_runs = summary['failures'][f'{v}/{m}']['runs']
            counts.append(f'{m} {n_runs}')
            for kind, style in (('ground_truth', '-'), ('learned', '--')):
                c = summary['curves'][f'{v}/{m}'][kind]
                if not c['mean']:  # no finished run of this method yet (report_only)
                    continue
                mean = np.array([np.nan if y is None else y for y in c['mean']])
                std = np.array([np.nan if y is None else y for y in c['std']])
                on = cfg.get('backends', {}).get(m, 'learned')
                ax.plot(x, mean, style, marker='.', color=colours.get(m),
                        label=f'{m} on {on}: {kind} energy')
                if kind == 'ground_truth':
                    ax.fill_between(x, mean - std, mean + std, color=colours.get(m), alpha=0.15)
        ax.set_title(f'{v}: held-out goals (runs: {", ".join(counts)}), from random designs',
                     fontsize=10)
        ax.set_xlabel('simulator calls')
        ax.set_ylabel('best energy so far (lower is better)')
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, 'no finished run yet', ha='center', transform=ax.transAxes)
    return save_figure(fig, path)


def table(summary: dict, at: tuple[int, ...] = (100, 250, 500, 1000)) -> str:
    """Markdown table: ground-truth (learned) best energy, mean +- std over tasks."""
    cfg = summary['config']
    cps = list(cfg['checkpoints'])
    ends = {b for b in cfg.get('budgets', {}).values() if b in cps}
    cols = sorted({c for c in at if c in cps} | ends) or cps[-1:]
    lines = ['| task | method (backend) | ' + ' | '.join(f'{c} calls' for c in cols)
             + ' | GT gain on initial | failed / runs |',
             '| --- | --- |' + ' ---: |' * (len(cols) + 2)]
    for key, entry in summary['curves'].items():
        v, m = key.split('/')
        cells = []
        for c in cols:
            k = cps.index(c)
            g, lrn = entry['ground_truth'], entry['learned']
            cells.append('-' if not g['mean'] or g['mean'][k] is None else
                         f'{g["mean"][k]:.3f} +- {g["std"][k]:.3f} ({lrn["mean"][k]:.3f})')
        f = summary['failures'][key]
        g = summary['gains'][key]
        gain = '-' if g['mean'] is None else f'{g["mean"]:.3f} +- {g["std"]:.3f}'
        on = cfg.get('backends', {}).get(m, 'learned')
        lines.append(f'| {v} | {m} ({on}) | ' + ' | '.join(cells)
                     + f' | {gain} | {f["failed"]}/{f["runs"]} |')
    for m, t in summary['shift_failures'].items():
        a, b, p = t['with_shift'], t['without_shift'], t['p_one_sided']
        lines.append(f'\n{m} failed in {a["failed"]}/{a["runs"]} runs with shift and '
                     f'{b["failed"]}/{b["runs"]} without'
                     + ('' if p is None else f' (one-sided Fisher exact p = {p:.2f} for '
                        '"fails more often with shift")') + '.')
    return '\n'.join(lines)


def save(summary: dict, out_dir: str | Path) -> dict[str, Path]:
    """Write ``baselines.json``, ``baselines.png`` and ``baselines.md`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'baselines.json').write_text(json.dumps(summary, indent=1))
    (out / 'baselines.md').write_text(table(summary) + '\n')
    return {'json': out / 'baselines.json', 'png': plot(summary, out / 'baselines.png'),
            'md': out / 'baselines.md'}
