"""Sensors: ground truth -> what the car receives.

- `StereoRig`: projects cones into both images of the profile's calibrated stereo pair with
  OpenCV (`cv2.projectPoints`), adds pixel noise, keeps what is in both fields of view and range,
  misses more cones the further away they are, adds false positives and colour confusion, and
  emits `edge.sensors.detections.DetectionFrame`s stamped with the capture time (delivery after the
  profile's latency is the world's job).
- `WheelSensors`: per-wheel speed (rpm, quantised to 1 rpm as on CAN) and 16-bit wrapping encoder
  pulse counts, measured steering angle, an optional IMU yaw rate with bias, and the seed's noisy
  odometry (speed, yaw rate). Vectorised over N cars.

All noise comes from the one seeded `numpy.random.Generator` the caller passes in.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from edge.profile import Profile
from edge.sensors.detections import COLOUR_CODE, DetectionFrame

BLUE, YELLOW, ORANGE, UNKNOWN = (COLOUR_CODE[c] for c in ("blue", "yellow", "orange", "unknown"))


class StereoRig:
    """The simulated stereo cameras: the cones in view as pixel detections, with the profile's noise."""

    def __init__(self, profile: Profile, rng: np.random.Generator):
        self.p = profile
        self.rng = rng
        cal = profile.stereo
        self.cal = cal
        r_cl, t_cl = cal.car_to_left_camera()
        self.r_cl, self.t_cl = r_cl, t_cl
        self.r_cr = cal.R @ r_cl
        self.t_cr = cal.R @ t_cl + cal.T
        self.rvec_l = cv2.Rodrigues(r_cl)[0]
        self.rvec_r = cv2.Rodrigues(self.r_cr)[0]
        self.size = cal.image_size
        self.seq = 0
        self.period_s = 1.0 / profile.sensors.camera_rate_hz
        # set to a dict to have capture record the true cone index of each detection, keyed by the
        # frame's seq (`slam eval --oracle`); the consumer pops what it has used
        self.truth_ids: dict[int, np.ndarray] | None = None

    def _project(self, pts_car: np.ndarray):
        """Pixels in both images and left-camera depth for car-frame 3D points (M, 3)."""
        if len(pts_car) == 0:
            e = np.zeros((0, 2))
            return e, e, np.zeros(0), np.zeros(0)
        pl = cv2.projectPoints(pts_car, self.rvec_l, self.t_cl, self.cal.K1, self.cal.D1)[0].reshape(-1, 2)
        pr = cv2.projectPoints(pts_car, self.rvec_r, self.t_cr, self.cal.K2, self.cal.D2)[0].reshape(-1, 2)
        zl = pts_car @ self.r_cl[2] + self.t_cl[2]
        zr = pts_car @ self.r_cr[2] + self.t_cr[2]
        return pl, pr, zl, zr

    def _in_view(self, pl, pr, zl, zr):
        w, h = self.size
        ok = (zl > 0.1) & (zr > 0.1)
        for p in (pl, pr):
            ok &= (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        return ok

    def capture(self, pose: np.ndarray, cones_xy: np.ndarray, colours: np.ndarray, stamp_s: float,
                pixel_noise_scale: float = 1.0, extra_false_positives: float = 0.0) -> DetectionFrame:
        """One stereo frame seen from `pose` (x, y, yaw of the CG) of cones (M, 2) with colour codes."""
        s = self.p.sensors
        rng = self.rng
        x, y, yaw = pose
        c, sn = math.cos(yaw), math.sin(yaw)
        d = cones_xy - (x, y)
        fwd = d[:, 0] * c + d[:, 1] * sn
        left = -d[:, 0] * sn + d[:, 1] * c
        rng_m = np.hypot(fwd, left)
        near = (rng_m <= s.max_range_m) & (fwd > 0.0)
        idx = np.flatnonzero(near)
        pts = np.column_stack([fwd[idx], left[idx], np.full(len(idx), self.p.track.cone_height_m / 2.0)])
        pl, pr, zl, zr = self._project(pts)
        seen = self._in_view(pl, pr, zl, zr)
        frac = rng_m[idx] / s.max_range_m
        p_detect = s.detect_prob_near + (s.detect_prob_far - s.detect_prob_near) * frac**2
        seen &= rng.random(len(idx)) < p_detect
        pl, pr, idx, frac = pl[seen], pr[seen], idx[seen], frac[seen]
        col = colours[idx].astype(np.int8).copy()
        conf = np.clip(1.0 - 0.4 * frac + rng.normal(0.0, 0.03, len(idx)), 0.05, 1.0)
        # false positives: plausible cones on the ground inside the view
        n_fp = int(rng.poisson(s.false_positive_rate + extra_false_positives))
        if n_fp:
            r = rng.uniform(0.1 * s.max_range_m, s.max_range_m, n_fp)
            a = rng.uniform(-0.6, 0.6, n_fp)
            fpts = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n_fp, self.p.track.cone_height_m / 2.0)])
            fl, fr, fzl, fzr = self._project(fpts)
            keep = self._in_view(fl, fr, fzl, fzr)
            pl, pr = np.vstack([pl, fl[keep]]), np.vstack([pr, fr[keep]])
            k = int(keep.sum())
            col = np.concatenate([col, rng.choice([BLUE, YELLOW, UNKNOWN], k).astype(np.int8)])
            conf = np.concatenate([conf, rng.uniform(0.2, 0.6, k)])
        # colour confusion: blue <-> yellow swapped, or reported unknown
        u = rng.random(len(col))
        swap = (u < s.colour_confusion) & ((col == BLUE) | (col == YELLOW))
        col[swap] = np.where(col[swap] == BLUE, YELLOW, BLUE)
        col[(u >= s.colour_confusion) & (u < s.colour_confusion + s.colour_unknown)] = UNKNOWN
        sigma = s.pixel_noise_px * pixel_noise_scale
        pl = pl + rng.normal(0.0, sigma, pl.shape)
        pr = pr + rng.normal(0.0, sigma, pr.shape)
        order = rng.permutation(len(col))  # detectors do not report cones in track order
        if self.truth_ids is not None:  # which cone each detection is (-1: a false positive), by frame seq
            self.truth_ids[self.seq] = np.concatenate([idx, np.full(len(col) - len(idx), -1)])[order]
        frame = DetectionFrame(seq=self.seq, stamp_s=stamp_s, image_size=self.size,
                               u_left=pl[order, 0], v_left=pl[order, 1], u_right=pr[order, 0],
                               v_right=pr[order, 1], colour=col[order], confidence=conf[order])
        self.seq += 1
        return frame


def _wheel_speed_kernel(vx, vy, r, steer, pos, out):  # pragma: no cover - compiled
    """`WheelSensors.true_wheel_speed`'s numpy expression per car and wheel (the front pair steered)."""
    for i in range(vx.shape[0]):
        for k in range(4):
            d = steer[i] if k < 2 else 0.0
            v = (vx[i] - r[i] * pos[k, 1]) * math.cos(d) + (vy[i] + r[i] * pos[k, 0]) * math.sin(d)
            out[i, k] = v if v > 0.0 else 0.0


def _wheel_advance_kernel(ws, slip, rw, dt, angle):  # pragma: no cover - compiled
    """`WheelSensors.advance`'s numpy expression per car and wheel, in place."""
    for i in range(ws.shape[0]):
        for k in range(4):
            angle[i, k] += ws[i, k] * (1.0 + slip) / rw * dt


def _wheel_speed_advance_kernel(vx, vy, r, steer, pos, slip, rw, dt, angle, out):  # pragma: no cover - compiled
    """The two kernels above in one call (the world's step: the rolling speeds, then the angles)."""
    _wheel_speed(vx, vy, r, steer, pos, out)
    _wheel_advance(out, slip, rw, dt, angle)


def _wheel_read_kernel(ws, slip, p, angle, z, bias, vx, r, steer, imu, f, pulses):  # pragma: no cover - compiled
    """`WheelSensors.read`'s numpy expressions per car, with the noise `z` the generator drew in the
    numpy path's order (wheel rpm (n, 4), steering, odometry speed, odometry yaw rate, IMU). `p`:
    wheel radius, pulses per revolution and the five noise scales; out: `f` (rpm (n, 4), then
    steering, odometry speed, odometry yaw rate and IMU yaw rate, n each) and `pulses` (n, 4)."""
    rw, ppr, s_rpm, s_steer, s_odom_v, s_odom_r, s_yaw = p[0], p[1], p[2], p[3], p[4], p[5], p[6]
    n = vx.shape[0]
    for i in range(n):
        for k in range(4):
            x = ws[i, k] * (1.0 + slip) / rw * 60.0 / (2 * math.pi) + s_rpm * z[4 * i + k]
            x = np.rint(x)
            f[4 * i + k] = x if x > 0.0 else 0.0
            pulses[i, k] = np.int64(math.floor(angle[i, k] / (2 * math.pi) * ppr)) % 65536
        f[4 * n + i] = steer[i] + s_steer * z[4 * n + i]
        f[5 * n + i] = vx[i] * (1.0 + s_odom_v * z[5 * n + i])
        f[6 * n + i] = r[i] + s_odom_r * z[6 * n + i]
        if imu:
            f[7 * n + i] = r[i] + bias[i] + s_yaw * z[7 * n + i]


try:  # numba compiles the kernels; without it the numpy expressions below run
    import numba

    _wheel_speed = numba.njit(cache=True, fastmath=False)(_wheel_speed_kernel)
    _wheel_read = numba.njit(cache=True, fastmath=False)(_wheel_read_kernel)
    _wheel_advance = numba.njit(cache=True, fastmath=False)(_wheel_advance_kernel)
    _wheel_speed_advance = numba.njit(cache=True, fastmath=False)(_wheel_speed_advance_kernel)
except ImportError:  # pragma: no cover - numba is a base dependency
    _wheel_speed = _wheel_read = _wheel_advance = _wheel_speed_advance = None


_SCALARS = (float, int)  # a plain-number slip takes the kernels (an array of them, the numpy path)


@functools.cache  # once per process
def _warm_up() -> None:
    """Load the compiled kernels (from numba's cache, or compile them) with a real call's argument
    types, so a run's first step does not pay for it."""
    ws, z1, angle = np.zeros((1, 4)), np.zeros(1), np.zeros((1, 4))
    _wheel_speed(z1, z1, z1, z1, np.zeros((4, 2)), np.zeros((1, 4)))
    _wheel_advance(ws, 0.0, 1.0, 0.01, angle)
    _wheel_speed_advance(z1, z1, z1, z1, np.zeros((4, 2)), 0.0, 1.0, 0.01, angle, ws)
    _wheel_read(ws, 0.0, np.ones(7), angle, np.zeros(8), z1, z1, z1, z1, True, np.zeros(8), np.zeros((1, 4), np.int64))


class WheelSensors:
    """Wheel speeds, encoder counts, steering angle, IMU and odometry for N cars (arrays)."""

    WHEELS = ("fl", "fr", "rl", "rr")

    def __init__(self, profile: Profile, n: int, rng: np.random.Generator):
        self.p = profile
        self.rng = rng
        v = profile.vehicle
        tw = v.track_width_m / 2.0
        self.pos = np.array([[v.cg_to_front_m, tw], [v.cg_to_front_m, -tw], [-v.cg_to_rear_m, tw], [-v.cg_to_rear_m, -tw]])
        self.angle = np.zeros((n, 4))  # true wheel rotation, rad
        self.bias = rng.normal(0.0, profile.sensors.yaw_rate_bias_radps, n)
        self.compiled = _wheel_read is not None and not numba.config.DISABLE_JIT  # else the numpy path
        sn = profile.sensors
        self._kparams = np.array([profile.vehicle.wheel_radius_m, profile.encoder.pulses_per_rev, sn.wheel_speed_noise_rpm,
                                  sn.steer_noise_rad, sn.odom_speed_noise_frac, sn.odom_yaw_rate_noise_radps,
                                  sn.yaw_rate_noise_radps], float)
        self._imu = bool(sn.imu)
        if self.compiled:
            _warm_up()

    def true_wheel_speed(self, state) -> np.ndarray:
        """(N, 4) wheel rolling speeds, m/s (fl, fr, rl, rr)."""
        if self.compiled:
            out = np.empty((state.n, 4))
            _wheel_speed(state.vx, state.vy, state.r, state.steer, self.pos, out)
            return out
        return self.true_wheel_speed_reference(state)

    def true_wheel_speed_reference(self, state) -> np.ndarray:
        vx = state.vx[:, None] - state.r[:, None] * self.pos[None, :, 1]
        vy = state.vy[:, None] + state.r[:, None] * self.pos[None, :, 0]
        d = np.zeros((state.n, 4))
        d[:, :2] = state.steer[:, None]
        return np.maximum(vx * np.cos(d) + vy * np.sin(d), 0.0)

    def advance(self, state, dt: float, slip: np.ndarray | float = 0.0, speed: np.ndarray | None = None) -> None:
        """Integrate wheel rotation over one step (slip adds spin, e.g. a wheel-slip fault).
        `speed`: `true_wheel_speed(state)` when the caller has it already."""
        ws = self.true_wheel_speed(state) if speed is None else speed
        if self.compiled and type(slip) in _SCALARS:
            _wheel_advance(ws, float(slip), self.p.vehicle.wheel_radius_m, float(dt), self.angle)
            return
        self.angle += ws * (1.0 + np.asarray(slip)) / self.p.vehicle.wheel_radius_m * dt

    def speed_and_advance(self, state, dt: float, slip: np.ndarray | float = 0.0) -> np.ndarray:
        """`true_wheel_speed(state)`, then `advance(state, dt, slip, that)`, in one kernel call;
        returns the rolling speeds (for `read` in the same state)."""
        if not self.compiled or type(slip) not in _SCALARS:
            speed = self.true_wheel_speed(state)
            self.advance(state, dt, slip, speed)
            return speed
        out = np.empty((state.n, 4))
        _wheel_speed_advance(state.vx, state.vy, state.r, state.steer, self.pos, float(slip),
                             self.p.vehicle.wheel_radius_m, float(dt), self.angle, out)
        return out

    def read(self, state, slip: np.ndarray | float = 0.0, speed: np.ndarray | None = None) -> dict[str, np.ndarray]:
        if not self.compiled or type(slip) not in _SCALARS:
            return self.read_reference(state, slip, speed)
        n = state.n
        ws = self.true_wheel_speed(state) if speed is None else speed
        size = n * (8 if self._imu else 7)
        # one draw for every noise term, in the numpy path's order: the same numbers it would draw
        z = self.rng.standard_normal(size)
        f = np.empty(size)  # one block: rpm (n, 4), then a row per per-car reading
        pulses = np.empty((n, 4), np.int64)
        _wheel_read(ws, float(slip), self._kparams, self.angle, z, self.bias, state.vx, state.r, state.steer, self._imu,
                    f, pulses)
        out = {"wheel_rpm": f[:4 * n].reshape(n, 4), "wheel_pulses": pulses, "steer_rad": f[4 * n:5 * n],
               "odom_speed_mps": f[5 * n:6 * n], "odom_yaw_rate_radps": f[6 * n:7 * n]}
        if self._imu:
            out["yaw_rate_radps"] = f[7 * n:]
        return out

    def read_reference(self, state, slip: np.ndarray | float = 0.0, speed: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """`read` in numpy (the fallback without numba, and what the tests hold the kernel to)."""
        s = self.p.sensors
        rng = self.rng
        n = state.n
        ws = self.true_wheel_speed(state) if speed is None else speed
        rpm_true = ws * (1.0 + np.asarray(slip)) / self.p.vehicle.wheel_radius_m * 60.0 / (2 * math.pi)
        rpm = np.maximum(np.round(rpm_true + rng.normal(0.0, s.wheel_speed_noise_rpm, (n, 4))), 0.0)
        pulses = np.floor(self.angle / (2 * math.pi) * self.p.encoder.pulses_per_rev).astype(np.int64) % 65536
        out = {
            "wheel_rpm": rpm,
            "wheel_pulses": pulses,
            "steer_rad": state.steer + rng.normal(0.0, s.steer_noise_rad, n),
            "odom_speed_mps": state.vx * (1.0 + rng.normal(0.0, s.odom_speed_noise_frac, n)),
            "odom_yaw_rate_radps": state.r + rng.normal(0.0, s.odom_yaw_rate_noise_radps, n),
        }
        if s.imu:
            out["yaw_rate_radps"] = state.r + self.bias + rng.normal(0.0, s.yaw_rate_noise_radps, n)
        return out
