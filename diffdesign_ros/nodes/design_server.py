"""design_server node: the ``optimize`` action (one bag per run) and ``sample_designs``.

Action ``optimize`` (diffdesign_msgs/action/Optimize): a goal names a task, a method of
:data:`diffdesign_ros.optim.METHODS` (``cem``, ``random``, ``adam``, ``cmaes``, ``bo``,
``diffusion``, ``diffusion_ps``, ``diffusion_refine``), a simulator-call budget, a seed and
method options (JSON). Each iteration asks the evaluator's ``evaluate`` service for the
energies (Adam, energy-guided diffusion, the Adam refiner: and gradients) of the method's
candidates, publishes feedback, and publishes and records the batches on ``~/candidates`` /
``~/energies`` (plus ``~/goal``, ``~/task``, ``~/result``). At the end of a run that
succeeded, the best design is simulated once more (``record_rollout``; outside the budget,
counted in the result's ``rollout_calls``) and its frames are recorded and published as
``~/rollout/particles`` (sensor_msgs/PointCloud2, one per frame, stamped at the simulated
frame times) and ``~/rollout/markers`` (visualization_msgs/MarkerArray: tool, walls, goal
region and points) in frame ``world``: what Foxglove and RViz show (config/).
Invalid goals are accepted and then aborted with an error code and message (nav2 style), so
the caller always learns why; a goal refused before it runs leaves no bag. Checks, in order,
before anything runs (the first that fails answers):

=============================================  ===================
check                                          error code
=============================================  ===================
``max_concurrent_goals`` runs already going    ``BUSY``
node shutting down                             ``INTERNAL``
``task.name`` a known task                     ``UNKNOWN_TASK``
``task.goal`` the task's size, in its range    ``UNKNOWN_TASK``
``task.backend`` empty or a known backend      ``UNKNOWN_TASK``
``method`` a known method                      ``UNKNOWN_METHOD``
``1 <= budget <= max_budget``                  ``INVALID_BUDGET``
``options_json`` a JSON object of the method's
options, valid values (any depth, any size)    ``INVALID_OPTIONS``
the method's batch ``<= max_batch``            ``INVALID_OPTIONS``
the method's init (e.g. its ``init`` option)   ``INVALID_OPTIONS``
the diffusion prior loads and fits the task    ``INVALID_PRIOR``
=============================================  ===================

Messages are at most 500 characters. Each accepted goal runs in a thread of its own, never in
an executor thread: the executor stays free to deliver evaluator responses, feedback and new
goals, so concurrent goals cannot starve it. Cancel takes effect within the iteration in
flight: a pending evaluation is abandoned, the partial result is recorded. An evaluator that
disappears mid-call is asked again once it is back (within ``unavailable_timeout``), else the
run ends ``SIMULATION_FAILED`` with every completed iteration in the bag. A method that
proposes non-finite designs ends it ``INTERNAL`` (run status ``method_failed``) before any
simulator sees them.

Service ``sample_designs`` (diffdesign_msgs/srv/SampleDesigns): ``n`` designs from the task's
diffusion prior (:meth:`diffdesign_ros.diffusion.prior.Prior.sample`), no simulator call.

With ``prior_dir`` set (the prior_trainer's ``weights_dir``), a diffusion goal or a sample
request that names no ``weights`` uses the newest committed version of its task's prior there
(:func:`diffdesign_ros.diffusion.versions.latest_version`, read at each goal: a new version is
taken without a restart), and the run's bag records it (``custom_data``:
``diffdesign.prior_version``, ``diffdesign.prior_path``, ``diffdesign.prior_sha256``). Until
the folder holds a version, the shipped prior is used.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
import time
from pathlib import Path

import numpy as np
from diffdesign_msgs.action import Optimize
from diffdesign_msgs.msg import DesignBatch, EnergyBatch, TaskSpec
from diffdesign_msgs.srv import Evaluate, SampleDesigns
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.task import Future
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from diffdesign_ros.backends import BACKENDS
from diffdesign_ros.bags import fields, viz
from diffdesign_ros.bags import recorder as rec
from diffdesign_ros.diffusion.prior import (
    WEIGHTS_DIR,
    PriorError,
    allowed_weights,
    load_prior_for,
)
from diffdesign_ros.diffusion.sampling import DEFAULT_STEPS as SAMPLER_STEPS
from diffdesign_ros.diffusion.sampling import get_sampler
from diffdesign_ros.diffusion.versions import latest_version
from diffdesign_ros.nodes.common import (
    ServiceCallCanceled,
    ServiceCallError,
    ServiceGone,
    bounded,
    call_service,
    declare,
    fill,
    qos_profile,
    service_qos,
)
from diffdesign_ros.optim.methods import METHODS
from diffdesign_ros.optim.run import (
    CANCELED,
    MAX_OPTIONS_CHARS,
    SUCCEEDED,
    EvaluationCanceled,
    EvaluationError,
    InvalidBudget,
    UnknownMethod,
    UnknownTask,
    check_goal,
    check_task,
    new_run_id,
    run_optimization,
)

#: Largest ``n`` a SampleDesigns request may ask for.
MAX_SAMPLES = 4096
#: Most sampler steps a SampleDesigns request may ask for.
MAX_STEPS = 1000
#: Sampler of a SampleDesigns request that leaves ``sampler`` empty: DPM-Solver++(2M), whose
#: 12 default steps lie closer to the ODE's solution than DDIM's 32 at 0.4x the time.
DEFAULT_SAMPLER = 'dpm2m'


R = Optimize.Result
S = SampleDesigns.Response
#: Error code of each refusal, by exception class: the first class the error is an
#: instance of answers (so the ValueError of a method's init is INVALID_OPTIONS).
GOAL_ERRORS = ((UnknownTask, R.UNKNOWN_TASK), (UnknownMethod, R.UNKNOWN_METHOD),
               (InvalidBudget, R.INVALID_BUDGET), (PriorError, R.INVALID_PRIOR),
               (ValueError, R.INVALID_OPTIONS))
SAMPLE_ERRORS = ((UnknownTask, S.UNKNOWN_TASK), (PriorError, S.INVALID_PRIOR),
                 (ValueError, S.INVALID_REQUEST))


def _code(table, exc: Exception) -> int:
    return next(code for cls, code in table if isinstance(exc, cls))


class _Refused(Exception):
    """A goal or SampleDesigns request that gets an error code."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


class _Publisher:
    """Run observer: publishes the batches, feedback and best rollout of one goal."""

    def __init__(self, node, spec, task, goal_handle) -> None:
        self.node, self.spec, self.task, self.goal_handle = node, spec, task, goal_handle

    def on_candidates(self, batch) -> None:
        self.node.pubs['candidates'].publish(
            fill(DesignBatch(), fields.candidates_fields(self.spec, batch)))

    def on_energies(self, batch) -> None:
        self.node.pubs['energies'].publish(
            fill(EnergyBatch(), fields.energies_fields(self.spec, batch)))

    def on_iteration(self, p) -> None:
        self.goal_handle.publish_feedback(Optimize.Feedback(
            iteration=p.iteration, calls_used=p.calls_used, best_energy=p.best_energy,
            mean_energy=p.mean_energy))

    def on_rollout(self, rollout) -> None:
        """Publish the scene, then the frames paced at the simulated frame interval.

        Paced in a thread of its own (the run's result does not wait for it), so a live
        viewer sees the water move; the bag holds the same messages with the same stamps.
        """
        markers, clouds = viz.rollout_fields(self.task, rollout, rec.ROLLOUT_FRAME)
        self.node.pubs['rollout_markers'].publish(fill(MarkerArray(), markers))
        pub, stopping = self.node.pubs['rollout_particles'], self.node.stopping

        def pace() -> None:
            start = time.monotonic()
            for k, (_stamp, cloud) in enumerate(clouds):
                # a node shutting down stops the replay: its publisher may be gone next
                if stopping.wait(max(0.0, start + k * rollout.frame_dt - time.monotonic())):
                    return
                pub.publish(fill(PointCloud2(), cloud))

        threading.Thread(target=pace, name='rollout-publisher', daemon=True).start()

    def on_result(self, result) -> None:
        pass  # the node publishes the result after the bag holds it


class DesignServerNode(Node):
    """The design server node: the ``optimize`` action and the ``sample_designs`` service."""

    def __init__(self) -> None:
        """Declare the parameters, create the publishers, the action and the service."""
        super().__init__('design_server')
        self.bag_dir = Path(declare(self, 'bag_dir', 'bags',
                                    'directory of the run bags (relative: to the cwd)'))
        self.record = declare(self, 'record', True, 'record every run to a bag')
        declare(self, 'record_rollout', True,
                "re-simulate each successful run's best design once (outside its budget; the "
                "result's rollout_calls) and publish and record its frames on ~/rollout/*; "
                'read at each goal (may be set while the node runs)', read_only=False)
        self.service_name = declare(self, 'evaluate_service', 'evaluate',
                                    'evaluate service of the evaluator node')
        self.timeout = declare(self, 'evaluate_timeout', 600.0,
                               'seconds to wait for one evaluate call',
                               float_range=(0.1, 86400.0))
        self.max_budget = declare(self, 'max_budget', 100000,
                                  'largest simulator-call budget a goal may ask for',
                                  int_range=(1, 10**9))
        self.default_backend = declare(self, 'default_backend', '',
                                       'backend for goals that leave it empty '
                                       "('' = the evaluator's default)")
        self.max_goals = declare(self, 'max_concurrent_goals', 64,
                                 'goals run at once; more are answered BUSY at once',
                                 int_range=(1, 4096))
        self.max_batch = declare(self, 'max_batch', 256,
                                 "largest batch a method may ask for (the evaluator's "
                                 'max_batch)', int_range=(1, 4096))
        self.unavailable = declare(self, 'unavailable_timeout', 5.0,
                                   'seconds to wait for an evaluator that disappeared '
                                   'before the run fails', float_range=(0.1, 3600.0))
        self.prior_dir = declare(self, 'prior_dir', '',
                                 "folder of prior versions (the prior_trainer's weights_dir): "
                                 "goals without a 'weights' option use its newest ('' = off)")
        dirs = declare(self, 'weights_dirs', '',
                       "more folders a request's 'weights' may name, separated by "
                       f"'{os.pathsep}' (besides the shipped weights and prior_dir)")
        self.weights_roots = [str(WEIGHTS_DIR), *([self.prior_dir] if self.prior_dir else []),
                              *filter(None, dirs.split(os.pathsep))]
        if self.default_backend and self.default_backend not in BACKENDS:
            raise ValueError(f'default_backend must be empty or one of {BACKENDS}')
        group = ReentrantCallbackGroup()
        # responses to many goals' evaluate calls arrive in bursts: a reader that keeps the
        # default 10 would drop some, and their goals would wait out evaluate_timeout
        self.evaluate = self.create_client(Evaluate, self.service_name,
                                           callback_group=group, qos_profile=service_qos())
        # The QoS the bag records for each role is the QoS of its publisher here.
        types = {'goal': Optimize.Goal, 'task': TaskSpec, 'candidates': DesignBatch,
                 'energies': EnergyBatch, 'result': Optimize.Result,
                 'rollout_particles': PointCloud2, 'rollout_markers': MarkerArray}
        self.pubs = {role: self.create_publisher(cls, '~/' + role.replace('_', '/'),
                                                 qos_profile(rec.ROLE_QOS[role]))
                     for role, cls in types.items()}
        self._active: set[str] = set()
        self._active_lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(self.max_goals)
        self.stopping = threading.Event()  # set by request_stop: runs and replays end
        deep = service_qos()
        ActionServer(self, Optimize, 'optimize', self.execute, callback_group=group,
                     goal_service_qos_profile=deep, result_service_qos_profile=deep,
                     cancel_service_qos_profile=deep,
                     goal_callback=lambda _g: GoalResponse.ACCEPT,
                     cancel_callback=lambda _g: CancelResponse.ACCEPT)
        self.create_service(SampleDesigns, 'sample_designs', self.sample_designs,
                            callback_group=group, qos_profile=deep)
        self.get_logger().info(f'design_server ready; bags in {self.bag_dir.resolve()}')

    # ----------------------------------------------------------- lifecycle
    def request_stop(self) -> None:
        """Refuse new goals and let the running ones stop after their iteration."""
        self.stopping.set()

    def busy(self) -> bool:
        """Whether a run is in progress."""
        with self._active_lock:
            return bool(self._active)

    # ----------------------------------------------------------- evaluation
    def _evaluate(self, spec, should_stop, run_id: str = ''):
        task_msg = fill(TaskSpec(), fields.task_fields(spec))

        def ask(req, retry: bool = True):
            """Return the evaluator's response; ask again once if the evaluator came back."""
            try:
                return call_service(self.evaluate, req, self.timeout,
                                    should_stop=should_stop,
                                    wait_for_server=self.unavailable)
            except ServiceCallCanceled as exc:
                raise EvaluationCanceled(str(exc)) from None
            except ServiceGone as exc:
                if not retry:
                    raise EvaluationError(str(exc)) from None
                self.get_logger().warn(f'{exc}; asking again when it is back')
                return ask(req, retry=False)
            except ServiceCallError as exc:
                raise EvaluationError(str(exc)) from None

        def call(designs, iteration, want_gradient: bool, return_frames: bool = False):
            req = Evaluate.Request(task=task_msg, want_gradient=want_gradient,
                                   return_frames=return_frames)
            # the run id lets the evaluator serve goals first come, first served
            fill(req.designs, fields.designs_fields(designs, run_id=run_id, iteration=iteration))
            req.designs.task = task_msg
            resp = ask(req)
            if resp.error_code != Evaluate.Response.NONE:
                raise EvaluationError(f'evaluator error {resp.error_code}: '
                                      f'{resp.error_msg}')
            return resp

        def evaluate(designs, iteration):
            resp = call(designs, iteration, False)
            return list(resp.energies), int(resp.simulator_calls)

        def evaluate_grad(designs, iteration):
            resp = call(designs, iteration, True)
            return list(resp.energies), list(resp.gradients), int(resp.simulator_calls)

        def rollout(designs):
            resp = call(designs, 0, False, return_frames=True)
            frames = np.asarray(resp.frames, np.float32)
            shape = (int(resp.n_frames), int(resp.n_particles), 2)
            if frames.size != math.prod(shape):
                raise EvaluationError(f'evaluator returned {frames.size} frame values, '
                                      f'not {shape}')
            return frames.reshape(shape), int(resp.simulator_calls)

        return evaluate, evaluate_grad, rollout

    # ----------------------------------------------------------- the action
    async def execute(self, goal_handle):
        """Run the goal in a thread of its own; set its final state here, in the executor."""
        if not self._slots.acquire(blocking=False):
            out = self._refuse(R.BUSY, f'{self.max_goals} goals are running '
                               '(max_concurrent_goals); send it again later')
            goal_handle.abort()
            return out
        future = Future(executor=self.executor)
        executor = self.executor

        def work() -> None:
            try:
                outcome = self._execute(goal_handle)
            except Exception as exc:  # noqa: BLE001 - the goal gets a result, the node lives
                outcome = (self._refuse(R.INTERNAL, f'{type(exc).__name__}: {exc}'), 'abort')
            finally:
                self._slots.release()
            future.set_result(outcome)
            if executor is not None:
                executor.wake()

        threading.Thread(target=work, name='optimize-goal', daemon=True).start()
        out, state = await future
        {'succeed': goal_handle.succeed, 'canceled': goal_handle.canceled,
         'abort': goal_handle.abort}[state]()
        return out

    def _refuse(self, code: int, message: str):
        message = bounded(message)
        self.get_logger().warn(f'goal rejected: {message}')
        return R(error_code=code, error_msg=message)

    def _check(self, g):
        """Check a goal (the table of the module docstring); ``(spec, task, prior version)``."""
        if self.stopping.is_set():
            raise _Refused(R.INTERNAL, 'design_server is shutting down')
        try:
            name = g.task.name or (  # a definition may leave the name to itself
                check_task('', (), g.task.definition).name if g.task.definition else '')
            options_json, version = self._with_latest_prior(g.method, name, g.options_json)
            spec, task = check_goal(
                g.task.name, tuple(g.task.goal), g.task.backend, g.method, g.budget,
                options_json, g.seed, max_budget=self.max_budget,
                max_batch=self.max_batch, definition=g.task.definition)
        except ValueError as exc:
            raise _Refused(_code(GOAL_ERRORS, exc), str(exc)) from None
        backend = spec.backend or self.default_backend
        return dataclasses.replace(spec, backend=backend), task, version

    def _with_latest_prior(self, method: str, task: str, options_json: str):
        """``(options_json, version)``: ``weights`` set to ``prior_dir``'s newest version.

        Only for a method with a ``weights`` option that the goal leaves empty, once
        ``prior_dir`` holds a version of the task's prior; otherwise the goal's options as
        they are and None. A ``weights`` the goal names outside the allowed folders, or a
        pointer that names a damaged file, raises PriorError.
        """
        if len(options_json) > MAX_OPTIONS_CHARS:
            return options_json, None  # check_goal refuses it unread
        try:
            options = json.loads(options_json or '{}')
        except (ValueError, RecursionError):
            return options_json, None  # check_goal answers it
        if not isinstance(options, dict):
            return options_json, None
        if isinstance(options.get('weights'), str) and options['weights']:
            allowed_weights(options['weights'], self.weights_roots)  # one message if not
        takes = method in METHODS and any(
            f.name == 'weights' for f in dataclasses.fields(METHODS[method].options_type))
        if not (self.prior_dir and takes) or options.get('weights'):
            return options_json, None
        version = latest_version(self.prior_dir, task)
        if version is None:
            return options_json, None
        return json.dumps({**options, 'weights': str(version.path)}), version

    def _execute(self, goal_handle):
        """Check and run a goal (in its thread); ``(result, final state)``."""
        try:
            spec, task, version = self._check(goal_handle.request)
        except _Refused as exc:
            return self._refuse(exc.code, str(exc)), 'abort'
        run_id = new_run_id(spec.method, spec.task)
        with self._active_lock:
            self._active.add(run_id)
        try:
            return self._run(goal_handle, spec, task, run_id, version)
        except PriorError as exc:  # the prior file changed between the check and the run
            return self._refuse(R.INVALID_PRIOR, str(exc)), 'abort'
        except Exception as exc:  # noqa: BLE001 - the goal gets a result, the node lives
            self.get_logger().error(bounded(f'run {run_id} failed: {exc}'))
            return self._refuse(R.INTERNAL, f'{type(exc).__name__}: {exc}'), 'abort'
        finally:
            with self._active_lock:
                self._active.discard(run_id)

    def _run(self, goal_handle, spec, task, run_id: str, version=None):
        topics = {role: pub.topic_name for role, pub in self.pubs.items()}
        observers = [_Publisher(self, spec, task, goal_handle)]
        bag_path = ''
        if self.record:
            prior = {} if version is None else {
                'diffdesign.prior_version': str(version.version),
                'diffdesign.prior_path': str(version.path),
                'diffdesign.prior_sha256': version.sha256}
            recorder = rec.RunRecorder(self.bag_dir / run_id, spec, run_id, topics,
                                       custom_data=prior)
            observers.insert(0, recorder)  # durable before it is published
            bag_path = str(recorder.path.resolve())
        self.pubs['goal'].publish(fill(Optimize.Goal(), fields.goal_fields(spec)))
        self.pubs['task'].publish(fill(TaskSpec(), fields.task_fields(spec)))
        self.get_logger().info(f'run {run_id}: {spec.method} on {spec.task}, budget '
                               f'{spec.budget}, seed {spec.seed}'
                               + (f', prior version {version.version}' if version else ''))
        start = time.monotonic()

        def should_stop() -> bool:
            return goal_handle.is_cancel_requested or self.stopping.is_set()

        evaluate, evaluate_grad, rollout = self._evaluate(spec, should_stop, run_id)
        result = run_optimization(
            spec, task, evaluate, evaluate_grad=evaluate_grad, observers=tuple(observers),
            run_id=run_id, should_stop=should_stop, max_budget=self.max_budget,
            rollout=rollout if self.get_parameter('record_rollout').value else None)
        out = fill(R(), fields.result_fields(result, bag_path))
        out.error_msg = bounded(out.error_msg)
        self.pubs['result'].publish(out)
        self.get_logger().info(
            f'run {run_id}: {result.status} after {result.iterations} iteration(s), '
            f'{result.calls_used} calls, best energy {result.best_energy:.5f}, '
            f'{time.monotonic() - start:.1f} s; bag {bag_path or "(not recorded)"}')
        if result.status == CANCELED and goal_handle.is_cancel_requested:
            return out, 'canceled'
        return out, 'succeed' if result.status == SUCCEEDED else 'abort'

    # ----------------------------------------------------------- sample_designs
    def sample_designs(self, req, resp):
        """Answer a SampleDesigns request: designs from the prior, or an error code."""
        start = time.perf_counter()
        try:
            designs = self._sample(req)
        except _Refused as exc:
            resp.error_code, resp.error_msg = exc.code, bounded(str(exc))
            self.get_logger().warn(f'sample_designs refused: {resp.error_msg}')
        except Exception as exc:  # noqa: BLE001 - the caller gets a code, the node lives
            resp.error_code = S.INVALID_PRIOR
            resp.error_msg = bounded(f'sampling failed: {type(exc).__name__}: {exc}')
            self.get_logger().error(resp.error_msg)
        else:
            fill(resp.designs, fields.designs_fields(designs))
            resp.designs.header.stamp = self.get_clock().now().to_msg()
            resp.designs.task = req.task
            resp.error_code, resp.error_msg = S.NONE, ''
        resp.seconds = time.perf_counter() - start
        return resp

    def _sample(self, req):
        """Check the request, load the prior, sample; raises _Refused with a code."""
        try:
            task = check_task(req.task.name, tuple(req.task.goal), req.task.definition)
            sampler = req.sampler or DEFAULT_SAMPLER
            get_sampler(sampler)
            n, steps = int(req.n), int(req.steps) or SAMPLER_STEPS[sampler]
            percentile, cfg_scale = float(req.percentile), float(req.cfg_scale)
            if not 1 <= n <= MAX_SAMPLES:
                raise ValueError(f'n must be in [1, {MAX_SAMPLES}], got {n}')
            if not 0.0 <= percentile <= 1.0:
                raise ValueError(f'percentile must be in [0, 1], got {percentile}')
            if not (math.isfinite(cfg_scale) and cfg_scale >= 0.0):
                raise ValueError(f'cfg_scale must be finite and >= 0, got {cfg_scale}')
            if steps > MAX_STEPS:
                raise ValueError(f'steps must be in [0, {MAX_STEPS}] (0 = the sampler\'s '
                                 f'default), got {steps}')
            weights = req.weights
            if weights:
                allowed_weights(weights, self.weights_roots)
            if not weights and self.prior_dir:
                version = latest_version(self.prior_dir, task.name)
                weights = str(version.path) if version else ''
            prior = load_prior_for(weights, task)
            return prior.sample(task, n, percentile=percentile, cfg_scale=cfg_scale,
                                steps=steps, seed=int(req.seed), sampler=sampler)
        except ValueError as exc:
            raise _Refused(_code(SAMPLE_ERRORS, exc), str(exc)) from None
