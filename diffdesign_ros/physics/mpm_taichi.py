"""Batched 2D MLS-MPM water with rigid capsule colliders, on Taichi (CPU).

A drop-in alternative to :class:`diffdesign_ros.physics.mpm_warp.MPMSolver` (Warp): the same public
API, the same algorithm step for step and the same float32 arithmetic in the same order (grid
band slip with Coulomb friction, speed cap, two particle projection sweeps over all segments,
wall clamp), so both engines agree to rounding; on x86-64 they agree bit for bit (neither
engine fuses multiply-adds). See :mod:`diffdesign_ros.physics.mpm_warp` for the physics.

Speed comes from these Taichi patterns, measured on this code (``bench/mpm_engines.py``,
``bench/taichi_vs_numpy.py``):

* one kernel launch runs all ``n_substeps`` substeps, scene after scene (scenes never
  interact), so the per-launch cost of Taichi (tens of microseconds) is paid once per
  :meth:`TaichiMPMSolver.advance` call and one scene's data stays in the L1 cache;
* every loop is serial, like Warp's CPU backend (this workload gains nothing from Taichi's
  thread pool on the shared 2-core development machine);
* P2G, G2P and the wall clamp work on packets of ``LANES`` particles: the particle state is
  stored packet-major (:class:`TaichiMPMState`) and Taichi is initialised with
  ``real_matrix_scalarize=False``, so a packet's arithmetic compiles to LLVM vector
  instructions. P2G still adds to the grid particle by particle in index order, so every node
  sums the same float32 terms in the same order as the scalar loop;
* only the nodes that can receive mass are touched (a per-row bitmask of the particles' base
  columns), and the capsule sweep tests only the segments listed for the particle's nearest
  node (a per-node bitmask), see :func:`_kernels`' ``advance``;
* particle and grid arrays are ``ti.ndarray`` passed as kernel arguments, so the kernels
  compile once per process for any batch size, particle count and segment count (fields,
  ``ti.template()`` arguments, compile once per field set, i.e. for every new state); the
  vector ones are made by :func:`_vector_ndarray`, which frees them with their state or
  colliders (Taichi 1.7 itself frees only scalar ndarrays before the program ends).

Bit for bit the same results as the scalar kernels (and as Warp and the NumPy reference on
x86-64): no multiply-add is fused, no operation is reordered, and the work that is skipped is
work whose result is known (an empty node, a segment out of reach, a sweep after one that
moved nothing).

No ``from __future__ import annotations`` here: Taichi evaluates kernel annotations.

Taichi is initialised lazily, once per process, by :func:`_ensure_taichi`, with its banner kept
off stdout (the CLI prints JSON there).
"""

import contextlib
import io
import os
import sys
import weakref
from dataclasses import dataclass

import numpy as np

from diffdesign_ros.physics.mpm_common import COLLIDER_PASSES, MPMScenes
from diffdesign_ros.physics.tasks import SimConfig

# A node's segment bitmask lists the segments within radius + MASK_CELLS dx of it; the sweep
# relies on it while the particle is within SKIP_CELLS dx of the node. MASK_CELLS - SKIP_CELLS
# (a quarter cell) is the margin that makes every skipped segment a certain miss.
MASK_CELLS = 2.0
SKIP_CELLS = 1.75
LANES = 8  # particles per packet (one AVX2 register of float32; 4 and 16 ran slower)
X0, X1, V0, V1, C00, C01, C10, C11, JV = range(9)  # rows of TaichiMPMState.data
N_ROWS = 9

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
    reciprocal division), matching Warp's CPU kernels bit for bit; ``real_matrix_scalarize=
    False`` keeps Taichi vectors as LLVM vectors (the particle packets, 1.4x faster rollouts).
    A Taichi program that someone else initialised first is used as it is (its ``fast_math``
    may then round differently; with scalarised matrices the kernels compile slowly and run
    slower, with the same results); after a later ``ti.init`` / ``ti.reset`` elsewhere,
    existing solvers refuse to run (their arrays died with the old program) and new ones
    work.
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
                    fast_math=False, offline_cache=True, log_level=ti.WARN,
                    real_matrix_scalarize=False)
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
    arr_i = ti.types.ndarray(dtype=ti.i32, ndim=1)
    arr_u = ti.types.ndarray(dtype=ti.u64, ndim=1)
    arr_p = ti.types.ndarray(dtype=ti.types.vector(LANES, ti.f32), ndim=2)
    vec4 = ti.types.vector(4, ti.f32)
    arr_4 = ti.types.ndarray(dtype=vec4, ndim=1)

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
    def to_length(r, inv_dx, dx, pow2: ti.template()):
        """``r / inv_dx``; as ``r * dx`` where ``inv_dx`` is a power of two (then exact)."""
        return r * dx if ti.static(pow2) else r / inv_dx

    @ti.func
    def lanes_to_int(u):
        """Lane-wise truncation to int32 (lane by lane: Taichi 1.7 cannot cast a vector)."""
        return ti.Vector([ti.cast(u[ln], ti.i32) for ln in ti.static(range(LANES))])

    @ti.func
    def lanes_to_float(u):
        """Lane-wise int32 to float32."""
        return ti.Vector([ti.cast(u[ln], ti.f32) for ln in ti.static(range(LANES))])

    @ti.func
    def nearest_index(p, n_grid, inv_dx):
        """Index of the grid line nearest to coordinate ``p`` (clamped to the grid)."""
        return ti.min(ti.max(ti.cast(p * inv_dx + 0.5, ti.i32), 0), n_grid - 1)

    @ti.func
    def nearest_node(px, py, s, n_grid, inv_dx):
        """Flat index of the grid node nearest to ``(px, py)`` in scene ``s`` (clamped)."""
        return ((s * n_grid + nearest_index(px, n_grid, inv_dx)) * n_grid
                + nearest_index(py, n_grid, inv_dx))

    @ti.func
    def row_bits(occ: ti.template(), s, i, w, r0, r1, n_grid, n_cw):
        """Bit c of word ``w``: node ``(i, 64 w + c)`` lies in the stencil of a particle.

        ``occ`` holds per base row ``b`` the base columns of its particles as bits; a
        particle reaches the nodes of rows ``b .. b + 2`` and columns ``by .. by + 2``.
        """
        one = ti.cast(1, ti.u64)
        two = ti.cast(2, ti.u64)
        low63 = ~ti.cast(0, ti.u64) >> one  # the bits that a shift by 1 (2) keeps
        low62 = ~ti.cast(0, ti.u64) >> two
        bits = ti.cast(0, ti.u64)
        for b in range(ti.max(i - 2, r0), ti.min(i, r1) + 1):
            o = occ[(s * n_grid + b) * n_cw + w]
            bits |= o | ((o & low63) << one) | ((o & low62) << two)
            if w > 0:  # columns 62, 63 of the word before reach into this one
                o = occ[(s * n_grid + b) * n_cw + w - 1]
                bits |= (o >> ti.cast(63, ti.u64)) | (o >> ti.cast(62, ti.u64))
        return bits

    @ti.func
    def pop_low(bits):
        """Index of the lowest set bit of ``bits`` (u64, not 0)."""
        return 63 - ti.cast(ti.math.clz(bits & (~bits + ti.cast(1, ti.u64))), ti.i32)

    @ti.func
    def keep(u):
        """``u``, held in a variable (Taichi re-evaluates a bare expression at each use)."""
        return u

    @ti.func
    def vecl(value):
        """Return a LANES-vector filled with ``value``."""
        return ti.Vector([value for _ in ti.static(range(LANES))], ti.f32)

    @ti.func
    def bspline_lanes(f):
        """Quadratic B-spline weights (as in mpm.py) of every lane of ``f``: 3 LANES-vectors."""
        return [0.5 * (1.5 - f) * (1.5 - f), 0.75 - (f - 1.0) * (f - 1.0),
                0.5 * (f - 0.5) * (f - 0.5)]

    @ti.func
    def length(u):
        """Euclidean length of the 2-vector ``u``."""
        return ti.sqrt(u[0] * u[0] + u[1] * u[1])

    @ti.func
    def wall_clamp(x, v, lo, hi):
        """Clamp packet coordinates ``x`` to [lo, hi], dropping velocity ``v`` pointing out."""
        below = x < lo
        xc = ti.select(below, lo, x)
        vc = ti.select(below, ti.max(v, 0.0), v)
        above = xc > hi
        return ti.select(above, hi, xc), ti.select(above, ti.min(vc, 0.0), vc)

    @ti.kernel
    def node_field(seg_a: arr_v, seg_b: arr_v, n_seg: ti.i32, n_scenes: ti.i32, n_grid: ti.i32,
                   dx: ti.f32, mask_r: ti.f32, n_words: ti.i32, node_d: arr_f, node_n: arr_v,
                   node_mask: arr_i):
        """Nearest-segment distance and normal of every node, and its near-segment bitmask.

        Bit ``k % 32`` of word ``t * n_words + k // 32`` is set where segment ``k`` passes
        within ``mask_r`` of node ``t``: the particle sweep of :func:`advance` tests only those
        segments (see there why that is exact).
        """
        ti.loop_config(serialize=True)
        for t in range(n_scenes * n_grid * n_grid):
            s = t // (n_grid * n_grid)
            i = (t // n_grid) % n_grid
            j = t % n_grid
            p = vec2(ti.cast(i, ti.f32) * dx, ti.cast(j, ti.f32) * dx)
            best = 1.0e6
            normal = vec2(0.0, 0.0)
            for w in range(n_words):
                node_mask[t * n_words + w] = 0
            for k in range(n_seg):
                c = closest_on_segment(p, seg_a[s * n_seg + k], seg_b[s * n_seg + k])
                d = length(p - c)
                if d < best:
                    best = d
                    if d > 1.0e-9:
                        normal = (p - c) / d
                    else:
                        normal = vec2(0.0, 0.0)
                if d < mask_r:
                    node_mask[t * n_words + k // 32] |= 1 << (k % 32)
            node_d[t] = best
            node_n[t] = normal

    @ti.kernel
    def advance(pd: arr_p, grid: arr_4, box: arr_i, occ: arr_u, n_cw: ti.i32, seg_a: arr_v,
                seg_b: arr_v, node_d: arr_f, node_n: arr_v, node_mask: arr_i, n_words: ti.i32,
                n_scenes: ti.i32, n_part: ti.i32, n_pk: ti.i32, n_seg: ti.i32, n_grid: ti.i32,
                n_substeps: ti.i32, passes: ti.i32, bound: ti.i32, inv_dx: ti.f32, dt: ti.f32,
                p_vol: ti.f32, p_mass: ti.f32, bulk: ti.f32, gravity: ti.f32, band: ti.f32,
                friction: ti.f32, radius: ti.f32, vmax: ti.f32, lo: ti.f32, hi: ti.f32,
                skip_r: ti.f32, dx: ti.f32, pow2: ti.template()):
        """Run ``n_substeps`` substeps of every scene, scene by scene (scenes never interact).

        The arithmetic of every particle and node is that of the scalar loops of Warp and of
        the NumPy reference, operation by operation and in the same order; what is optimised
        is how it is laid out and how much is skipped:

        * scene-major order: one scene's particles and active nodes stay in the L1 cache for
          all substeps of the launch;
        * P2G, G2P and the wall clamp work on packets of LANES particles (LLVM vector
          instructions); P2G still adds to the grid particle by particle, in the order of the
          scalar loop, so every node sums its contributions in the same order;
        * only nodes inside some particle's stencil are touched: P2G sets per base row the
          bits of its particles' base columns (``occ``), the grid update visits the nodes
          those bits reach, and the next substep clears them (per row word, from the first to
          the last such node); the bits and the row range ``box`` are kept across launches,
          every other node is zero;
        * the capsule sweep runs only for particles whose nearest node lies within
          ``radius + 0.75 dx`` of a segment, tests only the segments of that node's bitmask
          (those within ``radius + 2 dx``) while the particle stays within ``skip_r``
          (1.75 dx) of the node, as any other segment is then farther than ``radius +
          dx / 4`` (its projection would be a no-op), and stops after a sweep that projected
          nothing (the next one would repeat it exactly).
        """
        near = radius + 0.75 / inv_dx
        skip2 = skip_r * skip_r
        spare = n_scenes * n_grid * n_grid  # first of the 2 G + 3 spare nodes after the grids
        one = ti.cast(1, ti.u64)
        ti.loop_config(serialize=True)
        for s in range(n_scenes):
            r0 = box[2 * s]
            r1 = box[2 * s + 1]
            for _step in range(n_substeps):
                # Clear the nodes of the last substep (from the first to the last of a row's
                # word: the nodes between are zero already) and their occupancy bits.
                for i in range(r0, r1 + 3):
                    for w in range(n_cw):
                        bits = row_bits(occ, s, i, w, r0, r1, n_grid, n_cw)
                        if bits != 0:
                            t = (s * n_grid + i) * n_grid + w * 64
                            for j in range(pop_low(bits), 64 - ti.cast(ti.math.clz(bits), ti.i32)):
                                grid[t + j] = vec4(0.0, 0.0, 0.0, 0.0)
                for b in range(r0, r1 + 1):
                    for w in range(n_cw):
                        occ[(s * n_grid + b) * n_cw + w] = ti.cast(0, ti.u64)
                r0 = n_grid
                r1 = -1
                # P2G
                for pk in range(n_pk):
                    pi = s * n_pk + pk
                    xp0 = pd[X0, pi] * inv_dx
                    xp1 = pd[X1, pi] * inv_dx
                    bx = lanes_to_int(xp0 - 0.5)
                    by = lanes_to_int(xp1 - 0.5)
                    r0 = ti.min(r0, bx.min())
                    r1 = ti.max(r1, bx.max())
                    for ln in ti.static(range(LANES)):
                        ob = (s * n_grid + bx[ln]) * n_cw + (by[ln] >> 6)
                        occ[ob] = occ[ob] | (one << ti.cast(by[ln] & 63, ti.u64))
                    f0 = xp0 - lanes_to_float(bx)
                    f1 = xp1 - lanes_to_float(by)
                    wx = bspline_lanes(f0)
                    wy = bspline_lanes(f1)
                    stress = -dt * 4.0 * bulk * p_vol * (pd[JV, pi] - 1.0) * inv_dx * inv_dx
                    a00 = stress + p_mass * pd[C00, pi]
                    a01 = p_mass * pd[C01, pi]
                    a10 = p_mass * pd[C10, pi]
                    a11 = stress + p_mass * pd[C11, pi]
                    mv0 = p_mass * pd[V0, pi]
                    mv1 = p_mass * pd[V1, pi]
                    dpx = [to_length(float(i) - f0, inv_dx, dx, pow2) for i in ti.static(range(3))]
                    dpy = [to_length(float(j) - f1, inv_dx, dx, pow2) for j in ti.static(range(3))]
                    # [w m v_x, w m v_y, w m] of node (i, j), every lane; Warp's mat * vec:
                    # column 0 times dpos[0] plus column 1 times dpos[1]
                    ws = [[wx[i] * wy[j] for j in ti.static(range(3))]
                          for i in ti.static(range(3))]
                    mx = [[keep(ws[i][j] * (mv0 + (a00 * dpx[i] + a01 * dpy[j])))
                           for j in ti.static(range(3))] for i in ti.static(range(3))]
                    my = [[keep(ws[i][j] * (mv1 + (a10 * dpx[i] + a11 * dpy[j])))
                           for j in ti.static(range(3))] for i in ti.static(range(3))]
                    mm = [[keep(ws[i][j] * p_mass) for j in ti.static(range(3))]
                          for i in ti.static(range(3))]
                    # Scatter particle by particle; lanes past N (copies of particle N - 1)
                    # go to the spare nodes.
                    for ln in ti.static(range(LANES)):
                        base = (s * n_grid + bx[ln]) * n_grid + by[ln]
                        if pk * LANES + ln >= n_part:
                            base = spare
                        for i in ti.static(range(3)):
                            for j in ti.static(range(3)):
                                node = base + i * n_grid + j
                                grid[node] = grid[node] + vec4(mx[i][j][ln], my[i][j][ln],
                                                               mm[i][j][ln], 0.0)
                # Grid update: gravity, collider band (slip + Coulomb friction), walls
                for i in range(r0, r1 + 3):
                    for w in range(n_cw):
                        bits = row_bits(occ, s, i, w, r0, r1, n_grid, n_cw)
                        while bits != 0:
                            j = w * 64 + pop_low(bits)
                            bits &= bits - one
                            t = (s * n_grid + i) * n_grid + j
                            gv = grid[t]
                            m = gv[2]
                            if m > 0.0:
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
                                grid[t] = vec4(vx, vy, m, 0.0)
                # G2P, speed cap, advection
                for pk in range(n_pk):
                    pi = s * n_pk + pk
                    x0 = pd[X0, pi]
                    x1 = pd[X1, pi]
                    xp0 = x0 * inv_dx
                    xp1 = x1 * inv_dx
                    bx = lanes_to_int(xp0 - 0.5)
                    by = lanes_to_int(xp1 - 0.5)
                    f0 = xp0 - lanes_to_float(bx)
                    f1 = xp1 - lanes_to_float(by)
                    wx = bspline_lanes(f0)
                    wy = bspline_lanes(f1)
                    bases = [(s * n_grid + bx[ln]) * n_grid + by[ln]
                             for ln in ti.static(range(LANES))]
                    nv0 = vecl(0.0)
                    nv1 = vecl(0.0)
                    c00 = vecl(0.0)
                    c01 = vecl(0.0)
                    c10 = vecl(0.0)
                    c11 = vecl(0.0)
                    for i in ti.static(range(3)):
                        for j in ti.static(range(3)):
                            w = wx[i] * wy[j]
                            g0 = ti.Vector([grid[bases[ln] + i * n_grid + j][0]
                                            for ln in ti.static(range(LANES))])
                            g1 = ti.Vector([grid[bases[ln] + i * n_grid + j][1]
                                            for ln in ti.static(range(LANES))])
                            nv0 = nv0 + w * g0
                            nv1 = nv1 + w * g1
                            sw = 4.0 * inv_dx * w
                            ox = float(i) - f0
                            oy = float(j) - f1
                            c00 = c00 + sw * (g0 * ox)
                            c01 = c01 + sw * (g0 * oy)
                            c10 = c10 + sw * (g1 * ox)
                            c11 = c11 + sw * (g1 * oy)
                    pd[JV, pi] = pd[JV, pi] * (1.0 + dt * (c00 + c11))
                    speed = ti.sqrt(nv0 * nv0 + nv1 * nv1)
                    fast = speed > vmax
                    cap = vmax / speed
                    nv0 = ti.select(fast, nv0 * cap, nv0)
                    nv1 = ti.select(fast, nv1 * cap, nv1)
                    pd[X0, pi] = x0 + dt * nv0
                    pd[X1, pi] = x1 + dt * nv1
                    pd[V0, pi] = nv0
                    pd[V1, pi] = nv1
                    pd[C00, pi] = c00
                    pd[C01, pi] = c01
                    pd[C10, pi] = c10
                    pd[C11, pi] = c11
                # Capsule projection (lane by lane, where the nearest node is near a segment)
                # and walls
                for pk in range(n_pk):
                    pi = s * n_pk + pk
                    xn0 = pd[X0, pi]
                    xn1 = pd[X1, pi]
                    hits = 0
                    for ln in ti.static(range(LANES)):
                        if node_d[nearest_node(xn0[ln], xn1[ln], s, n_grid, inv_dx)] < near:
                            hits |= 1 << ln
                    if hits != 0:
                        for ln in range(LANES):
                            if (hits >> ln) & 1:
                                xn = vec2(pd[X0, pi][ln], pd[X1, pi][ln])
                                new_v = vec2(pd[V0, pi][ln], pd[V1, pi][ln])
                                gi = nearest_index(xn[0], n_grid, inv_dx)
                                gj = nearest_index(xn[1], n_grid, inv_dx)
                                nid = (s * n_grid + gi) * n_grid + gj
                                npos = to_length(vec2(ti.cast(gi, ti.f32), ti.cast(gj, ti.f32)),
                                                 inv_dx, dx, pow2)
                                e = xn - npos
                                close = e[0] * e[0] + e[1] * e[1] < skip2
                                moved = 1
                                for _sweep in range(passes):
                                    if not moved:
                                        break
                                    moved = 0
                                    for w in range(n_words):
                                        # segments 32 w .. 32 w + 31 to test: the node's list
                                        # while the particle is close to the node, else all
                                        bits = -1
                                        if close:
                                            bits = node_mask[nid * n_words + w]
                                        while bits != 0:
                                            low = bits & -bits
                                            bits = bits ^ low
                                            k = w * 32 + 31 - ti.math.clz(low)
                                            if k >= n_seg:
                                                break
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
                                                moved = 1
                                                vn = new_v[0] * n[0] + new_v[1] * n[1]
                                                if vn < 0.0:
                                                    new_v = new_v - vn * n
                                                e = xn - npos
                                                if close and e[0] * e[0] + e[1] * e[1] >= skip2:
                                                    close = False  # all segments after k
                                                    bits = bits | ~((low << 1) - 1)
                                pd[X0, pi][ln] = xn[0]
                                pd[X1, pi][ln] = xn[1]
                                pd[V0, pi][ln] = new_v[0]
                                pd[V1, pi][ln] = new_v[1]
                        xn0 = pd[X0, pi]
                        xn1 = pd[X1, pi]
                    nv0 = pd[V0, pi]
                    nv1 = pd[V1, pi]
                    xn0, nv0 = wall_clamp(xn0, nv0, lo, hi)
                    xn1, nv1 = wall_clamp(xn1, nv1, lo, hi)
                    pd[X0, pi] = xn0
                    pd[X1, pi] = xn1
                    pd[V0, pi] = nv0
                    pd[V1, pi] = nv1
            box[2 * s] = r0
            box[2 * s + 1] = r1

    _KERNELS = {'node_field': node_field, 'advance': advance}
    return _KERNELS


def _release_ndarray(prog, handle) -> None:
    """Free the memory of ndarray ``handle`` of program ``prog`` if that is still the program.

    After ``ti.init`` / ``ti.reset`` the old program has freed its ndarrays itself, and a new
    ndarray of the new program may sit at the same address: then nothing is freed.
    """
    ti = _TI
    if ti is not None and ti.lang.impl.get_runtime().prog is prog:
        prog.delete_ndarray(handle)


def _vector_ndarray(width: int, shape):
    """Return a float32 ``width``-vector Taichi ndarray whose memory is freed with it.

    Taichi 1.7 frees an ndarray's memory when the Python object is collected only for scalar
    ndarrays (``ScalarNdarray.__del__``); vector and matrix ndarrays have no ``__del__`` and
    keep their memory until the program ends. A solver makes such arrays for every state and
    every set of colliders, so without this every rollout would keep its state and node
    normals for good (0.68 MB for 16 designs of ``contain``), and every solver rebuilt for a
    new batch size its grid. The finalizer does what ``__del__`` does for scalars; on a Taichi
    whose vector ndarrays free themselves (a ``__del__``) nothing is added.
    """
    ti = _ensure_taichi()
    arr = ti.Vector.ndarray(width, ti.f32, shape=shape)
    if getattr(type(arr), '__del__', None) is None:
        fin = weakref.finalize(arr, _release_ndarray, _program(), arr.arr)
        fin.atexit = False  # the program frees everything when the process ends
    return arr


def _ndarray(values: np.ndarray, kind: str):
    """Return a flat Taichi ndarray of ``values``.

    ``kind``: 'f' float32, 'v' vec2, '4' vec4 (float32), 'i' int32, 'u' uint64.
    """
    ti = _ensure_taichi()
    if kind in 'iu':
        dtype = (np.int32, ti.i32) if kind == 'i' else (np.uint64, ti.u64)
        values = np.ascontiguousarray(values, dtype[0]).reshape(-1)
        arr = ti.ndarray(dtype[1], shape=values.size)
    else:
        width = {'f': 1, 'v': 2, '4': 4}[kind]
        values = np.ascontiguousarray(values, np.float32).reshape(-1, width)
        if width == 1:
            values = values.reshape(-1)
            arr = ti.ndarray(ti.f32, shape=values.size)
        else:
            arr = _vector_ndarray(width, len(values))
    arr.from_numpy(values)
    return arr


@dataclass
class TaichiMPMState:
    """Particle state of ``B`` scenes of ``N`` particles (a Taichi ndarray, updated in place).

    Attributes:
        data: float32 ``LANES``-vectors of shape ``(9, B * P)``, ``P = ceil(N / LANES)``
            packets per scene: lane ``p % LANES`` of packet ``s * P + p // LANES`` holds
            particle ``p`` of scene ``s`` (lanes past ``N`` repeat particle ``N - 1``); the
            rows are ``x_x, x_y, v_x, v_y, C_00, C_01, C_10, C_11, J`` (position, velocity,
            APIC affine velocity matrix, volume ratio).
        batch: number of scenes B.
        n_particles: particles per scene N.

    """

    data: object
    batch: int
    n_particles: int

    def _rows(self, rows: slice) -> np.ndarray:
        """Rows ``rows`` of every particle as float32 ``[B, N, len(rows)]``."""
        a = self.data.to_numpy().astype(np.float32)[rows]
        a = a.reshape(a.shape[0], self.batch, -1)[:, :, :self.n_particles]
        return np.ascontiguousarray(np.moveaxis(a, 0, -1))

    def positions(self) -> np.ndarray:
        """Copy of the positions as float32 ``[B, N, 2]``."""
        return self._rows(slice(X0, X1 + 1))

    def velocities(self) -> np.ndarray:
        """Copy of the velocities as float32 ``[B, N, 2]``."""
        return self._rows(slice(V0, V1 + 1))

    def affine(self) -> np.ndarray:
        """Copy of the APIC matrices as float32 ``[B, N, 2, 2]``."""
        return self._rows(slice(C00, C11 + 1)).reshape(self.batch, self.n_particles, 2, 2)

    def volume_ratios(self) -> np.ndarray:
        """Copy of the volume ratios J as float32 ``[B, N]``."""
        return self._rows(slice(JV, JV + 1))[..., 0]


def _packed_state(x: np.ndarray, v: np.ndarray, C: np.ndarray, J: np.ndarray) -> object:
    """Taichi ndarray of :attr:`TaichiMPMState.data` from ``x, v [B, N, 2]``, ``C``, ``J``."""
    b, n = np.shape(J)
    rows = np.concatenate([np.asarray(x, np.float32).reshape(b, n, 2),
                           np.asarray(v, np.float32).reshape(b, n, 2),
                           np.asarray(C, np.float32).reshape(b, n, 4),
                           np.asarray(J, np.float32).reshape(b, n, 1)], axis=-1)
    n_pk = -(-n // LANES)
    rows = np.pad(rows, ((0, 0), (0, n_pk * LANES - n), (0, 0)), mode='edge')
    rows = np.ascontiguousarray(np.moveaxis(rows, -1, 0).reshape(N_ROWS, b * n_pk, LANES))
    arr = _vector_ndarray(LANES, (N_ROWS, b * n_pk))
    arr.from_numpy(rows)
    return arr


@dataclass
class TaichiColliders:
    """Static capsule colliders of ``B`` scenes: ``K`` segments each plus a node field.

    Attributes:
        seg_a: first end points, ``B * K`` vec2 (element ``s * K + k``).
        seg_b: second end points, ``B * K`` vec2.
        node_d: distance of every grid node to the nearest segment, ``B * G * G`` float32.
        node_n: unit normal from the nearest segment to the node, ``B * G * G`` vec2 (zero on
            a segment's centre line).
        node_mask: per node, ``n_words`` int32 words of bits: bit ``k % 32`` of word
            ``k // 32`` is set where segment ``k`` passes within ``radius + 2 dx`` of the node.
        n_words: words per node, ``ceil(K / 32)``.
        batch: number of scenes B.
        n_grid: grid size G.

    """

    seg_a: object
    seg_b: object
    node_d: object
    node_n: object
    node_mask: object
    n_words: int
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


class TaichiMPMSolver(MPMScenes):
    """MLS-MPM water for ``batch`` scenes of ``n_particles`` particles with ``SimConfig``.

    Same API and results (to rounding; bit for bit on x86-64) as
    :class:`diffdesign_ros.physics.mpm_warp.MPMSolver`; grid buffers are allocated once,
    :meth:`advance` runs all its substeps in one kernel launch.
    """

    def __init__(self, sim: SimConfig, batch: int, n_particles: int, particle_volume: float):
        """Allocate grids for ``batch`` scenes; ``particle_volume`` is the area per particle."""
        super().__init__(sim, batch, n_particles, particle_volume)
        self._k = _kernels()
        self._prog = _program()
        g = sim.n_grid
        # One vec4 per node: momentum (velocity after the grid update) x, y, mass, padding;
        # node (s, i, j) at (s * G + i) * G + j, then 2 G + 3 spare nodes that take the P2G
        # terms of the padding lanes of a scene's last packet.
        self.grid = _ndarray(np.zeros((batch * g * g + 2 * g + 3, 4), np.float32), '4')
        # The last substep's base rows [lo, hi] per scene and, per scene and base row, the
        # bits of its particles' base columns (n_cw 64-bit words): every node they do not
        # reach is zero. Empty at first, as the grids are.
        self.box = _ndarray(np.tile(np.array([g, -1], np.int32), batch), 'i')
        self.n_cw = (g + 63) // 64
        self.occ = _ndarray(np.zeros(batch * g * self.n_cw, np.uint64), 'u')
        self._pow2 = g & (g - 1) == 0  # then r * dx == r / n_grid exactly

    def grid_mass(self) -> np.ndarray:
        """Grid masses of the last substep, float32 ``[B, G, G]``."""
        g = self.sim.n_grid
        return self.grid.to_numpy()[:self.batch * g * g, 2].reshape(self.batch, g, g)

    def grid_velocity(self) -> np.ndarray:
        """Grid velocities of the last substep (after the grid update), ``[B, G, G, 2]``."""
        g = self.sim.n_grid
        return self.grid.to_numpy()[:self.batch * g * g, :2].reshape(self.batch, g, g, 2)

    def init_state(self, positions: np.ndarray) -> TaichiMPMState:
        """State at rest at ``positions`` (``[N, 2]`` shared or ``[B, N, 2]``)."""
        pos = self.sim.initial_state_positions(positions, self.batch, self.n_particles)
        shape = (self.batch, self.n_particles)
        return TaichiMPMState(
            data=_packed_state(pos, np.zeros((*shape, 2)), np.zeros((*shape, 2, 2)),
                               np.ones(shape)), batch=self.batch, n_particles=self.n_particles)

    def state_from_arrays(self, x: np.ndarray, v: np.ndarray, C: np.ndarray,
                          J: np.ndarray) -> TaichiMPMState:
        """State from arrays ``x, v [B, N, 2]``, ``C [B, N, 2, 2]``, ``J [B, N]`` (copied).

        Raises ValueError for a wrong shape, NaN or inf, positions outside the particle bounds
        or a volume ratio ``J <= 0`` (the kernel would index the grid with garbage). A finite
        but wild state (an APIC matrix of 1e4 where the water has 1e2) can still overflow to
        NaN within a few substeps: states are meant to come from this solver, or near one.
        """
        shape = (self.batch, self.n_particles)
        arrays = {'x': (x, (*shape, 2)), 'v': (v, (*shape, 2)), 'C': (C, (*shape, 2, 2)),
                  'J': (J, shape)}
        for name, (value, want) in arrays.items():
            if np.shape(value) != want:
                raise ValueError(f'{name} must have shape {list(want)}, got {np.shape(value)}')
            if not np.isfinite(value).all():
                raise ValueError(f'{name} contains NaN or inf')
        self.sim.initial_state_positions(x, *shape)  # the bounds check of every start
        if not (np.asarray(J) > 0).all():
            raise ValueError('J (volume ratio) must be > 0')
        return TaichiMPMState(data=_packed_state(x, v, C, J), batch=self.batch,
                              n_particles=self.n_particles)

    def colliders(self, segments: np.ndarray) -> TaichiColliders:
        """Build the colliders of every scene from segments ``[B, K, 2, 2]`` (K may be 0)."""
        seg = self.segment_array(segments)
        if _program() is not self._prog:
            raise RuntimeError('Taichi was re-initialised since this solver was made')
        g = self.sim.n_grid
        n_words = (seg.shape[1] + 31) // 32
        col = TaichiColliders(
            seg_a=_ndarray(seg[:, :, 0], 'v'), seg_b=_ndarray(seg[:, :, 1], 'v'),
            node_d=_ndarray(np.zeros(self.batch * g * g, np.float32), 'f'),
            node_n=_ndarray(np.zeros((self.batch * g * g, 2), np.float32), 'v'),
            node_mask=_ndarray(np.zeros(self.batch * g * g * n_words, np.int32), 'i'),
            n_words=n_words, batch=self.batch, n_grid=g)
        self._k['node_field'](col.seg_a, col.seg_b, col.n_segments, self.batch, g,
                              self.sim.dx, self.sim.tool_radius + MASK_CELLS * self.sim.dx,
                              n_words, col.node_d, col.node_n, col.node_mask)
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
            state.data, self.grid, self.box, self.occ, self.n_cw, col.seg_a, col.seg_b,
            col.node_d, col.node_n, col.node_mask, col.n_words, self.batch, self.n_particles,
            -(-self.n_particles // LANES), col.n_segments, g, n_substeps, COLLIDER_PASSES,
            sim.wall_cells, float(g), sim.dt, self.p_vol, self.p_mass, sim.bulk_modulus,
            sim.gravity, sim.tool_radius + sim.dx, sim.tool_friction, sim.tool_radius,
            self.vmax, self.lo, self.hi, SKIP_CELLS * sim.dx, sim.dx, self._pow2)
        return state
