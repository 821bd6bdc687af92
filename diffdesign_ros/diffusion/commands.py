"""Argparse wiring of ``diffdesign train prior`` and ``diffdesign sample``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def cmd_train_prior(args: argparse.Namespace) -> int:
    """Train (or, with --init-from, fine-tune) a prior on a dataset .npz or on run bags.

    ``--bags`` are read by ``build_dataset``, the code of ``dataset build``; a bag it cannot
    use is one line on stderr and exit status 2 (``cli.main`` prints ValueErrors so).
    """
    import torch  # noqa: PLC0415

    from diffdesign_ros.bags.dataset import Dataset, DatasetFilter, build_dataset  # noqa: PLC0415
    from diffdesign_ros.bags.recorder import BagError  # noqa: PLC0415
    from diffdesign_ros.diffusion.collect import bag_dirs  # noqa: PLC0415
    from diffdesign_ros.diffusion.train import (  # noqa: PLC0415
        PriorTrainConfig,
        check_top,
        train_prior,
    )

    if bool(args.data) == bool(args.bags):
        raise ValueError('give --data (a dataset .npz) or --bags (run bag directories)')
    check_top(args.top_percentile, args.top_share)  # before reading any data
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.data:
        ds = Dataset.load(args.data)
    else:
        flt = DatasetFilter(max_energy=args.max_energy, max_percentile=args.max_percentile,
                            allow_incomplete=args.allow_incomplete)
        try:
            ds = build_dataset(bag_dirs(args.bags), flt)
        except BagError as exc:  # one line, whatever the reader's message holds
            raise ValueError(' '.join(str(exc).split())) from None
    if args.init_from:
        from diffdesign_ros.diffusion.finetune import (  # noqa: PLC0415
            FinetuneConfig,
            finetune_prior,
        )
        from diffdesign_ros.diffusion.prior import Prior  # noqa: PLC0415

        cfg = FinetuneConfig(steps=args.steps, batch=args.batch, lr=args.lr,
                             lr_final=min(args.lr_final, args.lr), ema=args.ema,
                             p_uncond=args.p_uncond, seed=args.seed,
                             top_percentile=args.top_percentile, top_share=args.top_share)
        prior = finetune_prior(Prior.load(args.init_from), ds, cfg)
        path = prior.save(args.out)
        last = prior.meta['finetune'][-1]
        print(json.dumps({'weights': str(path), 'bytes': path.stat().st_size,
                          'tasks': prior.task_names, 'init_from': args.init_from,
                          'examples': last['examples'], 'final_loss': last['final_loss']}))
        return 0
    cfg = PriorTrainConfig(steps=args.steps, batch=args.batch, lr=args.lr,
                           lr_final=args.lr_final, ema=args.ema, p_uncond=args.p_uncond,
                           hidden=args.hidden, layers=args.layers, embed=args.embed,
                           val_goals=args.val_goals, val_every=args.val_every, seed=args.seed,
                           top_percentile=args.top_percentile, top_share=args.top_share,
                           family=args.family or '')
    prior = train_prior(ds, cfg, args.run_dir, resume=args.resume, progress=not args.quiet)
    path = prior.save(args.out)
    last = prior.meta['history'][-1] if prior.meta['history'] else {}
    print(json.dumps({'weights': str(path), 'bytes': path.stat().st_size,
                      'tasks': prior.task_names, 'examples': prior.meta['examples'],
                      'val_examples': prior.meta['val_examples'], **last}))
    return 0


def cmd_sample(args: argparse.Namespace) -> int:
    """Sample designs from the prior (no simulator call unless --png / --simulate)."""
    from diffdesign_ros.diffusion.prior import load_prior_for  # noqa: PLC0415
    from diffdesign_ros.diffusion.sampling import DEFAULT_STEPS  # noqa: PLC0415
    from diffdesign_ros.task_args import task_of_args  # noqa: PLC0415

    task, _ = task_of_args(args)
    prior = load_prior_for(args.weights or '', task)
    designs = prior.sample(task, args.n, percentile=args.percentile, cfg_scale=args.cfg_scale,
                           steps=args.steps or DEFAULT_STEPS[args.sampler], seed=args.seed,
                           sampler=args.sampler)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        np.save(out, designs)
        print('wrote', out)
    else:
        np.savetxt(sys.stdout, designs, fmt='%.8g')
    if args.png or args.simulate:
        from diffdesign_ros.physics.energy import energy  # noqa: PLC0415
        from diffdesign_ros.physics.render import save_png  # noqa: PLC0415
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        roll = GroundTruthSimulator().rollout(task, designs, progress=not args.quiet)
        e = energy(task, roll.final_positions)
        for b, val in enumerate(e):
            print(f'design {b}: ground-truth energy {val:.5f}')
        best = int(np.argmin(e))
        if args.png:
            print('wrote', save_png(args.png, task, roll.final_positions[best],
                                    roll.segments[best], roll.n_tool_segments,
                                    f'{task.name} prior sample {best} E={e[best]:.3f}'))
    return 0


def add_train_parser(tsub) -> None:
    """Add ``prior`` to the ``train`` subcommands."""
    p = tsub.add_parser('prior', help='train the diffusion prior over designs',
                        description='Train the diffusion prior (VP-SDE, eps-prediction DSM '
                        'loss, classifier-free condition dropout, EMA weights) on a dataset '
                        'from `diffdesign dataset build` or directly on run bags. Progress bar, '
                        'checkpoints in --run-dir, --resume continues a stopped run.')
    p.add_argument('--data', help='dataset .npz (dataset build)')
    p.add_argument('--bags', nargs='+', metavar='DIR',
                   help='run bag directories, or folders of them (read as dataset build '
                   'reads them; a bag it cannot use is an error: exit status 2)')
    p.add_argument('--max-percentile', type=float, help='with --bags: keep cost percentiles '
                   '<= this (0 = best)')
    p.add_argument('--max-energy', type=float, help='with --bags: keep energies <= this')
    p.add_argument('--allow-incomplete', action='store_true',
                   help='with --bags: use runs without a recorded result (killed)')
    p.add_argument('--init-from', metavar='PRIOR',
                   help='fine-tune this prior file instead of training a new one (what the '
                   'prior_trainer node does: --steps, --batch, --lr, --lr-final, --ema, '
                   '--p-uncond, --seed, --top-percentile, --top-share apply; the model '
                   'options are the file\'s)')
    p.add_argument('--out', required=True, help='output prior file (.pt)')
    p.add_argument('--run-dir', default='out/prior_train', help='checkpoint folder')
    p.add_argument('--resume', action='store_true', help='continue from --run-dir')
    p.add_argument('--steps', type=int, default=10000)
    p.add_argument('--batch', type=int, default=256)
    p.add_argument('--lr', type=float, default=1e-3)
    p.add_argument('--lr-final', type=float, default=1e-5)
    p.add_argument('--ema', type=float, default=0.999, help='EMA decay of the weights')
    p.add_argument('--p-uncond', type=float, default=0.15,
                   help='condition dropout (classifier-free guidance)')
    p.add_argument('--hidden', type=int, default=128)
    p.add_argument('--layers', type=int, default=3)
    p.add_argument('--embed', type=int, default=64)
    p.add_argument('--val-goals', type=int, default=4,
                   help='goals c (with all their designs) held out for validation')
    p.add_argument('--val-every', type=int, default=1000)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--top-percentile', type=float, default=0.0,
                   help='with --top-share: designs at or below this cost percentile of their '
                   'goal are the top designs (default 0: batches drawn uniformly)')
    p.add_argument('--top-share', type=float, default=0.0,
                   help='expected share of the top designs in each batch, e.g. 0.35 with '
                   '--top-percentile 0.0025 (sampling asks for percentile 0; in uniform '
                   'batches percentiles <= 0.01 are about 1 %% of the examples)')
    p.add_argument('--family', metavar='NAME',
                   help='train a scene prior of this family (chain16, chain16_shift): one '
                   'prior for every scene of it, conditioned on the scene features of each '
                   'run\'s task (physics/scenes.py); ship it as prior_scene_NAME.pt to serve '
                   'members that have no prior of their own')
    p.add_argument('--threads', type=int, default=1, help='torch threads (0: torch default)')
    p.add_argument('--quiet', action='store_true')
    p.set_defaults(func=cmd_train_prior)


def add_sample_parser(sub) -> None:
    """Add ``sample`` to the top-level commands."""
    p = sub.add_parser('sample', help='sample designs from the diffusion prior',
                       description='Sample designs from the diffusion prior with '
                       'classifier-free guidance; no simulator call unless --png or '
                       '--simulate (then the ground truth rolls them out and prints energies).')
    from diffdesign_ros.task_args import add_task_args  # noqa: PLC0415

    add_task_args(p)
    p.add_argument('--n', type=int, default=16, help='designs to sample')
    p.add_argument('--percentile', type=float, default=0.0, help='cost percentile (0 = best)')
    p.add_argument('--cfg-scale', type=float, default=2.0, help='classifier-free guidance scale')
    p.add_argument('--sampler', default='dpm2m', choices=['dpm2m', 'ddim'],
                   help='ODE sampler: DPM-Solver++(2M) (default) or DDIM (Eq. 7)')
    p.add_argument('--steps', type=int, default=0,
                   help="model evaluations (default 0: the sampler's, dpm2m 12, ddim 32)")
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--weights', help="prior file (default: the task's shipped prior)")
    p.add_argument('--out', help='write the designs to this .npy (default: text on stdout)')
    p.add_argument('--png', help='roll the designs out, render the best to this PNG')
    p.add_argument('--simulate', action='store_true', help='roll out and print energies')
    p.add_argument('--quiet', action='store_true')
    p.set_defaults(func=cmd_sample)
