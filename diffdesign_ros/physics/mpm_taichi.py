"""Batched 2D MLS-MPM water with rigid capsule colliders, on Taichi (CPU).

A drop-in alternative to :class:`diffdesign_ros.physics.mpm.MPMSolver` (Warp): the same public
API, the same algorithm step for step and the same float32 arithmetic in the same order (grid
band slip with Coulomb friction, speed cap, two particle projection sweeps over all segments,
wall clamp), so both engines agree to rounding; on x86-64 they agree bit for bit (neither
engine fuses multiply-adds). See :mod:`diffdesign_ros.physics.mpm` for the physics.

Speed comes from three Taichi patterns measured on this code (``bench/mpm_engines.py``):

* one kernel launch runs all ``n_substeps`` substeps (a serialised outer loop with the four
  stages as inner loops), so the per-launch cost of Taichi (tens of microseconds) is paid once
  per :meth:`TaichiMPMSolver.advance` call, not four times per substep;
* every loop is serial, like Warp's CPU backend (Taichi's thread pool costs more than it
  gains on grids of 64^2 and a few thousand particles);
* particle and grid arrays are flat 1D ``ti.ndarray`` (scene-major: element ``s * N + p``,
  node ``(s * G + i) * G + j``) passed as kernel arguments, so the kernels compile once per
  process for any batch size, particle count and segment count. Kernels on fields
  (``ti.template()`` arguments) ran about 15 % faster per substep, but compile once per field
  set, i.e. for every new state (0.6 s cold, 0.2 s from the offline cache), and fields cannot
  be freed cheaply.

No ``from __future__ import annotations`` here: Taichi evaluates kernel annotations.

Taichi is initialised lazily, once per process, by :func:`_ensure_taichi`, with its banner kept
off stdout (the CLI prints JSON there).
"""

import contextlib
import io
import os
import sys
from dataclasses import dataclass

import numpy as np

from diffdesign_ros.physics.tasks import SimConfig

COLLIDER_PASSES = 2  # projection sweeps over all segments, as in the Warp solver

_TI = None  # the taichi module once initialised
_KERNELS: dict | None = None


@contextlib.contextmanager
def stdout_to_stderr():
    """Keep stdout clean meanwhile: C/C++ writes to fd 1 go to stderr, Python prints are dropped.

    Taichi prints its banners both ways; callers that must emit only JSON (the benchmarks, the
    CLI) wrap Taichi's import, ``ti.init`` and their runs in this.
    """
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # e.g. an in-memory stdout: Python only
        with contextlib.redirect_stdout(sys.stderr):
            yield
        return
    saved = os.dup(fd)
    try:
        sys.stderr.flush()
        os.dup2(sys.stderr.fileno(), fd)
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


def _ensure_taichi():
    """Import and initialise Taichi for the CPU once per process; return the module.

    The version header printed at import is switched off (``ENABLE_TAICHI_HEADER_PRINT``), as
    is the Python print buffer (``TI_ENABLE_PYBUF``), the ``Starting on arch`` line of
    ``ti.init`` is dropped, and anything else Taichi writes to stdout meanwhile goes to
    stderr. ``fast_math=False`` keeps IEEE float32 arithmetic (no fused multiply-adds, no
    reciprocal division), matching Warp's CPU kernels bit for bit. A Taichi program that
    someone else initialised first is used as it is (its ``fast_math`` may then round
    differently); after a later ``ti.init`` / ``ti.reset`` elsewhere, existing solvers refuse
    to run (their arrays died with the old program) and new ones work.
    """
    global _TI
    if _TI is not None and _TI.lang.impl.get_runtime().prog is not None:
        return _TI
    os.environ.setdefault('ENABLE_TAICHI_HEADER_PRINT', '0')
    # No Python print buffer (Taichi turns it on whenever sys.stdout is wrapped, as under
    # pytest): it wraps every kernel call in a print() to stdout. No kernel here prints.
    os.environ.setdefault('TI_ENABLE_PYBUF', '0')
    with stdout_to_stderr():
        import taichi as ti  # noqa: PLC0415 - imported on first use (the banner is suppressed)

        if ti.lang.impl.get_runtime().prog is None:
            ti.init(arch=ti.cpu, cpu_max_num_threads=1, default_fp=ti.f32, default_ip=ti.i32,
                    fast_math=False, offline_cache=True, log_level=ti.WARN)
    _TI = ti
    return ti


def _program():
    """Return the current Taichi program (it changes on ``ti.init`` / ``ti.reset``)."""
    return _ensure_taichi().lang.impl.get_runtime().prog


def _kernels() -> dict:
    """Define the Taichi kernels once per process (compiled lazily on first launch)."""
    global _KERNELS
    if _KERNELS is not None:
        return _KERNELS
    ti = _ensure_taichi()
    vec2 = ti.types.vector(2, ti.f32)
    arr_f = ti.types.ndarray(dtype=ti.f32, ndim=1)
    arr_v = ti.types.ndarray(dtype=vec2, ndim=1)
    arr_m = ti.types.ndarray(dtype=ti.types.matrix(2, 2, ti.f32), ndim=1)

    @ti.func
    def closest_on_segment(p, a, b):
        """Closest point to ``p`` on segment ``ab`` (Warp's arithmetic order)."""
        ab = b - a
        den = ab[0] * ab[0] + ab[1] * ab[1]
        t = 0.0
        if den > 0.0:
            d = p - a
            t = ti.min(ti.max((d[0] * ab[0] + d[1] * ab[1]) / den, 0.0), 1.0)
        return a + t * ab

    @ti.func
    def bspline_weights(f):
        """Quadratic B-spline weights of the 3 nodes from the base node (as in mpm.py)."""
        return ti.Vector([0.5 * (1.5 - f) * (1.5 - f), 0.75 - (f - 1.0) * (f - 1.0),
                          0.5 * (f - 0.5) * (f - 0.5)])

    @ti.func
    def length(u):
        return ti.sqrt(u[0] * u[0] + u[1] * u[1])

    @ti.kernel
    def node_field(seg_a: arr_v, seg_b: arr_v, n_seg: ti.i32, n_scenes: ti.i32, n_grid: ti.i32,
                   dx: ti.f32, node_d: arr_f, node_n: arr_v):
        ti.loop_config(serialize=True)
        for t in range(n_scenes * n_grid * n_grid):
            s = t // (n_grid * n_grid)
            i = (t // n_grid) % n_grid
            j = t % n_grid
            p = vec2(ti.cast(i, ti.f32) * dx, ti.cast(j, ti.f32) * dx)
            best = 1.0e6
            normal = vec2(0.0, 0.0)
            for k in range(n_seg):
                c = closest_on_segment(p, seg_a[s * n_seg + k], seg_b[s * n_seg + k])
                d = length(p - c)
                if d < best:
                    best = d
                    if d > 1.0e-9:
                        normal = (p - c) / d
                    else:
                        normal = vec2(0.0, 0.0)
            node_d[t] = best
            node_n[t] = normal

    @ti.kernel
    def advance(x: arr_v, v: arr_v, cm: arr_m, jv: arr_f, grid_v: arr_v, grid_m: arr_f,
                seg_a: arr_v, seg_b: arr_v, node_d: arr_f, node_n: arr_v,
                n_scenes: ti.i32, n_part: ti.i32, n_seg: ti.i32, n_grid: ti.i32,
                n_substeps: ti.i32, passes: ti.i32, bound: ti.i32, inv_dx: ti.f32, dt: ti.f32,
                p_vol: ti.f32, p_mass: ti.f32, bulk: ti.f32, gravity: ti.f32, band: ti.f32,
                friction: ti.f32, radius: ti.f32, vmax: ti.f32, lo: ti.f32, hi: ti.f32):
        gg = n_grid * n_grid
        n_nodes = n_scenes * gg
        n_all = n_scenes * n_part
        near = radius + 0.75 / inv_dx
        ti.loop_config(serialize=True)
        for _step in range(n_substeps):
            for t in range(n_nodes):
                grid_v[t] = vec2(0.0, 0.0)
                grid_m[t] = 0.0
            # P2G
            for q in range(n_all):
                s = q // n_part
                xp = x[q] * inv_dx
                bx = ti.cast(xp[0] - 0.5, ti.i32)
                by = ti.cast(xp[1] - 0.5, ti.i32)
                f = xp - vec2(ti.cast(bx, ti.f32), ti.cast(by, ti.f32))
                wx = bspline_weights(f[0])
                wy = bspline_weights(f[1])
                stress = -dt * 4.0 * bulk * p_vol * (jv[q] - 1.0) * inv_dx * inv_dx
                c = cm[q]
                a00 = stress + p_mass * c[0, 0]
                a01 = p_mass * c[0, 1]
                a10 = p_mass * c[1, 0]
                a11 = stress + p_mass * c[1, 1]
                mv = p_mass * v[q]
                base = (s * n_grid + bx) * n_grid + by
                for i in ti.static(range(3)):
                    for j in ti.static(range(3)):
                        dpx = (float(i) - f[0]) / inv_dx
                        dpy = (float(j) - f[1]) / inv_dx
                        w = wx[i] * wy[j]
                        # Warp's mat * vec: column 0 times dpos[0] plus column 1 times dpos[1]
                        mom = vec2(mv[0] + (a00 * dpx + a01 * dpy),
                                   mv[1] + (a10 * dpx + a11 * dpy))
                        node = base + i * n_grid + j
                        grid_v[node] += w * mom
                        grid_m[node] += w * p_mass
            # Grid update: gravity, collider band (slip + Coulomb friction), walls
            for t in range(n_nodes):
                m = grid_m[t]
                if m > 0.0:
                    i = (t // n_grid) % n_grid
                    j = t % n_grid
                    gv = grid_v[t]
                    vel = vec2(gv[0] / m, gv[1] / m) + vec2(0.0, -dt * gravity)
                    if node_d[t] < band:
                        n = node_n[t]
                        if n[0] * n[0] + n[1] * n[1] < 0.25:
                            vel = vec2(0.0, 0.0)
                        else:
                            vn = vel[0] * n[0] + vel[1] * n[1]
                            if vn < 0.0:
                                vt = vel - vn * n
                                lt = length(vt)
                                vel = vec2(0.0, 0.0)
                                if lt > -friction * vn:
                                    vel = vt * (1.0 + friction * vn / lt)
                    vx = vel[0]
                    vy = vel[1]
                    if (i < bound and vx < 0.0) or (i > n_grid - bound and vx > 0.0):
                        vx = 0.0
                    if (j < bound and vy < 0.0) or (j > n_grid - bound and vy > 0.0):
                        vy = 0.0
                    grid_v[t] = vec2(vx, vy)
            # G2P, speed cap, advection, capsule projection, walls
            for q in range(n_all):
                s = q // n_part
                xq = x[q]
                xp = xq * inv_dx
                bx = ti.cast(xp[0] - 0.5, ti.i32)
                by = ti.cast(xp[1] - 0.5, ti.i32)
                f = xp - vec2(ti.cast(bx, ti.f32), ti.cast(by, ti.f32))
                wx = bspline_weights(f[0])
                wy = bspline_weights(f[1])
                new_v = vec2(0.0, 0.0)
                c00 = 0.0
                c01 = 0.0
                c10 = 0.0
                c11 = 0.0
                base = (s * n_grid + bx) * n_grid + by
                for i in ti.static(range(3)):
                    for j in ti.static(range(3)):
                        w = wx[i] * wy[j]
                        g = grid_v[base + i * n_grid + j]
                        new_v = new_v + w * g
                        sw = 4.0 * inv_dx * w
                        ox = float(i) - f[0]
                        oy = float(j) - f[1]
                        c00 = c00 + sw * (g[0] * ox)
                        c01 = c01 + sw * (g[0] * oy)
                        c10 = c10 + sw * (g[1] * ox)
                        c11 = c11 + sw * (g[1] * oy)
                jv[q] = jv[q] * (1.0 + dt * (c00 + c11))
                speed = length(new_v)
                if speed > vmax:
                    new_v = new_v * (vmax / speed)
                xn = xq + dt * new_v
                gi = ti.min(ti.max(ti.cast(xn[0] * inv_dx + 0.5, ti.i32), 0), n_grid - 1)
                gj = ti.min(ti.max(ti.cast(xn[1] * inv_dx + 0.5, ti.i32), 0), n_grid - 1)
                if node_d[(s * n_grid + gi) * n_grid + gj] < near:
                    for _sweep in range(passes):
                        for k in range(n_seg):
                            a = seg_a[s * n_seg + k]
                            b = seg_b[s * n_seg + k]
                            cp = closest_on_segment(xn, a, b)
                            d = length(xn - cp)
                            if d < radius:
                                n = vec2(0.0, 0.0)
                                if d > 1.0e-9:
                                    n = (xn - cp) / d
                                else:
                                    perp = vec2(a[1] - b[1], b[0] - a[0])
                                    lp = length(perp)
                                    if lp > 0.0:
                                        n = perp / lp
                                xn = cp + radius * n
                                vn = new_v[0] * n[0] + new_v[1] * n[1]
                                if vn < 0.0:
                                    new_v = new_v - vn * n
                vx = new_v[0]
                vy = new_v[1]
                px = xn[0]
                py = xn[1]
                if px < lo:
                    px = lo
                    vx = ti.max(vx, 0.0)
                if px > hi:
                    px = hi
                    vx = ti.min(vx, 0.0)
                if py < lo:
                    py = lo
                    vy = ti.max(vy, 0.0)
                if py > hi:
                    py = hi
                    vy = ti.min(vy, 0.0)
                x[q] = vec2(px, py)
                v[q] = vec2(vx, vy)
                cm[q] = ti.Matrix([[c00, c01], [c10, c11]])

    _KERNELS = {'node_field': node_field, 'advance': advance}
    return _KERNELS


def _ndarray(values: np.ndarray, kind: str):
    """Return a flat Taichi ndarray of ``values`` (``kind``: 'f' f32, 'v' vec2, 'm' mat22)."""
    ti = _ensure_taichi()
    values = np.ascontiguousarray(values, np.float32)
    if kind == 'f':
        arr = ti.ndarray(ti.f32, shape=values.size)
        values = values.reshape(-1)
    elif kind == 'v':
        arr = ti.Vector.ndarray(2, ti.f32, shape=values.size // 2)
        values = values.reshape(-1, 2)
    else:
        arr = ti.Matrix.ndarray(2, 2, ti.f32, shape=values.size // 4)
        values = values.reshape(-1, 2, 2)
    arr.from_numpy(values)
    return arr


@dataclass
class TaichiMPMState:
    """Particle state of ``B`` scenes of ``N`` particles (flat Taichi ndarrays, in place).

    Attributes:
        x: positions, ``B * N`` vec2 (element ``s * N + p``).
        v: velocities, ``B * N`` vec2.
        C: APIC affine velocity matrices, ``B * N`` mat22.
        J: volume ratios, ``B * N`` float32.
        batch: number of scenes B.
        n_particles: particles per scene N.

    """

    x: object
    v: object
    C: object
    J: object
    batch: int
    n_particles: int

    def positions(self) -> np.ndarray:
        """Copy of the positions as float32 ``[B, N, 2]``."""
        return self.x.to_numpy().astype(np.float32).reshape(self.batch, self.n_particles, 2)

    def velocities(self) -> np.ndarray:
        """Copy of the velocities as float32 ``[B, N, 2]``."""
        return self.v.to_numpy().astype(np.float32).reshape(self.batch, self.n_particles, 2)

    def affine(self) -> np.ndarray:
        """Copy of the APIC matrices as float32 ``[B, N, 2, 2]``."""
        return self.C.to_numpy().astype(np.float32).reshape(self.batch, self.n_particles, 2, 2)

    def volume_ratios(self) -> np.ndarray:
        """Copy of the volume ratios J as float32 ``[B, N]``."""
        return self.J.to_numpy().astype(np.float32).reshape(self.batch, self.n_particles)


@dataclass
class TaichiColliders:
    """Static capsule colliders of ``B`` scenes: ``K`` segments each plus a node field.

    Attributes:
        seg_a: first end points, ``B * K`` vec2 (element ``s * K + k``).
        seg_b: second end points, ``B * K`` vec2.
        node_d: distance of every grid node to the nearest segment, ``B * G * G`` float32.
        node_n: unit normal from the nearest segment to the node, ``B * G * G`` vec2 (zero on
            a segment's centre line).
        batch: number of scenes B.
        n_grid: grid size G.

    """

    seg_a: object
    seg_b: object
    node_d: object
    node_n: object
    batch: int
    n_grid: int

    @property
    def n_segments(self) -> int:
        """Number of segments K per scene (1 far-away dummy when built from K = 0)."""
        return self.seg_a.shape[0] // self.batch

    def node_distance(self) -> np.ndarray:
        """Copy of the node distance field, float32 ``[B, G, G]``."""
        g = self.n_grid
        return self.node_d.to_numpy().astype(np.float32).reshape(self.batch, g, g)

    def node_normal(self) -> np.ndarray:
        """Copy of the node normal field, float32 ``[B, G, G, 2]``."""
        g = self.n_grid
        return self.node_n.to_numpy().astype(np.float32).reshape(self.batch, g, g, 2)


class TaichiMPMSolver:
    """MLS-MPM water for ``batch`` scenes of ``n_particles`` particles with ``SimConfig``.

    Same API and results (to rounding) as :class:`diffdesign_ros.physics.mpm.MPMSolver`; grid
    buffers are allocated once, :meth:`advance` runs all its substeps in one kernel launch.
    """

    def __init__(self, sim: SimConfig, batch: int, n_particles: int, particle_volume: float):
        """Allocate grids for ``batch`` scenes; ``particle_volume`` is the area per particle."""
        sim.validate()
        if batch < 1 or n_particles < 1:
            raise ValueError(f'need batch >= 1 and n_particles >= 1, got {batch}, {n_particles}')
        self._k = _kernels()
        self._prog = _program()
        self.sim = sim
        self.batch = batch
        self.n_particles = n_particles
        self.p_vol = float(particle_volume)
        self.p_mass = self.p_vol * 1.0  # water density 1
        g = sim.n_grid
        self.grid_v = _ndarray(np.zeros((batch * g * g, 2), np.float32), 'v')
        self.grid_m = _ndarray(np.zeros(batch * g * g, np.float32), 'f')
        self.lo = 2.0 * sim.dx
        self.hi = 1.0 - 2.0 * sim.dx
        self.vmax = 0.5 * sim.tool_radius / sim.dt

    def grid_mass(self) -> np.ndarray:
        """Grid masses of the last substep, float32 ``[B, G, G]``."""
        g = self.sim.n_grid
        return self.grid_m.to_numpy().astype(np.float32).reshape(self.batch, g, g)

    def grid_velocity(self) -> np.ndarray:
        """Grid velocities of the last substep (after the grid update), ``[B, G, G, 2]``."""
        g = self.sim.n_grid
        return self.grid_v.to_numpy().astype(np.float32).reshape(self.batch, g, g, 2)

    def init_state(self, positions: np.ndarray) -> TaichiMPMState:
        """State at rest at ``positions`` (``[N, 2]`` shared or ``[B, N, 2]``)."""
        pos = np.broadcast_to(np.asarray(positions, np.float32),
                              (self.batch, self.n_particles, 2)).copy()
        if not np.isfinite(pos).all():
            raise ValueError('initial positions contain NaN or inf')
        if (pos < self.lo).any() or (pos > self.hi).any():
            raise ValueError(f'initial positions must lie in [{self.lo}, {self.hi}]^2')
        n = self.batch * self.n_particles
        return TaichiMPMState(
            x=_ndarray(pos, 'v'), v=_ndarray(np.zeros((n, 2), np.float32), 'v'),
            C=_ndarray(np.zeros((n, 2, 2), np.float32), 'm'),
            J=_ndarray(np.ones(n, np.float32), 'f'), batch=self.batch,
            n_particles=self.n_particles)

    def state_from_arrays(self, x: np.ndarray, v: np.ndarray, C: np.ndarray,
                          J: np.ndarray) -> TaichiMPMState:
        """State from arrays ``x, v [B, N, 2]``, ``C [B, N, 2, 2]``, ``J [B, N]`` (copied)."""
        shape = (self.batch, self.n_particles)
        arrays = {'x': (x, (*shape, 2)), 'v': (v, (*shape, 2)), 'C': (C, (*shape, 2, 2)),
                  'J': (J, shape)}
        for name, (value, want) in arrays.items():
            if np.shape(value) != want:
                raise ValueError(f'{name} must have shape {list(want)}, got {np.shape(value)}')
        return TaichiMPMState(x=_ndarray(x, 'v'), v=_ndarray(v, 'v'), C=_ndarray(C, 'm'),
                              J=_ndarray(J, 'f'), batch=self.batch,
                              n_particles=self.n_particles)

    def colliders(self, segments: np.ndarray) -> TaichiColliders:
        """Build the colliders of every scene from segments ``[B, K, 2, 2]`` (K may be 0)."""
        seg = np.asarray(segments, np.float32)
        if seg.ndim != 4 or seg.shape[0] != self.batch or seg.shape[2:] != (2, 2):
            raise ValueError(f'segments must have shape [{self.batch}, K, 2, 2], '
                             f'got {seg.shape}')
        if _program() is not self._prog:
            raise RuntimeError('Taichi was re-initialised since this solver was made')
        g = self.sim.n_grid
        if seg.shape[1] == 0:  # one far-away degenerate segment, as in the Warp solver
            seg = np.full((self.batch, 1, 2, 2), 1.0e3, np.float32)
        col = TaichiColliders(
            seg_a=_ndarray(seg[:, :, 0], 'v'), seg_b=_ndarray(seg[:, :, 1], 'v'),
            node_d=_ndarray(np.zeros(self.batch * g * g, np.float32), 'f'),
            node_n=_ndarray(np.zeros((self.batch * g * g, 2), np.float32), 'v'),
            batch=self.batch, n_grid=g)
        self._k['node_field'](col.seg_a, col.seg_b, col.n_segments, self.batch, g,
                              self.sim.dx, col.node_d, col.node_n)
        return col

    def advance(self, state: TaichiMPMState, col: TaichiColliders,
                n_substeps: int) -> TaichiMPMState:
        """Run ``n_substeps`` MLS-MPM substeps on ``state`` in place and return it."""
        if state.batch != self.batch or state.n_particles != self.n_particles:
            raise ValueError('state was made for another batch size or particle count')
        if col.batch != self.batch:
            raise ValueError('colliders were made for another batch size')
        if _TI.lang.impl.get_runtime().prog is not self._prog:
            raise RuntimeError('Taichi was re-initialised since this solver was made '
                               '(ti.init / ti.reset): make a new solver and state')
        n_substeps = int(n_substeps)
        if n_substeps <= 0:
            return state
        sim = self.sim
        g = sim.n_grid
        self._k['advance'](
            state.x, state.v, state.C, state.J, self.grid_v, self.grid_m, col.seg_a, col.seg_b,
            col.node_d, col.node_n, self.batch, self.n_particles, col.n_segments, g, n_substeps,
            COLLIDER_PASSES, sim.wall_cells, float(g), sim.dt, self.p_vol, self.p_mass,
            sim.bulk_modulus, sim.gravity, sim.tool_radius + sim.dx, sim.tool_friction,
            sim.tool_radius, self.vmax, self.lo, self.hi)
        return state
