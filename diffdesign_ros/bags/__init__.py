"""rosbag2 MCAP recording and reading of optimisation runs (rosbags + mcap; no ROS needed)."""

from diffdesign_ros.bags.reader import IterationLog, RunLog, read_run
from diffdesign_ros.bags.recorder import (
    DEFAULT_TOPICS,
    BagError,
    BagWriter,
    RunRecorder,
    move_aside,
)
from diffdesign_ros.bags.typestore import build_typestore, default_typestore, msg_defs_dir

__all__ = [
    'DEFAULT_TOPICS',
    'BagError',
    'BagWriter',
    'IterationLog',
    'RunLog',
    'RunRecorder',
    'build_typestore',
    'default_typestore',
    'move_aside',
    'msg_defs_dir',
    'read_run',
]
