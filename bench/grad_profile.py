"""Where the time of ``GroundTruthSimulator.energy_and_grad`` goes (``diffdesign bench grad``).

The benchmark's call (16 Contain designs ``random_design(16, seed=0)``, 150 frames) after the
same one-frame warm-up, with :attr:`DiffMPMSolver.profile` on: wall and thread-CPU seconds of
every phase of the forward pass with checkpoints, the per-frame recompute and every adjoint
kernel, summed over the call; the forward kinematics, energy and their torch gradients; the
Python loop around the launches; and, measured apart, the cost of one recorded launch of an
empty kernel times the number of launches (Warp's launch overhead) and the kernel cache load
(``--cold``: a fresh compile into an empty cache).

    .venv/bin/python bench/grad_profile.py [--frames 150] [--cold] [--cprofile]
        [--out docs/grad/profile.json]

Wall seconds on a shared machine are noisy; thread-CPU seconds are the ones to compare.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

BATCH = 16


def launch_overhead(n: int = 20000) -> float:
    """Seconds per replay of a recorded launch of an empty one-thread CPU kernel."""
    import warp as wp  # noqa: PLC0415

    @wp.kernel(module='unique')
    def nop(a: wp.array(dtype=float)):  # pragma: no cover - a Warp kernel
        wp.tid()

    arr = wp.zeros(1, dtype=float, device='cpu')
    cmd = wp.launch(nop, dim=1, inputs=[arr], device='cpu', record_cmd=True)
    cmd.launch()
    t0 = time.perf_counter()
    for _ in range(n):
        cmd.launch()
    return (time.perf_counter() - t0) / n


def cold_compile_s() -> float:
    """Seconds to build the solver with an empty kernel cache (a fresh subprocess)."""
    code = ('import time, warp as wp, sys; wp.config.kernel_cache_dir = sys.argv[1]\n'
            'from diffdesign_ros.physics.tasks import load_task\n'
            'from diffdesign_ros.physics.kinematics import collider_segments\n'
            'from diffdesign_ros.physics.mpm_diff import DiffMPMSolver\n'
            't = load_task("contain"); x = t.random_design(16, seed=0)\n'
            'seg = collider_segments(t, x); t0 = time.perf_counter()\n'
            'DiffMPMSolver(t.sim, 16, 256, t.particle_volume(), seg.shape[1])\n'
            'print(time.perf_counter() - t0)\n')
    with tempfile.TemporaryDirectory() as cache:
        out = subprocess.run([sys.executable, '-c', code, cache], capture_output=True,
                             text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def profile(frames: int, use_cprofile: bool, workers: int | None = None) -> dict:
    """Run the benchmark's call with every phase timed; return the record."""
    from diffdesign_ros.physics import simulator as simmod  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    task = load_task('contain')
    task = replace(task, sim=replace(task.sim, frames=frames))
    x = task.random_design(BATCH, seed=0)
    sim = simmod.GroundTruthSimulator()
    task_call = {} if workers is None else {'options': simmod.GradOptions(workers=workers)}
    t0 = time.perf_counter()
    sim.energy_and_grad(replace(task, sim=replace(task.sim, frames=1)), x, **task_call)
    warm_s = time.perf_counter() - t0
    from diffdesign_ros.physics import mpm_diff  # noqa: PLC0415

    outer: dict = {}
    solvers: list = []
    classes = [c for c in (getattr(mpm_diff, 'SplitDiffMPM', None), mpm_diff.DiffMPMSolver)
               if c is not None]

    def timed(cls, name):
        fn = getattr(cls, name)

        def wrapper(self, *a, **k):
            if cls is mpm_diff.DiffMPMSolver and self.profile is None:
                self.profile = {}
                solvers.append(self)
            if cls is not classes[0]:  # the outer phases: the API the simulator calls
                return fn(self, *a, **k)
            t = (time.perf_counter(), time.thread_time())
            try:
                return fn(self, *a, **k)
            finally:
                acc = outer.setdefault(name, [0.0, 0.0])
                acc[0] += time.perf_counter() - t[0]
                acc[1] += time.thread_time() - t[1]
        setattr(cls, name, wrapper)

    for cls in classes:
        timed(cls, 'forward')
        timed(cls, 'backward')
    init = classes[0].__init__

    def timed_init(self, *a, **k):
        t = time.perf_counter()
        init(self, *a, **k)
        outer.setdefault('build', [0.0, 0.0])[0] += time.perf_counter() - t
    classes[0].__init__ = timed_init
    prof = cProfile.Profile() if use_cprofile else None
    t0, c0 = time.perf_counter(), time.process_time()
    if prof:
        prof.enable()
    e, g = sim.energy_and_grad(task, x, **task_call)
    if prof:
        prof.disable()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    phases: dict = {}
    for s in solvers:
        for k, (w, c, n) in s.profile.items():
            acc = phases.setdefault(k, [0.0, 0.0, 0])
            acc[0] += w
            acc[1] += c
            acc[2] += n
    from diffdesign_ros.physics.mpm_diff import BWD_NAMES, FWD_NAMES  # noqa: PLC0415

    kernels = FWD_NAMES + BWD_NAMES
    n_launch = sum(n for k, (_, _, n) in phases.items() if k.split(': ')[-1] in kernels)
    inner = sum(w for w, _, _ in phases.values()) / max(1, len(solvers))
    solver_wall = outer['forward'][0] + outer['backward'][0]
    rec = {
        'frames': frames, 'batch': BATCH, 'workers': len(solvers), 'load_avg': os.getloadavg(),
        'call_wall_s': wall, 'call_cpu_s': cpu, 'warmup_call_s': warm_s,
        'phases': {k: {'wall_s': w, 'cpu_s': c, 'count': n} for k, (w, c, n) in phases.items()},
        'solver_forward_s': outer['forward'][0], 'solver_backward_s': outer['backward'][0],
        'python_in_solver_s': solver_wall - inner,
        'solver_build_in_call_s': outer.get('build', [0.0])[0],
        'kinematics_energy_torch_s': wall - solver_wall - outer.get('build', [0.0])[0],
        'launches': n_launch, 'launch_overhead_s_each': launch_overhead(),
        'grad_norm_median': float(np.median(np.linalg.norm(g, axis=1))),
        'energy_mean': float(np.mean(e)),
    }
    rec['launch_overhead_s'] = rec['launches'] * rec['launch_overhead_s_each']
    if prof:
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats('tottime').print_stats(15)
        rec['cprofile_top'] = buf.getvalue()
    return rec


def table(rec: dict) -> str:
    """Format the phases as a markdown table, largest first."""
    rows = sorted(rec['phases'].items(), key=lambda kv: -kv[1]['wall_s'])
    out = [f'{rec["workers"]} solver thread(s); wall and CPU seconds summed over threads', '',
           '| phase | wall s | thread CPU s | calls |', '| --- | ---: | ---: | ---: |']
    out += [f'| {k} | {v["wall_s"]:.2f} | {v["cpu_s"]:.2f} | {v["count"]} |' for k, v in rows]
    out.append(f'| Python around the launches (in the solver) | {rec["python_in_solver_s"]:.2f} '
               '| | |')
    out.append(f'| solver build inside the call | {rec["solver_build_in_call_s"]:.2f} | | |')
    out.append(f'| kinematics, energy, torch gradients | {rec["kinematics_energy_torch_s"]:.2f}'
               ' | | |')
    out.append(f'| **call** | **{rec["call_wall_s"]:.2f}** | {rec["call_cpu_s"]:.2f} '
               '(process) | |')
    out.append(f'| (included above) launch overhead: {rec["launches"]} launches x '
               f'{rec["launch_overhead_s_each"] * 1e6:.1f} us | {rec["launch_overhead_s"]:.2f}'
               ' | | |')
    out.append(f'| (not in the call) one-frame warm-up call, kernel cache load | '
               f'{rec["warmup_call_s"]:.2f} | | |')
    if 'cold_compile_s' in rec:
        out.append(f'| (not in the call) solver build with an empty kernel cache | '
                   f'{rec["cold_compile_s"]:.1f} | | |')
    return '\n'.join(out)


def main(argv=None) -> int:
    """Profile, print the table, optionally write the JSON record."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--frames', type=int, default=150)
    ap.add_argument('--cold', action='store_true', help='also time a build into an empty cache')
    ap.add_argument('--cprofile', action='store_true')
    ap.add_argument('--workers', type=int, default=None, help='GradOptions.workers')
    ap.add_argument('--out', type=Path, default=None)
    args = ap.parse_args(argv)
    rec = profile(args.frames, args.cprofile, args.workers)
    if args.cold:
        rec['cold_compile_s'] = cold_compile_s()
    print(table(rec))
    if 'cprofile_top' in rec:
        print(rec['cprofile_top'])
    if args.out:
        args.out.write_text(json.dumps(rec, indent=1) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
