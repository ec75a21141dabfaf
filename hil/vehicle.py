"""Vehicle dynamics, vectorised over N cars (struct-of-arrays, numpy).

Two models share one state and one step:

- `kinematic`: the seed report's bicycle model (no tyre slip): yaw rate = v tan(delta) / L.
- `dynamic` (default): a single-track model with linear tyres normalised by axle load, a friction
  circle per axle (lateral force limited by what longitudinal force leaves of mu * Fz), drag and
  rolling resistance, a motor speed limit, brakes that stop the car but never reverse it. Below
  `sim.kinematic_below_mps` (speed over ground) it is the kinematic model and it blends linearly
  into the dynamic one up to `sim.dynamic_above_mps`, where the slip-angle equations are well
  conditioned.

Both steer through an actuator with first-order lag, a rate limit and the steering limit. The
world steps at `sim.dt_s` (100 Hz) with `sim.substeps` semi-implicit Euler substeps. The car never
drives backwards (ADS-DV requests are forward torque only), so vx >= 0.

The step runs in a numba-compiled per-car kernel (`_kernel`); `VehicleModel(..., backend="numpy")`
runs the same equations vectorised in numpy (the fallback without numba, and the reference the
tests and `bench/world.py` hold the kernel against).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass


import numpy as np

from edge.profile import Profile

try:  # numba compiles the per-car kernel; without it the same equations run vectorised in numpy
    import numba
except ImportError:  # pragma: no cover - numba is part of the hil extra
    numba = None

G = 9.81


@dataclass
class CarState:
    """Per-car state, each field an (N,) array. Pose of the centre of gravity in the world frame."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray  # body-frame longitudinal speed, m/s
    vy: np.ndarray  # body-frame lateral speed, m/s
    r: np.ndarray  # yaw rate, rad/s
    steer: np.ndarray  # actual road-wheel angle, rad
    ax: np.ndarray  # last longitudinal acceleration, m/s^2 (for sensors and logs)

    @classmethod
    def zeros(cls, n: int) -> "CarState":
        return cls(*(np.zeros(n) for _ in range(8)))

    @classmethod
    def at(cls, poses: np.ndarray, speed: float | np.ndarray = 0.0) -> "CarState":
        poses = np.atleast_2d(np.asarray(poses, float))
        s = cls.zeros(len(poses))
        s.x[:], s.y[:], s.yaw[:] = poses[:, 0], poses[:, 1], poses[:, 2]
        s.vx[:] = speed
        return s

    @property
    def n(self) -> int:
        return len(self.x)

    @property
    def speed(self) -> np.ndarray:
        return np.hypot(self.vx, self.vy)

    def pose(self) -> np.ndarray:
        return np.column_stack([self.x, self.y, self.yaw])

    def copy(self) -> "CarState":
        return CarState(*(a.copy() for a in (self.x, self.y, self.yaw, self.vx, self.vy, self.r, self.steer, self.ax)))


@dataclass
class Command:
    """What the VCU applies to the car, each field an (N,) array (or a scalar for all cars)."""

    steer_rad: np.ndarray | float = 0.0  # requested road-wheel angle, positive = left
    torque_nm: np.ndarray | float = 0.0  # total drive torque at the wheels (both axles), >= 0
    brake: np.ndarray | float = 0.0  # service brake, fraction of full hydraulic pressure 0..1
    ebs: np.ndarray | bool = False  # emergency brake system engaged


class VehicleModel:
    """The car's dynamics: a dynamic bicycle model with tyres, drive and brakes (kinematic at low speed)."""

    def __init__(self, profile: Profile, model: str = "dynamic", backend: str = "auto"):
        if model not in ("dynamic", "kinematic"):
            raise ValueError(f"unknown vehicle model {model!r}: use dynamic or kinematic")
        if backend == "auto":
            # with NUMBA_DISABLE_JIT the kernel would run as plain Python loops: numpy is faster
            backend = "numba" if numba is not None and not numba.config.DISABLE_JIT else "numpy"
        if backend not in ("numba", "numpy"):
            raise ValueError(f"unknown backend {backend!r}: use numba or numpy")
        self.profile = profile
        self.model = model
        self.backend = backend
        if backend == "numba":
            _warm_up()
        p = profile
        self.L = p.vehicle.wheelbase_m
        self.lf = p.vehicle.cg_to_front_m
        self.lr = p.vehicle.cg_to_rear_m
        self.m = p.vehicle.mass_kg
        self.iz = p.vehicle.yaw_inertia_kgm2
        self.rw = p.vehicle.wheel_radius_m
        self.fz_f = self.m * G * self.lr / self.L
        self.fz_r = self.m * G * self.lf / self.L
        self.mu = p.tyre.mu
        self.cf = p.tyre.cornering_stiffness_front * self.fz_f  # N/rad
        self.cr = p.tyre.cornering_stiffness_rear * self.fz_r
        self.share_f = p.drive.front_torque_share
        self.vmax = p.max_speed_mps
        self.drag_k = 0.5 * p.resistance.air_density_kgpm3 * p.resistance.drag_area_m2
        self.roll_f = p.resistance.rolling_coeff * self.m * G
        self.brake_f = self.m * p.drive.max_brake_decel_mps2
        self.ebs_f = self.m * p.drive.ebs_decel_mps2
        self.dt = p.sim.dt_s
        self.h = p.sim.dt_s / p.sim.substeps
        self.substeps = p.sim.substeps
        self.v_lo = p.sim.kinematic_below_mps
        self.v_hi = p.sim.dynamic_above_mps
        self.steer_max = p.steering.max_rad
        self.steer_rate = p.steering.rate_radps
        self.steer_lag = p.steering.lag_s
        # yaw acceleration per unit lateral acceleration when one axle's full grip acts at its arm
        self.yaw_k = self.m * max(self.lf, self.lr) / self.iz

    def step(self, s: CarState, cmd: Command, dt: float | None = None) -> CarState:
        """Advance every car by one world step (in place; returns the state)."""
        n_sub = self.substeps if dt is None else max(1, int(round(dt / self.h)))
        h = (self.dt if dt is None else dt) / n_sub
        n = s.n
        if self.backend == "numba":  # the kernel clips and converts the command per car
            _step_numba(s.x, s.y, s.yaw, s.vx, s.vy, s.r, s.steer, s.ax, *self._command_arrays(cmd, n),
                        self._params(), n_sub, h)
            return s
        steer_cmd = np.clip(_per_car(cmd.steer_rad, n, float), -self.steer_max, self.steer_max)
        torque = np.maximum(_per_car(cmd.torque_nm, n, float), 0.0)
        brake = np.clip(_per_car(cmd.brake, n, float), 0.0, 1.0)
        ebs = _per_car(cmd.ebs, n, bool)
        f_drive_cmd = torque / self.rw
        f_stop = brake * self.brake_f + np.where(ebs, self.ebs_f, 0.0)
        for _ in range(n_sub):
            self._substep(s, steer_cmd, f_drive_cmd, f_stop, h)
        return s

    def _command_arrays(self, cmd: Command, n: int) -> tuple[np.ndarray, ...]:
        """The command's four fields as contiguous (n,) arrays for the kernel. Plain numbers (the
        VCU's commands) are written into arrays kept for it, not into new ones each step."""
        bufs = getattr(self, "_cmd_bufs", None)
        if bufs is None or len(bufs[0]) != n:
            bufs = self._cmd_bufs = (np.empty(n), np.empty(n), np.empty(n), np.empty(n, bool))
        vals = (cmd.steer_rad, cmd.torque_nm, cmd.brake, cmd.ebs)
        if n == 1 and all(type(v) in _SCALARS for v in vals):
            for v, buf in zip(vals, bufs):
                buf[0] = v
            return bufs
        return tuple(np.ascontiguousarray(_per_car(v, n, buf.dtype)) for v, buf in zip(vals, bufs))

    def _params(self) -> np.ndarray:
        p = getattr(self, "_kparams", None)
        if p is None:
            p = self._kparams = np.array([
                self.L, self.lf, self.lr, self.m, self.iz, self.fz_f, self.fz_r, self.mu, self.cf, self.cr,
                self.share_f, self.vmax, self.drag_k, self.roll_f, self.v_lo, self.v_hi, self.steer_max,
                self.steer_rate, self.steer_lag, 1.0 if self.model == "kinematic" else 0.0, self.yaw_k,
                self.rw, self.brake_f, self.ebs_f,
            ])
        return p

    def _substep(self, s: CarState, steer_cmd, f_drive_cmd, f_stop, h: float) -> None:
        # steering actuator: first-order lag, rate limit, saturation
        rate = np.clip((steer_cmd - s.steer) / max(self.steer_lag, h), -self.steer_rate, self.steer_rate)
        s.steer = np.clip(s.steer + rate * h, -self.steer_max, self.steer_max)
        d = s.steer
        vx = s.vx
        # drive force: fades out at the motor speed limit; traction-limited per driven axle
        fade = np.clip((self.vmax - vx) / (0.02 * self.vmax), 0.0, 1.0)
        f_drive = f_drive_cmd * fade
        fxf = np.minimum(f_drive * self.share_f, self.mu * self.fz_f)
        fxr = np.minimum(f_drive * (1.0 - self.share_f), self.mu * self.fz_r)
        # resistances and brakes only ever slow the car (vx >= 0)
        f_resist = self.drag_k * vx * vx + np.where(vx > 1e-3, self.roll_f, 0.0) + f_stop
        f_resist = np.minimum(f_resist, self.mu * (self.fz_f + self.fz_r))

        tan_d = np.tan(d)
        # kinematic bicycle (CG reference): r = vx tan(d) / L, vy = vx lr tan(d) / L
        vx_k = np.maximum(vx + (fxf * np.cos(d) + fxr - f_resist) / self.m * h, 0.0)
        if self.model == "kinematic":
            vx_n, vy_n, r_n = vx_k, vx_k * self.lr * tan_d / self.L, vx_k * tan_d / self.L
        else:
            # blend on the speed over ground, so a car sliding sideways stays on its tyres
            w = np.clip((np.hypot(vx, s.vy) - self.v_lo) / (self.v_hi - self.v_lo), 0.0, 1.0)
            vxs = np.maximum(vx, self.v_lo)
            alpha_f = d - np.arctan2(s.vy + self.lf * s.r, vxs)
            alpha_r = -np.arctan2(s.vy - self.lr * s.r, vxs)
            lim_f = np.sqrt(np.maximum((self.mu * self.fz_f) ** 2 - fxf**2, 0.0))
            lim_r = np.sqrt(np.maximum((self.mu * self.fz_r) ** 2 - fxr**2, 0.0))
            fyf = np.clip(self.cf * alpha_f, -lim_f, lim_f)
            fyr = np.clip(self.cr * alpha_r, -lim_r, lim_r)
            cd, sd = np.cos(d), np.sin(d)
            ax = (fxr + fxf * cd - fyf * sd - f_resist) / self.m + s.vy * s.r
            ay = (fyr + fyf * cd + fxf * sd) / self.m - vx * s.r
            rdot = (self.lf * (fyf * cd + fxf * sd) - self.lr * fyr) / self.iz
            vx_d = np.maximum(vx + ax * h, 0.0)
            vy_d = s.vy + ay * h
            r_d = s.r + rdot * h
            vx_n = w * vx_d + (1.0 - w) * vx_k
            vy_n = w * vy_d + (1.0 - w) * vx_k * self.lr * tan_d / self.L
            r_n = w * r_d + (1.0 - w) * vx_k * tan_d / self.L
            # the kinematic share must not change velocities faster than the tyres could
            dvy_max = self.mu * G * h
            vy_n = s.vy + np.clip(vy_n - s.vy, -dvy_max, dvy_max)
            r_n = s.r + np.clip(r_n - s.r, -dvy_max * self.yaw_k, dvy_max * self.yaw_k)
        s.ax = (vx_n - vx) / h
        s.vx, s.vy, s.r = vx_n, vy_n, r_n
        # semi-implicit: the pose moves with the new velocities
        s.yaw = s.yaw + s.r * h
        c, sn = np.cos(s.yaw), np.sin(s.yaw)
        s.x = s.x + (s.vx * c - s.vy * sn) * h
        s.y = s.y + (s.vx * sn + s.vy * c) * h

    # -- helpers for drivers that think in accelerations ------------------------------------
    def accel_to_command(self, accel_mps2: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map a wanted longitudinal acceleration to (drive torque, brake fraction), never both."""
        accel = np.asarray(accel_mps2, float)
        speed = np.asarray(speed, float)
        resist = (self.drag_k * speed * speed + np.where(speed > 1e-3, self.roll_f, 0.0)) / self.m
        need = accel + resist
        max_torque = self.profile.max_drive_force_n * self.rw
        # np.minimum(np.maximum(...)) is np.clip without its Python-level wrapper (a third of this
        # function's cost for one car)
        torque = np.minimum(np.maximum(need * self.m * self.rw, 0.0), max_torque)
        brake = np.minimum(np.maximum(-need * self.m / self.brake_f, 0.0), 1.0)
        return torque, brake

    def accel_to_command_one(self, accel_mps2: float, speed: float) -> tuple[float, float]:
        """`accel_to_command` for one car in plain floats (the same operations in the same order,
        so the same bits), without numpy's per-call cost: the lock-step HIL's truth driver."""
        resist = (self.drag_k * speed * speed + (self.roll_f if speed > 1e-3 else 0.0)) / self.m
        need = accel_mps2 + resist
        max_torque = self.profile.max_drive_force_n * self.rw
        torque = min(max(need * self.m * self.rw, 0.0), max_torque)
        brake = min(max(-need * self.m / self.brake_f, 0.0), 1.0)
        return torque, brake

    def rear_axle(self, s: CarState) -> tuple[np.ndarray, np.ndarray]:
        return s.x - self.lr * np.cos(s.yaw), s.y - self.lr * np.sin(s.yaw)


_SCALARS = (float, int, bool)


def _per_car(v, n: int, dtype) -> np.ndarray:
    """A command field as an (n,) array (a scalar or a one-element array is repeated)."""
    if np.ndim(v) == 0:  # the VCU's commands are plain numbers
        return np.full(n, v, dtype)
    a = np.asarray(v, dtype)
    return a if a.shape == (n,) else np.broadcast_to(a, (n,))


def _kernel(x, y, yaw, vx, vy, r, steer, ax, steer_in, torque_in, brake_in, ebs_in, p, n_sub, h):  # pragma: no cover
    """`VehicleModel.step`'s command conversion and the substep equations of `VehicleModel._substep`,
    per car, in place (compiled by numba)."""
    L, lf, lr, m, iz, fz_f, fz_r, mu, cf, cr = p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9]
    share_f, vmax, drag_k, roll_f, v_lo, v_hi = p[10], p[11], p[12], p[13], p[14], p[15]
    steer_max, steer_rate, steer_lag, kinematic, yaw_k = p[16], p[17], p[18], p[19] > 0.5, p[20]
    rw, brake_f, ebs_f = p[21], p[22], p[23]
    lag = max(steer_lag, h)
    for i in range(x.shape[0]):
        steer_c = min(max(steer_in[i], -steer_max), steer_max)
        f_drive_c = max(torque_in[i], 0.0) / rw
        f_stop_c = min(max(brake_in[i], 0.0), 1.0) * brake_f + (ebs_f if ebs_in[i] else 0.0)
        for _ in range(n_sub):
            rate = min(max((steer_c - steer[i]) / lag, -steer_rate), steer_rate)
            d = min(max(steer[i] + rate * h, -steer_max), steer_max)
            steer[i] = d
            v = vx[i]
            fade = min(max((vmax - v) / (0.02 * vmax), 0.0), 1.0)
            f_drive = f_drive_c * fade
            fxf = min(f_drive * share_f, mu * fz_f)
            fxr = min(f_drive * (1.0 - share_f), mu * fz_r)
            f_resist = drag_k * v * v + (roll_f if v > 1e-3 else 0.0) + f_stop_c
            f_resist = min(f_resist, mu * (fz_f + fz_r))
            tan_d = math.tan(d)
            cd, sd = math.cos(d), math.sin(d)
            vx_k = max(v + (fxf * cd + fxr - f_resist) / m * h, 0.0)
            if kinematic:
                vx_n, vy_n, r_n = vx_k, vx_k * lr * tan_d / L, vx_k * tan_d / L
            else:
                w = min(max((math.hypot(v, vy[i]) - v_lo) / (v_hi - v_lo), 0.0), 1.0)
                vxs = max(v, v_lo)
                alpha_f = d - math.atan2(vy[i] + lf * r[i], vxs)
                alpha_r = -math.atan2(vy[i] - lr * r[i], vxs)
                lim_f = math.sqrt(max((mu * fz_f) ** 2 - fxf * fxf, 0.0))
                lim_r = math.sqrt(max((mu * fz_r) ** 2 - fxr * fxr, 0.0))
                fyf = min(max(cf * alpha_f, -lim_f), lim_f)
                fyr = min(max(cr * alpha_r, -lim_r), lim_r)
                a_x = (fxr + fxf * cd - fyf * sd - f_resist) / m + vy[i] * r[i]
                a_y = (fyr + fyf * cd + fxf * sd) / m - v * r[i]
                rdot = (lf * (fyf * cd + fxf * sd) - lr * fyr) / iz
                vx_d = max(v + a_x * h, 0.0)
                vx_n = w * vx_d + (1.0 - w) * vx_k
                vy_n = w * (vy[i] + a_y * h) + (1.0 - w) * vx_k * lr * tan_d / L
                r_n = w * (r[i] + rdot * h) + (1.0 - w) * vx_k * tan_d / L
                dvy_max = mu * G * h
                vy_n = vy[i] + min(max(vy_n - vy[i], -dvy_max), dvy_max)
                r_n = r[i] + min(max(r_n - r[i], -dvy_max * yaw_k), dvy_max * yaw_k)
            ax[i] = (vx_n - v) / h
            vx[i], vy[i], r[i] = vx_n, vy_n, r_n
            yaw[i] = yaw[i] + r_n * h
            c, sn = math.cos(yaw[i]), math.sin(yaw[i])
            x[i] = x[i] + (vx_n * c - vy_n * sn) * h
            y[i] = y[i] + (vx_n * sn + vy_n * c) * h


_step_numba = numba.njit(cache=True, fastmath=False)(_kernel) if numba is not None else None


@functools.cache  # once per process
def _warm_up() -> None:
    """Load the compiled kernel (from numba's cache, or compile it) with the argument types of a
    real call, so a run's first step does not pay for it."""
    if _step_numba is None:
        return
    z = [np.zeros(1) for _ in range(11)]
    _step_numba(*z, np.zeros(1, bool), np.ones(24), 1, 0.01)
