"""Soak the ground-truth simulator with repeated rollouts and report the process's memory.

Rolls out batches the way the evaluator sends them to the simulator node (random designs of
a task within its bounds, a new goal c for every batch, the batch sizes cycling through
``--batches``, e.g. ``16,7`` for a CEM run whose last batch is smaller), optionally asking
for every frame (as the node does while it publishes states), and computes the energies as
the node does. Every ``--every`` rollouts it prints one JSON line: resident set size (from
``/proc/self/statm``), what glibc's malloc has handed out and keeps free (``mallinfo2``)
and, with ``--tracemalloc``, the Python-heap bytes traced; at the end a summary with the
growth per rollout after the warm-up and, with ``--tracemalloc``, the allocation sites that
grew most. RSS that grows while malloc's bytes in use and the Python heap stay flat is memory
malloc keeps free, not a leak. (``--tracemalloc`` costs memory itself: read RSS without it.)

Usage::

    taskset -c 1 python bench/memory_soak.py [--rollouts 200] [--every 20] [--warmup 10]
        [--task contain] [--batches 16] [--frames 150] [--return-frames]
        [--engine taichi] [--tracemalloc] [--top 10]

Only the ground truth's process is measured (no DDS); the simulator runs on one thread.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys
import tracemalloc
from dataclasses import replace

import numpy as np

from diffdesign_ros.physics.mpm_taichi import stdout_to_stderr

PAGE = os.sysconf('SC_PAGE_SIZE')


def rss_mb() -> float:
    """Resident set size of this process [MB], from ``/proc/self/statm``."""
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * PAGE / 1e6


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        'arena', 'ordblks', 'smblks', 'hblks', 'hblkhd', 'usmblks', 'fsmblks', 'uordblks',
        'fordblks', 'keepcost')]


def malloc_mb() -> tuple[float, float] | None:
    """Bytes glibc's malloc has handed out and holds free [MB] (``mallinfo2``), or None.

    In use is ``uordblks + hblkhd`` (heap chunks in use plus mmapped chunks); free is
    ``fordblks``: memory malloc keeps for reuse, which counts in the RSS without being held
    by anyone (fragmentation, an untrimmed heap top).
    """
    try:
        fn = ctypes.CDLL(None).mallinfo2
    except (AttributeError, OSError):
        return None
    fn.restype = _MallInfo2
    info = fn()
    return (info.uordblks + info.hblkhd) / 1e6, info.fordblks / 1e6


def make_batch(task, rng: np.random.Generator, batch: int):
    """Return the task with a random goal c in its ``goal_range`` and random designs."""
    if task.goal is not None and task.goal_range is not None:
        (xl, xh), (yl, yh) = task.goal_range
        task = task.with_goal((rng.uniform(xl, xh), rng.uniform(yl, yh)))
    designs = rng.uniform(task.lower, task.upper, size=(batch, task.design_dim))
    return task, designs


def main(argv: list[str] | None = None) -> int:
    """Run the soak; print JSON lines to stdout."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--rollouts', type=int, default=200)
    ap.add_argument('--every', type=int, default=20, help='print a sample every n rollouts')
    ap.add_argument('--warmup', type=int, default=10, help='rollouts before the baseline')
    ap.add_argument('--task', default='contain')
    ap.add_argument('--batches', default='16', help='batch sizes, cycled (e.g. 16,7)')
    ap.add_argument('--frames', type=int, default=None, help='frames (default: the task)')
    ap.add_argument('--return-frames', action='store_true')
    ap.add_argument('--engine', default='taichi', choices=('taichi', 'warp'))
    ap.add_argument('--tracemalloc', action='store_true', help='trace the Python heap')
    ap.add_argument('--top', type=int, default=10, help='allocation sites in the summary')
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args(argv)

    from diffdesign_ros.backends import make_simulator  # noqa: PLC0415
    from diffdesign_ros.physics.energy import energy  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    base = load_task(args.task)
    if args.frames is not None:
        base = replace(base, sim=replace(base.sim, frames=args.frames))
    batches = [int(b) for b in args.batches.split(',')]
    rng = np.random.default_rng(args.seed)
    with stdout_to_stderr():
        sim = make_simulator('ground_truth', engine=args.engine)

    def one(i: int) -> None:
        task, designs = make_batch(base, rng, batches[i % len(batches)])
        with stdout_to_stderr():
            roll = sim.rollout(task, designs, return_frames=args.return_frames)
        energy(task, roll.final_positions)

    for i in range(args.warmup):
        one(i)
    if args.tracemalloc:
        tracemalloc.start(25)
        snap0 = tracemalloc.take_snapshot()
    rss0 = rss_mb()
    samples = []
    for i in range(args.rollouts):
        one(args.warmup + i)
        if (i + 1) % args.every == 0 or i + 1 == args.rollouts:
            row = {'rollouts': i + 1, 'rss_mb': round(rss_mb(), 2)}
            heap = malloc_mb()
            if heap is not None:
                row['malloc_used_mb'], row['malloc_free_mb'] = (round(v, 2) for v in heap)
            if args.tracemalloc:
                row['py_heap_mb'] = round(tracemalloc.get_traced_memory()[0] / 1e6, 3)
            samples.append(row)
            print(json.dumps(row), flush=True)
    summary = {'task': args.task, 'engine': args.engine, 'batches': batches,
               'frames': base.sim.frames, 'return_frames': args.return_frames,
               'warmup': args.warmup, 'rollouts': args.rollouts,
               'rss_start_mb': round(rss0, 2), 'rss_end_mb': samples[-1]['rss_mb'],
               'rss_kb_per_rollout': round((samples[-1]['rss_mb'] - rss0) * 1e3
                                           / args.rollouts, 2)}
    if args.tracemalloc:
        stats = tracemalloc.take_snapshot().compare_to(snap0, 'traceback')
        summary['py_heap_kb_per_rollout'] = round(
            sum(s.size_diff for s in stats) / 1e3 / args.rollouts, 2)
        summary['top'] = [{'kb': round(s.size_diff / 1e3, 1), 'count': s.count_diff,
                           'where': [f'{fr.filename}:{fr.lineno}' for fr in s.traceback[-4:]]}
                          for s in stats[:args.top]]
    print(json.dumps({'summary': summary}), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
