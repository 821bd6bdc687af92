"""Design-gradient cost: the differentiable ground truth against the forward rollout and the GNS.

Contain task, 16 uniform random designs (``task.random_design(16, seed=0)``), full rollout of
150 frames. Each measurement runs in a fresh subprocess (so its peak memory is its own):

* ``ground_truth_forward``: ``GroundTruthSimulator().energy`` (Taichi, forward only);
* ``ground_truth_grad``: ``GroundTruthSimulator().energy_and_grad`` (differentiable Warp
  MLS-MPM with the default ``GradOptions``: the batch split over one thread per CPU, a forward
  pass that keeps every substep's state, then per frame the recompute of the grids and the
  reverse sweep, then the forward kinematics; ``workers`` in the record);
* ``learned_grad``: ``LearnedSimulator().energy_and_grad`` (the GNS, shipped weights).

Each subprocess first makes a one-frame call (kernel compile or load, solver buffers), then
times one full call: wall seconds, CPU seconds of the process, and its lifetime peak resident
set (``resource.getrusage(RUSAGE_SELF).ru_maxrss``). Targets: ground-truth forward + backward
<= 15 s and <= 8 GB.

Usage: ``python -m diffdesign_ros.benchmarks.grad [--json] [--only NAME]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

TASK = 'contain'
BATCH = 16
TARGET_S = 15.0
TARGET_PEAK_GB = 8.0
MEASUREMENTS = ('ground_truth_forward', 'ground_truth_grad', 'learned_grad')


def measure(name: str) -> dict:
    """Run measurement ``name`` in this process and return its numbers."""
    import numpy as np  # noqa: PLC0415

    from diffdesign_ros.physics.mpm_taichi import stdout_to_stderr  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    task = load_task(TASK)
    x = task.random_design(BATCH, seed=0)
    with stdout_to_stderr():
        if name == 'learned_grad':
            import torch  # noqa: PLC0415

            from diffdesign_ros.learned import LearnedSimulator  # noqa: PLC0415

            torch.set_num_threads(1)
            sim = LearnedSimulator()
            call = sim.energy_and_grad
        else:
            from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

            sim = GroundTruthSimulator()
            if name == 'ground_truth_forward':
                def call(t, d):
                    return sim.energy(t, d), None
            else:
                call = sim.energy_and_grad
            from dataclasses import replace  # noqa: PLC0415

            warm = replace(task, sim=replace(task.sim, frames=1))
            call(warm, x)
        t0, c0 = time.perf_counter(), time.process_time()
        e, g = call(task, x)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {'wall_s': wall, 'cpu_s': cpu,
           'peak_rss_gb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
           'energy_mean': float(np.mean(e))}
    if name == 'ground_truth_grad':
        from diffdesign_ros.physics.mpm_diff import default_workers  # noqa: PLC0415

        out['workers'] = default_workers(BATCH)
    if g is not None:
        out['grad_norm_median'] = float(np.median(np.linalg.norm(g, axis=1)))
        out['finite'] = bool(np.isfinite(g).all())
    return out


def run_all(only: list[str] | None = None) -> dict:
    """Run every measurement in a fresh subprocess; return the record."""
    res = {'task': TASK, 'batch': BATCH, 'frames': 150, 'host': platform.node(),
           'cpus': os.cpu_count(), 'load_avg_start': os.getloadavg(), 'measurements': {}}
    for name in only or MEASUREMENTS:
        proc = subprocess.run([sys.executable, '-m', 'diffdesign_ros.benchmarks.grad',
                               '--child', name], capture_output=True, text=True, check=False)
        try:
            res['measurements'][name] = json.loads(proc.stdout.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            res['measurements'][name] = {'error': proc.stderr.strip()[-2000:]}
    gt = res['measurements'].get('ground_truth_grad', {})
    if 'wall_s' in gt:
        res['targets'] = {'forward_backward_s': TARGET_S, 'peak_gb': TARGET_PEAK_GB,
                          'met_time': gt['wall_s'] <= TARGET_S,
                          'met_memory': gt['peak_rss_gb'] <= TARGET_PEAK_GB}
    res['load_avg_end'] = os.getloadavg()
    return res


def main(argv=None) -> int:
    """Command line entry point."""
    ap = argparse.ArgumentParser(description='design-gradient benchmark')
    ap.add_argument('--json', action='store_true', help='print one JSON object')
    ap.add_argument('--only', nargs='*', choices=MEASUREMENTS, default=None)
    ap.add_argument('--child', choices=MEASUREMENTS, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.child)))
        return 0
    res = run_all(args.only)
    if args.json:
        print(json.dumps(res))
    else:
        for name, m in res['measurements'].items():
            print(f'{name}: ' + ', '.join(f'{k}={v:.3g}' if isinstance(v, float) else f'{k}={v}'
                                         for k, v in m.items()))
    return 0


if __name__ == '__main__':
    sys.exit(main())
