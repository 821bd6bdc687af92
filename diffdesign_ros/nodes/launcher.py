"""Bring the three nodes up as separate processes and take them down cleanly.

``diffdesign up`` runs :class:`NodeGraph` until Ctrl-C (or SIGTERM): each node is its own
process (``python -m diffdesign_ros.nodes.<name>_node --ros-args --params-file ...``) with its
output prefixed by its name. On Ctrl-C every node gets SIGINT, finishes its work in flight
(runs stop after the current iteration; bags are closed) and exits; a node still alive after
``grace`` seconds is killed. If a node dies on its own, the others are stopped too and the
exit status says which one. Full ROS 2 installs can use ``launch/diffdesign.launch.py``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

NODES = ('simulator', 'evaluator', 'design_server')


def _kind(name: str) -> str:
    """Return the node kind of process ``name`` (pool members are simulators)."""
    return 'simulator' if name.startswith('simulator') else name


def pool_member(k: int) -> str:
    """Process name of the k-th simulator (1-based): ``simulator``, ``simulator_2``, ..."""
    return 'simulator' if k == 1 else f'simulator_{k}'


class NodeGraph:
    """The simulator, evaluator and design_server processes.

    Args:
        params_file: node parameters (default: the shipped ``config/nodes.yaml``).
        extra_ros_args: more ``--ros-args`` arguments for every node (``-p name:=value``).
        log_dir: if set, each node's output also goes to ``<log_dir>/<name>.log``.
        echo: print the nodes' output prefixed with their names.
        env: environment of the children (default: this process's).
        cwd: working directory of the children (relative bag_dir resolves against it).
        simulators: simulator processes; the k-th (k >= 2) runs in namespace
            ``/simulator_<k>`` (service ``/simulator_<k>/simulate``) and the evaluator
            spreads its batches over all of them.
        trainer: also run the ``prior_trainer`` node (it learns from the design server's
            runs and writes new prior versions); the design server's ``prior_dir`` is then
            the trainer's ``weights_dir`` (unless its own ``-p prior_dir:=...`` says otherwise),
            so each goal takes the newest version.
        foxglove: also run the ``foxglove_bridge`` node, a Foxglove WebSocket server on this
            port (0: any free port, which it logs) for the run topics and simulator states.
        discovery_server: ``HOST[:PORT]`` of a Fast DDS Discovery Server: every node finds
            the graph only through it (``nodes/discovery.py``; the evaluator as a super
            client, so that it sees the simulators' services).
        only: run only these kinds of node (``simulator``, ``evaluator``, ``design_server``,
            ``prior_trainer``, ``foxglove_bridge``), e.g. the simulators of one host.
        prefix: command prefix of every node (a launch prefix, e.g. ``['nice']`` or
            ``['ip', 'netns', 'exec', 'sims']``).

    """

    def __init__(self, params_file: str | Path | None = None, *,
                 extra_ros_args: dict[str, list[str]] | None = None,
                 log_dir: str | Path | None = None, echo: bool = True,
                 env: dict[str, str] | None = None, cwd: str | Path | None = None,
                 simulators: int = 1, trainer: bool = False,
                 foxglove: int | None = None, discovery_server: str | None = None,
                 only: tuple[str, ...] | list[str] | None = None,
                 prefix: list[str] | None = None) -> None:
        """Configure the graph; :meth:`start` starts it."""
        if simulators < 1:
            raise ValueError(f'simulators must be >= 1, got {simulators}')
        self.names = [pool_member(k) for k in range(1, simulators + 1)] + list(NODES[1:])
        if trainer:
            self.names.append('prior_trainer')
        if foxglove is not None:
            self.names.append('foxglove_bridge')
        if only is not None:
            kinds = (*NODES, 'prior_trainer', 'foxglove_bridge')
            unknown = sorted(set(only) - set(kinds))
            if unknown or not only:
                raise ValueError(f'only: unknown or no node kind(s) {unknown}; known: '
                                 f'{", ".join(kinds)}')
            self.names = [n for n in self.names if _kind(n) in only]
        if discovery_server is not None:
            from diffdesign_ros.nodes.discovery import parse_address  # noqa: PLC0415

            parse_address(discovery_server)  # a bad address fails here, not in every node
        self.discovery_server = discovery_server
        self.prefix = list(prefix or [])
        from diffdesign_ros.nodes.common import default_params_file  # noqa: PLC0415

        self.params_file = Path(params_file) if params_file else default_params_file()
        self.extra = dict(extra_ros_args or {})
        if trainer:  # first, so that the caller's own -p prior_dir wins
            self.extra['design_server'] = ['-p', f'prior_dir:={self.trainer_weights_dir()}',
                                           *self.extra.get('design_server', [])]
        if foxglove is not None:
            self.extra['foxglove_bridge'] = ['-p', f'port:={int(foxglove)}',
                                             *self.extra.get('foxglove_bridge', [])]
        self.log_dir = Path(log_dir) if log_dir else None
        self.echo = echo
        self.env = dict(os.environ if env is None else env)
        # The nodes get SIGTERM (a clean shutdown) if this launcher dies (nodes/common.py).
        self.env['DIFFDESIGN_DIE_WITH_PARENT'] = '1'
        self.cwd = cwd
        self.procs: dict[str, subprocess.Popen] = {}
        self._threads: list[threading.Thread] = []

    def trainer_weights_dir(self) -> str:
        """Return the prior_trainer's ``weights_dir``: its ``-p``, the params file's, 'priors'."""
        given = [a.split(':=', 1)[1] for a in self.extra.get('prior_trainer', [])
                 if a.startswith('weights_dir:=')]
        if given:
            return given[-1]
        import yaml  # noqa: PLC0415

        table = yaml.safe_load(self.params_file.read_text()) if self.params_file else {}
        for key in ('prior_trainer', '/prior_trainer', '/**/prior_trainer'):
            params = ((table or {}).get(key) or {}).get('ros__parameters') or {}
            if params.get('weights_dir'):
                return str(params['weights_dir'])
        return 'priors'

    def command(self, name: str) -> list[str]:
        """Return the command line of process ``name`` (a node, or a pool member)."""
        node = _kind(name)
        cmd = [*self.prefix, sys.executable, '-u', '-m', f'diffdesign_ros.nodes.{node}_node',
               '--ros-args']
        if self.params_file:
            cmd += ['--params-file', str(self.params_file)]
        if name != node:
            cmd += ['-r', f'__ns:=/{name}']
        return cmd + list(self.extra.get(node, []))

    def start(self) -> NodeGraph:
        """Start the three processes.

        The launcher itself needs no ROS. While the graph runs, this process must not
        re-execute itself (``ensure_ros_environment``): its nodes would be orphaned and a second
        graph started, so rosenv refuses to until :meth:`stop`. Callers that need rclpy too
        (``diffdesign optimize --up``) call ``ensure_ros_environment()`` before this.
        """
        from diffdesign_ros.nodes import rosenv  # noqa: PLC0415

        rosenv.forbid_reexec(self, 'a NodeGraph of this process is running')
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        for name in self.names:
            self._spawn(name)
        return self

    def env_of(self, name: str) -> dict[str, str]:
        """Return the environment of process ``name``."""
        if self.discovery_server is None:
            return self.env
        from diffdesign_ros.nodes.discovery import client_env  # noqa: PLC0415

        return client_env(self.env, self.discovery_server, _kind(name))

    def _spawn(self, name: str, mode: str = 'w') -> None:
        proc = subprocess.Popen(self.command(name), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, env=self.env_of(name), cwd=self.cwd,
                                start_new_session=True)
        self.procs[name] = proc
        t = threading.Thread(target=self._pump, args=(name, proc, mode), daemon=True)
        t.start()
        self._threads.append(t)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to process ``name`` and wait for it to exit (fault injection)."""
        proc = self.procs[name]
        proc.send_signal(sig)
        proc.wait(timeout=60)

    def restart(self, name: str) -> None:
        """Start process ``name`` again after it exited (its log is appended to)."""
        if self.procs[name].poll() is None:
            raise RuntimeError(f'{name} is still running')
        self._spawn(name, mode='a')

    def _pump(self, name: str, proc: subprocess.Popen, mode: str = 'w') -> None:
        log = open(self.log_dir / f'{name}.log', mode) if self.log_dir else None  # noqa: SIM115
        try:
            for raw in proc.stdout:
                line = raw.decode(errors='replace')
                if self.echo:
                    sys.stderr.write(f'[{name}] {line}')
                if log:
                    log.write(line)
                    log.flush()
        finally:
            if log:
                log.close()

    def dead(self) -> list[str]:
        """Names of nodes that have exited."""
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def stop(self, grace: float = 40.0) -> dict[str, int]:
        """SIGINT every node, wait up to ``grace`` s, kill the rest; return exit codes."""
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for t in self._threads:
            t.join(timeout=2.0)
        from diffdesign_ros.nodes import rosenv  # noqa: PLC0415

        rosenv.allow_reexec(self)
        return {n: p.returncode for n, p in self.procs.items()}

    def __enter__(self) -> NodeGraph:
        """Start on entering."""
        return self.start()

    def __exit__(self, *exc) -> None:
        """Stop on leaving."""
        self.stop()


def run_until_interrupted(graph: NodeGraph) -> int:
    """Run the graph until Ctrl-C / SIGTERM or a node dies; 0 on a clean Ctrl-C stop."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    graph.start()
    print(f'diffdesign: nodes up ({", ".join(graph.names)}); Ctrl-C stops them',
          file=sys.stderr)
    died: list[str] = []
    while not stop.wait(0.5):
        died = graph.dead()
        if died:
            break
    codes = graph.stop()
    if died:
        print(f'diffdesign: node(s) {", ".join(died)} exited unexpectedly (exit codes '
              f'{codes}); stopped the others', file=sys.stderr)
        return 1
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT)}
    if bad:
        print(f'diffdesign: unclean node exit: {bad}', file=sys.stderr)
        return 1
    print('diffdesign: all nodes stopped cleanly', file=sys.stderr)
    return 0
