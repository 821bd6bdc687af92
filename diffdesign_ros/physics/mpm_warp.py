"""Batched 2D MLS-MPM water with rigid capsule colliders, on NVIDIA Warp (CPU).

One kernel launch per stage covers all ``B`` scenes: particle arrays are ``[B, N]``, grids
``[B, G, G]``. The water model is the weakly compressible fluid of Hu et al. 2018 (MLS-MPM,
"mpm88"): pressure from the volume ratio J, APIC affine velocity C, quadratic B-splines.

Colliders (tool and obstacle segments) are capsules of radius ``r`` around line segments,
static during a rollout. They act twice per substep:

* on the grid: nodes within ``r + dx`` of a segment lose the velocity component pointing into
  it (slip), nodes on a segment's centre line are stopped;
* on the particles: after advection a particle inside a capsule is projected back onto its
  surface and loses its inward velocity. The particle speed is capped at ``0.5 r / dt``, so a
  particle moves less than half a capsule radius per substep and can never cross a segment's
  centre line: it is always pushed back to the side it came from. This is what makes thin
  tools and joints leak-proof.

State is explicit (:class:`~.mpm_common.MPMState` of Warp arrays); :meth:`MPMSolver.advance`
updates it in place.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from diffdesign_ros.physics.mpm_common import COLLIDER_PASSES, Colliders, MPMScenes, MPMState
from diffdesign_ros.physics.tasks import SimConfig

wp.config.log_level = wp.LOG_ERROR  # no banner / CUDA-driver notice on CPU-only hosts
wp.set_module_options({'enable_backward': False})  # forward only: faster compile
DEVICE = 'cpu'


@wp.func
def closest_on_segment(p: wp.vec2, a: wp.vec2, b: wp.vec2) -> wp.vec2:
    """Closest point to ``p`` on segment ``ab``."""
    ab = b - a
    den = wp.dot(ab, ab)
    t = float(0.0)  # noqa: UP018 - Warp: a mutable (dynamic) local
    if den > 0.0:
        t = wp.clamp(wp.dot(p - a, ab) / den, 0.0, 1.0)
    return a + t * ab


@wp.func
def bspline_weights(f: float) -> wp.vec3:
    """Quadratic B-spline weights of the 3 nodes from the base node, ``f`` in [0.5, 1.5)."""
    return wp.vec3(0.5 * (1.5 - f) * (1.5 - f), 0.75 - (f - 1.0) * (f - 1.0),
                   0.5 * (f - 0.5) * (f - 0.5))


@wp.kernel
def _node_field(seg_a: wp.array2d(dtype=wp.vec2), seg_b: wp.array2d(dtype=wp.vec2),
                n_seg: int, dx: float, node_d: wp.array3d(dtype=float),
                node_n: wp.array3d(dtype=wp.vec2)):
    s, i, j = wp.tid()
    p = wp.vec2(float(i) * dx, float(j) * dx)
    best = float(1.0e6)  # noqa: UP018 - Warp: a mutable (dynamic) local
    normal = wp.vec2(0.0, 0.0)
    for k in range(n_seg):
        c = closest_on_segment(p, seg_a[s, k], seg_b[s, k])
        d = wp.length(p - c)
        if d < best:
            best = d
            if d > 1.0e-9:
                normal = (p - c) / d
            else:
                normal = wp.vec2(0.0, 0.0)
    node_d[s, i, j] = best
    node_n[s, i, j] = normal


@wp.kernel
def _p2g(x: wp.array2d(dtype=wp.vec2), v: wp.array2d(dtype=wp.vec2),
         C: wp.array2d(dtype=wp.mat22), J: wp.array2d(dtype=float),
         grid_v: wp.array3d(dtype=wp.vec2), grid_m: wp.array3d(dtype=float),
         inv_dx: float, dt: float, p_vol: float, p_mass: float, bulk: float):
    s, p = wp.tid()
    xp = x[s, p] * inv_dx
    bx = int(xp[0] - 0.5)
    by = int(xp[1] - 0.5)
    f = xp - wp.vec2(float(bx), float(by))
    wx = bspline_weights(f[0])
    wy = bspline_weights(f[1])
    stress = -dt * 4.0 * bulk * p_vol * (J[s, p] - 1.0) * inv_dx * inv_dx
    affine = wp.mat22(stress, 0.0, 0.0, stress) + p_mass * C[s, p]
    mv = p_mass * v[s, p]
    for i in range(3):
        for j in range(3):
            dpos = (wp.vec2(float(i), float(j)) - f) / inv_dx
            w = wx[i] * wy[j]
            wp.atomic_add(grid_v, s, bx + i, by + j, w * (mv + affine * dpos))
            wp.atomic_add(grid_m, s, bx + i, by + j, w * p_mass)


@wp.kernel
def _grid_update(grid_v: wp.array3d(dtype=wp.vec2), grid_m: wp.array3d(dtype=float),
                 node_d: wp.array3d(dtype=float), node_n: wp.array3d(dtype=wp.vec2),
                 dt: float, gravity: float, bound: int, n_grid: int, band: float,
                 friction: float):
    # One thread per grid row: a 3D launch index costs integer divisions per node on the CPU.
    s, i = wp.tid()
    for j in range(n_grid):
        m = grid_m[s, i, j]
        if m > 0.0:
            vel = grid_v[s, i, j] / m + wp.vec2(0.0, -dt * gravity)
            if node_d[s, i, j] < band:
                n = node_n[s, i, j]
                if wp.dot(n, n) < 0.25:
                    vel = wp.vec2(0.0, 0.0)
                else:
                    vn = wp.dot(vel, n)
                    if vn < 0.0:  # approaching: drop the normal part, Coulomb friction on the rest
                        vt = vel - vn * n
                        lt = wp.length(vt)
                        vel = wp.vec2(0.0, 0.0)
                        if lt > -friction * vn:
                            vel = vt * (1.0 + friction * vn / lt)
            vx = vel[0]
            vy = vel[1]
            if (i < bound and vx < 0.0) or (i > n_grid - bound and vx > 0.0):
                vx = 0.0
            if (j < bound and vy < 0.0) or (j > n_grid - bound and vy > 0.0):
                vy = 0.0
            grid_v[s, i, j] = wp.vec2(vx, vy)


@wp.kernel
def _g2p(x: wp.array2d(dtype=wp.vec2), v: wp.array2d(dtype=wp.vec2),
         C: wp.array2d(dtype=wp.mat22), J: wp.array2d(dtype=float),
         grid_v: wp.array3d(dtype=wp.vec2), seg_a: wp.array2d(dtype=wp.vec2),
         seg_b: wp.array2d(dtype=wp.vec2), node_d: wp.array3d(dtype=float), n_seg: int,
         inv_dx: float, dt: float, radius: float, vmax: float, lo: float, hi: float,
         n_grid: int, passes: int):
    s, p = wp.tid()
    xp = x[s, p] * inv_dx
    bx = int(xp[0] - 0.5)
    by = int(xp[1] - 0.5)
    f = xp - wp.vec2(float(bx), float(by))
    wx = bspline_weights(f[0])
    wy = bspline_weights(f[1])
    new_v = wp.vec2(0.0, 0.0)
    new_c = wp.mat22(0.0, 0.0, 0.0, 0.0)
    for i in range(3):
        for j in range(3):
            w = wx[i] * wy[j]
            gv = grid_v[s, bx + i, by + j]
            new_v = new_v + w * gv
            new_c = new_c + (4.0 * inv_dx * w) * wp.outer(gv, wp.vec2(float(i), float(j)) - f)
    J[s, p] = J[s, p] * (1.0 + dt * (new_c[0, 0] + new_c[1, 1]))
    speed = wp.length(new_v)
    if speed > vmax:
        new_v = new_v * (vmax / speed)
    xn = x[s, p] + dt * new_v
    # Capsule colliders; the node field tells cheaply whether any segment is near.
    gi = wp.clamp(int(xn[0] * inv_dx + 0.5), 0, n_grid - 1)
    gj = wp.clamp(int(xn[1] * inv_dx + 0.5), 0, n_grid - 1)
    if node_d[s, gi, gj] < radius + 0.75 / inv_dx:
        for _sweep in range(passes):
            for k in range(n_seg):
                a = seg_a[s, k]
                b = seg_b[s, k]
                c = closest_on_segment(xn, a, b)
                d = wp.length(xn - c)
                if d < radius:
                    n = wp.vec2(0.0, 0.0)
                    if d > 1.0e-9:
                        n = (xn - c) / d
                    else:
                        n = wp.normalize(wp.vec2(a[1] - b[1], b[0] - a[0]))
                    xn = c + radius * n
                    vn = wp.dot(new_v, n)
                    if vn < 0.0:
                        new_v = new_v - vn * n
    # Walls: keep every particle strictly inside the simulated domain.
    vx = new_v[0]
    vy = new_v[1]
    px = xn[0]
    py = xn[1]
    if px < lo:
        px = lo
        vx = wp.max(vx, 0.0)
    if px > hi:
        px = hi
        vx = wp.min(vx, 0.0)
    if py < lo:
        py = lo
        vy = wp.max(vy, 0.0)
    if py > hi:
        py = hi
        vy = wp.min(vy, 0.0)
    x[s, p] = wp.vec2(px, py)
    v[s, p] = wp.vec2(vx, vy)
    C[s, p] = new_c


class MPMSolver(MPMScenes):
    """MLS-MPM water for ``batch`` scenes of ``n_particles`` particles with ``SimConfig``.

    Grid buffers are allocated once; :meth:`advance` runs substeps on an :class:`MPMState`
    against :class:`Colliders` (of Warp arrays). Every kernel covers all scenes at once.
    """

    def __init__(self, sim: SimConfig, batch: int, n_particles: int, particle_volume: float):
        """Allocate grids for ``batch`` scenes; ``particle_volume`` is the area per particle."""
        super().__init__(sim, batch, n_particles, particle_volume)
        wp.init()
        g = sim.n_grid
        self.grid_v = wp.zeros((batch, g, g), dtype=wp.vec2, device=DEVICE)
        self.grid_m = wp.zeros((batch, g, g), dtype=float, device=DEVICE)

    def init_state(self, positions: np.ndarray) -> MPMState:
        """State at rest at ``positions`` (``[N, 2]`` shared or ``[B, N, 2]``)."""
        pos = self.sim.initial_state_positions(positions, self.batch, self.n_particles)
        shape = (self.batch, self.n_particles)
        zero_c = np.zeros((*shape, 2, 2), np.float32)
        return MPMState(
            x=wp.array(pos, dtype=wp.vec2, device=DEVICE),
            v=wp.zeros(shape, dtype=wp.vec2, device=DEVICE),
            C=wp.array(zero_c, dtype=wp.mat22, device=DEVICE),
            J=wp.array(np.ones(shape, np.float32), dtype=float, device=DEVICE))

    def colliders(self, segments: np.ndarray) -> Colliders:
        """Build the colliders of every scene from segments ``[B, K, 2, 2]`` (K may be 0)."""
        seg = self.segment_array(segments)
        g = self.sim.n_grid
        col = Colliders(
            seg_a=wp.array(np.ascontiguousarray(seg[:, :, 0]), dtype=wp.vec2, device=DEVICE),
            seg_b=wp.array(np.ascontiguousarray(seg[:, :, 1]), dtype=wp.vec2, device=DEVICE),
            node_d=wp.zeros((self.batch, g, g), dtype=float, device=DEVICE),
            node_n=wp.zeros((self.batch, g, g), dtype=wp.vec2, device=DEVICE))
        wp.launch(_node_field, dim=(self.batch, g, g),
                  inputs=[col.seg_a, col.seg_b, col.n_segments, self.sim.dx],
                  outputs=[col.node_d, col.node_n], device=DEVICE)
        return col

    def advance(self, state: MPMState, col: Colliders, n_substeps: int) -> MPMState:
        """Run ``n_substeps`` MLS-MPM substeps on ``state`` in place and return it."""
        sim = self.sim
        g = sim.n_grid
        inv_dx = float(g)
        dims_p = (self.batch, self.n_particles)
        band = sim.tool_radius + sim.dx
        p2g = wp.launch(_p2g, dim=dims_p, inputs=[
            state.x, state.v, state.C, state.J, self.grid_v, self.grid_m, inv_dx, sim.dt,
            self.p_vol, self.p_mass, sim.bulk_modulus], device=DEVICE, record_cmd=True)
        upd = wp.launch(_grid_update, dim=(self.batch, g), inputs=[
            self.grid_v, self.grid_m, col.node_d, col.node_n, sim.dt, sim.gravity,
            sim.wall_cells, g, band, sim.tool_friction], device=DEVICE, record_cmd=True)
        g2p = wp.launch(_g2p, dim=dims_p, inputs=[
            state.x, state.v, state.C, state.J, self.grid_v, col.seg_a, col.seg_b, col.node_d,
            col.n_segments, inv_dx, sim.dt, sim.tool_radius, self.vmax, self.lo, self.hi, g,
            COLLIDER_PASSES], device=DEVICE, record_cmd=True)
        for _ in range(n_substeps):
            self.grid_v.zero_()
            self.grid_m.zero_()
            p2g.launch()
            upd.launch()
            g2p.launch()
        return state
