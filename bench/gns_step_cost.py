"""Cost of one learned GNS step against message-passing steps M and radius R.

Takes ground-truth states of 16 random Contain designs (seed 0) at a few frames, builds an
untrained GNS of each size (the cost of a step does not depend on the weights, only on the
state's edges) and times ``GNS.step`` and the radius query alone, best-effort medians of 5
after 2 warm-up calls, on ``--threads`` torch threads.

Usage: ``.venv/bin/python bench/gns_step_cost.py [--threads 1] [--sizes 2:0.015 3:0.02]
[--json]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from diffdesign_ros.learned.model import GNS, GNSConfig
from diffdesign_ros.learned.simulator import scene_geometry, walls
from diffdesign_ros.physics.simulator import GroundTruthSimulator
from diffdesign_ros.physics.tasks import load_task

FRAMES = (10, 40, 100)
SIZES = ('2:0.015', '3:0.02', '4:0.02', '6:0.015', '3:0.03')


def _median_ms(fn, reps: int = 5) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def main() -> None:
    """Print one row per model size: edges, graph and step time at each frame."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--sizes', nargs='+', default=list(SIZES), metavar='M:R')
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    task = load_task('contain')
    designs = task.random_design(16, seed=0)
    frames = GroundTruthSimulator().rollout(task, designs, return_frames=True).frames
    rows = []
    for size in args.sizes:
        m_steps, radius = size.split(':')
        model = GNS(GNSConfig(mp_steps=int(m_steps), radius=float(radius))).eval()
        x = torch.as_tensor(designs, dtype=torch.float32)
        kin, kin_type, segs = scene_geometry(task, x, model.cfg.kinematic_spacing)
        row = {'M': int(m_steps), 'R': float(radius), 'frames': {}}
        for f in FRAMES:
            hist = torch.as_tensor(frames[f - 3:f + 1]).permute(1, 2, 0, 3).float()

            def step(hist=hist, kin=kin, kin_type=kin_type, segs=segs, model=model):
                return model.step(hist, kin, kin_type, segs, walls(task), task.sim.tool_radius)

            with torch.no_grad():
                step()
                step()
                n_edges = int(model.graph(hist, kin)[0].numel())
                graph_ms = _median_ms(lambda hist=hist, kin=kin, model=model:
                                      model.graph(hist, kin))
                step_ms = _median_ms(step)
            row['frames'][f] = {'edges': n_edges, 'graph_ms': round(graph_ms, 1),
                                'step_ms': round(step_ms, 1)}
        rows.append(row)
    if args.json:
        print(json.dumps({'threads': args.threads, 'rows': rows}))
        return
    print('| M | R | M x R | ' + ' | '.join(f'edges / graph ms / step ms (frame {f})'
                                           for f in FRAMES) + ' |')
    print('| ---: | ---: | ---: |' + ' ---: |' * len(FRAMES))
    for r in rows:
        cells = [f'{c["edges"] // 1000}k / {c["graph_ms"]} / {c["step_ms"]}'
                 for c in r['frames'].values()]
        print(f'| {r["M"]} | {r["R"]} | {r["M"] * r["R"]:.2f} | ' + ' | '.join(cells) + ' |')


if __name__ == '__main__':
    main()
