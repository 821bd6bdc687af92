"""simulator node: the ``simulate`` service, and particle states for RViz / Foxglove.

Service ``simulate`` (diffdesign_msgs/srv/Simulate): task + designs -> final positions,
optionally every frame, and energies. After each request it publishes the rollout on
``~/particles`` (sensor_msgs/PointCloud2, fields x y z and ``design``, every
``publish_stride``-th frame, stamped request time + the frame's simulated time, design ``d``
shifted by ``d x design_spacing`` in x so a batch lies side by side) and tools, obstacles
and goal region on ``~/markers`` (visualization_msgs/MarkerArray), in frame ``frame_id``.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from diffdesign_msgs.srv import Simulate
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from diffdesign_ros.backends import BACKENDS, make_simulator
from diffdesign_ros.bags import viz
from diffdesign_ros.malloc import map_large_blocks
from diffdesign_ros.nodes.common import (
    as_array,
    bounded,
    declare,
    designs_array,
    fill,
    service_qos,
    task_of,
)
from diffdesign_ros.physics.energy import energy


def _error(resp, code: int, message: str):
    resp.error_code = code
    resp.error_msg = bounded(message)
    return resp


class SimulatorNode(Node):
    """The simulator node: the ``simulate`` service and its particle and marker topics."""

    def __init__(self) -> None:
        """Declare the parameters, create the publishers and the ``simulate`` service."""
        super().__init__('simulator')
        self.engine = declare(self, 'engine', 'taichi',
                              "ground-truth MLS-MPM engine: 'taichi' or 'warp'")
        self.default_backend = declare(
            self, 'default_backend', 'ground_truth',
            f'backend when a request leaves it empty: {", ".join(BACKENDS)}')
        self.weights = declare(self, 'learned_weights', '',
                               'weights file of the learned backend (empty = shipped)')
        self.max_batch = declare(self, 'max_batch', 256, 'largest batch per request',
                                 int_range=(1, 4096))
        self.max_frames_batch = declare(
            self, 'max_frames_batch', 16, 'largest batch of a request that asks for every '
            'frame (return_frames: 151 frames x N particles x 8 bytes a design)',
            int_range=(1, 4096))
        self.publish = declare(self, 'publish_states', True,
                               'publish particles and markers after each request')
        self.stride = declare(self, 'publish_stride', 10, 'publish every n-th frame',
                              int_range=(1, 1000))
        self.spacing = declare(self, 'design_spacing', 1.1,
                               'x offset between designs of a batch in the cloud [m]')
        self.frame_id = declare(self, 'frame_id', 'world', 'frame of published states')
        if self.default_backend not in BACKENDS:
            raise ValueError(f'default_backend must be one of {BACKENDS}')
        # Rollouts with every frame allocate and free arrays of MBs: mapped, they go back to
        # the kernel, instead of fragmenting the heap (RSS would grow per goal; malloc.py).
        if not map_large_blocks():
            self.get_logger().info('glibc mmap threshold left as it is (operator settings)')
        self.particles = self.create_publisher(PointCloud2, '~/particles', 32)
        self.markers = self.create_publisher(MarkerArray, '~/markers', 2)
        # One rollout at a time: the MPM engines keep one set of device buffers.
        self.create_service(Simulate, 'simulate', self.on_simulate,
                            callback_group=MutuallyExclusiveCallbackGroup(),
                            qos_profile=service_qos())
        self._lock = threading.Lock()
        self.get_logger().info(f'simulator ready (engine {self.engine}, default backend '
                               f'{self.default_backend})')

    def backend(self, name: str):
        """Return the (cached) simulator of backend ``name`` with this node's options."""
        opts = {'engine': self.engine} if name == 'ground_truth' else \
            {'weights': self.weights}
        return make_simulator(name, **opts)

    def on_simulate(self, req, resp):
        """Answer a Simulate request: the rollout (final positions, frames) and energies."""
        e = Simulate.Response
        try:
            task = task_of(req.task)
        except ValueError as exc:
            return _error(resp, e.UNKNOWN_TASK, str(exc))
        name = req.task.backend or self.default_backend
        if name not in BACKENDS:
            return _error(resp, e.INVALID_REQUEST, f'unknown backend {name!r}; known: '
                          f'{", ".join(BACKENDS)}')
        try:
            designs = task.validate_designs(designs_array(req.designs))
        except ValueError as exc:
            return _error(resp, e.INVALID_DESIGN, str(exc))
        if len(designs) > self.max_batch:
            return _error(resp, e.INVALID_REQUEST, f'batch of {len(designs)} designs '
                          f'exceeds max_batch {self.max_batch}')
        if req.return_frames and len(designs) > self.max_frames_batch:
            return _error(resp, e.INVALID_REQUEST, f'return_frames for {len(designs)} designs '
                          f'exceeds max_frames_batch {self.max_frames_batch}')
        want_frames = bool(req.return_frames) or bool(self.publish)
        start = time.perf_counter()
        try:
            with self._lock:
                sim = self.backend(name)
                roll = sim.rollout(task, designs, return_frames=want_frames)
            energies = energy(task, roll.final_positions)
        except Exception as exc:  # noqa: BLE001 - reported to the caller, node keeps serving
            self.get_logger().error(f'rollout failed: {exc}')
            return _error(resp, e.SIMULATION_FAILED, f'{type(exc).__name__}: {exc}')
        b, n = roll.final_positions.shape[:2]
        resp.error_code = e.NONE
        resp.n_particles = n
        resp.final_positions = as_array(roll.final_positions, 'f')
        resp.energies = as_array(np.asarray(energies, np.float64), 'd')
        if req.return_frames:
            frames = np.ascontiguousarray(np.swapaxes(roll.frames, 0, 1))  # [B, T, N, 2]
            resp.n_frames = frames.shape[1]
            resp.frames = as_array(frames, 'f')
        self.get_logger().info(f'simulated {b} design(s) of {task.name} on {name} in '
                               f'{time.perf_counter() - start:.2f} s')
        if self.publish:
            self.publish_rollout(task, roll)
        return resp

    def publish_rollout(self, task, roll) -> None:
        """Markers, then clouds stamped request time + the frame's simulated time.

        The builders are the recorded rollout's (:mod:`diffdesign_ros.bags.viz`).
        """
        now = self.get_clock().now().nanoseconds
        self.markers.publish(fill(MarkerArray(), viz.marker_fields(
            task, roll.segments, roll.n_tool_segments, now, self.frame_id, self.spacing)))
        frames = roll.frames if roll.frames is not None else roll.final_positions[None]
        stamps = viz.frame_stamps(now, len(frames), task.sim.frame_interval(len(frames)))
        for k in [*range(0, len(frames) - 1, self.stride), len(frames) - 1]:
            self.particles.publish(fill(PointCloud2(), viz.cloud_fields(
                frames[k], stamps[k], self.frame_id, self.spacing)))
