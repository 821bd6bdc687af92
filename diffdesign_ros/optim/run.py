"""One optimisation run under a simulator-call budget: the loop the design server runs.

``run_optimization`` drives a method of :data:`~diffdesign_ros.optim.methods.METHODS` through
ask -> evaluate -> tell until the budget is spent, the caller asks it to stop (a cancelled
goal) or evaluation fails. It knows nothing of ROS: the design server passes an ``evaluate``
function that calls the evaluator node, and observers that publish and record (the bag
recorder of :mod:`diffdesign_ros.bags` is one). Every observer sees the same arrays and
stamps, so what is published equals what is recorded.

Accounting: one rollout of one design is one simulator call; a batch of B designs costs B.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from diffdesign_ros.backends import BACKENDS
from diffdesign_ros.optim.methods import get_method, parse_options
from diffdesign_ros.physics.tasks import Task, available_tasks, resolve_task

#: Largest budget a run accepts unless the caller passes another ``max_budget``.
DEFAULT_MAX_BUDGET = 100_000


class GoalError(ValueError):
    """A goal (a :class:`RunSpec`) that cannot run; the subclass names the check it failed."""


class UnknownTask(GoalError):
    """The task name, its goal c or its backend is not one the system knows."""


class UnknownMethod(GoalError):
    """The method is not one of ``METHODS``."""


class InvalidBudget(GoalError):
    """The budget is not an integer in ``[1, max_budget]``."""


class InvalidOptions(GoalError):
    """The method options are not a JSON object of the method's options with valid values."""


class EvaluationError(RuntimeError):
    """The energies of a batch could not be computed (simulator failed or unreachable)."""


class EvaluationCanceled(EvaluationError):
    """The caller gave up the evaluation in flight (a cancelled goal): the run ends canceled."""


@dataclass(frozen=True)
class RunSpec:
    """What to optimise: the content of an ``Optimize`` goal.

    Attributes:
        task: task name of the task table.
        goal: goal c of tasks that have one, or None for the task's default.
        backend: simulator backend for energies (``''`` = the evaluator's default).
        method: optimiser name (see ``METHODS``).
        budget: simulator calls the run may spend, >= 1.
        seed: seed of the run's random generator.
        options: method options (see the method's options dataclass).
        definition: the task as canonical definition JSON
            (:func:`~diffdesign_ros.physics.definitions.task_to_definition`) when it is not
            the table entry named ``task``; ``''`` = the table's.

    """

    task: str
    goal: tuple[float, ...] | None = None
    backend: str = ''
    method: str = 'cem'
    budget: int = 256
    seed: int = 0
    options: dict = field(default_factory=dict)
    definition: str = ''

    def resolve(self) -> Task:
        """Resolve the task of this spec (its definition's, else the table's) with its goal c."""
        return resolve_task(self.task, self.goal, self.definition)

    def options_json(self) -> str:
        """Return the options as the JSON object string of the ``Optimize`` goal."""
        return json.dumps(self.options, sort_keys=True) if self.options else ''


#: Longest ``options_json`` a goal may send (characters).
MAX_OPTIONS_CHARS = 65536


def parse_options_json(text: str) -> dict:
    """Parse an ``options_json`` goal field; InvalidOptions unless empty or a JSON object."""
    if len(text) > MAX_OPTIONS_CHARS:
        raise InvalidOptions(f'options_json is longer than {MAX_OPTIONS_CHARS} characters')
    if not text.strip():
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidOptions(f'options_json is not valid JSON: {exc}') from None
    except RecursionError:
        raise InvalidOptions('options_json is nested too deeply') from None
    if not isinstance(value, dict):
        raise InvalidOptions(f'options_json must be a JSON object, '
                             f'got {type(value).__name__}')
    return value


@dataclass(frozen=True)
class Candidates:
    """A batch of candidates proposed at one iteration.

    Attributes:
        run_id: identifier of the run.
        iteration: 0-based iteration.
        designs: float64 ``[B, D]``.
        stamp_ns: wall-clock time of the proposal [ns since the epoch].

    """

    run_id: str
    iteration: int
    designs: np.ndarray
    stamp_ns: int


@dataclass(frozen=True)
class Energies:
    """The energies of one candidate batch.

    Attributes:
        run_id: identifier of the run.
        iteration: 0-based iteration.
        energies: float64 ``[B]`` (lower is better).
        simulator_calls: rollouts spent on the batch (gradient evaluations included).
        compute_seconds: wall-clock seconds of the evaluation.
        stamp_ns: wall-clock time the energies arrived [ns since the epoch].
        gradient_calls: how many of ``simulator_calls`` were gradient evaluations.
        best_energy: lowest energy of the run up to and including this batch.

    """

    run_id: str
    iteration: int
    energies: np.ndarray
    simulator_calls: int
    compute_seconds: float
    stamp_ns: int
    gradient_calls: int = 0
    best_energy: float = float('nan')


@dataclass(frozen=True)
class BestRollout:
    """The rollout of a run's best design, simulated once more at the end for viewers.

    Attributes:
        run_id: identifier of the run.
        design: float64 ``[D]``, the run's best design.
        frames: fluid positions of every frame, float32 ``[F + 1, N, 2]`` (the initial one
            first).
        frame_dt: simulated seconds between two frames.
        stamp_ns: wall-clock time the frames arrived [ns since the epoch]: the first frame's
            stamp; frame k is stamped ``stamp_ns + k * frame_dt``.
        simulator_calls: rollouts it cost (outside the run's budget).

    """

    run_id: str
    design: np.ndarray
    frames: np.ndarray
    frame_dt: float
    stamp_ns: int
    simulator_calls: int


@dataclass(frozen=True)
class Progress:
    """Feedback after an iteration: iterations done, calls used, best and batch-mean energy."""

    iteration: int
    calls_used: int
    best_energy: float
    mean_energy: float


#: Run outcomes; they map one-to-one to ``Optimize.Result`` error codes in the node.
SUCCEEDED, CANCELED, SIMULATION_FAILED = 'succeeded', 'canceled', 'simulation_failed'
#: The method proposed designs no simulator can take (non-finite): ``INTERNAL`` in the node.
METHOD_FAILED = 'method_failed'


@dataclass(frozen=True)
class RunResult:
    """Outcome of a run.

    Attributes:
        run_id: identifier of the run.
        status: ``'succeeded'``, ``'canceled'``, ``'simulation_failed'`` or
            ``'method_failed'``.
        message: human-readable detail (empty on success).
        best_design: float64 ``[D]``, or empty if no batch was evaluated.
        best_energy: energy of ``best_design`` (inf if none).
        calls_used: simulator calls spent.
        iterations: iterations completed (proposal and energies both done).
        stamp_ns: wall-clock end of the run [ns since the epoch].
        gradient_calls: how many of ``calls_used`` were gradient evaluations.
        rollout_calls: rollouts spent on the best design's recorded rollout (not part of
            ``calls_used`` or the budget; 0 without one).

    """

    run_id: str
    status: str
    message: str
    best_design: np.ndarray
    best_energy: float
    calls_used: int
    iterations: int
    stamp_ns: int
    gradient_calls: int = 0
    rollout_calls: int = 0


class RunObserver(Protocol):
    """What a run tells its observers (publishers, the bag recorder, progress bars)."""

    def on_candidates(self, batch: Candidates) -> None:
        """Handle a proposed batch (before it is evaluated)."""

    def on_energies(self, batch: Energies) -> None:
        """Handle the energies of a batch."""

    def on_iteration(self, progress: Progress) -> None:
        """Handle a completed iteration (its candidates and energies are both known)."""

    def on_result(self, result: RunResult) -> None:
        """Handle the end of the run (any status)."""


#: Optional observer method: ``on_rollout(BestRollout)``, called before ``on_result`` when the
#: run was given a ``rollout`` function and succeeded with a best design.
ON_ROLLOUT = 'on_rollout'


#: ``evaluate(designs [B, D], iteration) -> (energies [B], simulator_calls)``
Evaluate = Callable[[np.ndarray, int], tuple[np.ndarray, int]]
#: ``evaluate_grad(designs [B, D], iteration) -> (energies [B], dE/dx [B, D], calls)``
EvaluateGrad = Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray, int]]
#: ``rollout(designs [1, D]) -> (frames [F + 1, N, 2], simulator_calls)``
RolloutFn = Callable[[np.ndarray], tuple[np.ndarray, int]]


def validate_budget(budget: int, max_budget: int = DEFAULT_MAX_BUDGET) -> int:
    """Return the budget as int; InvalidBudget unless ``1 <= budget <= max_budget``."""
    if isinstance(budget, bool) or int(budget) != budget:
        raise InvalidBudget(f'budget must be an integer number of simulator calls, '
                            f'got {budget!r}')
    if not 1 <= int(budget) <= max_budget:
        raise InvalidBudget(f'budget must be between 1 and {max_budget} simulator calls, '
                            f'got {budget}')
    return int(budget)


def _method_of(name: str):
    try:
        return get_method(name)
    except ValueError as exc:
        raise UnknownMethod(str(exc)) from None


def _options_of(method, options: dict):
    try:
        return parse_options(method, options)
    except ValueError as exc:
        raise InvalidOptions(str(exc)) from None


def check_task(name: str, goal, definition: str = '') -> Task:
    """Return the task ``name`` with goal c ``goal`` (empty = its default); else UnknownTask.

    With a ``definition`` (text of one task entry) the task is built from it, see
    :func:`~diffdesign_ros.physics.tasks.resolve_task`.
    """
    if not definition and name not in available_tasks():
        raise UnknownTask(f'unknown task {name!r}; known: {", ".join(available_tasks())} '
                          '(or send the task itself as a definition)')
    try:
        return resolve_task(name, goal, definition)
    except ValueError as exc:
        raise UnknownTask(str(exc)) from None


def spec_definition(task: Task, definition: str) -> str:
    """Return what a run records: canonical JSON for a defined task, else ``''``."""
    if not definition:
        return ''
    from diffdesign_ros.physics.definitions import task_to_definition  # noqa: PLC0415

    return task_to_definition(task)


def check_goal(task: str, goal, backend: str, method: str, budget: int, options_json: str,
               seed: int, *, max_budget: int = DEFAULT_MAX_BUDGET,
               max_batch: int | None = None, definition: str = '') -> tuple[RunSpec, Task]:
    """Check the fields of an ``Optimize`` goal before anything runs; ``(spec, task)``.

    The checks of the design server's table, in its order, the first failure raising: the
    task, its goal c and its backend (UnknownTask), the method (UnknownMethod), the budget
    (InvalidBudget), the options and the method's batch against ``max_batch``
    (InvalidOptions), then the method's init on the task, whose own errors pass through (a
    diffusion prior that does not load or fit: ``PriorError``; any other ValueError: bad
    options). The run loop inits again; the prior is cached.
    """
    the_task = check_task(task, goal, definition)
    if backend and backend not in BACKENDS:
        raise UnknownTask(f'unknown backend {backend!r}; known: {", ".join(BACKENDS)}')
    the_method = _method_of(method)
    validate_budget(budget, max_budget)
    options = parse_options_json(options_json)
    parsed = _options_of(the_method, options)
    if max_batch is not None and the_method.batch_size(parsed) > max_batch:
        raise InvalidOptions(f'{method} asks batches of {the_method.batch_size(parsed)} '
                             f'designs; max_batch is {max_batch}')
    the_method.init(the_task, parsed, int(seed))
    spec = RunSpec(task=the_task.name, goal=the_task.goal if len(goal) else None,
                   backend=backend, method=method, budget=int(budget), seed=int(seed),
                   options=options, definition=spec_definition(the_task, definition))
    return spec, the_task


def new_run_id(method: str, task: str) -> str:
    """Make a unique, file-name-safe run id: ``<utc time>-<task>-<method>-<random>``."""
    stamp = time.strftime('%Y%m%dT%H%M%S', time.gmtime())
    return f'{stamp}-{task}-{method}-{uuid.uuid4().hex[:8]}'


def _check_energies(energies, n: int) -> np.ndarray:
    e = np.asarray(energies, dtype=np.float64).reshape(-1)
    if e.shape != (n,):
        raise EvaluationError(f'evaluator returned {e.size} energies for {n} designs')
    if not np.isfinite(e).all():
        raise EvaluationError('evaluator returned non-finite energies')
    return e


def _check_grads(grads, shape: tuple[int, int]) -> np.ndarray:
    g = np.asarray(grads, dtype=np.float64)
    if g.size != shape[0] * shape[1]:
        raise EvaluationError(f'evaluator returned {g.size} gradient values for designs of '
                              f'shape {shape}')
    g = g.reshape(shape)
    if not np.isfinite(g).all():
        raise EvaluationError('evaluator returned non-finite gradients')
    return g


def run_optimization(spec: RunSpec, task: Task, evaluate: Evaluate | None, *,
                     evaluate_grad: EvaluateGrad | None = None,
                     observers: tuple[RunObserver, ...] = (), run_id: str | None = None,
                     should_stop: Callable[[], bool] = lambda: False,
                     max_budget: int = DEFAULT_MAX_BUDGET,
                     rollout: RolloutFn | None = None) -> RunResult:
    """Run ``spec.method`` on ``task`` until the budget is spent, a stop or a failure.

    Batches a method asks gradients for (Adam; energy-guided diffusion) are evaluated with
    ``evaluate_grad``, others with ``evaluate``; a method that asks for an empty batch ends the
    run (status ``'succeeded'``). Raises ValueError *before anything runs* for an unknown
    method, bad options, a budget outside ``[1, max_budget]`` or a missing evaluate function.
    Failures during the run (``EvaluationError``) end it with status ``'simulation_failed'``;
    a method that proposes non-finite designs (energy guidance driven past float range by a
    huge gradient) ends it with ``'method_failed'`` before they reach a simulator;
    ``should_stop()`` (checked before each iteration) and an evaluate that raises
    ``EvaluationCanceled`` end it with ``'canceled'``. Either way
    the result holds the best design so far, and observers get ``on_result``.

    With ``rollout``, a run that succeeded simulates its best design once more, outside the
    budget (``RunResult.rollout_calls``), and observers with ``on_rollout`` get the frames
    (:class:`BestRollout`) before the result; a rollout that fails leaves the run succeeded
    and says so in its message.
    """
    method = _method_of(spec.method)
    budget = validate_budget(spec.budget, max_budget)
    options = _options_of(method, spec.options)
    if method.uses_gradient(options) and evaluate_grad is None:
        raise ValueError(f'method {method.name!r} needs gradients: give evaluate_grad (a '
                         f'backend with energy_and_grad)')
    if not method.needs_gradient and evaluate is None:
        raise ValueError('no evaluate function given')
    run_id = run_id or new_run_id(spec.method, task.name)
    state = method.init(task, options, int(spec.seed))
    best_x, best_e = np.zeros(0), float('inf')
    calls, grad_total, iteration = 0, 0, 0
    status, message = SUCCEEDED, ''

    while calls < budget:
        if should_stop():
            status, message = CANCELED, f'canceled after {iteration} iteration(s)'
            break
        designs = np.asarray(method.ask(state, budget - calls), dtype=np.float64)
        if len(designs) == 0:  # the method has nothing more to propose
            message = f'method finished after {iteration} iteration(s)'
            break
        bad = ~np.isfinite(designs).all(axis=-1)
        if bad.any():
            status, message = METHOD_FAILED, (
                f'iteration {iteration}: method {spec.method!r} proposed {int(bad.sum())} '
                f'non-finite design(s) of {len(designs)}')
            break
        cand = Candidates(run_id, iteration, designs, time.time_ns())
        for obs in observers:
            obs.on_candidates(cand)
        start = time.perf_counter()
        grads, grad_calls = None, 0
        try:
            if method.asks_gradient(state):
                energies, grads, used = evaluate_grad(designs, iteration)
                grads = _check_grads(grads, designs.shape)
                grad_calls = int(used)
            else:
                energies, used = evaluate(designs, iteration)
            energies = _check_energies(energies, len(designs))
        except EvaluationCanceled:
            status, message = CANCELED, (f'canceled after {iteration} iteration(s), during '
                                         'an evaluation')
            break
        except EvaluationError as exc:
            status, message = SIMULATION_FAILED, f'iteration {iteration}: {exc}'
            break
        seconds = time.perf_counter() - start
        calls += int(used)
        grad_total += grad_calls
        i = int(np.argmin(energies))
        if energies[i] < best_e:
            best_x, best_e = designs[i].copy(), float(energies[i])
        batch = Energies(run_id, iteration, energies, int(used), seconds, time.time_ns(),
                         grad_calls, best_e)
        for obs in observers:
            obs.on_energies(batch)
        state = method.tell(state, designs, energies, grads)
        iteration += 1
        progress = Progress(iteration, calls, best_e, float(energies.mean()))
        for obs in observers:
            obs.on_iteration(progress)

    rollout_calls = 0
    if rollout is not None and status == SUCCEEDED and best_x.size:
        try:
            frames, rollout_calls = _best_rollout(task, rollout, best_x)
        except (EvaluationError, EvaluationCanceled) as exc:
            note = f'best design not re-simulated: {exc}'
            message = f'{message}; {note}' if message else note
        else:
            event = BestRollout(run_id, best_x, frames, task.sim.frame_interval(len(frames)),
                                time.time_ns(), rollout_calls)
            for obs in observers:
                if hasattr(obs, ON_ROLLOUT):
                    obs.on_rollout(event)
    result = RunResult(run_id, status, message, best_x, best_e, calls, iteration,
                       time.time_ns(), grad_total, rollout_calls)
    for obs in observers:
        obs.on_result(result)
    return result


def _best_rollout(task: Task, rollout: RolloutFn, design: np.ndarray):
    """``(frames float32 [F + 1, N, 2], calls)`` of ``design``; EvaluationError if malformed."""
    frames, used = rollout(design[None])
    frames = np.asarray(frames, np.float32)
    if frames.ndim != 3 or frames.shape[-1] != 2 or len(frames) < 1:
        raise EvaluationError(f'rollout frames must have shape [F + 1, N, 2], got '
                              f'{frames.shape}')
    if not np.isfinite(frames).all():
        raise EvaluationError('rollout frames are not finite')
    return frames, int(used)
