"""``diffdesign``: offline commands of diffdesign_ros (no ROS needed).

Examples::

    diffdesign tasks
    diffdesign simulate --task contain --design flat --gif out/contain.gif
    diffdesign simulate --task contain_shift --design random --seed 3 --png out/c.png
    diffdesign simulate --task ramp --design my_design.npy --gif out/ramp.gif
    diffdesign bench sim --json
    diffdesign data gns && diffdesign train gns && diffdesign eval gns --gif-dir out
    diffdesign bench gns --json
    diffdesign up                                   # the three ROS 2 nodes, until Ctrl-C
    diffdesign optimize --task contain --method cem --budget 256
    diffdesign optimize --up --task contain --budget 256 --png out/best.png
    diffdesign bag info bags/<run_id>
    diffdesign dataset generate --out data/bags --tasks contain contain_shift --goals 8
    diffdesign dataset build data/bags/* --out data/prior.npz --max-percentile 0.5
    diffdesign replay bags/<run_id> --rate 2
    diffdesign baselines --tasks 8 --budget 1000 --out out/baselines
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from diffdesign_ros.task_args import add_task_args, task_of_args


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
    """List the task table, validate task files, or print a table task's definition."""
    from diffdesign_ros.physics.tasks import available_tasks, load_task  # noqa: PLC0415

    if args.what == 'validate':
        from diffdesign_ros.physics.definitions import read_task_file  # noqa: PLC0415

        status = 0
        for path in args.files:
            try:
                tasks = read_task_file(path)
            except ValueError as exc:
                print(f'INVALID {exc}')
                status = 1
                continue
            for t in tasks:
                print(f'ok      {path}: {t.name} D={t.design_dim} particles='
                      f'{len(t.initial_positions())} segments={t.tool.n_segments} '
                      f'obstacle segments={len(t.obstacle_segments())} frames={t.sim.frames}')
        return status
    if args.what == 'show':
        import yaml  # noqa: PLC0415

        from diffdesign_ros.physics.definitions import definition_dict  # noqa: PLC0415

        print(yaml.safe_dump(definition_dict(load_task(args.name)), sort_keys=False,
                             default_flow_style=None, width=99), end='')
        return 0
    for name in available_tasks():
        t = load_task(name)
        goal = f'  goal c={t.goal} range={t.goal_range}' if t.goal is not None else ''
        print(f'{name:14s} D={t.design_dim:2d}  particles={len(t.initial_positions())}  '
              f'{t.description}{goal}')
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    """Roll designs out on the ground-truth simulator, print energies, write pictures."""
    task, _ = task_of_args(args)
    designs = task.validate_designs(_designs(task, args.design, args.seed, args.batch))
    if not 0 <= args.index < len(designs):
        raise ValueError(f'--index {args.index} out of range for {len(designs)} design(s)')
    # the engine, torch and matplotlib load only once the input is known to be good
    from diffdesign_ros.physics.energy import energy  # noqa: PLC0415
    from diffdesign_ros.physics.render import save_gif, save_png  # noqa: PLC0415
    from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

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
    if args.what == 'dds':
        from diffdesign_ros.benchmarks.dds import main as bench_dds  # noqa: PLC0415

        return bench_dds(['--json'] if args.json else [])
    if args.what == 'grad':
        from diffdesign_ros.benchmarks.grad import main as bench_grad  # noqa: PLC0415

        return bench_grad(['--json'] if args.json else [])
    if args.what == 'reliability':
        from diffdesign_ros.benchmarks.reliability import main as bench_rel  # noqa: PLC0415

        return bench_rel(['--json'] if args.json else [])
    if args.what == 'rollout':
        from diffdesign_ros.benchmarks.rollout import main as bench_rollout  # noqa: PLC0415

        return bench_rollout(['--json'] if args.json else [])
    if args.what == 'sample':
        from diffdesign_ros.benchmarks.sample import main as bench_sample  # noqa: PLC0415

        if not args.weights:
            from diffdesign_ros.diffusion.prior import resolve_weights  # noqa: PLC0415

            args.weights = resolve_weights('', 'contain')
        argv = ['--weights', args.weights] + (['--threads', str(args.threads)]
                                              if args.threads else [])
        return bench_sample(argv + (['--json'] if args.json else []))
    if args.what == 'gns':
        from diffdesign_ros.learned.commands import cmd_bench as bench_gns  # noqa: PLC0415

        return bench_gns(args)
    raise ValueError(f'unknown benchmark {args.what!r}')


def cmd_up(args: argparse.Namespace) -> int:
    """Bring the simulator, evaluator and design_server up until Ctrl-C."""
    from diffdesign_ros.nodes.launcher import NodeGraph, run_until_interrupted  # noqa: PLC0415

    return run_until_interrupted(NodeGraph(args.params_file, log_dir=args.log_dir,
                                           simulators=args.simulators, trainer=args.trainer,
                                           foxglove=args.foxglove,
                                           discovery_server=args.discovery_server,
                                           only=args.only))


def cmd_discovery_server(args: argparse.Namespace) -> int:
    """Run the Fast DDS Discovery Server of the pinned wheels until Ctrl-C."""
    import signal  # noqa: PLC0415

    from diffdesign_ros.nodes.discovery import DiscoveryServer  # noqa: PLC0415

    server = DiscoveryServer(args.address)
    print(f'diffdesign: discovery server on UDP {server.address}; give every node '
          f'ROS_DISCOVERY_SERVER={server.address} (diffdesign up --discovery-server '
          f'{server.address}); Ctrl-C stops it', file=sys.stderr)
    with server:
        try:
            return server.proc.wait()
        except KeyboardInterrupt:
            server.kill(signal.SIGINT)
            return 0


def _json_object(text: str | None, flag: str) -> dict | None:
    """Parse a JSON-object flag (None if not given); ValueError naming the flag otherwise."""
    if not text:
        return None
    value = json.loads(text)
    if not isinstance(value, dict):
        raise ValueError(f'{flag} must be a JSON object')
    return value


def _print_result(result: dict) -> None:
    print(f'status      {result["status"]} (error code {result["error_code"]}'
          f'{": " + result["error_msg"] if result["error_msg"] else ""})')
    print(f'best energy {result["best_energy"]:.6f}')
    print(f'calls used  {result["calls_used"]} in {result["iterations"]} iteration(s)'
          + (f', and {result["rollout_calls"]} to record the best design\'s rollout'
             if result.get('rollout_calls') else ''))
    print(f'best design {np.array2string(np.asarray(result["best_design"]), precision=4)}')
    print(f'bag         {result["bag_path"] or "(not recorded)"}')


def _render_best(task, method: str, result: dict, path: str) -> None:
    from diffdesign_ros.physics.render import save_png  # noqa: PLC0415
    from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

    roll = GroundTruthSimulator().rollout(task, np.asarray([result['best_design']]))
    print('wrote', save_png(path, task, roll.final_positions[0], roll.segments[0],
                            roll.n_tool_segments,
                            f'{task.name} {method} E={result["best_energy"]:.3f}'))


def cmd_optimize(args: argparse.Namespace) -> int:
    """Send an optimize goal to the design server, show progress, print the result."""
    from diffdesign_ros.nodes.client import optimize  # noqa: PLC0415
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    # Before anything starts: this may re-execute the process (and would orphan nodes that
    # --up had started already).
    ensure_ros_environment()

    task, definition = task_of_args(args)  # a bad task file is refused before any node starts
    options = _json_object(args.options, '--options')
    vs_options = _json_object(args.vs_options, '--vs-options')
    kwargs = dict(seed=args.seed, goal=tuple(args.goal) if args.goal else None,
                  backend=args.backend, progress=not args.quiet,
                  server_timeout=args.server_timeout, definition=definition)
    if args.vs_options and not args.vs:
        raise ValueError('--vs-options needs --vs METHOD')
    if args.vs:  # refused before the first run spends its budget
        from diffdesign_ros.optim.methods import get_method, parse_options  # noqa: PLC0415

        parse_options(get_method(args.vs), vs_options)
    runs = [(args.method, options)] + ([(args.vs, vs_options)] if args.vs else [])

    def run_all() -> list[dict]:
        return [optimize(task.name, m, args.budget, options=o, **kwargs) for m, o in runs]

    if args.up:
        from diffdesign_ros.nodes.launcher import NodeGraph  # noqa: PLC0415

        with NodeGraph(args.params_file, log_dir=args.log_dir, echo=args.verbose,
                       simulators=args.simulators):
            results = run_all()
    else:
        results = run_all()
    if args.json:
        print(json.dumps(results[0] if not args.vs else
                         {'method': results[0], 'vs': results[1]}))
    else:
        for (method, _), result in zip(runs, results, strict=True):
            if args.vs:
                print(f'== {method} ({args.budget} calls, seed {args.seed})')
            _print_result(result)
        if args.vs and all(r['error_code'] == 0 for r in results):
            diff = results[0]['best_energy'] - results[1]['best_energy']
            print(f'== {args.method} minus {args.vs}: {diff:+.6f} (lower is better)')
    if args.png:
        for k, ((method, _), result) in enumerate(zip(runs, results, strict=True)):
            if result['best_design']:
                png = Path(args.png)
                path = png if k == 0 else png.with_name(f'{png.stem}_{method}{png.suffix}')
                _render_best(task, method, result, str(path))
    return 0 if all(r['error_code'] == 0 for r in results) else 1


def cmd_bootstrap(args: argparse.Namespace) -> int:
    """Cold start: runs of a task over the node graph, a prior trained on them, served."""
    from diffdesign_ros.nodes.bootstrap import BootstrapConfig, bootstrap  # noqa: PLC0415
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    ensure_ros_environment()  # may re-execute the process: before any node starts
    task, definition = task_of_args(args)
    cfg = BootstrapConfig(runs=args.runs, method=args.method, budget=args.budget,
                          options=_json_object(args.options, '--options'), steps=args.steps)
    cfg.validate()
    prior_dir = Path(args.prior_dir).resolve()

    def go() -> dict:
        return bootstrap(task, definition, prior_dir, cfg, progress=not args.quiet)

    if args.up:
        from diffdesign_ros.nodes.launcher import NodeGraph  # noqa: PLC0415

        extra = {'design_server': ['-p', f'prior_dir:={prior_dir}']}
        with NodeGraph(args.params_file, extra_ros_args=extra, log_dir=args.log_dir,
                       echo=args.verbose, simulators=args.simulators):
            out = go()
    else:
        out = go()
    if args.json:
        print(json.dumps(out))
    else:
        print(f'task        {out["task"]}: {out["runs"]} {args.method} runs, {out["calls"]} '
              f'simulator calls in {out["run_seconds"]:.0f} s')
        print(f'prior       {out["examples"]} designs, trained in {out["train_seconds"]:.0f} s')
        print(f'version     {out["version"]}: {out["weights"]}')
        print(f'served      to diffusion goals of {out["task"]} by a design server whose '
              f'prior_dir is {prior_dir} (read at each goal, no restart)')
    return 0


def cmd_bag(args: argparse.Namespace) -> int:
    """Summarise a recorded run, or plot several."""
    from diffdesign_ros.bags import read_run  # noqa: PLC0415
    from diffdesign_ros.bags.reader import recorded_topics  # noqa: PLC0415

    if args.what == 'plot':
        from diffdesign_ros.bags.plot import plot_runs  # noqa: PLC0415

        if not args.png:
            raise ValueError('bag plot needs --png FILE')
        labels = plot_runs([read_run(b) for b in args.bags], args.png)
        print(f'wrote {args.png}: {len(labels)} run(s)')
        return 0
    if len(args.bags) != 1:
        raise ValueError(f'bag {args.what} reads one bag')
    if args.what == 'render':
        return _render_bag(args)
    args.bag = args.bags[0]
    log = read_run(args.bag)
    best = min((float(it.energies.min()) for it in log.iterations), default=float('nan'))
    print(f'run       {log.run_id}  ({"complete" if log.complete else "no result: killed?"})')
    print(f'goal      {log.method} on {log.task} goal={log.goal or "default"} '
          f'budget={log.budget} seed={log.seed} options={log.options_json or "{}"}')
    calls = sum(it.simulator_calls for it in log.iterations)
    print(f'recorded  {len(log.iterations)} iteration(s), {calls} simulator calls, best '
          f'energy {best:.6f}')
    if log.result:
        print(f'result    error code {log.result["error_code"]} {log.result["error_msg"]}')
    for topic, msgtype, count in recorded_topics(args.bag):
        print(f'topic     {topic}  {msgtype}  {count} message(s)')
    return 0


def _render_bag(args: argparse.Namespace) -> int:
    """Draw a bag's recorded rollout (final state to --png, every frame to --gif)."""
    from diffdesign_ros.bags import read_run  # noqa: PLC0415
    from diffdesign_ros.bags.reader import read_rollout  # noqa: PLC0415
    from diffdesign_ros.physics.energy import energy  # noqa: PLC0415
    from diffdesign_ros.physics.render import save_gif, save_png  # noqa: PLC0415

    if not (args.png or args.gif):
        raise ValueError('bag render needs --png FILE and/or --gif FILE')
    task = read_run(args.bags[0]).task_object()
    roll = read_rollout(args.bags[0])
    # the energy of the recorded final state: a function of positions, no simulator
    e = float(energy(task, roll.frames[-1][None])[0])
    if args.png:  # the picture `simulate --png` draws of the same design
        print('wrote', save_png(args.png, task, roll.frames[-1], roll.segments,
                                roll.n_tool_segments, f'{task.name} E={e:.3f}'))
    if args.gif:
        print('wrote', save_gif(args.gif, task, roll.frames, roll.segments,
                                roll.n_tool_segments, stride=args.stride, title=task.name))
    return 0


def cmd_dataset(args: argparse.Namespace) -> int:
    """Generate run bags (campaign) or build a training set from bags."""
    if args.what == 'generate':
        from diffdesign_ros.experiments.campaign import CampaignConfig, run_campaign  # noqa: PLC0415

        options = json.loads(args.options) if args.options else {'cem': {'population': 16}}
        definitions = ()
        if args.task_file:
            from diffdesign_ros.physics.definitions import (  # noqa: PLC0415
                read_task_file,
                task_to_definition,
            )

            definitions = tuple(task_to_definition(t) for f in args.task_file
                                for t in read_task_file(f))
        if args.family and not args.scenes:
            raise ValueError('--family picks the family of --scenes N; give --scenes too')
        tasks = args.tasks if args.tasks is not None else (
            [] if definitions or args.scenes else ['contain', 'contain_shift'])
        cfg = CampaignConfig(tasks=tuple(tasks), methods=tuple(args.methods),
                             goals_per_task=args.goals, seeds_per_goal=args.seeds,
                             first_seed=args.first_seed, budget=args.budget,
                             backend=args.backend, options=options,
                             seed=args.seed, scenes=args.scenes,
                             family=args.family or CampaignConfig.family,
                             definitions=definitions,
                             goal_box=None if args.goal_box is None else (
                                 tuple(args.goal_box[:2]), tuple(args.goal_box[2:])))
        summary = run_campaign(cfg, args.out, progress=not args.quiet)
        print(json.dumps({k: v for k, v in summary.items() if k != 'bags'}))
        return 0 if summary['failed'] == 0 else 1
    from diffdesign_ros.bags.dataset import DatasetFilter, build_dataset  # noqa: PLC0415

    bags = [Path(b) for b in args.bags]
    flt = DatasetFilter(max_energy=args.max_energy, max_percentile=args.max_percentile,
                        tasks=args.tasks, target_task=args.target_task,
                        allow_incomplete=args.allow_incomplete)
    ds = build_dataset(bags, flt)
    print('wrote', ds.save(args.out))
    print(json.dumps(ds.summary))
    return 0


def _method_table(items: list[str] | None, kind, flag: str) -> dict:
    """``['adam=learned', ...]`` -> ``{'adam': 'learned'}``; ValueError on a malformed item."""
    out = {}
    for item in items or []:
        method, sep, value = item.partition('=')
        try:
            if not sep or not method:
                raise ValueError
            out[method] = kind(value)
        except ValueError:
            raise ValueError(f'{flag}: expected METHOD=VALUE, got {item!r}') from None
    return out


def cmd_baselines(args: argparse.Namespace) -> int:
    """Adam and CEM from random designs on held-out Contain tasks: curves, table, plot."""
    from diffdesign_ros.backends import make_simulator  # noqa: PLC0415
    from diffdesign_ros.experiments.baselines import BaselineConfig, run_baselines, save  # noqa: PLC0415

    backends = _method_table(args.backends, str, '--backends')
    budgets = _method_table(args.budgets, int, '--budgets')
    ends = {args.budget, *budgets.values()}
    checkpoints = sorted({c for c in BaselineConfig().checkpoints if c < args.budget} | ends)
    options = BaselineConfig().options
    if args.options:
        try:
            given = json.loads(args.options)
        except json.JSONDecodeError as exc:
            raise ValueError(f'--options: not JSON: {exc}') from None
        if not isinstance(given, dict):
            raise ValueError('--options: expected a JSON object {"method": {...}}')
        unknown = set(given) - set(args.methods)
        if unknown:
            raise ValueError(f'--options: names methods not run: {sorted(unknown)}')
        options = {**options, **given}
    cfg = BaselineConfig(variants=tuple(args.variants), methods=tuple(args.methods),
                         n_tasks=args.tasks, budget=args.budget,
                         checkpoints=tuple(checkpoints), seed=args.seed,
                         backends=backends, budgets=budgets, options=options)
    cfg.validate()
    from diffdesign_ros.experiments.records import file_hash  # noqa: PLC0415
    from diffdesign_ros.learned.simulator import DEFAULT_WEIGHTS  # noqa: PLC0415

    weights = Path(args.weights or DEFAULT_WEIGHTS)
    if not weights.is_file():
        raise ValueError(f'--weights: no such file: {weights}')
    tag = f'{weights.name} {file_hash(weights)}'
    # --report runs nothing: the weights' hash is enough to match the stored runs
    model = None if args.report else make_simulator('learned', weights=str(weights))
    summary = run_baselines(cfg, model, bag_dir=args.bags, runs_dir=Path(args.out) / 'runs',
                            model_tag=tag, progress=not args.quiet, report_only=args.report,
                            goals=args.goals)
    if args.report and not summary['reused_runs']:
        raise ValueError(f'--report: no finished runs in {Path(args.out) / "runs"}; run '
                         'without --report first (or give --out the folder of a study)')
    if summary['reused_runs']:
        print(f'reused {summary["reused_runs"]} finished run(s) from {Path(args.out) / "runs"}')
    if summary['missing_runs']:
        print(f'--report: {len(summary["missing_runs"])} run(s) not finished yet, left out: '
              + ', '.join(summary['missing_runs']))
    if summary['busy_runs']:
        print(f'{len(summary["busy_runs"])} run(s) in progress in another process'
              + (' (left out): ' if args.report else ' (skipped here): ')
              + ', '.join(summary['busy_runs']))
    paths = save(summary, args.out)
    print((Path(paths['md'])).read_text(), end='')
    for kind, path in paths.items():
        print(f'wrote {kind}: {path}')
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Republish a recorded run on its topics."""
    from diffdesign_ros.nodes.replay import replay  # noqa: PLC0415
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: PLC0415

    ensure_ros_environment()  # may re-execute the process: do it before reading the bag

    out = replay(args.bag, rate=args.rate, wait_subscribers=args.wait_subscribers,
                 wait_timeout=args.wait_timeout, progress=not args.quiet)
    print(json.dumps(out))
    return 0


def _add_up_args(p: argparse.ArgumentParser, up_help: str) -> None:
    """Add ``--up`` and what it takes (params file, logs, output, simulators)."""
    p.add_argument('--up', action='store_true', help=up_help)
    p.add_argument('--params-file', help='node parameters with --up')
    p.add_argument('--log-dir', help='node logs with --up')
    p.add_argument('--verbose', action='store_true', help='show node output with --up')
    _add_simulators_arg(p)


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of ``diffdesign``."""
    parser = argparse.ArgumentParser(
        prog='diffdesign', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split('\n\n', 1)[1])
    sub = parser.add_subparsers(dest='command', required=True)

    p = sub.add_parser('tasks', help='list the task table; validate task files',
                       description='List the task table (no argument); `validate FILE ...` '
                       'checks task definitions (one definition, or a table with `tasks:`) '
                       'and names the failing field; `show NAME` prints a table task as a '
                       'definition to start a scene of your own from.')
    p.set_defaults(func=cmd_tasks, what='list')
    tsub = p.add_subparsers(dest='what')
    v = tsub.add_parser('validate', help='check task definition files')
    v.add_argument('files', nargs='+', metavar='FILE')
    v.set_defaults(func=cmd_tasks)
    v = tsub.add_parser('show', help='print a table task as a definition (YAML)')
    v.add_argument('name')
    v.set_defaults(func=cmd_tasks)

    p = sub.add_parser('simulate', help='roll designs out on the ground-truth MPM simulator',
                       description='Roll designs out on the ground-truth MLS-MPM water '
                       'simulator (150 frames), print each energy (the paper\'s RBF cost, '
                       'in [-1, 0], lower is better) and optionally write pictures.')
    add_task_args(p)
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
    p.add_argument('what', choices=['sim', 'gns', 'dds', 'sample', 'reliability', 'grad',
                                    'rollout'],
                   help='sim: ground-truth simulator vs NumPy; gns: learned simulator vs '
                   'ground truth; dds: evaluate over DDS vs in process; sample: '
                   'SampleDesigns (16 designs) over DDS vs the prior in process; '
                   'grad: ground-truth forward + backward (16 Contain designs) vs the '
                   "forward rollout and the learned model's energy_and_grad; "
                   'reliability: two simulators vs one, 32 goals at once, SIGKILL and '
                   'cancel latency, memory over 100 goals (python -m '
                   'diffdesign_ros.benchmarks.reliability --help for its options); '
                   "rollout: 64-call CEM goals with the design server's recorded rollout "
                   'against without')
    p.add_argument('--weights', help='gns / sample: weights file (default: the shipped one; '
                   "sample: Contain's prior)")
    p.add_argument('--threads', type=int,
                   help="gns: torch threads (default: torch's, one per core, as the nodes run)")
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=cmd_bench)
    _add_ros_parsers(sub)
    from diffdesign_ros.learned.commands import add_parsers as add_gns_parsers  # noqa: PLC0415

    add_gns_parsers(sub)  # data gns, train gns / prior, eval gns
    from diffdesign_ros.diffusion.commands import add_sample_parser  # noqa: PLC0415

    add_sample_parser(sub)
    _add_study_parser(sub)
    return parser


def cmd_study(args: argparse.Namespace) -> int:
    """Run (or report) a study: best ground-truth energy against simulator calls."""
    if args.goals is None:  # the guidance sweep is 28 settings a goal: its default is 2
        args.goals = 2 if args.what == 'guidance' else 8
    if args.what == 'retrain-loop':
        return _study_retrain_loop(args)
    if args.what == 'conditioning':
        from diffdesign_ros.experiments import conditioning  # noqa: PLC0415

        variants = args.variants or ['contain', 'contain_shift']
        done = conditioning.run(variants, args.goals, args.out or 'docs/figures/conditioning',
                                progress=not args.quiet, report_only=args.report)
        _print_study(done)
        return 0
    if args.what == 'data-quality':
        return _study_data_quality(args)
    if args.what == 'guidance':
        from diffdesign_ros.experiments import guidance  # noqa: PLC0415

        cfg = guidance.preset(args.backend, args.goals)
        out = args.out or ('docs/figures/guidance' if args.backend == 'ground_truth'
                           else 'docs/figures/guidance_learned')
        done = guidance.run(cfg, out, progress=not args.quiet, report_only=args.report)
        _print_study(done)
        return 0
    if args.what == 'ps-vs-gauss':
        from diffdesign_ros.experiments import ps_vs_gauss  # noqa: PLC0415

        done = ps_vs_gauss.run(args.out or 'docs/figures/ps_vs_gauss', args.goals,
                               args.calls or 256,
                               progress=not args.quiet, report_only=args.report)
        _print_study(done)
        return 0
    from diffdesign_ros.experiments import efficiency as ef  # noqa: PLC0415

    every = args.what == 'cost-vs-calls'
    methods = args.methods or ['cem', 'random', 'diffusion', 'diffusion_ps'] + ['adam'] * every
    variants = args.variants or list(ef.EVERY_TASK if every else ('contain', 'contain_shift'))
    budgets = ([f'adam={ef.ADAM_STUDY_BUDGET}'] if every and 'adam' in methods else []) + (
        args.budget or [])
    cfg = ef.study_config(methods, budgets, args.options, variants, args.goals,
                          ef.HELDOUT_SEED if args.goal_seed is None else args.goal_seed)
    out = Path(args.out or ('docs/figures/cost_vs_calls' if every else 'out/efficiency'))
    # a call that runs adds its labels to the folder's report (read now: a bad report stops
    # the call before its first run); --report writes exactly the runs of its own labels
    reported = [] if args.report else ef.reported_runs(out)
    result = ef.run_study(cfg, out, progress=not args.quiet, report_only=args.report)
    runs = result['runs'] if args.report else ef.with_reported(cfg, result['runs'], out,
                                                                reported)
    _print_study({**result, 'paths': ef.save(runs, out)})
    return 0


def _first_names(ids: list[str], most: int = 6) -> str:
    """Return the first ``most`` run ids and how many more there are."""
    more = f' and {len(ids) - most} more' if len(ids) > most else ''
    return ', '.join(ids[:most]) + more


def _print_study(done: dict) -> None:
    """Print what is not finished (or runs elsewhere), the study's table and its files."""
    if done['missing']:
        print(f'{len(done["missing"])} run(s) not finished yet, left out: '
              + _first_names(done['missing']))
    if done.get('busy'):
        print(f'{len(done["busy"])} run(s) in progress in another process: '
              + ', '.join(done['busy']))
    if done.get('unverified'):
        print(f'{len(done["unverified"])} run(s) reported from their records alone: their '
              'prior files are not here, so the prior each record names is not checked: '
              + _first_names(done['unverified']))
    print(done['paths']['md'].read_text(), end='')
    for kind, path in done['paths'].items():
        print(f'wrote {kind}: {path}')


def _study_data_quality(args: argparse.Namespace) -> int:
    from diffdesign_ros.experiments import data_quality as dq  # noqa: PLC0415

    cfg = dq.QualityConfig(n_goals=args.goals)
    done = dq.run(cfg, args.bags, args.out or 'docs/figures/data_quality',
                  progress=not args.quiet, report_only=args.report)
    _print_study(done)
    return 0


def _study_retrain_loop(args: argparse.Namespace) -> int:
    from diffdesign_ros.experiments import retrain_loop as rl  # noqa: PLC0415

    if args.report:
        out = Path(args.out or 'out/retrain_loop')
        paths = rl.save(rl.report(out), out)
        print(paths['md'].read_text(), end='')
        return 0
    options = json.loads(args.options) if args.options else {}
    if not isinstance(options, dict):
        raise ValueError('--options: expected a JSON object of the method\'s options')
    cfg = rl.LoopConfig(task=args.variants[0] if args.variants else 'contain',
                        rounds=args.rounds, goals=args.goals, budget=args.calls or 64,
                        method=args.methods[0] if args.methods else 'diffusion_ps',
                        options=options)
    cfg.validate()
    out = Path(args.out or 'out/retrain_loop')
    paths = rl.save(rl.run_loop(cfg, out, progress=not args.quiet), out)
    print(paths['md'].read_text(), end='')
    for kind, path in paths.items():
        print(f'wrote {kind}: {path}')
    return 0


def _add_study_parser(sub) -> None:
    p = sub.add_parser('study', help='studies of the methods on held-out goals (ground truth)',
                       description='efficiency: every method on held-out Contain goals c (with '
                       'and without shift; seed 4242, never training goals), on the ground '
                       'truth, best energy against simulator calls: <out>/efficiency.{json,md,'
                       'png}. Each finished run is kept in <out>/runs/ and reused, so a killed '
                       'study resumes; a study that runs adds its runs to the report in '
                       '<out> (the runs of the labels and tasks it does not run stay), '
                       '--report runs nothing and reports exactly the runs of its --methods. '
                       'cost-vs-calls: the same over '
                       'every task (the tasks without a goal c: --goals runs of seeds 0..n-1) '
                       'and with Adam on ground-truth gradients (64 calls unless --budget '
                       'says), default out docs/figures/cost_vs_calls. retrain-loop: a prior '
                       'trained on '
                       'a small campaign, then --rounds rounds of the diffusion method (first '
                       'of --methods, default diffusion_ps) on the held-out goals of the first '
                       'of --variants, each round retraining the prior on every bag so far: '
                       '<out>/retrain_loop.{json,md,png}; resumable. conditioning: the '
                       'shipped prior\'s classifier-free guidance scale and cost percentile '
                       'swept (16 samples a goal): <out>/conditioning.{json,md,png}, default '
                       'out docs/figures/conditioning. data-quality: Contain priors trained '
                       'on Contain runs (matching), Ramp runs (non-matching) or both, at cost '
                       'cutoffs 1, 0.5, 0.2, 0.05, each scored by 64 samples a held-out goal: '
                       '<out>/data_quality.{json,md,png}, default out docs/figures/data_quality; '
                       'needs the campaign bags (--bags). ps-vs-gauss: on Bi-modal, particle '
                       'sampling against the Gaussian base and random search, --goals runs '
                       'of --calls samples each (default 8 x 256), and '
                       'where the good designs end: <out>/ps_vs_gauss.{json,md,png}, default '
                       'out docs/figures/ps_vs_gauss. guidance: the four energy-guidance '
                       'variants at scales 0.1, 0.3, 1 and 4 or 8 DDIM steps (--backend '
                       'learned: 4 steps only), 4 designs a held-out Contain '
                       'goal (--goals, default 2), gradients from --backend, '
                       'paired with the unguided batch: <out>/guidance.{json,md,png}, default '
                       'out docs/figures/guidance (learned: docs/figures/guidance_learned).')
    p.add_argument('what', choices=['efficiency', 'cost-vs-calls', 'retrain-loop',
                                    'conditioning', 'data-quality', 'ps-vs-gauss', 'guidance'])
    p.add_argument('--backend', default='ground_truth', choices=['ground_truth', 'learned'],
                   help='guidance: where the energy gradients come from')
    p.add_argument('--methods', nargs='+',
                   help='methods (LABEL=METHOD for a second setting of one method; default '
                   'cem random diffusion diffusion_ps)')
    p.add_argument('--budget', nargs='+', metavar='[TASK/]LABEL=CALLS',
                   help='calls per run by label, optionally on one task only, e.g. '
                   'ramp/cem=500; 0 leaves the label out on that task (default: cem, random, '
                   'adam 1000; others 64)')
    p.add_argument('--options', help='options by label as JSON, e.g. '
                   '\'{"diffusion_ps": {"particles": 16}}\'')
    p.add_argument('--variants', nargs='+',
                   help='tasks (default contain contain_shift; cost-vs-calls: every task)')
    p.add_argument('--goals', type=int,
                   help='held-out goals (or runs) per variant (default 8; guidance 2)')
    p.add_argument('--goal-seed', type=int,
                   help='efficiency, cost-vs-calls: seed of the draw of the held-out goals '
                   '(default 4242, the evaluation goals; the training campaigns use 0). '
                   'Another seed gives goals of their own, to choose a setting on without '
                   'choosing on the evaluation goals')
    p.add_argument('--bags', default='data/prior/bags',
                   help='data-quality: folder of the campaign bags (bench/reproduce_prior.sh)')
    p.add_argument('--rounds', type=int, default=4, help='retrain-loop: priors evaluated')
    p.add_argument('--calls', type=int,
                   help='calls per run: retrain-loop (default 64), ps-vs-gauss (256)')
    p.add_argument('--out', help='output folder (default out/efficiency, out/retrain_loop)')
    p.add_argument('--report', action='store_true',
                   help='run nothing; report the finished runs of --methods (only those)')
    p.add_argument('--quiet', action='store_true')
    p.set_defaults(func=cmd_study)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be >= 1, got {value}')
    return value


def _add_simulators_arg(p) -> None:
    p.add_argument('--simulators', type=_positive_int, default=1, metavar='N',
                   help='simulator processes the evaluator spreads its batches over '
                   '(default 1; each rolls out on one core, so up to one per core helps)')


def _add_ros_parsers(sub) -> None:
    p = sub.add_parser('up', help='bring the three ROS 2 nodes up until Ctrl-C',
                       description='Start simulator, evaluator and design_server as separate '
                       'processes (DDS between them) and stop them cleanly on Ctrl-C.')
    p.add_argument('--params-file', help='node parameters (default: config/nodes.yaml)')
    p.add_argument('--log-dir', help='also write each node\'s output to LOG_DIR/<node>.log')
    _add_simulators_arg(p)
    p.add_argument('--trainer', action='store_true',
                   help='also run the prior_trainer node: it learns from the design server\'s '
                   'runs and writes new prior versions (parameters: prior_trainer in the params '
                   'file)')
    p.add_argument('--foxglove', nargs='?', const=8765, type=int, metavar='PORT',
                   help='also run the foxglove_bridge node: a Foxglove WebSocket server on '
                   'PORT (default 8765; 0: any free port, logged) with the design server\'s run '
                   'topics and the simulators\' particles and markers, no ROS needed where '
                   'it is viewed. Foxglove app -> Open connection -> Foxglove WebSocket -> '
                   'ws://HOST:PORT (host: foxglove_bridge in the params file, default '
                   '127.0.0.1)')
    p.add_argument('--discovery-server', metavar='HOST[:PORT]',
                   help='find the graph only through this Fast DDS Discovery Server (see '
                   '`diffdesign discovery-server`; port 11811 if omitted): every node gets '
                   'ROS_DISCOVERY_SERVER, the evaluator runs as a super client, multicast '
                   'discovery is off. For hosts or subnets without multicast '
                   '(docs/simulator-pool.md)')
    p.add_argument('--only', nargs='+', metavar='NODE',
                   choices=['simulator', 'evaluator', 'design_server', 'prior_trainer',
                            'foxglove_bridge'],
                   help='run only these nodes, e.g. `--only simulator --simulators 4` on a '
                   'simulator host')
    p.set_defaults(func=cmd_up)

    p = sub.add_parser('discovery-server',
                       help='run a Fast DDS Discovery Server until Ctrl-C',
                       description='Run the fast-discovery-server of the pinned Fast DDS '
                       'wheels (with the library path they need) on UDP HOST:PORT. Nodes '
                       'started with `diffdesign up --discovery-server HOST:PORT` (or '
                       'ROS_DISCOVERY_SERVER=HOST:PORT) find each other through it alone; it '
                       'may be killed and started again while they run.')
    p.add_argument('address', nargs='?', default='0.0.0.0:11811', metavar='HOST[:PORT]',
                   help='address to listen on (default 0.0.0.0:11811: every interface)')
    p.set_defaults(func=cmd_discovery_server)

    p = sub.add_parser('optimize', help='run an optimisation through the design server',
                       description='Send an Optimize action goal to the design server, show '
                       'progress, print the result and the bag that recorded the run. '
                       'Ctrl-C cancels the goal. Exit status 1 if the run did not succeed.')
    add_task_args(p)
    p.add_argument('--method', default='cem',
                   help='cem | random | adam | cmaes | bo | diffusion | diffusion_ps | '
                   'diffusion_refine (default cem)')
    p.add_argument('--budget', type=int, default=256, help='simulator calls (default 256)')
    p.add_argument('--seed', type=int, default=0, help='run seed (default 0)')
    p.add_argument('--backend', default='', help="ground_truth | learned ('' = default)")
    p.add_argument('--options', help='method options as JSON, e.g. \'{"population": 32}\'')
    _add_up_args(p, 'bring the nodes up for this run and stop them afterwards')
    p.add_argument('--server-timeout', type=float, default=90.0,
                   help='seconds to wait for the design server (default 90)')
    p.add_argument('--vs', metavar='METHOD',
                   help='then run METHOD on the same task, goal, budget and seed, and print '
                   'both results and their difference (e.g. --method diffusion_refine --vs '
                   'cmaes)')
    p.add_argument('--vs-options', help='options of the --vs method as JSON')
    p.add_argument('--png', help='render the best design (ground truth) to a PNG (the --vs '
                   "method's to PNG_<method>.png)")
    p.add_argument('--json', action='store_true', help='print the result as JSON')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=cmd_optimize)

    p = sub.add_parser('bootstrap', help='cold start: runs, a prior, served (a task without one)',
                       description='Cold start for a task that has no prior (a scene of '
                       'your own): send --runs optimisation goals of it to the design server '
                       '(CMA-ES from the flat tool by default; goals c drawn from its goal '
                       'range where it has one, else run seeds 0..N-1), train a prior on their '
                       'bags, and write it as the next version in --prior-dir: a design server '
                       'whose prior_dir is that folder serves it to the next diffusion goal, '
                       'no restart. Run it on the design server\'s host (it reads the bags).')
    add_task_args(p, goal=False)
    p.add_argument('--runs', type=int, default=8, help='optimisation goals (default 8)')
    p.add_argument('--method', default='cmaes', help='their optimiser (default cmaes)')
    p.add_argument('--budget', type=int, default=256, help='simulator calls a goal (256)')
    p.add_argument('--options', help='method options as JSON')
    p.add_argument('--steps', type=int, default=4000, help='training steps (default 4000)')
    p.add_argument('--prior-dir', default='priors',
                   help="the design server's prior_dir (default priors, the prior_trainer's "
                   'weights_dir)')
    _add_up_args(p, 'bring the nodes up (design server with prior_dir = --prior-dir) for it')
    p.add_argument('--json', action='store_true', help='print the result as JSON')
    p.add_argument('--quiet', action='store_true', help='no progress bars')
    p.set_defaults(func=cmd_bootstrap)

    p = sub.add_parser('replay', help='republish a recorded run on its topics',
                       description='Publish every message of a run bag on its recorded topic '
                       'with the recorded timing (like `ros2 bag play`), for nodes that '
                       'consume runs, e.g. online retraining.')
    p.add_argument('bag', help='bag directory')
    p.add_argument('--rate', type=float, default=1.0,
                   help='speed factor (default 1 = recorded timing; 0 = as fast as possible)')
    p.add_argument('--wait-subscribers', type=int, default=0, metavar='N',
                   help='first wait until every topic has N subscriptions')
    p.add_argument('--wait-timeout', type=float, default=30.0, help='seconds for that wait')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser('dataset', help='generate run bags or build a training set from bags',
                       description='generate: a campaign of optimisation runs from flat tools '
                       '(tasks x goals c x methods x seeds), each recorded to OUT/<run_id>/, '
                       'resumable. build: read bags into an .npz training set (designs, '
                       'energies, task, goal c, cost percentile within its task and c) with '
                       'the paper\'s filters.')
    dsub = p.add_subparsers(dest='what', required=True)
    g = dsub.add_parser('generate', help='run a campaign of recorded optimisations')
    g.add_argument('--out', required=True, help='bag directory of the campaign')
    g.add_argument('--tasks', nargs='+',
                   help='table tasks (default contain contain_shift, none with --task-file '
                   'or --scenes)')
    g.add_argument('--task-file', nargs='+', metavar='FILE',
                   help='tasks of your own (definition files), recorded with their definitions')
    g.add_argument('--methods', nargs='+', default=['cem'])
    g.add_argument('--goals', type=int, default=8, help='goals c per task that has one')
    g.add_argument('--goal-box', type=float, nargs=4, metavar=('X_LO', 'X_HI', 'Y_LO', 'Y_HI'),
                   help='draw the goals c from this box inside the goal range (a campaign '
                   'aimed where a prior is weak) instead of the whole range')
    g.add_argument('--seeds', type=int, default=1, help='runs per task, c and method')
    g.add_argument('--first-seed', type=int, default=0,
                   help='run seeds are FIRST_SEED .. FIRST_SEED + SEEDS - 1 (default 0)')
    g.add_argument('--budget', type=int, default=64, help='simulator calls per run')
    g.add_argument('--backend', default='ground_truth', help='ground_truth | learned')
    g.add_argument('--options', help='method options by method as JSON, e.g. '
                   '\'{"cem": {"population": 16}}\' (init defaults to flat)')
    g.add_argument('--seed', type=int, default=0,
                   help='seed of the draw of the goals c (and of --scenes)')
    g.add_argument('--scenes', type=int, default=0, metavar='N',
                   help='run on N generated scenes of --family instead of --tasks '
                   '(physics/scenes.py; each recorded with its definition)')
    from diffdesign_ros.physics.scenes import FAMILIES  # noqa: PLC0415

    g.add_argument('--family', choices=list(FAMILIES),
                   help='scene family of --scenes: chain16 (the default: no tool shift, 16 '
                   'joint angles) or chain16_shift (the same scenes with the shift on: 18 '
                   'dimensions)')
    g.add_argument('--quiet', action='store_true', help='no progress bar')
    g.set_defaults(func=cmd_dataset)
    b = dsub.add_parser('build', help='read bags into a training set (.npz)')
    b.add_argument('bags', nargs='+', help='run bag directories')
    b.add_argument('--out', required=True, help='output .npz')
    b.add_argument('--max-energy', type=float, help='keep energies <= this')
    b.add_argument('--max-percentile', type=float,
                   help='keep cost percentiles (within task and c, 0 = best) <= this')
    b.add_argument('--tasks', default='both', choices=['both', 'matching', 'non-matching'],
                   help='keep the target task, the others, or both (default)')
    b.add_argument('--target-task', help='the target task of --tasks matching/non-matching')
    b.add_argument('--allow-incomplete', action='store_true',
                   help='use runs without a recorded result (killed), else they are an error')
    b.set_defaults(func=cmd_dataset)

    p = sub.add_parser('baselines', help='Adam and CEM curves on held-out Contain tasks',
                       description='Run Adam and CEM from random designs through the learned '
                       'simulator on held-out Contain tasks (without and with shift), track '
                       'the best energy against simulator calls, re-score the best designs on '
                       'the ground truth, and write baselines.{json,md,png} to --out. Every '
                       'finished run is kept in --out/runs/ and reused when the command is run '
                       'again with the same settings, so a long campaign can be stopped and '
                       'continued.')
    p.add_argument('--tasks', type=int, default=8, help='held-out goals c per variant')
    p.add_argument('--budget', type=int, default=1000, help='simulator calls per run')
    p.add_argument('--variants', nargs='+', default=['contain', 'contain_shift'])
    p.add_argument('--methods', nargs='+', default=['adam', 'cem'])
    p.add_argument('--backends', nargs='+', metavar='METHOD=BACKEND',
                   help='backend a method optimises on: learned (default; adam needs it) or '
                   'ground_truth, e.g. cem=ground_truth; the best designs are re-scored on '
                   'the other backend')
    p.add_argument('--budgets', nargs='+', metavar='METHOD=CALLS',
                   help='calls per run of a method, <= --budget (e.g. adam=96 where the '
                   'learned gradients are too slow for --budget calls)')
    p.add_argument('--options', help='method options by method as JSON, replacing the '
                   'defaults per method, e.g. \'{"adam": {"batch": 4, "lr": 0.03}}\' '
                   '(default adam batch 8 lr 0.03, cem population 16; init is random)')
    p.add_argument('--seed', type=int, default=4242, help='seed of the held-out goals')
    p.add_argument('--goals', type=int, nargs='+', metavar='I',
                   help='only the held-out goals with these indices (0 .. --tasks - 1) of each '
                   'variant, to split a campaign over processes or machines sharing --out; '
                   'the table and plot then cover those runs only (run --report without '
                   '--goals for the whole campaign)')
    p.add_argument('--weights', help='learned simulator weights (default: shipped)')
    p.add_argument('--bags', help='also record every run to a bag in this directory')
    p.add_argument('--out', default='out/baselines', help='output directory')
    p.add_argument('--report', action='store_true',
                   help='run nothing: build the table and plot from the finished runs in '
                   '<out>/runs alone and name the missing ones (a campaign in progress)')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=cmd_baselines)

    p = sub.add_parser('bag', help='inspect recorded run bags, plot and render them',
                       description='info BAG: the run (goal, iterations, result) and its '
                       'recorded topics. plot BAG... --png FILE: best energy against '
                       'simulator calls, one line a run, labelled by method and budget. '
                       'render BAG --png/--gif FILE: the best design\'s recorded rollout '
                       '(final state: the picture `simulate --png` draws of that design; every '
                       'frame: a GIF). From the bags alone, no simulator.')
    p.add_argument('what', choices=['info', 'plot', 'render'])
    p.add_argument('bags', nargs='+', metavar='BAG', help='bag directories')
    p.add_argument('--png', help='plot: the PNG to write; render: the final state as PNG')
    p.add_argument('--gif', help='render: every recorded frame as an animated GIF')
    p.add_argument('--stride', type=int, default=2,
                   help='render --gif: draw every n-th frame (default 2)')
    p.set_defaults(func=cmd_bag)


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
