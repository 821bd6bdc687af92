"""Cold start for a task with no prior: runs over the node graph, a prior, a served version.

``diffdesign bootstrap --task-file FILE`` sends ``runs`` optimisation goals of the task
(the strongest peer by default, CMA-ES from the flat tool; goals c drawn from the task's
``goal_range`` under ``goal_seed`` where it has one, else run seeds 0..runs-1) to the design
server, reads the bags its results name (the design server's host or a shared folder), trains
a task prior on them (:func:`~diffdesign_ros.diffusion.train.train_prior`, the scene key of
the definition kept, so the name serves only this scene) and writes it as the next version in
``prior_dir`` (:func:`~diffdesign_ros.diffusion.versions.write_version`). A design server
whose ``prior_dir`` is that folder serves it to the next diffusion goal of the task, with no
restart (it reads the newest version at each goal).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffdesign_ros.physics.tasks import Task


@dataclass(frozen=True)
class BootstrapConfig:
    """What a cold start spends.

    Attributes:
        runs: optimisation goals (each one bag).
        method: their optimiser; options: its options (``init`` flat where it has one).
        budget: simulator calls a goal.
        steps: training steps of the prior; hidden: its width.
        goal_seed: seed of the goals c drawn for a task that has a goal range.
        top_percentile, top_share: batches weighted toward each goal's best designs.

    """

    runs: int = 8
    method: str = 'cmaes'
    options: dict | None = None
    budget: int = 256
    steps: int = 4000
    hidden: int = 128
    goal_seed: int = 0
    top_percentile: float = 0.0025
    top_share: float = 0.35

    def validate(self) -> None:
        """Raise ValueError for a configuration that cannot run."""
        if self.runs < 1 or self.budget < 1 or self.steps < 1:
            raise ValueError('runs, budget and steps must be >= 1')


def bootstrap_goals(task: Task, cfg: BootstrapConfig) -> list[tuple[tuple | None, int]]:
    """``(goal c or None, seed)`` of every run: drawn goals, or seeds 0..runs-1."""
    if task.goal_range is None:
        return [(None, s) for s in range(cfg.runs)]
    rng = np.random.default_rng(cfg.goal_seed)
    return [(g, 0) for g in task.draw_goals(cfg.runs, rng)]


def bootstrap(task: Task, definition: str, prior_dir: str | Path, cfg: BootstrapConfig, *,
              optimize=None, progress: bool = True, run_dir: str | Path | None = None) -> dict:
    """Run the goals, train the prior, write the version; return what it cost.

    ``optimize``: the client call (default :func:`diffdesign_ros.nodes.client.optimize`).
    Raises RuntimeError if a goal fails or its bag cannot be read here.
    """
    import tempfile  # noqa: PLC0415

    from diffdesign_ros.bags import read_run  # noqa: PLC0415
    from diffdesign_ros.bags.dataset import dataset_from_runs  # noqa: PLC0415
    from diffdesign_ros.diffusion.train import PriorTrainConfig, train_prior  # noqa: PLC0415
    from diffdesign_ros.diffusion.versions import write_version  # noqa: PLC0415

    cfg.validate()
    if optimize is None:
        from diffdesign_ros.nodes.client import optimize  # noqa: PLC0415
    from diffdesign_ros.optim.methods import flat_start, get_method, parse_options  # noqa: PLC0415

    options = flat_start(cfg.method, cfg.options)
    parse_options(get_method(cfg.method), options)  # refused before the first goal
    goals = bootstrap_goals(task, cfg)
    logs, calls, start = [], 0, time.perf_counter()
    for i, (goal, seed) in enumerate(goals):
        res = optimize(task.name, cfg.method, cfg.budget, seed=seed, goal=goal,
                       options=options, definition=definition, progress=progress)
        if res['error_code'] != 0:
            raise RuntimeError(f'bootstrap run {i} failed: {res["error_msg"]}')
        path = Path(res['bag_path'])
        if not (path / 'metadata.yaml').is_file():
            raise RuntimeError(f'bag {path} of run {i} is not readable here: run bootstrap '
                               "on the design server's host (or share its bag_dir)")
        logs.append(read_run(path))
        calls += int(res['calls_used'])
    run_seconds = time.perf_counter() - start
    ds = dataset_from_runs(logs)
    n_goals = len({g for g, _ in goals})
    tcfg = PriorTrainConfig(steps=cfg.steps, hidden=cfg.hidden, val_goals=0,
                            val_every=max(1, cfg.steps // 4),
                            top_percentile=cfg.top_percentile, top_share=cfg.top_share)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        prior = train_prior(ds, tcfg, run_dir or tmp, progress=progress)
    train_seconds = time.perf_counter() - start
    version = write_version(prior_dir, task.name, prior)
    return {'task': task.name, 'runs': len(logs), 'goals': n_goals, 'calls': calls,
            'run_seconds': run_seconds, 'train_seconds': train_seconds,
            'examples': int(len(ds.designs)), 'version': version.version,
            'weights': str(version.path), 'bags': [str(log.path) for log in logs]}
