"""Data quality: priors trained on matching, non-matching or both tasks' runs, at cost cutoffs.

The paper's dataset study: a prior for the target task (Contain) trained on the target's own
optimisation runs (``matching``), on another task's runs in the same design space (Ramp:
``non-matching``), or on both, each after a cost cutoff (keep the designs at or below a cost
percentile of their (task, c)). The paper reports that non-matching data alone hurts and that
filtering helps only up to a point. Every prior is scored the same way: on the held-out goals
c of the efficiency study (seed 4242), ``samples`` designs a goal (one batch: a fixed budget of
that many simulator calls), conditioned on percentile 0, on the ground truth. A prior that
never saw the target task is sampled for the task it knows (Ramp, which has no goal c) and its
designs are scored on the target: that is what using non-matching data alone means.

Resumable: each trained prior is kept under ``<out>/priors/`` with the settings it was trained
under (a prior made under other settings is an error, as a record is); each (prior, goal) is a
record ``<out>/runs/<label>-c<goal>.json``. A killed study loses at most the prior being
trained or the goal being scored.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from diffdesign_ros.experiments.efficiency import heldout_goals
from diffdesign_ros.experiments.records import load_record, save_record
from diffdesign_ros.experiments.reports import save_figure

DATA_CHOICES = ('matching', 'non-matching', 'both')


@dataclass(frozen=True)
class QualityConfig:
    """What to train and score.

    Attributes:
        target: the task the priors are for and are scored on (it has goals c).
        other: a task of the same design space whose runs are the non-matching data.
        data: which data each prior is trained on (of :data:`DATA_CHOICES`).
        cutoffs: cost-percentile cutoffs (1.0 = every design).
        samples: designs a held-out goal (the fixed budget).
        n_goals: held-out goals of ``target``.
        train_steps: optimiser steps of each prior (the shipped priors take 10000).
        cfg_scale: classifier-free guidance scale of the samples.
        steps: DDIM steps of the samples.
        seed: training seed of every prior.

    """

    target: str = 'contain'
    other: str = 'ramp'
    data: tuple[str, ...] = DATA_CHOICES
    cutoffs: tuple[float, ...] = (1.0, 0.5, 0.2, 0.05)
    samples: int = 64
    n_goals: int = 8
    train_steps: int = 4000
    cfg_scale: float = 2.0
    steps: int = 32
    seed: int = 0

    def validate(self) -> None:
        """Raise ValueError for an unusable configuration."""
        if not set(self.data) <= set(DATA_CHOICES) or not self.data:
            raise ValueError(f'data must be among {DATA_CHOICES}, got {self.data}')
        if not self.cutoffs or not all(0 < c <= 1 for c in self.cutoffs):
            raise ValueError(f'cutoffs must be in (0, 1], got {self.cutoffs}')
        if self.samples < 1 or self.n_goals < 1 or self.train_steps < 1:
            raise ValueError('samples, n_goals and train_steps must be >= 1')
        if self.target == self.other:
            raise ValueError('target and other must be different tasks')

    def labels(self) -> list[tuple[str, str, float]]:
        """``(label, data, cutoff)`` of every prior, e.g. ``('both-p0.2', 'both', 0.2)``."""
        return [(f'{d}-p{c:g}', d, float(c)) for d in self.data for c in self.cutoffs]


def _bags(bags_dir: Path, cfg: QualityConfig) -> list[Path]:
    """Return the campaign's bag directories of the target and the other task, sorted."""
    found = sorted(p for p in Path(bags_dir).iterdir() if p.is_dir()
                   and p.name.split('-c')[0] in (cfg.target, cfg.other))
    tasks = {p.name.split('-c')[0] for p in found}
    if tasks != {cfg.target, cfg.other}:
        raise ValueError(f'{bags_dir} needs the runs of {cfg.target} and {cfg.other} '
                         f'(found {sorted(tasks) or "none"}): bash bench/reproduce_prior.sh '
                         f'data/prior {cfg.target} {cfg.other}')
    return found


def prior_settings(cfg: QualityConfig, data: str, cutoff: float, bags: list[Path]) -> dict:
    """Return what a prior of the study depends on (JSON types): data, cutoff, training."""
    names = hashlib.sha256('\n'.join(p.name for p in bags).encode()).hexdigest()[:16]
    return {'target': cfg.target, 'other': cfg.other, 'data': data, 'cutoff': cutoff,
            'train_steps': cfg.train_steps, 'seed': cfg.seed, 'bags': len(bags),
            'bag_names': names}


def _train(cfg: QualityConfig, data: str, cutoff: float, logs, out: Path, label: str,
           settings: dict, progress: bool):
    """Train one prior (or reuse the one trained under ``settings``); return it."""
    from diffdesign_ros.bags.dataset import DatasetFilter, dataset_from_runs  # noqa: PLC0415
    from diffdesign_ros.diffusion.prior import Prior  # noqa: PLC0415
    from diffdesign_ros.diffusion.train import PriorTrainConfig, train_prior  # noqa: PLC0415

    path = out / 'priors' / f'{label}.pt'
    if path.is_file():
        prior = Prior.load(path)
        if prior.meta.get('study_settings') != settings:
            raise ValueError(f'{path} was trained under other settings; remove it or use '
                             'another --out')
        return prior
    # Only the kept tasks' runs: a prior knows (embeds) exactly the tasks of its data.
    # Percentiles are within (task, c), so leaving a task out changes no other's.
    keep = {'matching': {cfg.target}, 'non-matching': {cfg.other},
            'both': {cfg.target, cfg.other}}[data]
    ds = dataset_from_runs([log for log in logs if log.task in keep],
                           DatasetFilter(max_percentile=None if cutoff >= 1 else cutoff))
    train_cfg = PriorTrainConfig(steps=cfg.train_steps, hidden=128, layers=3, val_goals=0,
                                 seed=cfg.seed)
    prior = train_prior(ds, train_cfg, out / 'train' / label, progress=progress,
                        resume=(out / 'train' / label / 'checkpoint.pt').is_file())
    prior.meta['study_settings'] = settings
    prior.meta['examples_by_task'] = {t: int((ds.task_index == i).sum())
                                      for i, t in enumerate(ds.task_names)}
    prior.save(path)
    return prior


def _score(cfg: QualityConfig, prior, goal, gi: int, simulator) -> dict:
    """Sample ``cfg.samples`` designs for the goal and score them on the target."""
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    target = load_task(cfg.target, goal=goal)
    ask = target if cfg.target in prior.task_names else load_task(cfg.other)
    start = time.perf_counter()
    designs = prior.sample(ask, cfg.samples, cfg_scale=cfg.cfg_scale, steps=cfg.steps, seed=gi)
    energies = simulator.energy(target, designs)
    i = int(np.argmin(energies))
    return {'energies': [float(e) for e in energies], 'best': float(energies[i]),
            'best_design': designs[i].tolist(), 'sampled_as': ask.name,
            'seconds': time.perf_counter() - start}


def run(cfg: QualityConfig, bags_dir: str | Path, out: str | Path, *, simulator=None,
        progress: bool = True, report_only: bool = False) -> dict:
    """Train (or reuse) every prior and score it on every held-out goal; write the outputs.

    Returns ``{'runs': [...], 'missing': [...], 'paths': {...}}``.
    """
    cfg.validate()
    out = Path(out)
    goals = heldout_goals(cfg.target, cfg.n_goals)
    runs, missing = [], []
    campaign: list = []  # (bags, their runs read back): read once, when a prior is trained

    def read_campaign():
        if not campaign:
            from diffdesign_ros.bags.reader import read_run  # noqa: PLC0415

            bags = _bags(Path(bags_dir), cfg)
            campaign[:] = [bags, [read_run(b) for b in bags]]
        return campaign

    if not report_only and simulator is None:
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        simulator = GroundTruthSimulator()
    labels = cfg.labels()
    bar = None
    if progress:
        from tqdm import tqdm  # noqa: PLC0415

        bar = tqdm(total=len(labels) * len(goals), desc='data quality', unit='run')
    for label, data, cutoff in labels:
        prior = None
        for gi, goal in enumerate(goals):
            settings = {'label': label, 'data': data, 'cutoff': cutoff, 'goal': list(goal),
                        **{k: v for k, v in asdict(cfg).items()
                           if k in ('target', 'other', 'samples', 'train_steps', 'cfg_scale',
                                    'steps', 'seed')}}
            path = out / 'runs' / f'{label}-c{gi:02d}.json'
            record = load_record(path, settings)
            if record is None and report_only:
                missing.append(path.stem)
            elif record is None:
                if prior is None:
                    bags, logs = read_campaign()
                    prior = _train(cfg, data, cutoff, logs, out, label,
                                   prior_settings(cfg, data, cutoff, bags), progress)
                record = _score(cfg, prior, goal, gi, simulator)
                save_record(path, settings, record)
            if record is not None:
                runs.append({**settings, 'goal_index': gi, **record})
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return {'runs': runs, 'missing': missing, 'paths': save(runs, out)}


def summarise(runs: list[dict]) -> list[dict]:
    """One row per prior: best of the batch and mean sample energy, mean +- std over goals.

    ``vs_matching_all`` is the best energy minus the matching, uncut prior's on the same goal
    (mean +- standard error over the goals both have; negative: better).
    """
    ref = {r['goal_index']: r['best'] for r in runs if r['data'] == 'matching'
           and r['cutoff'] >= 1}
    rows = []
    for label in dict.fromkeys(r['label'] for r in runs):
        sel = [r for r in runs if r['label'] == label]
        best = np.asarray([r['best'] for r in sel])
        mean = np.asarray([np.mean(r['energies']) for r in sel])
        diff = np.asarray([r['best'] - ref[r['goal_index']] for r in sel
                           if r['goal_index'] in ref])
        rows.append({'label': label, 'data': sel[0]['data'], 'cutoff': sel[0]['cutoff'],
                     'n': len(sel), 'best': [float(best.mean()), float(best.std())],
                     'mean': [float(mean.mean()), float(mean.std())],
                     'vs_matching_all': ([float(diff.mean()),
                                          float(diff.std(ddof=1) / np.sqrt(len(diff)))]
                                         if len(diff) > 1 else None)})
    return rows


def table(rows: list[dict], samples: int | None = None) -> str:
    """Markdown table of :func:`summarise`'s rows."""
    n = f' of {samples}' if samples else ''
    lines = [f'| data | cost cutoff | n | best{n} | mean sample energy | best - matching '
             'uncut (paired) |', '| --- | ---: | ---: | ---: | ---: | ---: |']
    for r in rows:
        d = r['vs_matching_all']
        lines.append(f"| {r['data']} | {r['cutoff']:g} | {r['n']} | {r['best'][0]:.3f} +- "
                     f"{r['best'][1]:.3f} | {r['mean'][0]:.3f} +- {r['mean'][1]:.3f} | "
                     + (f'{d[0]:+.3f} +- {d[1]:.3f}' if d else '-') + ' |')
    return '\n'.join(lines)


def plot(rows: list[dict], path: Path) -> Path:
    """PNG: best and mean sample energy against the cost cutoff, one line per data choice."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, title in ((axes[0], 'best', 'best of the batch'),
                           (axes[1], 'mean', 'mean sample energy')):
        for data in DATA_CHOICES:
            sel = sorted((r for r in rows if r['data'] == data), key=lambda r: -r['cutoff'])
            if not sel:
                continue
            x = [r['cutoff'] for r in sel]
            m = np.asarray([r[key][0] for r in sel])
            sd = np.asarray([r[key][1] for r in sel])
            ax.errorbar(x, m, yerr=sd, marker='o', capsize=3, label=data)
        ax.set_xscale('log')
        ax.invert_xaxis()
        ax.set_xlabel('cost-percentile cutoff of the training data (1 = all)')
        ax.set_ylabel('ground-truth energy (lower is better)')
        ax.set_title(f'held-out Contain goals: {title}', fontsize=10)
        ax.grid(alpha=0.3, which='both')
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def save(runs: list[dict], out: Path) -> dict[str, Path]:
    """Write ``data_quality.{json,md,png}`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    rows = summarise(runs)
    samples = runs[0]['samples'] if runs else None
    (out / 'data_quality.md').write_text(table(rows, samples) + '\n')
    (out / 'data_quality.json').write_text(json.dumps({'summary': rows, 'runs': runs},
                                                      indent=1))
    return {'json': out / 'data_quality.json', 'md': out / 'data_quality.md',
            'png': plot(rows, out / 'data_quality.png')}
