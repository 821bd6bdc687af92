"""Choose the kernel engine for the MPM simulator by measurement: Taichi (CPU) or Warp (CPU).

Both engines run the same batched 2D MLS-MPM water substep (mpm88-style weakly compressible
fluid, J-based pressure, APIC affine velocity, quadratic B-spline weights) on ``B`` independent
scenes at once: particle arrays are flat ``[B*N]`` (the scene index is ``p // N``), grids are
``[B, n_grid, n_grid]``, and every stage (clear grid, P2G, grid update, G2P + advect) is one
kernel launch over all scenes. Walls follow mpm88: a grid node with ``i < 3`` / ``i > n_grid - 3``
(same for ``j``) loses its outward velocity component.

Variants measured:

* ``warp``        -- one ``wp.launch`` per stage.
* ``warp-rec``    -- the four launches pre-recorded once (``record_cmd=True``), replayed with
  ``Launch.launch()``.
* ``warp-graph``  -- one frame of substeps captured into a CPU graph (``wp.ScopedCapture``) and
  replayed with ``wp.capture_launch`` (Warp >= 1.19 replays CPU graphs in C++).
* ``taichi``      -- one ``@ti.kernel`` per stage.
* ``taichi-fused`` -- one ``@ti.kernel`` per substep holding the four stages as top-level loops
  (Taichi runs them as four parallel offloaded tasks in order; the idiomatic Taichi form).
* ``taichi-serial`` -- the fused kernel with every loop serialised
  (``ti.loop_config(serialize=True)``): single-threaded like Warp, no thread-pool dispatch.
* ``taichi-frame`` -- serial, and one launch runs a whole frame (25 substeps) in a serial outer
  loop: Taichi's counterpart of ``warp-graph``.

Throughput is particle-substeps per second (``B * N * substeps / seconds``), timed after a
warm-up so kernel compilation is excluded; the compile / first-launch time is reported
separately (``--fresh-cache`` points both engines at empty caches to see cold compiles). Each
timed run is repeated (``--repeats``, interleaved across variants) and the fastest is kept,
since a shared 2-core machine is noisy. An agreement check runs the variants from the same
state and compares particle positions and ``J`` with plain Warp. Warp CPU kernels run on one
thread; Taichi's parallel loops use ``--taichi-threads`` (default 2, this machine's cores).

Usage::

    python bench/engine_choice.py [--json] [--substeps N] [--repeats 3] [--batches 1,16]
        [--variants warp,...] [--taichi-threads 2] [--check-substeps 200,1000] [--fresh-cache]

Taichi is optional and imported only here; either engine may be absent, which is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import numpy as np

from diffdesign_ros.physics.mpm_taichi import stdout_to_stderr

# ----------------------------------------------------------------------------- scene constants
N_GRID = 64
DX = 1.0 / N_GRID
INV_DX = float(N_GRID)
N_SIDE = 16
N_PER_SCENE = N_SIDE * N_SIDE
BOX_LO = (0.2, 0.5)
BOX_SIZE = 0.1
P_VOL = (BOX_SIZE / N_SIDE) ** 2
RHO = 1.0
P_MASS = P_VOL * RHO
E = 400.0
GRAVITY = 9.8
DT = 4e-4
BOUND = 3
SUBSTEPS_PER_FRAME = 25

# Folded coefficients, computed once in float64 and handed to both engines as float32 so that
# neither engine's constant folding changes the arithmetic.
STRESS_COEF = -DT * 4.0 * E * P_VOL * INV_DX * INV_DX  # stress = STRESS_COEF * (J - 1)
APIC_COEF = 4.0 * INV_DX * INV_DX  # C = APIC_COEF * sum_i w_i v_i (x_i - x_p)^T


def initial_state(batch: int) -> dict[str, np.ndarray]:
    """Return the float32 initial particle state for ``batch`` identical scenes.

    Particles sit at cell centres of a ``N_SIDE x N_SIDE`` lattice filling the box
    ``[0.2, 0.3] x [0.5, 0.6]``, at rest, with ``C = 0`` and ``J = 1``.
    """
    h = BOX_SIZE / N_SIDE
    s = (np.arange(N_SIDE, dtype=np.float64) + 0.5) * h
    gx, gy = np.meshgrid(BOX_LO[0] + s, BOX_LO[1] + s, indexing="ij")
    scene = np.stack([gx.ravel(), gy.ravel()], axis=1)
    n = batch * N_PER_SCENE
    return {
        "x": np.tile(scene, (batch, 1)).astype(np.float32),
        "v": np.zeros((n, 2), np.float32),
        "C": np.zeros((n, 2, 2), np.float32),
        "J": np.ones(n, np.float32),
    }


# ----------------------------------------------------------------------------------- Warp
_WARP: dict | None = None


def _warp_module(cache_dir: str | None):
    """Import Warp, initialise it and build the kernels once; return a namespace dict."""
    global _WARP
    if _WARP is not None:
        return _WARP
    import warp as wp

    if cache_dir is not None:
        wp.config.kernel_cache_dir = cache_dir
    wp.config.log_level = wp.LOG_WARNING  # Warp 1.19: replaces ``wp.config.quiet``
    t0 = time.perf_counter()
    wp.init()
    t_init = time.perf_counter() - t0
    # Forward only, like the Taichi side (Taichi compiles no adjoint unless asked).
    wp.set_module_options({"enable_backward": False})

    # The grid stages run as 1D launches over a flat view of the [B, n_grid, n_grid] grid:
    # Warp's CPU backend decodes a 3D ``wp.tid()`` with two 64-bit divisions per element,
    # which made these launches 2-6x slower. (i, j) come from shifts by compile-time
    # constants (n_grid is a power of two).
    ng_shift = N_GRID.bit_length() - 1
    ng_mask = N_GRID - 1
    assert 1 << ng_shift == N_GRID, "n_grid must be a power of two"

    @wp.kernel
    def clear_grid(grid_v: wp.array(dtype=wp.vec2), grid_m: wp.array(dtype=float)):
        t = wp.tid()
        grid_v[t] = wp.vec2(0.0, 0.0)
        grid_m[t] = 0.0

    @wp.kernel
    def p2g(
        x: wp.array(dtype=wp.vec2),
        v: wp.array(dtype=wp.vec2),
        C: wp.array(dtype=wp.mat22),
        J: wp.array(dtype=float),
        grid_v: wp.array3d(dtype=wp.vec2),
        grid_m: wp.array3d(dtype=float),
        n_per_scene: int,
        inv_dx: float,
        dx: float,
        stress_coef: float,
        p_mass: float,
    ):
        p = wp.tid()
        b = p // n_per_scene
        xp = x[p] * inv_dx
        bx = int(xp[0] - 0.5)
        by = int(xp[1] - 0.5)
        fx = xp - wp.vec2(float(bx), float(by))
        wx = wp.vec3(
            0.5 * (1.5 - fx[0]) * (1.5 - fx[0]),
            0.75 - (fx[0] - 1.0) * (fx[0] - 1.0),
            0.5 * (fx[0] - 0.5) * (fx[0] - 0.5),
        )
        wy = wp.vec3(
            0.5 * (1.5 - fx[1]) * (1.5 - fx[1]),
            0.75 - (fx[1] - 1.0) * (fx[1] - 1.0),
            0.5 * (fx[1] - 0.5) * (fx[1] - 0.5),
        )
        stress = stress_coef * (J[p] - 1.0)
        affine = wp.mat22(stress, 0.0, 0.0, stress) + p_mass * C[p]
        mv = p_mass * v[p]
        for i in range(3):
            for j in range(3):
                dpos = (wp.vec2(float(i), float(j)) - fx) * dx
                weight = wx[i] * wy[j]
                wp.atomic_add(grid_v, b, bx + i, by + j, weight * (mv + affine * dpos))
                wp.atomic_add(grid_m, b, bx + i, by + j, weight * p_mass)

    @wp.kernel
    def grid_update(
        grid_v: wp.array(dtype=wp.vec2),
        grid_m: wp.array(dtype=float),
        bound: int,
        dt_gravity: float,
    ):
        t = wp.tid()
        i = (t >> ng_shift) & ng_mask
        j = t & ng_mask
        m = grid_m[t]
        gv = grid_v[t]
        if m > 0.0:
            gv = gv / m
        gx = gv[0]
        gy = gv[1] - dt_gravity
        if i < bound and gx < 0.0:
            gx = 0.0
        if i > N_GRID - bound and gx > 0.0:
            gx = 0.0
        if j < bound and gy < 0.0:
            gy = 0.0
        if j > N_GRID - bound and gy > 0.0:
            gy = 0.0
        grid_v[t] = wp.vec2(gx, gy)

    @wp.kernel
    def g2p(
        x: wp.array(dtype=wp.vec2),
        v: wp.array(dtype=wp.vec2),
        C: wp.array(dtype=wp.mat22),
        J: wp.array(dtype=float),
        grid_v: wp.array3d(dtype=wp.vec2),
        n_per_scene: int,
        inv_dx: float,
        dx: float,
        dt: float,
        apic_coef: float,
    ):
        p = wp.tid()
        b = p // n_per_scene
        xp = x[p] * inv_dx
        bx = int(xp[0] - 0.5)
        by = int(xp[1] - 0.5)
        fx = xp - wp.vec2(float(bx), float(by))
        wx = wp.vec3(
            0.5 * (1.5 - fx[0]) * (1.5 - fx[0]),
            0.75 - (fx[0] - 1.0) * (fx[0] - 1.0),
            0.5 * (fx[0] - 0.5) * (fx[0] - 0.5),
        )
        wy = wp.vec3(
            0.5 * (1.5 - fx[1]) * (1.5 - fx[1]),
            0.75 - (fx[1] - 1.0) * (fx[1] - 1.0),
            0.5 * (fx[1] - 0.5) * (fx[1] - 0.5),
        )
        new_v = wp.vec2(0.0, 0.0)
        new_c = wp.mat22(0.0, 0.0, 0.0, 0.0)
        for i in range(3):
            for j in range(3):
                dpos = (wp.vec2(float(i), float(j)) - fx) * dx
                weight = wx[i] * wy[j]
                g_v = grid_v[b, bx + i, by + j]
                new_v += weight * g_v
                new_c += (apic_coef * weight) * wp.outer(g_v, dpos)
        v[p] = new_v
        x[p] = x[p] + dt * new_v
        J[p] = J[p] * (1.0 + dt * (new_c[0, 0] + new_c[1, 1]))
        C[p] = new_c

    _WARP = {
        "wp": wp,
        "init_s": t_init,
        "clear_grid": clear_grid,
        "p2g": p2g,
        "grid_update": grid_update,
        "g2p": g2p,
    }
    return _WARP


class WarpSim:
    """Batched MPM scene on Warp's CPU device.

    ``mode`` is ``"launch"`` (plain ``wp.launch``), ``"record"`` (pre-recorded launches) or
    ``"graph"`` (one frame of substeps captured into a CPU graph).
    """

    def __init__(self, batch: int, mode: str = "launch", cache_dir: str | None = None):
        """Allocate particle and grid arrays for ``batch`` scenes."""
        self.ns = _warp_module(cache_dir)
        wp = self.ns["wp"]
        self.wp = wp
        self.batch = batch
        self.mode = mode
        n = batch * N_PER_SCENE
        dev = "cpu"
        self.x = wp.zeros(n, dtype=wp.vec2, device=dev)
        self.v = wp.zeros(n, dtype=wp.vec2, device=dev)
        self.C = wp.zeros(n, dtype=wp.mat22, device=dev)
        self.J = wp.zeros(n, dtype=float, device=dev)
        self.grid_v = wp.zeros((batch, N_GRID, N_GRID), dtype=wp.vec2, device=dev)
        self.grid_m = wp.zeros((batch, N_GRID, N_GRID), dtype=float, device=dev)
        self.grid_v_flat = self.grid_v.flatten()  # views sharing the grids' memory
        self.grid_m_flat = self.grid_m.flatten()
        self._records = None
        self._graph = None

    def reset(self, state: dict[str, np.ndarray]) -> None:
        """Copy a numpy state into the particle arrays."""
        for key in ("x", "v", "C", "J"):
            getattr(self, key).assign(state[key])

    def _launch_args(self):
        ns = self.ns
        n = self.batch * N_PER_SCENE
        gdim = self.batch * N_GRID * N_GRID
        gv, gm = self.grid_v_flat, self.grid_m_flat
        return [
            (ns["clear_grid"], gdim, [gv, gm]),
            (
                ns["p2g"],
                n,
                [
                    self.x,
                    self.v,
                    self.C,
                    self.J,
                    self.grid_v,
                    self.grid_m,
                    N_PER_SCENE,
                    INV_DX,
                    DX,
                    STRESS_COEF,
                    P_MASS,
                ],
            ),
            (ns["grid_update"], gdim, [gv, gm, BOUND, DT * GRAVITY]),
            (
                ns["g2p"],
                n,
                [
                    self.x,
                    self.v,
                    self.C,
                    self.J,
                    self.grid_v,
                    N_PER_SCENE,
                    INV_DX,
                    DX,
                    DT,
                    APIC_COEF,
                ],
            ),
        ]

    def _substep_launch(self) -> None:
        wp = self.wp
        for kernel, dim, inputs in self._launch_args():
            wp.launch(kernel, dim=dim, inputs=inputs, device="cpu")

    def step(self, substeps: int) -> None:
        """Advance all scenes by ``substeps`` substeps."""
        wp = self.wp
        if self.mode == "launch":
            for _ in range(substeps):
                self._substep_launch()
        elif self.mode == "record":
            if self._records is None:
                self._records = [
                    wp.launch(k, dim=d, inputs=a, device="cpu", record_cmd=True)
                    for k, d, a in self._launch_args()
                ]
            c0, c1, c2, c3 = self._records
            for _ in range(substeps):
                c0.launch()
                c1.launch()
                c2.launch()
                c3.launch()
        elif self.mode == "graph":
            if self._graph is None:
                # Modules must be loaded before capture.
                for k, _, _ in self._launch_args():
                    wp.load_module(k.module, device="cpu")
                with wp.ScopedCapture(device="cpu") as cap:
                    for _ in range(SUBSTEPS_PER_FRAME):
                        self._substep_launch()
                self._graph = cap.graph
            frames, rest = divmod(substeps, SUBSTEPS_PER_FRAME)
            for _ in range(frames):
                wp.capture_launch(self._graph)
            for _ in range(rest):
                self._substep_launch()
        else:
            raise ValueError(self.mode)
        wp.synchronize_device("cpu")

    def positions(self) -> np.ndarray:
        """Return particle positions, shape ``[B*N, 2]``."""
        return self.x.numpy().copy()

    def jacobians(self) -> np.ndarray:
        """Return particle volume ratios ``J``, shape ``[B*N]``."""
        return self.J.numpy().copy()


# --------------------------------------------------------------------------------- Taichi
_TAICHI: dict | None = None


def _taichi_module(threads: int, cache_dir: str | None):
    """Import and initialise Taichi for the CPU with ``threads`` worker threads."""
    global _TAICHI
    if _TAICHI is not None and _TAICHI["threads"] == threads:
        return _TAICHI
    import taichi as ti

    if _TAICHI is not None:
        ti.reset()
    kwargs = {}
    if cache_dir is not None:
        kwargs["offline_cache_file_path"] = cache_dir
    t0 = time.perf_counter()
    ti.init(
        arch=ti.cpu,
        cpu_max_num_threads=threads,
        default_fp=ti.f32,
        default_ip=ti.i32,
        offline_cache=True,
        log_level=ti.WARN,
        **kwargs,
    )
    t_init = time.perf_counter() - t0
    _TAICHI = {"ti": ti, "threads": threads, "init_s": t_init}
    return _TAICHI


def _make_taichi_kernels(ti, f: dict, batch: int, serial: bool) -> dict:
    """Compile-time specialise the Taichi stage kernels on the fields in ``f``.

    The fields are captured by closure, so the kernels take no arguments (a ``data_oriented``
    ``self`` template argument costs tens of microseconds per launch in Taichi 1.7). With
    ``serial`` every top-level loop runs on the calling thread, like Warp's CPU backend.
    """
    x, v, cm, jv, grid_v, grid_m = f["x"], f["v"], f["C"], f["J"], f["grid_v"], f["grid_m"]
    n = batch * N_PER_SCENE
    stress_coef = STRESS_COEF  # a Python float: Taichi bakes it in as an f32 constant

    @ti.func
    def clear():
        ti.loop_config(serialize=serial)
        for b, i, j in ti.ndrange(batch, N_GRID, N_GRID):
            grid_v[b, i, j] = ti.Vector([0.0, 0.0])
            grid_m[b, i, j] = 0.0

    @ti.func
    def p2g():
        ti.loop_config(serialize=serial)
        for p in range(n):
            b = p // N_PER_SCENE
            xp = x[p] * INV_DX
            base = ti.cast(xp - 0.5, ti.i32)
            fx = xp - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            stress = stress_coef * (jv[p] - 1.0)
            affine = ti.Matrix([[stress, 0.0], [0.0, stress]]) + P_MASS * cm[p]
            mv = P_MASS * v[p]
            for i, j in ti.static(ti.ndrange(3, 3)):
                dpos = (ti.Vector([float(i), float(j)]) - fx) * DX
                weight = w[i][0] * w[j][1]
                grid_v[b, base[0] + i, base[1] + j] += weight * (mv + affine @ dpos)
                grid_m[b, base[0] + i, base[1] + j] += weight * P_MASS

    @ti.func
    def grid_update():
        ti.loop_config(serialize=serial)
        for b, i, j in ti.ndrange(batch, N_GRID, N_GRID):
            m = grid_m[b, i, j]
            gv = grid_v[b, i, j]
            if m > 0:
                gv = gv / m
            gv[1] -= DT * GRAVITY
            if i < BOUND and gv[0] < 0:
                gv[0] = 0.0
            if i > N_GRID - BOUND and gv[0] > 0:
                gv[0] = 0.0
            if j < BOUND and gv[1] < 0:
                gv[1] = 0.0
            if j > N_GRID - BOUND and gv[1] > 0:
                gv[1] = 0.0
            grid_v[b, i, j] = gv

    @ti.func
    def g2p():
        ti.loop_config(serialize=serial)
        for p in range(n):
            b = p // N_PER_SCENE
            xp = x[p] * INV_DX
            base = ti.cast(xp - 0.5, ti.i32)
            fx = xp - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            new_v = ti.Vector.zero(ti.f32, 2)
            new_c = ti.Matrix.zero(ti.f32, 2, 2)
            for i, j in ti.static(ti.ndrange(3, 3)):
                dpos = (ti.Vector([float(i), float(j)]) - fx) * DX
                weight = w[i][0] * w[j][1]
                g_v = grid_v[b, base[0] + i, base[1] + j]
                new_v += weight * g_v
                new_c += (APIC_COEF * weight) * g_v.outer_product(dpos)
            v[p] = new_v
            x[p] += DT * new_v
            jv[p] *= 1.0 + DT * new_c.trace()
            cm[p] = new_c

    @ti.kernel
    def k_clear():
        clear()

    @ti.kernel
    def k_p2g():
        p2g()

    @ti.kernel
    def k_grid_update():
        grid_update()

    @ti.kernel
    def k_g2p():
        g2p()

    @ti.kernel
    def k_substep():
        clear()
        p2g()
        grid_update()
        g2p()

    @ti.kernel
    def k_frame():
        # A serial outer loop makes the stage loops inner (serial) loops: one launch per frame.
        ti.loop_config(serialize=True)
        for _ in range(SUBSTEPS_PER_FRAME):
            clear()
            p2g()
            grid_update()
            g2p()

    return {
        "frame": k_frame,
        "clear": k_clear,
        "p2g": k_p2g,
        "grid_update": k_grid_update,
        "g2p": k_g2p,
        "substep": k_substep,
    }


class TaichiSim:
    """Batched MPM scene on Taichi's CPU backend.

    ``mode`` is ``"stages"`` (one kernel per stage), ``"fused"`` (one kernel per substep whose
    four top-level loops Taichi runs as four parallel tasks), ``"serial"`` (the fused kernel
    with every loop serialised on the calling thread) or ``"frame"`` (serial, one kernel launch
    per frame of ``SUBSTEPS_PER_FRAME`` substeps).
    """

    def __init__(
        self, batch: int, mode: str = "stages", threads: int = 2, cache_dir: str | None = None
    ):
        """Allocate Taichi fields for ``batch`` scenes and define their kernels."""
        self.ns = _taichi_module(threads, cache_dir)
        ti = self.ns["ti"]
        self.ti = ti
        self.batch = batch
        self.mode = mode
        n = batch * N_PER_SCENE
        self.f = {
            "x": ti.Vector.field(2, ti.f32, shape=n),
            "v": ti.Vector.field(2, ti.f32, shape=n),
            "C": ti.Matrix.field(2, 2, ti.f32, shape=n),
            "J": ti.field(ti.f32, shape=n),
            "grid_v": ti.Vector.field(2, ti.f32, shape=(batch, N_GRID, N_GRID)),
            "grid_m": ti.field(ti.f32, shape=(batch, N_GRID, N_GRID)),
        }
        self.k = _make_taichi_kernels(ti, self.f, batch, serial=mode in ("serial", "frame"))

    def reset(self, state: dict[str, np.ndarray]) -> None:
        """Copy a numpy state into the particle fields."""
        for key in ("x", "v", "C", "J"):
            self.f[key].from_numpy(state[key])

    def step(self, substeps: int) -> None:
        """Advance all scenes by ``substeps`` substeps."""
        k = self.k
        if self.mode == "stages":
            k0, k1, k2, k3 = k["clear"], k["p2g"], k["grid_update"], k["g2p"]
            for _ in range(substeps):
                k0()
                k1()
                k2()
                k3()
        else:
            ks = k["substep"]
            if self.mode == "frame":
                kf = k["frame"]
                frames, substeps = divmod(substeps, SUBSTEPS_PER_FRAME)
                for _ in range(frames):
                    kf()
            for _ in range(substeps):
                ks()
        self.ti.sync()

    def positions(self) -> np.ndarray:
        """Return particle positions, shape ``[B*N, 2]``."""
        return self.f["x"].to_numpy().astype(np.float32)

    def jacobians(self) -> np.ndarray:
        """Return particle volume ratios ``J``, shape ``[B*N]``."""
        return self.f["J"].to_numpy().astype(np.float32)


# ------------------------------------------------------------------------------ benchmark
def _engine_versions() -> dict[str, str | None]:
    """Return installed engine versions (``None`` where an engine is missing)."""
    out: dict[str, str | None] = {}
    try:
        import warp

        out["warp"] = warp.__version__
    except ImportError:
        out["warp"] = None
    try:
        import importlib.metadata as md

        out["taichi"] = md.version("taichi")
        import taichi  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "absent"
        out["taichi"] = None
    return out


def _make(variant: str, batch: int, threads: int, cache_dir: str | None):
    """Construct the simulator for one variant name."""
    if variant == "warp":
        return WarpSim(batch, "launch", cache_dir)
    if variant == "warp-rec":
        return WarpSim(batch, "record", cache_dir)
    if variant == "warp-graph":
        return WarpSim(batch, "graph", cache_dir)
    if variant == "taichi":
        return TaichiSim(batch, "stages", threads, cache_dir)
    if variant == "taichi-fused":
        return TaichiSim(batch, "fused", threads, cache_dir)
    if variant == "taichi-serial":
        return TaichiSim(batch, "serial", threads, cache_dir)
    if variant == "taichi-frame":
        return TaichiSim(batch, "frame", threads, cache_dir)
    raise ValueError(variant)


def prepare(
    variant: str, batch: int, warmup: int, threads: int, cache_dir: str | None
) -> tuple[object, dict]:
    """Build one simulator, time its first substep (compile / cache load) and warm it up."""
    t0 = time.perf_counter()
    sim = _make(variant, batch, threads, cache_dir)
    sim.reset(initial_state(batch))
    t_setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.step(1)  # compiles (or loads from cache) every kernel; builds records / graph
    t_first = time.perf_counter() - t0
    sim.step(max(warmup - 1, 0))
    info = {
        "variant": variant,
        "batch": batch,
        "particles": batch * N_PER_SCENE,
        "setup_s": t_setup,
        "first_substep_s": t_first,
    }
    return sim, info


def time_once(sim, batch: int, substeps: int) -> float:
    """Reset to the initial state and return the wall time of ``substeps`` substeps."""
    sim.reset(initial_state(batch))
    t0 = time.perf_counter()
    sim.step(substeps)
    wall = time.perf_counter() - t0
    x = sim.positions()
    if not np.isfinite(x).all():
        raise RuntimeError("non-finite particle positions")
    return wall


AGREEMENT_VARIANTS = ("warp-graph", "taichi", "taichi-frame")


def agreement(
    batch: int, checkpoints: list[int], threads: int, caches: tuple[str | None, str | None]
) -> list[dict]:
    """Run the variants from the same state; compare them with plain Warp at each checkpoint.

    Reports, per checkpoint, the max / mean absolute position difference and the max ``J``
    difference of each variant in ``AGREEMENT_VARIANTS`` against the ``warp`` variant, plus
    physical context (displacement, lowest particle, max ``|J - 1|``) and the spread between
    the (identical) scenes of one batch.
    """
    state = initial_state(batch)
    ref = WarpSim(batch, "launch", caches[0])
    others = {
        v: _make(v, batch, threads, caches[0] if v.startswith("warp") else caches[1])
        for v in AGREEMENT_VARIANTS
    }
    ref.reset(state)
    for sim in others.values():
        sim.reset(state)
    out = []
    done = 0
    for n in sorted(checkpoints):
        ref.step(n - done)
        for sim in others.values():
            sim.step(n - done)
        done = n
        xw, jw = ref.positions(), ref.jacobians()
        xw3 = xw.reshape(batch, N_PER_SCENE, 2)
        row = {
            "batch": batch,
            "substeps": n,
            "max_displacement": float(np.abs(xw - state["x"]).max()),
            "min_y": float(xw[:, 1].min()),
            "max_abs_J_minus_1": float(np.abs(jw - 1.0).max()),
            # Scenes are identical, so every scene should match scene 0.
            "scene_spread": {"warp": float(np.abs(xw3 - xw3[:1]).max())},
            "vs_warp": {},
        }
        for v, sim in others.items():
            x, j = sim.positions(), sim.jacobians()
            x3 = x.reshape(batch, N_PER_SCENE, 2)
            row["scene_spread"][v] = float(np.abs(x3 - x3[:1]).max())
            row["vs_warp"][v] = {
                "max_abs_dx": float(np.abs(x - xw).max()),
                "mean_abs_dx": float(np.abs(x - xw).mean()),
                "max_abs_dJ": float(np.abs(j - jw).max()),
            }
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    """Parse arguments, run the benchmark and print a table or one JSON object."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument(
        "--substeps",
        type=int,
        default=150 * SUBSTEPS_PER_FRAME,
        help="timed substeps per run (default 3750 = 150 frames x 25)",
    )
    ap.add_argument(
        "--warmup",
        type=int,
        default=2 * SUBSTEPS_PER_FRAME,
        help="untimed substeps before timing, first one includes compilation",
    )
    ap.add_argument("--batches", default="1,16", help="comma-separated batch sizes")
    ap.add_argument(
        "--taichi-threads",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="Taichi cpu_max_num_threads (Warp CPU is always single-threaded)",
    )
    ap.add_argument(
        "--check-substeps",
        default="200,1000",
        help="comma-separated checkpoints (substeps) for the Warp-vs-Taichi agreement check; "
        "200 = free fall, 1000 = after the splash; empty to skip",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="timed runs per variant and batch, interleaved; the best (fastest) is reported",
    )
    ap.add_argument(
        "--variants",
        default="warp,warp-rec,warp-graph,taichi,taichi-fused,taichi-serial,taichi-frame",
        help="comma-separated subset of variants to time",
    )
    ap.add_argument(
        "--fresh-cache",
        action="store_true",
        help="use empty temporary kernel caches, so first-launch = cold compile",
    )
    args = ap.parse_args(argv)

    if not args.json:
        out = run(args)
        _print_table(out, args)
        return 0
    with stdout_to_stderr():  # Taichi prints banners; nothing but the JSON may reach stdout
        out = run(args)
    print(json.dumps(out, indent=2))
    return 0


def run(args: argparse.Namespace) -> dict:
    """Run every requested variant and batch size plus the agreement check."""
    versions = _engine_versions()
    batches = [int(b) for b in args.batches.split(",") if b]
    variants = [v for v in args.variants.split(",") if v]
    missing = sorted(k for k, v in versions.items() if v is None)
    runnable = [v for v in variants if versions[v.split("-")[0]] is not None]

    tmp = tempfile.TemporaryDirectory(prefix="engine_choice_") if args.fresh_cache else None
    wcache = os.path.join(tmp.name, "warp") if tmp else None
    tcache = os.path.join(tmp.name, "taichi") if tmp else None

    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    # Warp first, then Taichi, so each engine's compile happens in its own first run.
    prepared = []
    for variant in runnable:
        for batch in batches:
            cache = wcache if variant.startswith("warp") else tcache
            prepared.append(prepare(variant, batch, args.warmup, args.taichi_threads, cache))
    # Interleave the timed runs (rotating the order) so background load hits all alike.
    walls: list[list[float]] = [[] for _ in prepared]
    for rep in range(args.repeats):
        k = rep % max(len(prepared), 1)
        order = list(range(len(prepared)))[k:] + list(range(len(prepared)))[:k]
        for i in order:
            sim, info = prepared[i]
            walls[i].append(time_once(sim, info["batch"], args.substeps))
    results = []
    for (_, info), ws in zip(prepared, walls, strict=True):
        best, med = min(ws), float(np.median(ws))
        n = info["particles"] * args.substeps
        results.append(
            {
                **info,
                "substeps": args.substeps,
                "wall_s": ws,
                "particle_substeps_per_s": n / best,
                "particle_substeps_per_s_median": n / med,
                "us_per_substep": 1e6 * best / args.substeps,
            }
        )

    check = None
    checkpoints = [int(c) for c in args.check_substeps.split(",") if c]
    if not missing and checkpoints:
        rows = agreement(max(batches), checkpoints, args.taichi_threads, (wcache, tcache))
        tol = 1e-4
        check = {
            "tolerance": tol,
            "ok": all(d["max_abs_dx"] <= tol for r in rows for d in r["vs_warp"].values()),
            "checkpoints": rows,
        }

    ratios = {}
    for batch in batches:
        rate = {r["variant"]: r["particle_substeps_per_s"] for r in results if r["batch"] == batch}
        w = {k: v for k, v in rate.items() if k.startswith("warp")}
        t = {k: v for k, v in rate.items() if k.startswith("taichi")}
        if w and t:
            bw, bt = max(w, key=w.get), max(t, key=t.get)
            ratios[str(batch)] = {
                "best_warp": bw,
                "best_taichi": bt,
                "warp_over_taichi_best": w[bw] / t[bt],
            }
            if "warp" in w and "taichi" in t:
                ratios[str(batch)]["warp_over_taichi_plain"] = w["warp"] / t["taichi"]

    out = {
        "scene": {"n_grid": N_GRID, "particles_per_scene": N_PER_SCENE, "dt": DT, "E": E},
        "versions": versions,
        "missing_engines": missing,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "taichi_threads": args.taichi_threads,
        "warp_threads": 1,
        "fresh_cache": args.fresh_cache,
        "repeats": args.repeats,
        "loadavg_1min_before": load_before,
        "init_s": {
            "warp": _WARP["init_s"] if _WARP else None,
            "taichi": _TAICHI["init_s"] if _TAICHI else None,
        },
        "results": results,
        "warp_over_taichi": ratios,
        "agreement": check,
    }
    if tmp is not None:
        tmp.cleanup()
    return out


def _print_table(out: dict, args: argparse.Namespace) -> None:
    """Print the human-readable summary of a :func:`run` result."""
    versions, missing = out["versions"], out["missing_engines"]
    results, ratios, check = out["results"], out["warp_over_taichi"], out["agreement"]
    print(
        f"MLS-MPM water, {N_PER_SCENE} particles/scene, grid {N_GRID}^2, "
        f"{args.substeps} timed substeps x best of {args.repeats}; warp {versions['warp']} "
        f"(1 thread), taichi {versions['taichi']} ({args.taichi_threads} threads), "
        f"numpy {np.__version__}, load avg before {out['loadavg_1min_before']}"
    )
    for name in missing:
        print(f"  engine missing: {name} (not importable) -- its rows are skipped")
    hdr = (
        f"{'variant':<13}{'B':>4}{'particle-substeps/s':>21}{'(median)':>12}"
        f"{'us/substep':>12}{'first (s)':>11}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        print(
            f"{r['variant']:<13}{r['batch']:>4}{r['particle_substeps_per_s']:>21,.0f}"
            f"{r['particle_substeps_per_s_median']:>12,.0f}"
            f"{r['us_per_substep']:>12.1f}{r['first_substep_s']:>11.3f}"
        )
    for batch, rr in ratios.items():
        line = (
            f"B={batch}: best warp ({rr['best_warp']}) / best taichi ({rr['best_taichi']}) "
            f"= {rr['warp_over_taichi_best']:.2f}x"
        )
        if "warp_over_taichi_plain" in rr:
            line += f"; warp / taichi (per-stage launches) = {rr['warp_over_taichi_plain']:.2f}x"
        print(line)
    if check:
        for c in check["checkpoints"]:
            diffs = ", ".join(
                f"{v} {d['max_abs_dx']:.1e}/{d['max_abs_dJ']:.1e}" for v, d in c["vs_warp"].items()
            )
            spread = max(c["scene_spread"].values())
            print(
                f"agreement B={c['batch']} @{c['substeps']:>5} substeps, max|dx|/max|dJ| vs warp: "
                f"{diffs} (min y {c['min_y']:.3f}, max|J-1| {c['max_abs_J_minus_1']:.3f}, "
                f"max scene spread {spread:.0e})"
            )
        print(f"agreement (tol {check['tolerance']:.0e}): {'OK' if check['ok'] else 'MISMATCH'}")


if __name__ == "__main__":
    sys.exit(main())
