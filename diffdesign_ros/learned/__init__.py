"""Learned graph-network simulator (GNS): graphs, model, training, rollouts, datasets.

Imports no ROS. ``LearnedSimulator`` is the simulator backend ``learned``.
"""

from diffdesign_ros.learned.model import GNS, GNSConfig
from diffdesign_ros.learned.simulator import DEFAULT_WEIGHTS, LearnedSimulator, load_weights

__all__ = ['DEFAULT_WEIGHTS', 'GNS', 'GNSConfig', 'LearnedSimulator', 'load_weights']
