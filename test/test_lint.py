"""Static checks: ruff with the ament linters' conventions (flake8, pep257, 99 columns)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TARGETS = ['diffdesign_ros', 'test', 'bench', 'setup.py']


def _ruff() -> list[str]:
    exe = Path(sys.executable).with_name('ruff')
    if exe.exists():
        return [str(exe)]
    found = shutil.which('ruff')
    if found:
        return [found]
    return [sys.executable, '-m', 'ruff']


@pytest.mark.linter
def test_ruff():
    targets = [t for t in TARGETS if (ROOT / t).exists()]
    cmd = [*_ruff(), 'check', '--no-cache', '--output-format=concise', *targets]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f'ruff found problems:\n{proc.stdout}{proc.stderr}'
