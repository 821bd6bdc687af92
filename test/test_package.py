"""Packaging: package.xml manifest and the install layout that `ros2 run` relies on."""

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from catkin_pkg.package import parse_package

ROOT = Path(__file__).resolve().parents[1]
PKG = 'diffdesign_ros'
EXEC_DEPENDS = {
    'diffdesign_msgs', 'rclpy', 'std_msgs', 'sensor_msgs', 'visualization_msgs', 'action_msgs',
    'python3-numpy', 'python3-yaml',
}
# What colcon needs to build an ament_python package: the manifest, the build script, the ament
# index marker, the Python package and the installed config.
PACKAGE_FILES = ['package.xml', 'setup.py', 'setup.cfg', 'resource', PKG, 'config', 'launch']
NODE_EXECUTABLES = ('simulator', 'evaluator', 'design_server', 'foxglove_bridge')


def test_manifest_parses_as_ament_python():
    pkg = parse_package(str(ROOT))
    assert pkg.name == PKG
    assert pkg.package_format == 3
    assert pkg.get_build_type() == 'ament_python'
    assert EXEC_DEPENDS <= {d.name for d in pkg.exec_depends}
    assert (ROOT / 'resource' / PKG).is_file()


def _tool(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    found = str(exe) if exe.exists() else shutil.which(name)
    if not found:
        pytest.fail(f'{name} not found: run `make setup` (requirements-dev.txt)')
    return found


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory) -> Path:
    """Build the package with `colcon build` into a temporary workspace; return its prefix."""
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / PKG
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.egg-info')
    for name in PACKAGE_FILES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        elif path.exists():
            shutil.copy2(path, src / name)
    env = {**os.environ, 'COLCON_HOME': str(ws / 'colcon_home')}
    cmd = [
        _tool('colcon'), '--log-base', str(ws / 'log'), 'build',
        '--base-paths', str(ws / 'src'),
        '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install'),
    ]
    proc = subprocess.run(cmd, cwd=ws, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout}{proc.stderr}'
    return ws / 'install' / PKG


def test_ros2_run_layout(colcon_install: Path):
    exe = colcon_install / 'lib' / PKG / 'diffdesign'
    assert exe.is_file()
    assert os.access(exe, os.X_OK)
    assert (colcon_install / 'share/ament_index/resource_index/packages' / PKG).is_file()
    assert (colcon_install / 'share' / PKG / 'package.xml').is_file()
    for cfg in sorted((ROOT / 'config').glob('*.yaml')):
        assert (colcon_install / 'share' / PKG / 'config' / cfg.name).is_file()
    assert (colcon_install / 'share' / PKG / 'launch' / 'diffdesign.launch.py').is_file()
    for name in NODE_EXECUTABLES:  # what `ros2 run diffdesign_ros <name>` executes
        exe = colcon_install / 'lib' / PKG / name
        assert exe.is_file() and os.access(exe, os.X_OK), name
        assert f"'console_scripts', '{name}'" in exe.read_text(), name


def _in_workspace(prefix: Path, command: str) -> subprocess.CompletedProcess:
    """Run a shell command with the workspace sourced, as a ROS user would."""
    setup = prefix.parent / 'local_setup.bash'
    script = f'source "{setup}" && {command}'
    return subprocess.run(
        ['bash', '-c', script], cwd=prefix, capture_output=True, text=True, timeout=120,
        env={k: v for k, v in os.environ.items() if k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH')},
    )


def test_installed_package_is_importable(colcon_install: Path):
    code = f'import {PKG}; print({PKG}.__file__)'
    proc = _in_workspace(colcon_install, f'"{sys.executable}" -c "{code}"')
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().startswith(str(colcon_install)), proc.stdout


def test_installed_executable_runs(colcon_install: Path):
    exe = colcon_install / 'lib' / PKG / 'diffdesign'
    proc = _in_workspace(colcon_install, f'"{exe}" --help')
    assert proc.returncode == 0, f'{proc.stdout}{proc.stderr}'


def test_installed_node_runs_and_stops_cleanly(colcon_install: Path, install_prefix: Path,
                                               tmp_path: Path):
    """`ros2 run diffdesign_ros design_server` as a full install runs it: both trees sourced.

    The node starts from lib/diffdesign_ros/, finds its shipped parameters through the ament
    index (share/diffdesign_ros/config/nodes.yaml), serves, and exits 0 on SIGINT.
    """
    from rosutil import INSTALL, dds_env, run_domain

    exe = colcon_install / 'lib' / PKG / 'design_server'
    script = (f'source "{INSTALL / "setup.bash"}" && '
              f'source "{colcon_install.parent / "local_setup.bash"}" && exec "{exe}"')
    env = dds_env(tmp_path, run_domain(2))
    proc = subprocess.Popen(['bash', '-c', script], cwd=tmp_path, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if 'design_server ready' in line:
            break
    assert any('design_server ready' in ln for ln in lines), ''.join(lines)
    assert f'bags in {tmp_path / "bags"}' in lines[-1]  # bag_dir from the shipped nodes.yaml
    proc.send_signal(signal.SIGINT)
    rest = proc.communicate(timeout=60)[0]
    assert proc.returncode == 0, ''.join(lines) + rest


def test_launch_file_starts_the_three_executables():
    """launch_ros is not on PyPI: check the file's structure without running it."""
    import ast

    tree = ast.parse((ROOT / 'launch' / 'diffdesign.launch.py').read_text())
    funcs = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in funcs
    names = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)}
    assert set(NODE_EXECUTABLES) <= names and 'nodes.yaml' in names
