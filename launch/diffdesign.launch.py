"""Launch simulator, evaluator, design_server, prior_trainer with the shipped parameters.

    ros2 launch diffdesign_ros diffdesign.launch.py [params_file:=/path/nodes.yaml]

On pip-only machines (no launch_ros), ``diffdesign up`` does the same.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description():
    """Four nodes, one process each, parameters from ``params_file``."""
    default = os.path.join(get_package_share_directory('diffdesign_ros'), 'config', 'nodes.yaml')
    params = LaunchConfiguration('params_file')
    nodes = [Node(package='diffdesign_ros', executable=name, name=name, output='screen',
                  parameters=[params], emulate_tty=True)
             for name in ('simulator', 'evaluator', 'design_server', 'prior_trainer')]
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default,
                              description='node parameters (ros__parameters YAML)'),
        *nodes,
    ])
