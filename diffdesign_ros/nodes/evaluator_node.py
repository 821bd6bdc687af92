"""evaluator node: task + designs -> energies, over a service and over topics.

* service ``evaluate`` (diffdesign_msgs/srv/Evaluate);
* topics: candidate designs in on ``~/designs`` (DesignBatch), energies out on ``~/energies``
  (EnergyBatch, run id and iteration copied);
* ``mode: ros`` (default) calls the simulator node's ``simulate`` service; ``mode: in_process``
  rolls out in this process (no DDS hop; BENCHMARKS.md has the difference). Gradients
  (``want_gradient``) need the differentiable ``learned`` backend and are computed in process.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from diffdesign_ros.nodes.common import (
    ServiceCallError,
    call_service,
    declare,
    designs_array,
    fill,
    run_node,
    task_goal,
)

MODES = ('ros', 'in_process')


class EvaluationFailed(Exception):
    """An evaluation failed with an Evaluate error code."""

    def __init__(self, code: int, message: str) -> None:
        """Keep the error code and message."""
        super().__init__(message)
        self.code = code


def build_node():
    """Create the rclpy evaluator node."""
    from diffdesign_msgs.msg import EnergyBatch  # noqa: PLC0415
    from diffdesign_msgs.srv import Evaluate, Simulate  # noqa: PLC0415
    from rclpy.callback_groups import ReentrantCallbackGroup  # noqa: PLC0415
    from rclpy.node import Node  # noqa: PLC0415

    from diffdesign_ros.backends import BACKENDS, make_simulator  # noqa: PLC0415
    from diffdesign_ros.optim.run import resolve_task  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import available_tasks  # noqa: PLC0415

    codes = Evaluate.Response

    class _Node(Node):
        def __init__(self) -> None:
            super().__init__('evaluator')
            self.mode = declare(self, 'mode', 'ros',
                                "'ros': call the simulator node; 'in_process': simulate here")
            if self.mode not in MODES:
                raise ValueError(f"parameter mode must be one of {MODES}, got {self.mode!r}")
            self.default_backend = declare(self, 'default_backend', 'ground_truth',
                                           f'backend for empty requests: {BACKENDS}')
            self.engine = declare(self, 'engine', 'taichi', 'MLS-MPM engine (in_process)')
            self.weights = declare(self, 'learned_weights', '', 'learned weights (empty = '
                                   'shipped)')
            self.service_name = declare(self, 'simulate_service', 'simulate',
                                        'simulate service of the simulator node (mode ros)')
            self.timeout = declare(self, 'simulate_timeout', 600.0,
                                   'seconds to wait for one simulate call',
                                   float_range=(0.1, 86400.0))
            self.max_batch = declare(self, 'max_batch', 256, 'largest batch per request',
                                     int_range=(1, 4096))
            group = ReentrantCallbackGroup()
            self.simulate = self.create_client(Simulate, self.service_name,
                                               callback_group=group)
            self.create_service(Evaluate, 'evaluate', self.on_evaluate, callback_group=group)
            self.energies_pub = self.create_publisher(EnergyBatch, '~/energies', 10)
            from diffdesign_msgs.msg import DesignBatch  # noqa: PLC0415

            self.create_subscription(DesignBatch, '~/designs', self.on_designs, 10,
                                     callback_group=group)
            self._sim_lock = threading.Lock()
            self.get_logger().info(f'evaluator ready (mode {self.mode})')

        # ----------------------------------------------------------- the evaluation
        def evaluate(self, task_msg, batch_msg, want_gradient: bool):
            """Energies ``[B]``, gradients ``[B, D]`` or None, and simulator calls."""
            if task_msg.name not in available_tasks():
                raise EvaluationFailed(codes.UNKNOWN_TASK, f'unknown task {task_msg.name!r}; '
                                       f'known: {", ".join(available_tasks())}')
            try:
                task = resolve_task(task_msg.name, task_goal(task_msg))
            except ValueError as exc:
                raise EvaluationFailed(codes.UNKNOWN_TASK, str(exc)) from None
            backend = task_msg.backend or self.default_backend
            if backend not in BACKENDS:
                raise EvaluationFailed(codes.INVALID_REQUEST, f'unknown backend {backend!r}; '
                                       f'known: {", ".join(BACKENDS)}')
            try:
                designs = task.validate_designs(designs_array(batch_msg))
            except ValueError as exc:
                raise EvaluationFailed(codes.INVALID_DESIGN, str(exc)) from None
            if len(designs) > self.max_batch:
                raise EvaluationFailed(codes.INVALID_REQUEST, f'batch of {len(designs)} '
                                       f'designs exceeds max_batch {self.max_batch}')
            if want_gradient:
                if backend != 'learned':
                    raise EvaluationFailed(codes.INVALID_REQUEST, 'gradients need the '
                                           "differentiable 'learned' backend")
                sim = self._backend(backend)
                with self._sim_lock:
                    e, g = sim.energy_and_grad(task, designs)
                return np.asarray(e, np.float64), np.asarray(g, np.float64), len(designs)
            if self.mode == 'in_process':
                sim = self._backend(backend)
                with self._sim_lock:
                    return np.asarray(sim.energy(task, designs), np.float64), None, len(designs)
            return self._simulate_over_ros(task_msg, batch_msg, len(designs))

        def _backend(self, name: str):
            try:
                opts = {'engine': self.engine} if name == 'ground_truth' else \
                    {'weights': self.weights}
                return make_simulator(name, **opts)
            except ValueError as exc:
                raise EvaluationFailed(codes.SIMULATION_FAILED, str(exc)) from None

        def _simulate_over_ros(self, task_msg, batch_msg, n: int):
            req = Simulate.Request(task=task_msg, designs=batch_msg, return_frames=False)
            try:
                resp = call_service(self.simulate, req, self.timeout)
            except ServiceCallError as exc:
                raise EvaluationFailed(codes.SIMULATION_FAILED, str(exc)) from None
            if resp.error_code != Simulate.Response.NONE:
                raise EvaluationFailed(int(resp.error_code), resp.error_msg)
            return np.asarray(resp.energies, np.float64), None, n

        # ----------------------------------------------------------- endpoints
        def on_evaluate(self, req, resp):
            try:
                e, g, calls = self.evaluate(req.task, req.designs, bool(req.want_gradient))
            except EvaluationFailed as exc:
                resp.error_code, resp.error_msg = exc.code, str(exc)
                return resp
            except Exception as exc:  # noqa: BLE001 - reported; the node keeps serving
                self.get_logger().error(f'evaluate failed: {exc}')
                resp.error_code = codes.SIMULATION_FAILED
                resp.error_msg = f'{type(exc).__name__}: {exc}'
                return resp
            fields = {'error_code': codes.NONE, 'energies': e, 'simulator_calls': calls}
            if g is not None:
                fields['gradients'] = g.reshape(-1)
            return fill(resp, fields)

        def on_designs(self, msg) -> None:
            start = time.perf_counter()
            try:
                e, _, calls = self.evaluate(msg.task, msg, False)
            except Exception as exc:  # noqa: BLE001 - a topic has no error channel: log it
                self.get_logger().error(f'run {msg.run_id!r} iteration {msg.iteration}: {exc}')
                return
            out = fill(EnergyBatch(), {'run_id': msg.run_id, 'iteration': msg.iteration,
                                       'energies': e, 'simulator_calls': calls,
                                       'compute_seconds': time.perf_counter() - start})
            out.task = msg.task
            out.header.stamp = self.get_clock().now().to_msg()
            self.energies_pub.publish(out)

    return _Node()


def main(argv: list[str] | None = None) -> int:
    """``ros2 run diffdesign_ros evaluator``."""
    return run_node(build_node, argv, threads=8)


if __name__ == '__main__':
    sys.exit(main())
