"""Two "hosts" on one machine: network namespaces joined by a veth pair (``ip netns``, root).

Each namespace has only its own loopback and one end of the veth pair (``10.201.N.1`` and
``10.201.N.2``), so processes in different namespaces reach each other only over the veth
pair, never over loopback: a graph split across them is a graph on two hosts, as far as DDS
can tell. Used by ``test/test_discovery_server.py`` and ``bench reliability --netns``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess


def _ip(*args: str) -> None:
    subprocess.run(['ip', *args], check=True, capture_output=True, text=True)


def available() -> bool:
    """Whether this process may make network namespaces (root and ``ip netns``)."""
    if os.geteuid() != 0 or shutil.which('ip') is None:
        return False
    probe = f'ddprobe{os.getpid()}'
    ok = subprocess.run(['ip', 'netns', 'add', probe], capture_output=True).returncode == 0
    subprocess.run(['ip', 'netns', 'del', probe], capture_output=True)
    return ok


def exec_prefix(ns: str) -> list[str]:
    """Command prefix that runs a command in namespace ``ns``."""
    return ['ip', 'netns', 'exec', ns]


@contextlib.contextmanager
def two_hosts(subnet: int):
    """Yield ``{'graph': (ns, ip), 'sims': (ns, ip)}`` on ``10.201.<subnet>.0/24``; clean up.

    Namespace and device names carry this process's id, so concurrent runs do not collide
    (give them different ``subnet`` values, 0-255, too).
    """
    if not 0 <= subnet <= 255:
        raise ValueError(f'subnet must be in [0, 255], got {subnet}')
    tag = os.getpid() % 100000
    a, b = f'ddg{tag}', f'dds{tag}'
    made = []
    try:
        for ns in (a, b):
            _ip('netns', 'add', ns)
            made.append(ns)
        _ip('link', 'add', f'vg{tag}', 'type', 'veth', 'peer', 'name', f'vs{tag}')
        for ns, dev, host in ((a, f'vg{tag}', 1), (b, f'vs{tag}', 2)):
            _ip('link', 'set', dev, 'netns', ns)
            _ip('-n', ns, 'addr', 'add', f'10.201.{subnet}.{host}/24', 'dev', dev)
            _ip('-n', ns, 'link', 'set', dev, 'up')
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
        yield {'graph': (a, f'10.201.{subnet}.1'), 'sims': (b, f'10.201.{subnet}.2')}
    finally:
        for ns in made:  # the veth pair goes with them
            subprocess.run(['ip', 'netns', 'del', ns], capture_output=True)
