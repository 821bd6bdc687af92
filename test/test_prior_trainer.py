"""Retraining the prior from runs: the collector, fine-tuning, versioned weights, the node.

Core tests need no ROS: bags come from a small campaign on a stub simulator, the prior is a
tiny one trained here. The weight-write tests kill a forked writer with SIGKILL at each file
step. Over real DDS (``run_domain(4)``): a prior_trainer node beside the node graph, a replay
of a recorded run, a ``~/retrain`` call, then a diffusion goal on the new version.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from diffdesign_ros.bags import BagError, BagWriter, RunRecorder, read_run
from diffdesign_ros.bags.dataset import build_dataset
from diffdesign_ros.bags.typestore import default_typestore
from diffdesign_ros.diffusion import collect, finetune, versions
from diffdesign_ros.diffusion.collect import ExampleCollector, RunRejected, TaskKey
from diffdesign_ros.diffusion.finetune import PriorTrainer
from diffdesign_ros.diffusion.prior import Prior, load_prior
from diffdesign_ros.diffusion.versions import latest_version, pointer_path, write_version
from diffdesign_ros.experiments.campaign import CampaignConfig, run_campaign
from diffdesign_ros.optim.run import RunSpec, new_run_id, run_optimization
from diffdesign_ros.physics.tasks import load_task

ROOT = Path(__file__).resolve().parents[1]
CHILD = ROOT / 'test' / 'prior_trainer_child.py'


class StubSimulator:
    """A cheap smooth energy per goal c (the collection logic does not need MPM)."""

    def energy(self, task, designs):
        """Return a quadratic bowl whose centre depends on the goal c."""
        c = np.asarray(task.goal if task.goal is not None else (0.5, 0.2))
        centre = 0.3 * np.sin(np.arange(designs.shape[1]) + 10 * c[0])
        return ((designs - centre) ** 2).sum(1) - 1.0


def _campaign(out: Path, backend: str = 'ground_truth', goals: int = 3) -> list[Path]:
    """Three CEM runs on Contain, 2 iterations of 8 designs each (48 examples)."""
    cfg = CampaignConfig(tasks=('contain',), methods=('cem',), goals_per_task=goals,
                         budget=16, backend=backend, options={'cem': {'population': 8}})
    run_campaign(cfg, out, progress=False, simulator=StubSimulator())
    return sorted(p for p in out.iterdir() if (p / 'metadata.yaml').is_file())


def _record(out: Path, backend: str, goals) -> list[Path]:
    """Record a random-search run per goal c (2 iterations of 8), run ids of the design server."""
    task = load_task('contain')
    paths = []
    for goal in goals:
        spec = RunSpec(task='contain', goal=goal, backend=backend, method='random', budget=16,
                       options={'batch': 8})
        run_id = new_run_id(spec.method, spec.task)
        recorder = RunRecorder(out / run_id, spec, run_id)
        posed = task.with_goal(goal)

        def evaluate(x, _iteration, posed=posed):
            return StubSimulator().energy(posed, x), len(x)

        run_optimization(spec, posed, evaluate, observers=(recorder,), run_id=run_id)
        paths.append(recorder.path)
    return paths


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """Bags of a ground-truth campaign (3 runs) and of learned-backend runs (3)."""
    root = tmp_path_factory.mktemp('bags')
    return {'gt': _campaign(root / 'gt'),
            'learned': _record(root / 'learned', 'learned', [(0.4, 0.2), (0.5, 0.2),
                                                             (0.6, 0.2)])}


@pytest.fixture(scope='module')
def prior_file(bags, tmp_path_factory):
    """Train a tiny Contain prior on the ground-truth campaign (seconds on one thread)."""
    import torch

    from diffdesign_ros.diffusion.train import PriorTrainConfig, train_prior

    torch.set_num_threads(1)
    cfg = PriorTrainConfig(steps=40, batch=32, hidden=16, layers=1, embed=8, val_goals=0,
                           val_every=40)
    prior = train_prior(build_dataset(bags['gt']), cfg, tmp_path_factory.mktemp('run'),
                        progress=False)
    return prior.save(tmp_path_factory.mktemp('prior') / 'prior_contain.pt')


def _collector(**kw) -> ExampleCollector:
    return ExampleCollector(collect.CollectorConfig(task_names=('contain',), dim=16, **kw))


def _messages(log):
    """Return the run as the trainer hears it: (kind, args) per message, recorded order."""
    task = TaskKey(log.task, tuple(log.goal), log.backend)
    out = [('goal', (task, log.method, log.budget, log.seed))]
    for it in log.iterations:
        out.append(('candidates', (log.run_id, it.iteration, task, it.designs)))
        out.append(('energies', (log.run_id, it.iteration, task, it.energies)))
    r = log.result
    out.append(('result', (r['error_code'], r['iterations'], r['best_energy'], r['best_design'],
                           r['bag_path'])))
    return out


def _feed(col: ExampleCollector, messages) -> None:
    for kind, args in messages:
        getattr(col, f'on_{kind}')(*args)


# -------------------------------------------------------------------------------- collector
def test_duplicates_count_once_and_collected_examples_are_dataset_builds(bags):
    col = _collector()
    assert sum(col.add_bag(b) for b in bags['gt']) == 48 == col.new_examples
    assert sum(col.add_bag(b) for b in bags['gt']) == 0  # the same bags again: nothing new
    assert col.new_examples == 48 and col.stats['duplicates'] >= 3 * 2 * 2
    # the same examples, percentiles and rows as `dataset build` of those bags
    mine, theirs = col.dataset(), build_dataset(bags['gt'])
    for name in ('designs', 'energies', 'percentiles', 'goals', 'iteration', 'task_index'):
        np.testing.assert_array_equal(getattr(mine, name), getattr(theirs, name), name)
    assert [r['run_id'] for r in mine.runs] == [r['run_id'] for r in theirs.runs]

    # live order over DDS: every topic on its own, so energies may overtake their batch and
    # the result its last energies; a replay of the same bag twice adds nothing either
    live = _collector()
    for bag in bags['gt']:
        msgs = _messages(read_run(bag))
        goal, rest, result = msgs[0], msgs[1:-1], msgs[-1]
        swapped = [m for pair in zip(rest[1::2], rest[::2], strict=True) for m in pair]
        _feed(live, [goal, *swapped[:-1], result, swapped[-1]])
        _feed(live, msgs)  # replayed again
    assert live.new_examples == 48 and live.stats['runs'] == 3
    np.testing.assert_array_equal(live.dataset().percentiles, theirs.percentiles)
    assert [r.method for r in live.runs()] == ['cem'] * 3


def test_foreign_truncated_and_mismatched_runs_are_reported_and_nothing_learned(
        bags, prior_file, tmp_path):
    col = _collector()
    # a bag of other topics, a cut MCAP file: read_run's errors, naming the bag
    store = default_typestore()
    with BagWriter(tmp_path / 'foreign', store=store) as w:
        w.add_topic('/chatter', 'std_msgs/msg/String')
        w.write('/chatter', {'data': 'hello'})
    with pytest.raises(BagError, match='not a diffdesign run'):
        col.add_bag(tmp_path / 'foreign')
    cut = tmp_path / 'cut'
    import shutil

    shutil.copytree(bags['gt'][0], cut)
    mcap = next(cut.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(BagError, match='unreadable bag'):
        col.add_bag(cut)
    # a killed run (no result): truncated; a result counting iterations that never came
    spec = RunSpec(task='contain', goal=(0.5, 0.2), backend='ground_truth', method='random',
                   budget=16, options={'batch': 8})
    recorder = RunRecorder(tmp_path / 'killed', spec, 'killed-run')

    class Killed:  # records every iteration, dies before the result
        def __getattr__(self, name):
            return getattr(recorder, name)

        def on_result(self, result):
            recorder.bag.close()

    run_optimization(spec, load_task('contain'), lambda x, i: (StubSimulator().energy(
        load_task('contain'), x), len(x)), observers=(Killed(),), run_id='killed-run')
    assert not read_run(tmp_path / 'killed').complete
    with pytest.raises(RunRejected, match='truncated.*no recorded result'):
        col.add_bag(tmp_path / 'killed')
    log = read_run(bags['gt'][1])
    msgs = _messages(log)
    _feed(col, msgs[:-3] + msgs[-1:])  # the last iteration lost: the result waits for it
    assert col.new_examples == 0
    (report,) = col.expire(now=time.monotonic() + 60)
    assert report.kind == 'truncated' and log.run_id in str(report)
    # mismatched: another task, another design size; foreign: an unknown task, no run id
    for task, dim, kind in (('ramp', 16, 'mismatched'), ('contain', 18, 'mismatched'),
                            ('no_such_task', 16, 'foreign')):
        with pytest.raises(RunRejected, match=kind) as exc:
            col.on_candidates(f'run-{task}-{dim}', 0, TaskKey(task), np.zeros((4, dim)))
        assert exc.value.kind == kind
    with pytest.raises(RunRejected, match='foreign'):
        col.on_energies('', 0, TaskKey('contain'), np.zeros(4))
    # nothing was learned: no run, no example, and a retrain refuses to write a version
    assert col.runs() == [] and col.new_examples == 0 and col.stats['examples'] == 0
    trainer = PriorTrainer(tmp_path / 'w', 'contain', initial_weights=str(prior_file))
    with pytest.raises(BagError):
        trainer.collector.add_bag(tmp_path / 'foreign')
    with pytest.raises(RunRejected):
        trainer.collector.add_bag(tmp_path / 'killed')
    with pytest.raises(ValueError, match='no run'):
        trainer.retrain()
    assert latest_version(tmp_path / 'w', 'contain') is None
    assert not list((tmp_path / 'w').glob('*.pt'))


def test_only_ground_truth_energies_are_kept_unless_told_otherwise(bags):
    col = _collector()
    with pytest.raises(RunRejected, match="backend 'learned'") as exc:
        col.add_bag(bags['learned'][0])
    assert exc.value.kind == 'backend' and col.new_examples == 0
    col.add_bag(bags['gt'][0])
    assert col.new_examples == 16
    # a run that names no backend used the evaluator's default_backend
    log = read_run(bags['gt'][1])
    log.backend, log.run_id = '', 'no-backend'
    assert _collector().add_run(log) == 16
    with pytest.raises(RunRejected, match='backend'):
        _collector(default_backend='learned').add_run(log)
    both = _collector(backends=('ground_truth', 'learned'))
    assert sum(both.add_bag(b) for b in bags['learned'] + bags['gt']) == 96


# -------------------------------------------------------------------------------- retrain
def test_a_retrain_writes_a_new_version_whose_file_loads(bags, prior_file, tmp_path):
    fine = finetune.FinetuneConfig(steps=60, batch=32, lr=3e-3, ema=0.9)
    trainer = PriorTrainer(tmp_path / 'w', 'contain', initial_weights=str(prior_file),
                           retrain_every=30, finetune=fine)
    assert trainer.version is None and not trainer.due()
    trainer.collector.add_bag(bags['gt'][0])
    assert not trainer.due()
    trainer.collector.add_bag(bags['gt'][1])
    assert trainer.due()
    v1 = trainer.retrain()
    assert v1.version == 1 and v1.path == tmp_path / 'w' / 'prior_contain_v0001.pt'
    assert not trainer.due() and trainer.collector.new_examples == 0
    assert latest_version(tmp_path / 'w', 'contain') == v1
    loaded = load_prior(str(v1.path), 'contain')
    base = Prior.load(prior_file)
    assert loaded.meta['finetune'][-1]['examples'] == 32
    # it learned: the denoising loss on the collected examples (fixed noise) went down
    from diffdesign_ros.diffusion.train import examples_from, validation_loss

    ex = examples_from(trainer.collector.dataset())[0]
    before, after = (validation_loss(p.model, p.sde, ex) for p in (base, loaded))
    assert after < 0.9 * before, (before, after)
    task = load_task('contain')
    assert loaded.sample(task, 4, steps=4).shape == (4, 16)
    # the next round starts from version 1; a trainer started later resumes from it
    trainer.collector.add_bag(bags['gt'][2])
    v2 = trainer.retrain()
    assert v2.version == 2 and len(Prior.load(v2.path).meta['finetune']) == 2
    assert PriorTrainer(tmp_path / 'w', 'contain').version == v2
    assert json.loads(pointer_path(tmp_path / 'w', 'contain').read_text())['version'] == 2
    assert json.loads(v2.to_json())['path'] == str(v2.path)


def test_the_same_fine_tuning_on_the_same_data_writes_the_same_file(bags, prior_file,
                                                                    tmp_path):
    import hashlib
    import time as clock

    import torch

    fine = finetune.FinetuneConfig(steps=20, batch=32, seed=3)
    ds = build_dataset(bags['gt'])
    base = Prior.load(prior_file)
    torch.set_num_threads(1)
    first = finetune.finetune_prior(base, ds, fine).save(tmp_path / 'a.pt')
    clock.sleep(1.1)  # a clock in the file would differ now
    second = finetune.finetune_prior(base, ds, fine).save(tmp_path / 'b.pt')
    digest = [hashlib.sha256(p.read_bytes()).hexdigest() for p in (first, second)]
    assert digest[0] == digest[1]
    # the round names its data; other data name another
    other = finetune.finetune_prior(base, build_dataset(bags['gt'][:2]), fine)
    assert other.meta['finetune'][-1]['data'] != Prior.load(first).meta['finetune'][-1]['data']


def test_a_fine_tuning_round_records_its_top_design_share_only_when_it_uses_one(bags,
                                                                               prior_file):
    ds = build_dataset(bags['gt'])
    base = Prior.load(prior_file)
    plain = finetune.finetune_prior(base, ds, finetune.FinetuneConfig(steps=5, batch=16))
    assert 'top_share' not in plain.meta['finetune'][-1]  # rounds without keep their records
    top = finetune.finetune_prior(base, ds, finetune.FinetuneConfig(
        steps=5, batch=16, top_percentile=0.1, top_share=0.5))
    assert top.meta['finetune'][-1]['top_share'] == 0.5
    assert top.meta['finetune'][-1]['top_percentile'] == 0.1
    with pytest.raises(ValueError, match='set both or neither'):
        finetune.finetune_prior(base, ds, finetune.FinetuneConfig(steps=5, top_share=0.5))


# -------------------------------------------------------------------------------- SIGKILL
def _write_until_killed(weights_dir: Path, prior: Prior, kill_at: int) -> int:
    """Write one version in a forked child that SIGKILLs itself before its ``kill_at``-th step.

    The steps are every ``os.fsync`` and ``os.replace`` of a version write (weights file:
    fsync, replace, fsync of the folder; then the pointer the same way). Killed before the
    fsync of a file, the child first cuts that file to half (a write in progress). Returns
    the number of steps of a write that was not killed, -1 if the child was killed.
    """
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read_end)
        try:
            steps = {'n': 0}
            real_fsync, real_replace = os.fsync, os.replace
            tmps = []

            def step() -> None:
                steps['n'] += 1
                if steps['n'] == kill_at:
                    for tmp in tmps:
                        if os.path.exists(tmp):
                            os.truncate(tmp, os.path.getsize(tmp) // 2)
                    os.kill(os.getpid(), signal.SIGKILL)

            class _Os:
                def __getattr__(self, name):
                    return getattr(os, name)

                @staticmethod
                def fsync(fd):
                    path = os.readlink(f'/proc/self/fd/{fd}')
                    tmps[:] = [path] if os.path.isfile(path) else []  # a file, not the folder
                    step()
                    return real_fsync(fd)

                @staticmethod
                def replace(src, dst):
                    tmps.clear()
                    step()
                    return real_replace(src, dst)

            versions.os = _Os()
            write_version(weights_dir, 'contain', prior)
            os.write(write_end, str(steps['n']).encode())
        finally:
            os._exit(0)
    os.close(write_end)
    _, status = os.waitpid(pid, 0)
    with os.fdopen(read_end) as f:
        reported = f.read()
    killed = os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    assert killed or (os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0), status
    return -1 if killed else int(reported)


def test_a_sigkill_at_any_step_of_a_weight_write_leaves_the_last_good_version(
        prior_file, tmp_path):
    prior = Prior.load(prior_file)
    clean = tmp_path / 'clean'
    assert _write_until_killed(clean, prior, 0) == 6  # 2 files x (fsync, replace, fsync dir)
    assert latest_version(clean, 'contain').version == 1
    for k in range(1, 7):
        w = tmp_path / f'killed_{k}'
        write_version(w, 'contain', prior)  # version 1: the last good weights
        assert _write_until_killed(w, prior, k) == -1
        v = latest_version(w, 'contain')
        # the pointer is the commit: before its replace the old version stands, after it the new
        assert v.version == (2 if k == 6 else 1), (k, v)
        assert load_prior(str(v.path), 'contain').dim == 16
        # a cut temporary file is never a version a reader can name
        assert all(p.name.startswith('.') for p in w.glob('*.tmp')), k
        # the next write takes a number no killed write used, and commits
        v3 = write_version(w, 'contain', prior)
        assert v3.version == (3 if k >= 3 else 2), (k, v3)
        assert latest_version(w, 'contain') == v3 and Prior.load(v3.path).dim == 16


def test_a_reader_polling_during_writes_never_loads_a_half_written_file(prior_file, tmp_path):
    prior = Prior.load(prior_file)
    w = tmp_path / 'w'
    write_version(w, 'contain', prior)
    pid = os.fork()
    if pid == 0:
        try:
            real_fsync = os.fsync

            class _SlowDisk:  # every fsync takes 20 ms: a reader gets to look in between
                def __getattr__(self, name):
                    return getattr(os, name)

                @staticmethod
                def fsync(fd):
                    time.sleep(0.02)
                    return real_fsync(fd)

            versions.os = _SlowDisk()
            for _ in range(20):
                write_version(w, 'contain', prior)
        finally:
            os._exit(0)
    seen = []
    while True:
        done = os.waitpid(pid, os.WNOHANG)[0] == pid
        v = latest_version(w, 'contain')  # verifies size and SHA-256 against the pointer
        assert Prior.load(v.path).dim == 16
        seen.append(v.version)
        if done:
            break
    assert seen == sorted(seen) and seen[-1] == 21
    # the reader read while the writer wrote: it saw versions between the first and the last
    assert len(set(seen)) > 2 and min(seen) < 21, sorted(set(seen))


# -------------------------------------------------------------------------------- CLI
def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'diffdesign_ros.cli', *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, 'OMP_NUM_THREADS': '1'})


def test_train_prior_bags_reads_like_dataset_build_and_bad_bags_exit_2(
        bags, prior_file, tmp_path):
    folder = bags['gt'][0].parent  # a folder of bags stands for its bags
    out = tmp_path / 'tuned.pt'
    proc = _cli('train', 'prior', '--bags', str(folder), '--init-from', str(prior_file),
                '--out', str(out), '--steps', '5', '--batch', '8', '--quiet')
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.splitlines()[-1])['examples'] == 48
    assert Prior.load(out).meta['finetune'][-1]['examples'] == 48
    (tmp_path / 'empty').mkdir()
    cut = tmp_path / 'cut'
    import shutil

    shutil.copytree(bags['gt'][0], cut)
    mcap = next(cut.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[:200])
    for bad, why in ((tmp_path / 'empty', 'no metadata.yaml'), (cut, 'unreadable bag')):
        proc = _cli('train', 'prior', '--bags', str(bags['gt'][1]), str(bad), '--out',
                    str(tmp_path / 'x.pt'), '--steps', '1', '--quiet', timeout=120)
        assert proc.returncode == 2, (proc.stdout, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and why in lines[0] and str(bad) in lines[0], lines
    assert not (tmp_path / 'x.pt').exists()


# -------------------------------------------------------------------------------- over DDS
def test_a_replayed_run_reaches_the_trainer_and_the_next_goal_uses_its_new_version(
        install_prefix, bags, prior_file, tmp_path):
    """Replay -> prior_trainer -> ``~/retrain`` -> version 1 -> a diffusion goal's bag names it.

    The design server (``prior_dir`` = the trainer's ``weights_dir``) runs beside the trainer
    and is never restarted.
    """
    import yaml
    from rosutil import dds_env, run_domain
    from test_nodes import run_child

    from diffdesign_ros.nodes.launcher import NodeGraph

    env = dds_env(tmp_path, run_domain(4), OMP_NUM_THREADS='1')
    weights = tmp_path / 'weights'
    log_path = tmp_path / 'prior_trainer.log'
    graph = NodeGraph(log_dir=tmp_path / 'logs', echo=False, env=env, cwd=tmp_path,
                      extra_ros_args={'design_server': ['-p', f'prior_dir:={weights}',
                                                        '-p', f'bag_dir:={tmp_path / "runs"}'],
                                      'evaluator': ['-p', 'mode:=in_process']}).start()
    exe = Path(sys.executable).with_name('prior_trainer')  # what `ros2 run` runs (setup.py)
    assert exe.is_file(), f'{exe} missing: `make setup` installs the entry points'
    with open(log_path, 'w') as log:
        node = subprocess.Popen(
            [str(exe), '--ros-args', '-p', f'weights_dir:={weights}', '-p',
             f'initial_weights:={prior_file}', '-p', 'retrain_every:=0', '-p',
             'finetune_steps:=10', '-p', 'finetune_batch:=16', '-p',
             f"bags:=['{bags['gt'][1]}']"],  # a run heard before a restart
            stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp_path,
            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while '16 examples collected from the bags of' not in log_path.read_text():
            assert node.poll() is None and time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.2)
        bag = bags['gt'][0]
        for _ in range(2):  # the same bag twice: its examples count once
            replay = subprocess.run(
                [sys.executable, '-m', 'diffdesign_ros.cli', 'replay', str(bag), '--rate', '0',
                 '--wait-subscribers', '1', '--quiet'], env=env, cwd=ROOT,
                capture_output=True, text=True, timeout=180)
            assert replay.returncode == 0, replay.stderr[-3000:]
        deadline = time.monotonic() + 60
        while '16 examples collected (32 new)' not in log_path.read_text():
            assert time.monotonic() < deadline, log_path.read_text()[-4000:]
            time.sleep(0.2)
        proc = subprocess.run([sys.executable, str(CHILD)], env=env, cwd=ROOT,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        resp, published = out['response'], json.loads(out['version'])
        assert resp['success'] and resp['version'] == 1, (resp, log_path.read_text()[-3000:])
        assert published['version'] == 1 and published['path'] == resp['path']
        assert '32 examples of 2 runs' in resp['message'], resp
        assert latest_version(weights, 'contain').path == Path(resp['path'])
        assert Prior.load(resp['path']).meta['finetune'][-1]['examples'] == 32
        assert log_path.read_text().count('examples collected (') == 1  # the replay: once

        goal = {'method': 'diffusion', 'budget': 4, 'options_json': '{"batch": 4, "steps": 4}'}
        (res,) = run_child('goals', {'goals': [goal]}, env)['results']
        assert res['error_code'] == 0 and res['calls_used'] == 4, res
        meta = yaml.safe_load((Path(res['bag_path']) / 'metadata.yaml').read_text())
        custom = meta['rosbag2_bagfile_information']['custom_data']
        assert custom['diffdesign.prior_version'] == '1', custom
        assert custom['diffdesign.prior_path'] == resp['path']
        assert json.loads(read_run(res['bag_path']).options_json)['weights'] == resp['path']
    finally:
        node.send_signal(signal.SIGINT)
        try:
            code = node.wait(timeout=60)
        except subprocess.TimeoutExpired:
            node.kill()
            code = node.wait()
        codes = graph.stop()
    assert code == 0, log_path.read_text()[-4000:]
    assert all(c == 0 for c in codes.values()), codes


def test_the_launcher_runs_the_trainer_only_when_asked():
    """`diffdesign up --trainer` adds the prior_trainer process (the node module of its name)."""
    import importlib.util

    from diffdesign_ros.nodes.launcher import NodeGraph

    assert 'prior_trainer' not in NodeGraph().names
    graph = NodeGraph(trainer=True)
    assert graph.names[-1] == 'prior_trainer'
    module = graph.command('prior_trainer')[graph.command('prior_trainer').index('-m') + 1]
    assert module == 'diffdesign_ros.nodes.prior_trainer_node'
    assert importlib.util.find_spec(module) is not None
    # the design server reads the trainer's versions: the shipped weights_dir, or a -p one
    ds = graph.command('design_server')
    assert ds[ds.index('prior_dir:=priors') - 1] == '-p'
    own = NodeGraph(trainer=True, extra_ros_args={'prior_trainer': ['-p', 'weights_dir:=/w']})
    assert 'prior_dir:=/w' in own.command('design_server')
    assert not any(a.startswith('prior_dir') for a in NodeGraph().command('design_server'))
