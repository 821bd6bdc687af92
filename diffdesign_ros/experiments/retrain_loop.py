"""The closed design loop, measured: does the prior learn from its own runs.

Start from a prior trained on a small campaign (CEM and random search from the flat tool on a
few training goals c, seed 0), declared for the task's whole in-distribution range of c (where
the campaign did not reach, it extrapolates). Each round runs the diffusion method with the
newest prior on the held-out goals c of the efficiency study (seed 4242), records every run to
a bag as the design server does, then fine-tunes the prior on every bag so far (the
campaign's and all rounds'; :func:`~diffdesign_ros.diffusion.finetune.finetune_prior`, as the
prior_trainer node does) and commits the result as the next version
(:func:`~diffdesign_ros.diffusion.versions.write_version`). Per round it reports the best
ground-truth energy after 16, 32 and 64 calls and the calls each goal needed to reach a fixed
level: the best energy random search (batch 16, seed 0) reaches on that goal within the same
budget, measured once.

Resumable: the campaign skips complete bags, each finished run is a JSON record
(``<out>/round_<r>/runs/c<gi>.json``; its bag is next to it), and a version already committed
is not trained again, so a killed study loses at most the run or the round in progress.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from diffdesign_ros.bags.dataset import build_dataset
from diffdesign_ros.bags.recorder import RunRecorder
from diffdesign_ros.diffusion.finetune import FinetuneConfig, finetune_prior
from diffdesign_ros.diffusion.prior import Prior
from diffdesign_ros.diffusion.train import PriorTrainConfig, train_prior
from diffdesign_ros.diffusion.versions import (
    PriorVersion,
    latest_version,
    version_path,
    write_version,
)
from diffdesign_ros.experiments.campaign import CampaignConfig, run_campaign
from diffdesign_ros.experiments.efficiency import Curve, best_at, heldout_goals
from diffdesign_ros.experiments.in_process import evaluators
from diffdesign_ros.experiments.records import load_record, save_record
from diffdesign_ros.experiments.reports import save_figure
from diffdesign_ros.optim.run import RunSpec, new_run_id, run_optimization
from diffdesign_ros.physics.tasks import load_task

CHECKPOINTS = (16, 32, 64)


@dataclass(frozen=True)
class LoopConfig:
    """What the loop runs.

    Attributes:
        task: the task (its prior is retrained).
        rounds: priors evaluated: the base one, then ``rounds - 1`` retrained versions.
        goals: held-out goals c (the efficiency study's, seed 4242).
        budget: simulator calls of each run.
        method: the diffusion method (``diffusion_ps``: Algorithm 1; or ``diffusion``).
        options: its options, ``weights`` excepted (the round's version is used).
        campaign_goals: training goals c of the small campaign (CEM and random search, 64
            calls each, from the flat tool).
        base_steps: optimiser steps of the base prior's training.
        finetune_steps: optimiser steps of each retraining round.

    """

    task: str = 'contain'
    rounds: int = 4
    goals: int = 8
    budget: int = 64
    method: str = 'diffusion_ps'
    options: dict = field(default_factory=dict)
    campaign_goals: int = 6
    base_steps: int = 4000
    finetune_steps: int = 500

    def validate(self) -> None:
        """Raise ValueError for settings the loop cannot run."""
        if self.method not in ('diffusion', 'diffusion_ps'):
            raise ValueError(f'method must be diffusion or diffusion_ps, got {self.method!r}')
        if 'weights' in self.options:
            raise ValueError('options must not set weights: each round uses its own version')
        if min(self.rounds, self.goals, self.budget, self.campaign_goals) < 1:
            raise ValueError('rounds, goals, budget and campaign_goals must be >= 1')
        if min(self.base_steps, self.finetune_steps) < 1:
            raise ValueError('base_steps and finetune_steps must be >= 1')
        load_task(self.task)


def _curve(spec: RunSpec, task, simulator, bag: Path | None = None) -> dict:
    """Run ``spec`` in process (recorded to ``bag`` if given); best energy after each batch."""
    curve = Curve()
    evaluate, _ = evaluators(simulator, task)
    observers, run_id = (curve,), None
    if bag is not None:
        run_id = bag.name
        observers = (RunRecorder(bag, spec, run_id), curve)
    result = run_optimization(spec, task, evaluate, observers=observers, run_id=run_id)
    if result.status != 'succeeded':
        raise RuntimeError(f'run failed: {result.status}: {result.message}')
    return {'calls': curve.calls, 'best': curve.best}


def _version(cfg: LoopConfig, out: Path, r: int, progress: bool) -> PriorVersion:
    """Return version ``r + 1`` of the prior (1: the base prior), training it if needed.

    The base prior is trained on the campaign; version ``r + 1`` is version ``r`` fine-tuned
    on the campaign and rounds ``1 .. r`` (their bags).
    """
    weights = out / 'weights'
    have = _committed(weights, cfg.task, r + 1)
    if have is not None:
        return have
    bags = sorted(p for p in (out / 'campaign').iterdir() if (p / 'metadata.yaml').is_file())
    for k in range(1, r + 1):
        bags += sorted((out / f'round_{k}' / 'bags').iterdir())
    ds = build_dataset(bags)
    if r == 0:
        prior = train_prior(ds, PriorTrainConfig(steps=cfg.base_steps, val_goals=0,
                                                 val_every=cfg.base_steps),
                            out / 'train_base', progress=progress)
        # served over the task's whole in-distribution range of c from the start: where the
        # small campaign did not reach, the base prior extrapolates (what the rounds repair)
        prior = dataclasses.replace(prior, goal_low=np.full(2, -1.0),
                                    goal_high=np.full(2, 1.0))
    else:
        prior = finetune_prior(Prior.load(_committed(weights, cfg.task, r).path), ds,
                               FinetuneConfig(steps=cfg.finetune_steps, seed=r))
    made = write_version(weights, cfg.task, prior)
    if made.version != r + 1:
        raise ValueError(f'{weights}: wrote version {made.version} where round {r + 1} needs '
                         f'{r + 1} (another loop writes there?)')
    return made


def _committed(weights: Path, task: str, version: int) -> PriorVersion | None:
    """Version ``version`` of ``task``'s prior if committed (the pointer is at it or past it)."""
    latest = latest_version(weights, task)
    if latest is None or latest.version < version:
        return None
    path = version_path(weights, task, version)
    data = path.read_bytes()
    return PriorVersion(task, version, path, len(data), hashlib.sha256(data).hexdigest())


def _settings(spec: RunSpec, **more) -> dict:
    """Return a run record's settings as JSON reads them back (tuples become lists)."""
    return json.loads(json.dumps({'spec': asdict(spec), **more}))


def run_loop(cfg: LoopConfig, out: str | Path, *, simulator=None,
             progress: bool = True) -> dict:
    """Run (or resume) the loop; return its record (what :func:`save` writes)."""
    cfg.validate()
    out = Path(out)
    if simulator is None:
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        simulator = GroundTruthSimulator()
    camp = CampaignConfig(tasks=(cfg.task,), methods=('cem', 'random'),
                          goals_per_task=cfg.campaign_goals, budget=64,
                          options={'cem': {'population': 16}, 'random': {'batch': 16}})
    summary = run_campaign(camp, out / 'campaign', progress=progress, simulator=simulator)
    if summary['failed']:
        raise RuntimeError(f'campaign runs failed: {summary}')
    goals = heldout_goals(cfg.task, cfg.goals)
    reference = []
    for gi, goal in enumerate(goals):
        task = load_task(cfg.task, goal=goal)
        spec = RunSpec(task=cfg.task, goal=task.goal, backend='ground_truth', method='random',
                       budget=cfg.budget, seed=0, options={'batch': 16})
        path, settings = out / 'reference' / f'c{gi}.json', _settings(spec)
        run = load_record(path, settings)
        if run is None:
            run = _curve(spec, task, simulator)
            save_record(path, settings, run)
        reference.append(run['best'][-1])
    rounds = []
    for r in range(cfg.rounds):
        version = _version(cfg, out, r, progress)
        runs = []
        for gi, goal in enumerate(goals):
            task = load_task(cfg.task, goal=goal)
            options = {**cfg.options, 'weights': str(version.path)}
            spec = RunSpec(task=cfg.task, goal=task.goal, backend='ground_truth',
                           method=cfg.method, budget=cfg.budget, seed=100 * r + gi,
                           options=options)
            path = out / f'round_{r + 1}' / 'runs' / f'c{gi}.json'
            settings = _settings(spec, prior_sha256=version.sha256)
            run = load_record(path, settings)
            if run is None:
                bags = out / f'round_{r + 1}' / 'bags'
                for stale in bags.glob(f'c{gi}-*'):  # a run killed before its record
                    shutil.rmtree(stale)
                bag = bags / f'c{gi}-{new_run_id(cfg.method, cfg.task)}'
                run = _curve(spec, task, simulator, bag)
                save_record(path, settings, run)
            runs.append(run)
        rounds.append({'round': r + 1, 'prior_version': version.version,
                       'prior_sha256': version.sha256, 'runs': runs})
    return {'config': asdict(cfg), 'goals': [list(g) for g in goals],
            'reference': reference, 'rounds': rounds}


def report(out: str | Path) -> dict:
    """Rebuild the loop's record from its run records in ``out``, running nothing.

    The settings come from ``<out>/retrain_loop.json`` (written by :func:`save`), the curves
    from the records (``reference/``, ``round_<r>/runs/``); ValueError if one is missing.
    """
    out = Path(out)
    try:
        old = json.loads((out / 'retrain_loop.json').read_text())
        cfg, goals = old['config'], old['goals']
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f'{out}: no finished loop to report ({exc})') from None

    def curve(path: Path) -> dict:
        try:
            run = json.loads(path.read_text())['run']
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f'{path}: missing or unreadable run record ({exc})') from None
        return {'calls': run['calls'], 'best': run['best']}

    reference = [curve(out / 'reference' / f'c{gi}.json')['best'][-1]
                 for gi in range(len(goals))]
    rounds = [{**{k: v for k, v in rd.items() if k != 'runs'},
               'runs': [curve(out / f'round_{rd["round"]}' / 'runs' / f'c{gi}.json')
                        for gi in range(len(goals))]} for rd in old['rounds']]
    return {'config': cfg, 'goals': goals, 'reference': reference, 'rounds': rounds}


def calls_to_reach(run: dict, level: float) -> int | None:
    """Return the calls after which the run's best energy is <= ``level`` (None: never)."""
    hit = [c for c, b in zip(run['calls'], run['best'], strict=True) if b <= level + 1e-12]
    return hit[0] if hit else None


def summarise(record: dict) -> list[dict]:
    """Summarise each round: best energy at the checkpoints, calls to the reference level.

    Mean and std over goals of the best energy at each checkpoint; per goal the calls to its
    reference level (None: not within the budget), and how many goals reached it; the final
    best energy's difference from round 1's, paired by goal (mean, standard error).
    """
    rows = []
    for rd in record['rounds']:
        reach = [calls_to_reach(run, lvl)
                 for run, lvl in zip(rd['runs'], record['reference'], strict=True)]
        row = {'round': rd['round'], 'prior_version': rd['prior_version'],
               'calls_to_reference': reach,
               'reached': sum(c is not None for c in reach), 'goals': len(reach)}
        for c in CHECKPOINTS:
            vals = np.asarray([best_at(run, c) for run in rd['runs']])
            row[f'best@{c}'] = [float(np.nanmean(vals)), float(np.nanstd(vals))]
        got = [c for c in reach if c is not None]
        row['median_calls_reached'] = float(np.median(got)) if got else None
        # paired by goal against round 1: mean difference of the final best and its std error
        diff = np.asarray([run['best'][-1] - first['best'][-1] for run, first
                           in zip(rd['runs'], record['rounds'][0]['runs'], strict=True)])
        row['vs_round_1'] = [float(diff.mean()), float(diff.std(ddof=1) / np.sqrt(len(diff)))
                             if len(diff) > 1 else 0.0]
        rows.append(row)
    return rows


def save(record: dict, out: str | Path) -> dict[str, Path]:
    """Write ``retrain_loop.{json,md,png}`` into ``out``."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    out = Path(out)
    rows = summarise(record)
    cfg = record['config']
    lines = [f'{cfg["method"]} on {len(record["goals"])} held-out {cfg["task"]} goals, '
             f'{cfg["budget"]} calls a run; reference level per goal: random search\'s best in '
             f'{cfg["budget"]} calls (mean {np.mean(record["reference"]):.4f}).', '',
             '| round | prior version | ' + ' | '.join(f'best@{c}' for c in CHECKPOINTS)
             + ' | final - round 1 (paired) | reached | calls to reach (per goal) |',
             '| ---: | ---: | ' + ' | '.join('---:' for _ in CHECKPOINTS)
             + ' | ---: | ---: | --- |']
    for row in rows:
        cells = ' | '.join(f'{row[f"best@{c}"][0]:.4f} +- {row[f"best@{c}"][1]:.4f}'
                           for c in CHECKPOINTS)
        calls = ', '.join('-' if c is None else str(c) for c in row['calls_to_reference'])
        d, se = row['vs_round_1']
        lines.append(f'| {row["round"]} | {row["prior_version"]} | {cells} | '
                     f'{d:+.4f} +- {se:.4f} | {row["reached"]}/{row["goals"]} | {calls} |')
    md = out / 'retrain_loop.md'
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text('\n'.join(lines) + '\n')
    js = out / 'retrain_loop.json'
    js.write_text(json.dumps({**record, 'summary': rows}, indent=1))
    fig, ax = plt.subplots(figsize=(6, 4))
    for rd in record['rounds']:
        calls = rd['runs'][0]['calls']
        mean = np.mean([run['best'] for run in rd['runs']], axis=0)
        ax.plot(calls, mean, marker='.', label=f'round {rd["round"]} (v{rd["prior_version"]})')
    ax.axhline(np.mean(record['reference']), color='k', ls='--', lw=1,
               label='random search, same budget')
    ax.set_xlabel('simulator calls')
    ax.set_ylabel('best ground-truth energy (mean over goals)')
    ax.legend(fontsize=8)
    png = save_figure(fig, out / 'retrain_loop.png')
    return {'md': md, 'json': js, 'png': png}
