"""Simulator throughput: the MLS-MPM engines (Taichi, Warp) against a plain NumPy reference.

Measures particle-substeps per second (``B * N * substeps / wall seconds``) on the Contain task
with a fixed random design batch (``task.random_design(16, seed=0)``; batch 1 uses its first
design), so the tool colliders take part:

* each engine (Taichi, the default, and Warp), batch 1 and batch 16: full rollouts
  (``frames x substeps_per_frame`` substeps) through
  ``GroundTruthSimulator.rollout``, timed after a one-frame warm-up rollout that compiles (or
  loads) the kernels and builds the solver; best of ``repeats``. The wall seconds of the batch
  16 rollout are reported as well.
* NumPy reference (:mod:`diffdesign_ros.physics.mpm_numpy`), batch 16, same scene and designs:
  ``substeps_numpy`` substeps only, as it is slow. They are split into ``PHASES`` chunks that
  start at evenly spaced points of the rollout (states taken from the Warp solver, with which
  the reference agrees), so free fall and contact with the tool are both sampled; best of
  ``repeats``. Particle-substeps per second is a rate, so comparing it with the full Warp
  rollouts is fair.

Usage: ``python -m diffdesign_ros.benchmarks.sim [--json] [--substeps-numpy N] [--repeats R]``
or ``diffdesign bench sim --json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm_common import COLLIDER_PASSES
from diffdesign_ros.physics.mpm_numpy import NumpyMPMSolver
from diffdesign_ros.physics.mpm_warp import MPMSolver
from diffdesign_ros.physics.simulator import DEFAULT_ENGINE, ENGINES, GroundTruthSimulator
from diffdesign_ros.physics.tasks import Task, load_task

TASK = 'contain'
BATCH = 16
DESIGN_SEED = 0
PHASES = 5  # NumPy chunks spread over the rollout
TARGET_RATIO = 15.0  # the target: the simulator at B=16 >= 15x the NumPy reference at B=16
TARGET_B16_ROLLOUT_S = 10.0  # and a B=16 full rollout in <= 10 s


def _machine() -> dict:
    model = ''
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as fh:
            model = next((ln.split(':', 1)[1].strip() for ln in fh
                          if ln.startswith('model name')), '')
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else None
    return {'cpu_count': os.cpu_count(), 'cpus_usable': usable, 'cpu_model': model,
            'platform': platform.platform(), 'machine': platform.machine()}


def _versions() -> dict:
    import torch  # noqa: PLC0415 - already imported by the kinematics
    import warp  # noqa: PLC0415

    from diffdesign_ros.physics.mpm_taichi import _ensure_taichi  # noqa: PLC0415

    return {'python': platform.python_version(), 'numpy': np.__version__,
            'warp': warp.__version__, 'taichi': '.'.join(map(str, _ensure_taichi().__version__)),
            'torch': torch.__version__}


def _loadavg() -> float | None:
    return round(os.getloadavg()[0], 2) if hasattr(os, 'getloadavg') else None


def _rollouts(task: Task, designs: np.ndarray, repeats: int, engine: str) -> dict:
    """Time full ``GroundTruthSimulator`` rollouts of ``designs`` ``[B, D]`` (best of repeats)."""
    sim = GroundTruthSimulator(engine)
    t0 = time.perf_counter()
    sim.rollout(task, designs, frames=1)  # compiles / loads the kernels, allocates the grids
    warmup = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sim.rollout(task, designs)
        times.append(time.perf_counter() - t0)
    b, n = len(designs), task.initial_positions().shape[0]
    substeps = task.sim.frames * task.sim.substeps_per_frame
    best = min(times)
    return {'batch': b, 'substeps': substeps, 'rollout_wall_s': round(best, 4),
            'rollout_wall_s_all': [round(t, 4) for t in times],
            'warmup_one_frame_s': round(warmup, 4),
            'particle_substeps_per_s': b * n * substeps / best}


def _numpy_reference(task: Task, designs: np.ndarray, substeps: int, repeats: int) -> dict:
    """Time ``substeps`` NumPy substeps of ``designs`` in ``PHASES`` chunks over the rollout."""
    b, pos0 = len(designs), task.initial_positions()
    n, vol = pos0.shape[0], task.particle_volume()
    seg = collider_segments(task, designs)
    warp = MPMSolver(task.sim, b, n, vol)
    ref = NumpyMPMSolver(task.sim, b, n, vol)
    w_state, w_col, r_col = warp.init_state(pos0), warp.colliders(seg), ref.colliders(seg)
    phases = max(1, min(PHASES, substeps))
    chunks = [substeps // phases + (i < substeps % phases) for i in range(phases)]
    total = task.sim.frames * task.sim.substeps_per_frame
    starts = np.linspace(0, max(total - max(chunks), 0), phases).round().astype(int)
    plan, done = [], 0  # (substep the chunk starts at, its length, start state, Warp's end)
    for start, chunk in zip(starts, chunks, strict=True):
        start = max(int(start), done)
        warp.advance(w_state, w_col, start - done)
        first = w_state.to_numpy()
        warp.advance(w_state, w_col, chunk)
        plan.append((start, chunk, first, w_state.positions()))
        done = start + chunk
    ref.advance(plan[0][2].to_numpy(), r_col, 2)  # warm-up
    times, max_dx = [], 0.0
    for _ in range(repeats):
        elapsed = 0.0
        for _start, chunk, first, warp_end in plan:
            state = first.to_numpy()
            t0 = time.perf_counter()
            ref.advance(state, r_col, chunk)
            elapsed += time.perf_counter() - t0
            max_dx = max(max_dx, float(np.abs(state.x - warp_end).max()))
        times.append(elapsed)
    best = min(times)
    return {'batch': b, 'substeps': substeps,
            'chunks': [{'start_substep': s, 'substeps': c} for s, c, _, _ in plan],
            'wall_s': round(best, 4), 'wall_s_all': [round(t, 4) for t in times],
            'particle_substeps_per_s': b * n * substeps / best,
            'scatter': 'np.add.at (float32, the Warp CPU launch order)',
            'max_abs_position_diff_vs_warp': max_dx}


def run(substeps_numpy: int = 250, repeats: int = 3) -> dict:
    """Run the benchmark and return its results as one JSON-serialisable dict."""
    if substeps_numpy < 1 or repeats < 1:
        raise ValueError(f'need substeps_numpy >= 1 and repeats >= 1, '
                         f'got {substeps_numpy}, {repeats}')
    task = load_task(TASK)
    designs = task.random_design(BATCH, seed=DESIGN_SEED)
    sim = task.sim
    load_before = _loadavg()
    engines = {e: {'b1': _rollouts(task, designs[:1], repeats, e),
                   'b16': _rollouts(task, designs, repeats, e)} for e in ENGINES}
    ref_b16 = _numpy_reference(task, designs, substeps_numpy, repeats)
    main_b16 = engines[DEFAULT_ENGINE]['b16']
    ratio = main_b16['particle_substeps_per_s'] / ref_b16['particle_substeps_per_s']
    return {
        'benchmark': 'sim',
        'unit': 'particle-substeps per second = B * N * substeps / wall seconds (a rate)',
        'task': TASK,
        'designs': f'task.random_design({BATCH}, seed={DESIGN_SEED}); batch 1 uses design 0',
        'settings': {'n_grid': sim.n_grid, 'n_particles': int(task.initial_positions().shape[0]),
                     'dt': sim.dt, 'frames': sim.frames,
                     'substeps_per_frame': sim.substeps_per_frame,
                     'substeps_full_rollout': sim.frames * sim.substeps_per_frame,
                     'substeps_numpy': substeps_numpy, 'numpy_phases': len(ref_b16['chunks']),
                     'tool_segments': task.tool.n_segments, 'collider_passes': COLLIDER_PASSES,
                     'repeats': repeats, 'timing': 'best of repeats, after a warm-up'},
        'default_engine': DEFAULT_ENGINE,
        **engines,
        'numpy_reference': {'b16': ref_b16},
        'ratio_b16_over_numpy_b16': ratio,
        'ratio_warp_b16_over_numpy_b16': (engines['warp']['b16']['particle_substeps_per_s']
                                          / ref_b16['particle_substeps_per_s']),
        'ratio_taichi_over_warp_b1': (engines['taichi']['b1']['particle_substeps_per_s']
                                      / engines['warp']['b1']['particle_substeps_per_s']),
        'ratio_taichi_over_warp_b16': (engines['taichi']['b16']['particle_substeps_per_s']
                                       / engines['warp']['b16']['particle_substeps_per_s']),
        'b16_full_rollout_s': main_b16['rollout_wall_s'],
        'targets': {'ratio_min': TARGET_RATIO, 'ratio_met': ratio >= TARGET_RATIO,
                    'b16_full_rollout_max_s': TARGET_B16_ROLLOUT_S,
                    'b16_full_rollout_met': main_b16['rollout_wall_s'] <= TARGET_B16_ROLLOUT_S},
        'note': (f'the NumPy reference runs {substeps_numpy} substeps in chunks spread over the '
                 f'{sim.frames * sim.substeps_per_frame}-substep rollout instead of full '
                 'rollouts, as it is slow; particle-substeps/s is a rate, so the comparison '
                 'with the full engine rollouts is fair. Taichi (serialized loops) and Warp '
                 'CPU kernels run on one thread, NumPy on one thread too.'),
        'machine': {**_machine(), 'loadavg_1min_before': load_before,
                    'loadavg_1min_after': _loadavg()},
        'versions': _versions(),
    }


def _summary(out: dict) -> str:
    r16 = out['numpy_reference']['b16']
    m = out['machine']
    lines = [f"simulator benchmark, task {out['task']}, N = {out['settings']['n_particles']}, "
             f"{m['cpu_count']} CPUs ({m['cpu_model'] or m['machine']})"]
    for engine in ENGINES:
        for key in ('b1', 'b16'):
            r = out[engine][key]
            lines.append(f"  {engine:6s} B={r['batch']:<2d}: {r['particle_substeps_per_s']:12.4g}"
                         f" particle-substeps/s (full rollout {r['rollout_wall_s']:.2f} s)")
    lines += [f"  numpy  B=16: {r16['particle_substeps_per_s']:12.4g} particle-substeps/s "
              f"({r16['substeps']} substeps, {r16['wall_s']:.2f} s)",
              f"  ratio {out['default_engine']}/numpy at B=16: "
              f"{out['ratio_b16_over_numpy_b16']:.2f}x (target {out['targets']['ratio_min']:g}x)"]
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: print a summary, or one JSON object with ``--json``."""
    parser = argparse.ArgumentParser(prog='diffdesign bench sim', description=__doc__.split(
        '\n', 1)[0])
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--substeps-numpy', type=int, default=250,
                        help='substeps of the NumPy reference (default 250)')
    parser.add_argument('--repeats', type=int, default=3, help='timed repeats (default 3)')
    args = parser.parse_args(argv)
    out = run(substeps_numpy=args.substeps_numpy, repeats=args.repeats)
    print(json.dumps(out, indent=2) if args.json else _summary(out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
