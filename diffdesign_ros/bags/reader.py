"""Read a recorded optimisation run back from its bag (rosbags' rosbag2 reader).

:func:`read_run` returns the run as arrays: the goal, and per completed iteration the
candidate designs and their energies, plus the result if the run ended cleanly. It checks
what it reads and raises :class:`~diffdesign_ros.bags.recorder.BagError` naming the bag and
the problem for anything that is not a complete record of a run: no ``metadata.yaml``, a
truncated or corrupt MCAP file, a bag of other topics, a candidate batch without its energies
(unless the run ended in failure), shapes that do not match.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from diffdesign_ros.bags.recorder import (
    CLOUD_TYPE,
    DESIGNS_TYPE,
    ENERGIES_TYPE,
    GOAL_TYPE,
    MARKERS_TYPE,
    RESULT_TYPE,
    TASK_TYPE,
    BagError,
)


@dataclass
class IterationLog:
    """One completed iteration of a run.

    Attributes:
        iteration: 0-based iteration.
        designs: float64 ``[B, D]``.
        energies: float64 ``[B]``.
        simulator_calls: rollouts spent on the batch.
        compute_seconds: evaluation wall time [s].
        stamp_ns: header stamp of the candidate batch [ns].
        gradient_calls: how many of the calls were gradient evaluations.

    """

    iteration: int
    designs: np.ndarray
    energies: np.ndarray
    simulator_calls: int
    compute_seconds: float
    stamp_ns: int
    gradient_calls: int = 0


@dataclass
class RunLog:
    """A run read back from its bag.

    Attributes:
        path: the bag directory.
        run_id: identifier of the run.
        task: task name.
        goal: goal c (empty tuple = the task's default).
        backend: simulator backend requested ('' = evaluator default).
        method: optimiser.
        budget: simulator-call budget.
        seed: run seed.
        options_json: method options.
        definition: the task's definition (canonical JSON) when it is not the table entry
            ``task``; ``''`` otherwise and in bags recorded before definitions existed.
        iterations: every completed iteration, in order.
        result: the ``Optimize_Result`` fields, or None if the run did not end cleanly
            (killed): then ``iterations`` holds every iteration completed before the kill.

    """

    path: Path
    run_id: str
    task: str
    goal: tuple[float, ...]
    backend: str
    method: str
    budget: int
    seed: int
    options_json: str
    definition: str = ''
    iterations: list[IterationLog] = field(default_factory=list)
    result: dict | None = None

    @property
    def complete(self) -> bool:
        """Whether the run ended with a recorded result."""
        return self.result is not None

    def task_object(self):
        """Rebuild the run's task from the bag alone (its definition, else the table)."""
        from diffdesign_ros.physics.tasks import resolve_task  # noqa: PLC0415

        return resolve_task(self.task, self.goal, self.definition)

    def designs(self) -> np.ndarray:
        """All evaluated designs of the run, ``[sum B, D]``."""
        return np.concatenate([it.designs for it in self.iterations])

    def energies(self) -> np.ndarray:
        """All energies of the run, ``[sum B]``."""
        return np.concatenate([it.energies for it in self.iterations])


def _stamp(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def recorded_topics(path: str | Path) -> list[tuple[str, str, int]]:
    """``(topic, type, message count)`` of every topic the bag's metadata.yaml lists."""
    import yaml  # noqa: PLC0415

    meta = yaml.safe_load((Path(path) / 'metadata.yaml').read_text())
    info = meta.get('rosbag2_bagfile_information', meta)
    return [(e['topic_metadata']['name'], e['topic_metadata']['type'], int(e['message_count']))
            for e in info.get('topics_with_message_count', [])]


def recorded_durability(path: str | Path) -> dict[str, str]:
    """Topic -> the durability its recorded publisher offered (metadata.yaml, version 9).

    ``'transient_local'`` when any recorded publisher of the topic offered it, else
    ``'volatile'`` (also for bags that recorded no QoS).
    """
    import yaml  # noqa: PLC0415

    meta = yaml.safe_load((Path(path) / 'metadata.yaml').read_text())
    info = meta.get('rosbag2_bagfile_information', meta)
    out = {}
    for entry in info.get('topics_with_message_count', []):
        topic = entry['topic_metadata']
        profiles = topic.get('offered_qos_profiles') or []
        if isinstance(profiles, str):  # metadata before version 9: one YAML string
            profiles = yaml.safe_load(profiles) or []
        durable = any(p.get('durability') == 'transient_local' for p in profiles)
        out[topic['name']] = 'transient_local' if durable else 'volatile'
    return out


def raw_messages(path: str | Path, *, require_run: bool = True):
    """Yield ``(topic, msgtype, log_time_ns, cdr_bytes)`` of a bag in log-time order.

    With ``require_run`` the bag must hold a diffdesign run (a goal and candidate batches).
    Raises BagError naming the bag for a missing metadata.yaml, a truncated or corrupt file
    or (``require_run``) a bag of other topics.
    """
    for topic, msgtype, stamp, raw, _store in _read(path, require_run):
        yield topic, msgtype, stamp, raw


def _read(path: str | Path, require_run: bool):
    """:func:`raw_messages`, plus the type store of the bag's own message definitions."""
    from rosbags.rosbag2 import Reader  # noqa: PLC0415
    from rosbags.rosbag2.errors import ReaderError  # noqa: PLC0415
    from rosbags.serde import SerdeError  # noqa: PLC0415
    from rosbags.typesys import TypesysError  # noqa: PLC0415

    path = Path(path)
    if not path.is_dir():
        raise BagError(f'{path}: not a bag directory')
    if not (path / 'metadata.yaml').is_file():
        raise BagError(f'{path}: no metadata.yaml; not a rosbag2 bag (or one whose writer '
                       'died before its first flush)')
    try:
        with Reader(path) as reader:
            types = {c.msgtype for c in reader.connections}
            if require_run and not {GOAL_TYPE, DESIGNS_TYPE} <= types:
                raise BagError(f'{path}: not a diffdesign run (no {GOAL_TYPE} and '
                               f'{DESIGNS_TYPE} topics; it has: '
                               f'{", ".join(sorted(types)) or "none"})')
            store = _typestore(frozenset(
                (c.msgtype, c.msgdef.format.name, c.msgdef.data, c.digest)
                for c in reader.connections))
            for conn, stamp, raw in reader.messages():
                yield conn.topic, conn.msgtype, int(stamp), bytes(raw), store
    except BagError:
        raise
    except (ReaderError, SerdeError, TypesysError, OSError, ValueError, KeyError,
            AssertionError) as exc:  # rosbags asserts on some malformed records
        raise BagError(f'{path}: unreadable bag (truncated or corrupt?): '
                       f'{type(exc).__name__}: {exc}') from None


@lru_cache(maxsize=32)
def _typestore(definitions: frozenset[tuple[str, str, str, str]]):
    """Return the rosbags type store of a bag's message definitions, shared by bags that agree.

    ``definitions``: ``(msgtype, format, text, type hash)`` per connection, as the bag stores
    them (its MCAP schemas). Bags of one interface version hold the same definitions, so a
    dataset of thousands of bags parses them, and generates their CDR decoders, once. A stored
    hash that disagrees with its definition is a corrupt bag (ValueError), as in AnyReader.
    """
    from rosbags.typesys import (  # noqa: PLC0415
        Stores,
        get_types_from_idl,
        get_types_from_msg,
        get_typestore,
    )

    typs: dict = {}
    for msgtype, fmt, text, _digest in sorted(definitions):
        if fmt == 'MSG':
            typs.update(get_types_from_msg(text, msgtype))
        elif fmt == 'IDL':
            sep = '=' * 80 + '\n'
            parts = ([p.split('\n', 1)[1] for p in text.split(sep)[1:]]
                     if text.startswith(f'{sep}IDL: ') else [text])
            for idl in parts:
                typs.update(get_types_from_idl(idl))
        # else: a topic registered without a definition (no message written): nothing to decode
    store = get_typestore(Stores.EMPTY)
    store.register(typs)
    for msgtype, fmt, _text, digest in definitions:
        if digest and fmt in ('MSG', 'IDL') and store.hash_rihs01(msgtype) != digest:
            raise ValueError(f'message type {msgtype} hash mismatch: the bag says {digest}, '
                             f'its definition hashes to {store.hash_rihs01(msgtype)}')
    return store


_RUN_TYPES = (GOAL_TYPE, TASK_TYPE, DESIGNS_TYPE, ENERGIES_TYPE, RESULT_TYPE)


def _messages(path: Path):
    """Yield ``(msgtype, message)`` of the run's types in log order; BagError if unreadable.

    Messages are decoded with the definitions stored in the bag (its MCAP schemas), not with
    this package's current ``msg_defs/``: a bag recorded before a field was added still reads,
    and the field is missing from its messages (read_run then uses the field's default).
    """
    for _topic, msgtype, _t, raw, store in _read(path, True):
        if msgtype in _RUN_TYPES:
            try:
                yield msgtype, store.deserialize_cdr(raw, msgtype)
            except Exception as exc:  # noqa: BLE001 - any decode failure is a corrupt bag
                raise BagError(f'{path}: cannot decode a {msgtype} message: {exc}') from None


def read_run(path: str | Path) -> RunLog:
    """Read the run recorded in bag ``path``; BagError for anything but a run's record."""
    path = Path(path)
    log: RunLog | None = None
    pending: dict[int, object] = {}
    for msgtype, msg in _messages(path):
        if msgtype == GOAL_TYPE:
            if log is not None:
                raise BagError(f'{path}: more than one goal; one bag records one run')
            log = RunLog(path=path, run_id='', task=msg.task.name,
                         goal=tuple(float(g) for g in msg.task.goal), backend=msg.task.backend,
                         method=msg.method, budget=int(msg.budget), seed=int(msg.seed),
                         options_json=msg.options_json,
                         definition=str(getattr(msg.task, 'definition', '')))
            continue
        if log is None:
            raise BagError(f'{path}: {msgtype} before the run goal')
        if msgtype == DESIGNS_TYPE:
            n, d = int(msg.batch_size), int(msg.dim)
            data = np.asarray(msg.data, np.float64)
            if data.size != n * d or n == 0:
                raise BagError(f'{path}: iteration {msg.iteration}: {data.size} design values '
                               f'for batch_size {n} x dim {d}')
            if msg.iteration in pending or msg.iteration != len(log.iterations):
                raise BagError(f'{path}: candidate batch of iteration {msg.iteration} out of '
                               f'order (expected {len(log.iterations)})')
            log.run_id = log.run_id or msg.run_id
            pending[int(msg.iteration)] = msg
        elif msgtype == ENERGIES_TYPE:
            cand = pending.pop(int(msg.iteration), None)
            if cand is None:
                raise BagError(f'{path}: energies of iteration {msg.iteration} without its '
                               'candidate batch')
            e = np.asarray(msg.energies, np.float64)
            if e.size != cand.batch_size:
                raise BagError(f'{path}: iteration {msg.iteration}: {e.size} energies for '
                               f'{cand.batch_size} designs')
            log.iterations.append(IterationLog(
                iteration=int(msg.iteration),
                designs=np.asarray(cand.data, np.float64).reshape(cand.batch_size, cand.dim),
                energies=e, simulator_calls=int(msg.simulator_calls),
                compute_seconds=float(msg.compute_seconds), stamp_ns=_stamp(cand.header),
                gradient_calls=int(getattr(msg, 'gradient_calls', 0))))
        elif msgtype == RESULT_TYPE:
            log.result = {'error_code': int(msg.error_code), 'error_msg': msg.error_msg,
                          'best_design': np.asarray(msg.best_design, np.float64),
                          'best_energy': float(msg.best_energy),
                          'calls_used': int(msg.calls_used),
                          'gradient_calls': int(getattr(msg, 'gradient_calls', 0)),
                          'iterations': int(msg.iterations),
                          'bag_path': msg.bag_path,
                          'rollout_calls': int(getattr(msg, 'rollout_calls', 0))}
    if log is None:
        raise BagError(f'{path}: no run goal recorded')
    if pending and (log.result is None or log.result['error_code'] == 0):
        raise BagError(f'{path}: candidate batch of iteration {min(pending)} has no energies '
                       'in a run that did not fail')
    if log.result is not None and log.result['iterations'] != len(log.iterations):
        raise BagError(f'{path}: result says {log.result["iterations"]} iterations, the bag '
                       f'holds {len(log.iterations)}')
    return log


@dataclass
class RecordedRollout:
    """The best design's rollout as a run's bag recorded it (``~/rollout/*`` topics).

    Attributes:
        frames: fluid positions, float32 ``[F, N, 2]``, one per recorded cloud.
        stamps_ns: the clouds' header stamps [ns], int64 ``[F]``.
        segments: tool then obstacle segments of the markers, float64 ``[K + K_obs, 2, 2]``.
        n_tool_segments: K.
        frame_id: the frame of the clouds and markers.

    """

    frames: np.ndarray
    stamps_ns: np.ndarray
    segments: np.ndarray
    n_tool_segments: int
    frame_id: str


def read_rollout(path: str | Path) -> RecordedRollout:
    """Read the recorded rollout of bag ``path``; BagError if the bag holds none.

    No simulator is involved: the frames are the recorded clouds, the tool and walls the
    recorded markers (:mod:`diffdesign_ros.bags.viz` reads both back).
    """
    from diffdesign_ros.bags import viz  # noqa: PLC0415

    path = Path(path)
    frames, stamps, scene, frame_id = [], [], None, ''
    for _topic, msgtype, _t, raw, store in _read(path, True):
        if msgtype not in (CLOUD_TYPE, MARKERS_TYPE):
            continue
        try:
            msg = store.deserialize_cdr(raw, msgtype)
            if msgtype == CLOUD_TYPE:
                frames.append(viz.cloud_positions(msg)[0])
                stamps.append(_stamp(msg.header))
                frame_id = msg.header.frame_id
            else:
                scene = viz.marker_segments(msg)
        except Exception as exc:  # noqa: BLE001 - any decode failure is a corrupt bag
            raise BagError(f'{path}: cannot decode a {msgtype} message: {exc}') from None
    if not frames or scene is None:
        raise BagError(f'{path}: no recorded rollout ({CLOUD_TYPE} frames and a '
                       f'{MARKERS_TYPE} scene); the design server records one at the end of '
                       'a run that succeeded, unless its record_rollout is off')
    order = np.argsort(stamps, kind='stable')
    return RecordedRollout(np.stack(frames)[order], np.asarray(stamps, np.int64)[order],
                           scene[0], scene[1], frame_id)
