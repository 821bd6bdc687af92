"""What a viewer shows: water as sensor_msgs/PointCloud2, the scene as a MarkerArray.

One builder per message, as nested dicts of plain values and arrays (like
:mod:`diffdesign_ros.bags.fields`): the simulator node's live ``~/particles`` / ``~/markers``
and the design server's recorded rollout (``~/rollout/particles`` / ``~/rollout/markers``,
written to the run's bag) are built here, so Foxglove, RViz and ``diffdesign bag render`` see
the same values whichever way they came. Readers of those messages back into arrays are here
too (:func:`cloud_positions`, :func:`marker_segments`), used by ``bag render`` without any
simulator. Coordinates are the simulation's unit domain in metres, z = 0.
"""

from __future__ import annotations

import numpy as np

#: sensor_msgs/PointField.FLOAT32
FLOAT32 = 7
#: visualization_msgs/Marker type and action constants used here.
LINE_LIST, POINTS, ADD, DELETEALL = 5, 8, 0, 3
#: Marker namespaces of the scene, and their colours (r, g, b): those of physics/render.py.
TOOL_NS, OBSTACLE_NS, REGION_NS, GOAL_NS = 'tool', 'obstacle', 'goal_region', 'goal_points'
COLOURS = {TOOL_NS: (0.07, 0.07, 0.07), OBSTACLE_NS: (0.55, 0.34, 0.29),
           REGION_NS: (0.17, 0.63, 0.17), GOAL_NS: (0.17, 0.63, 0.17)}
#: Cloud point layout: x y z design, float32 each.
CLOUD_FIELDS = ('x', 'y', 'z', 'design')


def header(stamp_ns: int, frame_id: str) -> dict:
    """std_msgs/Header fields of a stamp [ns since the epoch] and a frame."""
    stamp_ns = int(stamp_ns)
    return {'stamp': {'sec': stamp_ns // 1_000_000_000, 'nanosec': stamp_ns % 1_000_000_000},
            'frame_id': frame_id}


def frame_stamps(t0_ns: int, n_frames: int, frame_dt: float) -> np.ndarray:
    """Stamps [ns] of ``n_frames`` frames from ``t0_ns``, ``frame_dt`` [s] of simulated time apart.

    Played at 1x, a recorded rollout then moves at the speed of the simulated water.
    """
    return int(t0_ns) + np.round(np.arange(n_frames) * frame_dt * 1e9).astype(np.int64)


def cloud_fields(positions: np.ndarray, stamp_ns: int, frame_id: str = 'world',
                 spacing: float = 0.0) -> dict:
    """PointCloud2 fields of fluid positions ``[B, N, 2]`` (fields x y z design, float32).

    Design ``d`` is shifted by ``d * spacing`` in x, so a batch is seen side by side; its
    index is the ``design`` field.
    """
    positions = np.asarray(positions, np.float32)
    if positions.ndim != 3 or positions.shape[-1] != 2:
        raise ValueError(f'positions must have shape [B, N, 2], got {positions.shape}')
    b, n, _ = positions.shape
    pts = np.zeros((b, n, 4), np.float32)
    pts[..., :2] = positions
    pts[..., 0] += (np.arange(b, dtype=np.float32) * np.float32(spacing))[:, None]
    pts[..., 3] = np.arange(b, dtype=np.float32)[:, None]
    step = 4 * len(CLOUD_FIELDS)
    return {'header': header(stamp_ns, frame_id), 'height': 1, 'width': b * n,
            'fields': [{'name': c, 'offset': 4 * i, 'datatype': FLOAT32, 'count': 1}
                       for i, c in enumerate(CLOUD_FIELDS)],
            'is_bigendian': False, 'point_step': step, 'row_step': step * b * n,
            'data': np.frombuffer(pts.tobytes(), np.uint8), 'is_dense': True}


def _marker(ns: str, mid: int, kind: int, width: float, points, stamp_ns: int,
            frame_id: str) -> dict:
    r, g, b = COLOURS[ns]
    return {'header': header(stamp_ns, frame_id), 'ns': ns, 'id': mid, 'type': kind,
            'action': ADD, 'pose': {'orientation': {'w': 1.0}},
            'scale': {'x': width, 'y': width, 'z': width},
            'color': {'r': r, 'g': g, 'b': b, 'a': 1.0},
            'points': [{'x': float(x), 'y': float(y), 'z': 0.0} for x, y in points]}


def _box_edges(boxes: np.ndarray) -> list[tuple[float, float]]:
    """LINE_LIST end points of the outlines of ``[M, 4]`` (left, right, bottom, top) boxes."""
    out = []
    for left, right, bottom, top in boxes:
        corners = [(left, bottom), (right, bottom), (right, top), (left, top)]
        for i in range(4):
            out += [corners[i], corners[(i + 1) % 4]]
    return out


def marker_fields(task, segments: np.ndarray, n_tool: int, stamp_ns: int,
                  frame_id: str = 'world', spacing: float = 0.0) -> dict:
    """MarkerArray fields: per design its tool and obstacles, the goal region and points.

    ``segments`` are the collider segments ``[B, K + K_obs, 2, 2]``, tools first (``n_tool``
    of them; :func:`diffdesign_ros.physics.kinematics.collider_segments`); design ``d`` is
    marker id ``d`` of each namespace, shifted by ``d * spacing`` in x. A DELETEALL marker
    comes first, so a new array replaces the previous one in the viewer.
    """
    segments = np.asarray(segments, np.float64)
    if segments.ndim != 4 or segments.shape[2:] != (2, 2):
        raise ValueError(f'segments must have shape [B, K, 2, 2], got {segments.shape}')
    width = 2 * task.sim.tool_radius
    markers = [{'header': header(stamp_ns, frame_id), 'action': DELETEALL,
                'pose': {'orientation': {'w': 1.0}}}]
    region = _box_edges(np.asarray(task.current_reward_boxes, np.float64))
    goals = np.asarray(task.goal_points(), np.float64)
    for d, segs in enumerate(segments):
        shift = np.array([d * spacing, 0.0])
        for ns, part in ((TOOL_NS, segs[:n_tool]), (OBSTACLE_NS, segs[n_tool:])):
            if len(part):
                markers.append(_marker(ns, d, LINE_LIST, width, part.reshape(-1, 2) + shift,
                                       stamp_ns, frame_id))
        markers.append(_marker(REGION_NS, d, LINE_LIST, 0.004,
                               np.asarray(region).reshape(-1, 2) + shift, stamp_ns, frame_id))
        markers.append(_marker(GOAL_NS, d, POINTS, 0.008, goals + shift, stamp_ns, frame_id))
    return {'markers': markers}


def rollout_fields(task, rollout, frame_id: str) -> tuple[dict, list[tuple[int, dict]]]:
    """``(markers, [(stamp_ns, cloud), ...])`` of a run's best rollout, one cloud per frame.

    ``rollout`` is an :class:`~diffdesign_ros.optim.run.BestRollout` of ``task``; the scene
    is stamped with the first frame, frame k ``k * frame_dt`` later. What the design server
    publishes and what its bag records.
    """
    from diffdesign_ros.physics.kinematics import collider_segments  # noqa: PLC0415

    segments = collider_segments(task, np.asarray(rollout.design, np.float64)[None])
    markers = marker_fields(task, segments, task.tool.n_segments, rollout.stamp_ns, frame_id)
    stamps = frame_stamps(rollout.stamp_ns, len(rollout.frames), rollout.frame_dt)
    return markers, [(int(t), cloud_fields(f[None], t, frame_id))
                     for f, t in zip(rollout.frames, stamps, strict=True)]


# ----------------------------------------------------------------------------- reading back
def cloud_positions(msg) -> np.ndarray:
    """Fluid positions ``[B, N, 2]`` float32 of a cloud of :func:`cloud_fields`'s layout.

    ``msg`` is a PointCloud2 (rclpy or rosbags). ValueError if its fields are not
    x y z design float32 or the data does not hold ``width * height`` points.
    """
    names = [f.name for f in msg.fields]
    types = {f.datatype for f in msg.fields}
    if names != list(CLOUD_FIELDS) or types != {FLOAT32} or msg.point_step != 16:
        raise ValueError(f'not a diffdesign water cloud: fields {names}, point_step '
                         f'{msg.point_step}')
    data = np.frombuffer(bytes(msg.data), np.float32)
    n = int(msg.width) * int(msg.height)
    if data.size != 4 * n:
        raise ValueError(f'cloud data holds {data.size // 4} points, header says {n}')
    pts = data.reshape(n, 4)
    design = pts[:, 3].astype(np.int64)
    b = int(design.max()) + 1 if n else 1
    if n % b:
        raise ValueError(f'{n} points do not split into {b} designs')
    return pts[:, :2].reshape(b, n // b, 2)


def marker_segments(msg, design: int = 0) -> tuple[np.ndarray, int]:
    """``(segments [K + K_obs, 2, 2], K)``: design ``design``'s tool and obstacle segments.

    ``msg`` is a MarkerArray of :func:`marker_fields` (rclpy or rosbags) of one design
    (recorded rollouts have one, unshifted).
    """
    parts = {TOOL_NS: np.zeros((0, 2, 2)), OBSTACLE_NS: np.zeros((0, 2, 2))}
    for m in msg.markers:
        if m.ns in parts and m.id == design and m.type == LINE_LIST:
            parts[m.ns] = np.array([(p.x, p.y) for p in m.points], np.float64).reshape(-1, 2, 2)
    tool = parts[TOOL_NS]
    return np.concatenate([tool, parts[OBSTACLE_NS]]), len(tool)
