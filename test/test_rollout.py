"""The best design's rollout: recorded at the end of a run, read by independent readers, drawn.

The run loop re-simulates the best design once (outside the budget), the recorder writes it as
sensor_msgs/PointCloud2 frames and a visualization_msgs/MarkerArray scene, and ``diffdesign
bag render`` draws it from the bag alone. The readers here are not this package's: the
``mcap`` library with ``mcap-ros2-support``, and rosbags' AnyReader.
"""

from __future__ import annotations

import glob

import numpy as np
import pytest

from diffdesign_ros.bags import RunRecorder, read_run
from diffdesign_ros.bags.reader import read_rollout
from diffdesign_ros.optim import RunSpec, run_optimization
from diffdesign_ros.optim.run import EvaluationError

CLOUD = '/design_server/rollout/particles'
MARKERS = '/design_server/rollout/markers'


class Events:
    """Observer that keeps the order of what it is told."""

    def __init__(self) -> None:
        """Start empty."""
        self.seen: list[str] = []
        self.rollout = None

    def on_candidates(self, b):
        """Note it."""
        self.seen.append('candidates')

    def on_energies(self, b):
        """Note it."""
        self.seen.append('energies')

    def on_iteration(self, p):
        """Note it."""
        self.seen.append('iteration')

    def on_rollout(self, r):
        """Keep it."""
        self.seen.append('rollout')
        self.rollout = r

    def on_result(self, r):
        """Note it."""
        self.seen.append('result')


def quadratic(designs, iteration):
    """Return a smooth stand-in energy."""
    return (designs ** 2).sum(1), len(designs)


@pytest.fixture(scope='module')
def ground_truth():
    from diffdesign_ros.physics.simulator import GroundTruthSimulator

    return GroundTruthSimulator()


@pytest.fixture(scope='module')
def recorded(ground_truth, tmp_path_factory):
    """Record a CEM run of Contain on the ground truth, with the best design's rollout."""
    spec = RunSpec(task='contain', method='cem', budget=8, seed=4, options={'population': 4})
    task = spec.resolve()
    asked = []

    def rollout(designs):
        asked.append(designs.copy())
        roll = ground_truth.rollout(task, designs, return_frames=True)
        return roll.frames[:, 0], len(designs)

    path = tmp_path_factory.mktemp('rollout') / 'run'
    events = Events()
    result = run_optimization(
        spec, task, lambda d, i: (ground_truth.energy(task, d), len(d)),
        observers=(RunRecorder(path, spec, 'rollout-1'), events), run_id='rollout-1',
        rollout=rollout)
    return {'spec': spec, 'task': task, 'path': path, 'result': result, 'asked': asked,
            'events': events}


def test_the_best_design_is_simulated_once_more_outside_the_budget(recorded):
    result, events = recorded['result'], recorded['events']
    assert result.status == 'succeeded' and result.calls_used == 8
    assert result.rollout_calls == 1
    (asked,) = recorded['asked']
    assert np.array_equal(asked[0], result.best_design)
    assert events.seen[-2:] == ['rollout', 'result']
    assert events.seen.count('rollout') == 1
    assert np.array_equal(events.rollout.design, result.best_design)
    log = read_run(recorded['path'])
    assert log.result['rollout_calls'] == 1 and log.result['calls_used'] == 8


def test_no_rollout_when_canceled_or_failing_and_the_run_still_succeeds(tmp_path):
    spec = RunSpec(task='contain', method='random', budget=8, seed=1, options={'batch': 4})
    task = spec.resolve()
    calls = []

    def rollout(designs):
        calls.append(1)
        raise EvaluationError('simulator gone')

    events = Events()
    res = run_optimization(spec, task, quadratic, observers=(RunRecorder(tmp_path / 'a', spec,
                                                                         'a'), events),
                           rollout=rollout)
    assert res.status == 'succeeded' and res.rollout_calls == 0 and calls == [1]
    assert 'not re-simulated: simulator gone' in res.message and 'rollout' not in events.seen
    with pytest.raises(Exception, match='no recorded rollout'):
        read_rollout(tmp_path / 'a')
    canceled = run_optimization(spec, task, quadratic, rollout=rollout,
                                should_stop=lambda: True)
    assert canceled.status == 'canceled' and calls == [1]  # not asked again

    def malformed(designs):
        return np.zeros((3, 2)), 1  # not [F + 1, N, 2]

    res = run_optimization(spec, task, quadratic, rollout=malformed)
    assert res.rollout_calls == 0 and 'shape [F + 1, N, 2]' in res.message


def test_the_mcap_library_decodes_clouds_and_markers_a_viewer_needs(recorded):
    assert_viewable_rollout(recorded['path'], recorded['task'])


def assert_viewable_rollout(bag, task) -> None:
    """Check the rollout of ``bag`` with the mcap library and AnyReader: what viewers need."""
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in (CLOUD, MARKERS)]
        types = {c.topic: c.msgtype for c in conns}
        counts = {c.topic: c.msgcount for c in conns}
        first = next(reader.deserialize(raw, c.msgtype)
                     for c, _, raw in reader.messages([x for x in conns if x.topic == CLOUD]))
    assert types == {CLOUD: 'sensor_msgs/msg/PointCloud2',
                     MARKERS: 'visualization_msgs/msg/MarkerArray'}
    assert counts == {CLOUD: task.sim.frames + 1, MARKERS: 1}
    assert [f.name for f in first.fields][:3] == ['x', 'y', 'z']

    (file,) = glob.glob(str(bag / '*.mcap'))
    clouds, markers = [], []
    for m in read_ros2_messages(file, topics=[CLOUD, MARKERS]):
        (clouds if m.channel.topic == CLOUD else markers).append(m)
    assert len(clouds) == task.sim.frames + 1  # every frame, the initial one included
    assert len(markers) == 1
    n = len(task.initial_positions())
    for m in clouds:
        msg = m.ros_msg
        fields = {f.name: (f.offset, f.datatype, f.count) for f in msg.fields}
        for k, axis in enumerate('xyz'):
            assert fields[axis] == (4 * k, 7, 1)  # FLOAT32
        assert msg.width * msg.height == n and len(msg.data) == n * msg.point_step
        assert msg.header.frame_id == 'world'
        assert m.log_time_ns == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    stamps = np.array([m.log_time_ns for m in clouds])
    assert np.all(np.diff(stamps) == round(task.sim.frame_dt * 1e9))  # 1x: the water's speed
    scene = markers[0].ros_msg
    assert {mk.header.frame_id for mk in scene.markers} == {'world'}
    assert {mk.ns for mk in scene.markers} >= {'tool', 'goal_region', 'goal_points'}
    assert markers[0].log_time_ns == stamps[0]
    tool = next(mk for mk in scene.markers if mk.ns == 'tool')
    assert len(tool.points) == 2 * task.tool.n_segments


def test_rosbags_anyreader_gives_the_simulated_frames(recorded, ground_truth):
    from rosbags.highlevel import AnyReader

    task, best = recorded['task'], recorded['result'].best_design
    frames = ground_truth.rollout(task, best[None], return_frames=True).frames[:, 0]
    with AnyReader([recorded['path']]) as reader:
        conns = [c for c in reader.connections if c.topic == CLOUD]
        got = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
    pts = np.stack([np.frombuffer(m.data.tobytes(), np.float32).reshape(-1, 4) for m in got])
    assert np.array_equal(pts[..., :2], frames)  # the simulator's own float32 positions
    assert np.all(pts[..., 2:] == 0)  # z = 0, one design (index 0)
    back = read_rollout(recorded['path'])
    assert np.array_equal(back.frames, frames) and back.frame_id == 'world'
    from diffdesign_ros.physics.kinematics import collider_segments

    seg = collider_segments(task, best[None])[0]
    assert back.n_tool_segments == task.tool.n_segments
    assert np.array_equal(back.segments, seg)


def test_bag_render_draws_the_picture_simulate_draws(recorded, tmp_path, capsys):
    from PIL import Image

    from diffdesign_ros.cli import main

    np.save(tmp_path / 'best.npy', recorded['result'].best_design)
    assert main(['bag', 'render', str(recorded['path']), '--png', str(tmp_path / 'bag.png'),
                 '--gif', str(tmp_path / 'bag.gif'), '--stride', '50']) == 0
    assert main(['simulate', '--task', 'contain', '--design', str(tmp_path / 'best.npy'),
                 '--png', str(tmp_path / 'sim.png'), '--quiet']) == 0
    capsys.readouterr()
    bag = np.asarray(Image.open(tmp_path / 'bag.png'))
    sim = np.asarray(Image.open(tmp_path / 'sim.png'))
    assert bag.shape == sim.shape and np.array_equal(bag, sim)  # the same pixels
    gif = Image.open(tmp_path / 'bag.gif')
    assert gif.n_frames == 4  # frames 0, 50, 100 and 150, the last
    assert main(['bag', 'render', str(recorded['path'])]) == 2  # nothing to write
    assert 'needs --png' in capsys.readouterr().err


def test_shipped_viewer_files_show_the_recorded_topics_in_frame_world():
    import json

    import yaml

    from diffdesign_ros.bags.recorder import ROLE_QOS, ROLLOUT_FRAME, ROLLOUT_TOPICS
    from diffdesign_ros.viewers import FOXGLOVE_LAYOUT, RVIZ_CONFIG, foxglove_layout

    assert FOXGLOVE_LAYOUT.read_text() == foxglove_layout()  # python -m diffdesign_ros.viewers
    layout = json.loads(FOXGLOVE_LAYOUT.read_text())
    scene, plot = (item['content'] for item in layout['content']['items'])
    assert scene['panelType'] == 'ThreeDee' and scene['config']['followTf'] == ROLLOUT_FRAME
    shown = {t for t, s in scene['config']['topics'].items() if s['visible']}
    assert shown == set(ROLLOUT_TOPICS.values())
    assert plot['panelType'] == 'Plot'
    assert [p['value'] for p in plot['config']['paths']] == [
        '/design_server/energies.best_energy', '/design_server/energies.mean_energy']

    rviz = yaml.safe_load(RVIZ_CONFIG.read_text())['Visualization Manager']
    assert rviz['Global Options']['Fixed Frame'] == ROLLOUT_FRAME
    displays = {d['Topic']['Value']: d for d in rviz['Displays'] if 'Topic' in d}
    for role, topic in ROLLOUT_TOPICS.items():
        d = displays[topic]
        assert d['Enabled'] and d['Class'] == ('rviz_default_plugins/PointCloud2' if
                                               'particles' in role else
                                               'rviz_default_plugins/MarkerArray')
        latched = ROLE_QOS[role].durability == 'transient_local'
        assert d['Topic']['Durability Policy'] == ('Transient Local' if latched else 'Volatile')
