"""Claims on the runs of a shared campaign directory: no two processes run the same run.

A campaign split over processes (``baselines --goals``, or two ``dataset generate`` calls on
one ``--out``) shares one directory of results. Without a claim, a second process that reaches
a run the first is still doing takes that run's bag for the remains of a crash, moves it aside
and runs it again.

A claim is the file ``<dir>/.claims/<run id>`` under an exclusive ``flock`` held by the process
running that run; the file names the owner's host and process id, for messages only. The lock
is the operating system's, so it ends with its process however that ends (a ``kill -9``
included): a claim file whose lock is free is no claim, and is taken over. The owner removes
the file when its run ends normally or with an exception. Across machines this works where
the shared file system carries ``flock`` (local disks, NFSv4).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
from contextlib import contextmanager
from pathlib import Path

CLAIMS_DIR = '.claims'
UNKNOWN_OWNER = {'host': '?', 'pid': -1}


def claim_path(directory: str | Path, run_id: str) -> Path:
    """Return the claim file of ``run_id`` in a campaign ``directory``."""
    return Path(directory) / CLAIMS_DIR / run_id


def busy_label(run_id: str, owner: dict) -> str:
    """Name a run another process holds, for summaries: ``'<run id> (<host> pid <pid>)'``."""
    return f'{run_id} ({owner["host"]} pid {owner["pid"]})'


def _owner(path: Path) -> dict:
    """Read the ``{'host', 'pid'}`` a claim file names (unknown if it cannot be read yet)."""
    try:
        owner = json.loads(path.read_text())
        return {'host': str(owner['host']), 'pid': int(owner['pid'])}
    except (OSError, ValueError, KeyError, TypeError):  # being written this instant
        return dict(UNKNOWN_OWNER)


def holder(path: str | Path) -> dict | None:
    """Return the owner ``{'host', 'pid'}`` of a claim held now, or None if none is held."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _owner(path)
    finally:
        os.close(fd)  # also releases the shared lock, if it was taken
    return None


def _lock(path: Path) -> int | None:
    """Open and exclusively lock the claim file at ``path``; its fd, or None if it is held."""
    while True:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        except FileNotFoundError:  # the last owner removed the folder just now
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        if _is_file_at(fd, path):
            return fd
        os.close(fd)  # its owner released and removed it between our open and our lock


def _is_file_at(fd: int, path: Path) -> bool:
    """Whether the open file ``fd`` is still the file at ``path`` (not removed or replaced)."""
    try:
        return os.fstat(fd).st_ino == os.stat(path).st_ino
    except FileNotFoundError:
        return False


@contextmanager
def claim(path: str | Path):
    """Hold the claim ``path`` for the duration of a ``with`` block.

    Yields None when the claim is this process's, or the owner ``{'host', 'pid'}`` of a claim
    another process holds (then nothing is held, and the caller should skip the run). The
    claim is released and its file removed on leaving the block, also on an exception.
    """
    path = Path(path)
    fd = _lock(path)
    if fd is None:
        yield _owner(path)
        return
    try:
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({'host': socket.gethostname(), 'pid': os.getpid()}).encode())
        yield None
    finally:
        if _is_file_at(fd, path):  # still ours: a file put there by hand is left alone
            path.unlink()
        os.close(fd)
        try:  # no empty folder is left behind in a campaign directory
            path.parent.rmdir()
        except OSError:
            pass
