"""Child process of test_prior_trainer: call ``/prior_trainer/retrain``, await ``~/version``.

Prints one JSON line: the service response and the version message published after it.
``diffdesign_ros.nodes.rosenv`` re-executes it once with the interface package on the path.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from diffdesign_ros.nodes.rosenv import ensure_ros_environment  # noqa: E402


def main() -> dict:
    """Subscribe to the version topic, call the service, wait for the version it names."""
    import rclpy
    from diffdesign_msgs.srv import RetrainPrior
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    node = rclpy.create_node('test_prior_trainer_client')
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    versions = []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(String, '/prior_trainer/version', lambda m: versions.append(m.data),
                             qos)
    client = node.create_client(RetrainPrior, '/prior_trainer/retrain')
    if not client.wait_for_service(timeout_sec=90):
        raise TimeoutError('no /prior_trainer/retrain service')
    time.sleep(1.0)  # let the server match this client's response reader
    future = client.call_async(RetrainPrior.Request())
    deadline = time.monotonic() + 240
    while not future.done():
        if time.monotonic() > deadline:
            raise TimeoutError('no retrain response')
        time.sleep(0.05)
    resp = future.result()
    want = resp.version
    while resp.success and not any(json.loads(v)['version'] == want for v in versions):
        if time.monotonic() > deadline:
            raise TimeoutError(f'version {want} never published (got {versions})')
        time.sleep(0.05)
    executor.shutdown(timeout_sec=2.0)
    thread.join(timeout=10.0)
    node.destroy_node()
    return {'response': {'success': resp.success, 'message': resp.message,
                         'version': resp.version, 'path': resp.path},
            'version': next((v for v in versions if json.loads(v)['version'] == want), '{}')}


if __name__ == '__main__':
    ensure_ros_environment()
    import rclpy

    rclpy.init()
    try:
        result = main()
    finally:
        rclpy.try_shutdown()
    print(json.dumps(result), flush=True)
