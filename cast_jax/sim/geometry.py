"""Pure 2-D geometry: angles, frames, point-to-shape distances and ray intersections.

Conventions: world frame x/y in metres, yaw counter-clockwise from +x; the robot frame has x
forward and y to the left. Every function is vectorised over leading point/ray axes.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(yaw: float) -> np.ndarray:
    """The (2, 2) matrix rotating robot-frame vectors into the world frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def to_robot_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (..., 2) expressed in the frame of `pose` = (x, y, yaw)."""
    return (np.asarray(points, dtype=np.float64) - pose[:2]) @ rotation(pose[2])


def to_world_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Robot-frame points (..., 2) at `pose` = (x, y, yaw) expressed in the world frame."""
    return np.asarray(points, dtype=np.float64) @ rotation(pose[2]).T + pose[:2]


def path_length(points: np.ndarray) -> float:
    """Length in metres of the polyline through points (N, 2)."""
    if len(points) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points (M, 2) every `spacing` metres of arc length along a polyline (N, 2), start included."""
    points = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0.0:
        return points[:1].copy()
    samples = np.arange(0.0, arc[-1] + 1e-9, spacing)
    return np.stack([np.interp(samples, arc, points[:, i]) for i in range(2)], axis=-1)


def distance_to_segments(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distances (N, S) from points (N, 2) to segments (S, 4) given as (x0, y0, x1, y1)."""
    p = np.asarray(points, dtype=np.float64)[:, None, :]
    a, b = segments[None, :, :2], segments[None, :, 2:]
    ab = b - a
    denom = np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(((p - a) * ab).sum(-1) / denom, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def distance_to_circles(points: np.ndarray, circles: np.ndarray) -> np.ndarray:
    """Distances (N, C) from points (N, 2) to the discs (C, 3) = (cx, cy, r); 0 inside."""
    p = np.asarray(points, dtype=np.float64)[:, None, :]
    d = np.linalg.norm(p - circles[None, :, :2], axis=-1) - circles[None, :, 2]
    return np.maximum(d, 0.0)


def distance_to_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distances (N, B) from points (N, 2) to oriented boxes (B, 5) = (cx, cy, yaw, hx, hy); 0 inside.

    hx and hy are half extents along the box's own x and y axes.
    """
    p = np.asarray(points, dtype=np.float64)[:, None, :] - boxes[None, :, :2]
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    local_x = np.abs(p[..., 0] * c + p[..., 1] * s) - boxes[:, 3]
    local_y = np.abs(-p[..., 0] * s + p[..., 1] * c) - boxes[:, 4]
    return np.hypot(np.maximum(local_x, 0.0), np.maximum(local_y, 0.0))


def box_edges(box: np.ndarray) -> np.ndarray:
    """The four edges (4, 4) of an oriented box (5,) = (cx, cy, yaw, hx, hy), counter-clockwise."""
    cx, cy, yaw, hx, hy = box
    corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]]) @ rotation(yaw).T + [cx, cy]
    return np.concatenate([corners, np.roll(corners, -1, axis=0)], axis=1)


def ray_segment_hits(
    origin: np.ndarray, directions: np.ndarray, segments: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter and segment parameter of each ray/segment intersection.

    Args:
        origin: (2,) common ray origin.
        directions: (R, 2) unit ray directions.
        segments: (S, 4) segments (x0, y0, x1, y1).
    Returns:
        dist (R, S): distance along each ray to the segment, inf where it misses;
        u (R, S): position of the hit along the segment in [0, 1].
    """
    a, e = segments[:, :2], segments[:, 2:] - segments[:, :2]
    d = directions[:, None, :]
    denom = d[..., 0] * e[None, :, 1] - d[..., 1] * e[None, :, 0]
    w = a[None] - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / denom
        u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 1e-6) & (u >= 0.0) & (u <= 1.0)
    return np.where(ok, t, np.inf), np.where(ok, u, 0.0)


def ray_circle_hits(origin: np.ndarray, directions: np.ndarray, circles: np.ndarray) -> np.ndarray:
    """Distance (R, C) along each unit ray (R, 2) from `origin` to circles (C, 3); inf on a miss."""
    oc = origin - circles[:, :2]
    b = directions @ oc.T
    c = (oc * oc).sum(-1) - circles[:, 2] ** 2
    disc = b * b - c[None, :]
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    return np.where((disc >= 0.0) & (t > 1e-6), t, np.inf)
