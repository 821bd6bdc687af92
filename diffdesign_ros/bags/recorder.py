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
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from io import StringIO
from pathlib import Path

import numpy as np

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


class BagError(ValueError):
    """A bag cannot be written or read as a diffdesign run (names the bag and the problem)."""


@dataclass(frozen=True)
class _Topic:
    name: str
    msgtype: str
    msgdef: str
    digest: str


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
    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register a topic of ``msgtype`` (``pkg/msg/Name``); KeyError for an unknown type."""
        if msgtype not in self.store.fielddefs:
            raise KeyError(f'message type {msgtype!r} is not in the type store')
        msgdef, _ = self.store.generate_msgdef(msgtype, ros_version=2)
        self.topics[topic] = _Topic(topic, msgtype, msgdef, self.store.hash_rihs01(msgtype))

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
        name = f'{self.path.name}_{len(self._files)}.mcap'
        self._write_file(name, self._pending)
        self._messages.extend(self._pending)
        self._files.append(self._file_entry(name, self._pending))
        self._pending = []
        self._write_metadata()
        return self.path / name

    def close(self) -> None:
        """Flush, then compact every file into one (a clean end); idempotent."""
        if self._closed:
            return
        self.flush()
        self._closed = True
        if len(self._files) <= 1:
            return
        old = [f['path'] for f in self._files]
        name = f'{self.path.name}.mcap'
        self._write_file(name, self._messages)
        self._files = [self._file_entry(name, self._messages)]
        self._write_metadata()
        for path in old:  # listed nowhere now; a kill here leaves only stray files
            (self.path / path).unlink(missing_ok=True)

    def __enter__(self) -> BagWriter:
        """Use as a context manager; closes (compacts) on exit."""
        return self

    def __exit__(self, *exc) -> None:
        """Close on exit, also after an exception (everything written is kept)."""
        self.close()

    # ------------------------------------------------------------------ files
    def _write_file(self, name: str, messages: list[tuple[str, int, bytes]]) -> None:
        from io import BytesIO  # noqa: PLC0415

        from mcap.writer import CompressionType, Writer  # noqa: PLC0415

        buf = BytesIO()
        writer = Writer(buf, compression=CompressionType.ZSTD)
        writer.start(profile='ros2', library='diffdesign_ros')
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for topic in sorted({t for t, _, _ in messages}):
            info = self.topics[topic]
            if info.msgtype not in schemas:
                schemas[info.msgtype] = writer.register_schema(
                    name=info.msgtype, encoding='ros2msg', data=info.msgdef.encode())
            channels[topic] = writer.register_channel(
                topic=topic, message_encoding='cdr', schema_id=schemas[info.msgtype],
                metadata={'offered_qos_profiles': '[]'})
        for seq, (topic, stamp, data) in enumerate(messages):
            writer.add_message(channel_id=channels[topic], log_time=stamp, data=data,
                               publish_time=stamp, sequence=seq)
        writer.finish()
        _fsync_write(self.path / name, buf.getvalue())

    @staticmethod
    def _file_entry(name: str, messages: list[tuple[str, int, bytes]]) -> dict:
        stamps = [s for _, s, _ in messages]
        return {'path': name, 'starting_time': {'nanoseconds_since_epoch': min(stamps)},
                'duration': {'nanoseconds': max(stamps) - min(stamps)},
                'message_count': len(messages)}

    def _write_metadata(self) -> None:
        from ruamel.yaml import YAML  # noqa: PLC0415 - rosbags' YAML library

        counts: dict[str, int] = {}
        for topic, _, _ in self._messages:
            counts[topic] = counts.get(topic, 0) + 1
        start = min(f['starting_time']['nanoseconds_since_epoch'] for f in self._files)
        end = max(f['starting_time']['nanoseconds_since_epoch'] + f['duration']['nanoseconds']
                  for f in self._files)
        info = {
            'version': 9,
            'storage_identifier': 'mcap',
            'relative_file_paths': [f['path'] for f in self._files],
            'duration': {'nanoseconds': end - start},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(counts.values()),
            'topics_with_message_count': [
                {'topic_metadata': {'name': t.name, 'type': t.msgtype,
                                    'serialization_format': 'cdr', 'offered_qos_profiles': [],
                                    'type_description_hash': t.digest},
                 'message_count': counts.get(t.name, 0)}
                for t in self.topics.values()],
            'compression_format': '',
            'compression_mode': '',
            'files': self._files,
            'custom_data': self.custom_data or None,
            'ros_distro': 'kilted',
        }
        yaml = YAML(typ='safe')
        yaml.default_flow_style = False
        text = StringIO()
        yaml.dump({'rosbag2_bagfile_information': info}, text)
        _fsync_write(self.path / 'metadata.yaml', text.getvalue().encode())


# ---------------------------------------------------------------------------- run recorder
def task_fields(spec) -> dict:
    """TaskSpec message fields of a :class:`~diffdesign_ros.optim.run.RunSpec`."""
    return {'name': spec.task, 'goal': list(spec.goal or ()), 'backend': spec.backend}


def _header(stamp_ns: int) -> dict:
    return {'stamp': {'sec': stamp_ns // 1_000_000_000, 'nanosec': stamp_ns % 1_000_000_000},
            'frame_id': ''}


def candidates_fields(spec, batch) -> dict:
    """DesignBatch fields of a :class:`~diffdesign_ros.optim.run.Candidates` event."""
    b, d = batch.designs.shape
    return {'header': _header(batch.stamp_ns), 'run_id': batch.run_id,
            'iteration': batch.iteration, 'task': task_fields(spec), 'batch_size': b,
            'dim': d, 'data': batch.designs.reshape(-1)}


def energies_fields(spec, batch) -> dict:
    """EnergyBatch fields of a :class:`~diffdesign_ros.optim.run.Energies` event."""
    return {'header': _header(batch.stamp_ns), 'run_id': batch.run_id,
            'iteration': batch.iteration, 'task': task_fields(spec),
            'energies': batch.energies, 'simulator_calls': batch.simulator_calls,
            'compute_seconds': batch.compute_seconds, 'gradient_calls': batch.gradient_calls}


#: Optimize.Result error codes of the run statuses (msg_defs/action/Optimize.action).
STATUS_CODES = {'succeeded': 0, 'simulation_failed': 5, 'canceled': 6}


def result_fields(result, bag_path: str = '') -> dict:
    """Optimize_Result fields of a :class:`~diffdesign_ros.optim.run.RunResult`."""
    return {'error_code': STATUS_CODES[result.status], 'error_msg': result.message,
            'best_design': np.asarray(result.best_design, np.float64),
            'best_energy': float(result.best_energy), 'calls_used': result.calls_used,
            'gradient_calls': result.gradient_calls, 'iterations': result.iterations,
            'bag_path': bag_path}


def goal_fields(spec) -> dict:
    """Optimize_Goal fields of a :class:`~diffdesign_ros.optim.run.RunSpec`."""
    return {'task': task_fields(spec), 'method': spec.method, 'budget': int(spec.budget),
            'seed': int(spec.seed), 'options_json': spec.options_json()}


class RunRecorder:
    """Record one optimisation run to a bag: a run observer (``optim.run.RunObserver``).

    Writes the goal and task spec at once, every candidate and energy batch, flushes after
    every completed iteration (so a SIGKILL loses at most the iteration in progress) and the
    result at the end.

    Args:
        path: bag directory to create.
        spec: the run's :class:`~diffdesign_ros.optim.run.RunSpec`.
        run_id: the run's identifier (stored in ``custom_data``).
        topics: topic names by role (``goal task candidates energies result``), default
            :data:`DEFAULT_TOPICS`.
        store: rosbags type store of the messages (default: this package's ``msg_defs/``).

    """

    def __init__(self, path: str | Path, spec, run_id: str,
                 topics: dict[str, str] | None = None, store=None) -> None:
        """Create the bag and write the goal and the task spec (flushed at once)."""
        self.spec = spec
        self.topics = {**DEFAULT_TOPICS, **(topics or {})}
        self.bag = BagWriter(path, store=store, custom_data={
            'diffdesign.run_id': run_id, 'diffdesign.method': spec.method,
            'diffdesign.task': spec.task, 'diffdesign.budget': str(spec.budget),
            'diffdesign.seed': str(spec.seed)})
        for role, msgtype in TOPIC_TYPES.items():
            self.bag.add_topic(self.topics[role], msgtype)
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

    def on_result(self, result) -> None:
        """Record the result and close (compact) the bag."""
        self.bag.write(self.topics['result'], result_fields(result, str(self.path)),
                       result.stamp_ns)
        self.bag.close()
