"""Fixtures shared by the test modules, and a guard for the pytest process itself."""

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
