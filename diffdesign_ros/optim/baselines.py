"""Baseline curves: best energy vs simulator calls for Adam and CEM from random designs.

The paper's baselines (its Figure "simple task"): Adam through the learned simulator and CEM
over it, started from random designs, on held-out Contain tasks with and without the tool
shift. For every (task variant, method, held-out goal c) one run of ``budget`` calls is made
with the same run loop as the design server (optionally recorded to bags); the best design so
far is tracked against the calls spent, by the optimiser's own (learned) energy, and the best
designs at the checkpoints are re-simulated on the ground truth, so each curve exists twice:
learned and ground truth. Held-out goals are drawn from the in-distribution range with a seed
(``seed``) different from the dataset campaign's.

Everything is measured: the curves, the table and the "Adam fails with shift" count (runs
whose ground-truth best never beats their initial design by ``fail_margin``) come from the runs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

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
    seed: int = 4242
    fail_margin: float = 0.01

    def validate(self) -> None:
        """Raise ValueError for an unusable configuration."""
        if self.n_tasks < 1 or self.budget < 1:
            raise ValueError('n_tasks and budget must be >= 1')
        if not self.checkpoints or max(self.checkpoints) > self.budget:
            raise ValueError('checkpoints must be non-empty and <= budget')


def heldout_goals(task_name: str, n: int, seed: int) -> list[tuple[float, float]]:
    """``n`` goals c drawn uniformly from the task's in-distribution range under ``seed``."""
    task = load_task(task_name)
    (xl, xh), (yl, yh) = task.goal_range
    rng = np.random.default_rng(seed)
    return [(float(x), float(y)) for x, y in rng.uniform([xl, yl], [xh, yh], size=(n, 2))]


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


def run_baselines(cfg: BaselineConfig, simulator, ground_truth=None, *, bag_dir=None,
                  progress: bool = True) -> dict:
    """Run every (variant, method, goal) and return curves, per-run records and the table.

    ``simulator`` is the optimisers' model (``energy`` and ``energy_and_grad``, the learned
    backend); ``ground_truth`` (``energy``) re-scores the best designs (default: the MLS-MPM).
    """
    cfg.validate()
    if ground_truth is None:
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        ground_truth = GroundTruthSimulator()
    jobs = [(v, m, gi, g) for v in cfg.variants
            for gi, g in enumerate(heldout_goals(v, cfg.n_tasks, cfg.seed)) for m in cfg.methods]
    it = jobs
    if progress:
        from tqdm import tqdm  # noqa: PLC0415

        it = tqdm(jobs, desc='baselines', unit='run')
    runs = []
    for variant, method, gi, goal in it:
        task = load_task(variant, goal=goal)
        opts = {**cfg.options.get(method, {}), 'init': 'random'}
        spec = RunSpec(task=variant, goal=goal, backend='learned', method=method,
                       budget=cfg.budget, seed=gi, options=opts)
        tracker = _Tracker()
        observers = [tracker]
        if bag_dir is not None:
            from diffdesign_ros.bags import RunRecorder  # noqa: PLC0415

            run_id = f'baseline-{variant}-{method}-c{gi:02d}'
            observers.append(RunRecorder(Path(bag_dir) / run_id, spec, run_id))

        def evaluate(x, _i, task=task):
            return simulator.energy(task, x), len(x)

        def evaluate_grad(x, _i, task=task):
            e, g = simulator.energy_and_grad(task, x)
            return e, g, len(x)

        run_optimization(spec, task, evaluate, evaluate_grad=evaluate_grad,
                         observers=tuple(observers))
        idx = [tracker.at(c) for c in cfg.checkpoints]
        first = tracker.best_x[0]
        designs = [tracker.best_x[i] for i in idx if i >= 0]
        uniq = {x.tobytes(): x for x in [first, *designs]}
        gt = dict(zip(uniq, ground_truth.energy(task, np.stack(list(uniq.values()))),
                      strict=True))
        runs.append({
            'variant': variant, 'method': method, 'goal': list(goal),
            'learned': [tracker.best_e[i] if i >= 0 else None for i in idx],
            'ground_truth': [float(gt[tracker.best_x[i].tobytes()]) if i >= 0 else None
                             for i in idx],
            'initial_ground_truth': float(gt[first.tobytes()]),
        })
        if progress:
            it.set_postfix(run=f'{variant}/{method}/c{gi}',
                           gt=f'{runs[-1]["ground_truth"][-1]:.3f}')
    return summarise(cfg, runs)


def summarise(cfg: BaselineConfig, runs: list[dict]) -> dict:
    """Mean and standard deviation over tasks per (variant, method, energy kind, checkpoint)."""
    curves = {}
    failures = {}
    for v in cfg.variants:
        for m in cfg.methods:
            sel = [r for r in runs if r['variant'] == v and r['method'] == m]
            entry = {}
            for kind in ('learned', 'ground_truth'):
                vals = np.array([[np.nan if x is None else x for x in r[kind]] for r in sel])
                entry[kind] = {'mean': np.nanmean(vals, 0).tolist(),
                               'std': np.nanstd(vals, 0).tolist()}
            curves[f'{v}/{m}'] = entry
            fails = [r['initial_ground_truth'] - r['ground_truth'][-1] < cfg.fail_margin
                     for r in sel]
            failures[f'{v}/{m}'] = {'failed': int(sum(fails)), 'runs': len(sel)}
    return {'config': {'variants': list(cfg.variants), 'methods': list(cfg.methods),
                       'n_tasks': cfg.n_tasks, 'budget': cfg.budget,
                       'checkpoints': list(cfg.checkpoints), 'seed': cfg.seed,
                       'options': cfg.options, 'fail_margin': cfg.fail_margin},
            'curves': curves, 'failures': failures, 'runs': runs}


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
        for m in cfg['methods']:
            for kind, style in (('ground_truth', '-'), ('learned', '--')):
                c = summary['curves'][f'{v}/{m}'][kind]
                mean, std = np.asarray(c['mean']), np.asarray(c['std'])
                ax.plot(x, mean, style, color=colours.get(m), label=f'{m} ({kind})')
                if kind == 'ground_truth':
                    ax.fill_between(x, mean - std, mean + std, color=colours.get(m), alpha=0.15)
        ax.set_title(f'{v}: {cfg["n_tasks"]} held-out goals, from random designs')
        ax.set_xlabel('simulator calls')
        ax.set_ylabel('best energy so far (lower is better)')
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def table(summary: dict, at: tuple[int, ...] = (100, 250, 500, 1000)) -> str:
    """Markdown table: ground-truth (learned) best energy, mean +- std over tasks."""
    cfg = summary['config']
    cps = list(cfg['checkpoints'])
    cols = [c for c in at if c in cps] or cps[-1:]
    lines = ['| task | method | ' + ' | '.join(f'{c} calls' for c in cols) + ' | failed |',
             '| --- | --- |' + ' ---: |' * (len(cols) + 1)]
    for key, entry in summary['curves'].items():
        v, m = key.split('/')
        cells = []
        for c in cols:
            k = cps.index(c)
            g, lrn = entry['ground_truth'], entry['learned']
            cells.append(f'{g["mean"][k]:.3f} +- {g["std"][k]:.3f} ({lrn["mean"][k]:.3f})')
        f = summary['failures'][key]
        lines.append(f'| {v} | {m} | ' + ' | '.join(cells) + f' | {f["failed"]}/{f["runs"]} |')
    return '\n'.join(lines)


def save(summary: dict, out_dir: str | Path) -> dict[str, Path]:
    """Write ``baselines.json``, ``baselines.png`` and ``baselines.md`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'baselines.json').write_text(json.dumps(summary, indent=1))
    (out / 'baselines.md').write_text(table(summary) + '\n')
    return {'json': out / 'baselines.json', 'png': plot(summary, out / 'baselines.png'),
            'md': out / 'baselines.md'}
