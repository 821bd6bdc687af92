"""rosbag2 (v9) MCAP bags that survive SIGKILL: one complete file per flush.

A bag is a directory with ``metadata.yaml`` and MCAP files, the layout of ``ros2 bag record``
with file splitting. :class:`BagWriter` buffers messages and, on every :meth:`BagWriter.flush`
(the design server flushes once per iteration), writes them as a new *complete* MCAP file
(temporary name, fsync, atomic rename) and then rewrites ``metadata.yaml`` the same way. A
process killed at any instant therefore leaves a bag whose metadata lists only complete files:
rosbags' AnyReader, the mcap library and ``ros2 bag`` read every flushed message. A clean
:meth:`BagWriter.close` compacts the files into one.

Schemas come from ``msg_defs/`` through the rosbags type store
(:func:`~diffdesign_ros.bags.typestore.default_typestore`); the CDR bytes are rosbags', so the
recorded type hashes are the RIHS01 hashes rclpy reports.

What ``ros2 bag play`` and ``ros2 bag reindex`` read is written the way rosbag2's MCAP storage
plugin writes it (metadata version 9): every topic carries its offered QoS profiles (in
``metadata.yaml`` and in the MCAP channel's ``offered_qos_profiles`` entry, as rosbag2's QoS
YAML) and its RIHS01 type hash (``type_description_hash`` / the channel's ``topic_type_hash``);
every MCAP file holds a Metadata record named ``rosbag2`` whose ``serialized_metadata`` is the
bag metadata as YAML, so metadata rebuilt from the files alone keeps ``custom_data`` and
``ros_distro``. File names follow rosbag2's ``<bag>_<index>.mcap``, the pattern reindexing
looks for. The QoS of a recorded run is :data:`ROLE_QOS`, the profiles the design server's
publishers are built from, so a played-back bag latches the goal, task and result again.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from diffdesign_ros.bags.fields import (
    candidates_fields,
    energies_fields,
    goal_fields,
    result_fields,
    task_fields,
)
from diffdesign_ros.bags.typestore import PKG, default_typestore, make_message

#: Message types of a recorded optimisation run.
GOAL_TYPE = f'{PKG}/action/Optimize_Goal'
TASK_TYPE = f'{PKG}/msg/TaskSpec'
DESIGNS_TYPE = f'{PKG}/msg/DesignBatch'
ENERGIES_TYPE = f'{PKG}/msg/EnergyBatch'
RESULT_TYPE = f'{PKG}/action/Optimize_Result'

#: Default topic names (the design server's, resolved in the root namespace).
DEFAULT_TOPICS = {
    'goal': '/design_server/goal',
    'task': '/design_server/task',
    'candidates': '/design_server/candidates',
    'energies': '/design_server/energies',
    'result': '/design_server/result',
}
TOPIC_TYPES = {'goal': GOAL_TYPE, 'task': TASK_TYPE, 'candidates': DESIGNS_TYPE,
               'energies': ENERGIES_TYPE, 'result': RESULT_TYPE}
#: The best design's rollout (:mod:`diffdesign_ros.bags.viz`), recorded at the end of a run
#: that has one: what Foxglove and RViz show and ``diffdesign bag render`` draws.
CLOUD_TYPE = 'sensor_msgs/msg/PointCloud2'
MARKERS_TYPE = 'visualization_msgs/msg/MarkerArray'
ROLLOUT_TOPICS = {'rollout_particles': '/design_server/rollout/particles',
                  'rollout_markers': '/design_server/rollout/markers'}
ROLLOUT_TYPES = {'rollout_particles': CLOUD_TYPE, 'rollout_markers': MARKERS_TYPE}
#: Frame of the recorded rollout's clouds and markers.
ROLLOUT_FRAME = 'world'

#: ROS distribution recorded in the bag metadata: the one of the type store's base types.
ROS_DISTRO = 'kilted'

#: Policy values of :class:`QosSpec`, spelled as rmw's ``rmw_qos_*_policy_to_str`` spells them
#: (the strings rosbag2 writes for metadata version 9).
QOS_POLICIES = {
    'history': ('system_default', 'keep_last', 'keep_all'),
    'reliability': ('system_default', 'reliable', 'best_effort', 'best_available'),
    'durability': ('system_default', 'transient_local', 'volatile', 'best_available'),
    'liveliness': ('system_default', 'automatic', 'manual_by_topic', 'best_available'),
}

#: rmw's RMW_DURATION_INFINITE as (sec, nsec): what the ROS graph reports for a deadline,
#: lifespan or liveliness lease duration that a publisher left unspecified (measured with
#: rclpy and Fast DDS on Kilted), hence what ``ros2 bag record`` writes for it.
DURATION_INFINITE = (9223372036, 854775807)


@dataclass(frozen=True)
class QosSpec:
    """A publisher QoS profile as plain data (no rclpy): what a topic offers and records.

    Policy names are rmw's lower-case strings (:data:`QOS_POLICIES`); rclpy's enums have the
    same names upper-cased (``DurabilityPolicy[spec.durability.upper()]``). Durations are
    nanoseconds, 0 meaning unspecified (rclpy's default ``Duration()``).

    Attributes:
        depth: history depth (queue size) of ``keep_last``.
        durability: ``volatile`` or ``transient_local`` (late joiners get the last ``depth``).
        reliability: ``reliable`` or ``best_effort``.
        history: ``keep_last`` or ``keep_all``.
        deadline_ns: deadline [ns], 0 = unspecified.
        lifespan_ns: lifespan [ns], 0 = unspecified.
        liveliness: ``automatic`` or ``manual_by_topic``.
        liveliness_lease_duration_ns: liveliness lease duration [ns], 0 = unspecified.
        avoid_ros_namespace_conventions: rclpy's flag of the same name.

    """

    depth: int
    durability: str = 'volatile'
    reliability: str = 'reliable'
    history: str = 'keep_last'
    deadline_ns: int = 0
    lifespan_ns: int = 0
    liveliness: str = 'automatic'
    liveliness_lease_duration_ns: int = 0
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        """Reject unknown policy names and negative depths or durations (ValueError)."""
        for policy, allowed in QOS_POLICIES.items():
            if getattr(self, policy) not in allowed:
                raise ValueError(f'QoS {policy} {getattr(self, policy)!r} is not one of '
                                 f'{", ".join(allowed)}')
        for name in ('depth', 'deadline_ns', 'lifespan_ns', 'liveliness_lease_duration_ns'):
            if int(getattr(self, name)) < 0:
                raise ValueError(f'QoS {name} must be >= 0, got {getattr(self, name)}')


#: QoS of the design server's publishers by role, the single source of those profiles: the
#: node builds its rclpy publishers from it and the recorder writes it as the topics' offered
#: QoS. The run's goal, task spec and result are latched (transient local) so that a
#: subscriber that joins late (a prior trainer, a replay consumer) still gets them; candidate
#: and energy batches are a stream, with room for a burst of batches.
ROLE_QOS = {
    'goal': QosSpec(depth=10, durability='transient_local'),
    'task': QosSpec(depth=10, durability='transient_local'),
    'candidates': QosSpec(depth=100),
    'energies': QosSpec(depth=100),
    'result': QosSpec(depth=10, durability='transient_local'),
    # a rollout's frames come in one burst; its scene is latched for a viewer that joins late
    'rollout_particles': QosSpec(depth=200),
    'rollout_markers': QosSpec(depth=1, durability='transient_local'),
}


def _qos_time(ns: int) -> dict:
    sec, nsec = DURATION_INFINITE if ns == 0 else divmod(int(ns), 1_000_000_000)
    return {'sec': sec, 'nsec': nsec}


def qos_profile_dict(spec: QosSpec) -> dict:
    """Return one entry of rosbag2's (metadata version 9) ``offered_qos_profiles`` list.

    Keys in rosbag2's order: history, depth, reliability, durability, deadline, lifespan,
    liveliness, liveliness_lease_duration, avoid_ros_namespace_conventions; durations as
    ``{sec, nsec}``, an unspecified one as the infinite duration the ROS graph reports for it.
    """
    return {'history': spec.history, 'depth': int(spec.depth),
            'reliability': spec.reliability, 'durability': spec.durability,
            'deadline': _qos_time(spec.deadline_ns), 'lifespan': _qos_time(spec.lifespan_ns),
            'liveliness': spec.liveliness,
            'liveliness_lease_duration': _qos_time(spec.liveliness_lease_duration_ns),
            'avoid_ros_namespace_conventions': bool(spec.avoid_ros_namespace_conventions)}


def _dump_yaml(data) -> str:
    """Dump ``data`` as block-style YAML in its key order, one line per scalar.

    PyYAML's libyaml emitter: every flush writes the bag metadata twice (metadata.yaml and the
    new file's ``rosbag2`` record), which a pure-Python emitter makes the cost of a flush.
    """
    import yaml  # noqa: PLC0415

    dumper = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)
    return yaml.dump(data, Dumper=dumper, sort_keys=False, default_flow_style=False,
                     allow_unicode=True, width=1 << 16)


def qos_profiles_yaml(specs) -> str:
    """Return rosbag2's YAML of a QoS profile list (the MCAP channel ``offered_qos_profiles``).

    ``specs`` is a sequence of :class:`QosSpec`; an empty one gives ``[]``, as rosbag2 writes
    for a topic without offered profiles.
    """
    return _dump_yaml([qos_profile_dict(s) for s in specs])


class BagError(ValueError):
    """A bag cannot be written or read as a diffdesign run (names the bag and the problem)."""


@dataclass(frozen=True)
class _Topic:
    name: str
    msgtype: str
    msgdef: str
    digest: str
    qos: tuple[QosSpec, ...] = ()


def _fsync_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temporary file, fsync, rename, fsync directory."""
    tmp = path.with_name(path.name + '.tmp')
    with open(tmp, 'wb') as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def move_aside(bag: str | Path) -> Path:
    """Move the bag of an interrupted run to ``<its folder>/.partial/<name>-<time>``.

    Nothing is deleted: a killed run's messages stay readable there while the run is repeated.
    """
    bag = Path(bag)
    aside = bag.parent / '.partial' / f'{bag.name}-{time.strftime("%Y%m%dT%H%M%S")}'
    aside.parent.mkdir(parents=True, exist_ok=True)
    os.replace(bag, aside)
    return aside


class BagWriter:
    """Write a rosbag2 v9 MCAP bag that is complete after every :meth:`flush`.

    Args:
        path: bag directory to create (must not exist).
        store: rosbags type store (default: the one of ``msg_defs/``).
        custom_data: string key/values for ``metadata.yaml``'s ``custom_data``.

    """

    def __init__(self, path: str | Path, *, store=None,
                 custom_data: dict[str, str] | None = None) -> None:
        """Create the bag directory; raises BagError if it already exists."""
        self.path = Path(path)
        try:
            self.path.mkdir(parents=True)
        except FileExistsError:
            raise BagError(f'{self.path} exists already, not overwriting') from None
        self.store = store or default_typestore()
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self.topics: dict[str, _Topic] = {}
        self._pending: list[tuple[str, int, bytes]] = []
        self._messages: list[tuple[str, int, bytes]] = []  # everything, for compaction
        self._files: list[dict] = []  # metadata entries of the complete files
        self._closed = False

    # ------------------------------------------------------------------ writing
    def add_topic(self, topic: str, msgtype: str, qos=()) -> None:
        """Register a topic of ``msgtype`` (``pkg/msg/Name``); KeyError for an unknown type.

        ``qos`` is the topic's offered QoS: one :class:`QosSpec` or a sequence of them (one
        per publisher, as ``ros2 bag record`` stores them); empty, a player falls back to its
        default profile.
        """
        if msgtype not in self.store.fielddefs:
            raise KeyError(f'message type {msgtype!r} is not in the type store')
        qos = (qos,) if isinstance(qos, QosSpec) else tuple(qos)
        if not all(isinstance(q, QosSpec) for q in qos):
            raise TypeError(f'{topic}: qos must be QosSpec values, got {qos!r}')
        msgdef, _ = self.store.generate_msgdef(msgtype, ros_version=2)
        self.topics[topic] = _Topic(topic, msgtype, msgdef, self.store.hash_rihs01(msgtype),
                                    qos)

    def write(self, topic: str, message, stamp_ns: int | None = None) -> None:
        """Buffer one message (a rosbags message or a dict of fields) until the next flush."""
        if self._closed:
            raise BagError(f'{self.path}: bag is closed')
        if topic not in self.topics:
            raise BagError(f'{self.path}: topic {topic!r} was not added')
        msgtype = self.topics[topic].msgtype
        if isinstance(message, dict):
            message = make_message(self.store, msgtype, message)
        data = bytes(self.store.serialize_cdr(message, msgtype))
        self._pending.append((topic, time.time_ns() if stamp_ns is None else int(stamp_ns),
                              data))

    def flush(self) -> Path | None:
        """Write the buffered messages as one new complete MCAP file; update metadata.yaml."""
        if not self._pending:
            return None
        name = self._file_name(len(self._files))
        files = [*self._files, self._file_entry(name, self._pending)]
        info = self._bag_info(files, [*self._messages, *self._pending])
        self._write_file(name, self._pending, info)
        self._messages.extend(self._pending)
        self._files = files
        self._pending = []
        self._write_metadata(info)
        return self.path / name

    def close(self) -> None:
        """Flush, then compact every file into one (a clean end); idempotent.

        The compacted file takes the next free index (``<bag>_<n>.mcap``): the files it
        replaces stay listed, complete and untouched until metadata.yaml names it instead.
        """
        if self._closed:
            return
        self.flush()
        self._closed = True
        if len(self._files) <= 1:
            return
        old = [f['path'] for f in self._files]
        name = self._file_name(len(self._files))
        files = [self._file_entry(name, self._messages)]
        info = self._bag_info(files, self._messages)
        self._write_file(name, self._messages, info)
        self._files = files
        self._write_metadata(info)
        for path in old:  # listed nowhere now; a kill here leaves only stray files
            (self.path / path).unlink(missing_ok=True)

    def __enter__(self) -> BagWriter:
        """Use as a context manager; closes (compacts) on exit."""
        return self

    def __exit__(self, *exc) -> None:
        """Close on exit, also after an exception (everything written is kept)."""
        self.close()

    # ------------------------------------------------------------------ files
    def _file_name(self, index: int) -> str:
        """Return rosbag2's split-file name, the ``<name>_<index>.<ext>`` reindexing finds."""
        return f'{self.path.name}_{index}.mcap'

    def _write_file(self, name: str, messages: list[tuple[str, int, bytes]],
                    info: dict) -> None:
        """Write one complete MCAP file of ``messages`` whose ``rosbag2`` record is ``info``."""
        from io import BytesIO  # noqa: PLC0415

        from mcap.writer import CompressionType, Writer  # noqa: PLC0415

        buf = BytesIO()
        writer = Writer(buf, compression=CompressionType.ZSTD)
        writer.start(profile='ros2', library='diffdesign_ros')
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for topic in sorted({t for t, _, _ in messages}):
            info_t = self.topics[topic]
            if info_t.msgtype not in schemas:
                schemas[info_t.msgtype] = writer.register_schema(
                    name=info_t.msgtype, encoding='ros2msg', data=info_t.msgdef.encode())
            channels[topic] = writer.register_channel(
                topic=topic, message_encoding='cdr', schema_id=schemas[info_t.msgtype],
                metadata={'offered_qos_profiles': qos_profiles_yaml(info_t.qos),
                          'topic_type_hash': info_t.digest})
        for seq, (topic, stamp, data) in enumerate(messages):
            writer.add_message(channel_id=channels[topic], log_time=stamp, data=data,
                               publish_time=stamp, sequence=seq)
        # rosbag2's MCAP storage reads the bag metadata back from this record when the
        # metadata is rebuilt from the files (reindex): custom_data and ros_distro live here
        writer.add_metadata('rosbag2', {'serialized_metadata': _dump_yaml(info)})
        writer.finish()
        _fsync_write(self.path / name, buf.getvalue())

    @staticmethod
    def _file_entry(name: str, messages: list[tuple[str, int, bytes]]) -> dict:
        stamps = [s for _, s, _ in messages]
        return {'path': name, 'starting_time': {'nanoseconds_since_epoch': min(stamps)},
                'duration': {'nanoseconds': max(stamps) - min(stamps)},
                'message_count': len(messages)}

    def _bag_info(self, files: list[dict], messages: list[tuple[str, int, bytes]]) -> dict:
        """Return the bag metadata (version 9, rosbag2's keys and order) of ``files``."""
        counts: dict[str, int] = {}
        for topic, _, _ in messages:
            counts[topic] = counts.get(topic, 0) + 1
        start = min(f['starting_time']['nanoseconds_since_epoch'] for f in files)
        end = max(f['starting_time']['nanoseconds_since_epoch'] + f['duration']['nanoseconds']
                  for f in files)
        return {
            'version': 9,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': end - start},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(counts.values()),
            'topics_with_message_count': [
                {'topic_metadata': {
                    'name': t.name, 'type': t.msgtype, 'serialization_format': 'cdr',
                    'offered_qos_profiles': [qos_profile_dict(q) for q in t.qos],
                    'type_description_hash': t.digest},
                 'message_count': counts.get(t.name, 0)}
                for t in self.topics.values()],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [f['path'] for f in files],
            'files': files,
            'custom_data': dict(self.custom_data) or None,
            'ros_distro': ROS_DISTRO,
        }

    def _write_metadata(self, info: dict) -> None:
        _fsync_write(self.path / 'metadata.yaml',
                     _dump_yaml({'rosbag2_bagfile_information': info}).encode())


# ---------------------------------------------------------------------------- run recorder
class RunRecorder:
    """Record one optimisation run to a bag: a run observer (``optim.run.RunObserver``).

    Writes the goal and task spec at once, every candidate and energy batch, flushes after
    every completed iteration (so a SIGKILL loses at most the iteration in progress) and the
    result at the end.

    Args:
        path: bag directory to create.
        spec: the run's :class:`~diffdesign_ros.optim.run.RunSpec`.
        run_id: the run's identifier (stored in ``custom_data``).
        topics: topic names by role (``goal task candidates energies result`` and
            ``rollout_particles rollout_markers``), default :data:`DEFAULT_TOPICS` and
            :data:`ROLLOUT_TOPICS`.
        store: rosbags type store of the messages (default: this package's ``msg_defs/``).
        custom_data: more ``custom_data`` entries (e.g. the prior version that proposed the
            run's designs).

    """

    def __init__(self, path: str | Path, spec, run_id: str,
                 topics: dict[str, str] | None = None, store=None,
                 custom_data: dict[str, str] | None = None) -> None:
        """Create the bag and write the goal and the task spec (flushed at once)."""
        self.spec = spec
        self.topics = {**DEFAULT_TOPICS, **ROLLOUT_TOPICS, **(topics or {})}
        self.bag = BagWriter(path, store=store, custom_data={
            **(custom_data or {}),
            'diffdesign.run_id': run_id, 'diffdesign.method': spec.method,
            'diffdesign.task': spec.task, 'diffdesign.budget': str(spec.budget),
            'diffdesign.seed': str(spec.seed)})
        for role, msgtype in TOPIC_TYPES.items():
            self.bag.add_topic(self.topics[role], msgtype, ROLE_QOS[role])
        now = time.time_ns()
        self.bag.write(self.topics['goal'], goal_fields(spec), now)
        self.bag.write(self.topics['task'], task_fields(spec), now)
        self.bag.flush()

    @property
    def path(self) -> Path:
        """The bag directory."""
        return self.bag.path

    def on_candidates(self, batch) -> None:
        """Record a candidate batch (flushed with its energies)."""
        self.bag.write(self.topics['candidates'], candidates_fields(self.spec, batch),
                       batch.stamp_ns)

    def on_energies(self, batch) -> None:
        """Record an energy batch."""
        self.bag.write(self.topics['energies'], energies_fields(self.spec, batch),
                       batch.stamp_ns)

    def on_iteration(self, progress) -> None:
        """Make the completed iteration durable (flush it to a new file)."""
        self.bag.flush()

    def on_rollout(self, rollout) -> None:
        """Record the best design's rollout: its scene, then one cloud per frame.

        ``rollout`` is an :class:`~diffdesign_ros.optim.run.BestRollout`. The markers are
        stamped with the first frame; frame k ``k * frame_dt`` of simulated time later, so a
        bag played at 1x shows the water move once.
        """
        from diffdesign_ros.bags import viz  # noqa: PLC0415

        for role, msgtype in ROLLOUT_TYPES.items():
            if self.topics[role] not in self.bag.topics:
                self.bag.add_topic(self.topics[role], msgtype, ROLE_QOS[role])
        markers, clouds = viz.rollout_fields(self.spec.resolve(), rollout, ROLLOUT_FRAME)
        self.bag.write(self.topics['rollout_markers'], markers, rollout.stamp_ns)
        for stamp, cloud in clouds:
            self.bag.write(self.topics['rollout_particles'], cloud, stamp)
        self.bag.flush()

    def on_result(self, result) -> None:
        """Record the result and close (compact) the bag."""
        self.bag.write(self.topics['result'], result_fields(result, str(self.path)),
                       result.stamp_ns)
        self.bag.close()
