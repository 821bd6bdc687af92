"""Ground-truth fluid design environment: tasks, tool kinematics, MLS-MPM water, energies."""

from diffdesign_ros.physics.energy import rbf_energy
from diffdesign_ros.physics.kinematics import tool_segments
from diffdesign_ros.physics.simulator import GroundTruthSimulator, Rollout
from diffdesign_ros.physics.tasks import SimConfig, Task, available_tasks, load_task

__all__ = [
    'GroundTruthSimulator',
    'Rollout',
    'SimConfig',
    'Task',
    'available_tasks',
    'load_task',
    'rbf_energy',
    'tool_segments',
]
