"""Ground-truth fluid design environment: tasks, tool kinematics, MLS-MPM water, energies.

The names below load on first use (PEP 562): reading the task table (``physics.tasks``) does
not import torch or an MPM engine, so that the command line answers bad input at once.
"""

from importlib import import_module

_EXPORTS = {
    'rbf_energy': 'energy',
    'tool_segments': 'kinematics',
    'GroundTruthSimulator': 'simulator', 'Rollout': 'simulator',
    'SimConfig': 'tasks', 'Task': 'tasks', 'available_tasks': 'tasks', 'load_task': 'tasks',
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    """Import ``name`` from its submodule on first access."""
    if name not in _EXPORTS:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    return getattr(import_module(f'{__name__}.{_EXPORTS[name]}'), name)
