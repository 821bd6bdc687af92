"""Fast DDS Discovery Server: one process that every node of the graph finds the others through.

With ``ROS_DISCOVERY_SERVER=HOST:PORT`` in a node's environment, Fast DDS makes the node a
discovery *client* of that server instead of announcing itself by multicast: a graph spread
over hosts (or subnets without multicast) needs only the server's address. A plain client
learns only of the endpoints it matches, so it does not see the graph's other services; the
evaluator, which lists the graph's ``Simulate`` services to build its pool, must be a *super
client* (``ROS_SUPER_CLIENT=TRUE``): :func:`client_env` sets both.

:class:`DiscoveryServer` runs the server of the pinned wheels (``fast-discovery-server``,
which the wheels install without the library path it needs) in the foreground of a child
process; ``diffdesign discovery-server`` runs it until Ctrl-C. The server keeps no state worth
keeping: killed and started again, the clients announce themselves to it again, and
connections already made stay up.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

DEFAULT_PORT = 11811
#: Nodes that list the graph (get_service_names_and_types) and so must be super clients.
SUPER_CLIENTS = ('evaluator',)


def parse_address(text: str) -> tuple[str, int]:
    """``'HOST[:PORT]'`` -> ``(host, port)``; ValueError for anything else."""
    host, sep, port = text.strip().rpartition(':')
    if not sep:
        host, port = text.strip(), ''
    if not host or any(c in host for c in ';, '):
        raise ValueError(f'discovery server address must be HOST[:PORT], got {text!r}')
    try:
        number = int(port) if port else DEFAULT_PORT
    except ValueError:
        raise ValueError(f'discovery server port must be a number, got {port!r}') from None
    if not 1 <= number <= 65535:
        raise ValueError(f'discovery server port must be in [1, 65535], got {number}')
    return host, number


def client_env(env: dict[str, str], address: str, node: str) -> dict[str, str]:
    """``env`` of node ``node`` when it finds the graph only through the server at ``address``.

    Automatic discovery is switched off (``ROS_AUTOMATIC_DISCOVERY_RANGE`` removed, no static
    peers): nothing is found except through the server.
    """
    host, port = parse_address(address)
    out = {k: v for k, v in env.items()
           if k not in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS', 'ROS_SUPER_CLIENT')}
    out['ROS_DISCOVERY_SERVER'] = f'{host}:{port}'
    if node in SUPER_CLIENTS:
        out['ROS_SUPER_CLIENT'] = 'TRUE'
    return out


def server_binary() -> Path:
    """Return the ``fast-discovery-server`` of this environment; FileNotFoundError if absent."""
    found = shutil.which('fast-discovery-server', path=f'{Path(sys.executable).parent}'
                         f'{os.pathsep}{os.environ.get("PATH", "")}')
    if not found:
        raise FileNotFoundError('fast-discovery-server not found (the ros-fastdds wheel '
                                'installs it next to python; `make ros-setup`)')
    return Path(found)


def server_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """Environment that lets the wheels' server load its libraries (libfastdds, tinyxml2)."""
    import site  # noqa: PLC0415

    env = dict(os.environ if env is None else env)
    prefix = Path(sys.prefix)
    dirs = [str(prefix / 'lib')]
    for sp in site.getsitepackages():
        dirs += [str(p) for p in sorted(Path(sp).glob('ros_fastdds*.libs'))]
    env['LD_LIBRARY_PATH'] = os.pathsep.join([*dirs, *filter(None, [env.get(
        'LD_LIBRARY_PATH', '')])])
    return env


class DiscoveryServer:
    """A ``fast-discovery-server`` child listening on UDP ``host:port``.

    Args:
        address: ``HOST[:PORT]`` to listen on (an address of this host; port 11811 if
            omitted).
        prefix: command prefix (e.g. ``['ip', 'netns', 'exec', 'ns1']``).
        log: file the server's output goes to (default: this process's output).

    """

    def __init__(self, address: str, *, prefix: list[str] | None = None,
                 log: str | Path | None = None) -> None:
        """Configure (not start) the server."""
        self.host, self.port = parse_address(address)
        self.prefix = list(prefix or [])
        self.log = Path(log) if log else None
        self.proc: subprocess.Popen | None = None

    @property
    def address(self) -> str:
        """``HOST:PORT``, the value of ``ROS_DISCOVERY_SERVER`` for its clients."""
        return f'{self.host}:{self.port}'

    def command(self) -> list[str]:
        """Return the command line (index 42: run a server, as ``fastdds discovery`` does)."""
        return [*self.prefix, str(server_binary()), '42', '-l', self.host, '-p',
                str(self.port)]

    def start(self) -> DiscoveryServer:
        """Start the server (after :meth:`kill`: start it again)."""
        out = open(self.log, 'a') if self.log else None  # noqa: SIM115
        self.proc = subprocess.Popen(self.command(), stdout=out, stderr=subprocess.STDOUT,
                                     env=server_env(), start_new_session=True)
        return self

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` and wait for the server to exit."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout=30)

    def __enter__(self) -> DiscoveryServer:
        """Start on entering."""
        return self.start()

    def __exit__(self, *exc) -> None:
        """Stop on leaving."""
        self.kill(signal.SIGINT)
