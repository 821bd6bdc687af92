"""Child process of the node tests: talks to the running nodes over DDS, prints JSON.

`python test/ros_child.py MODE` reads a JSON payload on stdin and prints `__RESULT__ <json>`
as its last line. `diffdesign_ros.nodes.rosenv` re-executes it once with the interface
package on the library path, as it does for the node executables.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: E402

RESULT_MARK = '__RESULT__ '


def _plain(msg):
    if hasattr(msg, 'get_fields_and_field_types'):
        return {f: _plain(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if hasattr(msg, 'tolist'):
        return msg.tolist()
    if isinstance(msg, (list, tuple)):
        return [_plain(m) for m in msg]
    return msg


class Spinner:
    """A node spun by a MultiThreadedExecutor in a background thread.

    An rclpy ActionClient must be created before the spinning starts (``start=False``, create
    it, then ``start()``): its constructor adds it to the node's waitables before it sets its
    lock, so a spinning executor can ask it for its entities half-built (AttributeError
    '_lock' in the spin thread, and the goal responses never arrive).
    """

    def __init__(self, name: str, start: bool = True) -> None:
        """Create the node; spin it at once unless ``start`` is False."""
        import rclpy
        from rclpy.executors import MultiThreadedExecutor

        self.node = rclpy.create_node(name)
        self.executor = MultiThreadedExecutor(num_threads=4)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        if start:
            self.start()

    def start(self) -> None:
        """Start spinning the node in the background thread."""
        self.thread.start()

    def close(self) -> None:
        """Stop spinning (join the thread first) and destroy the node."""
        self.executor.shutdown(timeout_sec=2.0)
        if self.thread.is_alive():
            self.thread.join(timeout=10.0)
        self.node.destroy_node()


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f'timed out waiting for {what}')
        time.sleep(0.05)


def mode_optimize(payload: dict) -> dict:
    """One goal through diffdesign_ros.nodes.client, recording what the topics carried."""
    from diffdesign_msgs.msg import DesignBatch, EnergyBatch
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from diffdesign_ros.nodes.client import optimize

    seen: dict[str, list] = {'candidates': [], 'energies': []}
    spin = Spinner('test_topic_listener')
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    subs = []
    for role, typ in (('candidates', DesignBatch), ('energies', EnergyBatch)):
        subs.append(spin.node.create_subscription(
            typ, f'/design_server/{role}', lambda m, r=role: seen[r].append(_plain(m)), qos))
    wait_for(lambda: all(s.get_publisher_count() > 0 for s in subs), 60, 'topic publishers')
    time.sleep(1.0)  # let the matched endpoints settle before the first sample

    def on_feedback(fb: dict) -> None:
        print('FEEDBACK ' + json.dumps(fb), flush=True)

    result = optimize(payload['task'], payload.get('method', 'cem'), payload['budget'],
                      seed=payload.get('seed', 0), options=payload.get('options'),
                      progress=False, cancel_after=payload.get('cancel_after'),
                      on_feedback=on_feedback, server_timeout=90,
                      definition=payload.get('definition', ''))
    time.sleep(1.0)
    infos = spin.node.get_publishers_info_by_topic('/design_server/candidates')
    hashes = sorted({str(i.topic_type_hash) for i in infos})
    spin.close()
    return {'result': result, 'published': seen, 'candidate_hashes': hashes}


def mode_goals(payload: dict) -> dict:
    """Send several goals at once (raw action client); return every result."""
    from action_msgs.msg import GoalStatus
    from diffdesign_msgs.action import Optimize
    from rclpy.action import ActionClient

    from diffdesign_ros.nodes.common import service_qos

    spin = Spinner('test_goals', start=False)  # the action client first (see Spinner)
    deep = service_qos()  # 20 goal responses at once: rclpy's default reader keeps 10
    client = ActionClient(spin.node, Optimize, 'optimize', goal_service_qos_profile=deep,
                          result_service_qos_profile=deep, cancel_service_qos_profile=deep)
    spin.start()
    if not client.wait_for_server(timeout_sec=90):
        raise TimeoutError('no optimize action server')
    futures = []
    for g in payload['goals']:
        goal = Optimize.Goal(method=g.get('method', 'cem'), budget=g.get('budget', 16),
                             seed=g.get('seed', 0), options_json=g.get('options_json', ''))
        goal.task.name = g.get('task', 'contain')
        goal.task.goal = [float(x) for x in g.get('goal', [])]
        goal.task.backend = g.get('backend', '')
        goal.task.definition = g.get('definition', '')
        futures.append(client.send_goal_async(goal))
    wait_for(lambda: all(f.done() for f in futures), 60, 'goal responses')
    handles = [f.result() for f in futures]
    results = [h.get_result_async() for h in handles]
    wait_for(lambda: all(r.done() for r in results), payload.get('timeout', 600), 'results')
    out = []
    for h, r in zip(handles, results, strict=True):
        res = r.result()
        out.append({'accepted': h.accepted, 'status': int(res.status),
                    'aborted': res.status == GoalStatus.STATUS_ABORTED,
                    **{k: v for k, v in _plain(res.result).items() if k != 'best_design'},
                    'best_design': list(res.result.best_design)})
    spin.close()
    return {'results': out}


def mode_evaluate(payload: dict) -> dict:
    """Call the evaluate service with every request of the payload, in order."""
    from diffdesign_msgs.srv import Evaluate

    spin = Spinner('test_evaluate')
    client = spin.node.create_client(Evaluate, 'evaluate')
    if not client.wait_for_service(timeout_sec=90):
        raise TimeoutError('no evaluate service')
    out = []
    for r in payload['requests']:
        req = Evaluate.Request(want_gradient=r.get('want_gradient', False))
        req.task.name = r['task']
        req.task.goal = [float(x) for x in r.get('goal', [])]
        req.task.backend = r.get('backend', '')
        req.task.definition = r.get('definition', '')
        req.designs.batch_size = r['batch_size']
        req.designs.dim = r['dim']
        req.designs.data = [float(x) for x in r['data']]
        future = client.call_async(req)
        wait_for(future.done, 300, 'evaluate response')
        resp = future.result()
        out.append({'error_code': resp.error_code, 'error_msg': resp.error_msg,
                    'energies': list(resp.energies), 'gradients': list(resp.gradients),
                    'simulator_calls': resp.simulator_calls})
    spin.close()
    return {'responses': out}


def mode_sample(payload: dict) -> dict:
    """Call sample_designs with every request of the payload, then once through the client."""
    from diffdesign_msgs.srv import SampleDesigns

    from diffdesign_ros.nodes.client import sample_designs

    spin = Spinner('test_sample')
    client = spin.node.create_client(SampleDesigns, 'sample_designs')
    if not client.wait_for_service(timeout_sec=90):
        raise TimeoutError('no sample_designs service')
    time.sleep(1.0)  # let the server match this client's response reader
    out = []
    for r in payload['requests']:
        req = SampleDesigns.Request(
            n=r.get('n', 16), percentile=float(r.get('percentile', 0.0)),
            cfg_scale=float(r.get('cfg_scale', 2.0)), sampler=r.get('sampler', ''),
            steps=r.get('steps', 0),
            seed=r.get('seed', 0), weights=r.get('weights', ''))
        req.task.name = r.get('task', 'contain')
        req.task.goal = [float(x) for x in r.get('goal', [])]
        req.task.definition = r.get('definition', '')
        future = client.call_async(req)
        wait_for(future.done, 120, 'sample_designs response')
        resp = future.result()
        out.append({'error_code': resp.error_code, 'error_msg': resp.error_msg,
                    'designs': _plain(resp.designs), 'seconds': resp.seconds})
    spin.close()
    via = None
    if payload.get('via_client'):
        got = sample_designs(**payload['via_client'], server_timeout=90)
        via = {**got, 'designs': got['designs'].tolist()}
    return {'responses': out, 'via_client': via}


def mode_simulate(payload: dict) -> dict:
    """One simulate call with frames, and what the simulator published for watching it."""
    from diffdesign_msgs.srv import Simulate
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import MarkerArray

    spin = Spinner('test_simulate')
    clouds, markers = [], []
    spin.node.create_subscription(PointCloud2, '/simulator/particles', clouds.append, 100)
    spin.node.create_subscription(MarkerArray, '/simulator/markers', markers.append, 10)
    client = spin.node.create_client(Simulate, 'simulate')
    if not client.wait_for_service(timeout_sec=90):
        raise TimeoutError('no simulate service')
    time.sleep(1.0)
    req = Simulate.Request(return_frames=True)
    req.task.name = payload['task']
    req.task.backend = payload.get('backend', '')
    req.designs.batch_size, req.designs.dim = payload['batch_size'], payload['dim']
    req.designs.data = [float(x) for x in payload['data']]
    future = client.call_async(req)
    wait_for(future.done, 300, 'simulate response')
    resp = future.result()
    if resp.error_code != 0:
        spin.close()
        return {'error_code': resp.error_code, 'error_msg': resp.error_msg}
    # every published frame (every stride-th and the last) must arrive before the final one is
    # picked: the response can overtake the clouds, which travel on their own DDS writer
    stride = int(payload.get('publish_stride', 10))
    expected = len(range(0, resp.n_frames - 1, stride)) + 1
    wait_for(lambda: markers and len(clouds) >= expected, 60,
             f'{expected} published states')
    # the final frame has the latest stamp (callbacks of 4 threads may append out of order)
    cloud = max(clouds, key=lambda c: (c.header.stamp.sec, c.header.stamp.nanosec))
    spin.close()
    return {'error_code': resp.error_code, 'error_msg': resp.error_msg,
            'n_particles': resp.n_particles, 'n_frames': resp.n_frames,
            'final_len': len(resp.final_positions), 'frames_len': len(resp.frames),
            'energies': list(resp.energies),
            'final_positions': list(resp.final_positions),
            'clouds': len(clouds), 'cloud_width': cloud.width,
            'cloud_fields': [f.name for f in cloud.fields],
            'cloud_point_step': cloud.point_step, 'cloud_frame': cloud.header.frame_id,
            'cloud_data': bytes(cloud.data).hex(),
            'marker_namespaces': sorted({m.ns for m in markers[-1].markers if m.ns})}


def mode_topic_evaluate(payload: dict) -> dict:
    """Publish a DesignBatch on the evaluator's ~/designs; wait for its EnergyBatch."""
    from diffdesign_msgs.msg import DesignBatch, EnergyBatch

    spin = Spinner('test_topic_evaluate')
    replies = []
    sub = spin.node.create_subscription(EnergyBatch, '/evaluator/energies', replies.append, 10)
    pub = spin.node.create_publisher(DesignBatch, '/evaluator/designs', 10)
    wait_for(lambda: pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0, 60,
             'evaluator topics')
    msg = DesignBatch(run_id=payload['run_id'], iteration=payload['iteration'],
                      batch_size=payload['batch_size'], dim=payload['dim'],
                      data=[float(x) for x in payload['data']])
    msg.task.name = payload['task']
    pub.publish(msg)
    wait_for(lambda: replies, 300, 'EnergyBatch')
    spin.close()
    return {'reply': _plain(replies[0])}


def mode_listen(payload: dict) -> dict:
    """Subscribe raw to topics; return every sample's bytes once `count` samples arrived."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from diffdesign_ros.nodes.replay import message_class

    spin = Spinner('test_listener')
    got: dict[str, list[str]] = {t: [] for t in payload['topics']}
    times: dict[str, list[float]] = {t: [] for t in payload['topics']}
    lock = threading.Lock()
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    for topic, msgtype in payload['topics'].items():
        def on_msg(raw, topic=topic):
            with lock:
                got[topic].append(bytes(raw).hex())
                times[topic].append(time.monotonic())
        spin.node.create_subscription(message_class(msgtype), topic, on_msg, qos, raw=True)
    print('LISTENING', flush=True)
    wait_for(lambda: sum(len(v) for v in got.values()) >= payload['count'],
             payload.get('timeout', 120), f'{payload["count"]} samples')
    time.sleep(0.5)
    spin.close()
    return {'received': got, 'arrival_seconds': times}


def mode_params(payload: dict) -> dict:
    """Return the parameters a node named ``payload['node']`` receives from its arguments."""
    import rclpy

    node = rclpy.create_node(payload['node'], automatically_declare_parameters_from_overrides=True)
    try:
        return {name: p.value for name, p in node.get_parameters_by_prefix('').items()
                if name != 'use_sim_time'}
    finally:
        node.destroy_node()


if __name__ == '__main__':
    ensure_ros_environment()
    import rclpy

    from diffdesign_ros.nodes.common import ros_args_with_defaults

    mode, payload = sys.argv[1], json.loads(sys.stdin.read())
    # params: a node executable's argv, completed as the executables complete theirs
    rclpy.init(args=ros_args_with_defaults(payload['argv']) if mode == 'params' else None)
    try:
        modes = {'optimize': mode_optimize, 'goals': mode_goals, 'evaluate': mode_evaluate,
                 'simulate': mode_simulate, 'listen': mode_listen, 'sample': mode_sample,
                 'topic_evaluate': mode_topic_evaluate, 'params': mode_params}
        result = modes[mode](payload)
    finally:
        rclpy.try_shutdown()
    print(RESULT_MARK + json.dumps(result), flush=True)
