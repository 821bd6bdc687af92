"""Claims on campaign runs: atomic, released on every exit, stale ones taken over."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from diffdesign_ros.optim.claims import claim, claim_path, holder


def _write(path, host, pid):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({'host': host, 'pid': pid}))


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, '-c', 'pass'])
    proc.wait()
    return proc.pid


def test_claim_is_held_during_the_block_and_released_after_it(tmp_path):
    path = claim_path(tmp_path, 'run-a')
    with claim(path) as owner:
        assert owner is None
        assert holder(path) == {'host': socket.gethostname(), 'pid': os.getpid()}
        with claim(path) as second:  # the same run cannot be claimed twice
            assert second == {'host': socket.gethostname(), 'pid': os.getpid()}
        assert path.is_file()  # the refused claim did not remove the held one
    assert not path.exists() and not path.parent.exists()  # nothing left behind
    with pytest.raises(RuntimeError, match='run died'), claim(path):
        raise RuntimeError('run died')
    assert not path.exists()


def test_live_foreign_and_unreadable_claims_are_respected(tmp_path):
    path = claim_path(tmp_path, 'run-b')
    for host, pid in ((socket.gethostname(), os.getppid()), ('another-host', 1)):
        _write(path, host, pid)
        with claim(path) as owner:
            assert owner == {'host': host, 'pid': pid}
        assert json.loads(path.read_text()) == {'host': host, 'pid': pid}  # untouched
    path.write_text('')  # being written by its owner this instant
    with claim(path) as owner:
        assert owner == {'host': '?', 'pid': -1}
    assert path.read_text() == ''


def test_the_claim_of_a_dead_process_is_taken_over(tmp_path):
    path = claim_path(tmp_path, 'run-c')
    _write(path, socket.gethostname(), _dead_pid())
    assert holder(path) is None
    with claim(path) as owner:
        assert owner is None
        assert holder(path)['pid'] == os.getpid()
    assert not path.exists()
