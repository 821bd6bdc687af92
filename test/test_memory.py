"""The ground-truth simulator's memory stays flat over repeated rollouts.

A long-running simulator node rolls out batch after batch, so whatever a rollout allocates
must be released with it. The rollouts run in a fresh child process (Taichi's program and
its arrays are per process; the kernels run on one thread). After a warm-up that compiles
the kernels and fills the allocators' pools, the test measures the resident set size over
many short rollouts of small batches with a new goal each time, alternating batch sizes (a
CEM run's last batch may be smaller, which rebuilds the solver's grids) and asking for every
frame now and then (as the node does while it publishes states).

Measured on this loop (2-core x86-64, Taichi 1.7.4): while the solver's vector ndarrays were
never freed, every rollout kept about 390 kB (its state and node normals, and the grid of
each rebuilt solver); with them freed, the growth measured here is 0. The threshold sits an
order of magnitude below the leak.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROLLOUTS = 300
MAX_KB_PER_ROLLOUT = 40.0

CHILD = r'''
import json
import os
import sys
from dataclasses import replace

import numpy as np

from diffdesign_ros.physics.mpm_taichi import stdout_to_stderr
from diffdesign_ros.physics.simulator import GroundTruthSimulator
from diffdesign_ros.physics.tasks import load_task

rollouts = int(sys.argv[1])
page = os.sysconf('SC_PAGE_SIZE')


def rss_kb():
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * page / 1e3


base = load_task('contain')
base = replace(base, sim=replace(base.sim, frames=2, substeps_per_frame=2))
(xl, xh), (yl, yh) = base.goal_range
rng = np.random.default_rng(0)
with stdout_to_stderr():
    sim = GroundTruthSimulator('taichi')


def one(i):
    task = base.with_goal((rng.uniform(xl, xh), rng.uniform(yl, yh)))
    designs = rng.uniform(task.lower, task.upper, size=(4 if i % 2 == 0 else 3, task.design_dim))
    with stdout_to_stderr():
        roll = sim.rollout(task, designs, return_frames=i % 4 == 1)
    assert np.isfinite(roll.final_positions).all()


for i in range(40):
    one(i)
# RSS after every rollout. A leak grows it steadily; the allocators' pools make it step up
# and down. The growth counted is from the highest sample of the first window to the lowest
# of the last, so a step that comes back does not count and a leak counts in full.
samples = []
for i in range(rollouts):
    one(i)
    samples.append(rss_kb())
w = rollouts // 6
print(json.dumps({'kb_per_rollout': (min(samples[-w:]) - max(samples[:w])) / (rollouts - w),
                  'first_mb': samples[0] / 1e3, 'last_mb': samples[-1] / 1e3}))
'''


@pytest.mark.skipif(not Path('/proc/self/statm').is_file(), reason='needs /proc (Linux)')
def test_rollouts_do_not_grow_memory():
    """RSS growth per rollout after a warm-up stays far below what a leaked array costs."""
    pytest.importorskip('taichi')
    env = {**os.environ, 'OMP_NUM_THREADS': '1'}
    proc = subprocess.run([sys.executable, '-c', CHILD, str(ROLLOUTS)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got['kb_per_rollout'] < MAX_KB_PER_ROLLOUT, got


FRAMES_CHILD = r'''
import json
import os
import sys
import numpy as np

from diffdesign_ros.malloc import map_large_blocks
from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.mpm_taichi import stdout_to_stderr
from diffdesign_ros.physics.simulator import GroundTruthSimulator
from diffdesign_ros.physics.tasks import load_task

if sys.argv[2] == 'mapped':
    assert map_large_blocks()
page = os.sysconf('SC_PAGE_SIZE')
base = load_task('contain')  # 150 frames, as the node's rollouts
(xl, xh), (yl, yh) = base.goal_range
rng = np.random.default_rng(0)
with stdout_to_stderr():
    sim = GroundTruthSimulator('taichi')
samples = []
for i in range(int(sys.argv[1])):
    task = base.with_goal((rng.uniform(xl, xh), rng.uniform(yl, yh)))
    designs = rng.uniform(task.lower, task.upper, size=(16, task.design_dim))
    with stdout_to_stderr():
        roll = sim.rollout(task, designs, return_frames=True)  # frames: 4.9 MB
    energy(task, roll.final_positions)  # as the node answers
    with open('/proc/self/statm') as f:
        samples.append(int(f.read().split()[1]) * page / 1e3)
# the heap's growth comes in steps of a few MB; from the 5th rollout (compiled, pools
# filled) to the last is what a long-running node keeps
print(json.dumps({'kb_per_rollout': (samples[-1] - samples[4]) / (len(samples) - 5),
                  'first_mb': samples[4] / 1e3, 'last_mb': samples[-1] / 1e3}))
'''


@pytest.mark.skipif(not Path('/proc/self/statm').is_file(), reason='needs /proc (Linux)')
def test_rollouts_with_frames_do_not_grow_memory_with_large_blocks_mapped():
    """The simulator node's setting: frames of MBs, allocated and freed, leave RSS flat.

    Without it (glibc's dynamic mmap threshold) this loop measured +120 to +450 kB a rollout
    (16 designs x 150 frames, malloc's bytes in use flat: freed heap kept, in steps of MBs);
    with it +0.1 kB. bench/memory_soak.py --return-frames reproduces both.
    """
    pytest.importorskip('taichi')
    env = {k: v for k, v in os.environ.items() if not k.startswith('MALLOC_')}
    env.update(OMP_NUM_THREADS='1')
    proc = subprocess.run([sys.executable, '-c', FRAMES_CHILD, '40', 'mapped'], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got['kb_per_rollout'] < MAX_KB_PER_ROLLOUT, got
