"""Particle sampling against the Gaussian base and random search on Bi-modal (Algorithm 1).

The paper's appendix figure: at equal sample counts, does resampling the base points from the
archive (``diffusion_ps``: N particles a round, weights ``softmax(-E / tau)``, perturbation
sigma) beat decoding fresh N(0, I) base points (``diffusion``, "Gauss") and random search,
and does the advantage persist as the count grows? Each method runs ``n_runs`` times (seeds
0..n-1) to ``budget`` simulator calls on the ground truth; the best energy after N calls is
the best of the first N samples.

Both modes: the paper says the prior captures both minima of the task. This package measures
which side of the two reward regions' midline each good design's tool ends on (the tip of the
chain, by the forward kinematics): a run "finds both sides" if its good designs (the best
``good`` share of every design the study evaluated) include a tip on each side. Whether the
task has two separated minima at all is measured too (the tips of the good designs, binned).

Runs go through :func:`~diffdesign_ros.experiments.efficiency.run_study` (one resumable record
a run, every evaluated design kept).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from diffdesign_ros.experiments.efficiency import StudyConfig, best_at, run_study
from diffdesign_ros.experiments.reports import save_figure

LABELS = {'gauss': 'diffusion', 'ps': 'diffusion_ps', 'random': 'random'}
COUNTS = (16, 32, 64, 128, 256)
#: A design is "good" if its energy is among this share of the lowest of the whole study (a
#: quantile, not a margin from the single best design: that one is an outlier on Bi-modal).
GOOD = 0.05


def study_config(n_runs: int = 8, budget: int = 256, weights: str = '') -> StudyConfig:
    """Return the run_study config: the three methods at one budget, designs kept.

    ``weights``: the Bi-modal prior ('' = the shipped one).
    """
    if n_runs < 1 or budget < 16:
        raise ValueError(f'need n_runs >= 1 and budget >= 16, got {n_runs}, {budget}')
    prior = {'weights': weights} if weights else {}
    cfg = StudyConfig(variants=('bimodal',), methods=tuple(LABELS),
                      budgets=dict.fromkeys(LABELS, int(budget)),
                      options={'gauss': dict(prior), 'ps': dict(prior), 'random': {'batch': 16}},
                      specs=dict(LABELS), n_goals=n_runs, keep_designs=True)
    cfg.validate()
    return cfg


def tip_x(task_name: str, designs) -> np.ndarray:
    """Return the x of the chain tool's free end for every design ``[B, D]``: ``[B]``."""
    from diffdesign_ros.physics.kinematics import collider_segments  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    task = load_task(task_name)
    seg = collider_segments(task, task.validate_designs(np.asarray(designs, np.float64)))
    return seg[:, task.tool.n_segments - 1, 1, 0]


def midline(task_name: str) -> float:
    """Return the x halfway between the centres of the task's first two reward regions."""
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    boxes = np.asarray(load_task(task_name).reward_boxes, np.float64)
    if len(boxes) < 2:
        raise ValueError(f'task {task_name!r} has one reward region; the study needs two')
    return float((boxes[0, 0] + boxes[0, 1] + boxes[1, 0] + boxes[1, 1]) / 4)


def summarise(runs: list[dict], counts=COUNTS, good: float = GOOD) -> dict:
    """Best energy at every count, paired PS - Gauss, and the sides the good designs reach."""
    if not runs:
        return {'curves': {}, 'paired': {}, 'sides': {}, 'tips': {}}
    task = runs[0]['variant']
    budget = min(r['budget'] for r in runs)
    counts = [c for c in counts if c <= budget]
    curves, by = {}, {}
    for label in LABELS:
        sel = sorted((r for r in runs if r['label'] == label), key=lambda r: r['goal_index'])
        if not sel:
            continue
        vals = np.asarray([[best_at(r, c) for c in counts] for r in sel])
        curves[label] = {'n': len(sel), 'counts': counts, 'mean': vals.mean(0).tolist(),
                         'std': vals.std(0).tolist()}
        by[label] = {r['goal_index']: r for r in sel}
    paired = {}
    for other in ('gauss', 'random'):
        if 'ps' in by and other in by:
            common = sorted(set(by['ps']) & set(by[other]))
            d = np.asarray([[best_at(by['ps'][g], c) - best_at(by[other][g], c)
                             for c in counts] for g in common])
            if len(common) > 1:
                paired[f'ps-{other}'] = {'n': len(common), 'counts': counts,
                                         'mean': d.mean(0).tolist(),
                                         'se': (d.std(0, ddof=1) / np.sqrt(len(common))).tolist()}
    level = float(np.quantile(np.concatenate([r['energies'] for r in runs]), good))
    mid = midline(task)
    sides, tips = {}, {}
    for label, rs in by.items():
        both, good_tips = 0, []
        for r in rs.values():
            e = np.asarray(r['energies'])
            keep = np.flatnonzero(e <= level)
            x = tip_x(task, np.asarray(r['designs'])[keep]) if len(keep) else np.zeros(0)
            good_tips.extend(x.tolist())
            both += int((x < mid).any() and (x >= mid).any())
        sides[label] = {'runs': len(rs), 'both_sides': both,
                        'good_designs': len(good_tips),
                        'left_share': float(np.mean(np.asarray(good_tips) < mid))
                        if good_tips else None}
        tips[label] = good_tips
    return {'curves': curves, 'paired': paired, 'sides': sides, 'tips': tips,
            'good_share': good, 'good_level': level, 'midline': mid}


def table(summary: dict) -> str:
    """Markdown: best energy at each count per method, paired differences, both sides."""
    curves = summary['curves']
    if not curves:
        return 'no finished run yet\n'
    counts = next(iter(curves.values()))['counts']
    lines = ['| method | n | ' + ' | '.join(f'{c} samples' for c in counts) + ' |',
             '| --- | ---: |' + ' ---: |' * len(counts)]
    for label, c in curves.items():
        lines.append(f'| {label} | {c["n"]} | ' + ' | '.join(
            f'{m:.4f} +- {s:.4f}' for m, s in zip(c['mean'], c['std'], strict=True)) + ' |')
    for key, p in summary['paired'].items():
        lines.append(f'| {key} (paired) | {p["n"]} | ' + ' | '.join(
            f'{m:+.4f} +- {s:.4f}' for m, s in zip(p['mean'], p['se'], strict=True)) + ' |')
    lines += ['', f'Good designs: the best {summary["good_share"]:.0%} of every design the study '
              f'evaluated (energy <= {summary["good_level"]:.4f}); sides split at x = '
              f'{summary["midline"]:.2f}.',
              '', '| method | runs with good designs on both sides | good designs | '
              'share left |', '| --- | ---: | ---: | ---: |']
    for label, s in summary['sides'].items():
        share = '-' if s['left_share'] is None else f'{s["left_share"]:.2f}'
        lines.append(f'| {label} | {s["both_sides"]}/{s["runs"]} | {s["good_designs"]} | '
                     f'{share} |')
    return '\n'.join(lines) + '\n'


def plot(summary: dict, path: Path) -> Path:
    """PNG: best energy against samples per method; histogram of the good designs' tips."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, (ax, hx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for label, c in summary['curves'].items():
        m, s = np.asarray(c['mean']), np.asarray(c['std'])
        ax.plot(c['counts'], m, marker='o', label=f'{label} (n={c["n"]})')
        ax.fill_between(c['counts'], m - s, m + s, alpha=0.12)
    ax.set_xscale('log', base=2)
    ax.set_xlabel('samples (simulator calls)')
    ax.set_ylabel('best ground-truth energy (lower is better)')
    ax.set_title('Bi-modal: particle sampling vs Gaussian base vs random', fontsize=10)
    ax.grid(alpha=0.3, which='both')
    ax.legend(fontsize=8)
    for label, x in summary['tips'].items():
        if x:
            hx.hist(x, bins=np.linspace(0.0, 1.0, 41), alpha=0.5, label=label)
    if summary.get('midline') is not None:
        hx.axvline(summary['midline'], color='k', lw=0.8, ls='--')
    hx.set_xlabel('x of the tool tip (good designs)')
    hx.set_ylabel('designs')
    hx.set_title('where the good designs end', fontsize=10)
    hx.legend(fontsize=8)
    return save_figure(fig, path)


def run(out='docs/figures/ps_vs_gauss', n_runs: int = 8, budget: int = 256, *, weights: str = '',
        simulator=None, progress: bool = True, report_only: bool = False) -> dict:
    """Run (or only report) the study; write ``ps_vs_gauss.{json,md,png}``."""
    out = Path(out)
    result = run_study(study_config(n_runs, budget, weights), out, simulator=simulator,
                       progress=progress, report_only=report_only)
    summary = summarise(result['runs'])
    out.mkdir(parents=True, exist_ok=True)
    (out / 'ps_vs_gauss.md').write_text(table(summary))
    (out / 'ps_vs_gauss.json').write_text(json.dumps(summary, indent=1))
    paths = {'json': out / 'ps_vs_gauss.json', 'md': out / 'ps_vs_gauss.md',
             'png': plot(summary, out / 'ps_vs_gauss.png')}
    return {**result, 'summary': summary, 'paths': paths}
