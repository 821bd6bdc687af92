"""Plain NumPy reference of the batched MLS-MPM water solver (:mod:`.mpm_warp`).

Same scene, same algorithm, same float32 arithmetic as the Warp kernels, vectorised over all
``B`` scenes and ``N`` particles at once (``M = B * N`` particles in flat arrays, node ``(s, i,
j)`` of the grids at flat index ``(s * G + i) * G + j``):

* P2G: quadratic B-spline weights over the 3 x 3 nodes around each particle, J-based pressure
  stress, APIC affine momentum; the scatter is ``np.add.at`` in float32, in the order the
  single-threaded Warp CPU launch adds (particle by particle, node ``(i, j)`` row by row).
  Measured at B = 16 (36864 contributions per field), the three scatters of a substep take
  0.14 ms with ``np.add.at`` and 0.24 ms with ``np.bincount`` (which also sums in float64);
* grid update (on the nodes that received mass; the kernel skips the others): momentum / mass,
  gravity, the collider band (slip with Coulomb friction, stop on a centre line), the walls;
* G2P: velocity and affine matrix gathered in the kernel's summation order, J update, speed cap
  ``vmax``, advection, capsule projection sweeps (``COLLIDER_PASSES`` over the segments in
  order), wall clamp.

It exists to check the Warp solver and to benchmark it against; it is not used by the
simulator. The float32 arithmetic follows the kernels operation by operation (same operand
order, same summation order in the scatter and in the gathers, float32 constants), so where
Warp's compiler fuses no multiply-adds the two solvers agree bit for bit (they do on the
development machine, x86-64, over full 3750-substep rollouts). Where it does fuse, they agree
to rounding at first and drift apart slowly, as any chaotic system does.
"""

from __future__ import annotations

import numpy as np

from diffdesign_ros.physics.mpm_common import COLLIDER_PASSES, Colliders, MPMScenes, MPMState
from diffdesign_ros.physics.tasks import SimConfig

f32 = np.float32
OFFSETS = np.arange(3, dtype=f32)  # node offsets 0, 1, 2 of the 3 x 3 stencil


def closest_on_segment(px, py, ax, ay, bx, by):
    """Closest points to ``p`` on segments ``ab``; all arguments broadcast, float32.

    Returns the tuple ``(cx, cy)``. A degenerate segment (``a == b``) gives ``a``.
    """
    abx = bx - ax
    aby = by - ay
    den = abx * abx + aby * aby
    some = den > 0
    t = ((px - ax) * abx + (py - ay) * aby) / np.where(some, den, f32(1))
    t = np.where(some, np.minimum(np.maximum(f32(0), t), f32(1)), f32(0))
    return ax + t * abx, ay + t * aby


def _bspline(f: np.ndarray) -> np.ndarray:
    """Quadratic B-spline weights ``[M, 3]`` of fractional cell positions ``f`` ``[M]``."""
    return np.stack([f32(0.5) * (f32(1.5) - f) * (f32(1.5) - f),
                     f32(0.75) - (f - f32(1)) * (f - f32(1)),
                     f32(0.5) * (f - f32(0.5)) * (f - f32(0.5))], axis=1)


def _seq_sum(terms: np.ndarray) -> np.ndarray:
    """Sum ``[M, 3, 3]`` over the stencil in the kernel's order (i outer, j inner) -> ``[M]``."""
    t = terms.reshape(len(terms), 9)
    acc = t[:, 0].copy()
    for k in range(1, 9):
        acc += t[:, k]
    return acc


class NumpyMPMSolver(MPMScenes):
    """NumPy MLS-MPM water for ``batch`` scenes of ``n_particles`` particles with ``SimConfig``.

    Drop-in counterpart of :class:`diffdesign_ros.physics.mpm_warp.MPMSolver`: same
    constructor, :meth:`init_state`, :meth:`colliders` and :meth:`advance`, on NumPy arrays.
    """

    def __init__(self, sim: SimConfig, batch: int, n_particles: int, particle_volume: float):
        """Set up ``batch`` scenes; ``particle_volume`` is the area per particle."""
        super().__init__(sim, batch, n_particles, particle_volume)
        g = sim.n_grid
        # Every kernel argument of the Warp solver is a float32; so are these.
        self.inv_dx = f32(g)
        self.dt = f32(sim.dt)
        self.p_vol = f32(self.p_vol)
        self.p_mass = f32(self.p_mass)
        self.bulk = f32(sim.bulk_modulus)
        self.gravity = f32(sim.gravity)
        self.radius = f32(sim.tool_radius)
        self.friction = f32(sim.tool_friction)
        self.band = f32(sim.tool_radius + sim.dx)
        self.lo, self.hi = f32(self.lo), f32(self.hi)
        self.vmax = f32(self.vmax)
        # Flat node index of every particle's stencil node (i, j) relative to its base node.
        self._stencil = (np.arange(3)[:, None] * g + np.arange(3)[None, :]).astype(np.int64)
        self._scene_base = np.repeat(np.arange(batch, dtype=np.int64) * g * g, n_particles)

    # ------------------------------------------------------------------ state and colliders
    def init_state(self, positions: np.ndarray) -> MPMState:
        """State at rest at ``positions`` (``[N, 2]`` shared or ``[B, N, 2]``)."""
        shape = (self.batch, self.n_particles)
        pos = self.sim.initial_state_positions(positions, *shape)
        return MPMState(x=pos, v=np.zeros((*shape, 2), f32),
                             C=np.zeros((*shape, 2, 2), f32), J=np.ones(shape, f32))

    def colliders(self, segments: np.ndarray) -> Colliders:
        """Build the colliders of every scene from segments ``[B, K, 2, 2]`` (K may be 0)."""
        seg = self.segment_array(segments)
        a = np.ascontiguousarray(seg[:, :, 0])
        b = np.ascontiguousarray(seg[:, :, 1])
        node_d, node_n = self._node_field(a, b)
        return Colliders(seg_a=a, seg_b=b, node_d=node_d, node_n=node_n)

    def _node_field(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest-segment distance ``[B, G, G]`` and normal ``[B, G, G, 2]`` of every node."""
        g = self.sim.n_grid
        coord = np.arange(g, dtype=f32) * f32(self.sim.dx)
        px = np.broadcast_to(coord[None, :, None], (self.batch, g, g))  # node (i, j) at
        py = np.broadcast_to(coord[None, None, :], (self.batch, g, g))  # (i dx, j dx)
        best = np.full((self.batch, g, g), 1.0e6, f32)
        nx = np.zeros_like(best)
        ny = np.zeros_like(best)
        for k in range(a.shape[1]):  # strict '<': the first nearest segment wins a tie
            ax, ay = a[:, k, 0, None, None], a[:, k, 1, None, None]
            cx, cy = closest_on_segment(px, py, ax, ay,
                                        b[:, k, 0, None, None], b[:, k, 1, None, None])
            ex, ey = px - cx, py - cy
            d = np.sqrt(ex * ex + ey * ey)
            closer = d < best
            off = d > f32(1.0e-9)
            safe = np.where(off, d, f32(1))
            nx = np.where(closer, np.where(off, ex / safe, f32(0)), nx)
            ny = np.where(closer, np.where(off, ey / safe, f32(0)), ny)
            best = np.where(closer, d, best)
        return best, np.stack([nx, ny], axis=-1)

    # ------------------------------------------------------------------ time stepping
    def advance(self, state: MPMState, col: Colliders,
                n_substeps: int) -> MPMState:
        """Run ``n_substeps`` MLS-MPM substeps on ``state`` in place and return it."""
        m = self.batch * self.n_particles
        # Work on flat, contiguous per-component arrays [M]; written back at the end.
        p = {'x0': state.x[..., 0], 'x1': state.x[..., 1],
             'v0': state.v[..., 0], 'v1': state.v[..., 1],
             'c00': state.C[..., 0, 0], 'c01': state.C[..., 0, 1],
             'c10': state.C[..., 1, 0], 'c11': state.C[..., 1, 1], 'J': state.J}
        p = {k: np.ascontiguousarray(a, f32).reshape(m).copy() for k, a in p.items()}
        segs = self._segment_table(col)
        node_d = col.node_d.reshape(-1)
        node_n = col.node_n.reshape(-1, 2)
        for _ in range(n_substeps):
            self._substep(p, segs, node_d, node_n)
        shape = (self.batch, self.n_particles)
        state.x[...] = np.stack([p['x0'], p['x1']], axis=-1).reshape(*shape, 2)
        state.v[...] = np.stack([p['v0'], p['v1']], axis=-1).reshape(*shape, 2)
        state.C[...] = np.stack([p['c00'], p['c01'], p['c10'], p['c11']],
                                axis=-1).reshape(*shape, 2, 2)
        state.J[...] = p['J'].reshape(shape)
        return state

    def _segment_table(self, col: Colliders) -> list[tuple[np.ndarray, ...]]:
        """Per segment k: ``(ax, ay, bx, by, nx, ny)`` of every scene, each ``[B]``.

        ``(nx, ny)`` is the normalised left normal ``(a_y - b_y, b_x - a_x)`` used for a
        particle exactly on the centre line (zero for a degenerate segment, as
        ``wp.normalize``).
        """
        table = []
        for k in range(col.n_segments):
            ax, ay = col.seg_a[:, k, 0], col.seg_a[:, k, 1]
            bx, by = col.seg_b[:, k, 0], col.seg_b[:, k, 1]
            qx, qy = ay - by, bx - ax
            ln = np.sqrt(qx * qx + qy * qy)
            safe = np.where(ln > 0, ln, f32(1))
            nx = np.where(ln > 0, qx / safe, f32(0))
            ny = np.where(ln > 0, qy / safe, f32(0))
            table.append((ax, ay, bx, by, nx, ny))
        return table

    def _substep(self, p: dict[str, np.ndarray], segs: list, node_d: np.ndarray,
                 node_n: np.ndarray) -> None:
        """One substep on the flat particle arrays ``p`` (each ``[M]``), in place."""
        g = self.sim.n_grid
        inv_dx, dt, p_mass = self.inv_dx, self.dt, self.p_mass
        x0, x1 = p['x0'], p['x1']

        # ---- P2G. Stencil arrays are [M, 3, 3]: particle, node offset i (x), offset j (y).
        xp0, xp1 = x0 * inv_dx, x1 * inv_dx
        base0 = (xp0 - f32(0.5)).astype(np.int64)  # truncation, as int() in the kernel
        base1 = (xp1 - f32(0.5)).astype(np.int64)
        f0 = xp0 - base0.astype(f32)
        f1 = xp1 - base1.astype(f32)
        wx, wy = _bspline(f0), _bspline(f1)
        w = wx[:, :, None] * wy[:, None, :]
        rel0 = OFFSETS[None, :] - f0[:, None]  # (i - f), [M, 3]
        rel1 = OFFSETS[None, :] - f1[:, None]  # (j - f), [M, 3]
        dpos0 = (rel0 / inv_dx)[:, :, None]
        dpos1 = (rel1 / inv_dx)[:, None, :]
        coef = -dt * f32(4.0) * self.bulk * self.p_vol  # left to right, as in the kernel
        stress = coef * (p['J'] - f32(1)) * inv_dx * inv_dx
        a00 = stress + p_mass * p['c00']
        a01 = p_mass * p['c01']
        a10 = p_mass * p['c10']
        a11 = stress + p_mass * p['c11']
        mv0, mv1 = p_mass * p['v0'], p_mass * p['v1']
        a00, a01, a10, a11, mv0, mv1 = (a[:, None, None] for a in (a00, a01, a10, a11, mv0, mv1))
        mom0 = w * (mv0 + (a00 * dpos0 + a01 * dpos1))  # w * (m v + affine @ dpos)
        mom1 = w * (mv1 + (a10 * dpos0 + a11 * dpos1))
        node = (self._scene_base + base0 * g + base1)[:, None, None] + self._stencil
        flat = node.reshape(-1)
        n_nodes = self.batch * g * g
        grid_m = np.zeros(n_nodes, f32)
        grid_v0 = np.zeros(n_nodes, f32)
        grid_v1 = np.zeros(n_nodes, f32)
        np.add.at(grid_m, flat, (w * p_mass).reshape(-1))
        np.add.at(grid_v0, flat, mom0.reshape(-1))
        np.add.at(grid_v1, flat, mom1.reshape(-1))

        # ---- Grid update, on the nodes that received mass.
        act = np.flatnonzero(grid_m > 0)
        mass = grid_m[act]
        u0 = grid_v0[act] / mass
        u1 = grid_v1[act] / mass + -dt * self.gravity
        near = np.flatnonzero(node_d[act] < self.band)
        if len(near):
            n0, n1 = node_n[act[near], 0], node_n[act[near], 1]
            s0, s1 = u0[near], u1[near]
            vn = s0 * n0 + s1 * n1
            t0, t1 = s0 - vn * n0, s1 - vn * n1
            lt = np.sqrt(t0 * t0 + t1 * t1)
            slide = lt > -self.friction * vn  # implies lt > 0 where it is used (vn < 0)
            scale = f32(1) + self.friction * vn / np.where(lt > 0, lt, f32(1))
            approach = vn < 0
            stop = n0 * n0 + n1 * n1 < f32(0.25)  # on a centre line: no normal, stop
            s0 = np.where(approach, np.where(slide, t0 * scale, f32(0)), s0)
            s1 = np.where(approach, np.where(slide, t1 * scale, f32(0)), s1)
            u0[near] = np.where(stop, f32(0), s0)
            u1[near] = np.where(stop, f32(0), s1)
        bound = self.sim.wall_cells
        gi = (act // g) % g
        gj = act % g
        u0[((gi < bound) & (u0 < 0)) | ((gi > g - bound) & (u0 > 0))] = 0
        u1[((gj < bound) & (u1 < 0)) | ((gj > g - bound) & (u1 > 0))] = 0
        grid_v0[act] = u0
        grid_v1[act] = u1

        # ---- G2P, same weights as P2G (the positions have not moved yet).
        gv0, gv1 = grid_v0[node], grid_v1[node]
        new_v0, new_v1 = _seq_sum(w * gv0), _seq_sum(w * gv1)
        cw = f32(4.0) * inv_dx * w
        r0, r1 = rel0[:, :, None], rel1[:, None, :]
        c00, c01 = _seq_sum(cw * (gv0 * r0)), _seq_sum(cw * (gv0 * r1))
        c10, c11 = _seq_sum(cw * (gv1 * r0)), _seq_sum(cw * (gv1 * r1))
        p['J'] *= f32(1) + dt * (c00 + c11)
        speed = np.sqrt(new_v0 * new_v0 + new_v1 * new_v1)
        fast = speed > self.vmax
        new_v0[fast] *= self.vmax / speed[fast]
        new_v1[fast] *= self.vmax / speed[fast]
        xn0 = x0 + dt * new_v0
        xn1 = x1 + dt * new_v1
        self._collide(xn0, xn1, new_v0, new_v1, node_d, segs)
        lo, hi = self.lo, self.hi
        for xn, vn in ((xn0, new_v0), (xn1, new_v1)):
            below = xn < lo
            xn[below] = lo
            vn[below] = np.maximum(vn[below], f32(0))
            above = xn > hi
            xn[above] = hi
            vn[above] = np.minimum(vn[above], f32(0))
        p.update(x0=xn0, x1=xn1, v0=new_v0, v1=new_v1, c00=c00, c01=c01, c10=c10, c11=c11)

    def _collide(self, xn0, xn1, v0, v1, node_d: np.ndarray, segs: list) -> None:
        """Project advected particles out of the capsules, in place (all ``[M]`` float32).

        Only particles whose nearest node lies within ``radius + 0.75 dx`` of a segment are
        tested; each of them is swept ``COLLIDER_PASSES`` times over the segments in order.
        """
        g = self.sim.n_grid
        gi = np.clip((xn0 * self.inv_dx + f32(0.5)).astype(np.int64), 0, g - 1)
        gj = np.clip((xn1 * self.inv_dx + f32(0.5)).astype(np.int64), 0, g - 1)
        node = self._scene_base + gi * g + gj
        sel = np.flatnonzero(node_d[node] < self.radius + f32(0.75) / self.inv_dx)
        if not len(sel):
            return
        scene = sel // self.n_particles
        px, py, qx, qy = xn0[sel], xn1[sel], v0[sel], v1[sel]
        r = self.radius
        local = [tuple(c[scene] for c in seg) for seg in segs]  # each segment, per particle
        for _sweep in range(COLLIDER_PASSES):
            for ax, ay, bx, by, lx, ly in local:
                cx, cy = closest_on_segment(px, py, ax, ay, bx, by)
                ex, ey = px - cx, py - cy
                d = np.sqrt(ex * ex + ey * ey)
                hit = np.flatnonzero(d < r)
                if not len(hit):
                    continue
                dh = d[hit]
                off = dh > f32(1.0e-9)
                safe = np.where(off, dh, f32(1))
                nx = np.where(off, ex[hit] / safe, lx[hit])
                ny = np.where(off, ey[hit] / safe, ly[hit])
                px[hit] = cx[hit] + r * nx
                py[hit] = cy[hit] + r * ny
                vn = qx[hit] * nx + qy[hit] * ny
                into = vn < 0
                qx[hit] = np.where(into, qx[hit] - vn * nx, qx[hit])
                qy[hit] = np.where(into, qy[hit] - vn * ny, qy[hit])
        xn0[sel], xn1[sel], v0[sel], v1[sel] = px, py, qx, qy
