"""``diffdesign``: offline commands of diffdesign_ros (no ROS needed).

Examples::

    diffdesign tasks
    diffdesign simulate --task contain --design flat --gif out/contain.gif
    diffdesign simulate --task contain_shift --design random --seed 3 --png out/c.png
    diffdesign simulate --task ramp --design my_design.npy --gif out/ramp.gif
    diffdesign bench sim --json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _load_design_file(path: Path) -> np.ndarray:
    """Read designs from ``.npy`` or a text/JSON file of numbers, as ``[B, D]``."""
    if not path.is_file():
        raise ValueError(f'design file not found: {path}')
    if path.suffix == '.npy':
        arr = np.load(path, allow_pickle=False)
    elif path.suffix == '.json':
        arr = np.asarray(json.loads(path.read_text()), dtype=np.float64)
    else:
        arr = np.loadtxt(path, dtype=np.float64, ndmin=1)
    arr = np.asarray(arr, dtype=np.float64)
    return arr[None] if arr.ndim == 1 else arr


def _designs(task, spec: str, seed: int, batch: int) -> np.ndarray:
    if spec == 'flat':
        return task.flat_design(batch)
    if spec == 'random':
        return task.random_design(batch, seed=seed)
    return _load_design_file(Path(spec))


def cmd_tasks(args: argparse.Namespace) -> int:
    """List the task table."""
    from diffdesign_ros.physics.tasks import available_tasks, load_task  # noqa: PLC0415

    for name in available_tasks():
        t = load_task(name)
        goal = f'  goal c={t.goal} range={t.goal_range}' if t.goal is not None else ''
        print(f'{name:14s} D={t.design_dim:2d}  particles={len(t.initial_positions())}  '
              f'{t.description}{goal}')
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    """Roll designs out on the ground-truth simulator, print energies, write pictures."""
    from diffdesign_ros.physics.energy import energy  # noqa: PLC0415
    from diffdesign_ros.physics.render import save_gif, save_png  # noqa: PLC0415
    from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    task = load_task(args.task, goal=tuple(args.goal) if args.goal else None)
    designs = task.validate_designs(_designs(task, args.design, args.seed, args.batch))
    if not 0 <= args.index < len(designs):
        raise ValueError(f'--index {args.index} out of range for {len(designs)} design(s)')
    want_frames = args.gif is not None
    sim = GroundTruthSimulator()
    roll = sim.rollout(task, designs, return_frames=want_frames, progress=not args.quiet)
    e = energy(task, roll.final_positions)
    for b, val in enumerate(e):
        print(f'design {b}: energy {val:.5f}')
    title = f'{task.name} E={e[args.index]:.3f}'
    if args.png:
        print('wrote', save_png(args.png, task, roll.final_positions[args.index],
                                roll.segments[args.index], roll.n_tool_segments, title))
    if args.gif:
        print('wrote', save_gif(args.gif, task, roll.frames[:, args.index],
                                roll.segments[args.index], roll.n_tool_segments,
                                stride=args.stride, title=task.name))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out, designs=designs, energies=e,
                            final_positions=roll.final_positions, segments=roll.segments)
        print('wrote', out)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Run a benchmark."""
    if args.what == 'sim':
        from diffdesign_ros.benchmarks.sim import main as bench_sim  # noqa: PLC0415

        return bench_sim(['--json'] if args.json else [])
    raise ValueError(f'unknown benchmark {args.what!r}')


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of ``diffdesign``."""
    parser = argparse.ArgumentParser(
        prog='diffdesign', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split('\n\n', 1)[1])
    sub = parser.add_subparsers(dest='command', required=True)

    p = sub.add_parser('tasks', help='list the tasks of the task table')
    p.set_defaults(func=cmd_tasks)

    p = sub.add_parser('simulate', help='roll designs out on the ground-truth MPM simulator',
                       description='Roll designs out on the ground-truth MLS-MPM water '
                       'simulator (150 frames), print each energy (the paper\'s RBF cost, '
                       'in [-1, 0], lower is better) and optionally write pictures.')
    p.add_argument('--task', required=True, help='task name (see `diffdesign tasks`)')
    p.add_argument('--goal', type=float, nargs=2, metavar=('X', 'Y'),
                   help='goal c of tasks that have one (Contain), centre of the reward box')
    p.add_argument('--design', default='flat',
                   help="'flat' (flat tool below the fluid), 'random' (uniform within the "
                   "bounds), or a file: .npy, .json or text with D or B x D numbers")
    p.add_argument('--seed', type=int, default=0, help='seed of --design random')
    p.add_argument('--batch', type=int, default=1, help='number of flat/random designs')
    p.add_argument('--index', type=int, default=0, help='which design the pictures show')
    p.add_argument('--gif', help='write the rollout of design --index as an animated GIF')
    p.add_argument('--stride', type=int, default=2, help='GIF frame stride (default 2)')
    p.add_argument('--png', help='write the final state of design --index as a PNG')
    p.add_argument('--out', help='write designs, energies and final positions to a .npz')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser('bench', help='benchmarks (see BENCHMARKS.md)')
    p.add_argument('what', choices=['sim'], help='sim: ground-truth simulator vs NumPy')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``diffdesign`` command."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f'diffdesign: error: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
