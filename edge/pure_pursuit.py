"""Pure pursuit with a curvature speed profile: the classical driver and the policies' baseline.

Given a closed path (the ground-truth centreline in the HIL, the SLAM map's centreline on the
car), it steers the rear axle towards the path point one lookahead ahead (lookahead grows with
speed) and asks for the speed that the path's curvature allows within a lateral-acceleration
budget, with forward (acceleration) and backward (braking) passes so the car brakes before the
corner, not in it. Output: road-wheel angle and wanted longitudinal acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PursuitParams:
    wheelbase_m: float
    cg_to_rear_m: float
    steer_max_rad: float
    v_max_mps: float
    a_lat_mps2: float  # lateral acceleration budget in corners
    a_accel_mps2: float
    a_brake_mps2: float
    lookahead_min_m: float
    lookahead_gain_s: float  # lookahead = min + gain * speed
    steer_rate_radps: float = math.inf  # actuator rate: no faster than the wheel can follow the path
    speed_gain: float = 2.0  # 1/s, acceleration per m/s of speed error

    @classmethod
    def for_profile(cls, profile, aggressiveness: float = 0.5) -> "PursuitParams":
        """Defaults from a vehicle profile: a share of the friction limit, lookahead in wheelbases."""
        v = profile.vehicle
        mu_g = profile.tyre.mu * 9.81
        return cls(
            wheelbase_m=v.wheelbase_m,
            cg_to_rear_m=v.cg_to_rear_m,
            steer_max_rad=profile.steering.max_rad,
            v_max_mps=0.6 * profile.max_speed_mps,
            a_lat_mps2=aggressiveness * mu_g,
            a_accel_mps2=0.8 * profile.max_accel_mps2,
            a_brake_mps2=min(0.5 * mu_g, 0.8 * profile.drive.max_brake_decel_mps2),
            lookahead_min_m=1.5 * v.wheelbase_m,
            lookahead_gain_s=0.12,
            steer_rate_radps=profile.steering.rate_radps,
        )


def path_curvature(path: np.ndarray) -> np.ndarray:
    """Signed curvature of a closed polyline at each vertex (circle through neighbours)."""
    a, b, c = np.roll(path, 1, axis=0), path, np.roll(path, -1, axis=0)
    ab, bc, ca = b - a, c - b, a - c
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    den = np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1) * np.linalg.norm(ca, axis=1)
    return np.where(den > 1e-12, 2.0 * cross / np.maximum(den, 1e-12), 0.0)


def speed_profile(path: np.ndarray, p: PursuitParams) -> np.ndarray:
    """Highest speed at each vertex of a closed path within the lateral, accel and brake budgets."""
    kappa = np.abs(path_curvature(path))
    # smooth the curvature a little: vertex noise must not dictate the speed
    k = np.ones(5) / 5.0
    kappa = np.convolve(np.concatenate([kappa[-2:], kappa, kappa[:2]]), k, "valid")
    v = np.minimum(p.v_max_mps, np.sqrt(p.a_lat_mps2 / np.maximum(kappa, 1e-6)))
    seg = np.linalg.norm(np.roll(path, -1, axis=0) - path, axis=1)
    # the steering actuator must keep up: |d(steer)/dt| = |d(steer)/ds| * v <= rate (half, for margin)
    steer = np.arctan(p.wheelbase_m * kappa)
    dsteer_ds = np.abs(np.roll(steer, -1) - np.roll(steer, 1)) / np.maximum(seg + np.roll(seg, 1), 1e-9)
    dsteer_ds = np.maximum(dsteer_ds, np.roll(dsteer_ds, 1))
    v = np.minimum(v, 0.5 * p.steer_rate_radps / np.maximum(dsteer_ds, 1e-9))
    n = len(v)
    for _ in range(2):  # two laps of passes settle the wrap-around
        for i in range(2 * n):  # forward: acceleration limit
            j, jn = i % n, (i + 1) % n
            v[jn] = min(v[jn], math.sqrt(v[j] ** 2 + 2.0 * p.a_accel_mps2 * seg[j]))
        for i in range(2 * n, 0, -1):  # backward: braking limit
            j, jp = i % n, (i - 1) % n
            v[jp] = min(v[jp], math.sqrt(v[j] ** 2 + 2.0 * p.a_brake_mps2 * seg[jp]))
    return v


_WINDOW = np.arange(-5, 40)  # the local search: a few points behind the last nearest, more ahead


class PurePursuit:
    """Follows one closed path. `command(pose, speed)` -> (steer_rad, accel_mps2)."""

    def __init__(self, path: np.ndarray, params: PursuitParams):
        if len(path) < 4:
            raise ValueError(f"pure pursuit needs a closed path of at least 4 points, got {len(path)}")
        self.p = params
        self.path = np.asarray(path, float)
        seg = np.linalg.norm(np.roll(self.path, -1, axis=0) - self.path, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
        self.length = float(seg.sum())
        self.v_ref = speed_profile(self.path, params)
        self.idx: int | None = None

    def _nearest(self, xy: np.ndarray) -> int:
        if self.idx is None:
            self.idx = int(np.argmin(((self.path - xy) ** 2).sum(axis=1)))
            return self.idx
        # local search ahead of the last index keeps it on the right branch where the path comes
        # close to itself; fall back to a global search if the car is far from that window
        window = (self.idx + _WINDOW) % len(self.path)
        d2 = ((self.path[window] - xy) ** 2).sum(axis=1)
        i = int(np.argmin(d2))
        k = int(window[i])
        if d2[i] > 4.0 * (self.p.lookahead_min_m**2):
            k = int(np.argmin(((self.path - xy) ** 2).sum(axis=1)))
        self.idx = k
        return k

    def command(self, pose: np.ndarray, speed: float) -> tuple[float, float]:
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        rx, ry = x - self.p.cg_to_rear_m * math.cos(yaw), y - self.p.cg_to_rear_m * math.sin(yaw)
        k = self._nearest(np.array([rx, ry]))
        ld = self.p.lookahead_min_m + self.p.lookahead_gain_s * max(speed, 0.0)
        target_s = (self.s[k] + ld) % self.length
        j = int(np.searchsorted(self.s, target_s)) % len(self.path)
        tx, ty = self.path[j]
        alpha = math.atan2(ty - ry, tx - rx) - yaw
        dist = max(math.hypot(tx - rx, ty - ry), 1e-3)
        steer = math.atan2(2.0 * self.p.wheelbase_m * math.sin(alpha), dist)
        steer = max(-self.p.steer_max_rad, min(self.p.steer_max_rad, steer))
        # speed: the lowest reference speed over the next stretch (the braking pass already looks ahead)
        v_ref = float(self.v_ref[k:j + 1].min()) if j >= k else float(min(self.v_ref[k:].min(), self.v_ref[: j + 1].min()))
        accel = self.p.speed_gain * (v_ref - speed)
        accel = max(-self.p.a_brake_mps2 * 1.5, min(self.p.a_accel_mps2, accel))
        return steer, accel
