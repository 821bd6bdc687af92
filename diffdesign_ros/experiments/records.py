"""Resumable experiment records: one JSON file per finished run, with its settings.

A study that takes longer than one sitting (baselines, the efficiency study) stores each
finished run as ``{'settings': ..., 'run': ...}``; a later call with the same settings reuses
it, and a record measured under other settings is an error, never silently mixed in.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


def file_hash(path: str | Path) -> str:
    """Return ``sha256:`` and the first 16 hex digits of a file's hash (names weights)."""
    return 'sha256:' + hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def model_key(tag):
    """Return the part of a model tag naming the weights: from ``sha256:`` on, if present."""
    return tag[tag.index('sha256:'):] if isinstance(tag, str) and 'sha256:' in tag else tag


def load_record(path: Path, settings: dict) -> dict | None:
    """Return the run stored at ``path`` if measured under ``settings``; None if absent.

    The learned model is compared by its weights' hash, so a copy of the same file under
    another name or path is the same model.
    """
    if not path.is_file():
        return None
    try:
        blob = json.loads(path.read_text())
        stored, run = blob['settings'], blob['run']
        stored = {**stored, 'model': model_key(stored.get('model'))}
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f'{path}: not a baseline run record ({exc}); remove it') from None
    settings = {**settings, 'model': model_key(settings.get('model'))}
    if stored != settings:
        diff = sorted(k for k in set(stored) | set(settings) if stored.get(k) != settings.get(k))
        raise ValueError(f'{path} was measured with other settings (differ: {", ".join(diff)});'
                         ' use another output directory or remove the old records')
    return run


def goal_index_of(path: Path) -> int:
    """Return the goal index a record's name ``<variant>-<label>-cNN.json`` carries."""
    return int(path.stem.rsplit('-c', 1)[1])


def runs_by_label(study: str | Path, variant: str = '') -> dict[str, dict[int, dict]]:
    """Return label -> goal index -> run of a study's records (``<study>/runs/*.json``).

    Each run is the record's ``run`` with its ``goal`` added (None for a task without one).
    ``variant`` '' takes every record; ValueError if that mixes variants under one label, if
    two labels ran different goals under one goal index (:func:`check_one_goal_per_index`),
    or if no record is there.
    """
    by: dict[str, dict[int, dict]] = {}
    seen: dict[str, set] = {}
    for path in sorted((Path(study) / 'runs').glob('*.json')):
        blob = json.loads(path.read_text())
        settings, run = blob['settings'], blob['run']
        if variant and settings['variant'] != variant:
            continue
        gi = goal_index_of(path)
        by.setdefault(settings['label'], {})[gi] = {**run, 'goal': settings.get('goal')}
        seen.setdefault(settings['label'], set()).add(settings['variant'])
    mixed = sorted(k for k, v in seen.items() if len(v) > 1)
    if mixed:
        raise ValueError(f'labels {mixed} ran on several variants: name one with --variant')
    check_one_goal_per_index(
        {'variant': variant or next(iter(seen[label])), 'label': label, 'goal_index': gi,
         'goal': run['goal']} for label, runs in by.items() for gi, run in runs.items())
    if not by:
        raise ValueError(f'{study}/runs holds no run records' + (
            f' of variant {variant}' if variant else ''))
    return by


def check_one_goal_per_index(runs) -> None:
    """Raise ValueError where two runs of one task and goal index ran different goals.

    A study pairs its labels' runs by goal index. Records of one folder made under different
    ``--goal-seed``s share their indices but not their goals, and pairing them would compare
    different goals; this refuses such a folder instead. ``runs``: an iterable of dicts with
    ``variant``, ``label``, ``goal_index`` and ``goal`` (a list, or None for a task without a
    goal c, whose runs are told apart by their seed, the goal index).
    """
    first: dict[tuple[str, int], tuple[str, object]] = {}
    for r in runs:
        key = (r['variant'], r['goal_index'])
        label, goal = first.setdefault(key, (r['label'], r['goal']))
        if goal != r['goal']:
            raise ValueError(
                f'{key[0]} goal {key[1]}: label {label!r} ran the goal {goal}, label '
                f'{r["label"]!r} the goal {r["goal"]}; runs are paired by goal index, so a '
                'folder holds the runs of one --goal-seed: run another seed into another '
                'folder, or remove the records of one of them')


def recorded_goals(runs_dir: str | Path) -> list[dict]:
    """Return ``variant``, ``label``, ``goal_index`` and ``goal`` of every record in a folder.

    The input of :func:`check_one_goal_per_index` for the records a study already holds
    (``<variant>-<label>-cNN.json``); files that are not labelled run records are left out.
    """
    out = []
    for path in sorted(Path(runs_dir).glob('*-c[0-9]*.json')):
        try:
            settings = json.loads(path.read_text())['settings']
            gi = goal_index_of(path)
            out.append({'variant': settings['variant'], 'label': settings['label'],
                        'goal_index': gi, 'goal': settings.get('goal')})
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue  # not a study's run record: load_record names it if a run needs it
    return out


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``.

    A reader (another study process on the same folder) never sees a half-written file; the
    temporary name carries the writer's pid, so two writers never share it.
    """
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    tmp.write_text(text)
    os.replace(tmp, path)


def save_record(path: Path, settings: dict, run: dict) -> None:
    """Write the run and its settings to ``path`` atomically (:func:`write_atomic`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps({'settings': settings, 'run': run}, indent=1))
