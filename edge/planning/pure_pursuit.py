"""Pure pursuit with a curvature speed profile: the classical driver and the policies' baseline.

Given a closed path (the ground-truth centreline in the HIL, the SLAM map's centreline on the
car), it steers the rear axle towards the path point one lookahead ahead (lookahead grows with
speed) and asks for the speed that the path's curvature allows within a lateral-acceleration
budget, with forward (acceleration) and backward (braking) passes so the car brakes before the
corner, not in it. Output: road-wheel angle and wanted longitudinal acceleration.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PursuitParams:
    """Pure pursuit's settings: geometry, limits, lookahead and speed gains."""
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


_WIN_BACK, _WIN_AHEAD = 5, 40  # the local search: a few points behind the last nearest, more ahead
_WINDOW = np.arange(-_WIN_BACK, _WIN_AHEAD)


def _command_kernel(path, s, v_ref, length, idx, x, y, yaw, speed, cg_to_rear, la_min, la_gain, wheelbase,
                    steer_max, speed_gain, a_accel, a_brake):  # pragma: no cover - compiled
    """`PurePursuit.command_reference`'s equations as one loop (compiled by numba): the same
    nearest point, target and acceleration, bit for bit. Returns the target's offset from the rear
    axle, the bearing to it, the acceleration and the nearest index; the caller finishes the steer
    (numba's hypot is not CPython's: it differs in the last bit for about one input in 200)."""
    n = path.shape[0]
    rx = x - cg_to_rear * math.cos(yaw)
    ry = y - cg_to_rear * math.sin(yaw)
    k = -1
    if idx >= 0:
        best = math.inf
        for o in range(-_WIN_BACK, _WIN_AHEAD):
            w = (idx + o) % n
            d2 = (path[w, 0] - rx) ** 2 + (path[w, 1] - ry) ** 2
            if d2 < best:
                best, k = d2, w
        if best > 4.0 * (la_min**2):
            k = -1
    if k < 0:  # the first call, or far from the window: the global search
        best = math.inf
        for w in range(n):
            d2 = (path[w, 0] - rx) ** 2 + (path[w, 1] - ry) ** 2
            if d2 < best:
                best, k = d2, w
    ld = la_min + la_gain * max(speed, 0.0)
    target_s = (s[k] + ld) % length
    j = np.searchsorted(s, target_s) % n
    tx, ty = path[j, 0], path[j, 1]
    alpha = math.atan2(ty - ry, tx - rx) - yaw
    v = math.inf
    if j >= k:
        for i in range(k, j + 1):
            v = min(v, v_ref[i])
    else:
        for i in range(k, n):
            v = min(v, v_ref[i])
        for i in range(0, j + 1):
            v = min(v, v_ref[i])
    accel = speed_gain * (v - speed)
    accel = max(-a_brake * 1.5, min(a_accel, accel))
    return tx - rx, ty - ry, alpha, accel, k


@functools.cache  # once per process, on the first pursuit built: importing edge must not load numba
def _compiled():
    """The compiled kernel (loaded from numba's cache, or compiled, and called once with a real
    call's argument types so a drive's first command does not pay for it), or None without numba."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a base dependency; the numpy reference remains
        return None
    if numba.config.DISABLE_JIT:
        return None
    kernel = numba.njit(cache=True, fastmath=False)(_command_kernel)
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    kernel(path, np.arange(4.0), np.ones(4), 4.0, -1, 0.5, 0.1, 0.0, 1.0, *([1.0] * 8))
    return kernel


class PurePursuit:
    """Follows one closed path. `command(pose, speed)` -> (steer_rad, accel_mps2).

    `command` runs the compiled kernel above; `command_reference` the same equations in numpy
    (the fallback without numba, and what the tests hold the kernel to)."""

    def __init__(self, path: np.ndarray, params: PursuitParams):
        if len(path) < 4:
            raise ValueError(f"pure pursuit needs a closed path of at least 4 points, got {len(path)}")
        self.p = params
        self.path = np.ascontiguousarray(path, float)
        seg = np.linalg.norm(np.roll(self.path, -1, axis=0) - self.path, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
        self.length = float(seg.sum())
        self.v_ref = speed_profile(self.path, params)
        self.idx: int | None = None
        p = params
        self._kernel = _compiled()
        self._args = tuple(float(v) for v in (p.cg_to_rear_m, p.lookahead_min_m, p.lookahead_gain_s, p.wheelbase_m,
                                              p.steer_max_rad, p.speed_gain, p.a_accel_mps2, p.a_brake_mps2))

    def command(self, pose, speed: float) -> tuple[float, float]:
        """Steering and acceleration for the pose and speed (the compiled kernel; same as command_reference)."""
        if self._kernel is None:  # pragma: no cover
            return self.command_reference(pose, speed)
        dx, dy, alpha, accel, k = self._kernel(self.path, self.s, self.v_ref, self.length,
                                                    -1 if self.idx is None else self.idx, float(pose[0]),
                                                    float(pose[1]), float(pose[2]), float(speed), *self._args)
        self.idx = int(k)
        steer = math.atan2(2.0 * self.p.wheelbase_m * math.sin(alpha), max(math.hypot(dx, dy), 1e-3))
        return max(-self.p.steer_max_rad, min(self.p.steer_max_rad, steer)), accel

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

    def command_reference(self, pose: np.ndarray, speed: float) -> tuple[float, float]:
        """The numpy reference of `command`."""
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
