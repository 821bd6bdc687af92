"""Shared by the ROS tests: the interface install tree and environments for ROS children.

The pytest process never imports rclpy (it may have started before the ROS wheels were
installed, and the loader reads LD_LIBRARY_PATH only at process start). ROS code runs in
child processes started the way a user starts a node; `diffdesign_ros.nodes.rosenv` (or
`source install/setup.bash`) gives them the interface package.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = 'diffdesign_msgs'
INSTALL = Path(os.environ.get('DIFFDESIGN_ROS_INSTALL', ROOT / 'install')).resolve()
ROS_ENV_DROP = (
    'PYTHONPATH', 'AMENT_PREFIX_PATH', 'CMAKE_PREFIX_PATH', 'COLCON_PREFIX_PATH',
    '_ROS_WHEELS_BOOTSTRAP_COMPLETE', 'ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS',
    '_DIFFDESIGN_ROS_ENV_REEXEC',
)


def build_interfaces() -> Path:
    """`make interfaces` (a no-op when the install tree is current); the package's prefix."""
    cmd = ['make', '--no-print-directory', 'interfaces', f'VENV={sys.prefix}',
           f'ROS_INSTALL={INSTALL}']
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, f'make interfaces failed:\n{proc.stdout[-6000:]}{proc.stderr}'
    prefix = INSTALL / PKG
    assert (prefix / 'share' / PKG / 'package.xml').is_file()
    assert (INSTALL / 'setup.bash').is_file()
    return prefix


def ros_child_env(tmp: Path, **extra: str) -> dict[str, str]:
    """Environment for a ROS child: no stale ROS paths, no bootstrap guard, logs under tmp."""
    env = {k: v for k, v in os.environ.items() if k not in ROS_ENV_DROP}
    env.update(ROS_LOG_DIR=str(tmp / 'ros_log'), ROS_HOME=str(tmp / 'ros_home'),
               RMW_IMPLEMENTATION='rmw_fastrtps_cpp', DIFFDESIGN_ROS_INSTALL=str(INSTALL),
               **extra)
    return env


def dds_env(tmp: Path, domain_id: int, **extra: str) -> dict[str, str]:
    """Make a ROS child environment on its own domain, discovery on this host only."""
    return ros_child_env(tmp, ROS_DOMAIN_ID=str(domain_id),
                         ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', **extra)


def run_domain(offset: int) -> int:
    """Pick a ROS_DOMAIN_ID for this test process: a block of 6 per pytest worker, + offset.

    Concurrent test runs on one host get different blocks from the pid of the run (of its
    controller under pytest-xdist); the workers of one run always get different blocks from
    their worker number (gw0 .. gw3). Domain ids stay below Fast DDS's limit of 232.
    """
    if not 0 <= offset < 6:
        raise ValueError(f'domain offset {offset} outside 0..5')
    worker = os.environ.get('PYTEST_XDIST_WORKER')
    index = int(worker.removeprefix('gw')) if worker else 0
    if not 0 <= index < 4:
        raise RuntimeError(f'at most 4 pytest workers share the domain table, got {worker}')
    run = os.getppid() if worker else os.getpid()
    return 2 + ((run % 9) * 4 + index) * 6 + offset
