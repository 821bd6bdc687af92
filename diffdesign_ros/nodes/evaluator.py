"""evaluator node: task + designs -> energies, over a service and over topics.

* service ``evaluate`` (diffdesign_msgs/srv/Evaluate);
* topics: candidate designs in on ``~/designs`` (DesignBatch), energies out on ``~/energies``
  (EnergyBatch, run id and iteration copied);
* ``mode: ros`` (default) spreads every batch over a pool of simulator nodes: every
  ``diffdesign_msgs/srv/Simulate`` service on the graph whose name matches one of the
  ``simulators`` patterns (looked up every second, so simulators that start, die or restart
  join and leave the pool by themselves). Shards of at most ``shard_size`` designs go to the
  simulators that are up; a shard whose simulator disappears or times out is re-run on
  another one, and the energies come back in design order (:mod:`diffdesign_ros.nodes.pool`).
  ``mode: in_process`` rolls out in this process (no DDS hop). ``return_frames`` brings
  every frame of each rollout back (the design server's recorded rollout). Gradients
  (``want_gradient``: ``energy_and_grad`` of the backend, exact through the ground truth's
  differentiable MPM or through the learned model) are computed in this process, one batch
  at a time.

No executor thread waits for a simulator: ``evaluate`` is an ``async`` callback that awaits
the pool, so any number of concurrent requests is queued, never deadlocked.
"""

from __future__ import annotations

import fnmatch
import time
from typing import NamedTuple

import numpy as np
from diffdesign_msgs.msg import DesignBatch, EnergyBatch
from diffdesign_msgs.srv import Evaluate, Simulate
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.task import Future

from diffdesign_ros.backends import (
    BACKENDS,
    has_gradients,
    make_simulator,
)
from diffdesign_ros.bags.fields import designs_fields
from diffdesign_ros.nodes.common import (
    ServiceCallError,
    bounded,
    call_service,
    declare,
    designs_array,
    fill,
    service_qos,
    task_of,
)
from diffdesign_ros.nodes.pool import ArrivalOrder, Pool, ShardFailed, WorkerDown
from diffdesign_ros.physics.energy import energy

MODES = ('ros', 'in_process')
SCHEDULING = ('goals', 'batches')
SIMULATE_TYPE = 'diffdesign_msgs/srv/Simulate'


class EvaluationFailed(Exception):
    """An evaluation failed with an Evaluate error code."""

    def __init__(self, code: int, message: str) -> None:
        """Keep the error code and message (bounded in length)."""
        super().__init__(bounded(message))
        self.code = code


class _Request(NamedTuple):
    """A checked evaluation: what every shard of its batch is computed with."""

    task_msg: object  # diffdesign_msgs/msg/TaskSpec, passed on to the simulators
    task: object  # diffdesign_ros.physics.tasks.Task
    backend: str
    want_gradient: bool
    priority: int = 0  # the pool's order: the arrival number of the request's run
    return_frames: bool = False  # every frame of each rollout comes back too


def matches(name: str, patterns: list[str]) -> bool:
    """Whether a fully qualified service name matches one of the fnmatch ``patterns``."""
    return any(fnmatch.fnmatchcase(name, p) for p in patterns)


codes = Evaluate.Response


class EvaluatorNode(Node):
    """The evaluator node: the ``evaluate`` service and the designs -> energies topics."""

    def __init__(self) -> None:
        """Declare the parameters, create the pools, the service and the topics."""
        super().__init__('evaluator')
        self.mode = declare(self, 'mode', 'ros',
                            "'ros': a pool of simulator nodes; 'in_process': simulate here")
        if self.mode not in MODES:
            raise ValueError(f"parameter mode must be one of {MODES}, got {self.mode!r}")
        self.default_backend = declare(self, 'default_backend', 'ground_truth',
                                       f'backend for empty requests: {BACKENDS}')
        self.engine = declare(self, 'engine', 'taichi', 'MLS-MPM engine (in_process)')
        self.weights = declare(self, 'learned_weights', '', 'learned weights (empty = '
                               'shipped)')
        self.patterns = list(declare(
            self, 'simulators', ['*'], 'fnmatch patterns of the Simulate services of the '
            "pool (fully qualified names, e.g. '/simulate' or '/lab/*'; '*' = every one "
            'on the domain)'))
        self.timeout = declare(self, 'simulate_timeout', 600.0,
                               'seconds to wait for one shard before it is re-run',
                               float_range=(0.1, 86400.0))
        self.unavailable = declare(self, 'unavailable_timeout', 5.0,
                                   'seconds a batch waits with no simulator up before it '
                                   'fails', float_range=(0.1, 3600.0))
        self.max_batch = declare(self, 'max_batch', 256, 'largest batch per request',
                                 int_range=(1, 4096))
        self.max_frames_batch = declare(
            self, 'max_frames_batch', 16, 'largest batch of a request that asks for every '
            'frame (return_frames)', int_range=(1, 4096))
        self.shard_size = declare(self, 'shard_size', 64,
                                  'most designs per simulate call (<= the simulators\' '
                                  'max_batch)', int_range=(1, 4096))
        self.scheduling = declare(self, 'scheduling', 'goals',
                                  "'goals': the oldest goal's batches first (first come, first "
                                  "served across goals); 'batches': batches in arrival order")
        if self.scheduling not in SCHEDULING:
            raise ValueError(f'parameter scheduling must be one of {SCHEDULING}, got '
                             f'{self.scheduling!r}')
        self.arrival = ArrivalOrder()
        self.group = ReentrantCallbackGroup()
        log = self.get_logger()
        self.pool = Pool(failed_code=codes.SIMULATION_FAILED, shard_size=self.shard_size,
                         unavailable_timeout=self.unavailable, log=log.warn)
        # Rollouts in this process (mode in_process, and every gradient request): one
        # worker, one batch at a time, because a backend holds one set of buffers.
        self.local = Pool(failed_code=codes.SIMULATION_FAILED, shard_size=self.max_batch,
                          max_attempts=1, unavailable_timeout=self.unavailable,
                          log=log.warn)
        self.local.add_worker('in_process', self._rollout_here)
        self._simulators: dict[str, object] = {}
        self.create_service(Evaluate, 'evaluate', self.on_evaluate,
                            callback_group=self.group, qos_profile=service_qos())
        self.energies_pub = self.create_publisher(EnergyBatch, '~/energies', 10)
        self.create_subscription(DesignBatch, '~/designs', self.on_designs, 10,
                                 callback_group=self.group)
        if self.mode == 'ros':
            self.create_timer(1.0, self.discover, callback_group=self.group)
            self.discover()
        log.info(f'evaluator ready (mode {self.mode}, simulators {self.patterns})')

    # ----------------------------------------------------------- the pool
    def discover(self) -> None:
        """Add every matching Simulate service of the graph to the pool."""
        for name, types in self.get_service_names_and_types():
            if SIMULATE_TYPE in types and name not in self._simulators \
                    and matches(name, self.patterns):
                client = self.create_client(Simulate, name, callback_group=self.group,
                                            qos_profile=service_qos())
                self._simulators[name] = client
                self.pool.add_worker(name, self._remote_call(client),
                                     client.service_is_ready)
                self.get_logger().info(f'simulator {name} joined the pool')

    def _remote_call(self, client):
        def call(payload, designs):
            req = Simulate.Request(task=payload.task_msg, return_frames=payload.return_frames)
            fill(req.designs, designs_fields(designs))
            try:
                resp = call_service(client, req, self.timeout, wait_for_server=0.0)
            except ServiceCallError as exc:  # gone, not available, timed out: elsewhere
                raise WorkerDown(str(exc)) from None
            if resp.error_code != Simulate.Response.NONE:
                raise ShardFailed(int(resp.error_code), resp.error_msg)
            out = {'energies': np.asarray(resp.energies, np.float64)}
            if payload.return_frames:
                out['frames'] = np.asarray(resp.frames, np.float32).reshape(
                    len(designs), int(resp.n_frames), int(resp.n_particles), 2)
            return out
        return call

    def _rollout_here(self, payload, designs):
        task, backend = payload.task, payload.backend
        try:
            opts = {'engine': self.engine} if backend == 'ground_truth' else \
                {'weights': self.weights}
            sim = make_simulator(backend, **opts)
        except ValueError as exc:
            raise ShardFailed(codes.SIMULATION_FAILED, str(exc)) from None
        if payload.want_gradient:
            e, g = sim.energy_and_grad(task, designs)
            return {'energies': np.asarray(e, np.float64),
                    'gradients': np.asarray(g, np.float64)}
        if payload.return_frames:
            roll = sim.rollout(task, designs, return_frames=True)
            return {'energies': np.asarray(energy(task, roll.final_positions), np.float64),
                    'frames': np.swapaxes(roll.frames, 0, 1)}  # [B, T, N, 2]
        return {'energies': np.asarray(sim.energy(task, designs), np.float64)}

    # ----------------------------------------------------------- the evaluation
    def check(self, task_msg, batch_msg, want_gradient: bool, return_frames: bool = False):
        """Validate a request; return ``(_Request, designs [B, D])`` or raise."""
        try:
            task = task_of(task_msg)
        except ValueError as exc:
            raise EvaluationFailed(codes.UNKNOWN_TASK, str(exc)) from None
        backend = task_msg.backend or self.default_backend
        if backend not in BACKENDS:
            raise EvaluationFailed(codes.INVALID_REQUEST, f'unknown backend {backend!r}; '
                                   f'known: {", ".join(BACKENDS)}')
        if int(batch_msg.batch_size) > self.max_batch:
            raise EvaluationFailed(codes.INVALID_REQUEST, f'batch of '
                                   f'{batch_msg.batch_size} designs exceeds max_batch '
                                   f'{self.max_batch}')
        try:
            designs = task.validate_designs(designs_array(batch_msg))
        except ValueError as exc:
            raise EvaluationFailed(codes.INVALID_DESIGN, str(exc)) from None
        if want_gradient and not has_gradients(backend):
            raise EvaluationFailed(codes.INVALID_REQUEST, f'backend {backend!r} has no '
                                   'gradients (energy_and_grad)')
        if return_frames and int(batch_msg.batch_size) > self.max_frames_batch:
            raise EvaluationFailed(codes.INVALID_REQUEST, f'return_frames for '
                                   f'{batch_msg.batch_size} designs exceeds max_frames_batch '
                                   f'{self.max_frames_batch}')
        if want_gradient and return_frames:
            raise EvaluationFailed(codes.INVALID_REQUEST, 'return_frames and want_gradient '
                                   'cannot be asked together')
        priority = self.arrival(batch_msg.run_id) if self.scheduling == 'goals' else 0
        return _Request(task_msg, task, backend, want_gradient, priority,
                        return_frames), designs

    def submit(self, payload, designs, done) -> None:
        """Queue a checked batch on the pool that computes it; ``done(batch)`` later."""
        here = self.mode == 'in_process' or payload.want_gradient
        (self.local if here else self.pool).submit(payload, designs, done,
                                                   priority=payload.priority)

    # ----------------------------------------------------------- endpoints
    async def on_evaluate(self, req, resp):
        """Answer an Evaluate request: the energies (and gradients) of its designs."""
        want_gradient = bool(req.want_gradient)
        try:
            payload, designs = self.check(req.task, req.designs, want_gradient,
                                          bool(req.return_frames))
        except EvaluationFailed as exc:
            resp.error_code, resp.error_msg = exc.code, str(exc)
            return resp
        future = Future(executor=self.executor)
        executor = self.executor

        def done(batch) -> None:
            future.set_result(batch)
            if executor is not None:
                executor.wake()

        self.submit(payload, designs, done)
        batch = await future
        if batch.error is not None:
            resp.error_code, resp.error_msg = batch.error[0], bounded(batch.error[1])
            return resp
        fields = {'error_code': codes.NONE, 'energies': batch.results['energies'],
                  'simulator_calls': len(designs)}
        if want_gradient:
            fields['gradients'] = batch.results['gradients'].reshape(-1)
        if payload.return_frames:
            frames = batch.results['frames']  # [B, T, N, 2]
            fields.update(n_frames=frames.shape[1], n_particles=frames.shape[2],
                          frames=frames.reshape(-1))
        return fill(resp, fields)

    def on_designs(self, msg) -> None:
        """Evaluate a DesignBatch of the ``~/designs`` topic and publish its energies."""
        start = time.perf_counter()
        where = f'run {bounded(msg.run_id, 80)!r} iteration {msg.iteration}'
        try:
            payload, designs = self.check(msg.task, msg, False)
        except EvaluationFailed as exc:  # a topic has no error channel: log it
            self.get_logger().error(f'{where}: {exc}')
            return

        def done(batch) -> None:
            if batch.error is not None:
                self.get_logger().error(f'{where}: {bounded(batch.error[1])}')
                return
            out = fill(EnergyBatch(), {
                'run_id': msg.run_id, 'iteration': msg.iteration,
                'energies': batch.results['energies'], 'simulator_calls': len(designs),
                'compute_seconds': time.perf_counter() - start})
            out.task = msg.task
            out.header.stamp = self.get_clock().now().to_msg()
            self.energies_pub.publish(out)

        self.submit(payload, designs, done)

    def shutdown(self) -> None:
        """Fail what is queued (callers get SIMULATION_FAILED, not silence)."""
        self.pool.close()
        self.local.close()
