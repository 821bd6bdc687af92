"""Design efficiency: best ground-truth energy against simulator calls, per method.

The paper's headline figure: on held-out goals c of Contain (with and without the tool shift),
each method runs once per goal from its own start (baselines from random designs, diffusion
from its prior) on the ground truth, in process, through the same run loop as the design
server. Every batch is tracked, so the curve is the best energy so far after every batch.

Held-out goals are drawn with seed 4242 from the in-distribution range (the training
campaign draws its c with seed 0, so they never coincide). Resumable: each finished run is a
record ``<out>/runs/<run id>.json`` holding the settings it was measured under; the same
command reuses it, a record made under other settings is an error, and a killed study loses
only the run in progress. Runs are claimed while they run (:mod:`.claims`), so two
processes on one ``out`` split the work.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from diffdesign_ros.experiments.baselines import BaselineConfig
from diffdesign_ros.experiments.baselines import heldout_goals as baseline_goals
from diffdesign_ros.experiments.claims import claim, claim_path
from diffdesign_ros.experiments.in_process import evaluators
from diffdesign_ros.experiments.records import (
    check_one_goal_per_index,
    file_hash,
    load_record,
    recorded_goals,
    save_record,
    write_atomic,
)
from diffdesign_ros.experiments.reports import save_figure
from diffdesign_ros.optim.run import RunSpec, run_optimization
from diffdesign_ros.physics.tasks import load_task

#: Seed of the held-out goals (the training campaign uses seed 0).
HELDOUT_SEED = 4242


def heldout_goals(task_name: str, n: int,
                  seed: int = HELDOUT_SEED) -> list[tuple[float, float] | None]:
    """Return the baselines' held-out goals (:func:`.baselines.heldout_goals`).

    A task without a goal c (ramp, obstacle, bimodal, multitool) has ``n`` runs of its one
    task instead: ``n`` times None, told apart by their run seeds 0..n-1.
    """
    if load_task(task_name).goal_range is None:
        return [None] * n
    return baseline_goals(task_name, n, seed)


@dataclass(frozen=True)
class StudyConfig:
    """What to run.

    Attributes:
        variants: task names.
        methods: method labels; a label is a method name, or ``label=method`` in ``specs``.
        budgets: simulator calls per run, by label; a key ``variant/label`` overrides the
            label's budget on that variant, and 0 there leaves the label out on it.
        options: method options by label.
        specs: method name by label, for labels that are not method names (e.g. a second
            setting of one method).
        n_goals: held-out goals per variant.
        seed: seed of the held-out goals.
        keep_designs: store every evaluated design in the run records (for studies that
            classify them afterwards).

    """

    variants: tuple[str, ...] = ('contain', 'contain_shift')
    methods: tuple[str, ...] = ('cem', 'random')
    budgets: dict = field(default_factory=lambda: {'cem': 1000, 'random': 1000})
    options: dict = field(default_factory=lambda: {'cem': {'population': 16, 'init': 'random'},
                                                   'random': {'batch': 16}})
    specs: dict = field(default_factory=dict)
    n_goals: int = 8
    seed: int = HELDOUT_SEED
    keep_designs: bool = False

    def method_of(self, label: str) -> str:
        """Return the optimiser behind a label."""
        return self.specs.get(label, label)

    def budget_of(self, variant: str, label: str) -> int:
        """Return the calls of ``label``'s runs on ``variant``."""
        return int(self.budgets.get(f'{variant}/{label}', self.budgets.get(label, 0)))

    def validate(self) -> None:
        """Raise ValueError for an unusable configuration."""
        if self.n_goals < 1 or not self.variants or not self.methods:
            raise ValueError('a study needs variants, methods and n_goals >= 1')
        for m in self.methods:
            calls = [self.budget_of(v, m) for v in self.variants]
            if min(calls) < 0 or max(calls) < 1:
                raise ValueError(f'method {m!r} has no budget on {", ".join(self.variants)} '
                                 f'(budgets: {self.budgets})')

    def runs_on(self, variant: str, label: str) -> bool:
        """Whether ``label`` runs on ``variant`` (a budget of 0 there leaves it out)."""
        return self.budget_of(variant, label) > 0


def run_id_of(variant: str, label: str, gi: int) -> str:
    """Deterministic id of one run (its record's name)."""
    return f'{variant}-{label}-c{gi:02d}'


def run_settings(cfg: StudyConfig, variant: str, label: str, goal) -> dict:
    """Everything a run's figures depend on (JSON types only), stored with its record.

    A diffusion run's prior is named by the hash of its weights file (ValueError if absent).
    """
    settings = _settings_but_prior(cfg, variant, label, goal)
    if settings['method'].startswith('diffusion'):
        from diffdesign_ros.diffusion.prior import resolve_weights  # noqa: PLC0415

        weights = settings['options'].get('weights', '')
        settings['prior'] = file_hash(resolve_weights(weights, variant))
    return settings


def _settings_but_prior(cfg: StudyConfig, variant: str, label: str, goal) -> dict:
    """Return a run's settings without its prior's hash (JSON types only)."""
    settings = {'variant': variant, 'label': label, 'method': cfg.method_of(label),
                'goal': None if goal is None else list(goal),
                'budget': cfg.budget_of(variant, label),
                'options': dict(cfg.options.get(label, {}))}
    if cfg.keep_designs:
        settings['keep_designs'] = True
    return json.loads(json.dumps(settings))


class Curve:
    """Run observer: best energy so far after every batch, against calls."""

    def __init__(self, keep_designs: bool = False) -> None:
        """Start with no batch; with ``keep_designs`` every evaluated design is kept too."""
        self.keep_designs, self.designs = keep_designs, []
        self.calls, self.best, self.energies = [], [], []
        self.best_design = None
        self._pending, self._best = None, np.inf

    def on_candidates(self, b) -> None:
        """Keep the batch's designs (for the best design)."""
        self._pending = b.designs

    def on_energies(self, b) -> None:
        """Add the batch's calls and the best energy so far."""
        i = int(np.argmin(b.energies))
        if b.energies[i] < self._best:
            self._best, self.best_design = float(b.energies[i]), self._pending[i].tolist()
        self.calls.append((self.calls[-1] if self.calls else 0) + int(b.simulator_calls))
        self.best.append(self._best)
        self.energies.extend(float(e) for e in b.energies)
        if self.keep_designs:
            self.designs.extend(np.round(self._pending[:len(b.energies)], 6).tolist())

    def on_iteration(self, p) -> None:
        """Nothing to track."""

    def on_result(self, r) -> None:
        """Nothing to track."""


def _run_one(cfg: StudyConfig, settings: dict, gi: int, simulator) -> dict:
    goal = settings['goal']
    task = load_task(settings['variant'], goal=None if goal is None else tuple(goal))
    spec = RunSpec(task=task.name, goal=task.goal, backend='ground_truth',
                   method=settings['method'], budget=settings['budget'], seed=gi,
                   options=settings['options'])
    curve = Curve(keep_designs=bool(settings.get('keep_designs')))
    evaluate, evaluate_grad = evaluators(simulator, task)  # Adam and guidance take gradients
    start = time.perf_counter()
    result = run_optimization(spec, task, evaluate, evaluate_grad=evaluate_grad,
                              observers=(curve,))
    if result.status != 'succeeded':
        raise RuntimeError(f'run failed: {result.status}: {result.message}')
    run = {'calls': curve.calls, 'best': curve.best, 'best_design': curve.best_design,
           'energies': curve.energies, 'seconds': time.perf_counter() - start}
    if curve.keep_designs:
        run['designs'] = curve.designs
    return run


def run_study(cfg: StudyConfig, out: str | Path, *, simulator=None, progress: bool = True,
              report_only: bool = False) -> dict:
    """Run (or, with ``report_only``, only collect) every (variant, method, goal) run.

    Returns ``{'runs': [...], 'missing': [...], 'busy': [...]}``; each run holds its settings,
    the calls after every batch and the best energy so far there. ValueError before any run
    if a planned run's goal is not the goal the folder's records ran under its goal index
    (another ``seed``; :func:`.records.check_one_goal_per_index`).
    """
    cfg.validate()
    runs_dir = Path(out) / 'runs'
    jobs = [(v, m, gi, g) for v in cfg.variants
            for gi, g in enumerate(heldout_goals(v, cfg.n_goals, cfg.seed)) for m in cfg.methods
            if cfg.runs_on(v, m)]
    check_one_goal_per_index(
        [{'variant': v, 'label': m, 'goal_index': gi, 'goal': None if g is None else list(g)}
         for v, m, gi, g in jobs] + recorded_goals(runs_dir))
    if simulator is None and not report_only:
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        simulator = GroundTruthSimulator()
    it = jobs
    if progress:
        from tqdm import tqdm  # noqa: PLC0415

        it = tqdm(jobs, desc='study', unit='run')
    runs, missing, busy, unverified = [], [], [], []
    for variant, label, gi, goal in it:
        run_id = run_id_of(variant, label, gi)
        path = runs_dir / f'{run_id}.json'
        try:
            settings = run_settings(cfg, variant, label, goal)
        except ValueError:  # a diffusion run whose prior is not there (yet)
            if not report_only:
                raise
            settings = _record_of_absent_prior(path, cfg, variant, label, goal)
            if settings is None:
                missing.append(run_id)
                continue
            unverified.append(run_id)
        run = load_record(path, settings)
        if run is None and report_only:
            missing.append(run_id)
            continue
        if run is None:
            with claim(claim_path(runs_dir, run_id)) as owner:
                if owner is not None:
                    busy.append(run_id)
                    continue
                run = load_record(path, settings) or _run_one(cfg, settings, gi, simulator)
                save_record(path, settings, run)
        runs.append({**settings, 'goal_index': gi, **run})
        if progress:
            it.set_postfix(run=run_id, best=f'{run["best"][-1]:.3f}')
    return {'runs': runs, 'missing': missing, 'busy': busy, 'unverified': unverified}


def _record_of_absent_prior(path: Path, cfg: StudyConfig, variant: str, label: str,
                            goal) -> dict | None:
    """Return the settings of a finished run whose prior file is not here (report only).

    The record is taken if every setting but the prior's hash matches, and that hash is the
    record's own: a report from records alone (the weights of a study's variants need not be
    kept) names these runs as unverified. None: no such record.
    """
    if not path.is_file():
        return None
    try:
        stored = json.loads(path.read_text())['settings']
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f'{path}: not a baseline run record ({exc}); remove it') from None
    if not isinstance(stored, dict) or 'prior' not in stored:
        return None
    return {**_settings_but_prior(cfg, variant, label, goal), 'prior': stored['prior']}


def reported_runs(out: str | Path) -> list[tuple[str, str, int]]:
    """Return the (variant, label, goal index) of every run in ``<out>/efficiency.json``.

    An empty list without a report; ValueError for a file that is not a study report (a
    study that runs reads it before its first run, so a bad file stops it at once).
    """
    path = Path(out) / 'efficiency.json'
    if not path.is_file():
        return []
    try:
        keys = [(r['variant'], r['label'], r['goal_index'])
                for r in json.loads(path.read_text())['runs']]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f'{path}: not a study report ({exc}); remove it') from None
    if not all(isinstance(v, str) and isinstance(m, str) and type(g) is int and g >= 0
               for v, m, g in keys):
        raise ValueError(f'{path}: not a study report (a run without a task, label or goal '
                         'index); remove it')
    return list(dict.fromkeys(keys))  # each run once, in the report's order


def with_reported(cfg: StudyConfig, runs: list[dict], out: str | Path,
                  reported: list[tuple[str, str, int]]) -> list[dict]:
    """Return ``runs`` and the runs of the folder's report of other (task, label)s.

    A study call that runs some labels adds them to the folder's report instead of replacing
    it. ``reported`` is :func:`reported_runs` of ``out`` read before the call; a reported run
    is kept if ``cfg`` does not plan its (variant, label) (the call's own labels are its runs,
    whatever the report held of them), read again from its record in ``<out>/runs/`` (dropped
    if the record was removed). Sorted by (variant, label, goal index). ValueError if a record
    cannot be read.
    """
    planned = {(v, m) for v in cfg.variants for m in cfg.methods if cfg.runs_on(v, m)}
    kept = []
    for variant, label, gi in reported:
        record = Path(out) / 'runs' / f'{run_id_of(variant, label, gi)}.json'
        if (variant, label) in planned or not record.is_file():
            continue
        try:
            blob = json.loads(record.read_text())
            kept.append({**blob['settings'], 'goal_index': gi, **blob['run']})
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f'{record}: not a run record ({exc}); remove it') from None
    return sorted(kept + list(runs), key=lambda r: (r['variant'], r['label'], r['goal_index']))


def best_at(run: dict, calls: int) -> float:
    """Best energy of a run after at most ``calls`` calls (NaN before its first batch)."""
    k = int(np.searchsorted(np.asarray(run['calls']), calls, side='right')) - 1
    return float(run['best'][k]) if k >= 0 else float('nan')


def summarise(runs: list[dict], checkpoints: tuple[int, ...]) -> dict:
    """Mean and std over goals of the best energy at each checkpoint, per (variant, label)."""
    out = {}
    for key in sorted({(r['variant'], r['label']) for r in runs}):
        sel = [r for r in runs if (r['variant'], r['label']) == key]
        budget = max(r['budget'] for r in sel)
        cps = [c for c in checkpoints if c <= budget]
        vals = np.array([[best_at(r, c) for c in cps] for r in sel])
        out['/'.join(key)] = {'n': len(sel), 'checkpoints': cps,
                              'mean': np.nanmean(vals, 0).tolist(),
                              'std': np.nanstd(vals, 0).tolist(), 'budget': budget}
    return out


def plot(runs: list[dict], path: str | Path, checkpoints: tuple[int, ...]) -> Path:
    """PNG: one panel per variant, best energy vs calls (log x), mean +- std over goals."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    summary = summarise(runs, checkpoints)
    variants = sorted({r['variant'] for r in runs})
    labels = sorted({r['label'] for r in runs})
    cmap, n = (plt.get_cmap('tab10'), 10) if len(labels) <= 10 else (plt.get_cmap('tab20'), 20)
    colours = {m: cmap(i % n) for i, m in enumerate(labels)}  # one per method, none repeated
    cols = min(3, max(1, len(variants)))
    rows = -(-max(1, len(variants)) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.2 * cols, 4.3 * rows), squeeze=False)
    axes = axes.ravel()
    for ax in axes[len(variants):]:
        ax.axis('off')
    if not variants:
        axes[0].text(0.5, 0.5, 'no finished run yet', ha='center')
    for ax, v in zip(axes[:len(variants)], variants, strict=True):
        for key, s in summary.items():
            if not key.startswith(v + '/'):
                continue
            x, m, sd = np.asarray(s['checkpoints']), np.asarray(s['mean']), np.asarray(s['std'])
            label = key.split('/', 1)[1]
            ax.plot(x, m, marker='.', color=colours[label], label=f'{label} (n={s["n"]})')
            ax.fill_between(x, m - sd, m + sd, color=colours[label], alpha=0.12)
        ax.set_xscale('log')
        ticks = [c for c in (16, 32, 64, 128, 256, 500, 1000)
                 if c <= max(r['budget'] for r in runs if r['variant'] == v)]
        ax.set_xticks(ticks, [str(c) for c in ticks])
        ax.minorticks_off()
        what = 'held-out goals' if load_task(v).goal_range is not None else 'runs (seeds)'
        ax.set_title(f'{v}: {what}, ground-truth energy', fontsize=10)
        ax.set_xlabel('simulator calls')
        ax.set_ylabel('best energy so far (lower is better)')
        ax.grid(alpha=0.3, which='both')
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def table(runs: list[dict], at: tuple[int, ...]) -> str:
    """Markdown: best ground-truth energy at ``at`` calls, mean +- std over goals."""
    summary = summarise(runs, at)
    lines = ['| task | method | n | ' + ' | '.join(f'{c} calls' for c in at) + ' |',
             '| --- | --- | ---: |' + ' ---: |' * len(at)]
    for key, s in summary.items():
        v, m = key.split('/', 1)
        cells = []
        for c in at:
            if c in s['checkpoints']:
                k = s['checkpoints'].index(c)
                cells.append(f'{s["mean"][k]:.3f} +- {s["std"][k]:.3f}')
            else:
                cells.append('-')
        lines.append(f'| {v} | {m} | {s["n"]} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


#: Options of the methods unless given: baselines from random designs, diffusion defaults.
DEFAULT_OPTIONS = {'cem': {'population': 16, 'init': 'random'}, 'random': {'batch': 16},
                   'adam': {'batch': 8, 'lr': 0.03, 'init': 'random'},
                   'cmaes': {'population': 16, 'sigma0': 0.3, 'init': 'flat'},
                   'bo': {'batch': 16, 'init_points': 32, 'init': 'flat'}}
DEFAULT_BUDGET = 64
#: Baselines and peers run to 1000 calls unless told otherwise (the paper's comparison); BO to
#: 500 (its GP is refit to every design at every batch).
BASELINE_BUDGETS = {'cem': 1000, 'random': 1000, 'adam': 1000, 'cmaes': 1000, 'bo': 500}
CHECKPOINTS = (16, 32, 48, 64, 100, 128, 256, 500, 1000)
#: The tasks of the cost-vs-calls study (the paper's five, Contain with and without shift).
EVERY_TASK = ('contain', 'contain_shift', 'ramp', 'obstacle', 'bimodal', 'multitool')
#: Adam's calls in the cost-vs-calls study: a ground-truth gradient costs about 10x a forward
#: rollout, so 1000 calls take 8-20 minutes a run (host-dependent; bench/cost_vs_calls.sh runs
#: them on Contain as a part of their own, ``adam1000``).
ADAM_STUDY_BUDGET = 64


def study_config(methods: list[str], budgets: list[str] | None, options: str | None,
                 variants: list[str], n_goals: int,
                 seed: int = HELDOUT_SEED) -> StudyConfig:
    """Build a config from command-line items (``LABEL=METHOD``, ``LABEL=CALLS``, JSON).

    ``seed`` draws the held-out goals (default: the evaluation goals, 4242; another seed gives
    a separate set, e.g. to choose between priors without touching the evaluation goals).
    """
    labels, specs = [], {}
    for item in methods:
        label, _, method = item.partition('=')
        labels.append(label)
        if method:
            specs[label] = method
    budget = {label: BASELINE_BUDGETS.get(specs.get(label, label), DEFAULT_BUDGET)
              for label in labels}
    for item in budgets or ():
        key, sep, calls = item.partition('=')
        variant, _, label = key.rpartition('/')
        if (not sep or label not in budget or not calls.isdigit()
                or (variant and variant not in variants)):
            raise ValueError(f'--budget: expected [VARIANT/]LABEL=CALLS for a label of '
                             f'--methods (and a task of --variants), got {item!r}')
        budget[key] = int(calls)
    given = json.loads(options) if options else {}
    if not isinstance(given, dict) or set(given) - set(labels):
        raise ValueError('--options must be a JSON object of options by label of --methods')
    opts = {label: dict(given.get(label, DEFAULT_OPTIONS.get(specs.get(label, label), {})))
            for label in labels}
    cfg = StudyConfig(variants=tuple(variants), methods=tuple(labels), budgets=budget,
                      options=opts, specs=specs, n_goals=n_goals, seed=int(seed))
    cfg.validate()
    return cfg


def reference_levels(runs: list[dict], baselines=('cem', 'random')) -> dict:
    """Per (variant, goal): the better baseline's final best energy (its full budget)."""
    levels = {}
    for r in runs:
        if r['label'] in baselines:
            key = (r['variant'], r['goal_index'])
            levels[key] = min(levels.get(key, np.inf), r['best'][-1])
    return levels


def calls_to_reference(runs: list[dict], levels: dict) -> dict:
    """Per (variant, label): calls each run needed to reach its goal's reference level."""
    out = {}
    for r in runs:
        level = levels.get((r['variant'], r['goal_index']))
        if level is None:
            continue
        hit = [c for c, b in zip(r['calls'], r['best'], strict=True) if b <= level + 1e-12]
        out.setdefault(f'{r["variant"]}/{r["label"]}', []).append(hit[0] if hit else None)
    return out


#: The methods that search without a prior (the paper's baselines and the peers).
SEARCH_METHODS = ('cmaes', 'bo', 'cem', 'random')
#: The prior's levels the searches are measured against: (label, calls).
PRIOR_LEVELS = (('diffusion_ps', 16), ('diffusion_ps', 64), ('diffusion_refine', 64))


def calls_to_prior(runs: list[dict], levels=PRIOR_LEVELS) -> dict:
    """Per ``variant/search label/prior label@calls``: the calls each goal's search needed.

    A search run (a method of :data:`SEARCH_METHODS`) reaches the level of the prior's run on
    the same goal after ``calls`` calls at its first batch whose best is at or below it; None
    where it never does within its budget. Goals without a prior run are left out.
    """
    prior = {(r['variant'], r['goal_index'], r['label']): r for r in runs}
    out = {}
    for r in runs:
        if r['method'] not in SEARCH_METHODS:
            continue
        for label, at in levels:
            ref = prior.get((r['variant'], r['goal_index'], label))
            if ref is None or ref['calls'][0] > at or ref['budget'] < at:
                continue  # no prior run here, or none with a level after `at` calls
            level = best_at(ref, at)
            hit = [c for c, b in zip(r['calls'], r['best'], strict=True) if b <= level + 1e-12]
            key = f'{r["variant"]}/{r["label"]}/{label}@{at}'
            out.setdefault(key, []).append(hit[0] if hit else None)
    return out


def reach_summary(calls: list[int | None]) -> tuple[str, str]:
    """Return the ``(median, never)`` cells of a table row of :func:`calls_to_prior`.

    The median is over goals, an unreached goal counting as never (``'never'`` where half
    or more never reach); ``never`` is the share of goals never reached.
    """
    never = sum(c is None for c in calls)
    ranked = sorted(np.inf if c is None else c for c in calls)
    median = float(np.median(ranked)) if ranked else float('nan')
    cell = 'never' if not np.isfinite(median) else f'{median:g}'
    return cell, f'{never}/{len(calls)}'


#: A run "fails" if its best improves on its own first batch by less than this (the baselines'
#: fail margin): the paper's measure of how often Adam gets stuck.
FAIL_MARGIN = BaselineConfig.fail_margin


#: Calls at which every method's gain is compared (Adam's budget in the cost-vs-calls study).
GAIN_AT = 64


def gains(runs: list[dict], at: int = GAIN_AT) -> dict:
    """Per (variant, label): each run's gain, its best after ``at`` calls on its first batch's.

    One number of calls for every method, so that a longer budget does not count as success.
    """
    out = {}
    for r in runs:
        out.setdefault(f'{r["variant"]}/{r["label"]}', []).append(r['best'][0]
                                                                 - best_at(r, at))
    return out


def report_index(runs: list[dict]) -> list[dict]:
    """Return the report's index of ``runs``: task, label, goal index and record of each.

    The runs themselves (every energy) are their records in ``<out>/runs/``; the report names
    them instead of holding a second copy.
    """
    return [{'variant': r['variant'], 'label': r['label'], 'goal_index': r['goal_index'],
             'record': f'runs/{run_id_of(r["variant"], r["label"], r["goal_index"])}.json'}
            for r in runs]


def save(runs: list[dict], out: str | Path) -> dict[str, Path]:
    """Write ``efficiency.json``, ``.md`` (tables) and ``.png`` (curves) into ``out``.

    ``efficiency.json`` holds the summaries and :func:`report_index` of ``runs``. ValueError
    (nothing written) if two runs of one task and goal index ran different goals
    (:func:`.records.check_one_goal_per_index`): the tables pair labels by goal index.
    """
    check_one_goal_per_index(runs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    levels = reference_levels(runs)
    reach = calls_to_reference(runs, levels)
    lines = [table(runs, CHECKPOINTS), '',
             'Calls to reach the better of CEM and random search after their full budget, per',
             'goal (- = not reached within the run\'s budget):', '',
             '| task | method | reached | calls (per goal) |', '| --- | --- | ---: | --- |']
    for key, calls in sorted(reach.items()):
        v, m = key.split('/', 1)
        got = [c for c in calls if c is not None]
        lines.append(f'| {v} | {m} | {len(got)}/{len(calls)} | '
                     + ' '.join('-' if c is None else str(c) for c in calls) + ' |')
    prior_reach = calls_to_prior(runs)
    lines += ['', 'Calls each search needs to reach the prior\'s level on the same goal (the '
              'prior\'s best', 'after 16 or 64 calls): median over goals, and the goals it '
              'never reaches within its budget:', '',
              '| task | search | prior level | median calls | never | calls (per goal) |',
              '| --- | --- | --- | ---: | ---: | --- |']
    for key, calls in sorted(prior_reach.items()):
        v, m, level = key.split('/', 2)
        median, never = reach_summary(calls)
        lines.append(f'| {v} | {m} | {level} | {median} | {never} | '
                     + ' '.join('-' if c is None else str(c) for c in calls) + ' |')
    lines += ['', f'Gain of each run\'s best after {GAIN_AT} calls on its own first batch '
              f'(fails: gain < {FAIL_MARGIN}):', '', '| task | method | n | gain, mean +- std | '
              'fails |',
              '| --- | --- | ---: | ---: | ---: |']
    gain = gains(runs)
    for key, g in sorted(gain.items()):
        v, m = key.split('/', 1)
        lines.append(f'| {v} | {m} | {len(g)} | {np.mean(g):.3f} +- {np.std(g):.3f} | '
                     f'{sum(x < FAIL_MARGIN for x in g)}/{len(g)} |')
    write_atomic(out / 'efficiency.md', '\n'.join(lines) + '\n')
    blob = {'summary': summarise(runs, CHECKPOINTS), 'calls_to_reference': reach,
            'calls_to_prior': prior_reach,
            'gains': gain, 'fail_margin': FAIL_MARGIN,
            'reference_levels': {f'{v}/c{g:02d}': e for (v, g), e in levels.items()},
            'runs': report_index(runs)}
    write_atomic(out / 'efficiency.json', json.dumps(blob, indent=1))
    return {'json': out / 'efficiency.json', 'md': out / 'efficiency.md',
            'png': plot(runs, out / 'efficiency.png', CHECKPOINTS)}
