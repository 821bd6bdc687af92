"""Fixtures shared by the test modules."""

from pathlib import Path

import pytest
from rosutil import build_interfaces


@pytest.fixture(scope='session')
def install_prefix() -> Path:
    """Build diffdesign_msgs (`make interfaces`, once per session); return its prefix."""
    return build_interfaces()
