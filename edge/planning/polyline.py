"""Polylines (track boundaries, centrelines, racing lines) and frames: helpers the car and the world share."""

from __future__ import annotations

import numpy as np


def resample_closed(points: np.ndarray, ds: float, min_points: int = 8) -> np.ndarray:
    """Points at (about) equal arc-length spacing `ds` along a closed polyline."""
    closed = np.vstack([points, points[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(round(s[-1] / ds)), min_points)
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])])


def normals(path: np.ndarray) -> np.ndarray:
    """Unit left normals of a closed polyline (central differences)."""
    t = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1), 1e-12)[:, None]
    return np.column_stack([-t[:, 1], t[:, 0]])


def _rot(pose) -> np.ndarray:
    c, s = np.cos(float(pose[2])), np.sin(float(pose[2]))
    return np.array([[c, -s], [s, c]])


def to_car_frame(pose, xy: np.ndarray) -> np.ndarray:
    """Map-frame points (N, 2) into the frame of a car at `pose` (x, y, yaw): x forward, y left."""
    return (np.asarray(xy, float).reshape(-1, 2) - [float(pose[0]), float(pose[1])]) @ _rot(pose)


def to_map_frame(pose, xy: np.ndarray) -> np.ndarray:
    """The inverse of `to_car_frame`."""
    return np.asarray(xy, float).reshape(-1, 2) @ _rot(pose).T + [float(pose[0]), float(pose[1])]
