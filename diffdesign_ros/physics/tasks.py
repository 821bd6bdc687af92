"""Task specifications of the paper's table, loaded from ``config/tasks.yaml``.

A :class:`Task` is immutable and holds everything the environment needs: fluid boxes, reward
boxes, the RBF width sigma, the tool layout, obstacles, the design parameterisation with its
per-parameter bounds, and the simulation settings (:class:`SimConfig`).

Design vectors (shape ``[B, D]``):

* chain tools (Contain, Ramp, With obstacle, Bi-modal): ``S`` relative joint angles (rad), then
  ``(shift_x, shift_y)`` if the task has a shift. ``D = S`` or ``S + 2``.
* multi-tool: per-tool shifts ``(dx_i, dy_i)`` of the ``T`` one-segment tools. ``D = 2 T``.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import yaml

Box = tuple[float, float, float, float]  # (left, right, bottom, top)


def default_config_path() -> Path:
    """Return the shipped ``tasks.yaml``: the source tree's, else the installed share dir's."""
    candidates = [Path(__file__).resolve().parents[2] / 'config' / 'tasks.yaml',
                  Path(sys.prefix) / 'share' / 'diffdesign_ros' / 'config' / 'tasks.yaml']
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / 'share' / 'diffdesign_ros' / 'config' / 'tasks.yaml')
    for path in candidates:
        if path.is_file():
            return path
    return candidates[0]


@dataclass(frozen=True)
class SimConfig:
    """Settings of the ground-truth MLS-MPM simulation (section ``simulation`` of the YAML)."""

    frames: int = 150
    substeps_per_frame: int = 25
    frame_dt: float = 0.01
    n_grid: int = 64
    particles_per_box_side: int = 16
    bulk_modulus: float = 400.0
    gravity: float = 9.8
    wall_cells: int = 3
    tool_radius: float = 0.008
    tool_friction: float = 0.5
    goal_points: int = 64

    @property
    def dt(self) -> float:
        """Substep time step in seconds."""
        return self.frame_dt / self.substeps_per_frame

    @property
    def dx(self) -> float:
        """Grid spacing (domain size 1)."""
        return 1.0 / self.n_grid

    def frame_interval(self, n_frames: int) -> float:
        """Return the simulated seconds between ``n_frames`` frames spanning the rollout."""
        return self.frames * self.frame_dt / max(1, n_frames - 1)

    @property
    def particle_bounds(self) -> tuple[float, float]:
        """Range ``(lo, hi)`` particles are kept in per axis: 2 cells off each wall."""
        return 2.0 * self.dx, 1.0 - 2.0 * self.dx

    @property
    def max_particle_speed(self) -> float:
        """Speed cap: half a capsule radius per substep, so no substep crosses a segment."""
        return 0.5 * self.tool_radius / self.dt

    def initial_state_positions(self, positions, batch: int, n_particles: int) -> np.ndarray:
        """Broadcast initial positions (``[N, 2]`` or ``[B, N, 2]``) to float32 ``[B, N, 2]``.

        Raises ValueError for NaN/inf or positions outside :attr:`particle_bounds` (all MPM
        engines start from this check).
        """
        pos = np.broadcast_to(np.asarray(positions, np.float32),
                              (batch, n_particles, 2)).copy()
        if not np.isfinite(pos).all():
            raise ValueError('initial positions contain NaN or inf')
        lo, hi = self.particle_bounds
        if (pos < lo).any() or (pos > hi).any():
            raise ValueError(f'initial positions must lie in [{lo}, {hi}]^2')
        return pos

    def validate(self) -> None:
        """Raise ValueError if a setting is out of its meaningful range."""
        positive_int = ('frames', 'substeps_per_frame', 'n_grid', 'particles_per_box_side',
                        'goal_points')
        for name in positive_int:
            if int(getattr(self, name)) < 1:
                raise ValueError(f'simulation.{name} must be >= 1, got {getattr(self, name)}')
        if self.tool_friction < 0:
            raise ValueError(f'simulation.tool_friction must be >= 0, got {self.tool_friction}')
        for name in ('frame_dt', 'bulk_modulus', 'tool_radius'):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f'simulation.{name} must be > 0, got {getattr(self, name)}')
        if self.wall_cells < 2 or self.wall_cells * 2 >= self.n_grid:
            raise ValueError(f'simulation.wall_cells must be in [2, n_grid / 2), '
                             f'got {self.wall_cells}')


@dataclass(frozen=True)
class ToolSpec:
    """Layout of the task's tool(s).

    ``kind='chain'``: ``n_tools`` articulated chains of ``segments`` segments of total length
    ``length``, each starting at ``anchor``. ``kind='multi'``: ``n_tools`` one-segment tools,
    tool ``i`` starting at ``anchor + i * spacing`` before its shift.
    """

    kind: str
    n_tools: int
    segments: int
    length: float
    anchor: tuple[float, float]
    spacing: tuple[float, float] = (0.0, 0.0)

    @property
    def segment_length(self) -> float:
        """Length of one segment."""
        return self.length / self.segments

    @property
    def n_segments(self) -> int:
        """Total number of tool segments over all tools."""
        return self.n_tools * self.segments

    def base_anchors(self) -> np.ndarray:
        """Left ends of the tools before any shift, shape ``[T, 2]``."""
        i = np.arange(self.n_tools, dtype=np.float64)[:, None]
        return np.asarray(self.anchor, np.float64)[None, :] + i * np.asarray(self.spacing)


@dataclass(frozen=True)
class Obstacle:
    """A static polyline obstacle; ``points`` has shape ``[P, 2]``, P >= 2."""

    name: str
    points: tuple[tuple[float, float], ...]

    def segments(self) -> np.ndarray:
        """Segments of the polyline, shape ``[P - 1, 2, 2]`` (segment, end, xy)."""
        p = np.asarray(self.points, np.float64)
        return np.stack([p[:-1], p[1:]], axis=1)


@dataclass(frozen=True)
class Task:
    """One task of the paper's table, with its design space and simulation settings."""

    name: str
    description: str
    fluid_boxes: tuple[Box, ...]
    reward_boxes: tuple[Box, ...]
    sigma: float
    tool: ToolSpec
    shift: bool
    obstacles: tuple[Obstacle, ...]
    joint_angle_bound: float
    shift_bounds: tuple[tuple[float, float], tuple[float, float]]
    sim: SimConfig = field(default_factory=SimConfig)
    goal: tuple[float, float] | None = None
    goal_range: tuple[tuple[float, float], tuple[float, float]] | None = None
    seed: int = 0
    notes: str = ''

    # ----------------------------------------------------------------- design space
    @property
    def design_dim(self) -> int:
        """Number of design parameters D."""
        if self.tool.kind == 'multi':
            return 2 * self.tool.n_tools
        return self.tool.n_segments + (2 if self.shift else 0)

    @property
    def param_names(self) -> tuple[str, ...]:
        """Human-readable name of every design parameter, length D."""
        if self.tool.kind == 'multi':
            return tuple(f'tool{i}_{a}' for i in range(self.tool.n_tools) for a in 'xy')
        names = [f'theta_{k}' for k in range(self.tool.n_segments)]
        return tuple(names + (['shift_x', 'shift_y'] if self.shift else []))

    @property
    def lower(self) -> np.ndarray:
        """Per-parameter lower bounds, shape ``[D]``."""
        return self._bounds()[0]

    @property
    def upper(self) -> np.ndarray:
        """Per-parameter upper bounds, shape ``[D]``."""
        return self._bounds()[1]

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        (xl, xh), (yl, yh) = self.shift_bounds
        if self.tool.kind == 'multi':
            lo = np.tile([xl, yl], self.tool.n_tools)
            hi = np.tile([xh, yh], self.tool.n_tools)
            return lo.astype(np.float64), hi.astype(np.float64)
        n = self.tool.n_segments
        lo = [-self.joint_angle_bound] * n + ([xl, yl] if self.shift else [])
        hi = [self.joint_angle_bound] * n + ([xh, yh] if self.shift else [])
        return np.asarray(lo, np.float64), np.asarray(hi, np.float64)

    def flat_design(self, batch: int = 1) -> np.ndarray:
        """Flat tool(s) below the fluid (all angles and shifts 0), shape ``[batch, D]``."""
        return np.zeros((batch, self.design_dim), np.float64)

    def random_design(self, batch: int = 1, seed: int | None = None) -> np.ndarray:
        """Designs drawn uniformly within the bounds, shape ``[batch, D]``."""
        rng = np.random.default_rng(seed)
        return rng.uniform(self.lower, self.upper, size=(batch, self.design_dim))

    def validate_designs(self, designs: np.ndarray) -> np.ndarray:
        """Check a design batch and return it as float64 ``[B, D]``.

        Raises ValueError naming the problem for a wrong shape or length, an empty batch,
        NaN or inf, or a parameter outside its bounds. Nothing is clipped.
        """
        x = np.asarray(designs)
        if x.dtype == object or not np.issubdtype(x.dtype, np.number):
            raise ValueError(f'designs must be numeric, got dtype {x.dtype}')
        x = x.astype(np.float64)
        if x.ndim != 2:
            raise ValueError(f'designs must have shape [B, {self.design_dim}] for task '
                             f'{self.name!r}, got shape {tuple(x.shape)}')
        if x.shape[0] == 0:
            raise ValueError('designs is an empty batch (B = 0)')
        if x.shape[1] != self.design_dim:
            raise ValueError(f'task {self.name!r} has {self.design_dim} design parameters '
                             f'({self.param_names[0]} .. {self.param_names[-1]}), got design '
                             f'length {x.shape[1]}')
        bad = ~np.isfinite(x)
        if bad.any():
            b, d = np.argwhere(bad)[0]
            raise ValueError(f'design {b} parameter {self.param_names[d]} is {x[b, d]} '
                             f'(NaN or inf); {int(bad.sum())} non-finite value(s) in total')
        tol = 1e-9
        out = (x < self.lower - tol) | (x > self.upper + tol)
        if out.any():
            b, d = np.argwhere(out)[0]
            raise ValueError(f'design {b} parameter {self.param_names[d]} = {x[b, d]:.6g} is '
                             f'outside its bounds [{self.lower[d]:.6g}, {self.upper[d]:.6g}]; '
                             f'{int(out.sum())} value(s) out of bounds in total')
        return x

    # ----------------------------------------------------------------- goal / reward
    @property
    def current_reward_boxes(self) -> tuple[Box, ...]:
        """Reward boxes after moving them to the goal ``c`` (if the task has one)."""
        if self.goal is None:
            return self.reward_boxes
        (l0, r0, b0, t0), = self.reward_boxes
        cx, cy = self.goal
        hw, hh = (r0 - l0) / 2, (t0 - b0) / 2
        return ((cx - hw, cx + hw, cy - hh, cy + hh),)

    def with_goal(self, goal: tuple[float, float] | np.ndarray) -> Task:
        """Return this task with goal ``c = (x, y)`` (centre of the reward box).

        Raises ValueError if the task has no goal parameter, if c is not finite, or if the
        moved reward box would leave the domain. c outside ``goal_range`` is allowed (out of
        distribution); see :meth:`goal_in_distribution`.
        """
        if self.goal is None:
            raise ValueError(f'task {self.name!r} has no goal parameter c')
        c = np.asarray(goal, np.float64).reshape(-1)
        if c.shape != (2,) or not np.isfinite(c).all():
            raise ValueError(f'goal c must be two finite numbers (x, y), got {goal!r}')
        moved = replace(self, goal=(float(c[0]), float(c[1])))
        (left, right, bottom, top), = moved.current_reward_boxes
        if left < 0 or right > 1 or bottom < 0 or top > 1:
            raise ValueError(f'goal c = ({c[0]:.3g}, {c[1]:.3g}) moves the reward box '
                             f'outside the unit domain')
        return moved

    def goal_in_distribution(self) -> bool:
        """Whether the goal lies in the documented in-distribution range ``goal_range``."""
        if self.goal is None or self.goal_range is None:
            return True
        (xl, xh), (yl, yh) = self.goal_range
        return xl <= self.goal[0] <= xh and yl <= self.goal[1] <= yh

    def draw_goals(self, n: int, rng: np.random.Generator,
                   box=None) -> list[tuple[float, float]]:
        """Draw ``n`` goals c uniformly from the in-distribution ``goal_range`` with ``rng``.

        ``box`` (``((x_lo, x_hi), (y_lo, y_hi))`` inside ``goal_range``) draws from that part
        of the range instead. One ``rng.uniform`` call of shape ``[n, 2]``, so a generator
        shared by several draws (the dataset campaign's, over its tasks) gives each draw the
        numbers after the last. Raises ValueError for a task without a goal range, or a box
        outside it.
        """
        if self.goal_range is None:
            raise ValueError(f'task {self.name!r} has no goal range to draw goals c from')
        (xl, xh), (yl, yh) = self.goal_range
        if box is not None:
            (bxl, bxh), (byl, byh) = box
            if not (xl <= bxl and bxh <= xh and yl <= byl and byh <= yh):
                raise ValueError(f'goal_box {box} is not inside the goal range '
                                 f'{self.goal_range} of task {self.name!r}')
            (xl, xh), (yl, yh) = box
        return [(float(x), float(y)) for x, y in rng.uniform([xl, yl], [xh, yh], size=(n, 2))]

    def goal_points(self) -> np.ndarray:
        """Goal points x* drawn from the reward box(es) under the task seed, ``[G, 2]``.

        The unit-square draws depend only on the seed, so moving the goal c moves the points
        rigidly. With several boxes the points are split evenly between them.
        """
        boxes = np.asarray(self.current_reward_boxes, np.float64)
        g = self.sim.goal_points
        rng = np.random.default_rng(self.seed)
        u = rng.uniform(size=(g, 2))
        which = np.arange(g) % len(boxes)
        lo = boxes[which][:, [0, 2]]
        hi = boxes[which][:, [1, 3]]
        return lo + u * (hi - lo)

    # ----------------------------------------------------------------- fluid
    def initial_positions(self) -> np.ndarray:
        """Fluid particles on a regular lattice filling every fluid box, shape ``[N, 2]``."""
        n = self.sim.particles_per_box_side
        pts = []
        for left, right, bottom, top in self.fluid_boxes:
            sx = (np.arange(n) + 0.5) / n * (right - left) + left
            sy = (np.arange(n) + 0.5) / n * (top - bottom) + bottom
            gx, gy = np.meshgrid(sx, sy, indexing='xy')
            pts.append(np.stack([gx.ravel(), gy.ravel()], axis=1))
        return np.concatenate(pts, axis=0)

    def particle_volume(self) -> float:
        """Return the initial volume (area) per particle of the fluid lattice."""
        left, right, bottom, top = self.fluid_boxes[0]
        n = self.sim.particles_per_box_side
        return (right - left) * (top - bottom) / (n * n)

    def obstacle_segments(self) -> np.ndarray:
        """All static obstacle segments, shape ``[K_obs, 2, 2]`` (possibly K_obs = 0)."""
        if not self.obstacles:
            return np.zeros((0, 2, 2), np.float64)
        return np.concatenate([o.segments() for o in self.obstacles], axis=0)


# --------------------------------------------------------------------- loading
@lru_cache(maxsize=8)
def _sections(path: str) -> tuple[dict, SimConfig, dict]:
    """Read a task table file: its tasks, simulation and design-bounds sections."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f'tasks config not found: {p}')
    with open(p, encoding='utf-8') as fh:
        raw = yaml.safe_load(fh)
    if not isinstance(raw, dict) or 'tasks' not in raw:
        raise ValueError(f'{p}: expected a mapping with a "tasks" section')
    sim_d = raw.get('simulation') or {}
    unknown = set(sim_d) - set(SimConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(f'{p}: unknown simulation setting(s) {sorted(unknown)}')
    sim = SimConfig(**sim_d)
    sim.validate()
    bounds = raw.get('design_bounds')
    if not bounds:
        raise ValueError(f'{p}: missing design_bounds section')
    if not isinstance(raw['tasks'], dict):
        raise ValueError(f'{p}: "tasks" must map task names to definitions')
    return raw['tasks'], sim, bounds


@lru_cache(maxsize=8)
def _load_all(path: str) -> dict[str, Task]:
    from diffdesign_ros.physics.definitions import task_from_entry  # noqa: PLC0415

    entries, sim, bounds = _sections(path)
    tasks = {}
    for name, d in entries.items():
        if isinstance(d, dict) and 'name' in d and d['name'] != name:
            raise ValueError(f'{path}: task {name!r} names itself {d["name"]!r}')
        tasks[name] = task_from_entry(d, name=name, sim=sim, bounds=bounds)
    return tasks


def table_sections(config_path: str | Path | None = None) -> tuple[SimConfig, dict]:
    """Return the table's ``simulation`` and ``design_bounds`` (definitions' defaults)."""
    _, sim, bounds = _sections(str(config_path or default_config_path()))
    return sim, bounds


def available_tasks(config_path: str | Path | None = None) -> tuple[str, ...]:
    """Names of the tasks in the config, in file order."""
    return tuple(_load_all(str(config_path or default_config_path())))


def load_task(name: str, goal: tuple[float, float] | None = None, *,
              config_path: str | Path | None = None, sim: SimConfig | None = None) -> Task:
    """Load task ``name`` from the task table; optionally set its goal c and sim settings.

    Raises ValueError for an unknown task (listing the known ones) or an invalid goal.
    """
    tasks = _load_all(str(config_path or default_config_path()))
    if name not in tasks:
        raise ValueError(f'unknown task {name!r}; known tasks: {", ".join(tasks)}')
    task = tasks[name]
    if sim is not None:
        sim.validate()
        task = replace(task, sim=sim)
    if goal is not None:
        task = task.with_goal(goal)
    return task


def resolve_task(name: str, goal, definition: str = '') -> Task:
    """Load a task with an optional goal c (empty/None = the task's default).

    The form of a goal in a message or on the command line: any sequence of numbers. With a
    ``definition`` (YAML/JSON text of one task entry, see :mod:`.definitions`) the task is
    built from it: ``name`` may be empty or must equal the definition's name, and a
    definition named like a table task must equal that task (the goal c aside), so a name
    always means one scene. ValueError (DefinitionError) otherwise.
    """
    goal = None if goal is None or len(goal) == 0 else tuple(float(g) for g in goal)
    if not definition:
        return load_task(name, goal=goal)
    task = _defined_task(name, definition)
    return task.with_goal(goal) if goal else task


@lru_cache(maxsize=64)
def _defined_task(name: str, definition: str) -> Task:
    from diffdesign_ros.physics.definitions import (  # noqa: PLC0415
        DefinitionError,
        differing_fields,
        task_from_definition,
    )

    task = task_from_definition(definition)
    if name and name != task.name:
        raise DefinitionError(f'the task name {name!r} and the definition\'s name '
                              f'{task.name!r} differ')
    table = _load_all(str(default_config_path()))
    if task.name in table:
        differ = differing_fields(task, table[task.name])
        if differ:
            raise DefinitionError(f'the definition named {task.name!r} differs from the table '
                                  f'task of that name in {", ".join(differ)}; give it a name '
                                  f'of its own')
    return task
