"""``ros2 run diffdesign_ros foxglove_bridge``: the process of the node of :mod:`.foxglove_bridge`.

The node's module imports rclpy at its top, so it is imported after
:func:`~diffdesign_ros.nodes.rosenv.ensure_ros_environment`, which may re-execute the process
first to make the interface package importable (pip-only installs).
"""

import sys

from diffdesign_ros.nodes.common import run_node
from diffdesign_ros.nodes.rosenv import ensure_ros_environment


def main(argv: list[str] | None = None) -> int:
    """``ros2 run diffdesign_ros foxglove_bridge``."""
    ensure_ros_environment()
    from diffdesign_ros.nodes.foxglove_bridge import FoxgloveBridgeNode  # noqa: PLC0415 - after the environment

    return run_node(FoxgloveBridgeNode, argv, threads=2)


if __name__ == '__main__':
    sys.exit(main())
