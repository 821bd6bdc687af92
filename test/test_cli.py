"""The ``diffdesign`` command: bad input exits 2 with one line naming the problem; good works.

Every case runs the installed console script in a child process, as a user types it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffdesign_ros.bags.recorder import RunRecorder
from diffdesign_ros.optim.run import RunSpec, run_optimization
from diffdesign_ros.physics.tasks import available_tasks, load_task

DIFFDESIGN = Path(sys.executable).with_name('diffdesign')


def diffdesign(*args: str, cwd: Path | None = None, timeout: float = 300):
    """Run ``diffdesign args...``; return the completed process (text output)."""
    return subprocess.run([str(DIFFDESIGN), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def error_line(proc) -> str:
    """Return the last stderr line, which must be the one error message."""
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert lines, (proc.stdout, proc.stderr)
    assert 'Traceback' not in proc.stderr, proc.stderr
    return lines[-1]


@pytest.fixture(scope='module')
def recorded_bag(tmp_path_factory) -> Path:
    """Record a small run (a stand-in energy: no simulator needed)."""
    task = load_task('contain')
    spec = RunSpec(task='contain', method='random', budget=8, seed=1, options={'batch': 4})
    path = tmp_path_factory.mktemp('cli') / 'run'

    def energy(designs, _iteration):
        return (designs ** 2).sum(1), len(designs)

    run_optimization(spec, task, energy, observers=(RunRecorder(path, spec, 'cli-run'),))
    return path


@pytest.mark.parametrize(('args', 'names'), [
    (('simulate', '--task', 'no_such_task'), ['no_such_task', 'contain']),
    (('simulate', '--task', 'contain', '--design', '/no/such.npy'), ['/no/such.npy']),
    (('simulate', '--task', 'contain', '--goal', '9', '9'), ['goal']),
    (('tasks', '--bogus'), ['--bogus']),
    (('bag', 'info', '/no/such/bag'), ['/no/such/bag', 'not a bag']),
    (('dataset', 'build', '/no/such/bags', '--out', 'x.npz'), ['/no/such/bags']),
    (('dataset', 'generate', '--out', 'b', '--tasks', 'nope'), ['nope']),
    (('dataset', 'generate', '--out', 'b', '--methods', 'nope'), ['nope']),
    (('baselines', '--report', '--out', 'no_study_here'), ['no finished runs']),
    (('baselines', '--options', '[1]', '--report'), ['--options']),
    (('bench', 'nope'), ['nope']),
    (('up', '--simulators', '0'), ['--simulators']),
])
def test_bad_input_exits_2_with_one_line_naming_the_problem(args, names, tmp_path):
    proc = diffdesign(*args, cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    line = error_line(proc)
    assert 'error' in line and all(n in line for n in names), line
    assert not (tmp_path / 'x.npz').exists() and not (tmp_path / 'no_study_here').exists()


def test_tasks_lists_every_task():
    proc = diffdesign('tasks')
    assert proc.returncode == 0, proc.stderr
    for name in available_tasks():
        assert name in proc.stdout


def test_bag_info_and_dataset_build_read_a_recorded_run(recorded_bag, tmp_path):
    proc = diffdesign('bag', 'info', str(recorded_bag))
    assert proc.returncode == 0, proc.stderr
    assert 'random' in proc.stdout and 'contain' in proc.stdout
    out = tmp_path / 'd.npz'
    proc = diffdesign('dataset', 'build', str(recorded_bag), '--out', str(out))
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as data:
        assert len(data['designs']) == 8


def test_bench_help_names_every_benchmark():
    proc = diffdesign('bench', '--help')
    assert proc.returncode == 0
    for name in ('sim', 'gns', 'dds', 'sample', 'reliability', 'grad'):
        assert name in proc.stdout
    proc = subprocess.run([sys.executable, '-m', 'diffdesign_ros.benchmarks.reliability',
                           '--what', 'nope'], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and 'nope' in error_line(proc)


def test_simulate_writes_energies_of_the_flat_tool(tmp_path):
    out = tmp_path / 'sim.npz'
    proc = diffdesign('simulate', '--task', 'contain', '--out', str(out), '--quiet',
                      timeout=600)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as data:
        assert data['energies'].shape == (len(data['designs']),)
        assert np.isfinite(data['energies']).all()


def test_a_study_that_runs_adds_its_labels_to_the_folders_report(tmp_path):
    import json

    out = tmp_path / 'study'
    study = ('study', 'cost-vs-calls', '--out', str(out), '--variants', 'ramp', '--goals', '1',
             '--quiet')

    def labels():
        runs = json.loads((out / 'efficiency.json').read_text())['runs']
        return sorted((r['label'], r['goal_index']) for r in runs)

    for method in ('random', 'cem'):  # two calls, one label each, into one folder
        proc = diffdesign(*study, '--methods', method, '--budget', f'{method}=16', timeout=600)
        assert proc.returncode == 0, proc.stderr
    assert labels() == [('cem', 0), ('random', 0)]
    assert '| ramp | random | 1 |' in (out / 'efficiency.md').read_text()
    # the report names each run's record rather than holding a second copy of its energies
    for run in json.loads((out / 'efficiency.json').read_text())['runs']:
        record = json.loads((out / run['record']).read_text())
        assert record['settings']['label'] == run['label'] and 'energies' not in run
    # --report writes exactly its --methods
    proc = diffdesign(*study, '--methods', 'cem', '--budget', 'cem=16', '--report')
    assert proc.returncode == 0, proc.stderr
    assert labels() == [('cem', 0)]
    # a report that is not one stops a study call with one line naming it
    (out / 'efficiency.json').write_text('{"runs": 3}')
    proc = diffdesign(*study, '--methods', 'cem', '--budget', 'cem=16')
    assert proc.returncode == 2 and 'efficiency.json' in error_line(proc)
