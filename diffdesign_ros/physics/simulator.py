"""Ground-truth simulator: ``rollout(task, designs[B, D]) -> Rollout``.

Wraps the batched MLS-MPM solver (:mod:`diffdesign_ros.physics.mpm`): validates the designs,
places tools by forward kinematics, runs ``frames x substeps_per_frame`` substeps for all B
designs in single kernel launches, and returns final (optionally every frame's) positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm import MPMSolver
from diffdesign_ros.physics.tasks import Task


@dataclass
class Rollout:
    """Result of rolling out ``B`` designs of one task.

    Attributes:
        final_positions: fluid positions of the last frame, float32 ``[B, N, 2]``.
        frames: positions of every frame including the initial one, float32
            ``[F + 1, B, N, 2]``, or None if not requested.
        segments: collider segments, tools first then obstacles, ``[B, K + K_obs, 2, 2]``.
        n_tool_segments: K, the number of tool segments at the front of ``segments``.

    """

    final_positions: np.ndarray
    frames: np.ndarray | None
    segments: np.ndarray
    n_tool_segments: int


class GroundTruthSimulator:
    """The ground-truth MLS-MPM water simulator (the paper's data came from Taichi MPM)."""

    name = 'ground_truth'

    def __init__(self) -> None:
        """Create a simulator; solvers are built lazily per (settings, batch, particles)."""
        self._solvers: dict[tuple, MPMSolver] = {}

    def _solver(self, task: Task, batch: int, n: int) -> MPMSolver:
        key = (task.sim, batch, n, task.particle_volume())
        if key not in self._solvers:
            self._solvers.clear()  # keep one set of grids; they are cheap to rebuild
            self._solvers[key] = MPMSolver(task.sim, batch, n, task.particle_volume())
        return self._solvers[key]

    def rollout(self, task: Task, designs: np.ndarray, *, return_frames: bool = False,
                frames: int | None = None, progress: bool = False) -> Rollout:
        """Simulate every design of ``designs`` ``[B, D]`` for ``frames`` frames (default: task).

        Raises ValueError for invalid designs (see ``Task.validate_designs``).
        """
        x = task.validate_designs(designs)
        n_frames = task.sim.frames if frames is None else int(frames)
        if n_frames < 0:
            raise ValueError(f'frames must be >= 0, got {frames}')
        seg = collider_segments(task, x)
        pos0 = task.initial_positions()
        solver = self._solver(task, x.shape[0], pos0.shape[0])
        state = solver.init_state(pos0)
        col = solver.colliders(seg)
        record = [state.positions()] if return_frames else None
        steps = range(n_frames)
        if progress:
            from tqdm import tqdm  # noqa: PLC0415 - optional UI dependency

            steps = tqdm(steps, desc=f'simulate {task.name} B={x.shape[0]}', unit='frame')
        for _ in steps:
            solver.advance(state, col, task.sim.substeps_per_frame)
            if record is not None:
                record.append(state.positions())
        final = state.positions()
        if not np.isfinite(final).all():
            raise RuntimeError('MPM rollout produced non-finite positions (unstable settings)')
        return Rollout(final_positions=final,
                       frames=np.stack(record) if record is not None else None,
                       segments=seg, n_tool_segments=task.tool.n_segments)

    def energy(self, task: Task, designs: np.ndarray) -> np.ndarray:
        """Ground-truth energy of every design, float64 ``[B]`` (one rollout each)."""
        return energy(task, self.rollout(task, designs).final_positions)
