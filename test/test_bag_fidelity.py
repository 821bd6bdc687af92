"""A recorded run carries what rosbag2 (metadata version 9) writes, read back by other readers.

``ros2 bag play`` offers each topic the QoS recorded for it and ``ros2 bag reindex`` rebuilds
metadata.yaml from the MCAP files alone, so both must find what rosbag2's MCAP storage plugin
writes: per topic the offered QoS profiles (metadata.yaml and the MCAP channel's
``offered_qos_profiles``) and the RIHS01 type hash (``type_description_hash`` /
``topic_type_hash``), and per file a Metadata record ``rosbag2`` whose ``serialized_metadata``
is the bag metadata. Everything is read with PyYAML, the ``mcap`` reader and rosbags' QoS
parser, never with the recorder's own code; the hashes and QoS are checked against the
interface build and a live rclpy publisher.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosutil import PKG, ROOT, dds_env, run_domain

from diffdesign_ros.bags import RunRecorder, read_run
from diffdesign_ros.bags.recorder import DEFAULT_TOPICS, ROLE_QOS, ROLLOUT_TYPES, TOPIC_TYPES
from diffdesign_ros.optim import RunSpec, run_optimization
from diffdesign_ros.physics.tasks import load_task

TASK = load_task('contain')
SPEC = RunSpec(task='contain', goal=(0.5, 0.2), method='cem', budget=12, seed=3,
               options={'population': 4})
RUN_ID = 'fidelity-1'
#: rmw's RMW_DURATION_INFINITE, what rosbag2 records for an unspecified QoS duration.
INFINITE = {'sec': 9223372036, 'nsec': 854775807}
#: The design server's profiles, written out: the recorder's table must say the same.
EXPECTED_QOS = {
    'goal': ('transient_local', 10), 'task': ('transient_local', 10),
    'candidates': ('volatile', 100), 'energies': ('volatile', 100),
    'result': ('transient_local', 10),
    'rollout_particles': ('volatile', 200), 'rollout_markers': ('transient_local', 1),
}
#: rosbag2's keys, in the order its YAML encoder writes them (rosbag2_storage/yaml.hpp).
BAG_KEYS = ['version', 'storage_identifier', 'duration', 'starting_time', 'message_count',
            'topics_with_message_count', 'compression_format', 'compression_mode',
            'relative_file_paths', 'files', 'custom_data', 'ros_distro']
TOPIC_KEYS = ['name', 'type', 'serialization_format', 'offered_qos_profiles',
              'type_description_hash']
QOS_KEYS = ['history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
            'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions']
#: The file names `ros2 bag reindex` collects (rosbag2_cpp/reindexer.cpp).
REINDEX_PATTERN = re.compile(r'.+_(\d+)\.([a-zA-Z0-9])+')
ROLE_OF_TOPIC = {topic: role for role, topic in DEFAULT_TOPICS.items()}


def quadratic(designs: np.ndarray, iteration: int):
    """Return a smooth stand-in energy."""
    return (designs ** 2).sum(1), len(designs)


class NoResult:
    """Forward every event but the result: the bag stays as a killed run leaves it."""

    def __init__(self, recorder: RunRecorder) -> None:
        """Wrap ``recorder``."""
        self.rec = recorder

    def on_candidates(self, b):
        """Forward."""
        self.rec.on_candidates(b)

    def on_energies(self, b):
        """Forward."""
        self.rec.on_energies(b)

    def on_iteration(self, p):
        """Forward."""
        self.rec.on_iteration(p)

    def on_result(self, r):
        """Drop: no result, no compaction."""


@pytest.fixture(scope='module')
def closed_bag(tmp_path_factory) -> Path:
    """Record a cleanly finished run (compacted into one file)."""
    path = tmp_path_factory.mktemp('closed') / 'run'
    run_optimization(SPEC, TASK, quadratic, observers=(RunRecorder(path, SPEC, RUN_ID),),
                     run_id=RUN_ID)
    return path


@pytest.fixture(scope='module')
def open_bag(tmp_path_factory) -> Path:
    """Record a run whose recorder never sees the result: a file per flush, as a SIGKILL."""
    path = tmp_path_factory.mktemp('open') / 'run'
    run_optimization(SPEC, TASK, quadratic,
                     observers=(NoResult(RunRecorder(path, SPEC, RUN_ID)),), run_id=RUN_ID)
    return path


@pytest.fixture(scope='module')
def built_hashes(install_prefix) -> dict[str, str]:
    """RIHS01 hashes of the interface build (rosidl's type description JSON files)."""
    share = install_prefix / 'share' / PKG
    hashes = {}
    for path in share.glob('*/*.json'):
        for entry in json.loads(path.read_text())['type_hashes']:
            hashes[entry['type_name']] = entry['hash_string']
    return hashes


def info_of(bag: Path) -> dict:
    """Return metadata.yaml's ``rosbag2_bagfile_information``, loaded with PyYAML."""
    return yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']


def mcap_summary(path: Path):
    """Return the channels, schemas and ``(name, metadata)`` records of one MCAP file."""
    from mcap.reader import make_reader

    with open(path, 'rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        records = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    return summary.channels, summary.schemas, records, summary.statistics


def check_qos_entry(entry: dict, role: str) -> None:
    durability, depth = EXPECTED_QOS[role]
    assert list(entry) == QOS_KEYS
    assert entry == {
        'history': 'keep_last', 'depth': depth, 'reliability': 'reliable',
        'durability': durability, 'deadline': INFINITE, 'lifespan': INFINITE,
        'liveliness': 'automatic', 'liveliness_lease_duration': INFINITE,
        'avoid_ros_namespace_conventions': False}


# --------------------------------------------------------------------------------------------
def test_role_qos_is_the_design_servers_profiles():
    assert set(ROLE_QOS) == {*TOPIC_TYPES, *ROLLOUT_TYPES} == set(EXPECTED_QOS)
    for role, (durability, depth) in EXPECTED_QOS.items():
        q = ROLE_QOS[role]
        assert (q.durability, q.depth, q.reliability, q.history) == (
            durability, depth, 'reliable', 'keep_last'), role


def test_metadata_yaml_is_rosbag2_v9_with_qos_and_hashes(closed_bag, built_hashes):
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    from rosbags.rosbag2.metadata import parse_qos

    info = info_of(closed_bag)
    assert list(info) == BAG_KEYS
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['ros_distro'] == 'kilted'
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    assert info['custom_data'] == {
        'diffdesign.run_id': RUN_ID, 'diffdesign.method': 'cem', 'diffdesign.task': 'contain',
        'diffdesign.budget': '12', 'diffdesign.seed': '3'}
    (name,) = info['relative_file_paths']
    assert REINDEX_PATTERN.fullmatch(name) and (closed_bag / name).is_file()
    assert [f['path'] for f in info['files']] == [name]
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert set(topics) == set(DEFAULT_TOPICS.values())
    for topic, t in topics.items():
        role = ROLE_OF_TOPIC[topic]
        md = t['topic_metadata']
        assert list(md) == TOPIC_KEYS
        assert md['type'] == TOPIC_TYPES[role] and md['serialization_format'] == 'cdr'
        assert re.fullmatch(r'RIHS01_[0-9a-f]{64}', md['type_description_hash'])
        assert md['type_description_hash'] == built_hashes[md['type']], topic
        (entry,) = md['offered_qos_profiles']
        check_qos_entry(entry, role)
        # rosbags' own v9 QoS parser (what its readers and converters use) agrees
        (qos,) = parse_qos(md['offered_qos_profiles'])
        assert qos.history == QosHistory.KEEP_LAST and qos.depth == EXPECTED_QOS[role][1]
        assert qos.reliability == QosReliability.RELIABLE
        assert qos.durability == (QosDurability.TRANSIENT_LOCAL
                                  if EXPECTED_QOS[role][0] == 'transient_local'
                                  else QosDurability.VOLATILE)
    assert topics[DEFAULT_TOPICS['goal']]['message_count'] == 1
    assert topics[DEFAULT_TOPICS['result']]['message_count'] == 1
    assert topics[DEFAULT_TOPICS['candidates']]['message_count'] == 3
    assert info['message_count'] == sum(t['message_count'] for t in topics.values()) == 9


def test_mcap_channels_carry_qos_and_type_hash(closed_bag, built_hashes):
    from rosbags.rosbag2.metadata import parse_qos

    info = info_of(closed_bag)
    (name,) = info['relative_file_paths']
    channels, schemas, _, stats = mcap_summary(closed_bag / name)
    by_topic = {t['topic_metadata']['name']: t['topic_metadata']
                for t in info['topics_with_message_count']}
    assert sorted(c.topic for c in channels.values()) == sorted(by_topic)
    for cid, c in channels.items():
        role = ROLE_OF_TOPIC[c.topic]
        assert c.message_encoding == 'cdr'
        assert schemas[c.schema_id].name == TOPIC_TYPES[role]
        assert schemas[c.schema_id].encoding == 'ros2msg'
        assert set(c.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
        assert c.metadata['topic_type_hash'] == built_hashes[TOPIC_TYPES[role]]
        assert c.metadata['topic_type_hash'] == by_topic[c.topic]['type_description_hash']
        profiles = yaml.safe_load(c.metadata['offered_qos_profiles'])
        (entry,) = profiles
        check_qos_entry(entry, role)
        assert profiles == by_topic[c.topic]['offered_qos_profiles']
        assert len(parse_qos(c.metadata['offered_qos_profiles'])) == 1  # a YAML string
        assert stats.channel_message_counts[cid] >= 1


def test_rosbag2_metadata_record_holds_the_bag_metadata(closed_bag):
    info = info_of(closed_bag)
    (name,) = info['relative_file_paths']
    *_, records, stats = mcap_summary(closed_bag / name)
    assert [n for n, _ in records] == ['rosbag2']
    ((_, record),) = records
    assert list(record) == ['serialized_metadata']
    serialized = yaml.safe_load(record['serialized_metadata'])
    assert 'rosbag2_bagfile_information' not in serialized  # the bare BagMetadata node
    assert list(serialized) == BAG_KEYS
    assert serialized['version'] == 9 and serialized['ros_distro'] == 'kilted'
    assert serialized['custom_data']['diffdesign.run_id'] == RUN_ID
    assert serialized['custom_data']['diffdesign.budget'] == '12'
    # the last file's record is the final metadata (what a clean close left in metadata.yaml)
    assert serialized == info
    assert serialized['message_count'] == stats.message_count


def test_metadata_rebuilt_from_the_files_alone_keeps_custom_data(open_bag):
    """Reindex, done the way rosbag2 does it, gives back metadata.yaml's facts.

    Files are the bag folder's ``<name>_<n>.<ext>`` in index order; custom_data and ros_distro
    come from the record of the file that starts last; QoS and type hash from the channels.
    """
    from rosbags.interfaces import QosDurability
    from rosbags.rosbag2.metadata import parse_qos

    info = info_of(open_bag)
    assert len(info['relative_file_paths']) == 4  # goal and task, then one per iteration
    found = sorted((p for p in open_bag.iterdir() if REINDEX_PATTERN.fullmatch(p.name)),
                   key=lambda p: int(REINDEX_PATTERN.fullmatch(p.name).group(1)))
    assert [p.name for p in found] == info['relative_file_paths']
    latest, custom, distro, count, qos, hashes = -1, None, None, 0, {}, {}
    for path in found:
        channels, _, records, stats = mcap_summary(path)
        ((rec_name, record),) = records
        assert rec_name == 'rosbag2'
        meta = yaml.safe_load(record['serialized_metadata'])
        assert meta['version'] == 9
        assert path.name in meta['relative_file_paths']  # each record knows its own file
        if stats.message_start_time > latest:
            latest, custom, distro = stats.message_start_time, meta['custom_data'], \
                meta['ros_distro']
        count += stats.message_count
        for c in channels.values():
            qos[c.topic] = parse_qos(c.metadata['offered_qos_profiles'])
            hashes[c.topic] = c.metadata['topic_type_hash']
    assert custom == info['custom_data'] and custom['diffdesign.run_id'] == RUN_ID
    assert distro == info['ros_distro'] == 'kilted'
    assert count == info['message_count']
    assert {t['topic_metadata']['name']: t['topic_metadata']['type_description_hash']
            for t in info['topics_with_message_count']
            if t['message_count']} == hashes
    for role in ('goal', 'task'):
        assert qos[DEFAULT_TOPICS[role]][0].durability == QosDurability.TRANSIENT_LOCAL
    assert qos[DEFAULT_TOPICS['candidates']][0].durability == QosDurability.VOLATILE
    assert DEFAULT_TOPICS['result'] not in qos  # a killed run has no result
    assert read_run(open_bag).iterations and not read_run(open_bag).complete


_RCLPY_PUBLISHERS = textwrap.dedent('''
    import json, sys, time
    from diffdesign_ros.nodes.rosenv import ensure_ros_environment
    ensure_ros_environment()
    import rclpy
    from diffdesign_msgs.action import Optimize
    from diffdesign_msgs.msg import DesignBatch, EnergyBatch, TaskSpec
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import MarkerArray
    from diffdesign_ros.bags.recorder import ROLE_QOS
    from diffdesign_ros.nodes.common import qos_profile  # what the design server uses
    classes = {'goal': Optimize.Goal, 'task': TaskSpec, 'candidates': DesignBatch,
               'energies': EnergyBatch, 'result': Optimize.Result,
               'rollout_particles': PointCloud2, 'rollout_markers': MarkerArray}
    rclpy.init()
    node = rclpy.create_node('bag_fidelity_probe')
    for role, q in ROLE_QOS.items():
        node.create_publisher(classes[role], f'/bag_fidelity/{role}', qos_profile(q))
    out, deadline = {}, time.monotonic() + 20
    while len(out) < len(classes) and time.monotonic() < deadline:
        for role in classes:
            infos = node.get_publishers_info_by_topic(f'/bag_fidelity/{role}')
            if infos:
                p = infos[0].qos_profile
                def t(d):
                    return dict(zip(('sec', 'nsec'), divmod(d.nanoseconds, 10 ** 9)))
                out[role] = {
                    'reliability': p.reliability.name.lower(),
                    'durability': p.durability.name.lower(),
                    'deadline': t(p.deadline), 'lifespan': t(p.lifespan),
                    'liveliness': p.liveliness.name.lower(),
                    'liveliness_lease_duration': t(p.liveliness_lease_duration),
                    'avoid_ros_namespace_conventions': p.avoid_ros_namespace_conventions,
                    'hash': str(infos[0].topic_type_hash)}
        time.sleep(0.1)
    print('__RESULT__', json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.shutdown()
''')


def test_recorded_qos_and_hashes_are_what_rclpy_publishers_offer(closed_bag, install_prefix,
                                                                  tmp_path):
    """A live rclpy publisher built from ROLE_QOS offers what the bag says it offered.

    The ROS graph (what ``ros2 bag record`` stores) does not carry history and depth; every
    other policy, and the type hash, must be the bag's.
    """
    proc = subprocess.run([sys.executable, '-c', _RCLPY_PUBLISHERS],
                          env=dds_env(tmp_path, run_domain(5)),
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith('__RESULT__ ')][-1]
    graph = json.loads(line.split(' ', 1)[1])
    assert set(graph) == set(ROLE_QOS)
    info = info_of(closed_bag)
    for t in info['topics_with_message_count']:
        md = t['topic_metadata']
        role = ROLE_OF_TOPIC[md['name']]
        (entry,) = md['offered_qos_profiles']
        offered = graph[role]
        assert md['type_description_hash'] == offered.pop('hash'), role
        assert {k: entry[k] for k in offered} == offered, role


def test_replay_takes_the_recorded_durability(closed_bag, tmp_path):
    """The replay node latches what the recorded publisher latched; old bags replay volatile."""
    from diffdesign_ros.bags.reader import recorded_durability

    got = recorded_durability(closed_bag)
    want = {DEFAULT_TOPICS[role]: EXPECTED_QOS[role][0] for role in DEFAULT_TOPICS}
    assert got == want
    assert got[DEFAULT_TOPICS['goal']] == 'transient_local'
    assert got[DEFAULT_TOPICS['candidates']] == 'volatile'
    old = tmp_path / 'old'
    old.mkdir()
    meta = yaml.safe_load((closed_bag / 'metadata.yaml').read_text())
    for entry in meta['rosbag2_bagfile_information']['topics_with_message_count']:
        entry['topic_metadata']['offered_qos_profiles'] = ''  # what the recorder wrote before
    (old / 'metadata.yaml').write_text(yaml.safe_dump(meta))
    assert set(recorded_durability(old).values()) == {'volatile'}
