"""Client side: send an ``optimize`` goal or a ``sample_designs`` request to the design server.

``diffdesign optimize --task contain --method cem --budget 256`` uses :func:`optimize`.
Ctrl-C cancels the goal (the server records the partial result) and waits for its result.
:func:`sample_designs` asks the design server for designs from the diffusion prior.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager

import numpy as np

from diffdesign_ros.bags.fields import goal_fields, task_fields
from diffdesign_ros.nodes.common import designs_array, fill, service_qos
from diffdesign_ros.nodes.rosenv import ensure_ros_environment
from diffdesign_ros.optim.run import RunSpec

DISCOVERY_GRACE_S = 1.0  # s spun between seeing the action server and sending a goal
GOAL_RESEND_S = 5.0  # s without an answer to a goal request before it is sent again


class ClientError(RuntimeError):
    """The action server could not be reached or did not answer in time."""


@contextmanager
def _client_node(prefix: str):
    """Yield ``(node, executor)`` of a short-lived client node; its own rclpy context if none."""
    import rclpy  # noqa: PLC0415
    from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415

    own_context = not rclpy.ok()
    if own_context:
        rclpy.init()
    node = rclpy.create_node(f'{prefix}_{int(time.time() * 1000) % 10**9}')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.remove_node(node)
        node.destroy_node()
        if own_context:
            rclpy.try_shutdown()


def _wait_for_server(executor, is_ready, what: str, server_timeout: float) -> None:
    """Spin until ``is_ready()`` (ClientError after ``server_timeout``), then a grace period.

    Seeing the server does not mean the server has matched this client's reply reader yet; a
    request sent at once can be accepted (and run) while its response is dropped ('failed to
    send response (timeout)' in the server's log, seen in CI). The grace period gives
    discovery the other way a moment before sending.
    """
    deadline = time.monotonic() + server_timeout
    while not is_ready():
        if time.monotonic() > deadline:
            raise ClientError(f'no design server on {what} after {server_timeout:.0f} s (is '
                              '`diffdesign up` running, with the same ROS_DOMAIN_ID?)')
        executor.spin_once(timeout_sec=0.1)
    _spin_until(executor, lambda: False, deadline=time.monotonic() + DISCOVERY_GRACE_S)


def optimize(task: str, method: str = 'cem', budget: int = 256, *, seed: int = 0,
             goal: tuple[float, ...] | None = None, backend: str = '',
             options: dict | None = None, action: str = 'optimize',
             server_timeout: float = 60.0, progress: bool = True,
             cancel_after: int | None = None, on_feedback=None,
             definition: str = '') -> dict:
    """Run one optimisation through the design server's action; return the result as a dict.

    Args:
        task: task name; goal: its goal c; backend: simulator backend ('' = default).
        definition: the task itself as YAML/JSON text (``task`` may then be ''), for a
            scene not in the server's task table.
        method: optimiser; budget: simulator calls; seed: run seed; options: method options.
        action: action name of the design server.
        server_timeout: seconds to wait for the action server to appear.
        progress: show a tqdm bar of simulator calls.
        cancel_after: cancel the goal after this many feedback messages (testing, demos).
        on_feedback: called with each feedback as a dict (iteration, calls_used, ...).

    The dict holds the result fields (``error_code``, ``error_msg``, ``best_design``,
    ``best_energy``, ``calls_used``, ``iterations``, ``bag_path``, ``rollout_calls``), the
    goal ``status`` (``succeeded``, ``aborted``, ``canceled``) and every feedback received.
    Raises ClientError if no server answers.
    """
    ensure_ros_environment()
    from action_msgs.msg import GoalStatus  # noqa: PLC0415
    from diffdesign_msgs.action import Optimize  # noqa: PLC0415
    from rclpy.action import ActionClient  # noqa: PLC0415

    bar = None
    with _client_node('diffdesign_client') as (node, executor):
        try:
            deep = service_qos()  # the server's queue depth, for replies that come in bursts
            client = ActionClient(node, Optimize, action, goal_service_qos_profile=deep,
                                  result_service_qos_profile=deep,
                                  cancel_service_qos_profile=deep)
            _wait_for_server(executor, client.server_is_ready, f'action {action!r}',
                             server_timeout)
            spec = RunSpec(task=task, goal=goal, backend=backend, method=method,
                           budget=int(budget), seed=int(seed), options=options or {},
                           definition=definition)
            msg = fill(Optimize.Goal(), goal_fields(spec))
            feedback: list[dict] = []
            if progress:
                from tqdm import tqdm  # noqa: PLC0415

                bar = tqdm(total=int(budget), desc=f'{method} on {task}', unit='call')

            handle = None

            def feedback_callback(fb_msg) -> None:
                if handle is None or bytes(fb_msg.goal_id.uuid) != bytes(handle.goal_id.uuid):
                    return  # feedback of a goal request this client gave up on
                fb = fb_msg.feedback
                feedback.append({'iteration': fb.iteration, 'calls_used': fb.calls_used,
                                 'best_energy': fb.best_energy, 'mean_energy': fb.mean_energy})
                if on_feedback is not None:
                    on_feedback(feedback[-1])
                if bar is not None:
                    bar.update(fb.calls_used - bar.n)
                    bar.set_postfix(best=f'{fb.best_energy:.4f}', it=fb.iteration)

            handle = _send_goal(executor, client, msg, feedback_callback, server_timeout)
            if not handle.accepted:
                raise ClientError('goal rejected by the design server')
            result_future = handle.get_result_async()
            canceled = threading.Event()
            try:
                while not result_future.done():
                    executor.spin_once(timeout_sec=0.1)
                    if cancel_after is not None and len(feedback) >= cancel_after and \
                            not canceled.is_set():
                        canceled.set()
                        handle.cancel_goal_async()
            except KeyboardInterrupt:
                print('\ncanceling the goal (the partial result is recorded) ...', flush=True)
                handle.cancel_goal_async()
                _spin_until(executor, result_future.done, deadline=time.monotonic() + 600)
            wrapped = result_future.result()
            res = wrapped.result
            status = {GoalStatus.STATUS_SUCCEEDED: 'succeeded', GoalStatus.STATUS_ABORTED:
                      'aborted', GoalStatus.STATUS_CANCELED: 'canceled'}.get(wrapped.status,
                                                                             str(wrapped.status))
            return {'status': status, 'error_code': int(res.error_code),
                    'error_msg': res.error_msg, 'best_design': list(res.best_design),
                    'best_energy': float(res.best_energy), 'calls_used': int(res.calls_used),
                    'gradient_calls': int(res.gradient_calls),
                    'iterations': int(res.iterations), 'bag_path': res.bag_path,
                    'rollout_calls': int(res.rollout_calls), 'feedback': feedback}
        finally:
            if bar is not None:
                bar.close()


def sample_designs(task: str, n: int = 16, *, goal: tuple[float, ...] | None = None,
                   percentile: float = 0.0, cfg_scale: float = 2.0, sampler: str = '',
                   steps: int = 0, seed: int = 0, weights: str = '',
                   service: str = 'sample_designs', definition: str = '',
                   server_timeout: float = 60.0, call_timeout: float = 120.0) -> dict:
    """Ask the design server for ``n`` designs from the diffusion prior; return a dict.

    Args:
        task: task name; goal: its goal c (None = the task's default).
        definition: the task itself as YAML/JSON text, for a scene not in the task table.
        n: designs to sample; percentile: cost percentile conditioned on, in [0, 1].
        cfg_scale: classifier-free guidance scale; sampler: 'dpm2m' or 'ddim' ('' = the
            server's, dpm2m); steps: model evaluations (0 = the sampler's default).
        seed: seed of the base points; weights: prior file on the server's host
            ('' = the task's shipped prior).
        service: service name of the design server.
        server_timeout: seconds to wait for the service to appear.
        call_timeout: seconds to wait for the response.

    The dict holds ``error_code``, ``error_msg``, ``designs`` (float64 ``[n, D]``; ``[0, 0]``
    on error), ``seconds`` (the server's compute time) and ``round_trip_seconds`` (request
    to response at the client). Raises ClientError if no server answers.
    """
    ensure_ros_environment()
    from diffdesign_msgs.srv import SampleDesigns  # noqa: PLC0415

    with _client_node('diffdesign_sampler') as (node, executor):
        client = node.create_client(SampleDesigns, service)
        _wait_for_server(executor, client.service_is_ready, f'service {service!r}',
                         server_timeout)
        req = SampleDesigns.Request(n=int(n), percentile=float(percentile),
                                    cfg_scale=float(cfg_scale), sampler=str(sampler),
                                    steps=int(steps),
                                    seed=int(seed), weights=str(weights))
        fill(req.task, task_fields(RunSpec(task=task, goal=tuple(float(g) for g in goal or ()),
                                           definition=definition)))
        start = time.perf_counter()
        future = client.call_async(req)
        _spin_until(executor, future.done, deadline=time.monotonic() + call_timeout)
        round_trip = time.perf_counter() - start
        if not future.done() or future.result() is None:
            client.remove_pending_request(future)
            raise ClientError(f'the design server did not answer {service!r} within '
                              f'{call_timeout:.0f} s')
        resp = future.result()
        designs = (designs_array(resp.designs) if resp.error_code == SampleDesigns.Response.NONE
                   else np.zeros((0, 0)))
        return {'error_code': int(resp.error_code), 'error_msg': resp.error_msg,
                'designs': designs, 'seconds': float(resp.seconds),
                'round_trip_seconds': round_trip}


def _send_goal(executor, client, msg, feedback_callback, server_timeout: float):
    """Send a goal; send it again if unanswered for GOAL_RESEND_S; return the goal handle.

    A design server that restarted is still seen through its predecessor's discovery data
    for a moment, and a goal sent then is lost without an answer. Sending it again (a new
    goal id) reaches the new server; an earlier copy accepted late is cancelled, so one goal
    runs.
    """
    deadline = time.monotonic() + server_timeout
    sends: list = []
    while True:
        sends.append(client.send_goal_async(msg, feedback_callback=feedback_callback))
        _spin_until(executor, lambda: any(f.done() for f in sends),
                    min(deadline, time.monotonic() + GOAL_RESEND_S))
        answered = [f for f in sends if f.done()]
        if answered:
            break
        if time.monotonic() > deadline:
            raise ClientError('the design server did not answer the goal request within '
                              f'{server_timeout:.0f} s')
    handle = answered[0].result()

    def cancel_copy(future) -> None:
        copy = future.result()
        if copy is not None and copy.accepted:
            copy.cancel_goal_async()

    for other in sends:
        if other is not answered[0]:
            other.add_done_callback(cancel_copy)
    return handle


def _spin_until(executor, done, deadline: float) -> None:
    while not done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
