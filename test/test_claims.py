"""Claims on campaign runs: exclusive, released on every exit, free once their owner is killed."""

from __future__ import annotations

import fcntl
import os
import signal
import socket
import subprocess
import sys
import textwrap

import pytest

from diffdesign_ros.experiments.claims import claim, claim_path, holder

ME = {'host': socket.gethostname(), 'pid': os.getpid()}


def test_claim_is_held_during_the_block_and_released_after_it(tmp_path):
    path = claim_path(tmp_path, 'run-a')
    assert holder(path) is None
    with claim(path) as owner:
        assert owner is None and holder(path) == ME
        with claim(path) as second:  # the same run cannot be claimed twice
            assert second == ME
        assert holder(path) == ME  # the refused claim did not release the held one
    assert holder(path) is None
    assert not path.exists() and not path.parent.exists()  # nothing left behind
    with pytest.raises(RuntimeError, match='run died'), claim(path):
        raise RuntimeError('run died')
    assert holder(path) is None and not path.exists()


def test_the_claim_of_a_killed_process_is_free(tmp_path):
    path = claim_path(tmp_path, 'run-b')
    code = textwrap.dedent(f"""
        import sys, time
        from diffdesign_ros.experiments.claims import claim
        with claim({str(path)!r}) as owner:
            print('held' if owner is None else 'refused', flush=True)
            time.sleep(600)
        """)
    proc = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == 'held'
        with claim(path) as owner:  # a live process holds it
            assert owner == {'host': socket.gethostname(), 'pid': proc.pid}
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert path.is_file()  # killed: its file stays, but no lock is held on it
    assert holder(path) is None
    with claim(path) as owner:
        assert owner is None and holder(path) == ME
    assert not path.exists()


def test_a_claim_being_written_is_held_and_a_replaced_file_is_not_removed(tmp_path):
    path = claim_path(tmp_path, 'run-c')
    path.parent.mkdir(parents=True)
    fd = os.open(path, os.O_CREAT | os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)  # locked, nothing written yet
    try:
        with claim(path) as owner:
            assert owner == {'host': '?', 'pid': -1}
    finally:
        os.close(fd)
    with claim(path) as owner:
        assert owner is None
        path.unlink()  # removed by hand while its run goes on, and claimed anew
        with claim(path) as other:
            assert other is None and holder(path) == ME
    assert not path.exists()  # the second released its own file
    with claim(path):
        path.unlink()
        path.write_text('a file put here by hand')
        inode = path.stat().st_ino
    assert path.stat().st_ino == inode  # the first owner did not remove what is not its own
