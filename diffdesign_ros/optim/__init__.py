"""Design optimisers (CEM, random search; Adam and diffusion plug into the same registry)."""

from diffdesign_ros.optim.methods import METHODS, get_method, parse_options
from diffdesign_ros.optim.run import (
    EvaluationError,
    RunResult,
    RunSpec,
    run_optimization,
    validate_budget,
)

__all__ = [
    'METHODS',
    'EvaluationError',
    'RunResult',
    'RunSpec',
    'get_method',
    'parse_options',
    'run_optimization',
    'validate_budget',
]
