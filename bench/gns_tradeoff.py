"""Cost side of the GNS size trade-off: one learned step on ground-truth states, per config.

For each candidate config (latent size, message-passing steps M, radius R, frame stride k),
times the forward pass of one learned step for 16 Contain scenes taken from held-out
ground-truth rollouts (so the cost does not depend on how well a model is trained), counts its
matrix FLOPs (``torch.utils.flop_counter``) and the edges, and extrapolates to the full
150-frame rollout (``150 / k`` steps). Accuracy of each config after the same training wall
time is in docs/decisions/gns-model-size.md (sweep with ``diffdesign train gns --minutes 5``).

Usage: ``.venv/bin/python bench/gns_tradeoff.py [--json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from diffdesign_ros.learned.dataset import load_split
from diffdesign_ros.learned.graph import radius_graph
from diffdesign_ros.learned.model import GNS, GNSConfig
from diffdesign_ros.learned.simulator import scene_geometry, walls

CONFIGS = [  # (latent, M, R, k)
    (16, 2, 0.015, 2), (32, 2, 0.015, 2), (16, 2, 0.015, 1), (32, 3, 0.02, 2),
    (128, 10, 0.02, 2),  # the "naive" GNS size (as in GNS), for scale
]


def measure(latent, mp, radius, stride, data, repeats=3) -> dict:
    """Forward cost of one learned step averaged over three phases of the rollout."""
    cfg = GNSConfig(latent=latent, mp_steps=mp, radius=radius, frame_stride=stride)
    m = GNS(cfg).eval()
    task = data.task
    x = torch.as_tensor(data.designs[:16], dtype=torch.float32)
    kin, kt, segs = scene_geometry(task, x, cfg.kinematic_spacing)
    f = torch.as_tensor(data.frames[:16])
    times, flops, edges = [], [], []
    for t in (20, 60, 140):
        idx = [max(t - stride * j, 0) for j in range(cfg.history, -1, -1)]
        hist = f[:, idx].permute(0, 2, 1, 3).contiguous()
        with torch.no_grad():
            m(hist, kin, kt, segs, walls(task))
            best = float('inf')
            for _ in range(repeats):
                t0 = time.perf_counter()
                m(hist, kin, kt, segs, walls(task))
                best = min(best, time.perf_counter() - t0)
            with FlopCounterMode(display=False) as fc:
                m(hist, kin, kt, segs, walls(task))
        times.append(best)
        flops.append(fc.get_total_flops())
        edges.append(len(radius_graph(torch.cat([hist[:, :, -1], kin], 1), radius, 256)[0]))
    ms = sum(times) / len(times) * 1e3
    mflop = sum(flops) / len(flops) / 1e6
    steps = task.sim.frames // stride
    return {'latent': latent, 'mp_steps': mp, 'radius': radius, 'frame_stride': stride,
            'edges': int(sum(edges) / len(edges)), 'ms_per_step_b16': round(ms, 1),
            'mflop_per_step': round(mflop, 1), 'gflop_s': round(mflop / ms, 2),
            'rollout_s_b16': round(ms * steps / 1e3, 2)}


def main() -> None:
    """Print one row per config."""
    ap = argparse.ArgumentParser()
    ap.add_argument('--json', action='store_true')
    ap.add_argument('--data-dir', default='out/gns_data')
    ap.add_argument('--threads', type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = load_split(args.data_dir, 'contain', 'heldout')
    rows = [measure(*c, data, repeats=1 if c[0] > 64 else 3) for c in CONFIGS]
    rows.append({'loadavg': round(os.getloadavg()[0], 2)})
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            print(r)


if __name__ == '__main__':
    main()
