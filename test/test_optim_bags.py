"""Optimisers and run bags without ROS: budgets, determinism, SIGKILL safety, round trips."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from diffdesign_ros.bags import BagError, RunRecorder, read_run
from diffdesign_ros.bags.recorder import DESIGNS_TYPE, BagWriter
from diffdesign_ros.bags.typestore import build_typestore, default_typestore
from diffdesign_ros.optim import RunSpec, get_method, parse_options, run_optimization
from diffdesign_ros.optim.run import CANCELED, SIMULATION_FAILED, EvaluationError
from diffdesign_ros.physics.tasks import load_task

ROOT = Path(__file__).resolve().parents[1]
TASK = load_task('contain')
TARGET = np.linspace(-0.5, 0.5, TASK.design_dim)


def quadratic(designs: np.ndarray, iteration: int):
    """Return a smooth stand-in energy with its minimum at TARGET (inside the bounds)."""
    return ((designs - TARGET) ** 2).sum(1), len(designs)


class Log:
    """Observer that keeps everything it is told."""

    def __init__(self) -> None:
        """Start empty."""
        self.events = []

    def on_candidates(self, b):
        """Keep the batch."""
        self.events.append(('candidates', b))

    def on_energies(self, b):
        """Keep the batch."""
        self.events.append(('energies', b))

    def on_iteration(self, p):
        """Keep the progress."""
        self.events.append(('iteration', p))

    def on_result(self, r):
        """Keep the result."""
        self.events.append(('result', r))


@pytest.mark.parametrize('method', ['cem', 'random'])
def test_budget_is_spent_exactly_and_accounted(method):
    spec = RunSpec(task='contain', method=method, budget=50, seed=0,
                   options={'population': 16} if method == 'cem' else {'batch': 16})
    log = Log()
    res = run_optimization(spec, TASK, quadratic, observers=(log,))
    assert res.status == 'succeeded' and res.calls_used == 50 and res.iterations == 4
    sizes = [len(b.designs) for kind, b in log.events if kind == 'candidates']
    assert sizes == [16, 16, 16, 2]  # the last batch is cut to the calls left
    kinds = [k for k, _ in log.events]
    assert kinds == ['candidates', 'energies', 'iteration'] * 4 + ['result']
    for kind, b in log.events:
        if kind == 'candidates':
            TASK.validate_designs(b.designs)  # proposals stay within the bounds


def test_cem_improves_and_is_deterministic_under_a_seed():
    spec = RunSpec(task='contain', method='cem', budget=400, seed=7,
                   options={'init': 'random'})
    a = run_optimization(spec, TASK, quadratic)
    b = run_optimization(spec, TASK, quadratic)
    np.testing.assert_array_equal(a.best_design, b.best_design)
    first = quadratic(TASK.random_design(1, seed=7), 0)[0][0]
    assert a.best_energy < 0.25 * first  # measured: 5.39 -> 0.73 in 400 calls
    other = run_optimization(RunSpec(**{**spec.__dict__, 'seed': 8}), TASK, quadratic)
    assert not np.array_equal(other.best_design, a.best_design)


def quadratic_grad(designs: np.ndarray, iteration: int):
    """Return the quadratic's energies, exact gradients and calls."""
    e, n = quadratic(designs, iteration)
    return e, 2 * (designs - TARGET), n


def test_random_search_and_adam_repeat_exactly_under_a_seed():
    for method, options in (('random', {'batch': 8}), ('adam', {'batch': 4, 'lr': 0.05,
                                                                'init': 'random'})):
        spec = RunSpec(task='contain', method=method, budget=64, seed=3, options=options)
        runs = []
        for seed in (3, 3, 4):
            log = Log()
            res = run_optimization(RunSpec(**{**spec.__dict__, 'seed': seed}), TASK,
                                   quadratic, evaluate_grad=quadratic_grad, observers=(log,))
            designs = np.concatenate([b.designs for k, b in log.events if k == 'candidates'])
            runs.append((res, designs))
        (a, xa), (b, xb), (c, xc) = runs
        np.testing.assert_array_equal(xa, xb)  # every batch, not only the best
        np.testing.assert_array_equal(a.best_design, b.best_design)
        assert a.best_energy == b.best_energy and a.calls_used == b.calls_used == 64
        assert not np.array_equal(xa, xc), method  # another seed, another run


def test_adam_descends_with_gradients_and_counts_them():
    spec = RunSpec(task='contain', method='adam', budget=400, seed=1,
                   options={'batch': 4, 'lr': 0.05})
    log = Log()
    res = run_optimization(spec, TASK, None, evaluate_grad=quadratic_grad, observers=(log,))
    first = [b for k, b in log.events if k == 'energies'][0].energies
    assert res.best_energy < 0.05 * first.min()
    assert res.calls_used == res.gradient_calls == 400 and res.iterations == 100
    for kind, b in log.events:
        if kind == 'candidates':
            TASK.validate_designs(b.designs)  # projected onto the bounds
        if kind == 'energies':
            assert b.gradient_calls == b.simulator_calls == 4
    with pytest.raises(ValueError, match='needs gradients'):
        run_optimization(spec, TASK, quadratic)


def test_cem_from_flat_starts_at_the_flat_tool():
    state = get_method('cem').init(TASK, parse_options(get_method('cem'), {'init': 'flat'}), 0)
    np.testing.assert_array_equal(state.mean, TASK.flat_design(1)[0])


@pytest.mark.parametrize('bad, match', [
    ({'method': 'nope'}, 'unknown method'),
    ({'budget': 0}, 'budget must be between 1'),
    ({'budget': 10**9}, 'budget must be between 1'),
    ({'budget': 2.5}, 'integer'),
    ({'options': {'population': 1}}, 'population must be >= 2'),
    ({'options': {'population': 'x'}}, 'must be int'),
    ({'options': {'popsize': 3}}, 'unknown option'),
    ({'options': {'init': 'zeros'}}, "init must be 'flat' or 'random'"),
    ({'method': 'adam', 'options': {'lr': -1.0}}, 'lr must be > 0'),
])
def test_bad_specs_raise_before_anything_runs(bad, match):
    calls = []
    spec = RunSpec(**{'task': 'contain', 'method': 'cem', 'budget': 16, **bad})
    with pytest.raises(ValueError, match=match):
        run_optimization(spec, TASK, lambda x, i: calls.append(1) or quadratic(x, i))
    assert calls == []


def test_stop_and_failure_end_the_run_with_the_best_so_far():
    spec = RunSpec(task='contain', method='cem', budget=1000, options={'population': 8})
    n = {'it': 0}

    def stop():
        return n['it'] >= 3

    def counting(x, i):
        n['it'] = i + 1
        return quadratic(x, i)

    res = run_optimization(spec, TASK, counting, should_stop=stop)
    assert res.status == CANCELED and res.iterations == 3 and res.calls_used == 24
    assert np.isfinite(res.best_energy) and res.best_design.shape == (TASK.design_dim,)

    def failing(x, i):
        if i == 2:
            raise EvaluationError('simulator gone')
        return quadratic(x, i)

    res = run_optimization(spec, TASK, failing)
    assert res.status == SIMULATION_FAILED and 'simulator gone' in res.message
    assert res.iterations == 2

    res = run_optimization(spec, TASK, lambda x, i: (np.full(len(x), np.nan), len(x)))
    assert res.status == SIMULATION_FAILED and 'non-finite' in res.message


def _record(path: Path, spec: RunSpec, evaluate=quadratic):
    rec = RunRecorder(path, spec, 'run-1')
    log = Log()
    res = run_optimization(spec, TASK, evaluate, observers=(rec, log), run_id='run-1')
    return res, log


def _bag_file(bag: Path) -> Path:
    """Return the one MCAP file metadata.yaml lists (a closed bag has exactly one)."""
    import yaml

    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    (name,) = info['relative_file_paths']
    return bag / name


def test_bag_round_trip_equals_the_run(tmp_path):
    spec = RunSpec(task='contain', goal=(0.5, 0.2), method='cem', budget=40, seed=2,
                   options={'population': 8})
    res, log = _record(tmp_path / 'bag', spec)
    run = read_run(tmp_path / 'bag')
    assert run.complete and run.run_id == 'run-1' and run.goal == (0.5, 0.2)
    assert (run.method, run.budget, run.seed) == ('cem', 40, 2)
    assert json.loads(run.options_json) == {'population': 8}
    cands = [b for k, b in log.events if k == 'candidates']
    ens = [b for k, b in log.events if k == 'energies']
    assert len(run.iterations) == len(cands) == 5
    for it, c, e in zip(run.iterations, cands, ens, strict=True):
        np.testing.assert_array_equal(it.designs, c.designs)
        np.testing.assert_array_equal(it.energies, e.energies)
        assert it.stamp_ns == c.stamp_ns and it.compute_seconds == e.compute_seconds
    assert run.result['best_energy'] == res.best_energy
    np.testing.assert_array_equal(run.result['best_design'], res.best_design)
    # a clean close compacts the per-iteration files into one, named as rosbag2 names split
    # files (<bag>_<index>.mcap, the pattern `ros2 bag reindex` looks for)
    mcap = _bag_file(tmp_path / 'bag')
    assert re.fullmatch(r'bag_\d+\.mcap', mcap.name)
    assert sorted(p.name for p in (tmp_path / 'bag').iterdir()) == [mcap.name, 'metadata.yaml']


def test_bag_of_an_older_interface_reads_with_its_own_schema(tmp_path, monkeypatch):
    """A bag recorded before ``gradient_calls`` existed is decoded with the bag's schemas."""
    import shutil

    from diffdesign_ros.bags import recorder
    from diffdesign_ros.bags.typestore import msg_defs_dir

    old = tmp_path / 'old_defs'
    shutil.copytree(msg_defs_dir(), old)
    for f in (old / 'msg' / 'EnergyBatch.msg', old / 'action' / 'Optimize.action'):
        text = f.read_text()
        assert 'uint32 gradient_calls' in text
        f.write_text(text.replace('uint32 gradient_calls\n', ''))
    for name in ('energies_fields', 'result_fields'):
        new_builder = getattr(recorder, name)
        monkeypatch.setattr(recorder, name, lambda *a, _f=new_builder: {
            k: v for k, v in _f(*a).items() if k != 'gradient_calls'})
    spec = RunSpec(task='contain', goal=(0.5, 0.2), method='cem', budget=24, seed=1,
                   options={'population': 8})
    rec = RunRecorder(tmp_path / 'bag', spec, 'old-run', store=build_typestore(old))
    log = Log()
    run_optimization(spec, TASK, quadratic, observers=(rec, log), run_id='old-run')
    run = read_run(tmp_path / 'bag')
    assert run.complete and len(run.iterations) == 3
    ens = [b for k, b in log.events if k == 'energies']
    for it, e in zip(run.iterations, ens, strict=True):
        np.testing.assert_array_equal(it.energies, e.energies)
        assert it.simulator_calls == 8 and it.gradient_calls == 0
    assert run.result['calls_used'] == 24 and run.result['gradient_calls'] == 0


def test_bag_is_read_by_a_second_reader_with_rclpy_hashes(tmp_path):
    """The mcap library (mcap-ros2-support) decodes it; hashes are msg_defs' RIHS01."""
    import yaml
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    spec = RunSpec(task='contain', method='random', budget=12, options={'batch': 4})
    _record(tmp_path / 'bag', spec)
    run = read_run(tmp_path / 'bag')
    with open(_bag_file(tmp_path / 'bag'), 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [(s.name, c.topic, m) for s, c, _, m in reader.iter_decoded_messages()]
    batches = [m for name, _, m in decoded if name == DESIGNS_TYPE]
    assert len(batches) == 3
    for b, it in zip(batches, run.iterations, strict=True):
        np.testing.assert_array_equal(np.reshape(b.data, (b.batch_size, b.dim)), it.designs)
    meta = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    store = build_typestore(ROOT / 'msg_defs')
    for t in info['topics_with_message_count']:
        md = t['topic_metadata']
        assert md['type_description_hash'] == store.hash_rihs01(md['type'])
    assert sum(t['message_count'] for t in info['topics_with_message_count']) == len(decoded)


_KILLED_WRITER = textwrap.dedent('''
    import sys, time
    import numpy as np
    from diffdesign_ros.bags import RunRecorder
    from diffdesign_ros.optim import RunSpec, run_optimization
    from diffdesign_ros.physics.tasks import load_task
    task = load_task('contain')
    spec = RunSpec(task='contain', method='cem', budget=10**5, options={'population': 4})
    rec = RunRecorder(sys.argv[1], spec, 'killed')
    def evaluate(x, i):
        if i >= 5:
            print('ITER', i, flush=True)
            time.sleep(0.05 if i < 8 else 60)  # the parent kills us during iteration 8
        return (x ** 2).sum(1), len(x)
    run_optimization(spec, task, evaluate, observers=(rec,))
''')


def test_sigkill_leaves_every_completed_iteration(tmp_path):
    bag = tmp_path / 'bag'
    proc = subprocess.Popen([sys.executable, '-c', _KILLED_WRITER, str(bag)],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    for line in proc.stdout:
        if line.strip() == 'ITER 8':
            break
    time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    run = read_run(bag)
    assert not run.complete
    assert [it.iteration for it in run.iterations] == list(range(8))


def _record_until_killed(bag: Path, kill_at: int) -> int:
    """Record a 2-iteration run in a forked child that dies at its ``kill_at``-th file step.

    The file steps are every ``os.fsync`` and ``os.replace`` of the recorder (each flush and
    the final compaction write a file and metadata.yaml: data, fsync, rename, fsync of the
    folder). The child ``os._exit``s *before* the step, as a SIGKILL there would leave it,
    with a temporary file cut to half its size. Returns the child's count of steps (it
    finishes when ``kill_at`` is past the last one).
    """
    import diffdesign_ros.bags.recorder as recorder

    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: instrument, record, report
        os.close(read_end)
        steps = {'n': 0}
        real_fsync, real_replace = os.fsync, os.replace

        def step(tmp: str | None = None) -> None:
            steps['n'] += 1
            if steps['n'] == kill_at:
                if tmp is not None and os.path.exists(tmp):
                    os.truncate(tmp, os.path.getsize(tmp) // 2)
                os._exit(137)

        class _Os:
            def __getattr__(self, name):
                return getattr(os, name)

            @staticmethod
            def fsync(fd):
                step()
                return real_fsync(fd)

            @staticmethod
            def replace(src, dst):
                step(str(src))
                return real_replace(src, dst)

        recorder.os = _Os()
        try:
            spec = RunSpec(task='contain', method='random', budget=8, options={'batch': 4})
            run_optimization(spec, load_task('contain'), lambda x, i: ((x ** 2).sum(1), len(x)),
                             observers=(RunRecorder(bag, spec, 'faulted'),))
            os.write(write_end, str(steps['n']).encode())
        finally:
            os._exit(0)
    os.close(write_end)
    _, status = os.waitpid(pid, 0)
    with os.fdopen(read_end) as f:
        reported = f.read()
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) in (0, 137), status
    return int(reported) if reported else -1


def test_a_kill_at_any_file_step_of_a_flush_or_the_compaction_loses_nothing_completed(
        tmp_path):
    total = _record_until_killed(tmp_path / 'clean', 0)
    # flushes: goal and task, 2 iterations, the result; the compaction; 2 files, 3 steps each
    assert total == 30
    done_before: list[int] = []
    for k in range(1, total + 1):
        bag = tmp_path / f'killed_{k}'
        assert _record_until_killed(bag, k) == -1  # it died at step k
        try:
            run = read_run(bag)
        except BagError as exc:  # killed before the first metadata.yaml existed
            assert 'no metadata.yaml' in str(exc) and not done_before, (k, exc)
            continue
        iterations = [it.iteration for it in run.iterations]
        assert iterations == list(range(len(iterations))), (k, iterations)
        assert not done_before or len(iterations) >= done_before[-1], (k, done_before)
        done_before.append(len(iterations))
        if run.complete:
            assert len(iterations) == 2
    assert done_before[-1] == 2 and done_before.count(2) >= 6  # the compaction's steps
    assert read_run(tmp_path / 'clean').complete


def test_truncated_and_foreign_bags_give_clear_errors(tmp_path):
    spec = RunSpec(task='contain', method='random', budget=8, options={'batch': 4})
    _record(tmp_path / 'bag', spec)
    mcap = _bag_file(tmp_path / 'bag')
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(BagError, match='unreadable bag'):
        read_run(tmp_path / 'bag')

    with pytest.raises(BagError, match='no metadata.yaml'):
        read_run(tmp_path)
    with pytest.raises(BagError, match='not a bag directory'):
        read_run(tmp_path / 'missing')

    store = default_typestore()
    with BagWriter(tmp_path / 'foreign', store=store) as w:
        w.add_topic('/chatter', 'std_msgs/msg/String')
        w.write('/chatter', {'data': 'hello'})
    with pytest.raises(BagError, match='not a diffdesign run'):
        read_run(tmp_path / 'foreign')


def test_writer_refuses_to_overwrite(tmp_path):
    (tmp_path / 'bag').mkdir()
    with pytest.raises(BagError, match='exists already'):
        BagWriter(tmp_path / 'bag')


class StubModel:
    """A smooth, differentiable stand-in for the learned simulator (energy depends on c)."""

    def _centre(self, task):
        return 0.3 * np.sin(np.arange(task.design_dim) + 10 * task.goal[0])

    def energy(self, task, designs):
        """Return a quadratic bowl around a goal-dependent centre."""
        return ((designs - self._centre(task)) ** 2).sum(1)

    def energy_and_grad(self, task, designs):
        """Return the energies and their exact gradients."""
        return self.energy(task, designs), 2 * (designs - self._centre(task))


def test_baseline_curves_are_measured_monotone_and_saved(tmp_path):
    from diffdesign_ros.experiments.baselines import (
        BaselineConfig,
        heldout_goals,
        run_baselines,
        save,
    )

    cfg = BaselineConfig(n_tasks=2, budget=64, checkpoints=(16, 32, 64),
                         options={'adam': {'batch': 4, 'lr': 0.05}, 'cem': {'population': 8}})
    model = StubModel()
    summary = run_baselines(cfg, model, ground_truth=model, progress=False,
                            bag_dir=tmp_path / 'bags')
    assert len(summary['runs']) == 2 * 2 * 2
    for r in summary['runs']:
        for kind in ('learned', 'ground_truth'):
            vals = r[kind]
            assert all(b <= a + 1e-12 for a, b in zip(vals, vals[1:], strict=False)), r
        assert r['ground_truth'] == pytest.approx(r['learned'])  # same model both ways here
        assert r['ground_truth'][-1] < r['initial_ground_truth']  # both methods improve
    assert summary['failures']['contain/adam'] == {'failed': 0, 'runs': 2}
    goals = heldout_goals('contain', 2, cfg.seed)
    assert [r['goal'] for r in summary['runs'][:4:2]] == [list(g) for g in goals]
    paths = save(summary, tmp_path / 'out')
    md = paths['md'].read_text()
    assert paths['png'].stat().st_size > 10_000 and '| contain | adam (learned) |' in md
    assert len(list((tmp_path / 'bags').iterdir())) == 8


class OffsetModel(StubModel):
    """A 'ground truth' that disagrees with StubModel by a constant, and counts its calls."""

    def __init__(self):
        """Start counting at zero."""
        self.calls = 0

    def energy(self, task, designs):
        """Return StubModel's energy + 1."""
        self.calls += len(designs)
        return super().energy(task, designs) + 1.0


def test_baselines_per_method_backend_and_budget():
    from diffdesign_ros.experiments.baselines import BaselineConfig, run_baselines, table

    cfg = BaselineConfig(variants=('contain',), n_tasks=2, budget=64, checkpoints=(16, 32, 64),
                         options={'adam': {'batch': 4, 'lr': 0.05}, 'cem': {'population': 8}},
                         backends={'cem': 'ground_truth'}, budgets={'adam': 32})
    gt = OffsetModel()
    summary = run_baselines(cfg, StubModel(), ground_truth=gt, progress=False)
    adam = [r for r in summary['runs'] if r['method'] == 'adam']
    cem = [r for r in summary['runs'] if r['method'] == 'cem']
    for r in adam:  # optimised on the learned model, re-scored on the ground truth
        assert r['backend'] == 'learned' and r['budget'] == 32
        assert r['learned'][-1] is None and r['ground_truth'][-1] is None  # past its budget
        assert r['ground_truth'][:2] == pytest.approx([e + 1 for e in r['learned'][:2]])
    for r in cem:  # optimised on the ground truth, re-scored on the learned model
        assert r['backend'] == 'ground_truth' and r['budget'] == 64
        assert r['learned'] == pytest.approx([e - 1 for e in r['ground_truth']])
        assert r['ground_truth'][-1] < r['initial_ground_truth']
    # CEM's 2 x 64 calls on the ground truth plus Adam's re-scoring (<= 3 designs a run)
    assert 128 < gt.calls <= 128 + 2 * 3
    assert summary['curves']['contain/adam']['ground_truth']['mean'][-1] is None
    assert '| contain | cem (ground_truth) |' in table(summary)
    with pytest.raises(ValueError, match='must be learned or ground_truth'):
        run_baselines(BaselineConfig(backends={'adam': 'quantum'}), StubModel(), gt)
    with pytest.raises(ValueError, match='budget of cem'):
        run_baselines(BaselineConfig(budgets={'cem': 5000}), StubModel(), gt)
    with pytest.raises(ValueError, match='methods not run'):
        run_baselines(BaselineConfig(budgets={'random': 5}), StubModel(), gt)
    with pytest.raises(ValueError, match='must be one of the checkpoints'):
        run_baselines(BaselineConfig(budget=64, checkpoints=(16, 32, 64), budgets={'adam': 10}),
                      StubModel(), gt)
    with pytest.raises(ValueError, match='options of adam'):
        run_baselines(BaselineConfig(options={'adam': 3}), StubModel(), gt)


class CountingModel(StubModel):
    """StubModel that counts the designs it scores (energies and gradients)."""

    def __init__(self):
        """Start counting at zero."""
        self.calls = 0

    def energy(self, task, designs):
        """Count, then return StubModel's energy."""
        self.calls += len(designs)
        return super().energy(task, designs)


def test_baselines_resume_reuses_finished_runs_and_refuses_other_settings(tmp_path):
    from diffdesign_ros.experiments.baselines import BaselineConfig, run_baselines

    cfg = BaselineConfig(variants=('contain',), methods=('cem',), n_tasks=2, budget=32,
                         checkpoints=(16, 32), options={'cem': {'population': 8}})
    runs, bags = tmp_path / 'runs', tmp_path / 'bags'
    model = CountingModel()
    first = run_baselines(cfg, model, ground_truth=model, bag_dir=bags, runs_dir=runs,
                          model_tag='w1', progress=False)
    assert first['reused_runs'] == 0 and model.calls > 0
    assert sorted(p.name for p in runs.iterdir()) == ['baseline-contain-cem-c00.json',
                                                      'baseline-contain-cem-c01.json']
    # a job killed during run c01: its record is missing and its bag is incomplete
    (runs / 'baseline-contain-cem-c01.json').unlink()
    (bags / 'baseline-contain-cem-c01' / 'junk').write_text('x')
    model.calls = 0
    again = run_baselines(cfg, model, ground_truth=model, bag_dir=bags, runs_dir=runs,
                          model_tag='w1', progress=False)
    assert again['reused_runs'] == 1
    assert 32 <= model.calls <= 32 + 3  # one run of 32 calls (+ its re-scoring), not two
    assert again['runs'] == first['runs']  # same seeds, same numbers
    assert again['curves'] == first['curves']
    moved = list((bags / '.partial').iterdir())
    assert len(moved) == 1 and (moved[0] / 'junk').is_file()
    assert not (bags / 'baseline-contain-cem-c01' / 'junk').exists()
    with pytest.raises(ValueError, match='other settings.*model'):
        run_baselines(cfg, model, ground_truth=model, runs_dir=runs, model_tag='w2',
                      progress=False)
    # the model is compared by its hash: the same weights under another file name are reused
    hashed = tmp_path / 'hashed'
    run_baselines(cfg, model, ground_truth=model, runs_dir=hashed, progress=False,
                  model_tag='a.pt sha256:0123')
    model.calls = 0
    same = run_baselines(cfg, model, ground_truth=model, runs_dir=hashed, progress=False,
                         model_tag='copy/b.pt sha256:0123')
    assert same['reused_runs'] == 2 and model.calls == 0
    with pytest.raises(ValueError, match='differ: model'):
        run_baselines(cfg, model, ground_truth=model, runs_dir=hashed, progress=False,
                      model_tag='a.pt sha256:0124')
    other = BaselineConfig(variants=('contain',), methods=('cem',), n_tasks=2, budget=16,
                           checkpoints=(16,), options={'cem': {'population': 8}})
    with pytest.raises(ValueError, match='differ: budget, checkpoints'):
        run_baselines(other, model, ground_truth=model, runs_dir=runs, model_tag='w1',
                      progress=False)
    (runs / 'baseline-contain-cem-c00.json').write_text('{not json')
    with pytest.raises(ValueError, match='not a baseline run record'):
        run_baselines(cfg, model, ground_truth=model, runs_dir=runs, model_tag='w1',
                      progress=False)


def test_baselines_report_only_summarises_finished_runs_and_names_the_missing(tmp_path):
    from diffdesign_ros.experiments.baselines import BaselineConfig, run_baselines, save, table

    cfg = BaselineConfig(variants=('contain',), methods=('adam', 'cem'), n_tasks=2, budget=32,
                         checkpoints=(16, 32), options={'adam': {'batch': 4, 'lr': 0.05},
                                                        'cem': {'population': 8}})
    runs = tmp_path / 'runs'
    with pytest.raises(ValueError, match='report_only needs runs_dir'):
        run_baselines(cfg, StubModel(), ground_truth=StubModel(), report_only=True,
                      progress=False)
    empty = run_baselines(cfg, CountingModel(), report_only=True, runs_dir=runs,
                          model_tag='w1', progress=False)
    assert empty['runs'] == [] and len(empty['missing_runs']) == 4
    assert '| contain | adam (learned) | - | - | 0/0 |' in table(empty)
    model = CountingModel()
    full = run_baselines(cfg, model, ground_truth=model, runs_dir=runs, model_tag='w1',
                         progress=False)
    (runs / 'baseline-contain-adam-c01.json').unlink()
    (runs / 'baseline-contain-cem-c00.json').unlink()
    model.calls = 0
    part = run_baselines(cfg, model, ground_truth=model, runs_dir=runs, model_tag='w1',
                         report_only=True, progress=False)
    assert model.calls == 0  # nothing was run
    assert part['missing_runs'] == ['baseline-contain-cem-c00', 'baseline-contain-adam-c01']
    assert part['runs'] == [full['runs'][0], full['runs'][3]]
    assert part['failures']['contain/adam']['runs'] == 1
    assert part['curves']['contain/adam']['ground_truth']['mean'] == full['runs'][0][
        'ground_truth']
    paths = save(part, tmp_path / 'out')
    assert '| 0/1 |' in paths['md'].read_text() and paths['png'].stat().st_size > 10_000
    gain = full['runs'][0]['initial_ground_truth'] - full['runs'][0]['ground_truth'][-1]
    assert part['gains']['contain/adam']['mean'] == pytest.approx(gain)
    assert f'| {gain:.3f} +- 0.000 | ' in table(part)


def test_fisher_exact_one_sided_matches_hand_counts():
    from math import comb

    from diffdesign_ros.experiments.baselines import (
        BaselineConfig,
        fisher_greater,
        summarise,
        table,
    )

    # 3 of 8 fail against 1 of 8: P(X >= 3), X ~ Hypergeom(16 runs, 4 failed, 8 drawn)
    assert fisher_greater(3, 8, 1, 8) == pytest.approx(
        (comb(4, 3) * comb(12, 5) + comb(4, 4) * comb(12, 4)) / comb(16, 8))
    assert fisher_greater(0, 8, 5, 8) == 1.0  # no failure is never evidence of more failures
    assert fisher_greater(8, 8, 0, 8) == pytest.approx(1 / comb(16, 8))
    assert fisher_greater(1, 0, 0, 3) is None
    cfg = BaselineConfig(methods=('adam',), n_tasks=2, budget=16, checkpoints=(16,))
    runs = [{'variant': v, 'method': 'adam', 'initial_ground_truth': -0.2,
             'ground_truth': [e], 'learned': [e]}
            for v, e in (('contain', -0.3), ('contain', -0.3), ('contain_shift', -0.2),
                         ('contain_shift', -0.3))]
    summary = summarise(cfg, runs)
    assert summary['shift_failures']['adam']['with_shift'] == {'failed': 1, 'runs': 2}
    assert summary['shift_failures']['adam']['p_one_sided'] == pytest.approx(0.5)
    assert 'adam failed in 1/2 runs with shift and 0/2 without' in table(summary)


def test_baselines_goal_selection_splits_a_campaign(tmp_path):
    """Two calls on disjoint goals fill one runs dir; together they equal the whole campaign."""
    from diffdesign_ros.experiments.baselines import BaselineConfig, run_baselines

    cfg = BaselineConfig(variants=('contain', 'contain_shift'), methods=('cem',), n_tasks=3,
                         budget=16, checkpoints=(16,), options={'cem': {'population': 8}})
    runs = tmp_path / 'runs'
    model = CountingModel()
    one = run_baselines(cfg, model, ground_truth=model, runs_dir=runs, model_tag='w1',
                        progress=False, goals=[1])
    assert sorted(p.stem for p in runs.iterdir()) == ['baseline-contain-cem-c01',
                                                      'baseline-contain_shift-cem-c01']
    assert [r['variant'] for r in one['runs']] == ['contain', 'contain_shift']
    run_baselines(cfg, model, ground_truth=model, runs_dir=runs, model_tag='w1',
                  progress=False, goals=(0, 2))
    model.calls = 0
    whole = run_baselines(cfg, model, ground_truth=model, runs_dir=runs, model_tag='w1',
                          report_only=True, progress=False)
    assert whole['missing_runs'] == [] and len(whole['runs']) == 6 and model.calls == 0
    alone = run_baselines(cfg, model, ground_truth=model, runs_dir=tmp_path / 'alone',
                          model_tag='w1', progress=False)
    assert whole['runs'] == alone['runs']  # a split campaign is the same campaign
    for bad in ([3], [-1], []):
        with pytest.raises(ValueError, match='goals must be a non-empty selection of 0..2'):
            run_baselines(cfg, model, ground_truth=model, runs_dir=runs, progress=False,
                          goals=bad)


def test_pytest_process_refuses_to_reexecute():
    """The conftest guard: a re-exec here would run the suite into pytest's captured output."""
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment

    try:
        import diffdesign_msgs.msg  # noqa: F401
    except ImportError:
        with pytest.raises(RuntimeError, match='cannot re-execute'):
            ensure_ros_environment()
    else:
        pytest.skip('diffdesign_msgs importable in this process: nothing to re-execute')


def test_baselines_skip_a_run_another_process_has_claimed(tmp_path):
    """A run in progress elsewhere is neither repeated nor has its bag moved aside."""
    import socket

    from diffdesign_ros.experiments.baselines import BaselineConfig, run_baselines
    from diffdesign_ros.experiments.claims import claim, claim_path

    cfg = BaselineConfig(variants=('contain',), methods=('cem',), n_tasks=2, budget=16,
                         checkpoints=(16,), options={'cem': {'population': 8}})
    runs, bags = tmp_path / 'runs', tmp_path / 'bags'
    (bags / 'baseline-contain-cem-c01').mkdir(parents=True)
    (bags / 'baseline-contain-cem-c01' / 'in_progress').write_text('x')
    model = CountingModel()
    who = f'({socket.gethostname()} pid {os.getpid()})'
    with claim(claim_path(runs, 'baseline-contain-cem-c01')) as owner:  # "another process"
        assert owner is None
        part = run_baselines(cfg, model, ground_truth=model, bag_dir=bags, runs_dir=runs,
                             model_tag='w1', progress=False)
        assert part['busy_runs'] == [f'baseline-contain-cem-c01 {who}']
        assert len(part['runs']) == 1  # c00 only
        assert not (runs / 'baseline-contain-cem-c01.json').exists()
        assert (bags / 'baseline-contain-cem-c01' / 'in_progress').is_file()
        assert not (bags / '.partial').exists()
        report = run_baselines(cfg, None, runs_dir=runs, model_tag='w1', report_only=True,
                               progress=False)
        assert report['missing_runs'] == ['baseline-contain-cem-c01']
        assert report['busy_runs'] == part['busy_runs']
    # its owner stopped: the next call runs it
    whole = run_baselines(cfg, model, ground_truth=model, bag_dir=bags, runs_dir=runs,
                          model_tag='w1', progress=False)
    assert whole['busy_runs'] == [] and len(whole['runs']) == 2
    assert not (runs / '.claims').exists()


def test_options_json_longer_than_the_limit_is_refused_before_parsing():
    from diffdesign_ros.optim.run import MAX_OPTIONS_CHARS, InvalidOptions, parse_options_json

    assert parse_options_json('{"population": 8}' + ' ' * (MAX_OPTIONS_CHARS - 17)) == {
        'population': 8}
    with pytest.raises(InvalidOptions, match='longer than 65536'):
        parse_options_json('{"a": "' + 'x' * MAX_OPTIONS_CHARS + '"}')


def test_bag_plot_draws_one_labelled_line_a_run_and_bag_info_lists_topics(tmp_path, capsys):
    from diffdesign_ros.bags.plot import best_curve
    from diffdesign_ros.cli import main

    bags = []
    for method, budget, opts in (('cem', 24, {'population': 8}), ('random', 16, {'batch': 4}),
                                 ('cmaes', 32, {'population': 8})):
        spec = RunSpec(task='contain', method=method, budget=budget, seed=2, options=opts)
        _record(tmp_path / method, spec)
        bags.append(str(tmp_path / method))
    calls, best = best_curve(read_run(bags[1]))
    assert calls.tolist() == [4, 8, 12, 16] and (np.diff(best) <= 0).all()
    assert main(['bag', 'plot', *bags, '--png', str(tmp_path / 'p.png')]) == 0
    assert 'wrote' in capsys.readouterr().out and (tmp_path / 'p.png').stat().st_size > 1000
    from diffdesign_ros.bags.plot import plot_runs
    labels = plot_runs([read_run(b) for b in bags], tmp_path / 'q.png')
    assert [x.split(',')[0] for x in labels] == ['cem', 'random', 'cmaes']
    assert 'budget 24' in labels[0] and len(set(labels)) == 3
    assert main(['bag', 'info', bags[0]]) == 0
    out = capsys.readouterr().out
    assert '/design_server/candidates  diffdesign_msgs/msg/DesignBatch  3 message(s)' in out


def test_a_baseline_run_cut_short_stops_the_study_with_its_reason():
    """A run that fails (here at its first batch) has no curve of its method to report."""
    from diffdesign_ros.experiments.baselines import BaselineConfig, run_baselines

    class Broken(StubModel):
        def energy(self, task, designs):
            return np.full(len(designs), np.nan)

    cfg = BaselineConfig(variants=('contain',), n_tasks=1, budget=16, checkpoints=(16,),
                         options={'cem': {'population': 8}}, backends={'cem': 'ground_truth'})
    with pytest.raises(RuntimeError, match='contain/.*run failed: simulation_failed: '
                       'iteration 0: evaluator returned non-finite energies'):
        run_baselines(cfg, StubModel(), ground_truth=Broken(), progress=False)
