"""Client side: send an ``optimize`` goal from Python or the command line, show progress.

``diffdesign optimize --task contain --method cem --budget 256`` uses :func:`optimize`.
Ctrl-C cancels the goal (the server records the partial result) and waits for its result.
"""

from __future__ import annotations

import json
import threading
import time

from diffdesign_ros.nodes.common import fill
from diffdesign_ros.nodes.rosenv import ensure_ros_environment

DISCOVERY_GRACE_S = 1.0  # s spun between seeing the action server and sending a goal


class ClientError(RuntimeError):
    """The action server could not be reached or did not answer in time."""


def optimize(task: str, method: str = 'cem', budget: int = 256, *, seed: int = 0,
             goal: tuple[float, ...] | None = None, backend: str = '',
             options: dict | None = None, action: str = 'optimize',
             server_timeout: float = 60.0, progress: bool = True,
             cancel_after: int | None = None, on_feedback=None) -> dict:
    """Run one optimisation through the design server's action; return the result as a dict.

    Args:
        task: task name; goal: its goal c; backend: simulator backend ('' = default).
        method: optimiser; budget: simulator calls; seed: run seed; options: method options.
        action: action name of the design server.
        server_timeout: seconds to wait for the action server to appear.
        progress: show a tqdm bar of simulator calls.
        cancel_after: cancel the goal after this many feedback messages (testing, demos).
        on_feedback: called with each feedback as a dict (iteration, calls_used, ...).

    The dict holds the result fields (``error_code``, ``error_msg``, ``best_design``,
    ``best_energy``, ``calls_used``, ``iterations``, ``bag_path``), the goal ``status``
    (``succeeded``, ``aborted``, ``canceled``) and every feedback received. Raises
    ClientError if no server answers.
    """
    ensure_ros_environment()
    import rclpy  # noqa: PLC0415
    from action_msgs.msg import GoalStatus  # noqa: PLC0415
    from diffdesign_msgs.action import Optimize  # noqa: PLC0415
    from rclpy.action import ActionClient  # noqa: PLC0415
    from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415

    own_context = not rclpy.ok()
    if own_context:
        rclpy.init()
    node = rclpy.create_node(f'diffdesign_client_{int(time.time() * 1000) % 10**9}')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    bar = None
    try:
        client = ActionClient(node, Optimize, action)
        deadline = time.monotonic() + server_timeout
        while not client.server_is_ready():
            if time.monotonic() > deadline:
                raise ClientError(f'no design server on action {action!r} after '
                                  f'{server_timeout:.0f} s (is `diffdesign up` running, with '
                                  'the same ROS_DOMAIN_ID?)')
            executor.spin_once(timeout_sec=0.1)
        # Seeing the server does not mean the server has matched this client's reply reader
        # yet; a goal sent at once can be accepted (and run) while its response is dropped
        # ('failed to send response (timeout)' in the server's log, seen in CI). Give
        # discovery the other way a moment before sending.
        _spin_until(executor, lambda: False, deadline=time.monotonic() + DISCOVERY_GRACE_S)
        msg = Optimize.Goal(method=method, budget=int(budget), seed=int(seed),
                            options_json=json.dumps(options) if options else '')
        fill(msg.task, {'name': task, 'goal': list(goal or ()), 'backend': backend})
        feedback: list[dict] = []
        if progress:
            from tqdm import tqdm  # noqa: PLC0415

            bar = tqdm(total=int(budget), desc=f'{method} on {task}', unit='call')

        def feedback_callback(fb_msg) -> None:
            fb = fb_msg.feedback
            feedback.append({'iteration': fb.iteration, 'calls_used': fb.calls_used,
                             'best_energy': fb.best_energy, 'mean_energy': fb.mean_energy})
            if on_feedback is not None:
                on_feedback(feedback[-1])
            if bar is not None:
                bar.update(fb.calls_used - bar.n)
                bar.set_postfix(best=f'{fb.best_energy:.4f}', it=fb.iteration)

        send = client.send_goal_async(msg, feedback_callback=feedback_callback)
        _spin_until(executor, send.done, deadline=time.monotonic() + server_timeout)
        if not send.done():
            raise ClientError('the design server did not answer the goal request')
        handle = send.result()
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
                'feedback': feedback}
    finally:
        if bar is not None:
            bar.close()
        executor.remove_node(node)
        node.destroy_node()
        if own_context:
            rclpy.try_shutdown()


def _spin_until(executor, done, deadline: float) -> None:
    while not done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
