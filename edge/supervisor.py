"""The safety supervisor: limits on every request and watchdogs that end in a safe stop.

Independent of the policy: whatever the policy asks, the request that reaches the AI half has

- steering inside the profile's +-max and moving no faster than its rate;
- no torque with brake, and no torque above the speed cap (the cap brakes gently);

and while driving, any of these latches a fault and a safe stop:

| watchdog | trips when |
|---|---|
| `vcu_stale` | no VCU2AI frame for more than `vcu_stale_s` (50 ms) |
| `detections_stale` | no detection message for more than `detections_stale_s` (300 ms) |
| `slam_unhealthy` | SLAM reports itself unhealthy |
| `policy_fault` | the policy raised or returned a non-finite action |
| `loop_overrun` | the daemon's loop reported an overrun past `overrun_s` |
| `remote_estop` | an e-stop message arrived over zenoh |

Safe stop: zero torque, brake pressure ramping up at `brake_ramp_pct_per_s` to `brake_max_pct`,
steering held where it was. `estop_grace_s` after the fault, ESTOP_REQUEST is raised so the VCU
fires the EBS (whether or not the car has stopped). A fault never clears while driving.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SupervisorConfig:
    steer_max_rad: float
    steer_rate_radps: float
    speed_cap_mps: float
    vcu_stale_s: float = 0.05
    detections_stale_s: float = 0.3
    overrun_s: float = 0.05
    brake_ramp_pct_per_s: float = 200.0
    brake_max_pct: float = 80.0
    estop_grace_s: float = 1.0

    @classmethod
    def for_profile(cls, profile, **over) -> "SupervisorConfig":
        cfg = dict(steer_max_rad=profile.steering.max_rad, steer_rate_radps=profile.steering.rate_radps,
                   speed_cap_mps=0.8 * profile.max_speed_mps)
        cfg.update(over)
        return cls(**cfg)


@dataclass
class Limited:
    steer_rad: float
    torque_front_nm: float
    torque_rear_nm: float
    brake_pct: float
    estop: bool
    safe_stop: bool


class Supervisor:
    def __init__(self, cfg: SupervisorConfig):
        self.cfg = cfg
        self.fault: str | None = None
        self.fault_t: float | None = None
        self.faults: list[tuple[float, str]] = []
        self.steer = 0.0
        self.last_t: float | None = None

    def trip(self, t: float, why: str) -> None:
        if self.fault is None:
            self.fault, self.fault_t = why, t
        self.faults.append((round(t, 3), why))

    def watch(self, t: float, *, driving: bool, last_vcu_t: float | None, last_detection_t: float | None,
              slam_healthy: bool) -> None:
        if not driving or self.fault is not None:
            return
        c = self.cfg
        if last_vcu_t is None or t - last_vcu_t > c.vcu_stale_s + 1e-9:
            self.trip(t, "vcu_stale")
        elif last_detection_t is None or t - last_detection_t > c.detections_stale_s + 1e-9:
            self.trip(t, "detections_stale")
        elif not slam_healthy:
            self.trip(t, "slam_unhealthy")

    def limit(self, t: float, steer_rad: float, torque_f: float, torque_r: float, brake_pct: float,
              speed_mps: float) -> Limited:
        c = self.cfg
        dt = 0.0 if self.last_t is None else max(t - self.last_t, 0.0)
        self.last_t = t
        if self.fault is not None:
            since = t - self.fault_t
            brake = min(c.brake_max_pct, c.brake_ramp_pct_per_s * max(since, 0.01))
            return Limited(self.steer, 0.0, 0.0, brake, since >= c.estop_grace_s - 1e-9, True)
        if not all(math.isfinite(x) for x in (steer_rad, torque_f, torque_r, brake_pct)):
            self.trip(t, "policy_fault")
            return self.limit(t, 0.0, 0.0, 0.0, 0.0, speed_mps)
        want = max(-c.steer_max_rad, min(c.steer_max_rad, steer_rad))
        step = c.steer_rate_radps * dt
        steer = max(self.steer - step, min(self.steer + step, want))
        self.steer = steer
        if brake_pct > 0.0:
            torque_f = torque_r = 0.0
        if speed_mps > c.speed_cap_mps:
            torque_f = torque_r = 0.0
            brake_pct = max(brake_pct, 10.0)
        return Limited(steer, max(torque_f, 0.0), max(torque_r, 0.0), max(0.0, min(brake_pct, 100.0)), False, False)

    def hold(self, steer_rad: float) -> None:
        """Outside AS_DRIVING the requests are zero: the rate limiter starts from the wheel's angle."""
        self.steer = steer_rad
