"""Foxglove's published message schemas (JSON encoding) for the drive log, so a drive opens in
Foxglove (or Lichtblick) with a 3D view: the car as a frame transform and a pose, the SLAM map as
a scene of cones.

| channel | schema | from |
|---|---|---|
| `/foxglove/tf` | `foxglove.FrameTransform` (`map` -> `base_link`) | `/state/pose` |
| `/foxglove/pose` | `foxglove.PoseInFrame` (frame `map`) | `/state/pose` |
| `/foxglove/cones` | `foxglove.SceneUpdate` (one entity `slam_map`, a cylinder per landmark, in its colour) | `/state/map` |

The schemas below are the subset of Foxglove's field layout these messages use (schema names
are what Foxglove picks its panels by). Written beside the coneracer channels by the drive log;
replay ignores them.
"""

from __future__ import annotations

import json
import math

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}

SCHEMAS = {
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                       "translation": _VEC3, "rotation": _QUAT}},
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}},
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate", "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object"}},
            "entities": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": _TIME, "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object"}},
                "cylinders": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": _POSE, "size": _VEC3, "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"},
                    "color": _COLOR}}},
                **{k: {"type": "array", "items": {"type": "object"}} for k in
                   ("arrows", "cubes", "spheres", "lines", "triangles", "texts", "models")}}}}}},
}

CHANNELS = {"/foxglove/tf": "foxglove.FrameTransform", "/foxglove/pose": "foxglove.PoseInFrame",
            "/foxglove/cones": "foxglove.SceneUpdate"}

# coneracer colour codes (edge/sensors/detections.py) -> RGBA
COLOURS = {0: (0.1, 0.3, 1.0, 1.0), 1: (1.0, 0.85, 0.0, 1.0), 2: (1.0, 0.5, 0.0, 1.0)}
UNKNOWN = (0.6, 0.6, 0.6, 1.0)


def schema_bytes(name: str) -> bytes:
    """The JSON schema of Foxglove message `name`, as MCAP stores it."""
    return json.dumps(SCHEMAS[name]).encode()


def _time(t: float) -> dict:
    t = max(float(t), 0.0)
    sec = int(t)
    return {"sec": sec, "nsec": int(round((t - sec) * 1e9)) % 1_000_000_000}


def _quat_yaw(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


def from_pose(doc: dict) -> dict[str, dict]:
    """The /foxglove/tf and /foxglove/pose messages for a /state/pose record."""
    ts = _time(doc["t"])
    q = _quat_yaw(float(doc["yaw"]))
    pos = {"x": float(doc["x"]), "y": float(doc["y"]), "z": 0.0}
    return {"/foxglove/tf": {"timestamp": ts, "parent_frame_id": "map", "child_frame_id": "base_link",
                             "translation": pos, "rotation": q},
            "/foxglove/pose": {"timestamp": ts, "frame_id": "map", "pose": {"position": pos, "orientation": q}}}


def from_map(doc: dict, cone_diameter_m: float, cone_height_m: float) -> dict[str, dict]:
    """The /foxglove/cones scene update for a /state/map record."""
    ts = _time(doc["t"])
    cyl = []
    for x, y, c in zip(doc["x"], doc["y"], doc["colour"]):
        r, g, b, a = COLOURS.get(int(c), UNKNOWN)
        cyl.append({"pose": {"position": {"x": x, "y": y, "z": cone_height_m / 2.0}, "orientation": _quat_yaw(0.0)},
                    "size": {"x": cone_diameter_m, "y": cone_diameter_m, "z": cone_height_m},
                    "bottom_scale": 1.0, "top_scale": 0.3, "color": {"r": r, "g": g, "b": b, "a": a}})
    entity = {"timestamp": ts, "frame_id": "map", "id": "slam_map", "lifetime": {"sec": 0, "nsec": 0},
              "frame_locked": False, "metadata": [], "cylinders": cyl,
              **{k: [] for k in ("arrows", "cubes", "spheres", "lines", "triangles", "texts", "models")}}
    return {"/foxglove/cones": {"deletions": [], "entities": [entity]}}
