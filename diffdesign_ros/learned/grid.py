"""A coarse-grid branch for the GNS: long-range coupling at the cost of a few convolutions.

Why (docs/decisions/gns-grid-branch.md): the ground-truth water is weakly
compressible with a sound speed of 20 units/s, so at impact a pressure wave crosses the whole
fluid block (0.1 units) within one learned step, while the particle graph reaches only
``mp_steps * radius`` = 0.03 units per step. From ground-truth histories the learned step is
unbiased, but in its own rollouts the block's far side does not learn in time that the near
side has hit the tool: the water compacts and loses a third of its speed within ten steps of
impact.

The branch scatters the node latents onto a ``res x res`` grid spanning the walls (particle to
grid with bilinear "tent" weights on the cell centres, as MPM's P2G with linear weights),
runs ``layers`` 3 x 3 convolutions (each widens the reach by one cell), gathers the result
back at the particles (G2P, the same weights) and adds it to the fluid latents:

    v_i <- v_i + W_out G2P_i(CNN(P2G(W_in v) / s, P2G(1) / s)),

with ``s = (res / 128)^2`` a fixed scale (about a full cell's particle count at rest). The
second input channel is the scattered mass, so the grid sees the density of the water. The
grid is fixed to the wall box, so translating the whole scene with its walls changes nothing;
the weights are a partition of unity, so every particle deposits exactly its mass.
"""

from __future__ import annotations

import torch
from torch import nn


def cell_corners(pos: torch.Tensor, box: tuple[float, float, float, float], res: int
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat indices of the 4 cells around each point and their bilinear weights.

    Args:
        pos: points ``[B, N, 2]``.
        box: ``(x_lo, x_hi, y_lo, y_hi)`` that the grid spans, ``res`` cells per side.
        res: cells per side (>= 2).

    Returns:
        ``idx`` long ``[B * N * 4]`` into a flat ``[B * res * res]`` grid (scene-major, row
        ``y``, column ``x``) and ``w`` ``[B * N * 4]``, differentiable in ``pos``; the 4
        weights of a point sum to 1 (points outside the centre lattice are clamped to it).

    """
    b, n = pos.shape[:2]
    xlo, xhi, ylo, yhi = box
    u = (pos[..., 0] - xlo) * (res / (xhi - xlo)) - 0.5  # continuous cell-centre coordinate
    v = (pos[..., 1] - ylo) * (res / (yhi - ylo)) - 0.5
    i0 = u.detach().floor().clamp(0, res - 2)
    j0 = v.detach().floor().clamp(0, res - 2)
    fu, fv = (u - i0).clamp(0, 1), (v - j0).clamp(0, 1)
    i0, j0 = i0.long(), j0.long()
    base = (torch.arange(b, device=pos.device) * (res * res))[:, None] + j0 * res + i0
    idx = torch.stack([base, base + 1, base + res, base + res + 1], -1)  # [B, N, 4]
    w = torch.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], -1)
    return idx.reshape(-1), w.reshape(-1)


def particles_to_grid(values: torch.Tensor, idx: torch.Tensor, w: torch.Tensor, res: int
                      ) -> torch.Tensor:
    """Scatter ``values`` ``[B, N, C]`` with the weights of :func:`cell_corners`.

    Returns ``[B, C, res, res]``: each cell holds the weighted sum of its points' values.
    """
    b, n, c = values.shape
    spread = values[:, :, None, :].expand(b, n, 4, c).reshape(-1, c) * w[:, None]
    grid = values.new_zeros(b * res * res, c).index_add_(0, idx, spread)
    return grid.view(b, res, res, c).permute(0, 3, 1, 2)


def grid_to_particles(grid: torch.Tensor, idx: torch.Tensor, w: torch.Tensor, n: int
                      ) -> torch.Tensor:
    """Bilinear interpolation of ``grid`` ``[B, C, res, res]`` at ``n`` points per scene.

    ``idx``, ``w`` from :func:`cell_corners`; returns ``[B, n, C]``.
    """
    b, c = grid.shape[:2]
    flat = grid.permute(0, 2, 3, 1).reshape(-1, c)
    return (flat.index_select(0, idx) * w[:, None]).view(b, n, 4, c).sum(2)


class GridBranch(nn.Module):
    """``v <- W_out G2P(CNN(P2G(W_in v), mass))`` (module docstring), for all nodes."""

    def __init__(self, latent: int, res: int, layers: int, channels: int) -> None:
        """Create the input/output projections and ``layers`` 3 x 3 convolutions."""
        super().__init__()
        self.res = res
        self.scale = (res / 128.0) ** 2
        self.inp = nn.Linear(latent, channels)
        convs: list[nn.Module] = []
        for k in range(layers):
            convs += [nn.Conv2d(channels + 1 if k == 0 else channels, channels, 3, padding=1),
                      nn.SiLU()]
        self.cnn = nn.Sequential(*convs)
        self.out = nn.Linear(channels, latent)

    def forward(self, v: torch.Tensor, pos: torch.Tensor,
                box: tuple[float, float, float, float]) -> torch.Tensor:
        """Update ``[B, N, latent]`` for node latents ``v`` at positions ``pos`` ``[B, N, 2]``."""
        idx, w = cell_corners(pos, box, self.res)
        h = torch.cat([self.inp(v), v.new_ones(v.shape[:2] + (1,))], -1)
        grid = self.cnn(particles_to_grid(h, idx, w, self.res) * self.scale)
        return self.out(grid_to_particles(grid, idx, w, v.shape[1]))
