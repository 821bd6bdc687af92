"""Learned rollouts and design gradients: the reverse sweep and retained memory vs before.

The batch of ``diffdesign bench gns`` (Contain, 16 random designs, seed 0, full rollout):
one forward rollout without gradients, then energy and ``d energy / d design``, in three
variants that compute the same numbers:

* ``checkpoint+glibc`` (the reference, the method before the reverse sweep): the gradient by
  ``rollout_tensor(..., checkpoint=True)``, ``torch.utils.checkpoint`` around every learned
  step with its forward pass under autograd; glibc's default allocator settings;
* ``sweep+glibc``: the gradient by ``rollout_final`` (learned/simulator.py), a forward pass
  without autograd that keeps the fluid positions of every step, then a backward sweep from
  the last step to the first that rebuilds one step at a time;
* ``sweep+retained``: the same with freed memory kept for reuse
  (``diffdesign_ros/malloc.py``), as ``LearnedSimulator(retain_memory=True)`` runs (opt-in).

Each measurement runs in a fresh process (allocator settings and resident-memory peaks do
not leak from one to the next), the variants alternate, ``--repeats`` times each, on the
shipped weights or ``--weights``. Reported per variant: forward seconds and minor page
faults, forward + backward seconds and peak RSS increase, and the largest difference of the
energies and gradients against the reference's.

Usage: ``.venv/bin/python bench/gns_backward.py [--repeats 3] [--threads 2] [--weights W]
[--json]`` (about 2 minutes per repeat).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from diffdesign_ros.benchmarks.gns import print_result

METHODS = ('checkpoint+glibc', 'sweep+glibc', 'sweep+retained')


def measure(method: str, weights: str | None, threads: int, out: Path) -> None:
    """Time a forward and a forward + backward of ``method``; save energies and gradients."""
    import resource  # noqa: PLC0415

    import torch  # noqa: PLC0415

    from diffdesign_ros.benchmarks.gns import BATCH, TASK, _PeakRss  # noqa: PLC0415
    from diffdesign_ros.learned.simulator import (  # noqa: PLC0415
        LearnedSimulator,
        rollout_final,
        rollout_tensor,
    )
    from diffdesign_ros.physics.energy import energy  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    torch.set_num_threads(threads)
    sim = LearnedSimulator(weights, retain_memory=method.endswith('retained'))
    task = load_task(TASK)
    designs = torch.as_tensor(task.random_design(BATCH, seed=0), dtype=sim.dtype)
    sim.rollout(task, designs[:2].numpy())  # warm-up
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t0 = time.perf_counter()
    sim.rollout(task, designs.numpy())
    forward_s = time.perf_counter() - t0
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    x = designs.clone().requires_grad_(True)
    with _PeakRss() as mem:
        t0 = time.perf_counter()
        if method.startswith('sweep'):
            final = rollout_final(sim.model, task, x)
        else:
            final, _ = rollout_tensor(sim.model, task, x, checkpoint=True)
        e = energy(task, final)
        (g,) = torch.autograd.grad(e.sum(), x)
        seconds = time.perf_counter() - t0
    np.savez(out, energy=e.detach().double().numpy(), grad=g.double().numpy(),
             seconds=seconds, peak_mb=mem.peak - mem.base, forward_s=forward_s,
             forward_faults=faults)


def main(argv: list[str] | None = None) -> int:
    """Alternate the methods in fresh processes and print the comparison."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--repeats', type=int, default=3, help='measurements per method')
    ap.add_argument('--threads', type=int, default=2, help='torch threads per measurement')
    ap.add_argument('--weights', help='GNS weights file (default: the shipped one)')
    ap.add_argument('--json', action='store_true', help='print one JSON object')
    ap.add_argument('--one', choices=METHODS, help=argparse.SUPPRESS)
    ap.add_argument('--out', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        ap.error('--repeats and --threads must be >= 1')
    if args.one:
        measure(args.one, args.weights, args.threads, Path(args.out))
        return 0
    runs: dict[str, list[dict]] = {m: [] for m in METHODS}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for m in METHODS:
                out = Path(tmp) / f'{m}{r}.npz'
                cmd = [sys.executable, __file__, '--one', m, '--out', str(out),
                       '--threads', str(args.threads)]
                if args.weights:
                    cmd += ['--weights', args.weights]
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                with np.load(out) as z:
                    runs[m].append({k: z[k].copy() for k in z.files})
                print(f'{m:16s} repeat {r + 1}: forward {float(runs[m][-1]["forward_s"]):.1f} s,'
                      f' forward + backward {float(runs[m][-1]["seconds"]):.1f} s',
                      file=sys.stderr)
    ref = runs[METHODS[0]][0]
    scale = float(np.abs(ref['grad']).max())
    res = {'task': 'contain', 'batch': 16, 'threads': args.threads, 'repeats': args.repeats,
           'weights': args.weights or 'shipped'}
    for m in METHODS:
        s = [float(v['seconds']) for v in runs[m]]
        res[m] = {'forward_s': [round(float(v['forward_s']), 2) for v in runs[m]],
                  'forward_minor_faults': [int(v['forward_faults']) for v in runs[m]],
                  'forward_backward_s': [round(v, 2) for v in s],
                  'forward_backward_median_s': round(float(np.median(s)), 2),
                  'peak_rss_delta_mb': [round(float(v['peak_mb'])) for v in runs[m]],
                  'max_energy_diff': max(float(np.abs(v['energy'] - ref['energy']).max())
                                         for v in runs[m]),
                  'max_grad_diff_rel': max(float(np.abs(v['grad'] - ref['grad']).max())
                                           for v in runs[m]) / scale}
    for m in METHODS[1:]:
        res[m]['speedup_vs_reference_median'] = round(res[METHODS[0]]['forward_backward_median_s']
                                                      / res[m]['forward_backward_median_s'], 2)
        res[m]['forward_speedup_vs_reference_median'] = round(
            float(np.median(res[METHODS[0]]['forward_s']) / np.median(res[m]['forward_s'])), 2)
    print_result(res, args.json, width=16)
    return 0


if __name__ == '__main__':
    sys.exit(main())
