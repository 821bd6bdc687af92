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
