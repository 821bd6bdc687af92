"""The task arguments of the commands: ``--task``, ``--task-file``, ``--goal``.

One place for every command that takes a task (``simulate``, ``optimize``, ``sample``,
``bootstrap``): a table task by name, or a task of one's own from a definition file.
"""

from __future__ import annotations

import argparse


def task_of_args(args: argparse.Namespace):
    """``(task, definition)`` of ``--task`` / ``--task-file`` / ``--goal``.

    The definition is the canonical JSON of a task read from ``--task-file`` (what is sent to
    the nodes), ``''`` for a table task named by ``--task``.
    """
    from diffdesign_ros.physics.definitions import (  # noqa: PLC0415
        read_task_file,
        task_to_definition,
    )
    from diffdesign_ros.physics.tasks import load_task  # noqa: PLC0415

    goal = tuple(args.goal) if getattr(args, 'goal', None) else None
    if getattr(args, 'task_file', None):
        tasks = read_task_file(args.task_file, args.task)
        if len(tasks) > 1:
            raise ValueError(f'{args.task_file} holds {len(tasks)} tasks; pick one with --task '
                             f'({", ".join(t.name for t in tasks)})')
        task = tasks[0].with_goal(goal) if goal else tasks[0]
        return task, task_to_definition(tasks[0])
    if not args.task:
        raise ValueError('give --task NAME (see `diffdesign tasks`) or --task-file FILE')
    return load_task(args.task, goal=goal), ''


def add_task_args(p: argparse.ArgumentParser, *, goal: bool = True) -> None:
    """Add ``--task``, ``--task-file`` (and ``--goal``) to a command."""
    p.add_argument('--task', help='task name of the table (see `diffdesign tasks`), or the '
                   'entry of --task-file')
    p.add_argument('--task-file', metavar='FILE',
                   help='a task of your own: a YAML/JSON file with one task definition (the '
                   'schema of a config/tasks.yaml entry) or a table of them; check it with '
                   '`diffdesign tasks validate FILE`')
    if goal:
        p.add_argument('--goal', type=float, nargs=2, metavar=('X', 'Y'),
                       help='goal c of tasks that have one (Contain), centre of the reward box')
