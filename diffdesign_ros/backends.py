"""Simulator backends by name: ``ground_truth`` (MLS-MPM) and ``learned`` (the GNS).

Both follow one contract: ``rollout(task, designs[B, D], return_frames=...) -> Rollout`` and
``energy(task, designs[B, D]) -> [B]``; both also have
``energy_and_grad(task, designs) -> ([B], [B, D])`` (see :func:`has_gradients`). Instances are
built lazily and cached per process, because a backend holds compiled kernels or model weights.
"""

from __future__ import annotations

import threading

BACKENDS = ('ground_truth', 'learned')
_cache: dict[tuple, object] = {}
_lock = threading.Lock()


def make_simulator(name: str, **options):
    """Return the (cached) simulator of backend ``name``.

    Options: ``engine`` for ``ground_truth`` (``'taichi'`` or ``'warp'``), ``weights`` for
    ``learned`` (path of a weights file; default: the shipped weights). Raises ValueError
    for an unknown backend or one that cannot be built (e.g. missing weights).
    """
    if name not in BACKENDS:
        raise ValueError(f'unknown simulator backend {name!r}; known: {", ".join(BACKENDS)}')
    key = (name, tuple(sorted(options.items())))
    with _lock:
        if key not in _cache:
            _cache[key] = _build(name, options)
        return _cache[key]


def backend_class(name: str) -> type:
    """Return the simulator class of backend ``name`` (ValueError for an unknown one)."""
    if name not in BACKENDS:
        raise ValueError(f'unknown simulator backend {name!r}; known: {", ".join(BACKENDS)}')
    if name == 'ground_truth':
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        return GroundTruthSimulator
    from diffdesign_ros.learned.simulator import LearnedSimulator  # noqa: PLC0415

    return LearnedSimulator


def has_gradients(backend) -> bool:
    """Whether a backend computes ``energy_and_grad``: the one rule for gradient requests.

    ``backend`` is a backend name (answered from its class, without building it) or a
    simulator object (one passed in place of a named backend, e.g. a test's stub).
    """
    if isinstance(backend, str):
        try:
            backend = backend_class(backend)
        except (ValueError, ImportError):
            return False
    return callable(getattr(backend, 'energy_and_grad', None))


def _build(name: str, options: dict):
    if name == 'ground_truth':
        from diffdesign_ros.physics.simulator import GroundTruthSimulator  # noqa: PLC0415

        return GroundTruthSimulator(**{k: v for k, v in options.items() if k == 'engine'})
    try:
        from diffdesign_ros.learned import LearnedSimulator  # noqa: PLC0415
    except ImportError as exc:
        raise ValueError(f'the learned backend is not available: {exc}') from None
    weights = options.get('weights') or None
    return LearnedSimulator(weights) if weights else LearnedSimulator()
