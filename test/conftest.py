"""Fixtures shared by the test modules, and a guard for the pytest process itself."""

from dataclasses import replace
from pathlib import Path

import pytest
from rosutil import build_interfaces

from diffdesign_ros.nodes import rosenv

# The pytest process must never re-execute itself (rosenv.ensure_ros_environment): the new
# process would inherit pytest's captured stdout/stderr, run in the void and exit 0. ROS code
# runs in child processes; in this process such a call raises instead.
rosenv.forbid_reexec(pytest, 'inside pytest (run ROS code in a child process)')


@pytest.fixture(scope='session')
def install_prefix() -> Path:
    """Build diffdesign_msgs (`make interfaces`, once per session); return its prefix."""
    return build_interfaces()


@pytest.fixture(scope='session')
def short_contain():
    """Contain cut to 20 frames, two random designs and their ground-truth rollout (frames)."""
    from diffdesign_ros.physics import GroundTruthSimulator, load_task  # noqa: PLC0415

    task = load_task('contain')
    task = replace(task, sim=replace(task.sim, frames=20))
    designs = task.random_design(2, seed=4)  # its water meets the tool by frame 10
    return task, designs, GroundTruthSimulator().rollout(task, designs, return_frames=True)


def two_mode_dataset(task, n=600, seed=0):
    """Designs at two clusters in unit space (+0.6 and -0.6 on every parameter)."""
    import numpy as np  # noqa: PLC0415

    from diffdesign_ros.bags.dataset import Dataset  # noqa: PLC0415
    from diffdesign_ros.diffusion.normalize import DesignScaler  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    sc = DesignScaler.of(task)
    sign = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    u = sign[:, None] * 0.6 + 0.05 * rng.standard_normal((n, task.design_dim))
    goals = np.tile(np.asarray(task.goal), (n, 1))
    goals[: n // 2] += [0.02, 0.01]  # two goal groups (one for validation)
    return Dataset(designs=sc.from_unit(u), energies=-np.abs(sign), percentiles=rng.random(n),
                   task_index=np.zeros(n, np.int64), goals=goals,
                   run_index=np.zeros(n, np.int64), iteration=np.zeros(n, np.int64),
                   task_names=[task.name], runs=[{'bag': 'x', 'run_id': 'x', 'method': 'cem'}])


@pytest.fixture(scope='session')
def two_mode_prior(tmp_path_factory):
    """Train a small prior on two clusters of Contain designs (c near (0.5, 0.2))."""
    import torch  # noqa: PLC0415

    from diffdesign_ros.diffusion.train import PriorTrainConfig, train_prior  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    task = load_task('contain')
    cfg = PriorTrainConfig(steps=800, batch=128, lr=3e-3, hidden=48, layers=2, embed=16,
                           ema=0.98, val_goals=1, val_every=200)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    prior = train_prior(two_mode_dataset(task), cfg, tmp_path_factory.mktemp('run'),
                        progress=False)
    torch.set_num_threads(threads)
    return task, prior


@pytest.fixture(scope='session')
def two_mode_prior_file(two_mode_prior, tmp_path_factory):
    """Write the two-mode prior to a file (the ``weights`` option of the diffusion methods)."""
    return two_mode_prior[1].save(tmp_path_factory.mktemp('prior') / 'prior_contain.pt')


@pytest.fixture(scope='session')
def top5_prior_file(two_mode_prior, tmp_path_factory):
    """Write the two-mode prior as if trained on the best 5 % of designs (percentiles <= 0.05)."""
    from diffdesign_ros.diffusion.prior import Prior  # noqa: PLC0415

    prior = two_mode_prior[1]
    narrow = Prior.from_state({**prior.state(),
                               'meta': {**prior.meta, 'percentile_range': [0.0, 0.05]}})
    return narrow.save(tmp_path_factory.mktemp('top5') / 'prior_contain.pt')
