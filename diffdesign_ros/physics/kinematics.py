"""Forward kinematics of the tools: design vectors to line segments.

Pure, differentiable torch functions: the learned simulator's gradients flow through them
(the tool particles of the GNS are placed on these segments). Shapes use ``B`` designs,
``T`` tools, ``S`` segments per tool and ``K = T * S`` segments in all.
"""

from __future__ import annotations

import numpy as np
import torch

from diffdesign_ros.physics.tasks import Task


def split_design(task: Task, designs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split designs ``[B, D]`` into joint angles ``[B, T, S]`` and tool shifts ``[B, T, 2]``."""
    b = designs.shape[0]
    t, s = task.tool.n_tools, task.tool.segments
    zeros = designs.new_zeros
    if task.tool.kind == 'multi':
        return zeros((b, t, s)), designs.reshape(b, t, 2)
    angles = designs[:, :s].reshape(b, 1, s)
    shift = designs[:, s:s + 2].reshape(b, 1, 2) if task.shift else zeros((b, 1, 2))
    return angles, shift


def chain_vertices(angles: torch.Tensor, anchors: torch.Tensor,
                   segment_length: float) -> torch.Tensor:
    """Vertices of articulated chains from relative joint angles.

    The heading of segment k is ``sum_{j <= k} angles[..., j]`` (angle 0 is the +x direction),
    and vertex k + 1 is vertex k plus ``segment_length * (cos, sin)(heading_k)``.

    Args:
        angles: relative joint angles ``[B, T, S]`` in radians.
        anchors: first vertex of every chain, ``[B, T, 2]``.
        segment_length: length of every segment.

    Returns:
        Vertices ``[B, T, S + 1, 2]``.

    """
    heading = torch.cumsum(angles, dim=-1)
    steps = segment_length * torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
    offsets = torch.cat([torch.zeros_like(steps[..., :1, :]), torch.cumsum(steps, dim=-2)],
                        dim=-2)
    return anchors[..., None, :] + offsets


def tool_vertices(task: Task, designs: torch.Tensor) -> torch.Tensor:
    """Vertices of the task's tools for each design, ``[B, T, S + 1, 2]``."""
    angles, shift = split_design(task, designs)
    base = torch.as_tensor(task.tool.base_anchors(), dtype=designs.dtype,
                           device=designs.device)
    return chain_vertices(angles, base[None] + shift, task.tool.segment_length)


def tool_segments(task: Task, designs: torch.Tensor) -> torch.Tensor:
    """Tool segments for each design, ``[B, K, 2, 2]`` (segment, end point, xy)."""
    v = tool_vertices(task, designs)
    seg = torch.stack([v[:, :, :-1], v[:, :, 1:]], dim=-2)  # [B, T, S, 2, 2]
    return seg.reshape(designs.shape[0], -1, 2, 2)


def collider_segments(task: Task, designs: np.ndarray) -> np.ndarray:
    """Tool segments followed by the static obstacle segments, ``[B, K + K_obs, 2, 2]``.

    ``designs`` must already be validated (``task.validate_designs``).
    """
    with torch.no_grad():
        seg = tool_segments(task, torch.as_tensor(designs, dtype=torch.float64)).numpy()
    obs = task.obstacle_segments()
    if len(obs):
        seg = np.concatenate([seg, np.broadcast_to(obs, (seg.shape[0], *obs.shape))], axis=1)
    return seg
