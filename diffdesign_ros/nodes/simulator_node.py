"""``ros2 run diffdesign_ros simulator``: the process of the node of :mod:`.simulator`.

The node's module imports rclpy and ``diffdesign_msgs`` at its top, so it is imported after
:func:`~diffdesign_ros.nodes.rosenv.ensure_ros_environment`, which may re-execute the process
first to make the interface package importable (pip-only installs).
"""

import sys

from diffdesign_ros.nodes.common import run_node
from diffdesign_ros.nodes.rosenv import ensure_ros_environment


def main(argv: list[str] | None = None) -> int:
    """``ros2 run diffdesign_ros simulator``."""
    ensure_ros_environment()
    from diffdesign_ros.nodes.simulator import SimulatorNode  # noqa: PLC0415 - after the environment

    return run_node(SimulatorNode, argv, threads=4)


if __name__ == '__main__':
    sys.exit(main())
