"""Shared pieces of the nodes: message <-> array conversion, parameters, process entry points.

The field dicts come from :mod:`diffdesign_ros.bags.fields` (``candidates_fields`` etc.), so
a message a node publishes and the one the recorder writes are built from the same values.
"""

from __future__ import annotations

import array
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from diffdesign_ros.nodes.rosenv import ensure_ros_environment

_TYPECODES = {np.dtype(np.float64): 'd', np.dtype(np.float32): 'f',
              np.dtype(np.uint32): 'I', np.dtype(np.int32): 'i', np.dtype(np.uint8): 'B'}


def as_array(values: np.ndarray, typecode: str) -> array.array:
    """Convert a numpy array to a flat ``array.array`` (fast for rclpy sequence fields)."""
    return array.array(typecode, np.ascontiguousarray(values, dtype=typecode).tobytes())


def _ros_value(current, value):
    if isinstance(value, np.ndarray):
        if isinstance(current, array.array):
            return as_array(value, current.typecode)
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _element_class(msg, name: str):
    """Return the message class of the elements of ``msg``'s sequence field ``name``."""
    import importlib  # noqa: PLC0415

    kind = msg.get_fields_and_field_types()[name]  # e.g. 'sequence<sensor_msgs/PointField>'
    pkg, cls = kind.split('<', 1)[1].rstrip('>').split(',')[0].strip().split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), cls)


def fill(msg, fields: dict):
    """Set ``msg``'s fields from nested dicts; return it.

    Numpy arrays become ``array.array`` (or lists), lists of dicts sequences of messages.
    """
    for name, value in fields.items():
        if isinstance(value, dict):
            fill(getattr(msg, name), value)
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            cls = _element_class(msg, name)
            setattr(msg, name, [fill(cls(), v) for v in value])
        else:
            setattr(msg, name, _ros_value(getattr(msg, name), value))
    return msg


#: Longest error message a node puts into a response or result (characters).
MAX_ERROR_CHARS = 500


def bounded(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """Cut ``text`` to at most ``limit`` characters (an ellipsis marks a cut)."""
    text = str(text)
    return text if len(text) <= limit else text[:limit - 3] + '...'


class ServiceCallError(RuntimeError):
    """A service was not available, timed out or returned nothing."""


class ServiceGone(ServiceCallError):
    """The server left the graph while the call was pending (killed, crashed, unplugged)."""


class ServiceCallCanceled(ServiceCallError):
    """The caller gave the call up (``should_stop()`` became true)."""


#: Seconds between the checks of a pending call (server still there? caller still waiting?).
POLL_S = 0.1


def call_service(client, request, timeout: float, *, should_stop=None,
                 wait_for_server: float = 10.0):
    """Call ``client`` and wait for the response, from a thread that is no executor thread.

    The node spins in its executor meanwhile and delivers the response. While the call is
    pending, every :data:`POLL_S` s: ``should_stop()`` (if given) true raises
    ServiceCallCanceled; a server that left the graph raises ServiceGone (DDS notices a
    killed process within the participant lease of ``config/fastdds.xml``); past ``timeout``
    s raises ServiceCallError. A server not seen within ``min(timeout, wait_for_server)``
    s raises ServiceCallError. The abandoned request is dropped from the client's table.
    """
    if not client.service_is_ready() and not client.wait_for_service(
            timeout_sec=max(0.0, min(timeout, wait_for_server))):
        raise ServiceCallError(f'service {client.srv_name} is not available')
    done = threading.Event()
    future = client.call_async(request)
    future.add_done_callback(lambda _f: done.set())
    deadline = time.monotonic() + timeout
    while not done.wait(POLL_S):
        if future.done():
            break
        error = None
        if should_stop is not None and should_stop():
            error = ServiceCallCanceled(f'{client.srv_name}: call canceled')
        elif not client.service_is_ready():
            error = ServiceGone(f'{client.srv_name} disappeared while the call was pending')
        elif time.monotonic() > deadline:
            error = ServiceCallError(f'{client.srv_name} timed out after {timeout:.0f} s')
        if error is not None:
            future.cancel()
            client.remove_pending_request(future)
            raise error
    resp = future.result()
    if resp is None:
        raise ServiceCallError(f'{client.srv_name} call failed')
    return resp


def qos_profile(spec):
    """Return the rclpy ``QoSProfile`` of a :class:`~diffdesign_ros.bags.recorder.QosSpec`."""
    from rclpy.duration import Duration  # noqa: PLC0415
    from rclpy.qos import (  # noqa: PLC0415
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    return QoSProfile(
        history=HistoryPolicy[spec.history.upper()], depth=spec.depth,
        reliability=ReliabilityPolicy[spec.reliability.upper()],
        durability=DurabilityPolicy[spec.durability.upper()],
        deadline=Duration(nanoseconds=spec.deadline_ns),
        lifespan=Duration(nanoseconds=spec.lifespan_ns),
        liveliness=LivelinessPolicy[spec.liveliness.upper()],
        liveliness_lease_duration=Duration(nanoseconds=spec.liveliness_lease_duration_ns),
        avoid_ros_namespace_conventions=spec.avoid_ros_namespace_conventions)


#: Requests a service server (or action server) keeps queued before DDS drops the oldest.
SERVICE_QUEUE_DEPTH = 1000


def service_qos():
    """QoS of every service and action server of the nodes: rclpy's, with a deep queue.

    rclpy's default keeps the last 10 requests: a burst of more concurrent goals or batches
    than that loses requests silently (no response, nothing logged). Requests are small,
    so the queue is deep.
    """
    from rclpy.qos import QoSProfile, qos_profile_services_default  # noqa: PLC0415

    base = qos_profile_services_default
    return QoSProfile(history=base.history, depth=SERVICE_QUEUE_DEPTH,
                      reliability=base.reliability, durability=base.durability)


def designs_array(batch) -> np.ndarray:
    """``DesignBatch`` -> float64 ``[B, D]``; ValueError if the sizes do not add up."""
    n, d = int(batch.batch_size), int(batch.dim)
    data = np.asarray(batch.data, dtype=np.float64)
    if n == 0 or d == 0:
        raise ValueError(f'empty design batch (batch_size={n}, dim={d})')
    if data.size != n * d:
        raise ValueError(f'design batch has {data.size} values, batch_size x dim = {n} x {d}')
    return data.reshape(n, d)


def task_goal(task_msg) -> tuple[float, ...] | None:
    """Return the goal c of a ``TaskSpec`` (None = the task default)."""
    return tuple(float(g) for g in task_msg.goal) if len(task_msg.goal) else None


def task_of(task_msg):
    """Resolve a ``TaskSpec``: its definition's task, else the table entry of its name.

    Raises ValueError with the message a client gets under ``UNKNOWN_TASK``.
    """
    from diffdesign_ros.optim.run import check_task  # noqa: PLC0415

    return check_task(task_msg.name, task_goal(task_msg) or (), task_msg.definition)


def shipped_config(name: str) -> Path | None:
    """Find ``config/<name>`` (source tree, share/diffdesign_ros/config or the ament index)."""
    here = Path(__file__).resolve()
    for candidate in (here.parents[2] / 'config' / name,
                      Path(sys.prefix) / 'share' / 'diffdesign_ros' / 'config' / name):
        if candidate.is_file():
            return candidate
    try:
        from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415

        candidate = Path(get_package_share_directory('diffdesign_ros')) / 'config' / name
        return candidate if candidate.is_file() else None
    except Exception:  # noqa: BLE001 - no ament index: no default file
        return None


def default_params_file() -> Path | None:
    """Find the shipped ``config/nodes.yaml``."""
    return shipped_config('nodes.yaml')


#: Environment variables Fast DDS reads its XML profiles from (new name, old name).
DDS_PROFILE_VARS = ('FASTDDS_DEFAULT_PROFILES_FILE', 'FASTRTPS_DEFAULT_PROFILES_FILE')


def use_shipped_dds_profile(env=None) -> Path | None:
    """Point Fast DDS at ``config/fastdds.xml`` unless the user set a profile; return it.

    Must run before rclpy creates the process's DDS participant (before ``rclpy.init``).
    """
    env = os.environ if env is None else env
    if any(env.get(k) for k in DDS_PROFILE_VARS):
        return None
    path = shipped_config('fastdds.xml')
    if path is not None:
        env[DDS_PROFILE_VARS[0]] = str(path)
    return path


def ros_args_with_defaults(argv: list[str], path: Path | None = None) -> list[str]:
    """Add ``--params-file <shipped nodes.yaml>`` unless the caller passed a params file.

    rcl applies parameter overrides in argument order, the last one winning, so the shipped
    file goes first, right after the first ``--ros-args``: a ``-p name:=value`` given on the
    command line then overrides it. ``path`` defaults to :func:`default_params_file`.
    """
    if '--params-file' in argv:
        return argv
    path = default_params_file() if path is None else path
    if path is None:
        return argv
    if '--ros-args' not in argv:
        return [*argv, '--ros-args', '--params-file', str(path)]
    at = argv.index('--ros-args') + 1
    return [*argv[:at], '--params-file', str(path), *argv[at:]]


def _die_with_parent() -> None:
    """Ask Linux for SIGTERM when the parent (``diffdesign up``) dies, if it asked for that."""
    if os.environ.get('DIFFDESIGN_DIE_WITH_PARENT') != '1':
        return
    try:
        import ctypes  # noqa: PLC0415

        pr_set_pdeathsig = 1
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    except OSError:  # not Linux: no parent-death signal; Ctrl-C still stops the nodes
        pass
    if os.getppid() == 1:  # the parent died before prctl: stop now
        os.kill(os.getpid(), signal.SIGTERM)


def run_node(make_node, argv: list[str] | None = None, threads: int = 8,
             drain_seconds: float = 30.0) -> int:
    """Entry point of a node process: rclpy up, spin a MultiThreadedExecutor, clean shutdown.

    SIGINT and SIGTERM stop the loop; a node with ``request_stop()``/``busy()`` is then spun
    until its work in flight ends (at most ``drain_seconds``), and its ``shutdown()`` (if any)
    runs before rclpy shuts down, so open bags are closed and nothing written is lost.
    """
    ensure_ros_environment()
    import rclpy  # noqa: PLC0415
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor  # noqa: PLC0415

    _die_with_parent()
    use_shipped_dds_profile()
    args = ros_args_with_defaults(list(sys.argv if argv is None else argv))
    rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    executor = MultiThreadedExecutor(num_threads=threads)
    node = None
    stop = {'requested': False}

    def on_signal(signum, _frame):
        stop['requested'] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        node = make_node()
        executor.add_node(node)
        while rclpy.ok() and not stop['requested']:
            executor.spin_once(timeout_sec=0.2)
        # Let work in flight finish (runs stop after their current iteration, bags close).
        if hasattr(node, 'request_stop'):
            node.request_stop()
            deadline = time.monotonic() + drain_seconds
            while rclpy.ok() and node.busy() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if hasattr(node, 'shutdown'):
                node.shutdown()
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown(timeout_sec=2.0)
        rclpy.try_shutdown()
    return 0


def declare(node, name: str, default, description: str, **constraints):
    """Declare a parameter with a descriptor (description, read-only, ranges); return value."""
    from rcl_interfaces.msg import (  # noqa: PLC0415
        FloatingPointRange,
        IntegerRange,
        ParameterDescriptor,
    )

    desc = ParameterDescriptor(description=description,
                               read_only=constraints.pop('read_only', True))
    if 'int_range' in constraints:
        lo, hi = constraints.pop('int_range')
        desc.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=1)]
    if 'float_range' in constraints:
        lo, hi = constraints.pop('float_range')
        desc.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    if constraints:
        raise TypeError(f'unknown constraint(s) {sorted(constraints)}')
    return node.declare_parameter(name, default, desc).value
