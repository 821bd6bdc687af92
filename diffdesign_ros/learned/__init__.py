"""Learned graph-network simulator (GNS): graphs, model, training, rollouts, datasets.

Imports no ROS. ``LearnedSimulator`` is the simulator backend ``learned``. The names below load
on first use (PEP 562), so that importing a light submodule (the CLI's ``learned.commands``)
does not import torch.
"""

from importlib import import_module

_EXPORTS = {
    'GNS': 'model', 'GNSConfig': 'model',
    'DEFAULT_WEIGHTS': 'simulator', 'LearnedSimulator': 'simulator', 'load_weights': 'simulator',
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    """Import ``name`` from its submodule on first access."""
    if name not in _EXPORTS:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    return getattr(import_module(f'{__name__}.{_EXPORTS[name]}'), name)
