"""Make a process able to import ``diffdesign_msgs`` before rclpy starts.

On a full ROS 2 install, ``source install/setup.bash`` does this and nothing here acts. In
the project's pip-only environment (ROS 2 wheels in ``.venv``, the interface package built by
``make interfaces`` into ``install/``), the executables call :func:`ensure_ros_environment`
first: if ``diffdesign_msgs`` cannot be imported it finds the install tree, adds it to
``PYTHONPATH``, ``LD_LIBRARY_PATH`` and ``AMENT_PREFIX_PATH`` and re-executes the process
once. The dynamic loader reads ``LD_LIBRARY_PATH`` only at process start, and the rmw loads
the package's typesupport libraries by bare name, so setting it later would not work.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

_GUARD = '_DIFFDESIGN_ROS_ENV_REEXEC'
PKG = 'diffdesign_msgs'
_NO_REEXEC: dict[int, str] = {}  # id(owner) -> why this process must not re-execute now


def forbid_reexec(owner: object, reason: str) -> None:
    """Make :func:`ensure_ros_environment` raise instead of re-executing, until allowed."""
    _NO_REEXEC[id(owner)] = reason


def allow_reexec(owner: object) -> None:
    """Undo :func:`forbid_reexec` for ``owner``."""
    _NO_REEXEC.pop(id(owner), None)


def install_candidates() -> list[Path]:
    """Where the interface package may be installed: ``$DIFFDESIGN_ROS_INSTALL``, ``install/``."""
    out = []
    if os.environ.get('DIFFDESIGN_ROS_INSTALL'):
        out.append(Path(os.environ['DIFFDESIGN_ROS_INSTALL']))
    out.append(Path(__file__).resolve().parents[2] / 'install')  # source checkout
    return out


def _prepend(env: dict, key: str, value: str) -> None:
    parts = [p for p in env.get(key, '').split(os.pathsep) if p and p != value]
    env[key] = os.pathsep.join([value, *parts])


def ensure_ros_environment() -> None:
    """Return if ``diffdesign_msgs`` imports; otherwise re-execute with the install tree.

    Raises RuntimeError (naming the places it looked and the command that builds the package)
    if the package is not found, if the re-executed process still cannot import it, or if a
    re-execution is forbidden now (:func:`forbid_reexec`, e.g. while this process runs a
    NodeGraph). Never call it where re-executing is wrong (inside pytest, a library host).
    """
    try:
        importlib.import_module(f'{PKG}.msg')
        return
    except ImportError as exc:
        error = exc
    if _NO_REEXEC:
        raise RuntimeError(f'{PKG} is not importable here and this process cannot re-execute '
                           f'itself now ({"; ".join(_NO_REEXEC.values())}): call '
                           'ensure_ros_environment() first')
    if os.environ.get(_GUARD):
        raise RuntimeError(f'{PKG} still not importable after setting up the environment '
                           f'from {os.environ[_GUARD]}: {error}')
    for install in install_candidates():
        prefix = install / PKG
        site = prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' / \
            'site-packages'
        if not (site / PKG).is_dir():
            continue
        env = dict(os.environ)
        _prepend(env, 'PYTHONPATH', str(site))
        _prepend(env, 'LD_LIBRARY_PATH', str(prefix / 'lib'))
        _prepend(env, 'AMENT_PREFIX_PATH', str(prefix))
        env[_GUARD] = str(prefix)
        argv = [sys.executable, *sys.orig_argv[1:]]
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, argv, env)
    raise RuntimeError(
        f'cannot import {PKG} ({error}); looked for an install tree in '
        f'{", ".join(str(p) for p in install_candidates())}. Build it with `make interfaces` '
        '(pip-only machines) or `colcon build` and `source install/setup.bash` (full ROS 2)')
