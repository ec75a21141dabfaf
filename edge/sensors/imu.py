"""The IMU message: yaw rate (and accelerations) for odometry. Schema `coneracer/imu`, version 1.

UTF-8 JSON on `car/<name>/sensors/imu`, one sample per message (100 Hz in the HIL):

    {"schema": "coneracer/imu", "version": 1, "stamp_s": 12.34,
     "yaw_rate_radps": 0.12, "accel_x_mps2": 0.5, "accel_y_mps2": 1.2}

`stamp_s` is on the car's clock (the same clock as detection stamps). `decode` raises
`PayloadError` naming the problem; callers count and drop. With the profile's `ImuLimits`, a
yaw rate or an acceleration that no car of the profile can have is a bad sample too.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from edge.sensors.payload import PayloadError, exact_int, load, number

SCHEMA = "coneracer/imu"
VERSION = 1


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample: yaw rate and planar accelerations at a stamp."""
    stamp_s: float
    yaw_rate_radps: float
    accel_x_mps2: float = 0.0
    accel_y_mps2: float = 0.0

    def encode(self) -> bytes:
        """The sample as its zenoh payload (schema coneracer/imu)."""
        return json.dumps({"schema": SCHEMA, "version": VERSION, "stamp_s": round(self.stamp_s, 6),
                           "yaw_rate_radps": round(self.yaw_rate_radps, 7), "accel_x_mps2": round(self.accel_x_mps2, 5),
                           "accel_y_mps2": round(self.accel_y_mps2, 5)}).encode()


MAX_BYTES = 1024
MAX_STAMP_S = 1e9
G = 9.81


@dataclass(frozen=True)
class ImuLimits:
    """What a sample may read on this car: beyond it no car of the profile can be, so the sample is bad."""
    yaw_rate_radps: float
    accel_mps2: float

    @classmethod
    def for_profile(cls, profile) -> "ImuLimits":
        """The plausible bounds for a profile: what no such car can do is a bad sample."""
        veh, st = profile.vehicle, profile.steering
        # three times the kinematic yaw rate at full lock and top speed (a spin), at least one turn a second
        kin = profile.max_speed_mps * math.tan(st.max_rad) / veh.wheelbase_m
        return cls(yaw_rate_radps=max(2.0 * math.pi, 3.0 * kin), accel_mps2=4.0 * G)  # 4 g: past any tyre's grip


def decode(payload: bytes, limits: ImuLimits | None = None) -> ImuSample:
    """Parse and check one sample; with `limits`, a rate or an acceleration beyond them is refused."""
    d = load(payload, "imu", MAX_BYTES)
    if not isinstance(d, dict) or d.get("schema") != SCHEMA or not exact_int(d.get("version"), VERSION):
        raise PayloadError(f"imu: expected schema {SCHEMA!r} version {VERSION}")
    yaw_hi = limits.yaw_rate_radps if limits else math.inf
    acc_hi = limits.accel_mps2 if limits else math.inf
    return ImuSample(number(d, "stamp_s", "imu", lo=-MAX_STAMP_S, hi=MAX_STAMP_S),
                     number(d, "yaw_rate_radps", "imu", lo=-yaw_hi, hi=yaw_hi),
                     number(d, "accel_x_mps2", "imu", lo=-acc_hi, hi=acc_hi, default=0.0),
                     number(d, "accel_y_mps2", "imu", lo=-acc_hi, hi=acc_hi, default=0.0))


class GyroBias:
    """The yaw-rate gyro's zero-rate bias, learnt whenever the car stands still.

    A MEMS gyro reads a small constant rate at rest (the profiles' `yaw_rate_bias_radps`, drawn per
    car in the HIL); integrated over a lap it bends the whole map. While the wheels report no motion
    the true yaw rate is zero, so the mean reading is the bias: `update(rate, standstill)` averages
    the standstill readings (the latest `window` of them), `correct(rate)` subtracts the estimate
    once `min_samples` are in (before that it returns the reading unchanged). An FS car waits in
    AS_READY for at least 5 s before it may drive: about 500 samples at 100 Hz.
    """

    def __init__(self, min_samples: int = 50, window: int = 3000):
        self.min_samples, self.window = min_samples, window
        self.samples: list[float] = []
        self.total = 0.0

    def update(self, yaw_rate_radps: float, standstill: bool) -> None:
        """Learn from a sample taken at standstill (moving ones are ignored)."""
        if not standstill or not math.isfinite(yaw_rate_radps) or abs(yaw_rate_radps) > 100.0:
            return  # (decode's limits keep implausible rates out; this bound keeps the sum finite regardless)
        self.samples.append(yaw_rate_radps)
        self.total += yaw_rate_radps
        if len(self.samples) > self.window:
            self.total -= self.samples.pop(0)

    @property
    def bias(self) -> float:
        """The learnt bias (0 until enough standstill samples)."""
        return self.total / len(self.samples) if self.learnt else 0.0

    @property
    def learnt(self) -> bool:
        """Enough standstill readings for `bias` to be the estimate (else it is 0)."""
        return len(self.samples) >= self.min_samples

    def correct(self, yaw_rate_radps: float) -> float:
        """A yaw rate with the bias taken off."""
        return yaw_rate_radps - self.bias
