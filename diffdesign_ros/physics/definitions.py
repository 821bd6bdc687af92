"""Task definitions: one entry of the ``config/tasks.yaml`` schema, as data.

A *definition* is a mapping with the keys of a task-table entry (``name``, ``fluid_boxes``,
``reward_boxes``, ``sigma``, ``tool``, ``shift``, ``obstacles``, ``goal``, ``goal_range``,
``seed``, ``description``, ``notes``) and, optionally, ``design_bounds`` (``joint_angle``,
``shift``) that override the table's, and ``simulation`` whose ``frames`` may differ from the
table's (every other :class:`~diffdesign_ros.physics.tasks.SimConfig` field must equal it).
It travels as YAML or JSON text (``TaskSpec.definition``, ``--task-file``).
:func:`task_from_entry` is the one validator: the table's entries and every definition pass
through it, and each failure names its field (``tool.segments``, ``obstacles[1].points``,
...). Everything that costs compute or memory has a bound (:data:`LIMITS`): particles,
segments, obstacles, frames, grid, text length.

:func:`task_to_definition` writes a task back as canonical JSON with every section explicit,
so a definition rebuilds the same :class:`~diffdesign_ros.physics.tasks.Task` on any machine
with the same simulation section, whatever else its task table holds; :func:`scene_key`
hashes it without the goal c (the run parameter), which is how datasets and priors tell
scenes apart.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import yaml

from diffdesign_ros.physics.tasks import Obstacle, SimConfig, Task, ToolSpec, table_sections

#: Bounds on what a definition may ask for (compute and memory scale with each).
LIMITS = {
    'definition_bytes': 32768,   # text of one definition
    'fluid_boxes': 4,
    'reward_boxes': 4,
    'particles': 2048,           # fluid boxes x particles_per_box_side^2
    'segments': 64,              # tool segments over all tools
    'obstacles': 8,
    'obstacle_points': 32,       # points of one obstacle polyline
    'obstacle_segments': 64,     # over all obstacles
    'frames': 300,
    'substeps_per_frame': 100,
    'n_grid': 128,
    'particles_per_box_side': 32,
    'goal_points': 1024,
    'text': 4000,                # description, notes
}
#: Keys of a definition; keys starting with ``paper_`` are documentation (the paper's values
#: where the table deviates) and are not part of the task.
KEYS = ('name', 'description', 'fluid_boxes', 'reward_boxes', 'sigma', 'tool', 'shift',
        'obstacles', 'goal', 'goal_range', 'seed', 'notes', 'design_bounds', 'simulation')
TOOL_KEYS = ('kind', 'n_tools', 'segments', 'length', 'anchor', 'spacing')
#: The simulation settings a definition may set for itself (the rest are the table's).
SIM_OWN = ('frames',)
NAME_RE = re.compile(r'^[A-Za-z][A-Za-z0-9_]{0,63}$')


class DefinitionError(ValueError):
    """A task definition that cannot be used; the message names the failing field."""


def _fail(where: str, what: str) -> DefinitionError:
    return DefinitionError(f'{where}: {what}')


def _mapping(value, where: str, allowed: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise _fail(where, f'expected a mapping, got {type(value).__name__}')
    unknown = [k for k in value if k not in allowed and not str(k).startswith('paper_')]
    if unknown:
        raise _fail(where, f'unknown key(s) {sorted(map(str, unknown))}; known: '
                    f'{", ".join(allowed)}')
    return value


def _number(value, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(where, f'expected a number, got {value!r}')
    x = float(value)
    if not math.isfinite(x) or not lo <= x <= hi:
        raise _fail(where, f'must be a finite number in [{lo:g}, {hi:g}], got {value!r}')
    return x


def _integer(value, where: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(where, f'expected an integer, got {value!r}')
    if not lo <= value <= hi:
        raise _fail(where, f'must be in [{lo}, {hi}], got {value}')
    return int(value)


def _list(value, where: str, lo: int, hi: int) -> list:
    if not isinstance(value, (list, tuple)):
        raise _fail(where, f'expected a list, got {type(value).__name__}')
    if not lo <= len(value) <= hi:
        raise _fail(where, f'needs {lo} to {hi} entries, got {len(value)}')
    return list(value)


def _pair(value, where: str, lo: float = -math.inf, hi: float = math.inf) -> tuple:
    v = _list(value, where, 2, 2)
    return (_number(v[0], f'{where}[0]', lo, hi), _number(v[1], f'{where}[1]', lo, hi))


def _box(value, where: str, lo: float = 0.0, hi: float = 1.0) -> tuple:
    v = _list(value, where, 4, 4)
    left, right, bottom, top = (_number(x, f'{where}[{i}]') for i, x in enumerate(v))
    if not (lo <= left <= right <= hi and lo <= bottom <= top <= hi):
        raise _fail(where, f'a box is [left, right, bottom, top] with left <= right and '
                    f'bottom <= top inside [{lo:g}, {hi:g}]^2, got {list(v)}')
    return (left, right, bottom, top)


def _text(value, where: str) -> str:
    if value is None:
        return ''
    if not isinstance(value, str) or len(value) > LIMITS['text']:
        raise _fail(where, f'expected a string of at most {LIMITS["text"]} characters')
    return value.strip()


def _sim(base: SimConfig, value, *, table: bool = False) -> SimConfig:
    """Return the simulation settings of a definition: the table's, ``frames`` its own.

    A definition may set only ``frames``; every other setting must equal the table's (as the
    canonical JSON writes it). The MPM's time step, grid, stiffness and particle lattice are
    stable as the table sets them; a definition sent by a client must not change them (a time
    step 25x the table's crashes the engine). ``table=True``: the table's own section.
    """
    if value is None:
        return base
    d = _mapping(value, 'simulation', tuple(f.name for f in fields(SimConfig)))
    ints = {'frames': (1, LIMITS['frames']), 'n_grid': (16, LIMITS['n_grid']),
            'substeps_per_frame': (1, LIMITS['substeps_per_frame']),
            'particles_per_box_side': (1, LIMITS['particles_per_box_side']),
            'goal_points': (1, LIMITS['goal_points']), 'wall_cells': (2, 16)}
    out = {}
    for key, v in d.items():
        if key in ints:
            out[key] = _integer(v, f'simulation.{key}', *ints[key])
        else:
            out[key] = _number(v, f'simulation.{key}', 0.0, 1e6)
        if not table and key not in SIM_OWN and out[key] != getattr(base, key):
            raise _fail(f'simulation.{key}', f'only {", ".join(SIM_OWN)} may differ from the '
                        f'task table\'s simulation section ({key} = {getattr(base, key)!r} '
                        'there; the MPM is stable as the table sets it)')
    sim = replace(base, **out)
    try:
        sim.validate()
    except ValueError as exc:
        raise DefinitionError(str(exc)) from None
    return sim


def _tool(value) -> ToolSpec:
    d = _mapping(value, 'tool', TOOL_KEYS)
    for key in ('kind', 'n_tools', 'segments', 'length', 'anchor'):
        if key not in d:
            raise _fail('tool', f'missing key {key!r}')
    kind = d['kind']
    if kind not in ('chain', 'multi'):
        raise _fail('tool.kind', f'must be chain or multi, got {kind!r}')
    n_seg = LIMITS['segments']
    tool = ToolSpec(kind=kind, n_tools=_integer(d['n_tools'], 'tool.n_tools', 1, n_seg),
                    segments=_integer(d['segments'], 'tool.segments', 1, n_seg),
                    length=_number(d['length'], 'tool.length', 0.0, 2.0),
                    anchor=_pair(d['anchor'], 'tool.anchor', 0.0, 1.0),
                    spacing=_pair(d.get('spacing', [0.0, 0.0]), 'tool.spacing', -1.0, 1.0))
    if not tool.length > 0:
        raise _fail('tool.length', 'must be > 0')
    if kind == 'chain' and tool.n_tools != 1:
        raise _fail('tool.n_tools', 'a chain task has exactly one tool')
    if kind == 'multi' and tool.segments != 1:
        raise _fail('tool.segments', 'a multi-tool task has one segment per tool')
    if tool.n_segments > n_seg:
        raise _fail('tool', f'{tool.n_segments} segments in all; at most {n_seg}')
    starts = tool.base_anchors()
    ends = starts + np.array([[tool.length, 0.0]])  # each tool is `length` long
    points = np.concatenate([starts, ends])
    if ((points < -1e-9) | (points > 1 + 1e-9)).any():
        raise _fail('tool', 'the flat tool (every angle and shift 0) must lie inside the '
                    'unit domain')
    return tool


def _obstacles(value) -> tuple[Obstacle, ...]:
    items = _list(value or [], 'obstacles', 0, LIMITS['obstacles'])
    out, n_segments = [], 0
    for i, o in enumerate(items):
        where = f'obstacles[{i}]'
        d = _mapping(o, where, ('name', 'points'))
        if 'points' not in d:
            raise _fail(where, "missing key 'points'")
        pts = _list(d['points'], f'{where}.points', 2, LIMITS['obstacle_points'])
        pts = tuple(_pair(p, f'{where}.points[{j}]', 0.0, 1.0) for j, p in enumerate(pts))
        for j in range(len(pts) - 1):
            if math.dist(pts[j], pts[j + 1]) < 1e-6:
                raise _fail(f'{where}.points', f'segment {j} has zero length (points {j} and '
                            f'{j + 1} coincide)')
        n_segments += len(pts) - 1
        name = d.get('name', f'obstacle{i}')
        if not isinstance(name, str) or len(name) > 64:
            raise _fail(f'{where}.name', 'expected a string of at most 64 characters')
        out.append(Obstacle(name=name, points=pts))
    if n_segments > LIMITS['obstacle_segments']:
        raise _fail('obstacles', f'{n_segments} segments in all; at most '
                    f'{LIMITS["obstacle_segments"]}')
    return tuple(out)


def _fluid(value, sim: SimConfig) -> tuple:
    items = _list(value, 'fluid_boxes', 1, LIMITS['fluid_boxes'])
    lo, hi = sim.particle_bounds
    boxes = tuple(_box(b, f'fluid_boxes[{i}]', lo, hi) for i, b in enumerate(items))
    sizes = np.array([[r - left, t - b] for left, r, b, t in boxes])
    if (sizes <= 0).any():
        raise _fail('fluid_boxes', 'every fluid box needs a positive width and height')
    if np.abs(sizes - sizes[0]).max() > 1e-9:
        raise _fail('fluid_boxes', 'all fluid boxes must have the same size (their particles '
                    'share one volume)')
    n = len(boxes) * sim.particles_per_box_side ** 2
    if n > LIMITS['particles']:
        raise _fail('fluid_boxes', f'{n} particles; at most {LIMITS["particles"]}')
    return boxes


def _bounds(value, kind: str, table: dict | None) -> tuple[float, tuple]:
    base = dict(table or {})
    if table is not None and kind == 'multi' and 'multitool_shift' in base:
        base['shift'] = base['multitool_shift']
    d = dict(base)
    if value is not None:
        d.update(_mapping(value, 'design_bounds', ('joint_angle', 'shift')))
    for key in ('joint_angle', 'shift'):
        if key not in d:
            raise _fail('design_bounds', f'missing key {key!r}')
    angle = _number(d['joint_angle'], 'design_bounds.joint_angle', 0.0, math.pi)
    if not angle > 0:
        raise _fail('design_bounds.joint_angle', 'must be > 0')
    rows = _list(d['shift'], 'design_bounds.shift', 2, 2)
    shift = tuple(_pair(r, f'design_bounds.shift[{i}]', -1.0, 1.0) for i, r in enumerate(rows))
    if any(not lo <= 0 <= hi for lo, hi in shift):
        raise _fail('design_bounds.shift', f'each [lo, hi] must hold 0 (the flat design), '
                    f'got {[list(s) for s in shift]}')
    return angle, shift


def task_from_entry(d, *, name: str | None = None, sim: SimConfig | None = None,
                    bounds: dict | None = None) -> Task:
    """Validate one definition (a mapping) and build its task; DefinitionError otherwise.

    ``name`` is the table key of a table entry (a definition carries its own ``name``);
    ``sim`` and ``bounds`` are the table's ``simulation`` and ``design_bounds`` sections,
    which the definition's own sections override.
    """
    d = _mapping(d, 'definition', KEYS)
    name = d.get('name', name)
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise _fail('name', f'expected a name of letters, digits and _ (at most 64, starting '
                    f'with a letter), got {name!r}')
    try:
        for key in ('fluid_boxes', 'reward_boxes', 'sigma', 'tool'):
            if key not in d:
                raise _fail('definition', f'missing key {key!r}')
        the_sim = _sim(sim or SimConfig(), d.get('simulation'))
        tool = _tool(d['tool'])
        angle, shift_bounds = _bounds(d.get('design_bounds'), tool.kind, bounds)
        rewards = _list(d['reward_boxes'], 'reward_boxes', 1, LIMITS['reward_boxes'])
        shift = d.get('shift', False)
        if not isinstance(shift, bool):
            raise _fail('shift', f'expected true or false, got {shift!r}')
        goal = _pair(d['goal'], 'goal', 0.0, 1.0) if d.get('goal') is not None else None
        gr = d.get('goal_range')
        goal_range = None
        if gr is not None:
            rows = _list(gr, 'goal_range', 2, 2)
            goal_range = tuple(_pair(r, f'goal_range[{i}]', 0.0, 1.0) for i, r in enumerate(rows))
            if any(lo > hi for lo, hi in goal_range):
                raise _fail('goal_range', 'each [lo, hi] needs lo <= hi')
        task = Task(
            name=name, description=_text(d.get('description'), 'description'),
            fluid_boxes=_fluid(d['fluid_boxes'], the_sim),
            reward_boxes=tuple(_box(b, f'reward_boxes[{i}]') for i, b in enumerate(rewards)),
            sigma=_number(d['sigma'], 'sigma', 0.0, 1.0), tool=tool,
            shift=shift or tool.kind == 'multi', obstacles=_obstacles(d.get('obstacles')),
            joint_angle_bound=angle, shift_bounds=shift_bounds, sim=the_sim, goal=goal,
            goal_range=goal_range, seed=_integer(d.get('seed', 0), 'seed', 0, 2 ** 32 - 1),
            notes=_text(d.get('notes'), 'notes'))
        if not task.sigma > 0:
            raise _fail('sigma', 'must be > 0')
        if (goal is not None or goal_range is not None) and len(task.reward_boxes) != 1:
            raise _fail('goal', 'a goal c needs exactly one reward box')
        if goal_range is not None:
            for corner in ((goal_range[0][0], goal_range[1][0]),
                           (goal_range[0][1], goal_range[1][1])):
                _with_goal(task, corner, 'goal_range')
        return _with_goal(task, goal, 'goal') if goal is not None else task
    except DefinitionError as exc:
        raise DefinitionError(f'task {name!r}: {exc}') from None


def _with_goal(task: Task, goal, where: str) -> Task:
    try:
        return task.with_goal(goal)
    except ValueError as exc:
        raise _fail(where, str(exc)) from None


def parse_definition(text: str) -> dict:
    """Parse definition text (YAML or JSON) into a mapping; DefinitionError otherwise."""
    if not isinstance(text, str):
        raise DefinitionError(f'a definition is text, got {type(text).__name__}')
    if len(text.encode('utf-8', 'surrogatepass')) > LIMITS['definition_bytes']:
        raise DefinitionError(f'definition: longer than {LIMITS["definition_bytes"]} bytes')
    if '\x00' in text:
        raise DefinitionError('definition: contains a NUL character')
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise DefinitionError(f'definition: not YAML or JSON ({str(exc).splitlines()[0]})') \
            from None
    if not isinstance(value, dict):
        raise DefinitionError(f'definition: expected a mapping, got {type(value).__name__}')
    return value


def task_from_definition(text: str, *, sim: SimConfig | None = None,
                         bounds: dict | None = None) -> Task:
    """Build the task of definition text; DefinitionError naming the field otherwise.

    ``sim`` and ``bounds`` default to the shipped table's sections.
    """
    if sim is None or bounds is None:
        table_sim, table_bounds = table_sections()
        sim, bounds = sim or table_sim, bounds or table_bounds
    return task_from_entry(parse_definition(text), sim=sim, bounds=bounds)


def definition_dict(task: Task) -> dict:
    """Every field of ``task`` as a definition mapping (plain lists and numbers)."""
    t = task.tool
    d = {'name': task.name, 'description': task.description,
         'fluid_boxes': [list(b) for b in task.fluid_boxes],
         'reward_boxes': [list(b) for b in task.reward_boxes], 'sigma': task.sigma,
         'tool': {'kind': t.kind, 'n_tools': t.n_tools, 'segments': t.segments,
                  'length': t.length, 'anchor': list(t.anchor), 'spacing': list(t.spacing)},
         'shift': task.shift,
         'obstacles': [{'name': o.name, 'points': [list(p) for p in o.points]}
                       for o in task.obstacles],
         'seed': task.seed, 'notes': task.notes,
         'design_bounds': {'joint_angle': task.joint_angle_bound,
                           'shift': [list(s) for s in task.shift_bounds]},
         'simulation': {f.name: getattr(task.sim, f.name) for f in fields(SimConfig)}}
    if task.goal is not None:
        d['goal'] = list(task.goal)
    if task.goal_range is not None:
        d['goal_range'] = [list(r) for r in task.goal_range]
    return d


def task_to_definition(task: Task) -> str:
    """Canonical JSON of ``task`` (sorted keys, every section explicit)."""
    return json.dumps(definition_dict(task), sort_keys=True, separators=(',', ':'))


def scene_key(task: Task) -> str:
    """Content hash of the scene (every field but the goal c), 16 hex digits."""
    d = definition_dict(task)
    d.pop('goal', None)
    text = json.dumps(d, sort_keys=True, separators=(',', ':'))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def differing_fields(a: Task, b: Task) -> list[str]:
    """Top-level definition keys in which two tasks differ (the goal c not counted)."""
    da, db = definition_dict(a), definition_dict(b)
    return sorted(k for k in set(da) | set(db) if k != 'goal' and da.get(k) != db.get(k))


def read_task_file(path, name: str | None = None) -> list[Task]:
    """Read and validate the tasks of a file: one definition, or a table with ``tasks:``.

    A table's own ``simulation`` and ``design_bounds`` sections are its entries' defaults
    (the shipped table's where it has none). ``name`` picks one entry of a table. Raises
    DefinitionError naming the file and the failing field.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as exc:
        raise DefinitionError(f'{p}: cannot read ({exc})') from None
    try:
        raw = parse_definition(text)
        sim, bounds = table_sections()
        if 'tasks' not in raw:
            tasks = [task_from_entry(raw, sim=sim, bounds=bounds)]
        else:
            entries = raw['tasks']
            if not isinstance(entries, dict):
                raise _fail('tasks', 'expected a mapping of task names to definitions')
            if 'simulation' in raw:
                sim = _sim(SimConfig(), raw['simulation'], table=True)
            bounds = dict(raw.get('design_bounds') or bounds)
            tasks = [task_from_entry(d, name=str(n), sim=sim, bounds=bounds)
                     for n, d in entries.items()]
    except DefinitionError as exc:
        raise DefinitionError(f'{p}: {exc}') from None
    if name is not None:
        tasks = [t for t in tasks if t.name == name]
        if not tasks:
            raise DefinitionError(f'{p}: no task named {name!r}')
    if not tasks:
        raise DefinitionError(f'{p}: no task in the file')
    return tasks
