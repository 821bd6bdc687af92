"""Is a study's best design good, or lucky? Its energy again under small perturbations.

A best of 1000 random designs is the extreme of 1000 draws. If the ground truth's energy had a
rough, chaotic part (the 150-frame flow is rough below a design step of 1e-2: docs/grad), part
of that best would be luck that no prior can learn, and a gap between two methods' bests
could be the extreme-value gain of more draws. This script tells good from lucky. For every
goal of a study it takes the best design of each of two labels (``<study>/runs/*.json`` as
``diffdesign study cost-vs-calls`` writes them) and simulates it on the ground truth

* as it is (the ground truth is deterministic: this must equal the recorded best),
* ``--k`` times with the design moved by ``N(0, s^2)`` in the prior's unit coordinates
  (``2 (x - lo) / (hi - lo) - 1``, clipped to the bounds) for each ``s`` of ``--sigmas``,
* ``--k`` times with the same design but the water's initial lattice moved by
  ``U(-a, a)`` lattice spacings per particle and axis (``--lattice a``): the same tool in
  physically the same water, another discretisation of it.

It prints, paired by goal (mean +- standard error), A's figure minus B's for each, and each
label's regression to the mean (perturbed mean minus the recorded best). A gap that survives
the perturbations is a gap in design quality, not in luck.

Usage:
    python bench/best_design_robustness.py docs/figures/contain_32_goals diffusion_ps:random \
        --out docs/figures/contain_32_goals/robustness.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from diffdesign_ros.diffusion.normalize import DesignScaler
from diffdesign_ros.experiments.records import runs_by_label
from diffdesign_ros.experiments.reports import mean_se
from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm_taichi import TaichiMPMSolver
from diffdesign_ros.physics.simulator import GroundTruthSimulator
from diffdesign_ros.physics.tasks import load_task


def jitter_designs(task, design: np.ndarray, sigma: float, k: int,
                   rng: np.random.Generator) -> np.ndarray:
    """``k`` copies ``[k, D]`` of ``design`` ``[D]`` moved by ``N(0, sigma^2)`` in unit coords."""
    scaler = DesignScaler.of(task)
    u = scaler.to_unit(design[None])
    return scaler.from_unit(u + sigma * rng.standard_normal((k, design.size)))  # clipped


def jitter_lattice(task, k: int, amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """``k`` initial fluids ``[k, N, 2]``: the lattice moved by ``U(-a, a)`` spacings each."""
    pos0 = task.initial_positions()
    left, right = task.fluid_boxes[0][:2]
    spacing = (right - left) / task.sim.particles_per_box_side
    moved = pos0[None] + rng.uniform(-amplitude, amplitude, (k,) + pos0.shape) * spacing
    return np.clip(moved, *task.sim.particle_bounds)


def lattice_energy(task, design: np.ndarray, fluids: np.ndarray) -> np.ndarray:
    """Energies ``[k]`` of one design ``[D]`` in each initial fluid of ``fluids`` ``[k, N, 2]``."""
    k, n = fluids.shape[:2]
    designs = np.repeat(task.validate_designs(design[None]), k, axis=0)
    solver = TaichiMPMSolver(task.sim, k, n, task.particle_volume())
    state = solver.init_state(fluids)
    col = solver.colliders(collider_segments(task, designs))
    for _ in range(task.sim.frames):
        solver.advance(state, col, task.sim.substeps_per_frame)
    return energy(task, state.positions())


def evaluate(task, design: np.ndarray, args, rng, sim) -> dict:
    """Return the design's energy as it is, under design jitters and under lattice jitters."""
    out = {'as_is': float(sim.energy(task, design[None])[0])}
    for s in args.sigmas:
        out[f'design {s:g}'] = sim.energy(task, jitter_designs(task, design, s, args.k,
                                                                rng)).tolist()
    out[f'lattice {args.lattice:g}'] = lattice_energy(
        task, design, jitter_lattice(task, args.k, args.lattice, rng)).tolist()
    return out


def report(rows: dict, a: str, b: str) -> str:
    """Markdown table of the paired figures of ``rows`` (goal -> label -> evaluation)."""
    goals = sorted(rows, key=int)
    keys = [k for k in rows[goals[0]][a] if k not in ('recorded', 'as_is')]
    lines = [f'{len(goals)} goals; A = {a}, B = {b}; mean +- standard error, paired by goal', '',
             '| energy of the best design | A minus B | A: minus its record | '
             'B: minus its record | median std over the perturbations (A / B) |',
             '| --- | ---: | ---: | ---: | ---: |']
    rec = {m: np.array([rows[g][m]['recorded'] for g in goals]) for m in (a, b)}
    for key in ['as_is'] + keys:
        val = {m: np.array([np.mean(rows[g][m][key]) for g in goals]) for m in (a, b)}
        std = {m: (np.median([np.std(rows[g][m][key], ddof=1) for g in goals])
                   if key != 'as_is' else 0.0) for m in (a, b)}
        lines.append(f'| {key} | {mean_se(val[a] - val[b])} | {mean_se(val[a] - rec[a])} | '
                     f'{mean_se(val[b] - rec[b])} | {std[a]:.4f} / {std[b]:.4f} |')
    return '\n'.join(lines)


def main(argv=None) -> int:
    """Entry point; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('study', type=Path, help='a study folder with runs/*.json')
    ap.add_argument('pair', help='A:B, two labels of the study')
    ap.add_argument('--variant', default='contain', help='the variant (task) to take')
    ap.add_argument('--k', type=int, default=16, help='perturbed copies a design and kind')
    ap.add_argument('--sigmas', type=float, nargs='+', default=[1e-3, 1e-2],
                    help='design jitters, in unit coordinates')
    ap.add_argument('--lattice', type=float, default=0.05,
                    help='initial-lattice jitter, in lattice spacings')
    ap.add_argument('--out', type=Path, help='JSON of every energy (resumes from it)')
    args = ap.parse_args(argv)
    a, _, b = args.pair.partition(':')
    runs = runs_by_label(args.study, args.variant)
    missing = [m for m in (a, b) if m not in runs]
    if not b or missing:
        ap.error(f'pair must be A:B of labels in {sorted(runs)}; missing {missing}')
    if args.k < 2:
        ap.error('--k must be >= 2')
    goals = sorted(set(runs[a]) & set(runs[b]))
    settings = {'study': str(args.study), 'pair': args.pair, 'variant': args.variant,
                'k': args.k, 'sigmas': args.sigmas, 'lattice': args.lattice}
    rows = {}
    if args.out and args.out.exists():
        stored = json.loads(args.out.read_text())
        if stored['settings'] != settings:
            ap.error(f'{args.out} was made with other settings ({stored["settings"]}): '
                     'remove it or write to another --out')
        rows = stored['goals']
    sim = GroundTruthSimulator()
    for gi in tqdm([g for g in goals if str(g) not in rows], desc='goals', unit='goal'):
        row = {}
        for m in (a, b):
            run = runs[m][gi]
            task = load_task(args.variant, goal=run['goal'] and tuple(run['goal']))
            rng = np.random.default_rng(gi)
            row[m] = {'recorded': run['best'][-1],
                      **evaluate(task, np.asarray(run['best_design'], float), args, rng, sim)}
        rows[str(gi)] = row
        if args.out:
            args.out.write_text(json.dumps({'settings': settings, 'goals': rows},
                                           indent=1) + '\n')
    print(report(rows, a, b))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
