"""The paper's RBF energy on the final fluid state, as a cost to minimise.

Appendix "Particle environments": ``E(x) = sum_p exp(-||x_p^t - x_p^*|| / sigma)`` over
particles p of the last frame. Particles are indistinguishable, so pairing particle p with
the p-th goal point is arbitrary; this package uses the expectation of that sum over random
pairings, i.e. every particle against every goal point, which is permutation invariant and
smooth in the particle positions. Negated and normalised by particle count (and goal count)
it is a cost in ``[-1, 0]``: -1 means every particle sits on every goal point.
"""

from __future__ import annotations

import numpy as np
import torch

from diffdesign_ros.physics.tasks import Task


def kernel_mean(a: torch.Tensor, b: torch.Tensor, sigma: float) -> torch.Tensor:
    """Mean of ``exp(-||a_i - b_j|| / sigma)`` over all pairs of ``[B, N, 2]`` and ``[B, M, 2]``.

    Returns ``[B]``; differentiable (the distance has a 1e-12 floor under its square root).
    """
    diff = a[:, :, None, :] - b[:, None, :, :]  # [B, N, M, 2]
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-12)
    return torch.exp(-dist / sigma).mean(dim=(1, 2))


def rbf_energy(positions: torch.Tensor, goals: torch.Tensor, sigma: float) -> torch.Tensor:
    """Cost of final positions ``[B, N, 2]`` against goal points ``[G, 2]``; returns ``[B]``.

    ``E = -(1 / (N G)) sum_p sum_g exp(-||x_p - g|| / sigma)``, differentiable in positions.
    """
    return -kernel_mean(positions, goals[None].expand(len(positions), -1, -1), sigma)


def kernel_mmd2(x: torch.Tensor, y: torch.Tensor, sigma: float) -> torch.Tensor:
    """Squared maximum mean discrepancy of particle sets ``[B, N, 2]`` and ``[B, M, 2]``; ``[B]``.

    Under the energy's own kernel ``k(a, b) = exp(-||a - b|| / sigma)`` (positive definite):
    ``MMD^2 = mean k(x, x') + mean k(y, y') - 2 mean k(x, y)``. It bounds the energy error for
    *every* goal set: ``|E(x) - E(y)| <= MMD(x, y)``, since the energy is minus the inner
    product of the particles' and the goals' kernel mean embeddings, and the goals' embedding
    has norm <= 1 (Cauchy-Schwarz). Invariant to the order of the particles.
    """
    return kernel_mean(x, x, sigma) + kernel_mean(y, y, sigma) - 2 * kernel_mean(x, y, sigma)


def energy(task: Task, final_positions) -> np.ndarray | torch.Tensor:
    """Energy of ``final_positions`` ``[B, N, 2]`` for ``task``, ``[B]``.

    Returns a torch tensor (keeping the graph) for a tensor input, float64 NumPy otherwise.
    """
    if isinstance(final_positions, torch.Tensor):
        goals = torch.as_tensor(task.goal_points(), dtype=final_positions.dtype,
                                device=final_positions.device)
        return rbf_energy(final_positions, goals, task.sigma)
    pos = np.asarray(final_positions, np.float64)
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f'final positions must have shape [B, N, 2], got {pos.shape}')
    with torch.no_grad():
        out = rbf_energy(torch.from_numpy(pos), torch.from_numpy(task.goal_points()),
                         task.sigma)
    return out.numpy()
