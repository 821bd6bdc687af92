"""Conditioning study: classifier-free guidance scale and cost percentile, swept.

The prior is conditioned on the task, its goal c and a cost percentile (0 = the best designs
of the training runs, 1 = the worst), and classifier-free guidance (Eq. 10,
``(1 + w) eps(x, c) - w eps(x)``) pushes the samples further from the unconditional model as
its scale w grows (w = 0: the conditional model alone). Does asking for a lower percentile
give a lower ground-truth energy, and how does the guidance scale change that?

For every (scale, percentile) pair the shipped prior draws ``samples`` designs (one batch, 32
DDIM steps) on each held-out goal c of the efficiency study (seed 4242) and the ground truth
scores them. Per pair: the mean sample energy and the best of the batch, mean +- std over the
goals; and per scale the difference between percentile 0 and percentile 1, paired by goal.
Runs go through :func:`~diffdesign_ros.experiments.efficiency.run_study` (one resumable record
a run).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from diffdesign_ros.experiments.efficiency import StudyConfig, run_study
from diffdesign_ros.experiments.reports import save_figure

CFG_SCALES = (0.0, 1.0, 2.0, 4.0)
PERCENTILES = (0.0, 0.25, 0.5, 1.0)


def label_of(scale: float, percentile: float) -> str:
    """Return the run label of a (guidance scale, percentile) pair, e.g. ``w2-p0.25``."""
    return f'w{scale:g}-p{percentile:g}'


def study_config(variants=('contain', 'contain_shift'), n_goals: int = 8, samples: int = 16,
                 scales=CFG_SCALES, percentiles=PERCENTILES) -> StudyConfig:
    """Return the efficiency-study config of the sweep: one ``diffusion`` label per pair."""
    if samples < 1:
        raise ValueError(f'samples must be >= 1, got {samples}')
    pairs = [(w, p) for w in scales for p in percentiles]
    labels = [label_of(w, p) for w, p in pairs]
    cfg = StudyConfig(variants=tuple(variants), methods=tuple(labels),
                      budgets=dict.fromkeys(labels, samples),
                      options={label_of(w, p): {'cfg_scale': float(w), 'percentile': float(p),
                                                'batch': samples} for w, p in pairs},
                      specs=dict.fromkeys(labels, 'diffusion'), n_goals=n_goals)
    cfg.validate()
    return cfg


def summarise(runs: list[dict]) -> list[dict]:
    """One row per (variant, scale, percentile): mean sample energy and best of the batch.

    Each value is the mean +- std over goals of a per-goal number (the mean of the batch's
    energies, its minimum).
    """
    rows = []
    for key in sorted({(r['variant'], r['options']['cfg_scale'], r['options']['percentile'])
                       for r in runs}):
        sel = [r for r in runs
               if (r['variant'], r['options']['cfg_scale'], r['options']['percentile']) == key]
        mean_e = np.asarray([np.mean(r['energies']) for r in sel])
        best_e = np.asarray([np.min(r['energies']) for r in sel])
        rows.append({'variant': key[0], 'cfg_scale': key[1], 'percentile': key[2],
                     'n': len(sel), 'mean_energy': [float(mean_e.mean()), float(mean_e.std())],
                     'best_energy': [float(best_e.mean()), float(best_e.std())]})
    return rows


def percentile_effect(runs: list[dict]) -> list[dict]:
    """Per (variant, scale): mean sample energy at percentile 0 minus at 1, paired by goal."""
    out = []
    for variant, scale in sorted({(r['variant'], r['options']['cfg_scale']) for r in runs}):
        by = {}
        for r in runs:
            o = r['options']
            if r['variant'] == variant and o['cfg_scale'] == scale:
                by.setdefault(o['percentile'], {})[r['goal_index']] = np.mean(r['energies'])
        lo, hi = by.get(min(by, default=0)), by.get(max(by, default=0))
        goals = sorted(set(lo or {}) & set(hi or {}))
        if len(by) < 2 or not goals:
            continue
        d = np.asarray([lo[g] - hi[g] for g in goals])
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
        out.append({'variant': variant, 'cfg_scale': scale, 'low': min(by), 'high': max(by),
                    'n': len(d), 'difference': [float(d.mean()), se]})
    return out


def save(runs: list[dict], out: str | Path) -> dict[str, Path]:
    """Write ``conditioning.{json,md,png}`` into ``out``."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows, effect = summarise(runs), percentile_effect(runs)
    lines = ['Mean sample energy and best of the batch, mean +- std over held-out goals:', '',
             '| task | cfg scale | percentile | n | mean sample energy | best of the batch |',
             '| --- | ---: | ---: | ---: | ---: | ---: |']
    lines += [f'| {r["variant"]} | {r["cfg_scale"]:g} | {r["percentile"]:g} | {r["n"]} | '
              f'{r["mean_energy"][0]:.4f} +- {r["mean_energy"][1]:.4f} | '
              f'{r["best_energy"][0]:.4f} +- {r["best_energy"][1]:.4f} |' for r in rows]
    lines += ['', 'Lowest minus highest percentile, mean sample energy, paired by goal (mean +- '
              'standard error; negative: the lower percentile gives lower energies):', '',
              '| task | cfg scale | n | difference |', '| --- | ---: | ---: | ---: |']
    lines += [f'| {e["variant"]} | {e["cfg_scale"]:g} | {e["n"]} | '
              f'{e["difference"][0]:+.4f} +- {e["difference"][1]:.4f} |' for e in effect]
    md = out / 'conditioning.md'
    md.write_text('\n'.join(lines) + '\n')
    js = out / 'conditioning.json'
    js.write_text(json.dumps({'summary': rows, 'percentile_effect': effect}, indent=1))
    variants = sorted({r['variant'] for r in rows})
    fig, axes = plt.subplots(1, max(1, len(variants)), figsize=(5.5 * max(1, len(variants)), 4),
                             squeeze=False)
    for ax, v in zip(axes[0], variants, strict=False):
        for scale in sorted({r['cfg_scale'] for r in rows if r['variant'] == v}):
            sel = [r for r in rows if r['variant'] == v and r['cfg_scale'] == scale]
            x = [r['percentile'] for r in sel]
            m = np.asarray([r['mean_energy'][0] for r in sel])
            sd = np.asarray([r['mean_energy'][1] for r in sel])
            ax.errorbar(x, m, yerr=sd, marker='o', capsize=3, label=f'cfg scale {scale:g}')
        ax.set_title(f'{v}: held-out goals, {sel[0]["n"]} goals', fontsize=10)
        ax.set_xlabel('conditioning cost percentile (0 = best)')
        ax.set_ylabel('mean ground-truth energy of the samples')
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    png = save_figure(fig, out / 'conditioning.png')
    return {'md': md, 'json': js, 'png': png}


def run(variants=('contain', 'contain_shift'), n_goals: int = 8, out='docs/figures/conditioning',
        *, simulator=None, progress: bool = True, report_only: bool = False) -> dict:
    """Run (or only report) the sweep; write its outputs; return run_study's result + paths."""
    cfg = study_config(tuple(variants), n_goals)
    result = run_study(cfg, out, simulator=simulator, progress=progress,
                       report_only=report_only)
    return {**result, 'paths': save(result['runs'], out)}
