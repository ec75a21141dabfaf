"""Vehicle dynamics, vectorised over N cars (struct-of-arrays, numpy).

Two models share one state and one step:

- `kinematic`: the seed report's bicycle model (no tyre slip): yaw rate = v tan(delta) / L.
- `dynamic` (default): a single-track model with linear tyres normalised by axle load, a friction
  circle per axle (lateral force limited by what longitudinal force leaves of mu * Fz), drag and
  rolling resistance, a motor speed limit, brakes that stop the car but never reverse it. Below
  `sim.kinematic_below_mps` it is the kinematic model and it blends linearly into the dynamic one
  up to `sim.dynamic_above_mps`, where the slip-angle equations are well conditioned.

Both steer through an actuator with first-order lag, a rate limit and the steering limit. The
world steps at `sim.dt_s` (100 Hz) with `sim.substeps` semi-implicit Euler substeps. The car never
drives backwards (ADS-DV requests are forward torque only), so vx >= 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.profile import Profile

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
    def __init__(self, profile: Profile, model: str = "dynamic"):
        if model not in ("dynamic", "kinematic"):
            raise ValueError(f"unknown vehicle model {model!r}: use dynamic or kinematic")
        self.profile = profile
        self.model = model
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

    def step(self, s: CarState, cmd: Command, dt: float | None = None) -> CarState:
        """Advance every car by one world step (in place; returns the state)."""
        n_sub = self.substeps if dt is None else max(1, int(round(dt / self.h)))
        h = (self.dt if dt is None else dt) / n_sub
        n = s.n
        steer_cmd = np.clip(np.broadcast_to(np.asarray(cmd.steer_rad, float), (n,)), -self.steer_max, self.steer_max)
        torque = np.maximum(np.broadcast_to(np.asarray(cmd.torque_nm, float), (n,)), 0.0)
        brake = np.clip(np.broadcast_to(np.asarray(cmd.brake, float), (n,)), 0.0, 1.0)
        ebs = np.broadcast_to(np.asarray(cmd.ebs, bool), (n,))
        f_drive_cmd = torque / self.rw
        f_stop = brake * self.brake_f + np.where(ebs, self.ebs_f, 0.0)
        for _ in range(n_sub):
            self._substep(s, steer_cmd, f_drive_cmd, f_stop, h)
        return s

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
            w = np.clip((vx - self.v_lo) / (self.v_hi - self.v_lo), 0.0, 1.0)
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
        torque = np.clip(need * self.m * self.rw, 0.0, max_torque)
        brake = np.clip(-need * self.m / self.brake_f, 0.0, 1.0)
        return torque, brake

    def rear_axle(self, s: CarState) -> tuple[np.ndarray, np.ndarray]:
        return s.x - self.lr * np.cos(s.yaw), s.y - self.lr * np.sin(s.yaw)


def footprint(s: CarState, length_m: float, width_m: float) -> np.ndarray:
    """(N, 4, 2) corners of each car's rectangle (length x width centred on the CG)."""
    half_l, half_w = length_m / 2.0, width_m / 2.0
    local = np.array([[half_l, half_w], [half_l, -half_w], [-half_l, -half_w], [-half_l, half_w]])
    c, sn = np.cos(s.yaw)[:, None], np.sin(s.yaw)[:, None]
    xs = s.x[:, None] + local[None, :, 0] * c - local[None, :, 1] * sn
    ys = s.y[:, None] + local[None, :, 0] * sn + local[None, :, 1] * c
    return np.stack([xs, ys], axis=-1)
