"""Taichi solver against the NumPy reference, side by side, on the same states.

The ratio that ``diffdesign bench sim`` reports compares a full Taichi rollout with NumPy
chunks timed a little later; on a shared, busy machine the two see different loads. This
script times both engines on the *same* states, interleaved, so that a load change hits both:

* the Contain task with ``task.random_design(B, seed=0)`` (as ``bench sim``), one Taichi
  rollout that stops at ``--phases`` evenly spaced substeps of the full rollout;
* at each stop, the state goes to a fresh Taichi state and to a NumPy state, and each engine
  runs ``--substeps`` substeps from it, ``--repeats`` times in turn (best kept, wall and
  process CPU seconds);
* the end positions of the two engines are compared bit for bit.

Usage: ``python bench/taichi_vs_numpy.py [--batch 16] [--substeps 50] [--phases 5]
[--repeats 3]``; prints one JSON object.
"""

import argparse
import json
import sys
import time

import numpy as np

from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm_common import MPMState
from diffdesign_ros.physics.mpm_numpy import NumpyMPMSolver
from diffdesign_ros.physics.mpm_taichi import TaichiMPMSolver, stdout_to_stderr
from diffdesign_ros.physics.tasks import load_task


def _timed(fn) -> tuple[float, float]:
    """Wall and process CPU seconds of ``fn()``."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def main(argv: list[str] | None = None) -> int:
    """Run the comparison and print one JSON object."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n', 1)[0])
    parser.add_argument('--batch', type=int, default=16)
    parser.add_argument('--substeps', type=int, default=50)
    parser.add_argument('--phases', type=int, default=5)
    parser.add_argument('--repeats', type=int, default=3)
    args = parser.parse_args(argv)
    task = load_task('contain')
    b, pos0 = args.batch, task.initial_positions()
    n, vol = len(pos0), task.particle_volume()
    seg = collider_segments(task, task.random_design(b, seed=0))
    with stdout_to_stderr():
        tai = TaichiMPMSolver(task.sim, b, n, vol)
        t_col = tai.colliders(seg)
        lead = tai.init_state(pos0)
        tai.advance(tai.init_state(pos0), t_col, 2)  # compile / load the kernels
    ref = NumpyMPMSolver(task.sim, b, n, vol)
    r_col = ref.colliders(seg)
    total = task.sim.frames * task.sim.substeps_per_frame
    starts = np.linspace(0, total - args.substeps, args.phases).round().astype(int)
    phases, done = [], 0
    for start in starts:
        tai.advance(lead, t_col, int(start) - done)
        done = int(start)
        arrays = (lead.positions(), lead.velocities(), lead.affine(), lead.volume_ratios())
        best = {'taichi': [np.inf, np.inf], 'numpy': [np.inf, np.inf]}
        for _ in range(args.repeats):
            t_state = tai.state_from_arrays(*arrays)
            r_state = MPMState(*(a.copy() for a in arrays))
            for key, solver, state, col in (('taichi', tai, t_state, t_col),
                                            ('numpy', ref, r_state, r_col)):
                took = _timed(lambda s=solver, st=state, c=col: s.advance(st, c, args.substeps))
                best[key] = [min(old, new) for old, new in zip(best[key], took, strict=True)]
        phases.append({
            'start_substep': done,
            'taichi_us_per_substep_wall_cpu': [round(t / args.substeps * 1e6, 1)
                                               for t in best['taichi']],
            'numpy_us_per_substep_wall_cpu': [round(t / args.substeps * 1e6, 1)
                                              for t in best['numpy']],
            'bit_identical': bool(np.array_equal(t_state.positions(), r_state.x)),
        })
    sums = {k: [sum(p[f'{k}_us_per_substep_wall_cpu'][i] for p in phases) for i in (0, 1)]
            for k in ('taichi', 'numpy')}
    out = {'task': 'contain', 'batch': b, 'n_particles': n, 'substeps_per_phase': args.substeps,
           'repeats': args.repeats, 'phases': phases,
           'ratio_numpy_over_taichi_wall': sums['numpy'][0] / sums['taichi'][0],
           'ratio_numpy_over_taichi_cpu': sums['numpy'][1] / sums['taichi'][1],
           'taichi_particle_substeps_per_s_wall': b * n * len(phases) * 1e6 / sums['taichi'][0],
           'all_bit_identical': all(p['bit_identical'] for p in phases)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
