"""Training and held-out data for the learned simulator, from the ground-truth MLS-MPM.

``diffdesign data gns`` rolls out, for every task, a set of training designs (uniform random
designs plus structured ones: flat, cups, ramps, shifted and smoothly bent tools) and a
separate set of held-out uniform random designs (another seed, never used for training), and
stores every frame of every rollout compactly: positions quantised to uint16 on the unit square
(resolution 1.5e-5, far below one learned step's displacement), one ``.npz`` per task and split.

File layout (``{out}/{task}_{split}.npz``): ``designs`` float64 ``[R, D]``, ``frames`` uint16
``[R, F + 1, N, 2]``, ``energies`` float64 ``[R]`` (ground truth), ``kinds`` str ``[R]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffdesign_ros.physics.designs import cup_design, headings_to_design
from diffdesign_ros.physics.tasks import Task, available_tasks, load_task

QUANT = 65535.0  # uint16 levels over the unit square


@dataclass(frozen=True)
class DatasetConfig:
    """What ``diffdesign data gns`` generates."""

    out_dir: str = 'out/gns_data'
    tasks: tuple[str, ...] = ()  # empty: every task of the task table
    n_random_train: int = 96  # uniform random training designs per task
    n_structured: int = 24  # structured training designs per task (at most)
    n_heldout: int = 64  # held-out uniform random designs per task
    seed: int = 1234  # training designs; held-out designs use seed + 1_000_003
    batch: int = 16  # designs per ground-truth rollout call


def quantise(frames: np.ndarray) -> np.ndarray:
    """Positions in [0, 1] (any shape) to uint16."""
    return np.round(np.clip(frames, 0.0, 1.0) * QUANT).astype(np.uint16)


def dequantise(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quantise`, float32."""
    return q.astype(np.float32) / np.float32(QUANT)


def _clip(task: Task, x: np.ndarray) -> np.ndarray:
    return np.clip(x, task.lower, task.upper)


def structured_designs(task: Task, n: int, seed: int) -> tuple[np.ndarray, list[str]]:
    """Flat, cup, ramp, shifted and smooth designs of ``task``, ``[<= n, D]`` and their kinds."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = [task.flat_design(1)[0]]
    kinds = ['flat']
    lo, hi = task.lower, task.upper
    if task.tool.kind == 'chain':
        s = task.tool.segments
        bound = task.joint_angle_bound
        cups = [(1, 2, 0), (2, 4, 0), (2, 3, 1), (3, 4, 2), (1, 6, 3), (2, 2, 4), (2, 5, 0)]
        for n_down, n_bottom, n_lead in cups:
            try:
                d = cup_design(task, n_down=n_down, n_bottom=n_bottom, n_lead=n_lead)
            except ValueError:
                continue
            out.append(d)
            kinds.append('cup')
        for tilt in (-0.6, -0.3, 0.3, 0.6):  # ramps: one heading for the whole tool
            h = np.full(s, tilt)
            out.append(headings_to_design(task, h, (0.0, 0.0)))
            kinds.append('ramp')
        while len(out) < n:  # smooth bends (random walk in the turn), optionally shifted
            turn = np.cumsum(rng.normal(0.0, 0.08, s)) * rng.uniform(0.3, 1.0)
            d = np.zeros(task.design_dim)
            d[:s] = np.clip(np.diff(np.concatenate([[0.0], np.cumsum(turn)]))
                            + rng.normal(0.0, 0.05), -bound, bound)
            if task.shift:
                d[s:] = rng.uniform(lo[s:], hi[s:])
            out.append(_clip(task, d))
            kinds.append('smooth')
    else:
        t = task.tool.n_tools
        idx = np.linspace(-1.0, 1.0, t)
        while len(out) < n:
            kind = ['ramp', 'shift', 'bowl'][len(out) % 3]
            dx, dy = rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1])
            if kind == 'ramp':
                xy = np.stack([np.full(t, dx), idx * dy], 1)
            elif kind == 'shift':
                xy = np.stack([np.full(t, dx), np.full(t, dy)], 1)
            else:
                xy = np.stack([np.full(t, dx), (idx ** 2 - 0.5) * dy * 2], 1)
            out.append(_clip(task, xy.reshape(-1)))
            kinds.append(kind)
    return np.stack(out[:n]), kinds[:n]


def task_designs(task: Task, cfg: DatasetConfig, split: str) -> tuple[np.ndarray, list[str]]:
    """Designs ``[R, D]`` and kinds of one split (``'train'`` or ``'heldout'``)."""
    if split == 'heldout':
        x = task.random_design(cfg.n_heldout, seed=cfg.seed + 1_000_003)
        return x, ['random'] * len(x)
    rnd = task.random_design(cfg.n_random_train, seed=cfg.seed)
    if cfg.n_structured == 0:
        return rnd, ['random'] * len(rnd)
    st, kinds = structured_designs(task, cfg.n_structured, cfg.seed + 7)
    return np.concatenate([st, rnd]), kinds + ['random'] * len(rnd)


def generate(cfg: DatasetConfig, progress: bool = True) -> list[Path]:
    """Roll out every split of every task on the ground truth and write the ``.npz`` files."""
    from tqdm import tqdm  # noqa: PLC0415

    from diffdesign_ros.physics.energy import energy  # noqa: PLC0415
    from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = GroundTruthSimulator()
    names = cfg.tasks or available_tasks()
    jobs = []
    if min(cfg.n_random_train, cfg.n_structured, cfg.n_heldout) < 0:
        raise ValueError('design counts must be >= 0')
    for name in names:
        task = load_task(name)
        for split in ('train', 'heldout'):
            x, kinds = task_designs(task, cfg, split)
            if len(x):  # e.g. a validation set: held-out designs only, no training split
                jobs.append((task, split, x, kinds))
    if not jobs:
        raise ValueError('nothing to generate: every design count is 0')
    total = sum(len(j[2]) for j in jobs)
    bar = tqdm(total=total, desc='ground-truth rollouts', unit='rollout', disable=not progress)
    written = []
    t0 = time.perf_counter()
    for task, split, x, kinds in jobs:
        frames, energies = [], []
        for i in range(0, len(x), cfg.batch):
            roll = sim.rollout(task, x[i:i + cfg.batch], return_frames=True)
            frames.append(quantise(np.swapaxes(roll.frames, 0, 1)))
            energies.append(energy(task, roll.final_positions))
            bar.update(len(x[i:i + cfg.batch]))
        path = out / f'{task.name}_{split}.npz'
        np.savez_compressed(path, designs=x, frames=np.concatenate(frames),
                            energies=np.concatenate(energies), kinds=np.asarray(kinds))
        written.append(path)
    bar.close()
    if progress:
        print(f'wrote {len(written)} files to {out} in {time.perf_counter() - t0:.0f} s')
    return written


@dataclass
class TaskData:
    """One split of one task in memory: ``frames`` float32 ``[R, F + 1, N, 2]``."""

    task: Task
    designs: np.ndarray
    frames: np.ndarray
    energies: np.ndarray
    kinds: np.ndarray


def load_split(data_dir: str | Path, task_name: str, split: str) -> TaskData:
    """Load ``{data_dir}/{task}_{split}.npz``; ValueError if it is missing or malformed."""
    path = Path(data_dir) / f'{task_name}_{split}.npz'
    if not path.is_file():
        raise ValueError(f'no GNS data file {path}; generate it with `diffdesign data gns`')
    with np.load(path, allow_pickle=False) as z:
        try:
            return TaskData(task=load_task(task_name), designs=z['designs'],
                            frames=dequantise(z['frames']), energies=z['energies'],
                            kinds=z['kinds'])
        except KeyError as exc:
            raise ValueError(f'{path} is not a GNS data file (missing {exc})') from exc
