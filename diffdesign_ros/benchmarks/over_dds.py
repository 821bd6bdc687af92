"""The harness of the "over DDS versus in process" benchmarks (``bench dds``, ``bench sample``).

:func:`run_client` brings the three nodes up on a private ROS_DOMAIN_ID (discovery on this
host) and runs the benchmark's client as a child process (``python -m <module> --child ...``,
inside the ROS environment), which prints its figures as one :data:`RESULT_MARK` line
(:func:`print_result`). In the child, :func:`connect` and :func:`call` make blocking service
calls and :func:`time_alternately` times the two paths in turn, so machine load hits both alike.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

RESULT_MARK = '__RESULT__ '


def run_client(module: str, child_args: list[str], *, prefix: str, domain: str,
               env_extra: dict[str, str] | None = None) -> dict:
    """Run ``module``'s client with the node graph up; return the dict it printed.

    ``domain`` is the default ROS_DOMAIN_ID (``$BENCH_ROS_DOMAIN_ID`` overrides it); the
    graph runs in a temporary folder named ``prefix...``. RuntimeError if the client fails.
    """
    from diffdesign_ros.nodes.launcher import NodeGraph  # noqa: PLC0415

    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    env = {k: v for k, v in os.environ.items() if k not in ('_ROS_WHEELS_BOOTSTRAP_COMPLETE',)}
    env.update(ROS_DOMAIN_ID=env.get('BENCH_ROS_DOMAIN_ID', domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_LOG_DIR=str(tmp / 'log'),
               **(env_extra or {}))
    graph = NodeGraph(echo=False, env=env, cwd=tmp, log_dir=tmp / 'logs',
                      extra_ros_args={'simulator': ['-p', 'publish_states:=false']})
    with graph:
        proc = subprocess.run([sys.executable, '-m', module, '--child', *child_args],
                              env=env, capture_output=True, text=True, timeout=1800)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_MARK)]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f'benchmark client failed:\n{proc.stdout[-3000:]}{proc.stderr[-3000:]}')
    return json.loads(lines[-1][len(RESULT_MARK):])


def print_result(result: dict) -> None:
    """Print the child's figures as the line :func:`run_client` reads."""
    print(RESULT_MARK + json.dumps(result), flush=True)


def connect(node_name: str, srv_type, service: str, timeout: float = 120.0):
    """Start rclpy, create node ``node_name`` and a client of ``service``; ``(node, client)``.

    RuntimeError if the service does not appear within ``timeout`` s.
    """
    import rclpy  # noqa: PLC0415

    rclpy.init()
    node = rclpy.create_node(node_name)
    client = node.create_client(srv_type, service)
    if not client.wait_for_service(timeout_sec=timeout):
        raise RuntimeError(f'no {service} service')
    return node, client


def call(node, client, request, timeout: float, what: str):
    """Call the service and spin ``node`` until the response; RuntimeError unless code 0."""
    import rclpy  # noqa: PLC0415

    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    resp = future.result()
    if resp is None or resp.error_code != 0:
        raise RuntimeError(f'{what} failed: {resp}')
    return resp


def disconnect(node) -> None:
    """Destroy the client node and shut rclpy down."""
    import rclpy  # noqa: PLC0415

    node.destroy_node()
    rclpy.try_shutdown()


def time_alternately(paths: dict[str, Callable[[], object]], repeats: int) -> dict:
    """Time every path ``repeats`` times, in turn; wall-clock seconds by path name."""
    times: dict[str, list[float]] = {name: [] for name in paths}
    for _ in range(repeats):
        for name, fn in paths.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return times
