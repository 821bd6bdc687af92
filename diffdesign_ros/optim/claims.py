"""Claims on the runs of a shared campaign directory: no two processes run the same run.

A campaign split over processes (``baselines --goals``, or two ``dataset generate`` calls on
one ``--out``) shares one directory of results. Without a claim, a second process that reaches
a run the first is still doing takes that run's bag for the remains of a crash, moves it aside
and runs it again. A claim is a file ``<dir>/.claims/<run id>`` made atomically
(``O_CREAT | O_EXCL``) that names the host and process id of its owner, and is removed when the
run ends, however it ends (with the ``.claims`` folder once it is empty).

A claim whose owner ran on this host and is gone (it was killed) is stale and taken
over. A claim from another host cannot be checked from here: it is respected until its run is
finished or the file is removed by hand. Taking over a stale claim is the one step that can
race (two processes that both found the same dead owner); a claim held by a live process is
never taken.
"""

from __future__ import annotations

import json
import os
import socket
from contextlib import contextmanager
from pathlib import Path

CLAIMS_DIR = '.claims'


def claim_path(directory: str | Path, run_id: str) -> Path:
    """Return the claim file of ``run_id`` in a campaign ``directory``."""
    return Path(directory) / CLAIMS_DIR / run_id


def _alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by another user
        return True
    return True


def holder(path: str | Path) -> dict | None:
    """Return the owner ``{'host', 'pid'}`` of a live claim, or None if there is none.

    A claim left by a dead process of this host counts as none. A claim that cannot be read
    (being written this instant, or damaged) counts as held, by ``{'host': '?', 'pid': -1}``.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        owner = json.loads(text)
        host, pid = str(owner['host']), int(owner['pid'])
    except (ValueError, KeyError, TypeError):
        return {'host': '?', 'pid': -1}
    if host == socket.gethostname() and not _alive(pid):
        return None
    return {'host': host, 'pid': pid}


def _create(path: Path) -> bool:
    """Create the claim file atomically with this process as owner; False if it exists."""
    while True:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            break
        except FileExistsError:
            return False
        except FileNotFoundError:  # the last claim's owner removed the folder just now
            continue
    with os.fdopen(fd, 'w') as f:
        json.dump({'host': socket.gethostname(), 'pid': os.getpid()}, f)
    return True


@contextmanager
def claim(path: str | Path):
    """Hold the claim ``path`` for the duration of a ``with`` block.

    Yields None when the claim is this process's, or the owner ``{'host', 'pid'}`` of the claim
    held by another live process (then nothing is held, and the caller should skip the run).
    The claim is removed on leaving the block, also on an exception.
    """
    path = Path(path)
    mine = _create(path)
    if not mine:
        owner = holder(path)
        if owner is not None:
            yield owner
            return
        path.unlink(missing_ok=True)  # stale: its owner is gone
        mine = _create(path)
        if not mine:  # another process took it over first
            yield holder(path) or {'host': '?', 'pid': -1}
            return
    try:
        yield None
    finally:
        path.unlink(missing_ok=True)
        try:  # no empty folder is left behind in a campaign directory
            path.parent.rmdir()
        except OSError:
            pass
