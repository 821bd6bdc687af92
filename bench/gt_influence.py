"""How far one particle's state reaches in one frame of the ground-truth MLS-MPM water.

A learned step of the GNS sees ``M x R`` around each particle (message-passing steps times the
connectivity radius). This script measures the range the model would need: it takes
ground-truth states of held-out designs at a few frames (free fall, impact, spreading, late),
nudges the velocity of one probe particle by ``--dv`` (units/s) and advances every nudged copy
one frame (``frame_stride`` frames with ``--frames``) with the NumPy reference solver, which is
bit-identical to the shipped engines. The change of every other particle's position, against
its distance from the probe, gives the influence range: the radius that holds 90 % and 99 % of
the summed response, and the furthest particle that moved by more than 1 % of the probe's own
change.

Usage: ``.venv/bin/python bench/gt_influence.py [--task contain] [--designs 4] [--probes 8]
[--json]``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm_common import MPMState
from diffdesign_ros.physics.mpm_numpy import NumpyMPMSolver
from diffdesign_ros.physics.tasks import load_task

PHASES = {'free fall': 6, 'impact': 18, 'spreading': 40, 'late': 100}


def _copy(state: MPMState, reps: int) -> MPMState:
    """``reps`` copies of scene 0 of ``state`` as a new batch."""
    def rep(a):
        return np.repeat(a[:1], reps, axis=0).copy()
    return MPMState(x=rep(state.x), v=rep(state.v), C=rep(state.C), J=rep(state.J))


def influence(task, design: np.ndarray, frame: int, probes: int, dv: float, frames: int,
              rng: np.random.Generator) -> dict:
    """Influence radii of ``probes`` random particles at ``frame`` of one design's rollout."""
    sim = task.sim
    pos0 = task.initial_positions()
    n = pos0.shape[0]
    seg = collider_segments(task, design[None])
    one = NumpyMPMSolver(sim, 1, n, task.particle_volume())
    state = one.init_state(pos0)
    col1 = one.colliders(seg)
    one.advance(state, col1, sim.substeps_per_frame * frame)
    batch = NumpyMPMSolver(sim, probes + 1, n, task.particle_volume())
    nudged = _copy(state, probes + 1)
    ids = rng.choice(n, probes, replace=False)
    angle = rng.uniform(0, 2 * np.pi, probes)
    for i, (p, a) in enumerate(zip(ids, angle, strict=True)):
        nudged.v[i + 1, p] += np.float32(dv) * np.array([np.cos(a), np.sin(a)], np.float32)
    col = batch.colliders(np.repeat(seg, probes + 1, axis=0))
    batch.advance(nudged, col, sim.substeps_per_frame * frames)
    base = nudged.x[0].astype(np.float64)
    r90, r99, r1 = [], [], []
    for i, p in enumerate(ids):
        dx = np.linalg.norm(nudged.x[i + 1].astype(np.float64) - base, axis=-1)  # [N]
        dist = np.linalg.norm(state.x[0].astype(np.float64) - state.x[0, p], axis=-1)
        order = np.argsort(dist)
        cum = np.cumsum(dx[order]) / max(dx.sum(), 1e-30)
        r90.append(dist[order][np.searchsorted(cum, 0.9)])
        r99.append(dist[order][min(np.searchsorted(cum, 0.99), n - 1)])
        moved = dx > 0.01 * dx[p]
        r1.append(dist[moved].max() if moved.any() else 0.0)
    return {'r90': r90, 'r99': r99, 'r1pct': r1}


def main() -> None:
    """Print the influence radii by phase (median over probes and designs)."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--task', default='contain')
    ap.add_argument('--designs', type=int, default=4, help='held-out random designs')
    ap.add_argument('--probes', type=int, default=8, help='nudged particles per state')
    ap.add_argument('--dv', type=float, default=1e-2, help='velocity nudge, units/s')
    ap.add_argument('--frames', type=int, default=1, help='frames advanced after the nudge')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args()
    task = load_task(args.task)
    rng = np.random.default_rng(args.seed)
    designs = task.random_design(args.designs, seed=1235237)
    out = {}
    for phase, frame in PHASES.items():
        acc = {'r90': [], 'r99': [], 'r1pct': []}
        for d in designs:
            for k, v in influence(task, d, frame, args.probes, args.dv, args.frames,
                                  rng).items():
                acc[k] += v
        out[phase] = {'frame': frame, **{k: float(np.median(v)) for k, v in acc.items()}}
    if args.json:
        print(json.dumps({'task': args.task, 'frames': args.frames, 'phases': out}))
        return
    print(f'{args.task}: one particle nudged by {args.dv} units/s, response after '
          f'{args.frames} frame(s); median over {args.designs} designs x {args.probes} probes')
    print('| phase (frame) | radius of 90 % | radius of 99 % | furthest > 1 % |')
    print('| --- | ---: | ---: | ---: |')
    for phase, r in out.items():
        print(f'| {phase} ({r["frame"]}) | {r["r90"]:.3f} | {r["r99"]:.3f} | '
              f'{r["r1pct"]:.3f} |')


if __name__ == '__main__':
    main()
