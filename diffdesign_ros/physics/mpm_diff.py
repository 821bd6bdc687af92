"""Differentiable batched 2D MLS-MPM water with capsule colliders, on Warp (CPU).

The physics of :mod:`diffdesign_ros.physics.mpm_warp` (and so of the Taichi engine, which is bit
for bit the same): quadratic B-spline MLS-MPM of weakly compressible water, the collider band
on the grid (slip with Coulomb friction, stop on a centre line), the walls, the speed cap,
``COLLIDER_PASSES`` capsule projection sweeps over the segments in order and the wall clamp,
with the same float32 operations in the same order. What differs is the layout that reverse
mode needs:

* every stage writes a new array (state ``t`` -> state ``t + 1``, P2G grid -> updated grid),
  so the adjoint kernels find their inputs unchanged;
* the grid update is one thread per node (no loop), and the segment sweep is unrolled
  (``wp.static``; kernels are built per segment count), so no mutated variable lives in a
  dynamic loop, which Warp's adjoint cannot replay;
* the rollout keeps the particle state at the start of every frame (checkpoints, about
  ``B N 36`` bytes a frame in float32); the backward pass recomputes one frame at a time
  (``substeps_per_frame`` states and grids) and runs the adjoint kernels through it in
  reverse, so memory is ``O(frames)`` states plus one frame of grids.

Gradients reach the colliders through the node normals (grid slip) and through the capsule
projection of the particles; they are summed over the frames into ``dL/dsegments``. The
forward pass in float32 agrees with the Taichi engine to rounding (tested); a float64 build of
the same kernels serves gradient checks against finite differences.

Two remedies for long chaotic horizons are built in (see ``docs/decisions``): a truncated
backward window (only the last ``window`` frames contribute) and a clip of the per-scene norm
of the state adjoint at every frame boundary.
"""



# No ``from __future__ import annotations``: Warp evaluates the kernel annotations, which
# name closure types.
import functools
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from diffdesign_ros.physics.mpm_common import COLLIDER_PASSES
from diffdesign_ros.physics.tasks import SimConfig

wp.config.log_level = wp.LOG_ERROR  # no banner / CUDA-driver notice on CPU-only hosts
DEVICE = 'cpu'
DTYPES = {'float32': wp.float32, 'float64': wp.float64}
NP_DTYPES = {'float32': np.float32, 'float64': np.float64}
# Capsule projections a particle may take in one substep that the backward pass replays
# (more are counted in ``DiffMPMSolver.overflow`` and their gradient is dropped).
MAX_EVENTS = 6
# Kernels with adjoints: their loops over segments and events must be unrolled (Warp's adjoint
# of a dynamic loop that updates a variable is wrong), hence the unroll limit above any K.
DIFF_KERNEL = {'enable_backward': True, 'module': 'unique', 'module_options': {'max_unroll': 256}}
# The forward pass keeps every substep's state and G2P events (``ForwardRecord.substeps``) while
# they take at most this many bytes; past it, the backward pass recomputes each frame from its
# checkpoint (slower: G2P and its sweeps run twice; the gradient is the same, bit for bit).
SUBSTEP_STORE_BYTES = 2 * 2**30
# Profile names of the launches of one substep, forward and backward (in launch order).
FWD_NAMES = ('p2g', 'grid_update', 'g2p')
BWD_NAMES = ('adjoint g2p_apply', 'adjoint grid_update', 'adjoint p2g')


@functools.cache
def _kernels(dtype_name: str, n_seg: int) -> dict:
    """Build the kernels for scalar type ``dtype_name`` and ``n_seg`` collider segments."""
    S = DTYPES[dtype_name]  # noqa: N806 - the scalar type, used as a constructor in kernels
    vec2 = wp.types.vector(2, S)
    vec3 = wp.types.vector(3, S)
    mat22 = wp.types.matrix((2, 2), S)
    arr2v = wp.array2d(dtype=vec2)
    arr2m = wp.array2d(dtype=mat22)
    arr2s = wp.array2d(dtype=S)
    arr3v = wp.array3d(dtype=vec2)
    arr3s = wp.array3d(dtype=S)
    arr3i = wp.array3d(dtype=int)
    arr2i = wp.array2d(dtype=int)
    passes = COLLIDER_PASSES
    n_seg_rt = n_seg
    max_events = MAX_EVENTS

    @wp.func
    def closest_on_segment(p: vec2, a: vec2, b: vec2) -> vec2:
        ab = b - a
        den = wp.dot(ab, ab)
        t = S(0.0)
        if den > S(0.0):
            t = wp.clamp(wp.dot(p - a, ab) / den, S(0.0), S(1.0))
        return a + t * ab

    @wp.func
    def bspline_weights(f: S) -> vec3:
        return vec3(S(0.5) * (S(1.5) - f) * (S(1.5) - f), S(0.75) - (f - S(1.0)) * (f - S(1.0)),
                    S(0.5) * (f - S(0.5)) * (f - S(0.5)))

    @wp.func
    def velocity(mv: vec2, m: S) -> vec2:
        return mv / m

    @wp.func_grad(velocity)
    def adj_velocity(mv: vec2, m: S, adj_ret: vec2):
        # Warp's adjoint of vec / scalar divides by m * m, which underflows to 0 (inf
        # gradient) for the tiny masses at a stencil's edge (w ~ 1e-14); ret / m does not.
        wp.adjoint[mv] += adj_ret / m
        wp.adjoint[m] += -wp.dot(mv / m, adj_ret) / m

    @wp.kernel(**DIFF_KERNEL)
    def node_field(seg_a: arr2v, seg_b: arr2v, dx: S, node_d: arr3s, node_n: arr3v):
        s, i, j = wp.tid()
        p = vec2(S(float(i)) * dx, S(float(j)) * dx)
        best = S(1.0e6)
        normal = vec2(S(0.0), S(0.0))
        for k in range(wp.static(n_seg)):
            c = closest_on_segment(p, seg_a[s, k], seg_b[s, k])
            d = wp.length(p - c)
            if d < best:
                best = d
                if d > S(1.0e-9):
                    normal = (p - c) / d
                else:
                    normal = vec2(S(0.0), S(0.0))
        node_d[s, i, j] = best
        node_n[s, i, j] = normal

    @wp.kernel(**DIFF_KERNEL)
    def p2g(x: arr2v, v: arr2v, C: arr2m, J: arr2s, grid_mv: arr3v, grid_m: arr3s,  # noqa: N803
            inv_dx: S, dt: S, p_vol: S, p_mass: S, bulk: S, box: arr2i):
        # ``box[s]`` gathers the range of base nodes (i lo, i hi, j lo, j hi): every node with
        # mass lies in it, or 2 past its high ends (min / max: a replay changes nothing).
        s, p = wp.tid()
        xp = x[s, p] * inv_dx
        bx = int(xp[0] - S(0.5))
        by = int(xp[1] - S(0.5))
        wp.atomic_min(box, s, 0, bx)
        wp.atomic_max(box, s, 1, bx)
        wp.atomic_min(box, s, 2, by)
        wp.atomic_max(box, s, 3, by)
        f = xp - vec2(S(float(bx)), S(float(by)))
        wx = bspline_weights(f[0])
        wy = bspline_weights(f[1])
        stress = -dt * S(4.0) * bulk * p_vol * (J[s, p] - S(1.0)) * inv_dx * inv_dx
        affine = mat22(stress, S(0.0), S(0.0), stress) + p_mass * C[s, p]
        mv = p_mass * v[s, p]
        for i in range(3):
            for j in range(3):
                dpos = (vec2(S(float(i)), S(float(j))) - f) / inv_dx
                w = wx[i] * wy[j]
                wp.atomic_add(grid_mv, s, bx + i, by + j, w * (mv + affine * dpos))
                wp.atomic_add(grid_m, s, bx + i, by + j, w * p_mass)

    @wp.kernel(**DIFF_KERNEL)
    def grid_update(grid_mv: arr3v, grid_m: arr3s, node_d: arr3s, node_n: arr3v, dt: S,
                    gravity: S, bound: int, n_grid: int, band: S, friction: S, box: arr2i,
                    grid_v: arr3v):
        # One thread per grid row (a 3D launch index costs integer divisions per node on the
        # CPU); no variable is carried from one node of the loop to the next, so the
        # adjoint's replay of the loop is exact. Only the nodes of P2G's box (those that can
        # hold mass) are updated: G2P reads no other.
        s, i = wp.tid()
        if i < box[s, 0] or i > box[s, 1] + 2:
            return
        for j in range(box[s, 2], box[s, 3] + 3):
            m = grid_m[s, i, j]
            vx = S(0.0)
            vy = S(0.0)
            if m > S(0.0):
                vel = velocity(grid_mv[s, i, j], m) + vec2(S(0.0), -dt * gravity)
                if node_d[s, i, j] < band:
                    n = node_n[s, i, j]
                    if wp.dot(n, n) < S(0.25):
                        vel = vec2(S(0.0), S(0.0))
                    else:
                        vn = wp.dot(vel, n)
                        if vn < S(0.0):  # approaching: drop the normal part, Coulomb friction
                            vt = vel - vn * n
                            lt = wp.length(vt)
                            vel = vec2(S(0.0), S(0.0))
                            if lt > -friction * vn:
                                vel = vt * (S(1.0) + friction * vn / lt)
                vx = vel[0]
                vy = vel[1]
                if (i < bound and vx < S(0.0)) or (i > n_grid - bound and vx > S(0.0)):
                    vx = S(0.0)
                if (j < bound and vy < S(0.0)) or (j > n_grid - bound and vy > S(0.0)):
                    vy = S(0.0)
            grid_v[s, i, j] = vec2(vx, vy)

    @wp.func
    def gather(x: arr2v, C: arr2m, J: arr2s, grid_v: arr3v, s: int, p: int,  # noqa: N803
               inv_dx: S, dt: S, vmax: S):
        """G2P gather, volume update, speed cap and advection: ``(x_new, v, C, J)``."""
        xp = x[s, p] * inv_dx
        bx = int(xp[0] - S(0.5))
        by = int(xp[1] - S(0.5))
        f = xp - vec2(S(float(bx)), S(float(by)))
        wx = bspline_weights(f[0])
        wy = bspline_weights(f[1])
        new_v = vec2(S(0.0), S(0.0))
        new_c = mat22(S(0.0), S(0.0), S(0.0), S(0.0))
        for i in range(3):
            for j in range(3):
                w = wx[i] * wy[j]
                gv = grid_v[s, bx + i, by + j]
                new_v = new_v + w * gv
                dpos = vec2(S(float(i)), S(float(j))) - f
                new_c = new_c + (S(4.0) * inv_dx * w) * wp.outer(gv, dpos)
        new_j = J[s, p] * (S(1.0) + dt * (new_c[0, 0] + new_c[1, 1]))
        speed = wp.length(new_v)
        if speed > vmax:
            new_v = new_v * (vmax / speed)
        xn = x[s, p] + dt * new_v
        return xn, new_v, new_c, new_j

    @wp.func
    def project(xn: vec2, new_v: vec2, a: vec2, b: vec2, c: vec2, d: S, radius: S):
        """Push ``xn`` out of the capsule ``ab`` (closest point ``c``, distance ``d < r``)."""
        n = vec2(S(0.0), S(0.0))
        if d > S(1.0e-9):
            n = (xn - c) / d
        else:
            n = wp.normalize(vec2(a[1] - b[1], b[0] - a[0]))
        xo = c + radius * n
        vo = new_v
        vn = wp.dot(new_v, n)
        if vn < S(0.0):
            vo = new_v - vn * n
        return xo, vo

    @wp.func
    def walls(xn: vec2, new_v: vec2, lo: S, hi: S):
        """Clamp to ``[lo, hi]^2``, dropping velocity that points out: ``(x, v)``."""
        vx = new_v[0]
        vy = new_v[1]
        px = xn[0]
        py = xn[1]
        if px < lo:
            px = lo
            vx = wp.max(vx, S(0.0))
        if px > hi:
            px = hi
            vx = wp.min(vx, S(0.0))
        if py < lo:
            py = lo
            vy = wp.max(vy, S(0.0))
        if py > hi:
            py = hi
            vy = wp.min(vy, S(0.0))
        return vec2(px, py), vec2(vx, vy)

    @wp.kernel(enable_backward=False, module='unique')
    def g2p(x: arr2v, v: arr2v, C: arr2m, J: arr2s, grid_v: arr3v,  # noqa: N803
            seg_a: arr2v, seg_b: arr2v, node_d: arr3s, inv_dx: S, dt: S, radius: S, vmax: S,
            lo: S, hi: S, n_grid: int, x1: arr2v, v1: arr2v, C1: arr2m, J1: arr2s,  # noqa: N803
            events: arr3i, overflow: wp.array(dtype=int)):
        # Forward only: the engines' G2P with its capsule sweeps over every segment; it
        # records, per particle, the segments that projected it, in order (``events``, -1
        # after the last), for the differentiable replay :func:`g2p_apply`.
        s, p = wp.tid()
        xn, new_v, new_c, new_j = gather(x, C, J, grid_v, s, p, inv_dx, dt, vmax)
        n_ev = int(0)  # noqa: UP018 - Warp: a mutable (dynamic) local
        reach = S(2.0) * radius
        gi = wp.clamp(int(xn[0] * inv_dx + S(0.5)), 0, n_grid - 1)
        gj = wp.clamp(int(xn[1] * inv_dx + S(0.5)), 0, n_grid - 1)
        if node_d[s, gi, gj] < radius + S(0.75) / inv_dx:
            for _sweep in range(passes):
                for k in range(n_seg_rt):
                    a = seg_a[s, k]
                    b = seg_b[s, k]
                    # a segment whose box grown by 2 r misses xn is farther than r: skipped
                    # (the engines test it and find d >= r; the result is the same)
                    if (xn[0] > wp.min(a[0], b[0]) - reach and xn[0] < wp.max(a[0], b[0]) + reach
                            and xn[1] > wp.min(a[1], b[1]) - reach
                            and xn[1] < wp.max(a[1], b[1]) + reach):
                        c = closest_on_segment(xn, a, b)
                        d = wp.length(xn - c)
                        if d < radius:
                            xn, new_v = project(xn, new_v, a, b, c, d, radius)
                            if n_ev < max_events:
                                events[s, p, n_ev] = k
                            else:
                                wp.atomic_add(overflow, 0, 1)
                            n_ev += 1
        for e in range(n_ev, max_events):
            events[s, p, e] = -1
        xw, vw = walls(xn, new_v, lo, hi)
        x1[s, p] = xw
        v1[s, p] = vw
        C1[s, p] = new_c
        J1[s, p] = new_j

    @wp.kernel(**DIFF_KERNEL)
    def g2p_apply(x: arr2v, v: arr2v, C: arr2m, J: arr2s, grid_v: arr3v,  # noqa: N803
                  seg_a: arr2v, seg_b: arr2v, events: arr3i, inv_dx: S, dt: S, radius: S,
                  vmax: S, lo: S, hi: S, x1: arr2v, v1: arr2v, C1: arr2m,  # noqa: N803
                  J1: arr2s):  # noqa: N803
        # Differentiable G2P: the projections that the sweep of :func:`g2p` made, replayed
        # in order on the same values, give the same result; the tests of the segments that
        # did not project have no gradient (they only pick branches) and are not repeated.
        s, p = wp.tid()
        xn, new_v, new_c, new_j = gather(x, C, J, grid_v, s, p, inv_dx, dt, vmax)
        for e in range(wp.static(max_events)):
            k = events[s, p, e]
            if k >= 0:
                a = seg_a[s, k]
                b = seg_b[s, k]
                c = closest_on_segment(xn, a, b)
                d = wp.length(xn - c)
                xn, new_v = project(xn, new_v, a, b, c, d, radius)
        xw, vw = walls(xn, new_v, lo, hi)
        x1[s, p] = xw
        v1[s, p] = vw
        C1[s, p] = new_c
        J1[s, p] = new_j

    return {'node_field': node_field, 'p2g': p2g, 'grid_update': grid_update, 'g2p': g2p,

            'g2p_apply': g2p_apply,
            'vec2': vec2, 'mat22': mat22, 'S': S}


@dataclass
class ForwardRecord:
    """What the backward pass needs of a rollout.

    Attributes:
        checkpoints: state at the start of every frame, ``F + 1`` tuples of NumPy arrays
            ``(x [B, N, 2], v [B, N, 2], C [B, N, 2, 2], J [B, N])`` (the last is the final).
        segments: collider segments ``[B, K, 2, 2]``.
        frames: number of frames F.
        overflow: capsule projections past ``MAX_EVENTS`` in one particle's substep (their
            gradient is dropped; 0 over full rollouts of 8 random designs of every task).
        substeps: None (the backward pass recomputes every frame from its checkpoint), or per
            frame the states of its substeps 1..n-1 and the projection events of its G2P
            (``(x, v, C, J, events)``, events as int8), so that the backward pass recomputes
            only the grids (P2G and the grid update), not G2P and its capsule sweeps.

    """

    checkpoints: list
    segments: np.ndarray
    frames: int
    overflow: int = 0
    substeps: list | None = None

    def final_positions(self) -> np.ndarray:
        """Positions after the last frame, ``[B, N, 2]``."""
        return self.checkpoints[-1][0].copy()


class DiffMPMSolver:
    """Differentiable MLS-MPM for ``batch`` scenes of ``n_particles`` particles, K segments.

    ``dtype`` is ``'float32'`` (the engines' arithmetic) or ``'float64'`` (gradient checks).
    All buffers are allocated once: the ``n + 1`` states and ``n`` grids of one frame of
    ``n = substeps_per_frame`` substeps, their adjoints, the colliders; every kernel launch is
    recorded once and replayed (Warp's argument packing costs more than a small kernel).
    """

    def __init__(self, sim: SimConfig, batch: int, n_particles: int, particle_volume: float,
                 n_segments: int, dtype: str = 'float32'):
        """Build kernels and buffers; ``n_segments`` is K (tool and obstacle segments, >= 1)."""
        sim.validate()
        if batch < 1 or n_particles < 1 or n_segments < 1:
            raise ValueError(f'need batch, n_particles, n_segments >= 1, got {batch}, '
                             f'{n_particles}, {n_segments}')
        if dtype not in DTYPES:
            raise ValueError(f'dtype must be one of {", ".join(DTYPES)}, got {dtype!r}')
        wp.init()
        self.sim = sim
        self.batch = batch
        self.n_particles = n_particles
        self.n_segments = n_segments
        self.dtype = dtype
        self.np_dtype = NP_DTYPES[dtype]
        self._k = _kernels(dtype, n_segments)
        self.p_vol = float(particle_volume)
        self.p_mass = self.p_vol * 1.0  # water density 1, as in the engines
        self.lo, self.hi = sim.particle_bounds
        self.vmax = sim.max_particle_speed
        n = sim.substeps_per_frame
        g = sim.n_grid
        pshape = (batch, n_particles)
        gshape = (batch, g, g)
        # states 0..n of a frame, grids 0..n-1, and the adjoints of both
        self._st = self._fields(n + 1, pshape, 'vvms')
        self._gr = self._fields(n, gshape, 'vsv')
        self._adj_st = self._fields(n + 1, pshape, 'vvms')
        self._adj_gr = self._fields(n, gshape, 'vsv')
        self._seg = self._fields(None, (batch, n_segments), 'vv')
        self._adj_seg = self._fields(None, (batch, n_segments), 'vv')
        self._node = self._fields(None, gshape, 'sv')
        self._adj_node_n = self._zeros(gshape, 'v')
        self._events = wp.zeros((n, batch, n_particles, MAX_EVENTS), dtype=int, device=DEVICE)
        self._overflow = wp.zeros(1, dtype=int, device=DEVICE)
        # per substep and scene, the base-node range of P2G (reset to empty every frame)
        self._box = wp.zeros((n, batch, 4), dtype=int, device=DEVICE)
        self._box_empty = np.tile(np.array([g, -1, g, -1], np.int32), (n, batch, 1))
        self._record_launches()
        #: None, or ``{phase: [wall s, thread CPU s, count]}`` accumulated by every phase of
        #: :meth:`forward` and :meth:`backward` (``bench/grad_profile.py``).
        self.profile: dict | None = None

    def _tick(self, name: str, t0: tuple) -> tuple:
        """Add the time since ``t0`` (from :meth:`_now`) to phase ``name``; return now."""
        now = self._now()
        if self.profile is not None:
            acc = self.profile.setdefault(name, [0.0, 0.0, 0])
            acc[0] += now[0] - t0[0]
            acc[1] += now[1] - t0[1]
            acc[2] += 1
        return now

    def _now(self) -> tuple:
        return (time.perf_counter(), time.thread_time()) if self.profile is not None else ()

    # ----------------------------------------------------------------- buffers
    def _zeros(self, shape, kind: str) -> wp.array:
        dt = {'v': self._k['vec2'], 'm': self._k['mat22'], 's': self._k['S']}[kind]
        return wp.zeros(shape, dtype=dt, device=DEVICE)

    def _fields(self, count: int | None, shape, kinds: str) -> list:
        """One array per kind, of shape ``[count, *shape]`` (``shape`` if count is None)."""
        full = shape if count is None else (count, *shape)
        return [self._zeros(full, kind) for kind in kinds]

    @staticmethod
    def _at(fields: list, t: int) -> list:
        return [f[t] for f in fields]

    def _record_launches(self) -> None:
        sim = self.sim
        g = sim.n_grid
        k = self._k
        inv_dx = float(g)
        dims_p = (self.batch, self.n_particles)
        dims_g = (self.batch, g)
        seg_a, seg_b = self._seg
        node_d, node_n = self._node
        adj_seg_a, adj_seg_b = self._adj_seg
        self._fwd, self._bwd = [], []
        for t in range(sim.substeps_per_frame):
            a, b = self._at(self._st, t), self._at(self._st, t + 1)
            mv, m, gv = self._at(self._gr, t)
            aa, ab = self._at(self._adj_st, t), self._at(self._adj_st, t + 1)
            amv, am, agv = self._at(self._adj_gr, t)
            box = self._box[t]
            p2g_in = [*a, mv, m, inv_dx, sim.dt, self.p_vol, self.p_mass, sim.bulk_modulus,
                      box]
            upd_in = [mv, m, node_d, node_n, sim.dt, sim.gravity, sim.wall_cells, g,
                      sim.tool_radius + sim.dx, sim.tool_friction, box]
            g2p_in = [*a, gv, seg_a, seg_b, node_d, inv_dx, sim.dt, sim.tool_radius,
                      self.vmax, self.lo, self.hi, g]
            apply_in = [*a, gv, seg_a, seg_b, self._events[t], inv_dx, sim.dt,
                        sim.tool_radius, self.vmax, self.lo, self.hi]
            self._fwd.append([
                wp.launch(k['p2g'], dim=dims_p, inputs=p2g_in, device=DEVICE,
                          record_cmd=True),
                wp.launch(k['grid_update'], dim=dims_g, inputs=upd_in, outputs=[gv],
                          device=DEVICE, record_cmd=True),
                wp.launch(k['g2p'], dim=dims_p, inputs=g2p_in,
                          outputs=[*b, self._events[t], self._overflow], device=DEVICE,
                          record_cmd=True)])
            nd = None  # no gradient through node distances (they only select branches)
            self._bwd.append([
                wp.launch(k['g2p_apply'], dim=dims_p, inputs=apply_in, outputs=b,
                          adj_inputs=[*aa, agv, adj_seg_a, adj_seg_b, None,
                                      0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                          adj_outputs=ab, adjoint=True, device=DEVICE, record_cmd=True),
                wp.launch(k['grid_update'], dim=dims_g, inputs=upd_in, outputs=[gv],
                          adj_inputs=[amv, am, nd, self._adj_node_n, 0.0, 0.0, 0, 0, 0.0, 0.0,
                                      None],
                          adj_outputs=[agv], adjoint=True, device=DEVICE, record_cmd=True),
                wp.launch(k['p2g'], dim=dims_p, inputs=p2g_in,
                          adj_inputs=[*aa, amv, am, 0.0, 0.0, 0.0, 0.0, 0.0, None], adjoint=True,
                          device=DEVICE, record_cmd=True)])
        nf = [seg_a, seg_b, sim.dx]
        self._node_fwd = wp.launch(k['node_field'], dim=(self.batch, g, g), inputs=nf,
                                   outputs=[node_d, node_n], device=DEVICE, record_cmd=True)
        self._node_bwd = wp.launch(k['node_field'], dim=(self.batch, g, g), inputs=nf,
                                   outputs=[node_d, node_n],
                                   adj_inputs=[adj_seg_a, adj_seg_b, 0.0],
                                   adj_outputs=[None, self._adj_node_n], adjoint=True,
                                   device=DEVICE, record_cmd=True)

    def _load(self, fields: list, t: int, arrays) -> None:
        for f, src in zip(fields, arrays, strict=True):
            f[t].assign(np.ascontiguousarray(src, self.np_dtype))

    def _save(self, fields: list, t: int) -> tuple:
        return tuple(f[t].numpy().copy() for f in fields)

    def _run_frame(self, phase: str, *, grids_only: bool = False) -> None:
        """Substeps of one frame from state 0 to state n (grids zeroed first).

        ``grids_only``: the states of every substep are loaded; only P2G and the grid update
        run, to give each substep's grids (and P2G boxes) to the adjoint kernels.
        """
        t = self._now()
        self._gr[0].zero_()
        self._gr[1].zero_()
        self._box.assign(self._box_empty)
        t = self._tick(f'{phase}: zero grids', t)
        for launches in self._fwd:
            for name, launch in zip(FWD_NAMES, launches[:2] if grids_only else launches,
                                    strict=False):
                launch.launch()
                t = self._tick(f'{phase}: {name}', t)

    def _set_segments(self, segments: np.ndarray) -> None:
        seg = np.asarray(segments, self.np_dtype)
        if seg.shape != (self.batch, self.n_segments, 2, 2):
            raise ValueError(f'segments must have shape [{self.batch}, {self.n_segments}, 2, '
                             f'2], got {seg.shape}')
        self._seg[0].assign(np.ascontiguousarray(seg[:, :, 0]))
        self._seg[1].assign(np.ascontiguousarray(seg[:, :, 1]))
        self._node_fwd.launch()

    # ----------------------------------------------------------------- public API
    def substep_bytes(self, frames: int) -> int:
        """Bytes that :attr:`ForwardRecord.substeps` takes for ``frames`` frames."""
        n = self.sim.substeps_per_frame
        per = self.batch * self.n_particles
        state = 9 * np.dtype(self.np_dtype).itemsize  # x, v, C, J
        return int(frames) * per * ((n - 1) * state + n * MAX_EVENTS * self._event_dtype.itemsize)

    @property
    def _event_dtype(self) -> np.dtype:
        return np.dtype(np.int8 if self.n_segments <= 127 else np.int32)

    def forward(self, positions: np.ndarray, segments: np.ndarray,
                frames: int, *, keep_substeps: bool | None = None) -> ForwardRecord:
        """Roll out ``frames`` frames from rest at ``positions`` against ``segments``.

        Args:
            positions: initial positions ``[N, 2]`` (shared) or ``[B, N, 2]``.
            segments: collider segments ``[B, K, 2, 2]`` (tools then obstacles).
            frames: number of frames F >= 0.
            keep_substeps: keep every substep's state for the backward pass
                (:attr:`ForwardRecord.substeps`); None: if it takes at most
                ``SUBSTEP_STORE_BYTES`` (see :meth:`substep_bytes`).

        Returns:
            A :class:`ForwardRecord` with the state of every frame boundary.

        """
        if frames < 0:
            raise ValueError(f'frames must be >= 0, got {frames}')
        pos = self.sim.initial_state_positions(positions, self.batch, self.n_particles)
        self._set_segments(segments)
        rec = ForwardRecord(checkpoints=[], segments=np.array(segments, np.float64),
                            frames=int(frames))
        shape = (self.batch, self.n_particles)
        n = self.sim.substeps_per_frame
        self._load(self._st, 0, (pos, np.zeros((*shape, 2)), np.zeros((*shape, 2, 2)),
                                 np.ones(shape)))
        rec.checkpoints.append(self._save(self._st, 0))
        if keep_substeps is None:
            keep_substeps = self.substep_bytes(rec.frames) <= SUBSTEP_STORE_BYTES
        rec.substeps = [] if keep_substeps else None
        self._overflow.zero_()
        for _ in range(rec.frames):
            self._run_frame('forward')
            t = self._now()
            if rec.substeps is not None:
                rec.substeps.append((*(f.numpy()[1:n].copy() for f in self._st),
                                     self._events.numpy().astype(self._event_dtype)))
            for f in self._st:
                wp.copy(f[0], f[n])
            rec.checkpoints.append(self._save(self._st, 0))
            self._tick('forward: checkpoint', t)
        rec.overflow = int(self._overflow.numpy()[0])
        return rec

    def backward(self, rec: ForwardRecord, adj_x: np.ndarray, *, window: int | None = None,
                 clip: float | None = None) -> np.ndarray:
        """Gradient of a loss w.r.t. the segments, given ``dL/dx_final`` ``adj_x [B, N, 2]``.

        Args:
            rec: the record of :meth:`forward` (of this solver).
            adj_x: gradient of the loss w.r.t. the final positions, ``[B, N, 2]``.
            window: backpropagate through the last ``window`` frames only (None: all).
            clip: if set, rescale each scene's state adjoint (x, v, C, J together) at every
                frame boundary to at most ``clip`` times the L2 norm of that scene's
                ``adj_x`` (scale-free: the energy's scale drops out).

        Returns:
            ``dL/dsegments`` ``[B, K, 2, 2]`` (end point a, end point b), as float64.

        """
        n = self.sim.substeps_per_frame
        shape = (self.batch, self.n_particles)
        self._set_segments(rec.segments)
        for arr in (*self._adj_seg, self._adj_node_n):
            arr.zero_()
        self._load(self._adj_st, n, (np.asarray(adj_x).reshape(*shape, 2),
                                     np.zeros((*shape, 2)), np.zeros((*shape, 2, 2)),
                                     np.zeros(shape)))
        base = np.sqrt((np.asarray(adj_x, np.float64) ** 2).reshape(self.batch, -1).sum(1))
        first = 0 if window is None else max(0, rec.frames - int(window))
        for f in range(rec.frames - 1, first - 1, -1):
            t = self._now()
            self._load(self._st, 0, rec.checkpoints[f])
            if rec.substeps is None:
                self._tick('recompute: load checkpoint', t)
                self._run_frame('recompute')
            else:
                self._load(self._st, n, rec.checkpoints[f + 1])
                *states, events = rec.substeps[f]
                for field, src in zip(self._st, states, strict=True):
                    field.numpy()[1:n] = src
                self._events.numpy()[:] = events
                self._tick('recompute: load substeps', t)
                self._run_frame('recompute', grids_only=True)
            t = self._now()
            for arr in self._adj_gr:
                arr.zero_()
            for arr in self._adj_st:
                arr[:n].zero_()
            t = self._tick('backward: zero adjoints', t)
            for launches in reversed(self._bwd):
                for name, launch in zip(BWD_NAMES, launches, strict=True):
                    launch.launch()
                    t = self._tick(f'backward: {name}', t)
            if clip is not None:
                self._clip(float(clip) * base)
            for arr in self._adj_st:
                wp.copy(arr[n], arr[0])
            self._tick('backward: clip, carry adjoint', t)
        self._node_bwd.launch()
        return np.stack([a.numpy() for a in self._adj_seg], axis=2).astype(np.float64)

    def _clip(self, max_norm: np.ndarray) -> None:
        """Rescale each scene's state adjoint at state 0 to L2 norm <= ``max_norm [B]``."""
        parts = [a[0].numpy() for a in self._adj_st]
        norm = np.sqrt(sum((p.astype(np.float64) ** 2).reshape(self.batch, -1).sum(1)
                           for p in parts))
        scale = np.minimum(1.0, max_norm / np.maximum(norm, 1e-30))
        for arr, p in zip(self._adj_st, parts, strict=True):
            sc = scale.reshape((-1,) + (1,) * (p.ndim - 1))
            arr[0].assign((p * sc).astype(self.np_dtype))


def default_workers(batch: int) -> int:
    """Threads for a batch of ``batch`` scenes: the CPUs this process may use, at most B."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(int(batch), cpus))


@dataclass
class SplitRecord:
    """The :class:`ForwardRecord` of every part of a :class:`SplitDiffMPM`, in batch order."""

    parts: list

    @property
    def overflow(self) -> int:
        """Capsule projections past ``MAX_EVENTS``, over all parts."""
        return sum(r.overflow for r in self.parts)

    def final_positions(self) -> np.ndarray:
        """Positions after the last frame, ``[B, N, 2]``."""
        return np.concatenate([r.final_positions() for r in self.parts])


class SplitDiffMPM:
    """:class:`DiffMPMSolver` over ``workers`` contiguous slices of the batch, one thread each.

    Warp runs a CPU kernel on the calling thread and releases the GIL while it runs, so the
    slices' launches run in parallel on as many cores. Every kernel indexes one scene at a time
    (the P2G atomics of a scene are still added in particle order), so energies and gradients
    equal the one-solver ones bit for bit (tested). Same ``forward`` / ``backward`` API, with a
    :class:`SplitRecord` for a record.
    """

    def __init__(self, sim: SimConfig, batch: int, n_particles: int, particle_volume: float,
                 n_segments: int, dtype: str = 'float32', workers: int = 2):
        """Build one solver per slice (``workers`` is capped at ``batch``)."""
        if workers < 1:
            raise ValueError(f'workers must be >= 1, got {workers}')
        sizes = [len(a) for a in np.array_split(np.arange(batch), min(workers, batch))]
        self.batch = batch
        self.bounds = np.cumsum([0, *sizes])
        self.parts = [DiffMPMSolver(sim, b, n_particles, particle_volume, n_segments, dtype)
                      for b in sizes]

    def _map(self, fn, *per_part) -> list:
        if len(self.parts) == 1:
            return [fn(self.parts[0], *(a[0] for a in per_part))]
        with ThreadPoolExecutor(len(self.parts)) as pool:
            futures = [pool.submit(fn, s, *args)
                       for s, args in zip(self.parts, zip(*per_part, strict=True), strict=True)]
            return [f.result() for f in futures]

    def _slices(self, arr: np.ndarray) -> list:
        return [arr[lo:hi] for lo, hi in zip(self.bounds[:-1], self.bounds[1:], strict=True)]

    def forward(self, positions: np.ndarray, segments: np.ndarray, frames: int,
                **kwargs) -> SplitRecord:
        """:meth:`DiffMPMSolver.forward` of every slice, in parallel.

        ``SUBSTEP_STORE_BYTES`` bounds the substep states of all slices together.
        """
        if kwargs.get('keep_substeps') is None:
            kwargs['keep_substeps'] = sum(s.substep_bytes(frames)
                                          for s in self.parts) <= SUBSTEP_STORE_BYTES
        pos = np.asarray(positions)
        pos = [pos] * len(self.parts) if pos.ndim == 2 else self._slices(pos)
        seg = np.asarray(segments)
        if seg.shape[:1] != (self.batch,):
            raise ValueError(f'segments must have {self.batch} scenes, got shape {seg.shape}')
        return SplitRecord(self._map(lambda s, p, g: s.forward(p, g, frames, **kwargs), pos,
                                     self._slices(seg)))

    def backward(self, rec: SplitRecord, adj_x: np.ndarray, **kwargs) -> np.ndarray:
        """:meth:`DiffMPMSolver.backward` of every slice, in parallel: ``[B, K, 2, 2]``."""
        return np.concatenate(self._map(lambda s, r, a: s.backward(r, a, **kwargs), rec.parts,
                                        self._slices(np.asarray(adj_x))))
