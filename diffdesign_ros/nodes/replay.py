"""``diffdesign replay <bag>``: republish a recorded run on its topics, like ``ros2 bag play``.

Reads the bag with :func:`diffdesign_ros.bags.reader.raw_messages` and publishes each
message's recorded CDR bytes unchanged on its recorded topic, keeping the recorded gaps
divided by ``rate`` (``rate=0``: as fast as possible). Publishers are reliable with a history
deep enough for the whole bag, so a subscriber matched before the start receives every message,
and keep the durability the recorded publisher offered: the goal, task spec and result are
latched (transient local) again, as ``ros2 bag play`` replays them.
"""

from __future__ import annotations

import importlib
import time
from pathlib import Path

from diffdesign_ros.nodes.rosenv import ensure_ros_environment


def message_class(msgtype: str):
    """``pkg/msg/Name`` or ``pkg/action/Name_Goal`` -> the rclpy message class."""
    pkg, kind, name = msgtype.split('/')
    module = importlib.import_module(f'{pkg}.{kind}')
    if hasattr(module, name):
        return getattr(module, name)
    base, _, part = name.rpartition('_')  # Optimize_Goal -> Optimize.Goal
    return getattr(getattr(module, base), part)


def replay(bag: str | Path, *, rate: float = 1.0, wait_subscribers: int = 0,
           wait_timeout: float = 30.0, progress: bool = True) -> dict:
    """Republish ``bag``; return the number of messages per topic.

    ``wait_subscribers``: first wait (at most ``wait_timeout`` s) until every topic has that
    many subscriptions. ``rate``: playback speed factor, 0 = as fast as possible.
    """
    ensure_ros_environment()
    import rclpy  # noqa: PLC0415
    from rclpy.qos import (  # noqa: PLC0415
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    from diffdesign_ros.bags.reader import raw_messages, recorded_durability  # noqa: PLC0415

    if rate < 0:
        raise ValueError(f'rate must be >= 0 (0 = as fast as possible), got {rate}')
    messages = list(raw_messages(bag, require_run=False))
    if not messages:
        raise ValueError(f'{bag}: the bag holds no messages')
    own = not rclpy.ok()
    if own:
        rclpy.init()
    node = rclpy.create_node('diffdesign_replay')
    durability = recorded_durability(bag)

    def qos(topic: str) -> QoSProfile:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(10, len(messages)),
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy[durability.get(topic, 'volatile').upper()])

    try:
        pubs = {}
        for topic, msgtype, _, _ in messages:
            if topic not in pubs:
                pubs[topic] = node.create_publisher(message_class(msgtype), topic, qos(topic))
        deadline = time.monotonic() + wait_timeout
        while wait_subscribers and time.monotonic() < deadline and any(
                p.get_subscription_count() < wait_subscribers for p in pubs.values()):
            time.sleep(0.05)
        counts = dict.fromkeys(pubs, 0)
        t0_bag, t0 = messages[0][2], time.monotonic()
        items = messages
        if progress:
            from tqdm import tqdm  # noqa: PLC0415

            items = tqdm(messages, desc=f'replay {Path(bag).name}', unit='msg')
        for topic, _msgtype, stamp, raw in items:
            if rate > 0:
                due = t0 + (stamp - t0_bag) / 1e9 / rate
                time.sleep(max(0.0, due - time.monotonic()))
            pubs[topic].publish(raw)
            counts[topic] += 1
        time.sleep(0.5)  # let reliable samples reach late readers before the writers go
        return {'messages': len(messages), 'topics': counts}
    finally:
        node.destroy_node()
        if own:
            rclpy.try_shutdown()
