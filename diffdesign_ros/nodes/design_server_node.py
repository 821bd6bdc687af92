"""``ros2 run diffdesign_ros design_server``: the process of the node of :mod:`.design_server`.

The node's module imports rclpy and ``diffdesign_msgs`` at its top, so it is imported after
:func:`~diffdesign_ros.nodes.rosenv.ensure_ros_environment`, which may re-execute the process
first to make the interface package importable (pip-only installs).
"""

import sys

from diffdesign_ros.nodes.common import run_node
from diffdesign_ros.nodes.rosenv import ensure_ros_environment


def main(argv: list[str] | None = None) -> int:
    """``ros2 run diffdesign_ros design_server``."""
    ensure_ros_environment()
    from diffdesign_ros.nodes.design_server import DesignServerNode  # noqa: PLC0415 - after the environment

    return run_node(DesignServerNode, argv, threads=16)


if __name__ == '__main__':
    sys.exit(main())
