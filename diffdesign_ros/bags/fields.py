"""Message fields of the design server's messages, as nested dicts of plain values and arrays.

One builder per message, shared by every side that makes one: the bag recorder writes the
dicts through rosbags (:meth:`~diffdesign_ros.bags.recorder.BagWriter.write`), and the nodes
and the client fill rclpy messages from the same dicts (``nodes.common.fill``), so what is
published, sent and recorded is built from the same values. The run objects are those of
:mod:`diffdesign_ros.optim.run` (``RunSpec``, ``Candidates``, ``Energies``, ``RunResult``).
"""

from __future__ import annotations

import numpy as np

from diffdesign_ros.bags.viz import header


def task_fields(spec, *, definition: bool = True) -> dict:
    """TaskSpec message fields of a :class:`~diffdesign_ros.optim.run.RunSpec`.

    ``definition=False`` leaves the definition out: design and energy batches name their
    task, and the definition travels once a run, in its goal and its latched task message.
    """
    return {'name': spec.task, 'goal': list(spec.goal or ()), 'backend': spec.backend,
            'definition': getattr(spec, 'definition', '') if definition else ''}


def _header(stamp_ns: int) -> dict:
    return header(stamp_ns, '')


def designs_fields(designs: np.ndarray, *, run_id: str = '', iteration: int = 0) -> dict:
    """DesignBatch fields of a design batch float64 ``[B, D]`` (no header, no task)."""
    b, d = designs.shape
    return {'run_id': run_id, 'iteration': iteration, 'batch_size': b, 'dim': d,
            'data': designs.reshape(-1)}


def candidates_fields(spec, batch) -> dict:
    """DesignBatch fields of a :class:`~diffdesign_ros.optim.run.Candidates` event."""
    return {'header': _header(batch.stamp_ns), 'task': task_fields(spec, definition=False),
            **designs_fields(batch.designs, run_id=batch.run_id, iteration=batch.iteration)}


def energies_fields(spec, batch) -> dict:
    """EnergyBatch fields of a :class:`~diffdesign_ros.optim.run.Energies` event."""
    return {'header': _header(batch.stamp_ns), 'run_id': batch.run_id,
            'iteration': batch.iteration, 'task': task_fields(spec, definition=False),
            'energies': batch.energies, 'simulator_calls': batch.simulator_calls,
            'compute_seconds': batch.compute_seconds, 'gradient_calls': batch.gradient_calls,
            'best_energy': float(batch.best_energy),
            'mean_energy': float(np.mean(batch.energies)) if len(batch.energies) else 0.0}


#: Optimize.Result error codes of the run statuses (msg_defs/action/Optimize.action).
STATUS_CODES = {'succeeded': 0, 'simulation_failed': 5, 'canceled': 6, 'method_failed': 7}


def result_fields(result, bag_path: str = '') -> dict:
    """Optimize_Result fields of a :class:`~diffdesign_ros.optim.run.RunResult`."""
    return {'error_code': STATUS_CODES[result.status], 'error_msg': result.message,
            'best_design': np.asarray(result.best_design, np.float64),
            'best_energy': float(result.best_energy), 'calls_used': result.calls_used,
            'gradient_calls': result.gradient_calls, 'iterations': result.iterations,
            'bag_path': bag_path, 'rollout_calls': int(result.rollout_calls)}


def goal_fields(spec) -> dict:
    """Optimize_Goal fields of a :class:`~diffdesign_ros.optim.run.RunSpec`."""
    return {'task': task_fields(spec), 'method': spec.method, 'budget': int(spec.budget),
            'seed': int(spec.seed), 'options_json': spec.options_json()}
