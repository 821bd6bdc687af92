"""foxglove_bridge node: the graph's topics live in the Foxglove app, no ROS on its machine.

A Foxglove WebSocket server (the ``foxglove-sdk`` package) on ``host``:``port`` (``port`` 0:
any free port; the node logs the one it bound). Open it in the Foxglove app: Open connection
-> Foxglove WebSocket -> ``ws://HOST:PORT``. Every second the node lists the graph's topics;
each new one whose fully qualified name matches a ``topics`` pattern (fnmatch) gets a raw
subscription (serialized CDR, never deserialized here) and one Foxglove channel: message
encoding ``cdr``, schema ``ros2msg`` named by the ROS type (``sensor_msgs/msg/PointCloud2``)
with the full message definition from the project's rosbags type store. Topics whose type
the store lacks are skipped (one log line). Each message is logged with its receive time.
The subscription matches the publishers: transient local if every publisher is (the design
server's latched goal, task, result and rollout scene), best effort if any publisher is, else
reliable. The Foxglove server has no latching of its own, so the bridge keeps the last message
of each latched topic and logs it again when a client subscribes (clients subscribed already
get that message twice): a viewer that connects after a run still sees its scene and result.
"""

from __future__ import annotations

from fnmatch import fnmatchcase

import foxglove
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from diffdesign_ros.bags.typestore import default_typestore
from diffdesign_ros.nodes.common import declare
from diffdesign_ros.nodes.replay import message_class

#: The design server's run topics and rollouts (fnmatch's ``*`` spans ``/``), the simulators'
#: (pool members too) states.
DEFAULT_TOPICS = ['/design_server/*', '/simulator/particles', '/simulator/markers',
                  '/simulator_*/simulator/particles', '/simulator_*/simulator/markers']


def subscription_qos(publishers) -> QoSProfile:
    """QoS that receives from every publisher in ``publishers`` (TopicEndpointInfo list)."""
    offered = [p.qos_profile for p in publishers]
    latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    lossy = any(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in offered)
    return QoSProfile(
        depth=100,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        reliability=ReliabilityPolicy.BEST_EFFORT if lossy else ReliabilityPolicy.RELIABLE)


class Latch:
    """Server listener: a client that subscribes to a latched channel gets its last message."""

    def __init__(self) -> None:
        """Hold nothing yet."""
        self.last: dict[int, tuple] = {}  # channel id -> (channel, raw bytes, log time)

    def keep(self, channel, raw: bytes, log_time: int) -> None:
        """Remember ``raw`` as ``channel``'s last message."""
        self.last[channel.id()] = (channel, raw, log_time)

    def on_subscribe(self, client, channel) -> None:
        """Log the channel's last message again (to every subscriber of the channel)."""
        held = self.last.get(channel.id)
        if held is not None:
            held[0].log(held[1], log_time=held[2])


class FoxgloveBridgeNode(Node):
    """Serve the matching topics of the graph to Foxglove WebSocket clients."""

    def __init__(self) -> None:
        """Declare the parameters, start the server and the topic discovery timer."""
        super().__init__('foxglove_bridge')
        port = declare(self, 'port', 8765, 'WebSocket port (0: any free port)',
                       int_range=(0, 65535))
        host = declare(self, 'host', '127.0.0.1', "address to bind ('0.0.0.0': every interface)")
        self.patterns = list(declare(self, 'topics', DEFAULT_TOPICS,
                                     'fnmatch patterns of the fully qualified topics served'))
        self.store = default_typestore()
        self.sinks = foxglove.Context()  # the channels of this node go to its server only
        self.latch = Latch()
        self.server = foxglove.start_server(name='diffdesign', host=host, port=port,
                                            context=self.sinks, server_listener=self.latch)
        self.channels: dict[str, foxglove.Channel] = {}
        self.skipped: set[str] = set()
        self.create_timer(1.0, self.discover)
        self.get_logger().info(
            f'foxglove_bridge serving on ws://{host}:{self.server.port} (Foxglove app: Open '
            f'connection -> Foxglove WebSocket); topics {self.patterns}')

    def discover(self) -> None:
        """Bridge every new matching topic that has publishers."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self.channels or topic in self.skipped:
                continue
            if not any(fnmatchcase(topic, p) for p in self.patterns):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if publishers:  # a topic known only from its subscriptions: look again later
                self.bridge(topic, types[0], publishers)

    def bridge(self, topic: str, msgtype: str, publishers) -> None:
        """Create the channel of ``topic`` and its raw subscription (or skip the topic)."""
        try:
            msgdef = self.store.generate_msgdef(msgtype, ros_version=2)[0]
            cls = message_class(msgtype)
        except Exception as exc:  # noqa: BLE001 - rosbags: TypesysError, AssertionError
            self.skipped.add(topic)
            self.get_logger().info(f'not bridging {topic}: no definition of {msgtype} ({exc!r})')
            return
        schema = foxglove.Schema(name=msgtype, encoding='ros2msg', data=msgdef.encode())
        channel = foxglove.Channel(topic, schema=schema, message_encoding='cdr',
                                   context=self.sinks)
        self.channels[topic] = channel
        clock = self.get_clock()
        qos = subscription_qos(publishers)
        latched = qos.durability == DurabilityPolicy.TRANSIENT_LOCAL

        def forward(raw: bytes) -> None:
            now = clock.now().nanoseconds
            if latched:
                self.latch.keep(channel, raw, now)
            channel.log(raw, log_time=now)

        self.create_subscription(cls, topic, forward, qos, raw=True)
        self.get_logger().info(f'bridging {topic} ({msgtype}, {qos.durability.name.lower()})')

    def shutdown(self) -> None:
        """Close the channels and stop the server."""
        for channel in self.channels.values():
            channel.close()
        self.server.stop()
