"""Warp vs Taichi on the real solver: full Contain rollouts, ``MPMSolver`` vs ``TaichiMPMSolver``.

Both solvers (:mod:`diffdesign_ros.physics.mpm_warp`, Warp;
:mod:`diffdesign_ros.physics.mpm_taichi`, Taichi) run the ground-truth rollout of the Contain task
as :class:`~diffdesign_ros.physics.simulator.GroundTruthSimulator` does: ``B`` random designs
(``task.random_design(B, seed=0)``), tools and obstacles from
:func:`~diffdesign_ros.physics.kinematics.collider_segments`, ``frames`` frames of
``substeps_per_frame`` substeps, one ``advance`` call per frame, at B = 1 and B = 16, in the
same process.

Reported per engine and batch size:

* ``cold_first_s``: building the first solver, its colliders and the first substep, with empty
  kernel caches (``--cache fresh``, the default), i.e. the cold compile; ``init_s`` is the
  engine's own start-up (``wp.init`` / ``ti.init``) inside it;
* ``wall_s`` of each timed rollout (state, colliders, all frames, final positions), repeated
  ``--repeats`` times interleaved across engines after a warm-up rollout; ``best_s`` is the
  fastest (a shared 2-core machine is noisy), ``particle_substeps_per_s`` is
  ``B * N * substeps / best_s``;
* ``warp_over_taichi``: Warp's best wall time over Taichi's (> 1: Taichi faster);
* ``agreement``: max |dx| of the particle positions between the engines after 50, 300, 1000
  substeps and at the end of the rollout, from the same initial state (float32 chaos makes
  late differences grow, if the engines round differently at all).

Usage::

    python bench/mpm_engines.py [--json] [--batches 1,16] [--repeats 3] [--frames 150]
        [--cache fresh|default]
"""

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import numpy as np

from diffdesign_ros.physics.mpm_taichi import stdout_to_stderr

CHECKPOINTS = (50, 300, 1000)


def _rollout(solver, task, seg: np.ndarray, frames: int) -> np.ndarray:
    """Run one full rollout like the ground-truth simulator; return final positions."""
    state = solver.init_state(task.initial_positions())
    col = solver.colliders(seg)
    for _ in range(frames):
        solver.advance(state, col, task.sim.substeps_per_frame)
    return state.positions()


def _agreement(solvers: dict, task, seg: np.ndarray, total: int) -> dict:
    """Max |dx| between the engines at every checkpoint, from the same initial state."""
    states = {k: (s, s.init_state(task.initial_positions()), s.colliders(seg))
              for k, s in solvers.items()}
    out, done = {}, 0
    for n in sorted({c for c in CHECKPOINTS if c < total} | {total}):
        pos = {}
        for k, (s, st, col) in states.items():
            s.advance(st, col, n - done)
            pos[k] = st.positions()
        done = n
        dx = np.abs(pos['warp'] - pos['taichi'])
        out[str(n)] = {'max_abs_dx': float(dx.max()), 'mean_abs_dx': float(dx.mean()),
                       'bitwise_equal': bool(np.array_equal(pos['warp'], pos['taichi']))}
    return out


def run(args: argparse.Namespace) -> dict:
    """Build both engines, time the rollouts and compare the engines; return the results."""
    tmp = tempfile.TemporaryDirectory(prefix='mpm_engines_') if args.cache == 'fresh' else None
    if tmp is not None:
        # Taichi reads its offline cache path at ti.init, Warp its kernel cache at wp.init;
        # both happen lazily inside the first solver.
        os.environ['TI_OFFLINE_CACHE_FILE_PATH'] = os.path.join(tmp.name, 'taichi')
    import warp as wp

    if tmp is not None:
        wp.config.kernel_cache_dir = os.path.join(tmp.name, 'warp')

    from diffdesign_ros.physics import mpm_taichi
    from diffdesign_ros.physics.kinematics import collider_segments
    from diffdesign_ros.physics.mpm_warp import MPMSolver
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    n = task.initial_positions().shape[0]
    spf = task.sim.substeps_per_frame
    substeps = args.frames * spf
    batches = [int(b) for b in args.batches.split(',') if b]
    load_before = os.getloadavg()[0] if hasattr(os, 'getloadavg') else None

    def init_warp():
        wp.init()

    engines = {'warp': (MPMSolver, init_warp),
               'taichi': (mpm_taichi.TaichiMPMSolver, mpm_taichi._ensure_taichi)}
    cold = {}
    for name, (cls, init) in engines.items():  # first solver of each engine: cold compile
        seg = collider_segments(task, task.random_design(batches[0], seed=0))
        t0 = time.perf_counter()
        init()
        t_init = time.perf_counter() - t0
        solver = cls(task.sim, batches[0], n, task.particle_volume())
        state = solver.init_state(task.initial_positions())
        solver.advance(state, solver.colliders(seg), 1)
        state.positions()
        cold[name] = {'cold_first_s': time.perf_counter() - t0, 'init_s': t_init,
                      'batch': batches[0]}

    prepared = []  # (engine, batch, solver, segments)
    for b in batches:
        seg = collider_segments(task, task.random_design(b, seed=0))
        for name, (cls, _) in engines.items():
            t0 = time.perf_counter()
            solver = cls(task.sim, b, n, task.particle_volume())
            _rollout(solver, task, seg, 1)  # warm-up: anything left to load or build
            prepared.append((name, b, solver, seg, time.perf_counter() - t0))
    walls = [[] for _ in prepared]
    finals = [None] * len(prepared)
    for rep in range(args.repeats):  # interleaved, rotating, so load hits all alike
        k = rep % len(prepared)
        for i in list(range(len(prepared)))[k:] + list(range(len(prepared)))[:k]:
            name, b, solver, seg, _ = prepared[i]
            t0 = time.perf_counter()
            finals[i] = _rollout(solver, task, seg, args.frames)
            walls[i].append(time.perf_counter() - t0)
            if not np.isfinite(finals[i]).all():
                raise RuntimeError(f'{name} B={b}: non-finite positions')

    results, by_key = [], {}
    for (name, b, _, _, t_setup), ws in zip(prepared, walls, strict=True):
        best = min(ws)
        row = {'engine': name, 'batch': b, 'particles': b * n, 'substeps': substeps,
               'setup_and_warmup_s': t_setup, 'wall_s': ws, 'best_s': best,
               'median_s': float(np.median(ws)),
               'particle_substeps_per_s': b * n * substeps / best,
               'us_per_substep': 1e6 * best / substeps}
        results.append(row)
        by_key[name, b] = row
    ratios, agreement = {}, {}
    for b in batches:
        ratios[str(b)] = by_key['warp', b]['best_s'] / by_key['taichi', b]['best_s']
        solvers = {name: solver for name, bb, solver, _, _ in prepared if bb == b}
        seg = next(s for _, bb, _, s, _ in prepared if bb == b)
        agreement[str(b)] = _agreement(solvers, task, seg, substeps)
    versions = {'warp': wp.__version__, 'taichi': mpm_taichi._ensure_taichi().__version__}
    if tmp is not None:
        tmp.cleanup()
    return {
        'task': 'contain', 'particles_per_scene': n, 'frames': args.frames,
        'substeps_per_frame': spf, 'substeps': substeps, 'design_seed': 0,
        'versions': {k: '.'.join(map(str, v)) if isinstance(v, tuple) else str(v)
                     for k, v in versions.items()},
        'numpy': np.__version__, 'python': platform.python_version(),
        'cpu_count': os.cpu_count(), 'cache': args.cache, 'repeats': args.repeats,
        'loadavg_1min_before': load_before,
        'cold': cold, 'results': results, 'warp_over_taichi': ratios, 'agreement': agreement,
    }


def _print_table(out: dict) -> None:
    """Print a human-readable summary of a :func:`run` result."""
    print(f"Contain rollout, {out['particles_per_scene']} particles/scene, {out['frames']} "
          f"frames x {out['substeps_per_frame']} substeps, best of {out['repeats']}; "
          f"warp {out['versions']['warp']}, taichi {out['versions']['taichi']}, "
          f"load avg before {out['loadavg_1min_before']}")
    for name, c in out['cold'].items():
        print(f"  {name}: first solver + substep {c['cold_first_s']:.2f} s "
              f"(init {c['init_s']:.2f} s, cache {out['cache']})")
    print(f"{'engine':<8}{'B':>4}{'best s':>9}{'median s':>10}{'us/substep':>12}"
          f"{'particle-substeps/s':>22}")
    for r in out['results']:
        print(f"{r['engine']:<8}{r['batch']:>4}{r['best_s']:>9.3f}{r['median_s']:>10.3f}"
              f"{r['us_per_substep']:>12.1f}{r['particle_substeps_per_s']:>22,.0f}")
    for b, ratio in out['warp_over_taichi'].items():
        agree = ', '.join(f"@{k} {v['max_abs_dx']:.1e}" for k, v in out['agreement'][b].items())
        print(f"B={b}: warp / taichi wall = {ratio:.2f}x; max|dx| {agree}")


def main(argv: list[str] | None = None) -> int:
    """Parse arguments, run the benchmark and print a table or one JSON object."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--json', action='store_true', help='print one JSON object')
    ap.add_argument('--batches', default='1,16', help='comma-separated batch sizes')
    ap.add_argument('--repeats', type=int, default=3, help='timed rollouts per engine and B')
    ap.add_argument('--frames', type=int, default=150, help='frames per rollout')
    ap.add_argument('--cache', choices=('fresh', 'default'), default='fresh',
                    help='fresh: empty kernel caches (cold compile); default: the usual ones')
    args = ap.parse_args(argv)
    if not args.json:
        _print_table(run(args))
        return 0
    with stdout_to_stderr():  # Taichi prints banners; nothing but the JSON may reach stdout
        out = run(args)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
