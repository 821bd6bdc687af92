"""Argparse wiring of the GNS commands: ``data gns``, ``train gns``, ``eval gns``, ``bench gns``.

Kept out of :mod:`diffdesign_ros.cli` so that the CLI only adds these parsers; nothing heavy is
imported until a command runs.
"""

from __future__ import annotations

import argparse
import json


def cmd_data(args: argparse.Namespace) -> int:
    """Generate the GNS training and held-out data from the ground truth."""
    from diffdesign_ros.learned.dataset import DatasetConfig, generate  # noqa: PLC0415

    cfg = DatasetConfig(out_dir=args.out, tasks=tuple(args.tasks or ()),
                        n_random_train=args.n_random, n_structured=args.n_structured,
                        n_heldout=args.n_heldout, seed=args.seed)
    generate(cfg, progress=not args.quiet)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Train the GNS (or resume) and write the weights file."""
    from diffdesign_ros.learned.train import config_from_args, train  # noqa: PLC0415

    kw = dict(latent=args.latent, mp_steps=args.mp_steps, radius=args.radius,
              collider_radius=args.collider_radius,
              frame_stride=args.frame_stride, history=args.history,
              noise_std=args.noise_std, data_dir=args.data_dir, run_dir=args.run_dir,
              tasks=tuple(args.tasks or ()), steps=args.steps, minutes=args.minutes,
              stop_at=args.stop_at,
              batch=args.batch, lr=args.lr, lr_final=args.lr_final, seed=args.seed,
              threads=args.threads, resume=args.resume, pushforward=args.pushforward,
              unroll=args.unroll, val_dir=args.val_dir or '', val_every=args.val_every,
              val_designs=args.val_designs, val_metric=args.val_metric,
              val_window_starts=tuple(args.val_window_starts),
              val_window_frames=args.val_window_frames,
              weight_ema=args.weight_ema, rollout_share=args.rollout_loss,
              rollout_steps=args.rollout_steps, rollout_start_max=args.rollout_start_max,
              rollout_mmd=args.rollout_mmd, density_limit=args.density_limit,
              density_iters=args.density_iters, init_from=args.init_from or '',
              grow_init=args.grow_init, grid_res=args.grid_res,
              grid_layers=args.grid_layers, grid_channels=args.grid_channels,
              grid_passes=args.grid_passes)
    if args.weights:
        kw['weights'] = args.weights
    meta = train(config_from_args(**kw), progress=not args.quiet)
    print(json.dumps(meta))
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate the GNS on held-out designs, per task."""
    from diffdesign_ros.learned.evaluate import evaluate  # noqa: PLC0415
    from diffdesign_ros.physics.tasks import available_tasks  # noqa: PLC0415

    res = evaluate(args.weights, args.data_dir, tuple(args.tasks or available_tasks()),
                   n=args.n, gif_dir=args.gif_dir, threads=args.threads,
                   floor_eps=args.floor_eps or None, density_limit=args.density_limit,
                   split=args.split)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f'weights {res["weights"]}  config {res["config"]}')
    print(f'{"task":14s} {"1-step MSE":>11s} {"rollout err":>11s} {"final err":>9s} '
          f'{"chamfer":>8s} {"|dE|":>7s} {"spearman":>8s} | ground truth floor: '
          f'{"final err":>9s} {"chamfer":>8s} {"spearman":>8s}')
    for r in res['tasks']:
        floor = (f'{r["gt_floor_final_pos_err"]:9.4f} {r["gt_floor_final_chamfer"]:8.4f} '
                 f'{r["gt_floor_spearman"]:8.3f}' if 'gt_floor_eps' in r else '-')
        print(f'{r["task"]:14s} {r["one_step_mse"]:11.3e} {r["rollout_pos_err"]:11.4f} '
              f'{r["final_pos_err"]:9.4f} {r["final_chamfer"]:8.4f} {r["energy_mae"]:7.4f} '
              f'{r["spearman"]:8.3f} | {"":19s}{floor}'
              + (f'  {r["gif"]}' if 'gif' in r else ''))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Benchmark the GNS against the ground truth on one batch (see benchmarks/gns.py)."""
    from diffdesign_ros.benchmarks.gns import main as bench_main  # noqa: PLC0415

    argv = ['--json'] if args.json else []
    if getattr(args, 'weights', None):
        argv += ['--weights', args.weights]
    if getattr(args, 'threads', None):
        argv += ['--threads', str(args.threads)]
    return bench_main(argv)


def add_parsers(sub) -> None:
    """Add ``data``, ``train`` and ``eval`` (target ``gns``; ``train prior`` too) to ``sub``."""
    p = sub.add_parser('data', help='generate training data (gns: ground-truth rollouts)')
    p.add_argument('what', choices=['gns'])
    p.add_argument('--out', default='out/gns_data', help='output folder (default out/gns_data)')
    p.add_argument('--tasks', nargs='*', help='tasks (default: all)')
    p.add_argument('--n-random', type=int, default=96, help='random training designs per task')
    p.add_argument('--n-structured', type=int, default=24,
                   help='structured training designs per task (flat, cups, ramps, shifts)')
    p.add_argument('--n-heldout', type=int, default=64, help='held-out random designs per task')
    p.add_argument('--seed', type=int, default=1234)
    p.add_argument('--quiet', action='store_true')
    p.set_defaults(func=cmd_data)

    train = sub.add_parser('train', help='train a model (gns: the learned simulator; prior: '
                           'the diffusion prior)')
    tsub = train.add_subparsers(dest='what', required=True)
    p = tsub.add_parser('gns', help='train the learned simulator')
    p.add_argument('--data-dir', default='out/gns_data')
    p.add_argument('--run-dir', default='out/gns_train', help='checkpoint folder')
    p.add_argument('--weights', help='output weights file (default: the shipped file)')
    p.add_argument('--tasks', nargs='*', help='tasks (default: all)')
    p.add_argument('--latent', type=int, default=32)
    p.add_argument('--mp-steps', type=int, default=2)
    p.add_argument('--radius', type=float, default=0.015, help='graph connectivity radius')
    p.add_argument('--collider-radius', type=float, default=0.04,
                   help='range of the wall and collider node features')
    p.add_argument('--frame-stride', type=int, default=1, help='ground-truth frames a step')
    p.add_argument('--grid-res', type=int, default=0,
                   help='coarse-grid branch: cells per side over the walls (0 = off; with '
                   '--init-from a file without one, it starts as the identity)')
    p.add_argument('--grid-layers', type=int, default=3, help='3 x 3 convolutions of the grid')
    p.add_argument('--grid-channels', type=int, default=16, help='channels of the grid')
    p.add_argument('--grid-passes', type=int, default=1,
                   help='a grid branch (own weights) after each of the first this many '
                   'message-passing steps; passes added by --init-from start as the identity')
    p.add_argument('--history', type=int, default=3, help='past velocities in the features')
    p.add_argument('--noise-std', type=float, default=3e-4,
                   help='training noise: std of the random walk on the fluid history\'s last '
                   'position (GNS); may differ from an --init-from file\'s, whose '
                   'normalisation statistics are kept')
    p.add_argument('--steps', type=int, default=80000)
    p.add_argument('--minutes', type=float, default=0.0, help='wall-time limit (0: none)')
    p.add_argument('--stop-at', type=int, default=0, metavar='STEP',
                   help='stop at this step, on the schedule of --steps (0: none); replays a '
                   'run that --minutes stopped')
    p.add_argument('--batch', type=int, default=4)
    p.add_argument('--lr', type=float, default=1e-3)
    p.add_argument('--lr-final', type=float, default=1e-4)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--threads', type=int, default=1,
                   help='torch threads (default 1: 2 threads ran 5x slower on a busy 2-core box)')
    p.add_argument('--resume', action='store_true', help='continue from the checkpoint')
    p.add_argument('--init-from', metavar='WEIGHTS',
                   help='start a new run (fresh optimiser, this --steps/--lr schedule) from a '
                   'weights file instead of a random model: fine-tuning; the model options '
                   'must match the file\'s, except a larger --mp-steps (the extra steps start as '
                   'the identity) and --density-limit')
    p.add_argument('--grow-init', choices=['identity', 'stack'], default='identity',
                   help='with --init-from and a larger --mp-steps: the extra steps start as the '
                   'identity (the same function; their gains start at 0, so they grow slowly) '
                   'or as copies of the file\'s steps (stack: the processor runs '
                   'twice)')
    p.add_argument('--pushforward', type=float, default=0.0,
                   help='share of steps trained on the model\'s own 1..--unroll step rollout '
                   '(pushforward trick; 0: noise injection only)')
    p.add_argument('--unroll', type=int, default=3, help='longest pushforward rollout')
    p.add_argument('--rollout-loss', type=float, default=0.0, metavar='SHARE',
                   help='share of steps trained through a --rollout-steps learned rollout, '
                   'with gradients through every step, on the positions of each step (0: off)')
    p.add_argument('--rollout-steps', type=int, default=4, help='length of those rollouts')
    p.add_argument('--rollout-start-max', type=int, default=0, metavar='FRAME',
                   help='those rollouts start no later than this frame (0: anywhere; e.g. 30 '
                   'trains through the impact on the tool)')
    p.add_argument('--rollout-mmd', type=float, default=0.0, metavar='WEIGHT',
                   help='add this weight times a set distance to those rollouts\' loss: the '
                   'squared MMD of the learned and true water under the task\'s energy '
                   'kernel, which bounds the energy error for any goal and does not ask '
                   'which particle is where (0: off)')
    p.add_argument('--density-limit', type=float, default=0.0,
                   help='bound on the fluid kernel density, enforced after every learned step '
                   '(the ground truth stays below 20; 0: off); stored in the weights, and may '
                   'change on --resume')
    p.add_argument('--density-iters', type=int, default=3,
                   help='projection iterations per step of --density-limit')
    p.add_argument('--val-dir', help='data of other designs (`data gns --seed S --out DIR`): '
                   'every --val-every steps its first --val-designs held-out designs per task '
                   'are rolled out, and the weights file gets the best state by --val-metric '
                   'instead of the last state')
    p.add_argument('--val-every', type=int, default=5000, help='steps between validations')
    p.add_argument('--val-designs', type=int, default=8, help='validation designs per task')
    p.add_argument('--val-metric', choices=['chamfer', 'spearman', 'window'], default='chamfer',
                   help='select by the mean final Chamfer distance (default), by 1 - the '
                   'Spearman correlation of learned and true energies (use >= 16 designs), or '
                   'by the mean particle error of --val-window-frames learned frames from the '
                   'true states at --val-window-starts (how fast the errors add up: steadier '
                   'than a Spearman over few designs)')
    p.add_argument('--val-window-starts', type=int, nargs='+', default=[20, 60],
                   metavar='FRAME', help='--val-metric window: true start frames')
    p.add_argument('--val-window-frames', type=int, default=50,
                   help='--val-metric window: frames of learned steps from each start')
    p.add_argument('--weight-ema', type=float, default=0.0, metavar='DECAY',
                   help='keep an exponential moving average of the weights with this decay '
                   'per step (e.g. 0.9995, about the last 2,000 steps; 0: off); with --val-dir '
                   'both it and the trained state are scored and the weights file gets the '
                   'best, else the average')
    p.add_argument('--quiet', action='store_true')
    p.set_defaults(func=cmd_train)
    from diffdesign_ros.diffusion.commands import add_train_parser  # noqa: PLC0415

    add_train_parser(tsub)

    p = sub.add_parser('eval', help='evaluate a model (gns: on held-out designs)')
    p.add_argument('what', choices=['gns'])
    p.add_argument('--weights', help='weights file (default: the shipped file)')
    p.add_argument('--data-dir', default='out/gns_data')
    p.add_argument('--tasks', nargs='*', help='tasks (default: all)')
    p.add_argument('--n', type=int, default=64, help='held-out designs per task')
    p.add_argument('--split', choices=['heldout', 'train'], default='heldout',
                   help='train: the same figures on the random designs of the training split '
                   '(how well the model fits what it was trained on, against held-out)')
    p.add_argument('--gif-dir', help='write a ground truth | learned GIF per task here')
    p.add_argument('--floor-eps', type=float, default=1e-3,
                   help='also report the ground truth vs itself with every design parameter '
                   'moved by N(0, eps^2) (its chaos floor); 0: skip')
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--density-limit', type=float,
                   help='override the weights\' fluid density bound (GNSConfig.density_limit; '
                   '0: off), to measure what the density projection does to a trained model')
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=cmd_eval)
