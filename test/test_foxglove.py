"""``diffdesign up --foxglove``: the graph's topics reach a Foxglove WebSocket client.

The graph is a NodeGraph with ``foxglove=0`` (what ``diffdesign up --foxglove 0`` runs: the
three nodes and the foxglove_bridge on a free port, which it logs) on this test run's own
ROS_DOMAIN_ID. The pytest process connects as the Foxglove app does (``websockets``,
subprotocol ``foxglove.sdk.v1``, the only one the foxglove-sdk server accepts); a child calls
the simulator's ``simulate`` service so that it publishes its particles, and another child
decodes the bytes that arrived with rclpy (the pytest process never imports rclpy).
"""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
import time
from contextlib import contextmanager

import pytest
from rosutil import ROOT, dds_env, run_domain

from diffdesign_ros.cli import build_parser
from diffdesign_ros.nodes.launcher import NodeGraph

websockets_sync = pytest.importorskip('websockets.sync.client')

SUBPROTOCOL = 'foxglove.sdk.v1'
CLOUD_TOPIC = '/simulator/particles'
FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32
DECODE = '''
import json, sys
from diffdesign_ros.nodes.rosenv import ensure_ros_environment
ensure_ros_environment()
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
msg = deserialize_message(bytes.fromhex(sys.stdin.read()), PointCloud2)
print(json.dumps({'width': msg.width, 'height': msg.height, 'point_step': msg.point_step,
                  'data_len': len(msg.data), 'frame_id': msg.header.frame_id,
                  'fields': {f.name: [f.datatype, f.offset, f.count] for f in msg.fields}}))
'''


def test_up_foxglove_flag_adds_the_bridge_with_its_port():
    parse = build_parser().parse_args
    assert parse(['up']).foxglove is None
    assert parse(['up', '--foxglove']).foxglove == 8765
    assert parse(['up', '--foxglove', '9001']).foxglove == 9001
    assert 'foxglove_bridge' not in NodeGraph().names
    graph = NodeGraph(foxglove=9001, extra_ros_args={'foxglove_bridge': ['-p', 'host:=x']})
    assert graph.names[-1] == 'foxglove_bridge'
    cmd = graph.command('foxglove_bridge')
    assert cmd[:4] == [sys.executable, '-u', '-m', 'diffdesign_ros.nodes.foxglove_bridge_node']
    assert cmd[-4:] == ['-p', 'port:=9001', '-p', 'host:=x']  # the caller's -p come last


class Graph:
    """The NodeGraph of ``diffdesign up --foxglove 0``, its environment and logs under tmp."""

    def __init__(self, tmp, domain: int) -> None:
        """Configure (not start) the graph."""
        self.tmp, self.env = tmp, dds_env(tmp, domain)
        self.graph = NodeGraph(log_dir=tmp / 'logs', echo=False, env=self.env, cwd=tmp,
                               extra_ros_args={'design_server': ['-p', f'bag_dir:={tmp}/bags']},
                               foxglove=0)

    def bridge_url(self, timeout: float = 90) -> str:
        """Wait for the line the bridge logs with the port it bound; return its URL."""
        log = self.tmp / 'logs' / 'foxglove_bridge.log'
        deadline = time.monotonic() + timeout
        while not (found := re.search(r'ws://127\.0\.0\.1:(\d+)',
                                      log.read_text() if log.exists() else '')):
            assert time.monotonic() < deadline and not self.graph.dead(), self.logs()
            time.sleep(0.2)
        return f'ws://127.0.0.1:{found.group(1)}'

    def wait_for_log(self, lines: list[str], timeout: float = 10) -> None:
        """Wait until the bridge's log holds every one of ``lines``."""
        log = self.tmp / 'logs' / 'foxglove_bridge.log'
        deadline = time.monotonic() + timeout
        while not all(line in log.read_text() for line in lines):
            assert time.monotonic() < deadline, f'{lines} not in the log\n{self.logs()}'
            time.sleep(0.2)

    def logs(self) -> str:
        """Return the tails of the node logs (for assertion messages)."""
        return '\n'.join(f'--- {p.name}\n{p.read_text()[-3000:]}'
                         for p in sorted((self.tmp / 'logs').glob('*.log')))


@pytest.fixture(scope='module')
def graph(install_prefix, tmp_path_factory):
    """Bring ``diffdesign up --foxglove 0`` up for the module."""
    g = Graph(tmp_path_factory.mktemp('foxglove'), run_domain(4))
    g.graph.start()
    try:
        g.url = g.bridge_url()
        yield g
    finally:
        codes = g.graph.stop()
    assert all(c == 0 for c in codes.values()), f'unclean exit {codes}\n{g.logs()}'


@contextmanager
def connect(url: str):
    """Connect as the Foxglove app does; yield the connection and the serverInfo message."""
    with websockets_sync.connect(url, subprotocols=[SUBPROTOCOL], max_size=None,
                                 proxy=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info = json.loads(ws.recv(timeout=10))
        assert info['op'] == 'serverInfo', info
        yield ws, info


def read_until(ws, done, timeout: float, what: str, channels: dict, producer=None):
    """Read messages (advertise updates ``channels`` by topic) until ``done(msg)`` is true.

    Gives up after ``timeout`` s, or 10 s after the process ``producer`` (if given) exited.
    """
    deadline = time.monotonic() + timeout
    while True:
        if producer is not None and producer.poll() is not None:
            deadline = min(deadline, time.monotonic() + 10)
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError(f'timed out waiting for {what}; channels {sorted(channels)}')
        try:
            msg = ws.recv(timeout=min(left, 1.0))
        except TimeoutError:
            continue
        if isinstance(msg, str):
            msg = json.loads(msg)
            if msg['op'] == 'advertise':
                channels.update({c['topic']: c for c in msg['channels']})
        if done(msg):
            return msg


def test_advertised_channels_carry_ros2msg_schemas_of_the_ros_types(graph):
    with connect(graph.url) as (ws, info):
        channels: dict = {}
        wanted = {CLOUD_TOPIC, '/simulator/markers', '/design_server/candidates'}
        read_until(ws, lambda _m: wanted <= channels.keys(), 60, f'advertise of {wanted}',
                   channels)
    assert info['name'] == 'diffdesign'
    cloud = channels[CLOUD_TOPIC]
    assert cloud['encoding'] == 'cdr' and cloud['schemaEncoding'] == 'ros2msg', cloud
    assert cloud['schemaName'] == 'sensor_msgs/msg/PointCloud2'
    # the full definition: the type's own fields, then every nested type
    assert cloud['schema'].startswith('std_msgs/Header header\n'), cloud['schema']
    assert 'MSG: sensor_msgs/PointField\n' in cloud['schema']
    assert 'MSG: builtin_interfaces/Time\n' in cloud['schema']
    assert channels['/simulator/markers']['schemaName'] == 'visualization_msgs/msg/MarkerArray'
    batch = channels['/design_server/candidates']  # a type of the project's own package
    assert batch['schemaName'] == 'diffdesign_msgs/msg/DesignBatch'
    assert 'MSG: diffdesign_msgs/TaskSpec\n' in batch['schema']
    assert not {'/rosout', '/parameter_events'} & channels.keys()  # not in the patterns
    # the subscriptions match the publishers' durability: the run's goal is latched
    lines = ['bridging /design_server/goal (diffdesign_msgs/action/Optimize_Goal, '
             'transient_local)', 'bridging /simulator/particles (sensor_msgs/msg/PointCloud2, '
             'volatile)']
    graph.wait_for_log(lines)


def _subscribe(ws, channels: dict, topics: list[str]) -> dict[int, str]:
    """Subscribe to ``topics`` (ids 1, 2, ...); return subscription id -> topic."""
    subs = {k: t for k, t in enumerate(topics, start=1)}
    ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
        {'id': k, 'channelId': channels[t]['id']} for k, t in subs.items()]}))
    return subs


def _first_message_while(ws, channels: dict, mode: str, payload: dict, tmp, graph) -> bytes:
    """Run test/ros_child.py ``mode`` on ``payload``; return the first MessageData frame."""
    (tmp / f'{mode}.json').write_text(json.dumps(payload))
    out = tmp / f'{mode}.log'  # a file: a full pipe would block the child
    with (tmp / f'{mode}.json').open() as request, out.open('w') as log:
        child = subprocess.Popen([sys.executable, str(ROOT / 'test' / 'ros_child.py'), mode],
                                 env=graph.env, cwd=ROOT, stdin=request, stdout=log,
                                 stderr=subprocess.STDOUT)
    try:
        frame = read_until(ws, lambda m: isinstance(m, bytes) and m[:1] == b'\x01', 300,
                           f'a MessageData frame during {mode}', channels, producer=child)
    finally:
        child.wait(timeout=300)
    assert child.returncode == 0, f'{out.read_text()[-6000:]}\n{graph.logs()}'
    return frame


def _decode_cloud(frame: bytes, env) -> dict:
    proc = subprocess.run([sys.executable, '-c', DECODE], input=frame[13:].hex(), env=env,
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-6000:]
    return json.loads(proc.stdout.splitlines()[-1])


def test_simulator_point_cloud_reaches_a_foxglove_client_as_cdr(graph, tmp_path):
    from diffdesign_ros.physics.tasks import load_task

    with connect(graph.url) as (ws, _info):
        channels: dict = {}
        read_until(ws, lambda _m: CLOUD_TOPIC in channels, 60, 'the cloud channel', channels)
        _subscribe(ws, channels, [CLOUD_TOPIC])
        task = load_task('contain')
        payload = {'task': 'contain', 'batch_size': 1, 'dim': task.design_dim,
                   'data': task.flat_design(1).reshape(-1).tolist()}
        before = time.time_ns()
        frame = _first_message_while(ws, channels, 'simulate', payload, tmp_path, graph)
    after = time.time_ns()
    sub_id, log_time = struct.unpack_from('<IQ', frame, 1)
    assert sub_id == 1
    assert before <= log_time <= after  # the bridge's receive time, in ns
    cloud = _decode_cloud(frame, graph.env)
    for axis in 'xyz':
        assert cloud['fields'][axis][0] == FLOAT32, cloud['fields']
    n = len(task.initial_positions())
    assert cloud['width'] * cloud['height'] == n  # one design: all its particles
    assert cloud['data_len'] == n * cloud['point_step'] and cloud['frame_id'] == 'world'


def test_a_runs_rollout_reaches_a_client_during_the_run_and_its_scene_a_late_one(graph,
                                                                                tmp_path):
    """Rollout frames arrive while the goal runs; a late client still gets the scene.

    ``~/rollout/markers`` is latched: the bridge logs its last message again on subscribe.
    """
    from diffdesign_ros.physics.tasks import load_task

    task = load_task('contain')
    cloud_topic, scene_topic = '/design_server/rollout/particles', '/design_server/rollout/markers'
    goal = {'goals': [{'task': 'contain', 'method': 'random', 'budget': 4, 'seed': 2,
                       'options_json': '{"batch": 4}'}]}
    with connect(graph.url) as (ws, _info):
        channels: dict = {}
        read_until(ws, lambda _m: cloud_topic in channels, 60, 'the rollout channel', channels)
        assert channels[cloud_topic]['schemaName'] == 'sensor_msgs/msg/PointCloud2'
        subs = _subscribe(ws, channels, [cloud_topic])
        frame = _first_message_while(ws, channels, 'goals', goal, tmp_path, graph)
    assert subs[struct.unpack_from('<I', frame, 1)[0]] == cloud_topic
    cloud = _decode_cloud(frame, graph.env)
    assert cloud['width'] * cloud['height'] == len(task.initial_positions())
    assert cloud['frame_id'] == 'world'
    # after the run: a new client subscribes to the latched scene and gets it
    with connect(graph.url) as (ws, _info):
        channels = {}
        read_until(ws, lambda _m: scene_topic in channels, 30, 'the scene channel', channels)
        _subscribe(ws, channels, [scene_topic])
        scene = read_until(ws, lambda m: isinstance(m, bytes) and m[:1] == b'\x01', 30,
                           'the latched scene', channels)
    assert struct.unpack_from('<I', scene, 1)[0] == 1 and len(scene) > 13 + 1000
