"""Encode-process-decode graph network simulator (GNS, Sanchez-Gonzalez et al. 2020).

One learned step advances the fluid by ``frame_stride`` ground-truth frames. Nodes are the
fluid particles (updated) followed by kinematic particles sampled on the tool and obstacle
segments (positions from the differentiable forward kinematics; they only send messages).

* Node features: the last ``history`` velocities (displacements per learned step, normalised
  by data statistics) with one flag each saying whether that velocity is real or padding before
  the start (the fluid starts at rest in the air, which locally looks like fluid resting on a
  tool), distances to the four walls (clipped at ``collider_radius``), the vector to the
  closest collider point (tool or obstacle capsule axis, scaled by a smooth cutoff that vanishes
  at ``collider_radius``) and a learned particle-type embedding (fluid, tool, obstacle).
* Edge features: relative displacement ``(x_s - x_r) / R`` and distance ``|x_s - x_r| / R``.
* Processor: ``mp_steps`` rounds of residual edge and node updates (MeshGraphNets style);
  messages are summed at the receiver weighted by a smooth cutoff ``(1 - (d / R)^2)^2``, so the
  learned dynamics are continuous when edges enter or leave the radius.
* Optional coarse-grid branch (``grid_res > 0``, :mod:`diffdesign_ros.learned.grid`): after
  the first message-passing step (or each of the first ``grid_passes``, with their own
  weights), node latents and mass go to a grid over the walls, through a few convolutions and
  back into the fluid latents, for the long-range coupling of a pressure wave that the
  particle graph (``mp_steps * radius``) cannot reach in one step.
* Decoder: fluid latent to normalised acceleration; semi-implicit Euler integration
  ``v' = v + a``, ``x' = x + v'`` (in units of one learned step), then, if
  ``density_limit`` is set, a projection that keeps the fluid's kernel density below it
  (:func:`limit_density`), and the same hard constraints as the ground truth (no crossing of a
  collider segment within a step, capsule projection out of colliders, wall clamp).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import torch
from torch import nn

from diffdesign_ros.learned.graph import radius_graph
from diffdesign_ros.learned.grid import GridBranch

FLUID, TOOL, OBSTACLE = 0, 1, 2
N_TYPES = 3


@dataclass(frozen=True)
class GNSConfig:
    """Architecture and time discretisation of the learned simulator."""

    latent: int = 32  # latent size of every MLP
    mp_steps: int = 2  # message-passing steps M
    radius: float = 0.015  # connectivity radius R (unit-square domain)
    collider_radius: float = 0.04  # walls and colliders are seen up to this distance
    frame_stride: int = 1  # one learned step = frame_stride ground-truth frames
    history: int = 3  # C: number of past velocities in the node features
    type_embed: int = 8  # size of the particle-type embedding
    kinematic_spacing: float = 0.01  # distance between kinematic particles on a segment
    noise_std: float = 3e-4  # training noise on the last input position (GNS random walk)
    layer_norm: bool = True  # LayerNorm after encoder and processor MLPs
    project: bool = True  # hard constraints after each step (capsules, walls)
    # upper bound on the fluid's kernel density (sum over fluid neighbours of the cutoff
    # kernel (1 - (d / R)^2)^2, see fluid_density); 0 = off. Enforced after each step by
    # limit_density, a compression-only position-based-fluids projection.
    density_limit: float = 0.0
    density_iters: int = 3  # projection iterations of limit_density per step
    # coarse-grid branch after the first message-passing step (learned/grid.py): cells per
    # side over the wall box (0 = off), its 3 x 3 convolutions and their channels
    grid_res: int = 0
    grid_layers: int = 3
    grid_channels: int = 16
    # a grid branch (own weights, same shape) after each of the first grid_passes steps:
    # each pass widens the reach of one learned step by the grid's, on refined latents
    grid_passes: int = 1

    def __post_init__(self) -> None:
        """Refuse a density bound that would silently do nothing, and a degenerate grid."""
        if not self.density_limit >= 0:
            raise ValueError(f'density_limit must be >= 0 (0 = off), got {self.density_limit}')
        if self.density_iters < 1:
            raise ValueError(f'density_iters must be >= 1, got {self.density_iters}')
        if self.grid_res == 1 or self.grid_res < 0:
            raise ValueError(f'grid_res must be 0 (off) or >= 2, got {self.grid_res}')
        if self.grid_layers < 1 or self.grid_channels < 1:
            raise ValueError('grid_layers and grid_channels must be >= 1, got '
                             f'{self.grid_layers} and {self.grid_channels}')
        if not 1 <= self.grid_passes <= max(self.mp_steps, 1):
            raise ValueError(f'grid_passes must be in 1..mp_steps ({self.mp_steps}), got '
                             f'{self.grid_passes}')
        if self.grid_passes > 1 and not self.grid_res:
            raise ValueError(f'grid_passes {self.grid_passes} needs a grid branch (grid_res > 0)')

    @classmethod
    def from_dict(cls, d: dict) -> GNSConfig:
        """Build from a dict (e.g. a weights file); ValueError on unknown keys."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f'unknown GNS config keys: {sorted(unknown)}')
        return cls(**d)

    def to_dict(self) -> dict:
        """Plain dict of the fields."""
        return asdict(self)


def mlp(n_in: int, hidden: int, n_out: int, layer_norm: bool) -> nn.Sequential:
    """Two-layer MLP ``n_in -> hidden -> n_out`` with SiLU, optionally LayerNorm at the end."""
    layers: list[nn.Module] = [nn.Linear(n_in, hidden), nn.SiLU(), nn.Linear(hidden, n_out)]
    if layer_norm:
        layers.append(nn.LayerNorm(n_out))
    return nn.Sequential(*layers)


def cutoff(dist_over_r: torch.Tensor) -> torch.Tensor:
    """Smooth cutoff ``(1 - q^2)^2`` for ``q < 1``, else 0; C1 at ``q = 1``."""
    q2 = (dist_over_r * dist_over_r).clamp(max=1.0)
    return (1.0 - q2) ** 2


def closest_points(x: torch.Tensor, segments: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Closest point of any segment to each point, and its distance.

    Args:
        x: points ``[B, N, 2]``.
        segments: ``[B, K, 2, 2]`` (segment, end, xy), K >= 1.

    Returns:
        closest points ``[B, N, 2]`` and distances ``[B, N]``.

    """
    a = segments[:, None, :, 0]  # [B, 1, K, 2]
    ab = segments[:, None, :, 1] - a
    t = (((x[:, :, None] - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)).clamp(0, 1)
    cp = a + t[..., None] * ab  # [B, N, K, 2]
    d2 = ((x[:, :, None] - cp) ** 2).sum(-1)
    k = d2.argmin(-1)  # [B, N]
    idx = k[..., None, None].expand(-1, -1, 1, 2)
    best = cp.gather(2, idx)[:, :, 0]
    return best, torch.sqrt(((x - best) ** 2).sum(-1) + 1e-12)


class GNS(nn.Module):
    """The learned one-step model with its data normalisation statistics (buffers)."""

    def __init__(self, cfg: GNSConfig) -> None:
        """Create the networks of ``cfg``; statistics start at mean 0, std 1."""
        super().__init__()
        self.cfg = cfg
        c, lat = cfg.history, cfg.latent
        self.type_embedding = nn.Embedding(N_TYPES, cfg.type_embed)
        n_node_in = 3 * c + 4 + 3 + cfg.type_embed
        self.node_encoder = mlp(n_node_in, lat, lat, cfg.layer_norm)
        self.edge_encoder = mlp(3, lat, lat, cfg.layer_norm)
        # Edge update MLP([e, v_s, v_r]): its first layer is split so that the sender and
        # receiver projections are computed per node, then gathered (fewer FLOPs per edge).
        self.edge_e = nn.ModuleList(nn.Linear(lat, lat) for _ in range(cfg.mp_steps))
        self.edge_s = nn.ModuleList(nn.Linear(lat, lat, bias=False) for _ in range(cfg.mp_steps))
        self.edge_r = nn.ModuleList(nn.Linear(lat, lat, bias=False) for _ in range(cfg.mp_steps))
        self.edge_out = nn.ModuleList(self._tail(lat) for _ in range(cfg.mp_steps))
        self.node_mlp = nn.ModuleList(mlp(2 * lat, lat, lat, cfg.layer_norm)
                                      for _ in range(cfg.mp_steps))
        self.decoder = mlp(lat, lat, 2, False)
        self.grid = (GridBranch(lat, cfg.grid_res, cfg.grid_layers, cfg.grid_channels)
                     if cfg.grid_res else None)
        # the passes after the first (their own module list, so a one-pass file's keys stay;
        # the config refuses more than one pass without a grid)
        self.grid_more = nn.ModuleList(
            GridBranch(lat, cfg.grid_res, cfg.grid_layers, cfg.grid_channels)
            for _ in range(cfg.grid_passes - 1))
        self.register_buffer('vel_mean', torch.zeros(2))
        self.register_buffer('vel_std', torch.ones(2))
        self.register_buffer('acc_mean', torch.zeros(2))
        self.register_buffer('acc_std', torch.ones(2))

    def grid_branches(self) -> list[GridBranch]:
        """Return the grid passes in order: item ``m`` follows message-passing step ``m``."""
        return [] if self.grid is None else [self.grid, *self.grid_more]

    def _tail(self, lat: int) -> nn.Sequential:
        layers: list[nn.Module] = [nn.SiLU(), nn.Linear(lat, lat)]
        if self.cfg.layer_norm:
            layers.append(nn.LayerNorm(lat))
        return nn.Sequential(*layers)

    # ------------------------------------------------------------------ features
    def node_features(self, hist: torch.Tensor, kin: torch.Tensor, kin_type: torch.Tensor,
                      segments: torch.Tensor, walls: tuple[float, float, float, float],
                      n_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Node inputs ``[B, Nf + Nk, F_in]`` and all node positions ``[B, Nf + Nk, 2]``.

        ``hist``: fluid positions ``[B, Nf, C + 1, 2]`` (oldest first); ``kin``: kinematic
        positions ``[B, Nk, 2]`` with types ``kin_type`` ``[Nk]``; ``segments``: colliders
        ``[B, K, 2, 2]``; ``walls``: ``(x_lo, x_hi, y_lo, y_hi)``; ``n_valid``: int ``[B]``,
        how many of the C velocities are real (the rest is padding before the start).
        """
        cfg = self.cfg
        r = cfg.collider_radius
        b, nf = hist.shape[:2]
        nk = kin.shape[1]
        x = hist[:, :, -1]
        vel = (hist[:, :, 1:] - hist[:, :, :-1] - self.vel_mean) / self.vel_std  # [B,Nf,C,2]
        pos = torch.cat([x, kin], 1)
        kin_vel = ((-self.vel_mean) / self.vel_std).expand(b, nk, cfg.history, 2)
        vel = torch.cat([vel, kin_vel], 1).reshape(b, nf + nk, -1)
        j = torch.arange(cfg.history, device=pos.device)
        valid = (j[None] >= cfg.history - n_valid[:, None]).to(pos.dtype)  # [B, C]
        valid = valid[:, None].expand(b, nf + nk, -1)
        xlo, xhi, ylo, yhi = walls
        wall = torch.stack([pos[..., 0] - xlo, xhi - pos[..., 0], pos[..., 1] - ylo,
                            yhi - pos[..., 1]], -1).clamp(-r, r) / r
        cp, d = closest_points(x, segments)
        w = cutoff(d / r)
        col = torch.cat([(cp - x) / r * w[..., None], w[..., None]], -1)  # [B, Nf, 3]
        col = torch.cat([col, col.new_zeros(b, nk, 3)], 1)
        types = torch.cat([kin_type.new_full((nf,), FLUID), kin_type])
        emb = self.type_embedding(types).to(pos.dtype).expand(b, -1, -1)
        return torch.cat([vel, valid, wall, col, emb], -1), pos

    # ------------------------------------------------------------------ network
    def graph(self, hist: torch.Tensor, kin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return the edges ``(senders, receivers)`` of the state ``hist``, ``kin`` (no grad)."""
        pos = torch.cat([hist[:, :, -1], kin], 1).detach()
        return radius_graph(pos, self.cfg.radius, n_receivers=hist.shape[1])

    def forward(self, hist: torch.Tensor, kin: torch.Tensor, kin_type: torch.Tensor,
                segments: torch.Tensor, walls: tuple[float, float, float, float],
                n_valid: torch.Tensor | None = None,
                edges: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Normalised accelerations of the fluid particles ``[B, Nf, 2]`` (see node_features).

        ``n_valid`` defaults to all C velocities being real; ``edges`` (from :meth:`graph` of
        the same state) skips the radius query, e.g. when a checkpointed step is recomputed.
        """
        cfg = self.cfg
        b, nf = hist.shape[:2]
        if n_valid is None:
            n_valid = torch.full((b,), cfg.history, dtype=torch.long, device=hist.device)
        feats, pos = self.node_features(hist, kin, kin_type, segments, walls, n_valid)
        n = pos.shape[1]
        senders, receivers = self.graph(hist, kin) if edges is None else edges
        flat = pos.reshape(-1, 2)
        rel = (flat.index_select(0, senders) - flat.index_select(0, receivers)) / cfg.radius
        dist = torch.sqrt((rel * rel).sum(-1, keepdim=True) + 1e-12)
        weight = cutoff(dist)
        e = self.edge_encoder(torch.cat([rel, dist], -1))
        v = self.node_encoder(feats).reshape(b * n, -1)
        fluid = (torch.arange(b * n, device=pos.device) % n) < nf
        fluid_idx = fluid.nonzero(as_tuple=True)[0]
        grids = self.grid_branches()
        for m in range(cfg.mp_steps):
            # W_e e + b_e + W_s v_s + W_r v_r, with the bias added per node and the edge term
            # accumulated by addmm into the gathered node terms (fewer passes over E x latent)
            lin = self.edge_e[m]
            nodes_s = self.edge_s[m](v) + lin.bias
            gathered = nodes_s.index_select(0, senders) + self.edge_r[m](v).index_select(
                0, receivers)
            pre = torch.addmm(gathered, e, lin.weight.t())
            e = e + self.edge_out[m](pre)
            agg = v.new_zeros(v.shape).index_add_(0, receivers, e * weight)
            vf = v[fluid_idx]
            vf = vf + self.node_mlp[m](torch.cat([vf, agg[fluid_idx]], -1))
            v = v.index_copy(0, fluid_idx, vf)
            if m < len(grids):  # long-range coupling (learned/grid.py)
                far = grids[m](v.reshape(b, n, -1), pos, walls).reshape(b * n, -1)
                v = v.index_add(0, fluid_idx, far.index_select(0, fluid_idx))
        out = self.decoder(v[fluid_idx])
        return out.reshape(b, nf, 2)

    # ------------------------------------------------------------------ integration
    def step(self, hist: torch.Tensor, kin: torch.Tensor, kin_type: torch.Tensor,
             segments: torch.Tensor, walls: tuple[float, float, float, float],
             tool_radius: float, n_valid: torch.Tensor | None = None,
             edges: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Advance the fluid one learned step; returns the new history ``[B, Nf, C + 1, 2]``."""
        if edges is None:
            edges = self.graph(hist, kin)
        acc = self(hist, kin, kin_type, segments, walls, n_valid, edges)
        acc = acc * self.acc_std + self.acc_mean
        x = hist[:, :, -1]
        x_new = x + (x - hist[:, :, -2]) + acc
        if self.cfg.density_limit > 0:
            pairs = fluid_pairs(*edges, hist.shape[1], hist.shape[1] + kin.shape[1])
            x_new = limit_density(x_new, pairs, self.cfg.radius, self.cfg.density_limit,
                                  self.cfg.density_iters)
        if self.cfg.project:
            x_new = project(x_new, segments, walls, tool_radius, x_old=x)
        return torch.cat([hist[:, :, 1:], x_new[:, :, None]], 2)


# constraints applied after the network, not learned: a run may resume with other values
CONSTRAINT_FIELDS = ('density_limit', 'density_iters')


def same_architecture(a: GNSConfig, b: GNSConfig) -> bool:
    """Whether ``a`` and ``b`` differ at most in the post-step constraints (resumable)."""
    keep = {k: getattr(a, k) for k in CONSTRAINT_FIELDS}
    return replace(b, **keep) == a


GROW_INITS = ('identity', 'stack')
GRID_FIELDS = ('grid_res', 'grid_layers', 'grid_channels', 'grid_passes')


def grow(src: GNS, cfg: GNSConfig, init: str = 'identity') -> GNS:
    """Return a model of ``cfg`` built from ``src``, with more message-passing steps.

    ``cfg`` may differ from ``src.cfg`` only in ``mp_steps`` (>= the source's), the
    post-step constraints, the training noise ``noise_std`` (used by training only; the
    normalisation statistics are the source's), ``grid_passes`` (upwards) and, if ``src`` has
    no grid branch, the grid fields. A grid branch added to a source without one, and every
    added grid pass, starts with its output layer zero, so the grown model computes what
    ``src`` does and the output layer gets gradients at once.
    Every parameter and statistic of ``src`` is copied. The extra processor steps
    ``m >= src.cfg.mp_steps`` start as:

    * ``'identity'``: the last layer of their two residual branches (edge and node update)
      outputs zero (LayerNorm gain and bias 0, or the last Linear 0 without LayerNorm), so the
      grown model computes exactly what ``src`` does. Those gains still get gradients, but
      from zero they grow slowly (docs/decisions/gns-model-size.md).
    * ``'stack'``: copies of the source's steps, ``m`` from step ``m mod M_src`` (progressive
      stacking, Gong et al. 2019): the processor runs twice, which changes the function, but
      the new steps start from trained weights instead of a saddle.
    """
    if init not in GROW_INITS:
        raise ValueError(f'grow init must be one of {GROW_INITS}, got {init!r}')
    same = {'mp_steps': src.cfg.mp_steps, 'noise_std': src.cfg.noise_std,
            'grid_passes': src.cfg.grid_passes}
    if not src.cfg.grid_res:
        same.update({k: getattr(src.cfg, k) for k in GRID_FIELDS})
    if (cfg.mp_steps < src.cfg.mp_steps or (src.cfg.grid_res and cfg.grid_passes
                                            < src.cfg.grid_passes)
            or not same_architecture(src.cfg, replace(cfg, **same))):
        raise ValueError(f'cannot grow {src.cfg.to_dict()} into {cfg.to_dict()}: only '
                         'mp_steps and grid_passes (upwards), the density bound, the training '
                         'noise and a new grid branch may change')
    model = GNS(cfg)
    model.load_state_dict(src.state_dict(), strict=False)  # the extra steps are not in it
    with torch.no_grad():
        for branch in model.grid_branches()[len(src.grid_branches()):]:  # the added passes
            branch.out.weight.zero_()
            branch.out.bias.zero_()
    per_step = (model.edge_e, model.edge_s, model.edge_r, model.edge_out, model.node_mlp)
    with torch.no_grad():
        for m in range(src.cfg.mp_steps, cfg.mp_steps):
            if init == 'stack':
                for modules in per_step:
                    modules[m].load_state_dict(modules[m % src.cfg.mp_steps].state_dict())
                continue
            for branch in (model.edge_out[m], model.node_mlp[m]):
                last = branch[-1]  # LayerNorm, or the last Linear without it
                last.weight.zero_()
                last.bias.zero_()
    return model


def fluid_pairs(senders: torch.Tensor, receivers: torch.Tensor, n_fluid: int,
                n_nodes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fluid-fluid edges of a graph, as flat indices into ``B * n_fluid`` (fluid nodes only).

    ``senders``, ``receivers``: flat indices into ``B * n_nodes`` (fluid nodes first in each
    scene, see :meth:`GNS.graph`). Kinematic senders are dropped.
    """
    keep = (senders % n_nodes) < n_fluid
    s, r = senders[keep], receivers[keep]
    return ((s // n_nodes) * n_fluid + s % n_nodes, (r // n_nodes) * n_fluid + r % n_nodes)


def fluid_density(x: torch.Tensor, pairs: tuple[torch.Tensor, torch.Tensor],
                  radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Kernel density of each fluid particle and the kernel gradients of its pairs.

    ``rho_i = sum_j W(|x_i - x_j| / R)`` with ``W(q) = (1 - q^2)^2`` for ``q < 1`` (the
    message cutoff; a particle alone has density 0; the tasks' initial lattice has 4.5 on
    average, the ground-truth water at most 15-20 during impacts). ``x``: ``[B, N, 2]``;
    ``pairs``: ``(j, i)`` flat indices into ``B * N`` (see :func:`fluid_pairs`; ``x`` may
    also be given flat, ``[B * N, 2]``). Returns ``rho`` ``[B * N]`` and
    ``grad_i W(x_i - x_j)`` ``[E, 2]`` per pair, ``-4 (1 - q^2) (x_i - x_j) / R^2``.
    The kernel is :func:`cutoff`, written here in ``q^2`` so that no square root (whose
    gradient is undefined for coincident particles, as in a clump) enters.
    """
    flat = x.reshape(-1, 2)
    j, i = pairs
    d = flat.index_select(0, i) - flat.index_select(0, j)
    q2 = (d * d).sum(-1) / (radius * radius)
    near = (q2 < 1.0).to(x.dtype)
    one_minus = (1.0 - q2.clamp(max=1.0))
    rho = flat.new_zeros(flat.shape[0]).index_add_(0, i, one_minus * one_minus * near)
    grad = (-4.0 / (radius * radius)) * (one_minus * near)[:, None] * d
    return rho, grad


def limit_density(x: torch.Tensor, pairs: tuple[torch.Tensor, torch.Tensor], radius: float,
                  rho_max: float, iters: int) -> torch.Tensor:
    """Project fluid positions ``[B, N, 2]`` so that no kernel density exceeds ``rho_max``.

    Position-based fluids (Macklin and Mueller 2013, eqs. 8-12) with the unilateral
    constraint ``C_i = max(rho_i / rho_max - 1, 0)``: a compressed particle and its
    neighbours move apart along the kernel gradients, a free surface is left alone. The
    learned model has no pressure of its own at the scale of a whole clump (its receptive
    field is a few particle spacings), and without this bound a rollout can collapse the
    water into a clump of every particle within one radius. Differentiable; the pairs (from
    the step's graph) are kept fixed over the ``iters`` Jacobi iterations.
    """
    j, i = pairs
    flat = x.reshape(-1, 2)
    for _ in range(iters):
        rho, g = fluid_density(flat, pairs, radius)
        c = torch.relu(rho / rho_max - 1.0)
        g = g / rho_max
        sum_g = flat.new_zeros(flat.shape).index_add_(0, i, g)
        denom = (sum_g * sum_g).sum(-1) + flat.new_zeros(flat.shape[0]).index_add_(
            0, i, (g * g).sum(-1))
        lam = -c / (denom + 1e-6 / (rho_max * rho_max * radius * radius))
        coef = (lam.index_select(0, i) + lam.index_select(0, j))[:, None]
        flat = flat + flat.new_zeros(flat.shape).index_add_(0, i, coef * g)
    return flat.reshape(x.shape)


def stop_crossings(x_old: torch.Tensor, x: torch.Tensor, segments: torch.Tensor,
                   radius: float) -> torch.Tensor:
    """Stop moves ``x_old -> x`` (``[B, N, 2]``) that cross a collider segment ``[B, K, 2, 2]``.

    A crossing move ends ``radius`` before its first crossing point (on the side it came from),
    so a fast particle cannot tunnel through a thin tool within one learned step.
    """
    u = x - x_old  # [B, N, 2]
    a = segments[:, None, :, 0]  # [B, 1, K, 2]
    w = segments[:, None, :, 1] - a
    q = a - x_old[:, :, None]  # [B, N, K, 2]
    uu = u[:, :, None]

    def cross(p, r):
        return p[..., 0] * r[..., 1] - p[..., 1] * r[..., 0]

    den = cross(uu, w)  # [B, N, K]
    ok = den.abs() > 1e-12
    den_safe = torch.where(ok, den, torch.ones_like(den))
    s = cross(q, w) / den_safe  # position along the move
    t = cross(q, uu) / den_safe  # position along the segment
    hit = ok & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    if not bool(hit.any()):
        return x
    s_hit = torch.where(hit, s, torch.full_like(s, 2.0)).min(-1).values  # [B, N]
    crossed = s_hit <= 1
    length = torch.sqrt((u * u).sum(-1) + 1e-18)
    s_stop = (s_hit - radius / length).clamp(min=0.0)
    return torch.where(crossed[..., None], x_old + s_stop[..., None] * u, x)


def project(x: torch.Tensor, segments: torch.Tensor, walls: tuple[float, float, float, float],
            radius: float, x_old: torch.Tensor | None = None) -> torch.Tensor:
    """Push points ``[B, N, 2]`` out of the collider capsules and clamp them to the walls.

    The ground truth applies the same constraints to its particles (capsule projection to the
    tool radius, wall clamp), so the learned model need not learn them exactly. With
    ``x_old`` (positions before the step), moves through a segment are stopped first.
    """
    if x_old is not None:
        x = stop_crossings(x_old, x, segments, radius)
    cp, d = closest_points(x, segments)
    inside = (d < radius)[..., None]
    pushed = cp + (x - cp) / d[..., None] * radius
    x = torch.where(inside, pushed, x)
    xlo, xhi, ylo, yhi = walls
    return torch.stack([x[..., 0].clamp(xlo, xhi), x[..., 1].clamp(ylo, yhi)], -1)
