"""The learned simulator backend: ``LearnedSimulator.rollout(task, designs[B, D])``.

Rollouts, energies and design gradients through the whole rollout, batched over designs,
with the GNS of :mod:`diffdesign_ros.learned.model`. Kinematic particles are placed on the
tool segments by the differentiable forward kinematics
(:func:`diffdesign_ros.physics.kinematics.tool_segments`), so ``d energy / d design`` flows
through the tool geometry into every step. Weights files are loaded with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.checkpoint import checkpoint as torch_checkpoint

from diffdesign_ros.learned.model import GNS, OBSTACLE, TOOL, GNSConfig
from diffdesign_ros.malloc import retain_freed_memory
from diffdesign_ros.physics.energy import energy as task_energy
from diffdesign_ros.physics.kinematics import tool_segments
from diffdesign_ros.physics.simulator import Rollout
from diffdesign_ros.physics.tasks import Task

WEIGHTS_FORMAT = 'diffdesign_ros.gns'
WEIGHTS_VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / 'weights' / 'gns_default.pt'


# ---------------------------------------------------------------------- weights files
def save_weights(path: str | Path, model: GNS, meta: dict | None = None) -> Path:
    """Write ``model`` (config, parameters, statistics) and ``meta`` to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to('cpu', torch.float32).clone()
             for k, v in model.state_dict().items()}
    torch.save({'format': WEIGHTS_FORMAT, 'version': WEIGHTS_VERSION,
                'config': model.cfg.to_dict(), 'state_dict': state, 'meta': dict(meta or {})},
               path)
    return path


def load_weights(path: str | Path) -> tuple[GNS, dict]:
    """Load a weights file written by :func:`save_weights`; returns ``(model, meta)``.

    Raises ValueError with the reason for a missing, unreadable, corrupt or mismatched file.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f'GNS weights file not found: {path} (train one with '
                         f'`diffdesign train gns` or use the shipped default)')
    try:
        blob = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file becomes one clear error
        raise ValueError(f'{path} is not a readable GNS weights file: '
                         f'{type(exc).__name__}: {str(exc)[:200]}') from exc
    if not isinstance(blob, dict) or blob.get('format') != WEIGHTS_FORMAT:
        raise ValueError(f'{path} is not a GNS weights file (format tag missing)')
    if blob.get('version') != WEIGHTS_VERSION:
        raise ValueError(f'{path} has weights format version {blob.get("version")}, '
                         f'this code reads version {WEIGHTS_VERSION}')
    try:
        cfg = GNSConfig.from_dict(dict(blob['config']))
        model = GNS(cfg)
        state = blob['state_dict']
        model.load_state_dict(state, strict=True)
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        raise ValueError(f'{path} does not match the GNS model: {str(exc)[:300]}') from exc
    for name, tensor in model.state_dict().items():
        if not torch.isfinite(tensor).all():
            raise ValueError(f'{path}: parameter {name} holds NaN or inf')
    model.eval()
    meta = blob.get('meta', {})
    return model, meta if isinstance(meta, dict) else {}


# ---------------------------------------------------------------------- scene geometry
def walls(task: Task) -> tuple[float, float, float, float]:
    """Wall clamp box ``(x_lo, x_hi, y_lo, y_hi)`` of the ground truth (2 cells from the edge)."""
    lo = 2.0 * task.sim.dx
    return (lo, 1.0 - lo, lo, 1.0 - lo)


def _sample_segments(seg: torch.Tensor, length: float, spacing: float) -> torch.Tensor:
    """Points along segments ``[B, K, 2, 2]`` of nominal ``length``, ``[B, K * n, 2]``.

    ``n = ceil(length / spacing) + 1`` points per segment, both ends included; ``n`` depends
    only on the nominal length, never on the design.
    """
    n = max(2, math.ceil(length / spacing - 1e-6) + 1)
    f = torch.linspace(0.0, 1.0, n, dtype=seg.dtype, device=seg.device)
    pts = seg[:, :, None, 0] + f[None, None, :, None] * (seg[:, :, None, 1] - seg[:, :, None, 0])
    return pts.reshape(seg.shape[0], -1, 2)


def scene_geometry(task: Task, designs: torch.Tensor, spacing: float
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Kinematic particles, their types and the collider segments of ``designs`` ``[B, D]``.

    Returns ``kin`` ``[B, Nk, 2]`` (tool particles, differentiable in the design, then
    obstacle particles), ``kin_type`` int64 ``[Nk]`` and ``segments`` ``[B, K + K_obs, 2, 2]``.
    """
    b = designs.shape[0]
    tool = tool_segments(task, designs)
    parts = [_sample_segments(tool, task.tool.segment_length, spacing)]
    types = [torch.full((parts[0].shape[1],), TOOL, dtype=torch.long)]
    segs = [tool]
    obs = task.obstacle_segments()
    if len(obs):
        o = torch.as_tensor(obs, dtype=designs.dtype, device=designs.device)
        lengths = np.linalg.norm(obs[:, 1] - obs[:, 0], axis=-1)
        pts = torch.cat([_sample_segments(o[None, k:k + 1], float(lengths[k]), spacing)
                         for k in range(len(o))], 1)
        parts.append(pts.expand(b, -1, -1))
        types.append(torch.full((pts.shape[1],), OBSTACLE, dtype=torch.long))
        segs.append(o[None].expand(b, -1, -1, -1))
    return torch.cat(parts, 1), torch.cat(types).to(designs.device), torch.cat(segs, 1)


def n_learned_steps(task: Task, cfg: GNSConfig) -> int:
    """Learned steps that cover the task's rollout; ValueError if the stride does not divide."""
    if task.sim.frames % cfg.frame_stride:
        raise ValueError(f'frame_stride {cfg.frame_stride} does not divide the rollout of '
                         f'{task.sim.frames} frames')
    return task.sim.frames // cfg.frame_stride


def rollout_tensor(model: GNS, task: Task, designs: torch.Tensor, *, n_steps: int | None = None,
                   checkpoint: bool = False, record: bool = False
                   ) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Differentiable learned rollout of ``designs`` ``[B, D]`` (a tensor, may require grad).

    Starts from the task's fluid lattice at rest. Returns the final fluid positions
    ``[B, N, 2]`` and, if ``record``, the positions after every learned step (index 0 is the
    initial state). ``checkpoint`` recomputes each step in the backward pass instead of storing
    its activations (memory ``O(steps * state)`` instead of ``O(steps * activations)``).
    """
    cfg = model.cfg
    steps = n_learned_steps(task, cfg) if n_steps is None else int(n_steps)
    kin, kin_type, segs = scene_geometry(task, designs, cfg.kinematic_spacing)
    x0 = torch.as_tensor(task.initial_positions(), dtype=designs.dtype, device=designs.device)
    hist = x0[None, :, None].expand(designs.shape[0], -1, cfg.history + 1, -1).contiguous()
    box, rad = walls(task), task.sim.tool_radius
    traj = [hist[:, :, -1]] if record else []

    def one(h, k, s, nv, snd=None, rcv=None):
        return model.step(h, k, kin_type, s, box, rad, nv, None if snd is None else (snd, rcv))

    for i in range(steps):
        n_valid = torch.full((designs.shape[0],), min(i, cfg.history), dtype=torch.long,
                             device=designs.device)
        if checkpoint and torch.is_grad_enabled():
            # the radius query runs once; the recomputation in the backward pass reuses it
            snd, rcv = model.graph(hist, kin)
            hist = torch_checkpoint(one, hist, kin, segs, n_valid, snd, rcv,
                                    use_reentrant=False)
        else:
            hist = one(hist, kin, segs, n_valid)
        if record:
            traj.append(hist[:, :, -1])
    return hist[:, :, -1], traj


def _history(traj: torch.Tensor, i: int, history: int) -> torch.Tensor:
    """Input history ``[B, N, C + 1, 2]`` of learned step ``i`` from ``traj`` ``[S + 1, B, N, 2]``.

    The rollout starts at rest, so positions before the start are the initial ones.
    """
    idx = torch.arange(i - history, i + 1, device=traj.device).clamp(min=0)
    return traj.index_select(0, idx).permute(1, 2, 0, 3)


class _ReverseSweep(torch.autograd.Function):
    """Final fluid positions of a full rollout, differentiable in the designs only.

    The forward pass runs without autograd and keeps only the fluid positions after every
    step (``[S + 1, B, N, 2]``). The backward pass walks the steps from last to first: it
    rebuilds step ``i`` with autograd from the kept positions (its graph is queried again, the
    same edges), backpropagates the gradient of the step's output into its input history and
    the kinematic particles and collider segments, and frees the step before the next. The
    design gradient is then the chain rule through the forward kinematics, once. This is
    per-step gradient checkpointing done by hand: the same recomputation as
    ``torch.utils.checkpoint``, but the forward pass builds no autograd graph and the memory
    is freed step by step (docs/decisions/gns-reverse-sweep.md).
    Gradients w.r.t. the model's parameters are not computed.
    """

    @staticmethod
    def forward(ctx, designs, model, task, steps):  # noqa: D102 - see the class docstring
        _, frames = rollout_tensor(model, task, designs, n_steps=steps, record=True)
        traj = torch.stack(frames)  # autograd is off inside forward: the plain rollout
        ctx.save_for_backward(designs, traj)
        ctx.model, ctx.task = model, task
        return traj[-1].clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_final):  # noqa: D102 - see the class docstring
        designs, traj = ctx.saved_tensors
        model, task = ctx.model, ctx.task
        cfg = model.cfg
        steps, b = traj.shape[0] - 1, traj.shape[1]
        box, rad = walls(task), task.sim.tool_radius
        with torch.enable_grad():
            d = designs.detach().requires_grad_(True)
            kin, kin_type, segs = scene_geometry(task, d, cfg.kinematic_spacing)
            kin_leaf = kin.detach().requires_grad_(True)
            segs_leaf = segs.detach().requires_grad_(True)
            g_hist = traj.new_zeros((b, traj.shape[2], cfg.history + 1, 2))
            g_hist[:, :, -1] = g_final
            g_kin, g_segs = torch.zeros_like(kin), torch.zeros_like(segs)
            for i in reversed(range(steps)):
                n_valid = torch.full((b,), min(i, cfg.history), dtype=torch.long,
                                     device=traj.device)
                h = _history(traj, i, cfg.history).requires_grad_(True)
                out = model.step(h, kin_leaf, kin_type, segs_leaf, box, rad, n_valid)
                gh, gk, gs = torch.autograd.grad(out, (h, kin_leaf, segs_leaf), g_hist,
                                                 allow_unused=True)
                g_hist = gh
                if gk is not None:
                    g_kin += gk
                if gs is not None:
                    g_segs += gs
            (g_d,) = torch.autograd.grad((kin, segs), d, (g_kin, g_segs), allow_unused=True)
        return (torch.zeros_like(designs) if g_d is None else g_d), None, None, None


def rollout_final(model: GNS, task: Task, designs: torch.Tensor, *,
                  n_steps: int | None = None) -> torch.Tensor:
    """Return the final fluid positions ``[B, N, 2]`` of ``designs`` ``[B, D]`` (reverse sweep).

    The same values as :func:`rollout_tensor`; differentiable once in ``designs`` (a second
    derivative raises) with memory ``O(steps * B * N)``, see :class:`_ReverseSweep`. The
    model must be frozen: ValueError if a parameter requires grad while grad is enabled.
    """
    if torch.is_grad_enabled() and any(p.requires_grad for p in model.parameters()):
        raise ValueError('rollout_final differentiates in the designs only, but the model has '
                         'trainable parameters, whose gradients it would silently drop: freeze '
                         'the model (model.requires_grad_(False)) or use rollout_tensor(..., '
                         'checkpoint=True)')
    steps = n_learned_steps(task, model.cfg) if n_steps is None else int(n_steps)
    return _ReverseSweep.apply(designs, model, task, steps)


class LearnedSimulator:
    """The learned GNS simulator: same contract as the ground truth, plus design gradients."""

    name = 'learned'

    def __init__(self, weights: str | Path | None = None, *, dtype: torch.dtype = torch.float32,
                 checkpoint: bool = True, max_batch: int = 64,
                 density_limit: float | None = None, retain_memory: bool = False) -> None:
        """Load ``weights`` (default: the shipped file); ValueError if it is bad.

        ``checkpoint``: design gradients by the reverse sweep of :func:`rollout_final`
        (memory per step: the fluid positions), else through one autograd graph of the whole
        rollout (memory per step: all activations, about 0.2 GB for 16 Contain designs).
        ``density_limit`` replaces the weights' own ``GNSConfig.density_limit`` (0 = off), to
        measure what the density projection does to a trained model. The model is frozen
        (no parameter gradients): the simulator differentiates with respect to designs only.
        ``retain_memory`` (opt-in) keeps freed memory in the process for reuse
        (:func:`diffdesign_ros.malloc.retain_freed_memory`, process-wide glibc
        settings): measured 1.24x faster forward rollouts with one weights file and 0.9x
        with another (docs/decisions/gns-reverse-sweep.md), so it is off by default.
        """
        if retain_memory:
            retain_freed_memory()
        self.weights_path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
        self.model, self.meta = load_weights(self.weights_path)
        self.model.requires_grad_(False)
        if density_limit is not None:  # GNSConfig refuses a negative bound
            self.model.cfg = replace(self.model.cfg, density_limit=float(density_limit))
        self.model.to(dtype)
        self.dtype = dtype
        self.checkpoint = checkpoint
        self.max_batch = int(max_batch)

    @property
    def config(self) -> GNSConfig:
        """Architecture of the loaded model."""
        return self.model.cfg

    def _x(self, task: Task, designs) -> np.ndarray:
        return task.validate_designs(designs)

    def rollout(self, task: Task, designs: np.ndarray, *, return_frames: bool = False,
                progress: bool = False) -> Rollout:
        """Roll out ``designs`` ``[B, D]``; frames (if asked) every ``frame_stride`` frames.

        ``frames`` then has shape ``[S + 1, B, N, 2]`` with ``S`` learned steps.
        """
        del progress  # a full learned rollout takes seconds
        x = self._x(task, designs)
        finals, frames = [], []
        with torch.no_grad():
            for i in range(0, len(x), self.max_batch):
                d = torch.as_tensor(x[i:i + self.max_batch], dtype=self.dtype)
                final, traj = rollout_tensor(self.model, task, d, record=return_frames)
                finals.append(final.float().numpy())
                if return_frames:
                    frames.append(torch.stack(traj).float().numpy())
        from diffdesign_ros.physics.kinematics import collider_segments  # noqa: PLC0415

        return Rollout(final_positions=np.concatenate(finals),
                       frames=np.concatenate(frames, 1) if return_frames else None,
                       segments=collider_segments(task, x), n_tool_segments=task.tool.n_segments)

    def energy(self, task: Task, designs: np.ndarray) -> np.ndarray:
        """Learned energy of every design, float64 ``[B]``."""
        return task_energy(task, self.rollout(task, designs).final_positions)

    def energy_and_grad(self, task: Task, designs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Learned energies ``[B]`` and their gradients w.r.t. the designs ``[B, D]``."""
        x = self._x(task, designs)
        es, gs = [], []
        for i in range(0, len(x), self.max_batch):
            d = torch.tensor(x[i:i + self.max_batch], dtype=self.dtype, requires_grad=True)
            with torch.enable_grad():
                if self.checkpoint:
                    final = rollout_final(self.model, task, d)
                else:
                    final, _ = rollout_tensor(self.model, task, d)
                e = task_energy(task, final)
                (g,) = torch.autograd.grad(e.sum(), d)
            es.append(e.detach().double().numpy())
            gs.append(g.double().numpy())
        return np.concatenate(es), np.concatenate(gs)
