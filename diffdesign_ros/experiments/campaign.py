"""Dataset campaign: many optimisation runs from flat tools, each recorded to its own bag.

The paper trains its prior on optimisation trajectories of Adam and CEM started from flat
tools for many task parameters c, of mixed quality. :func:`run_campaign` plans the runs
(tasks x task parameters c x methods x seeds), gives each a deterministic run id and bag
directory, and runs the missing ones in process with the same run loop and recorder as the
design server. It is resumable: a run whose bag is complete is skipped (a complete bag of
another goal, backend, budget, method, seed or options under the same name is an error); a
run whose bag is incomplete (the campaign was killed) is moved aside to ``<out>/.partial/``
and run again.
Processes that share one ``out`` split its runs: each run is claimed while it runs
(:mod:`diffdesign_ros.experiments.claims`), and a run claimed by another live process is skipped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from diffdesign_ros.bags import BagError, RunRecorder, move_aside, read_run
from diffdesign_ros.experiments.claims import busy_label, claim, claim_path
from diffdesign_ros.experiments.in_process import evaluators, require_gradients
from diffdesign_ros.optim.methods import flat_start
from diffdesign_ros.optim.run import RunResult, RunSpec, parse_options_json, run_optimization
from diffdesign_ros.physics.tasks import load_task


@dataclass(frozen=True)
class CampaignConfig:
    """What to run.

    Attributes:
        tasks: task names.
        methods: optimisers (each needs a recorder-compatible method of ``METHODS``).
        goals_per_task: task parameters c per task that has one, drawn uniformly from its
            in-distribution ``goal_range`` under ``seed`` (tasks without c get one run set).
        seeds_per_goal: runs per (task, c, method), seeds ``first_seed`` ..
            ``first_seed + n - 1``.
        first_seed: the first run seed (a campaign on a task without c whose runs must not
            repeat an evaluation's seeds 0..n-1 starts elsewhere).
        budget: simulator calls per run.
        backend: simulator backend (``ground_truth`` or ``learned``).
        options: method options by method name (``init``, where a method has it, defaults
            to ``'flat'``).
        seed: seed of the draw of c (and of the scenes).
        scenes: with ``scenes > 0``, the runs are on that many generated scenes of the scene
            family ``family`` (:mod:`diffdesign_ros.physics.scenes`) drawn under ``seed``,
            sent and recorded as definitions, instead of on ``tasks``.
        family: the scene family of ``scenes`` (``chain16``, or ``chain16_shift``: the same
            scenes with the tool shift on).
        definitions: definition texts of tasks of one's own (``--task-file``), run as the
            generated scenes are, beside ``tasks`` (drawn goals c where a definition has a
            goal range).
        goal_box: ``((x_lo, x_hi), (y_lo, y_hi))``: draw the goals c from this box instead of
            each task's whole goal range (a campaign aimed at a region where a prior is weak);
            it must lie inside the goal range of every task that has one.

    """

    tasks: tuple[str, ...] = ('contain', 'contain_shift')
    methods: tuple[str, ...] = ('cem',)
    goals_per_task: int = 8
    seeds_per_goal: int = 1
    first_seed: int = 0
    budget: int = 64
    backend: str = 'ground_truth'
    options: dict = field(default_factory=lambda: {'cem': {'population': 16}})
    seed: int = 0
    scenes: int = 0
    family: str = 'chain16'
    definitions: tuple[str, ...] = ()
    goal_box: tuple[tuple[float, float], tuple[float, float]] | None = None

    def validate(self) -> None:
        """Raise ValueError for an unusable configuration."""
        if not (self.tasks or self.definitions or self.scenes) or not self.methods:
            raise ValueError('a campaign needs at least one task and one method')
        if self.goals_per_task < 1 or self.seeds_per_goal < 1:
            raise ValueError('goals_per_task and seeds_per_goal must be >= 1')
        if self.scenes < 0:
            raise ValueError(f'scenes must be >= 0, got {self.scenes}')
        if self.first_seed < 0:
            raise ValueError(f'first_seed must be >= 0, got {self.first_seed}')
        from diffdesign_ros.physics.scenes import family_of  # noqa: PLC0415

        family_of(self.family)  # ValueError naming the known families
        if self.goal_box is not None:
            try:
                box = np.asarray(self.goal_box, dtype=float)
            except (TypeError, ValueError):  # ragged or not numbers
                box = np.zeros(0)
            if box.shape != (2, 2) or not np.isfinite(box).all() or (box[:, 0] >= box[:, 1]).any():
                raise ValueError('goal_box must be ((x_lo, x_hi), (y_lo, y_hi)) with finite '
                                 f'lo < hi, got {self.goal_box}')
            if self.scenes:
                raise ValueError('goal_box draws goals c of tasks; generated scenes have none')


@dataclass(frozen=True)
class PlannedRun:
    """One run of the campaign: its id and spec."""

    run_id: str
    spec: RunSpec


def plan_campaign(cfg: CampaignConfig) -> list[PlannedRun]:
    """Expand the configuration into runs with deterministic ids (same config = same plan)."""
    cfg.validate()
    if cfg.scenes:
        return _plan_scenes(cfg)
    from diffdesign_ros.physics.definitions import task_from_definition  # noqa: PLC0415

    rng = np.random.default_rng(cfg.seed)
    plan = []
    defined = {t.name: (t, d) for d in cfg.definitions for t in [task_from_definition(d)]}
    for task_name in (*cfg.tasks, *defined):
        task, definition = defined.get(task_name, (None, ''))
        task = task or load_task(task_name)
        if task.goal_range is not None:
            goals = [(round(x, 6), round(y, 6)) for x, y in
                     task.draw_goals(cfg.goals_per_task, rng, cfg.goal_box)]
        else:
            goals = [None]
        for gi, goal in enumerate(goals):
            plan += _method_runs(cfg, f'{task_name}-c{gi:03d}', task_name, goal, definition)
    return plan


def _plan_scenes(cfg: CampaignConfig) -> list[PlannedRun]:
    from diffdesign_ros.physics.definitions import task_to_definition  # noqa: PLC0415
    from diffdesign_ros.physics.scenes import draw_scenes, family_of  # noqa: PLC0415

    return [run for scene in draw_scenes(cfg.scenes, cfg.seed, family_of(cfg.family)) for run in
            _method_runs(cfg, scene.name, scene.name, None, task_to_definition(scene))]


def _method_runs(cfg: CampaignConfig, prefix: str, task: str, goal,
                 definition: str) -> list[PlannedRun]:
    """Plan one task and goal c: every method, every seed, ids ``<prefix>-<m>-s<s>``."""
    return [PlannedRun(f'{prefix}-{method}-s{s}', RunSpec(
                task=task, goal=goal, backend=cfg.backend, method=method, budget=cfg.budget,
                seed=s, options=flat_start(method, cfg.options.get(method)),
                definition=definition))
            for method in cfg.methods
            for s in range(cfg.first_seed, cfg.first_seed + cfg.seeds_per_goal)]


def _status(bag: Path, spec: RunSpec) -> str:
    """``'missing'``, ``'complete'`` or ``'partial'`` (exists but no result / unreadable).

    Raises ValueError for a complete bag of another run (other goal, backend, method, budget,
    seed or options): reusing it would put that run into the dataset under this plan's name.
    """
    if not bag.exists():
        return 'missing'
    try:
        log = read_run(bag)
    except BagError:
        return 'partial'
    if not log.complete:
        return 'partial'
    recorded = {'goal': [round(g, 6) for g in log.goal], 'backend': log.backend,
                'method': log.method, 'budget': log.budget, 'seed': log.seed,
                'options': parse_options_json(log.options_json), 'definition': log.definition}
    planned = {'goal': [round(g, 6) for g in spec.goal or ()], 'backend': spec.backend,
               'method': spec.method, 'budget': spec.budget, 'seed': spec.seed,
               'options': json.loads(json.dumps(spec.options)), 'definition': spec.definition}
    differ = [k for k in planned if recorded[k] != planned[k]]
    if differ:
        raise ValueError(f'{bag} is a complete run with another {", ".join(differ)} '
                         f'(recorded {[recorded[k] for k in differ]}, planned '
                         f'{[planned[k] for k in differ]}); use another --out or remove it')
    return 'complete'


def run_campaign(cfg: CampaignConfig, out_dir: str | Path, *, progress: bool = True,
                 simulator=None) -> dict:
    """Run every planned run whose bag is not complete; return a summary.

    A run another live process has claimed is skipped and named under ``busy``.

    ``simulator`` overrides the backend (an object with ``energy(task, designs)``); by default
    ``diffdesign_ros.backends.make_simulator(cfg.backend)``.
    """
    from diffdesign_ros.backends import make_simulator  # noqa: PLC0415

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plan = plan_campaign(cfg)
    sim = simulator or make_simulator(cfg.backend)
    require_gradients(cfg.methods, sim, cfg.backend)
    summary = {'planned': len(plan), 'skipped_complete': 0, 'moved_partial': 0, 'ran': 0,
               'failed': 0, 'busy': [], 'bags': []}
    runs = plan
    if progress:
        from tqdm import tqdm  # noqa: PLC0415

        runs = tqdm(plan, desc='campaign', unit='run')
    for item in runs:
        with claim(claim_path(out, item.run_id)) as owner:
            if owner is not None:  # another process on this --out is running it
                summary['busy'].append(busy_label(item.run_id, owner))
                continue
            result = _run_planned(item, out / item.run_id, sim, summary)
        if progress and result is not None:
            runs.set_postfix(run=item.run_id, best=f'{result.best_energy:.4f}')
    return summary


def _run_planned(item: PlannedRun, bag: Path, sim, summary: dict) -> RunResult | None:
    """Run one claimed run unless its bag is complete (then None); count it in ``summary``."""
    status = _status(bag, item.spec)
    if status == 'complete':
        summary['skipped_complete'] += 1
        summary['bags'].append(str(bag))
        return None
    if status == 'partial':
        move_aside(bag)
        summary['moved_partial'] += 1
    task = item.spec.resolve()
    evaluate, evaluate_grad = evaluators(sim, task)
    result: RunResult = run_optimization(
        item.spec, task, evaluate, run_id=item.run_id, evaluate_grad=evaluate_grad,
        observers=(RunRecorder(bag, item.spec, item.run_id),))
    summary['ran'] += 1
    summary['failed'] += result.status != 'succeeded'
    summary['bags'].append(str(bag))
    return result
