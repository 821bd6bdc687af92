"""Learned simulator speed against the ground truth on the same batch (``diffdesign bench gns``).

Contain task, 16 uniform random designs (``task.random_design(16, seed=0)``), full rollout of
150 frames on both simulators:

* ground truth: ``GroundTruthSimulator().rollout`` after a one-frame warm-up (kernel compile);
* learned forward: ``LearnedSimulator.rollout`` (no gradient), best of ``repeats``;
* learned forward + backward: ``LearnedSimulator.energy_and_grad`` (energy and its gradient
  w.r.t. all 16 designs through the whole rollout, by the reverse sweep of
  ``rollout_final``: per-step recomputation, ``bench/gns_backward.py`` compares it with
  ``torch.utils.checkpoint``);
* peak memory: resident set size sampled every 5 ms during forward + backward, minus the RSS
  before it (``peak_rss_delta_mb``), and the process's lifetime peak (``ru_maxrss``);
* FLOPs per learned step: ``torch.utils.flop_counter`` over one full forward rollout (matrix
  products only; gathers, scatters and element-wise ops are not counted), and the achieved
  GFLOP/s of the timed forward rollout.

Usage: ``python -m diffdesign_ros.benchmarks.gns [--json] [--weights W] [--repeats R]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import threading
import time

import numpy as np
import torch

TASK = 'contain'
BATCH = 16
TARGET_FORWARD_S = 10.0
TARGET_BACKWARD_S = 30.0
TARGET_PEAK_GB = 6.0


def _rss_mb() -> float:
    with open('/proc/self/statm', encoding='ascii') as fh:
        return int(fh.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2**20


class _PeakRss:
    """Sample the RSS in a thread while the ``with`` block runs."""

    def __enter__(self):
        self.base = self.peak = _rss_mb()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, _rss_mb())

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss_mb())


def run(weights: str | None = None, repeats: int = 2, threads: int | None = None) -> dict:
    """Measure and return the figures as a dict.

    ``threads``: torch threads; None keeps torch's default (one per core), which is what the
    simulator node's learned backend runs with.
    """
    from torch.utils.flop_counter import FlopCounterMode  # noqa: PLC0415

    from diffdesign_ros.learned.simulator import LearnedSimulator, rollout_tensor  # noqa: PLC0415
    from diffdesign_ros.physics.energy import energy  # noqa: PLC0415
    from diffdesign_ros.physics.mpm_taichi import stdout_to_stderr  # noqa: PLC0415
    from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    if threads is not None:
        torch.set_num_threads(threads)
    threads = torch.get_num_threads()
    task = load_task(TASK)
    designs = task.random_design(BATCH, seed=0)
    with stdout_to_stderr():
        gt = GroundTruthSimulator()
        gt.rollout(task, designs, frames=1)
        t0 = time.perf_counter()
        gt_roll = gt.rollout(task, designs)
        gt_s = time.perf_counter() - t0
    sim = LearnedSimulator(weights)
    cfg = sim.config
    steps = task.sim.frames // cfg.frame_stride
    sim.rollout(task, designs[:2])  # warm-up
    fwd = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        roll = sim.rollout(task, designs)
        fwd.append(time.perf_counter() - t0)
    with _PeakRss() as mem:
        t0 = time.perf_counter()
        e, g = sim.energy_and_grad(task, designs)
        bwd_s = time.perf_counter() - t0
    x = torch.as_tensor(designs, dtype=sim.dtype)
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        rollout_tensor(sim.model, task, x)
    flops_step = fc.get_total_flops() / steps
    fwd_s = min(fwd)
    e_gt = energy(task, gt_roll.final_positions)
    e_l = energy(task, roll.final_positions)
    peak_delta = mem.peak - mem.base
    return {
        'task': TASK, 'batch': BATCH, 'frames': task.sim.frames, 'threads': threads,
        'config': cfg.to_dict(), 'learned_steps': steps,
        'ground_truth_rollout_s': round(gt_s, 3),
        'learned_forward_s': round(fwd_s, 3), 'learned_forward_runs_s': [round(v, 3) for v in fwd],
        'learned_forward_ms_per_step': round(fwd_s / steps * 1e3, 2),
        'learned_forward_backward_s': round(bwd_s, 3),
        'forward_speedup_vs_ground_truth': round(gt_s / fwd_s, 3),
        'peak_rss_delta_mb': round(peak_delta, 1),
        'ru_maxrss_mb': round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        'mflop_per_step': round(flops_step / 1e6, 2),
        'achieved_gflop_s': round(flops_step * steps / fwd_s / 1e9, 3),
        'grad_finite': bool(np.isfinite(g).all()),
        'energy_mae_vs_ground_truth': float(np.abs(e_l - e_gt).mean()),
        'energy_bwd_matches_fwd': bool(np.allclose(e, e_l, atol=1e-5)),
        'targets': {'forward_s<=10': fwd_s <= TARGET_FORWARD_S,
                    'forward_backward_s<=30': bwd_s <= TARGET_BACKWARD_S,
                    'peak_gb<=6': peak_delta / 1024 <= TARGET_PEAK_GB},
        'loadavg': round(os.getloadavg()[0], 2),
    }


def print_result(res: dict, as_json: bool, width: int = 34) -> None:
    """Print a benchmark's figures: one JSON object, or one ``key value`` line per figure."""
    if as_json:
        print(json.dumps(res))
        return
    for k, v in res.items():
        print(f'{k:{width}s} {v}')


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: print the figures (one JSON object with ``--json``)."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--json', action='store_true')
    ap.add_argument('--weights')
    ap.add_argument('--repeats', type=int, default=2)
    ap.add_argument('--threads', type=int,
                    help="torch threads (default: torch's, one per core, as the nodes run)")
    args = ap.parse_args(argv)
    print_result(run(args.weights, args.repeats, args.threads), args.json)
    return 0


if __name__ == '__main__':
    sys.exit(main())
