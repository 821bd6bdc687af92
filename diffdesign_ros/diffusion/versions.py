"""Versioned prior weights: numbered files and a pointer that commits the newest.

:func:`write_version` / :func:`latest_version` keep numbered weights,
``<dir>/prior_<name>_v0003.pt``, and a pointer file ``<dir>/prior_<name>.latest`` naming the
newest. Both are written atomically (temporary file in the same folder, fsync, ``os.replace``,
fsync of the folder) and the pointer is written last: it is the commit. A process killed at
any instant leaves the pointer naming complete weights, and a reader (:func:`latest_version`)
checks the file's size and SHA-256 against the pointer, so it never sees a half-written file.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from diffdesign_ros.diffusion.prior import Prior, PriorError

#: Backends whose energies are the ground truth (the default of what is kept).

POINTER_FORMAT = 'diffdesign-prior-pointer-v1'
_VERSION = re.compile(r'^prior_(?P<name>.+)_v(?P<n>\d{4,})\.pt$')


@dataclass(frozen=True)
class PriorVersion:
    """One committed version of a prior's weights.

    Attributes:
        name: the prior's name (its task, ``prior_<name>_v0003.pt``).
        version: version number, from 1.
        path: the weights file.
        size: its size [bytes].
        sha256: its SHA-256 (hex).

    """

    name: str
    version: int
    path: Path
    size: int
    sha256: str

    def to_json(self) -> str:
        """JSON of the version (``path`` as a string): what the trainer publishes."""
        return json.dumps({**asdict(self), 'path': str(self.path)})


def version_path(weights_dir: str | Path, name: str, version: int) -> Path:
    """``<weights_dir>/prior_<name>_v<version:04d>.pt``."""
    return Path(weights_dir) / f'prior_{name}_v{int(version):04d}.pt'


def pointer_path(weights_dir: str | Path, name: str) -> Path:
    """``<weights_dir>/prior_<name>.latest``: JSON naming the newest committed version."""
    return Path(weights_dir) / f'prior_{name}.latest'


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write(path: Path, write) -> None:
    """``write(fh)`` into a temporary file beside ``path``, fsync, replace, fsync the folder.

    The temporary name (``.<name>.<pid>.tmp``) matches no version or pointer name, so no
    reader ever opens it.
    """
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    try:
        with open(tmp, 'wb') as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _versions_on_disk(weights_dir: Path, name: str) -> list[int]:
    out = []
    for p in weights_dir.glob(f'prior_{name}_v*.pt') if weights_dir.is_dir() else ():
        m = _VERSION.match(p.name)
        if m and m.group('name') == name:
            out.append(int(m.group('n')))
    return out


def write_version(weights_dir: str | Path, name: str, prior: Prior) -> PriorVersion:
    """Write ``prior`` as the next version of ``name`` and commit it (pointer last).

    The number is one past every version file and pointer on disk, so a version left
    uncommitted by a kill is never overwritten. Returns the committed version.
    """
    weights_dir = Path(weights_dir)
    weights_dir.mkdir(parents=True, exist_ok=True)
    current = latest_version(weights_dir, name)
    number = max([0, *_versions_on_disk(weights_dir, name),
                  current.version if current else 0]) + 1
    path = version_path(weights_dir, name, number)
    buf = io.BytesIO()
    torch.save(prior.state(), buf)
    data = buf.getvalue()
    _atomic_write(path, lambda fh: fh.write(data))
    version = PriorVersion(name, number, path, len(data), hashlib.sha256(data).hexdigest())
    pointer = {'format': POINTER_FORMAT, 'name': name, 'version': number, 'file': path.name,
               'size': version.size, 'sha256': version.sha256}
    _atomic_write(pointer_path(weights_dir, name),
                  lambda fh: fh.write(json.dumps(pointer).encode()))
    return version


def latest_version(weights_dir: str | Path, name: str, *,
                   verify: bool = True) -> PriorVersion | None:
    """Return the newest committed version of ``name`` in ``weights_dir`` (None: none yet).

    Reads the pointer file; with ``verify`` the weights file's size and SHA-256 must be the
    pointer's (PriorError otherwise: the folder was tampered with, not a half-written file,
    which the write order rules out).
    """
    ptr = pointer_path(weights_dir, name)
    try:
        blob = json.loads(ptr.read_bytes())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise PriorError(f'{ptr}: unreadable version pointer ({exc})') from None
    if not isinstance(blob, dict) or blob.get('format') != POINTER_FORMAT:
        raise PriorError(f'{ptr}: not a prior version pointer')
    path = Path(weights_dir) / blob['file']
    version = PriorVersion(name, int(blob['version']), path, int(blob['size']),
                           str(blob['sha256']))
    if verify:
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise PriorError(f'{ptr} names {path}, which cannot be read ({exc})') from None
        if len(data) != version.size or hashlib.sha256(data).hexdigest() != version.sha256:
            raise PriorError(f'{path} is not the file {ptr} committed (size or SHA-256)')
    return version


# ---------------------------------------------------------------------------- trainer
