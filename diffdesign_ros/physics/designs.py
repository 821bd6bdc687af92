"""Structured designs for chain tools: cups and ramps from segment headings.

Useful as data for the learned simulator, as test fixtures (a cup must hold water) and as a
reference point for energies. Headings are absolute segment directions in rad (0 = +x);
joint angles are their differences, so every turn must respect the task's joint bound.
"""

from __future__ import annotations

import numpy as np

from diffdesign_ros.physics.tasks import Task

HALF_PI = np.pi / 2


def headings_to_design(task: Task, headings, shift=(0.0, 0.0)) -> np.ndarray:
    """Turn absolute segment headings ``[S]`` (and a shift) into one design ``[D]``.

    Raises ValueError if the task has no chain tool, the length is wrong, or a turn exceeds
    the joint-angle bound.
    """
    if task.tool.kind != 'chain':
        raise ValueError(f'task {task.name!r} has no articulated chain tool')
    h = np.asarray(headings, np.float64)
    if h.shape != (task.tool.segments,):
        raise ValueError(f'need {task.tool.segments} headings, got shape {h.shape}')
    angles = np.diff(h, prepend=0.0)
    design = np.concatenate([angles, np.asarray(shift, np.float64)]) if task.shift else angles
    if not task.shift and np.any(np.asarray(shift) != 0):
        raise ValueError(f'task {task.name!r} has no shift')
    return task.validate_designs(design[None])[0]


def _ramp(start: float, end: float, max_turn: float) -> list[float]:
    """Headings after ``start`` up to and including ``end``, turning <= ``max_turn`` a joint."""
    n = max(1, int(np.ceil(abs(end - start) / max_turn - 1e-9)))
    return [start + (end - start) * k / n for k in range(1, n + 1)]


def cup_headings(task: Task, n_down: int, n_bottom: int, n_lead: int = 0,
                 lead_heading: float = 0.0) -> np.ndarray:
    """Headings of a cup: optional lead, a wall down, a flat bottom, a wall up to the end.

    ``n_down`` and ``n_bottom`` count the vertical and flat segments (each >= 1); turns are
    split into as many joints as the joint bound needs; all remaining segments form the
    rising wall. Raises ValueError if the parts do not fit into the tool's segments.
    """
    if n_down < 1 or n_bottom < 1 or n_lead < 0:
        raise ValueError('a cup needs n_down >= 1, n_bottom >= 1 and n_lead >= 0')
    step = task.joint_angle_bound
    h: list[float] = [lead_heading] * n_lead
    h += _ramp(h[-1] if h else 0.0, -HALF_PI, step) + [-HALF_PI] * (n_down - 1)
    h += _ramp(-HALF_PI, 0.0, step) + [0.0] * (n_bottom - 1)
    h += _ramp(0.0, HALF_PI, step)
    rest = task.tool.segments - len(h)
    if rest < 0:
        raise ValueError(f'cup with n_lead={n_lead}, n_down={n_down}, n_bottom={n_bottom} '
                         f'does not fit into {task.tool.segments} segments')
    return np.asarray(h + [HALF_PI] * rest)


def cup_design(task: Task, n_down: int = 2, n_bottom: int = 4, n_lead: int = 0,
               lead_heading: float = 0.0, shift=(0.0, 0.0)) -> np.ndarray:
    """Return a cup-shaped tool design ``[D]`` (see :func:`cup_headings`)."""
    return headings_to_design(task, cup_headings(task, n_down, n_bottom, n_lead, lead_heading),
                              shift)
