"""Visualisation messages: fluid as sensor_msgs/PointCloud2, scene as MarkerArray."""

from __future__ import annotations

import numpy as np


def point_cloud(positions: np.ndarray, frame_id: str, stamp, spacing: float):
    """PointCloud2 of fluid positions ``[B, N, 2]``: fields x y z design (float32).

    Design ``d`` is shifted by ``d * spacing`` in x so that a batch is seen side by side.
    """
    from sensor_msgs.msg import PointCloud2, PointField  # noqa: PLC0415

    b, n, _ = positions.shape
    pts = np.zeros((b, n, 4), np.float32)
    pts[..., :2] = positions
    pts[..., 0] += (np.arange(b, dtype=np.float32) * spacing)[:, None]
    pts[..., 3] = np.arange(b, dtype=np.float32)[:, None]
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    msg.height, msg.width = 1, b * n
    msg.fields = [PointField(name=c, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, c in enumerate(('x', 'y', 'z', 'design'))]
    msg.is_bigendian = False
    msg.point_step, msg.row_step = 16, 16 * b * n
    msg.is_dense = True
    msg.data = pts.tobytes()
    return msg


def markers(task, segments: np.ndarray, n_tool: int, frame_id: str, stamp, spacing: float):
    """MarkerArray: per design its tool (LINE_LIST), obstacles, goal region and goal points."""
    from geometry_msgs.msg import Point  # noqa: PLC0415
    from visualization_msgs.msg import Marker, MarkerArray  # noqa: PLC0415

    out = MarkerArray()
    clear = Marker()
    clear.action = Marker.DELETEALL
    out.markers.append(clear)

    def marker(ns: str, mid: int, kind: int, rgb, width: float) -> Marker:
        m = Marker()
        m.header.frame_id, m.header.stamp = frame_id, stamp
        m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = width
        m.color.r, m.color.g, m.color.b, m.color.a = (*rgb, 1.0)
        out.markers.append(m)
        return m

    boxes = np.asarray(task.current_reward_boxes, np.float64)
    goals = task.goal_points()
    for d, segs in enumerate(segments):
        dx = d * spacing
        for ns, part, rgb in (('tool', segs[:n_tool], (0.1, 0.1, 0.1)),
                              ('obstacle', segs[n_tool:], (0.55, 0.34, 0.29))):
            if len(part):
                m = marker(ns, d, Marker.LINE_LIST, rgb, 2 * task.sim.tool_radius)
                m.points = [Point(x=float(x) + dx, y=float(y), z=0.0)
                            for x, y in part.reshape(-1, 2)]
        m = marker('goal_region', d, Marker.LINE_LIST, (0.17, 0.63, 0.17), 0.004)
        for left, right, bottom, top in boxes:
            corners = [(left, bottom), (right, bottom), (right, top), (left, top)]
            for i in range(4):
                for x, y in (corners[i], corners[(i + 1) % 4]):
                    m.points.append(Point(x=float(x) + dx, y=float(y), z=0.0))
        m = marker('goal_points', d, Marker.POINTS, (0.17, 0.63, 0.17), 0.008)
        m.points = [Point(x=float(x) + dx, y=float(y), z=0.0) for x, y in goals]
    return out
