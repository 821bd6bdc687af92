"""Ground-truth simulator: ``rollout(task, designs[B, D]) -> Rollout``.

Wraps a batched MLS-MPM solver (Taichi by default, :mod:`diffdesign_ros.physics.mpm_taichi`;
Warp in :mod:`diffdesign_ros.physics.mpm_warp`): validates the designs,
places tools by forward kinematics, runs ``frames x substeps_per_frame`` substeps for all B
designs in single kernel launches, and returns final (optionally every frame's) positions.

:meth:`GroundTruthSimulator.energy_and_grad` gives exact design gradients of the ground truth:
the same physics on the differentiable Warp MLS-MPM (:mod:`diffdesign_ros.physics.mpm_diff`),
reverse mode through the rollout, then through the torch forward kinematics (design -> tool
segments).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.kinematics import collider_segments, tool_segments
from diffdesign_ros.physics.tasks import Task

#: Engines of the ground-truth MLS-MPM; all give bit-identical results (tested).
ENGINES = ('taichi', 'warp')
DEFAULT_ENGINE = 'taichi'  # ~1.5x faster than Warp on this scene (BENCHMARKS.md)


@dataclass(frozen=True)
class GradOptions:
    """How :meth:`GroundTruthSimulator.energy_and_grad` backpropagates through the rollout.

    Attributes:
        window: backpropagate through the last ``window`` frames only (None: all frames).
        clip: at every frame boundary, rescale each design's state adjoint to at most
            ``clip`` times the norm of ``dE/d(final positions)`` (None: no clipping).
        dtype: ``'float32'`` (the engines' arithmetic) or ``'float64'``.
        samples: with ``samples >= 2`` (even), the gradient is the mean of the gradients at
            ``samples`` antithetic perturbations ``x +- sigma * eps`` (eps standard normal,
            clipped into the bounds): the gradient of the energy smoothed at scale ``sigma``,
            at ``samples`` times the cost. The energy stays the unperturbed one.
        sigma: perturbation scale in design units (rad for joint angles).
        seed: seed of the perturbations.
        workers: threads that share the batch (contiguous slices, one differentiable solver
            each); None: as many as the CPUs this process may use, at most the batch. The
            numbers do not depend on it (bit for bit), only the wall time.

    """

    window: int | None = None
    clip: float | None = None
    dtype: str = 'float32'
    samples: int = 1
    sigma: float = 0.0
    seed: int = 0
    workers: int | None = None


DEFAULT_GRAD = GradOptions()


def make_solver(engine: str, sim, batch: int, n_particles: int, particle_volume: float):
    """Construct the MLS-MPM solver of ``engine`` (``'taichi'`` or ``'warp'``)."""
    if engine == 'taichi':
        from diffdesign_ros.physics.mpm_taichi import TaichiMPMSolver  # noqa: PLC0415

        return TaichiMPMSolver(sim, batch, n_particles, particle_volume)
    if engine == 'warp':
        from diffdesign_ros.physics.mpm_warp import MPMSolver  # noqa: PLC0415

        return MPMSolver(sim, batch, n_particles, particle_volume)
    raise ValueError(f'unknown MPM engine {engine!r}; known engines: {", ".join(ENGINES)}')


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

    def __init__(self, engine: str = DEFAULT_ENGINE, grad: GradOptions = DEFAULT_GRAD) -> None:
        """Create a simulator on ``engine``; solvers are built lazily per (settings, batch).

        ``grad`` is how :meth:`energy_and_grad` differentiates unless a call says otherwise.
        """
        if engine not in ENGINES:
            raise ValueError(f'unknown MPM engine {engine!r}; known engines: '
                             f'{", ".join(ENGINES)}')
        self.engine = engine
        self.grad = grad
        self._solvers: dict[tuple, object] = {}
        self._diff_solvers: dict[tuple, object] = {}

    def _solver(self, task: Task, batch: int, n: int):
        key = (task.sim, batch, n, task.particle_volume())
        if key not in self._solvers:
            self._solvers.clear()  # keep one set of grids; they are cheap to rebuild
            self._solvers[key] = make_solver(self.engine, task.sim, batch, n,
                                             task.particle_volume())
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

    def _diff_solver(self, task: Task, batch: int, n: int, n_seg: int, dtype: str,
                     workers: int | None):
        from diffdesign_ros.physics.mpm_diff import SplitDiffMPM, default_workers  # noqa: PLC0415

        workers = default_workers(batch) if workers is None else int(workers)
        # the number of frames is an argument of the rollout, not of the buffers
        key = (replace(task.sim, frames=1), batch, n, task.particle_volume(), n_seg, dtype,
               workers)
        if key not in self._diff_solvers:
            self._diff_solvers.clear()  # one set of buffers, as for the forward solvers
            self._diff_solvers[key] = SplitDiffMPM(task.sim, batch, n, task.particle_volume(),
                                                   n_seg, dtype=dtype, workers=workers)
        return self._diff_solvers[key]

    def energy_and_grad(self, task: Task, designs: np.ndarray, *, frames: int | None = None,
                        options: GradOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth energies ``[B]`` and their gradients w.r.t. the designs ``[B, D]``.

        The energy is the one of :meth:`energy` (same physics, same float32 rollout as the
        Taichi engine, to rounding); ``dE/dx`` is reverse mode through the rollout of
        :mod:`~diffdesign_ros.physics.mpm_diff` and the forward kinematics, with the
        truncation, clipping and smoothing of ``options`` (default: the simulator's
        ``grad``). ``frames`` shortens the rollout (default: the
        task's). Raises ValueError for invalid designs (as :meth:`energy`), RuntimeError for a
        non-finite rollout or gradient.
        """
        x = task.validate_designs(designs)
        n_frames = task.sim.frames if frames is None else int(frames)
        if n_frames < 0:
            raise ValueError(f'frames must be >= 0, got {frames}')
        options = self.grad if options is None else options
        if options.samples > 1:
            return self._smoothed_energy_and_grad(task, x, n_frames, options)
        return self._energy_and_grad(task, x, n_frames, options)

    def _smoothed_energy_and_grad(self, task: Task, x: np.ndarray, n_frames: int,
                                  options: GradOptions) -> tuple[np.ndarray, np.ndarray]:
        """Energy ``[B]`` of ``x``; mean gradient ``[B, D]`` over antithetic perturbations."""
        m = int(options.samples)
        if m % 2 or not options.sigma > 0:
            raise ValueError('smoothing needs an even number of samples and sigma > 0')
        b, d = x.shape
        eps = np.random.default_rng(options.seed).standard_normal((b, m // 2, d))
        xs = x[:, None] + options.sigma * np.concatenate([eps, -eps], axis=1)
        xs = np.clip(xs, task.lower, task.upper).reshape(b * m, d)
        _, g = self._energy_and_grad(task, xs, n_frames, replace(options, samples=1))
        e = energy(task, self.rollout(task, x, frames=n_frames).final_positions)
        return e, g.reshape(b, m, d).mean(1)

    def _energy_and_grad(self, task: Task, x: np.ndarray, n_frames: int,
                         options: GradOptions) -> tuple[np.ndarray, np.ndarray]:
        """One reverse-mode pass for validated designs ``x [B, D]``."""
        d = torch.tensor(x, dtype=torch.float64, requires_grad=True)
        with torch.enable_grad():
            tool = tool_segments(task, d)  # [B, K, 2, 2]
        obs = task.obstacle_segments()
        seg = tool.detach().numpy()
        if len(obs):
            seg = np.concatenate([seg, np.broadcast_to(obs, (len(x), *obs.shape))], axis=1)
        pos0 = task.initial_positions()
        solver = self._diff_solver(task, len(x), len(pos0), seg.shape[1], options.dtype,
                                   options.workers)
        rec = solver.forward(pos0, seg, n_frames)
        final = rec.final_positions()
        if not np.isfinite(final).all():
            raise RuntimeError('MPM rollout produced non-finite positions (unstable settings)')
        pos = torch.tensor(final, dtype=torch.float64, requires_grad=True)
        with torch.enable_grad():
            e = energy(task, pos)
            (adj_x,) = torch.autograd.grad(e.sum(), pos)
        dseg = solver.backward(rec, adj_x.numpy(), window=options.window, clip=options.clip)
        (g,) = torch.autograd.grad(tool, d, grad_outputs=torch.from_numpy(
            np.ascontiguousarray(dseg[:, :tool.shape[1]])))
        g = g.numpy()
        if not np.isfinite(g).all():
            raise RuntimeError('the MPM gradient is not finite')
        return e.detach().numpy().astype(np.float64), g.astype(np.float64)
