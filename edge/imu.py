"""The IMU message: yaw rate (and accelerations) for odometry. Schema `coneracer/imu`, version 1.

UTF-8 JSON on `car/<name>/sensors/imu`, one sample per message (100 Hz in the HIL):

    {"schema": "coneracer/imu", "version": 1, "stamp_s": 12.34,
     "yaw_rate_radps": 0.12, "accel_x_mps2": 0.5, "accel_y_mps2": 1.2}

`stamp_s` is on the car's clock (the same clock as detection stamps). `decode` raises
`PayloadError` naming the problem; callers count and drop.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from edge.detections import PayloadError

SCHEMA = "coneracer/imu"
VERSION = 1


@dataclass(frozen=True)
class ImuSample:
    stamp_s: float
    yaw_rate_radps: float
    accel_x_mps2: float = 0.0
    accel_y_mps2: float = 0.0

    def encode(self) -> bytes:
        return json.dumps({"schema": SCHEMA, "version": VERSION, "stamp_s": round(self.stamp_s, 6),
                           "yaw_rate_radps": round(self.yaw_rate_radps, 7), "accel_x_mps2": round(self.accel_x_mps2, 5),
                           "accel_y_mps2": round(self.accel_y_mps2, 5)}).encode()


def decode(payload: bytes) -> ImuSample:
    try:
        d = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError, TypeError) as e:
        raise PayloadError(f"imu: not JSON ({e})") from None
    if not isinstance(d, dict) or d.get("schema") != SCHEMA or d.get("version") != VERSION:
        raise PayloadError(f"imu: expected schema {SCHEMA!r} version {VERSION}")
    vals = []
    for k in ("stamp_s", "yaw_rate_radps", "accel_x_mps2", "accel_y_mps2"):
        v = d.get(k, 0.0 if k.startswith("accel") else None)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise PayloadError(f"imu: {k} must be a finite number (got {v!r})")
        vals.append(float(v))
    return ImuSample(*vals)
