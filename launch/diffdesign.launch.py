"""Launch simulator, evaluator, design_server, prior_trainer with the shipped parameters.

    ros2 launch diffdesign_ros diffdesign.launch.py [params_file:=/path/nodes.yaml]
        [foxglove:=8765]

``foxglove:=PORT`` also starts the foxglove_bridge node (a Foxglove WebSocket server on PORT).
On pip-only machines (no launch_ros), ``diffdesign up [--foxglove]`` does the same.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, NotEqualsSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from launch import LaunchDescription


def generate_launch_description():
    """Four nodes (five with ``foxglove``), one process each, parameters from ``params_file``."""
    default = os.path.join(get_package_share_directory('diffdesign_ros'), 'config', 'nodes.yaml')
    params = LaunchConfiguration('params_file')
    foxglove = LaunchConfiguration('foxglove')
    nodes = [Node(package='diffdesign_ros', executable=name, name=name, output='screen',
                  parameters=[params], emulate_tty=True)
             for name in ('simulator', 'evaluator', 'design_server', 'prior_trainer')]
    bridge = Node(package='diffdesign_ros', executable='foxglove_bridge', name='foxglove_bridge',
                  output='screen', emulate_tty=True,
                  parameters=[params, {'port': ParameterValue(foxglove, value_type=int)}],
                  condition=IfCondition(NotEqualsSubstitution(foxglove, '')))
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default,
                              description='node parameters (ros__parameters YAML)'),
        DeclareLaunchArgument('foxglove', default_value='',
                              description='port of a Foxglove WebSocket bridge (empty: none)'),
        *nodes,
        bridge,
    ])
