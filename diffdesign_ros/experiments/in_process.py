"""Energies computed in this process: the evaluate functions of experiment runs.

The design server evaluates through the evaluator node; campaigns, baselines and studies run
the same loop (:func:`~diffdesign_ros.optim.run.run_optimization`) with a simulator object
of this process (``energy(task, designs)``, and ``energy_and_grad`` where the backend has
gradients). Each batch of B designs is B simulator calls.
"""

from __future__ import annotations

from diffdesign_ros.backends import has_gradients
from diffdesign_ros.optim.methods import get_method


def evaluators(simulator, task):
    """Return ``(evaluate, evaluate_grad)`` of ``simulator`` on ``task`` for the run loop.

    ``evaluate_grad`` is None if the simulator has no gradients (:func:`has_gradients`).
    """

    def evaluate(designs, _iteration):
        return simulator.energy(task, designs), len(designs)

    def evaluate_grad(designs, _iteration):
        energies, grads = simulator.energy_and_grad(task, designs)
        return energies, grads, len(designs)

    return evaluate, evaluate_grad if has_gradients(simulator) else None


def require_gradients(methods, simulator, backend: str) -> None:
    """Raise ValueError if a method of ``methods`` needs gradients ``simulator`` lacks.

    ``backend`` names the simulator in the message. Called before any run starts, so a
    refused configuration leaves nothing behind.
    """
    need = [m for m in methods if get_method(m).needs_gradient]
    if need and not has_gradients(simulator):
        raise ValueError(f'method(s) {", ".join(need)} need gradients; backend {backend!r} '
                         'has no energy_and_grad')
