"""Designs and goals in the denoiser's units, and gradients through that change of units.

A design ``x`` with bounds ``[lo, hi]`` per parameter enters the prior as
``u = 2 (x - lo) / (hi - lo) - 1 in [-1, 1]``; an energy gradient follows the chain rule,
``dE/du = dE/dx (hi - lo) / 2``, so guidance is never applied in the wrong units. Goals c are
normalised the same way from the task's in-distribution range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffdesign_ros.physics.tasks import Task


@dataclass(frozen=True)
class DesignScaler:
    """Affine map between design units and ``[-1, 1]`` per parameter.

    Attributes:
        lower: lower bounds ``[D]``.
        upper: upper bounds ``[D]`` (each > lower).

    """

    lower: np.ndarray
    upper: np.ndarray

    @classmethod
    def of(cls, task: Task) -> DesignScaler:
        """Return the scaler of a task's design bounds."""
        return cls(np.asarray(task.lower, np.float64), np.asarray(task.upper, np.float64))

    @property
    def half_range(self) -> np.ndarray:
        """``(hi - lo) / 2``, ``[D]``."""
        return 0.5 * (self.upper - self.lower)

    def to_unit(self, x: np.ndarray) -> np.ndarray:
        """Designs ``[B, D]`` -> ``[-1, 1]`` units."""
        return (np.asarray(x, np.float64) - self.lower) / self.half_range - 1.0

    def from_unit(self, u: np.ndarray, clip: bool = True) -> np.ndarray:
        """``[-1, 1]`` units ``[B, D]`` -> designs; ``clip`` projects onto the bounds first.

        Clipping is the sampler's own box constraint on its proposals (bounds are hard in the
        simulator); user-supplied designs are never clipped.
        """
        u = np.asarray(u, np.float64)
        if clip:
            u = np.clip(u, -1.0, 1.0)
        return self.lower + (u + 1.0) * self.half_range

    def grad_to_unit(self, grad: np.ndarray) -> np.ndarray:
        """``dE/dx [B, D]`` -> ``dE/du`` (chain rule through :meth:`from_unit`)."""
        return np.asarray(grad, np.float64) * self.half_range


def goal_features(task: Task) -> tuple[np.ndarray, bool]:
    """Goal c of ``task`` normalised to its in-distribution range (``[-1, 1]`` inside it).

    Returns ``(features [2], has_goal)``; tasks without a goal give zeros and False.
    """
    if task.goal is None or task.goal_range is None:
        return np.zeros(2), False
    (xl, xh), (yl, yh) = task.goal_range
    lo, hi = np.array([xl, yl]), np.array([xh, yh])
    return 2 * (np.asarray(task.goal, np.float64) - lo) / (hi - lo) - 1.0, True
