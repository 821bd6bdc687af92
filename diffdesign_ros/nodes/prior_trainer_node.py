"""``ros2 run diffdesign_ros prior_trainer``: the process of the node of :mod:`.prior_trainer`.

The node's module imports rclpy at its top, so it is imported after
:func:`~diffdesign_ros.nodes.rosenv.ensure_ros_environment`, which may re-execute the process
first to make the interface package importable (pip-only installs).
"""

import sys

from diffdesign_ros.nodes.common import run_node
from diffdesign_ros.nodes.rosenv import ensure_ros_environment


def main(argv: list[str] | None = None) -> int:
    """``ros2 run diffdesign_ros prior_trainer``."""
    ensure_ros_environment()
    from diffdesign_ros.nodes.prior_trainer import PriorTrainerNode  # noqa: PLC0415 - after the environment

    return run_node(PriorTrainerNode, argv, threads=4)


if __name__ == '__main__':
    sys.exit(main())
