"""Families of generated scenes for the chain tool, and the feature vector of each scene.

The family (:data:`CHAIN16`): one 0.1 x 0.1 fluid box, one 0.2 x 0.2 reward box (sigma 0.1),
the 16-segment chain tool of Contain and Ramp (no shift, so every scene shares their design
space) anchored below and left of the fluid, and zero to two walls: vertical segments standing
on the floor, below the flat tool. Every drawn scene starts with the flat tool clear of the
fluid and of the walls. Contain (every goal c of its range) and Ramp are members.

Its twin :data:`CHAIN16_SHIFT` draws the same scenes with the tool shift on (the design adds
the mount's x, y within the table's shift bounds: 18 dimensions); Contain with shift is a
member. A family is one design space, so one scene prior serves it; the shift on or off is the
family a scene belongs to, and each family has a prior of its own.

A scene's features are 13 numbers in ``[-1, 1]`` (:data:`FEATURES`): fluid centre, tool
anchor, tool length, reward centre, and per wall slot (sorted by x) presence, x and height.
They determine the scene: :func:`scene_from_features` rebuilds the same task, and
:func:`scene_features` of a task outside the family raises ValueError naming what differs.
The scene prior conditions on them in place of the goal c.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from diffdesign_ros.physics.tasks import Obstacle, Task, load_task

FEATURES = ('fluid_x', 'fluid_y', 'anchor_x', 'anchor_y', 'length', 'reward_x', 'reward_y',
            'wall0_on', 'wall0_x', 'wall0_h', 'wall1_on', 'wall1_x', 'wall1_h')


@dataclass(frozen=True)
class SceneFamily:
    """Ranges of a family of chain-tool scenes (unit domain; boxes by their centres).

    Attributes:
        name: the family's name (a scene prior's ``meta['family']``).
        fluid_x, fluid_y: range of the fluid box centre.
        anchor_x_margin: the anchor lies this far or more left of the fluid box's left edge.
        anchor_x_min: the anchor's lowest x.
        drop: range of the fluid box's bottom minus the anchor's y (the flat tool below it).
        length: range of the tool length (it stays left of ``reach``).
        reach: the flat tool's right end stays at or left of this x.
        reward_x, reward_y: range of the reward box centre.
        walls: the most walls; wall_x, wall_h: range of a wall's x and height.
        wall_gap: a wall's top stays this far or more below the flat tool.
        wall_spacing: two walls stand this far apart or more.
        shift: the tool shift is on (the design space of Contain with shift).

    """

    name: str = 'chain16'
    fluid_x: tuple[float, float] = (0.2, 0.45)
    fluid_y: tuple[float, float] = (0.5, 0.7)
    anchor_x_min: float = 0.05
    anchor_x_margin: float = 0.05
    drop: tuple[float, float] = (0.1, 0.25)
    length: tuple[float, float] = (0.5, 0.8)
    reach: float = 0.96
    reward_x: tuple[float, float] = (0.3, 0.9)
    reward_y: tuple[float, float] = (0.1, 0.3)
    walls: int = 2
    wall_x: tuple[float, float] = (0.3, 0.9)
    wall_h: tuple[float, float] = (0.05, 0.2)
    wall_gap: float = 0.05
    wall_spacing: float = 0.1
    fluid_size: float = 0.1
    reward_size: float = 0.2
    sigma: float = 0.1
    segments: int = 16
    shift: bool = False

    def template(self) -> Task:
        """Return the member every scene varies (Ramp: its tool, bounds and simulation).

        With ``shift``, Ramp with the tool shift on (the table's shift bounds).
        """
        return replace(load_task('ramp'), shift=self.shift)

    def ranges(self) -> np.ndarray:
        """``[F, 2]`` the (lo, hi) of every feature before normalisation."""
        anchor_x = (self.anchor_x_min, self.fluid_x[1] - self.fluid_size / 2
                    - self.anchor_x_margin)
        anchor_y = (self.fluid_y[0] - self.fluid_size / 2 - self.drop[1],
                    self.fluid_y[1] - self.fluid_size / 2 - self.drop[0])
        wall = [(0.0, 1.0), self.wall_x, self.wall_h]
        return np.array([self.fluid_x, self.fluid_y, anchor_x, anchor_y, self.length,
                         self.reward_x, self.reward_y, *wall, *wall], np.float64)


CHAIN16 = SceneFamily()
CHAIN16_SHIFT = SceneFamily(name='chain16_shift', shift=True)
#: The scene families by name.
FAMILIES = {f.name: f for f in (CHAIN16, CHAIN16_SHIFT)}


def family_of(name: str) -> SceneFamily:
    """Return the family called ``name``; ValueError listing the known ones."""
    if name not in FAMILIES:
        raise ValueError(f'unknown scene family {name!r}; known: {", ".join(FAMILIES)}')
    return FAMILIES[name]


def _scene(fam: SceneFamily, name: str, fluid, anchor, length, reward, walls) -> Task:
    half_f, half_r = fam.fluid_size / 2, fam.reward_size / 2
    base = fam.template()
    obstacles = tuple(Obstacle(name=f'wall{i}', points=((float(x), 0.0), (float(x), float(h))))
                      for i, (x, h) in enumerate(sorted(walls)))
    return replace(
        base, name=name, description=f'generated scene of the {fam.name} family',
        fluid_boxes=((fluid[0] - half_f, fluid[0] + half_f, fluid[1] - half_f,
                      fluid[1] + half_f),),
        reward_boxes=((reward[0] - half_r, reward[0] + half_r, reward[1] - half_r,
                       reward[1] + half_r),),
        sigma=fam.sigma, tool=replace(base.tool, anchor=(float(anchor[0]), float(anchor[1])),
                                      length=float(length)),
        shift=fam.shift, obstacles=obstacles, goal=None, goal_range=None, notes='')


def draw_scene(rng: np.random.Generator, name: str, fam: SceneFamily = CHAIN16) -> Task:
    """Draw one scene of the family with ``rng`` (rejection-free: each range is conditional)."""
    fluid = (rng.uniform(*fam.fluid_x), rng.uniform(*fam.fluid_y))
    left, bottom = fluid[0] - fam.fluid_size / 2, fluid[1] - fam.fluid_size / 2
    anchor = (rng.uniform(fam.anchor_x_min, left - fam.anchor_x_margin),
              bottom - rng.uniform(*fam.drop))
    length = rng.uniform(fam.length[0], min(fam.length[1], fam.reach - anchor[0]))
    reward = (rng.uniform(*fam.reward_x), rng.uniform(*fam.reward_y))
    walls: list[tuple[float, float]] = []
    top = min(fam.wall_h[1], anchor[1] - fam.wall_gap)
    for _ in range(int(rng.integers(0, fam.walls + 1))):
        x = rng.uniform(*fam.wall_x)
        if all(abs(x - w[0]) >= fam.wall_spacing for w in walls) and top > fam.wall_h[0]:
            walls.append((x, rng.uniform(fam.wall_h[0], top)))
    return _scene(fam, name, fluid, anchor, length, reward, walls)


def draw_scenes(n: int, seed: int, fam: SceneFamily = CHAIN16) -> list[Task]:
    """``n`` scenes under ``seed``, named ``<family>_s<seed>_<i>``; the same call, the same."""
    rng = np.random.default_rng(seed)
    return [draw_scene(rng, f'{fam.name}_s{seed}_{i:03d}', fam) for i in range(n)]


def _raw_features(task: Task, fam: SceneFamily) -> np.ndarray:
    """Unnormalised features of a member; ValueError naming the first thing that differs."""
    base = fam.template()
    checks = [
        (len(task.fluid_boxes) == 1, 'one fluid box'),
        (len(task.current_reward_boxes) == 1, 'one reward box'),
        (task.tool.kind == 'chain' and task.tool.segments == fam.segments,
         f'a chain tool of {fam.segments} segments'),
        (task.shift == fam.shift and (not fam.shift or task.shift_bounds == base.shift_bounds),
         "the tool shift within the table's bounds" if fam.shift else 'no tool shift'),
        (abs(task.sigma - fam.sigma) < 1e-9, f'sigma {fam.sigma}'),
        (task.sim == base.sim, "the table's simulation settings"),
        (task.joint_angle_bound == base.joint_angle_bound, "the table's joint-angle bound"),
        (len(task.obstacles) <= fam.walls, f'at most {fam.walls} walls'),
    ]
    for ok, what in checks:
        if not ok:
            raise ValueError(f'task {task.name!r} is outside the {fam.name} scene family: '
                             f'it needs {what}')
    (fl, fr, fb, ft), = task.fluid_boxes
    (rl, rr, rb, rt), = task.current_reward_boxes
    if not (np.isclose(fr - fl, fam.fluid_size) and np.isclose(ft - fb, fam.fluid_size)
            and np.isclose(rr - rl, fam.reward_size) and np.isclose(rt - rb, fam.reward_size)):
        raise ValueError(f'task {task.name!r} is outside the {fam.name} scene family: its '
                         f'boxes are not {fam.fluid_size} (fluid) and {fam.reward_size} '
                         '(reward) wide and high')
    walls = []
    for o in task.obstacles:
        (x0, y0), (x1, y1) = o.points[0], o.points[-1]
        if len(o.points) != 2 or x0 != x1 or y0 != 0.0 or not y1 > 0:
            raise ValueError(f'task {task.name!r} is outside the {fam.name} scene family: '
                             f'obstacle {o.name!r} is not a vertical wall standing on the floor')
        walls.append((x0, y1))
    f = [(fl + fr) / 2, (fb + ft) / 2, *task.tool.anchor, task.tool.length,
         (rl + rr) / 2, (rb + rt) / 2]
    for i in range(fam.walls):
        f += [1.0, *sorted(walls)[i]] if i < len(walls) else [0.0, 0.0, 0.0]
    return np.asarray(f, np.float64)


def scene_features(task: Task, fam: SceneFamily = CHAIN16, *, tol: float = 1e-6) -> np.ndarray:
    """Return the scene's features ``[F]``, each in ``[-1, 1]``; ValueError outside it."""
    raw = _raw_features(task, fam)
    lo, hi = fam.ranges().T
    out = 2 * (raw - lo) / (hi - lo) - 1
    absent = np.zeros(len(FEATURES), bool)
    for i in range(fam.walls):  # an absent wall's x and height are 0, not a position
        if raw[7 + 3 * i] == 0.0:
            absent[8 + 3 * i: 10 + 3 * i] = True
            out[8 + 3 * i: 10 + 3 * i] = 0.0
    bad = np.flatnonzero(~absent & ((out < -1 - tol) | (out > 1 + tol)))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f'task {task.name!r} is outside the {fam.name} scene family: '
                         f'{FEATURES[k]} = {raw[k]:.4g} is not in [{lo[k]:.4g}, {hi[k]:.4g}]')
    return out


def scene_from_features(features, name: str, fam: SceneFamily = CHAIN16) -> Task:
    """Rebuild the scene that ``features`` (``[F]``, normalised) encode."""
    f = np.asarray(features, np.float64).reshape(-1)
    if f.shape != (len(FEATURES),) or not np.isfinite(f).all():
        raise ValueError(f'scene features are {len(FEATURES)} finite numbers, got {f.shape}')
    lo, hi = fam.ranges().T
    raw = lo + (f + 1) / 2 * (hi - lo)
    walls = [(raw[8 + 3 * i], raw[9 + 3 * i]) for i in range(fam.walls) if f[7 + 3 * i] > 0]
    return _scene(fam, name, raw[0:2], raw[2:4], raw[4], raw[5:7], walls)
