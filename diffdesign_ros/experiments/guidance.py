"""Energy guidance (Eq. 9): the four variants over their scale and the number of steps.

Every setting samples one batch of ``batch`` designs from the shipped prior on each held-out
Contain goal c (seed 4242; the same base points for every setting of a goal: seed = goal
index), integrating DDIM with the energy gradient at the one-step prediction x-hat (Eq. 8)
added at every step, in one of the appendix's four ways (:func:`~diffdesign_ros.diffusion.
guidance.combine`). The final designs are scored on the ground truth and compared, paired by
goal, with the unguided batch of the same steps and base points. Gradients come from the
ground truth (``ground_truth``) or the learned simulator (``learned``; its final designs are
re-scored on the ground truth). The paper says linear-norm is the most stable variant.

A guided batch of N designs over S steps costs N (S + 1) simulator calls, N S of them with
gradients. Resumable: one record a run under ``<out>/runs/``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffdesign_ros.diffusion.guidance import GUIDANCE_VARIANTS
from diffdesign_ros.experiments.efficiency import Curve, heldout_goals
from diffdesign_ros.experiments.in_process import evaluators
from diffdesign_ros.experiments.records import file_hash, load_record, save_record
from diffdesign_ros.experiments.reports import save_figure


@dataclass(frozen=True)
class GuidanceConfig:
    """The sweep.

    Attributes:
        variants: guidance variants (of :data:`GUIDANCE_VARIANTS`).
        scales: guidance scales (cvx: those in [0, 1]).
        steps: DDIM step counts.
        batch: designs a batch.
        n_goals: held-out Contain goals.
        backend: where the gradients come from (``ground_truth`` or ``learned``).

    """

    variants: tuple[str, ...] = GUIDANCE_VARIANTS
    scales: tuple[float, ...] = (0.1, 0.3, 1.0)
    steps: tuple[int, ...] = (4, 8)
    batch: int = 4
    n_goals: int = 2
    backend: str = 'ground_truth'

    def validate(self) -> None:
        """Raise ValueError for an unusable sweep."""
        if not set(self.variants) <= set(GUIDANCE_VARIANTS) or not self.variants:
            raise ValueError(f'variants must be among {GUIDANCE_VARIANTS}, got {self.variants}')
        if not self.scales or min(self.scales) <= 0 or not self.steps or min(self.steps) < 1:
            raise ValueError('scales must be > 0 and steps >= 1')
        if self.batch < 1 or self.n_goals < 1:
            raise ValueError('batch and n_goals must be >= 1')
        if self.backend not in ('ground_truth', 'learned'):
            raise ValueError(f'backend must be ground_truth or learned, got {self.backend!r}')

    def settings(self) -> list[tuple[str, float, int]]:
        """``(guidance, scale, steps)`` of every run on a goal, the unguided ones first."""
        out = [('none', 0.0, s) for s in self.steps]
        out += [(v, float(w), s) for v in self.variants for w in self.scales for s in self.steps
                if not (v == 'cvx' and w > 1)]
        return out


def preset(backend: str, n_goals: int = 2) -> GuidanceConfig:
    """Return the committed sweep of a backend: every setting on the ground truth.

    The learned sweep has every variant and scale but 4 steps only: a learned gradient costs
    about 5x the ground truth's (`diffdesign bench grad`).
    """
    if backend == 'learned':
        return GuidanceConfig(steps=(4,), n_goals=n_goals, backend='learned')
    return GuidanceConfig(n_goals=n_goals, backend=backend)


def _run_one(settings: dict, gi: int, simulator, ground_truth) -> dict:
    from diffdesign_ros.optim.run import (  # noqa: PLC0415
        METHOD_FAILED,
        SIMULATION_FAILED,
        RunSpec,
        run_optimization,
    )
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    task = load_task('contain', goal=tuple(settings['goal']))
    n, steps = settings['batch'], settings['steps']
    guided = settings['guidance'] != 'none'
    options = {'batch': n, 'steps': steps, 'guidance': settings['guidance'],
               'guidance_scale': settings['scale']}
    budget = n * (steps + 1) if guided else n
    spec = RunSpec(task='contain', goal=task.goal, backend=settings['backend'],
                   method='diffusion', budget=budget, seed=gi, options=options)
    curve = Curve(keep_designs=True)
    evaluate, evaluate_grad = evaluators(simulator, task)
    start = time.perf_counter()
    result = run_optimization(spec, task, evaluate, evaluate_grad=evaluate_grad,
                              observers=(curve,))
    # non-finite gradients, or guidance driven past float range by huge ones: a finding, kept
    if result.status in (SIMULATION_FAILED, METHOD_FAILED):
        return {'failed': result.message, 'final_energies': [], 'final_gt': [],
                'final_designs': [], 'calls': int(result.calls_used),
                'gradient_calls': int(result.gradient_calls),
                'seconds': time.perf_counter() - start}
    if result.status != 'succeeded':
        raise RuntimeError(f'run failed: {result.status}: {result.message}')
    final = np.asarray(curve.designs[-n:])
    energies = np.asarray(curve.energies[-n:])
    gt = energies if ground_truth is simulator else ground_truth.energy(task, final)
    return {'final_energies': energies.tolist(), 'final_gt': np.asarray(gt).tolist(),
            'final_designs': final.tolist(), 'calls': int(result.calls_used),
            'gradient_calls': int(result.gradient_calls),
            'seconds': time.perf_counter() - start}


def _model_settings(backend: str, simulator) -> dict:
    """Name the weights a run depends on: the shipped Contain prior, and the learned model.

    A record made with other weights is then refused by :func:`.records.load_record` instead
    of being reported as this prior's. The learned model is the simulator's weights file (the
    shipped one when there is no simulator yet, as in a report); a stand-in simulator without
    a file names none.
    """
    from diffdesign_ros.diffusion.prior import resolve_weights  # noqa: PLC0415

    names = {'prior': file_hash(resolve_weights('', 'contain'))}
    if backend == 'learned':
        if simulator is None:
            from diffdesign_ros.learned.simulator import DEFAULT_WEIGHTS  # noqa: PLC0415

            weights = DEFAULT_WEIGHTS
        else:
            weights = getattr(simulator, 'weights_path', None)
        names['model'] = None if weights is None else file_hash(weights)
    return names


def run(cfg: GuidanceConfig, out: str | Path, *, simulator=None, ground_truth=None,
        progress: bool = True, report_only: bool = False) -> dict:
    """Run (or only report) the sweep; write ``guidance.{json,md,png}``.

    ``simulator`` gives the energies and gradients (default: the backend's); ``ground_truth``
    re-scores the final designs (default: the ground truth; the simulator itself if that is
    the ground truth).
    """
    cfg.validate()
    out = Path(out)
    if not report_only and simulator is None:
        from diffdesign_ros.backends import make_simulator  # noqa: PLC0415

        simulator = make_simulator(cfg.backend)
    if not report_only and ground_truth is None:
        if cfg.backend == 'ground_truth':
            ground_truth = simulator
        else:
            from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

            ground_truth = GroundTruthSimulator()
    models = _model_settings(cfg.backend, simulator)
    jobs = [(gi, g, s) for gi, g in enumerate(heldout_goals('contain', cfg.n_goals))
            for s in cfg.settings()]
    it = jobs
    if progress:
        from tqdm import tqdm  # noqa: PLC0415

        it = tqdm(jobs, desc='guidance', unit='run')
    runs, missing = [], []
    for gi, goal, (variant, scale, steps) in it:
        settings = {'goal': list(goal), 'guidance': variant, 'scale': scale, 'steps': steps,
                    'batch': cfg.batch, 'backend': cfg.backend, **models}
        name = f'{cfg.backend}-{variant}-w{scale:g}-s{steps}-c{gi:02d}'
        path = out / 'runs' / f'{name}.json'
        record = load_record(path, settings)
        if record is None and report_only:
            missing.append(name)
            continue
        if record is None:
            record = _run_one(settings, gi, simulator, ground_truth)
            save_record(path, settings, record)
        runs.append({**settings, 'goal_index': gi, **record})
    summary = summarise(runs)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'guidance.md').write_text(table(summary))
    (out / 'guidance.json').write_text(json.dumps({'summary': summary, 'runs': runs}, indent=1))
    paths = {'json': out / 'guidance.json', 'md': out / 'guidance.md',
             'png': plot(summary, out / 'guidance.png')}
    return {'runs': runs, 'missing': missing, 'summary': summary, 'paths': paths}


def summarise(runs: list[dict]) -> list[dict]:
    """Per (backend, guidance, scale, steps): final ground-truth energy and paired gain.

    ``mean_own``: the mean energy of the final designs on the backend that guided them (the
    learned model's score beside the ground truth's; equal to ``mean_gt`` on the ground
    truth).

    ``vs_unguided``: mean ground-truth energy of the final batch minus the unguided batch's
    (same backend, steps, goal and base points), mean +- standard error over goals.
    ``failed``: runs that could not go on (non-finite gradients, or guided designs past float
    range), left out of the figures.
    """
    done = [r for r in runs if 'failed' not in r]
    base = {(r['backend'], r['steps'], r['goal_index']): np.mean(r['final_gt'])
            for r in done if r['guidance'] == 'none'}
    rows = []
    keys = sorted({(r['backend'], r['guidance'], r['scale'], r['steps']) for r in runs})
    for key in keys:
        backend, variant, scale, steps = key
        of_key = [r for r in runs if (r['backend'], r['guidance'], r['scale'], r['steps']) == key]
        sel = [r for r in of_key if 'failed' not in r]
        failed = len(of_key) - len(sel)
        if not sel:
            rows.append({'backend': backend, 'guidance': variant, 'scale': scale,
                         'steps': steps, 'n': 0, 'failed': failed, 'mean_gt': None,
                         'best_gt': None, 'mean_own': None, 'vs_unguided': None, 'calls': 0})
            continue
        mean = np.asarray([np.mean(r['final_gt']) for r in sel])
        own = np.asarray([np.mean(r['final_energies']) for r in sel])  # the backend's score
        best = np.asarray([np.min(r['final_gt']) for r in sel])
        diff = np.asarray([np.mean(r['final_gt']) - base[(backend, steps, r['goal_index'])]
                           for r in sel if (backend, steps, r['goal_index']) in base])
        rows.append({'backend': backend, 'guidance': variant, 'scale': scale, 'steps': steps,
                     'n': len(sel), 'failed': failed, 'mean_gt': float(mean.mean()),
                     'best_gt': float(best.mean()),
                     'mean_own': float(own.mean()),
                     'vs_unguided': [float(diff.mean()),
                                     float(diff.std(ddof=1) / np.sqrt(len(diff)))
                                     if len(diff) > 1 else float('nan')]
                     if len(diff) else None,
                     'calls': int(np.mean([r['calls'] for r in sel]))})
    return rows


def table(rows: list[dict]) -> str:
    """Markdown table of :func:`summarise`'s rows."""
    lines = ['| gradients | guidance | scale | steps | n | failed | calls | mean GT energy | '
             'best GT energy | mean energy on the gradients\' model | mean - unguided (paired) |',
             '| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |']
    for r in rows:
        d = r['vs_unguided']
        if not r['n']:  # every run of the setting failed
            lines.append(f"| {r['backend']} | {r['guidance']} | {r['scale']:g} | {r['steps']} "
                         f"| 0 | {r['failed']} | - | - | - | - | - |")
            continue
        own = '(same)' if r['backend'] == 'ground_truth' else f"{r['mean_own']:.4f}"
        lines.append(f"| {r['backend']} | {r['guidance']} | {r['scale']:g} | {r['steps']} | "
                     f"{r['n']} | {r['failed']} | {r['calls']} | {r['mean_gt']:.4f} | "
                     f"{r['best_gt']:.4f} | "
                     f'{own} | '
                     + (f'{d[0]:+.4f} +- {d[1]:.4f}' if d and r['guidance'] != 'none' else '-')
                     + ' |')
    return '\n'.join(lines) + '\n'


def plot(rows: list[dict], path: Path) -> Path:
    """PNG: paired gain over the unguided batch against the scale, per variant and steps."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    backends = sorted({r['backend'] for r in rows}) or ['ground_truth']
    fig, axes = plt.subplots(1, len(backends), figsize=(6.2 * len(backends), 4.3),
                             squeeze=False)
    for ax, backend in zip(axes[0], backends, strict=True):
        for variant in GUIDANCE_VARIANTS:
            for steps in sorted({r['steps'] for r in rows}):
                sel = sorted((r for r in rows if (r['backend'], r['guidance'], r['steps'])
                              == (backend, variant, steps) and r['vs_unguided']),
                             key=lambda r: r['scale'])
                if sel:
                    ax.errorbar([r['scale'] for r in sel], [r['vs_unguided'][0] for r in sel],
                                yerr=[r['vs_unguided'][1] for r in sel], marker='o', capsize=3,
                                label=f'{variant}, {steps} steps')
        ax.axhline(0.0, color='k', lw=0.8)
        ax.set_xscale('log')
        ax.set_xlabel('guidance scale')
        ax.set_ylabel('mean GT energy - unguided (lower is better)')
        ax.set_title(f'energy guidance, {backend} gradients', fontsize=10)
        ax.grid(alpha=0.3, which='both')
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    return save_figure(fig, path)
