"""The safety supervisor: limits on every request and watchdogs that end in a safe stop.

Independent of the policy: whatever the policy asks, the request that reaches the AI half has

- steering inside the profile's +-max and moving no faster than its rate;
- no torque with brake, and no torque above the speed cap (the cap brakes gently);

and while driving, any of these latches a fault and a safe stop:

| watchdog | trips when |
|---|---|
| `vcu_stale` | no VCU2AI frame for more than `vcu_stale_s` (50 ms), or none of one the car needs (status, speeds, steer) for `vcu_msg_stale_s` (100 ms) |
| `detections_stale` | no detection message for more than `detections_stale_s` (300 ms) |
| `slam_unhealthy` | SLAM reports itself unhealthy |
| `policy_fault` | the policy raised or returned a non-finite action |
| `loop_overrun` | the daemon's loop reported an overrun past `overrun_s` |
| `remote_estop` | an e-stop message arrived over zenoh |
| `no_progress` | the car moved less than `no_progress_m` (SLAM pose) in the last `no_progress_s`, or its wheels stood that long; or along the track: before the first lap, `explore_m` driven without the map growing; after it, a lap longer than `lap_time_factor` times the first (+5 s) |
| `lost` | for `lost_s`: SLAM's position sd above `lost_sigma_m`, or no mapped cone within `lost_corridor_m` (off the mapped corridor) |
| `off_track` | for `off_track_s`: the car's centre more than `off_track_m` outside the mapped boundary (the line to the nearest centre point of a mapped cone pair crosses a boundary segment: `edge.planning.map_pursuit.beyond_boundary_m`) |
| `steering_not_following` | the measured steering angle off the request by more than `steer_follow_rad` for `actuator_s` |
| `torque_not_following` | the VCU's torque echo off the request by more than `torque_follow_frac` of its maximum for `actuator_s` |
| `imu_implausible` | the gyro's yaw rate and the wheels' kinematic yaw rate disagree by more than `imu_tol_radps` (+ `imu_tol_frac` of it) on average over `imu_window_s` while moving, or by more than `imu_straight_tol_radps` on average over the samples of the last `imu_straight_window_s` driven nearly straight (kinematic yaw rate under `imu_straight_radps`, where side slip is small); or for `fix_s` the cameras keep turning SLAM's heading off the gyro's by more than `heading_fix_max_radps` (a gyro bias) |
| `odometry_implausible` | for `fix_s` the cameras keep moving SLAM's pose along its heading off the wheels' odometry by more than `travel_fix_max_mps` (a wheel-speed bias) |
| `perception_implausible` | for `fix_s` SLAM adds more than `churn_max_ps` new landmarks a second (false cones: a real track's cones come into view a few a second) |

The watchdogs on the car's motion (`no_progress`, `lost`, `off_track`, the actuators, the IMU, odometry and
perception) watch only while
the car is driving its mission (not during the run-out's braking once the laps are done); their
bounds scale with the profile (`for_profile`).

Safe stop: zero torque, brake pressure ramping up at `brake_ramp_pct_per_s` to `brake_max_pct`,
steering held where it was. `estop_grace_s` after the fault, ESTOP_REQUEST is raised so the VCU
fires the EBS (whether or not the car has stopped). A fault never clears while driving.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class SupervisorConfig:
    """The supervisor's limits and watchdog bounds."""
    steer_max_rad: float
    steer_rate_radps: float
    speed_cap_mps: float
    vcu_stale_s: float = 0.05
    detections_stale_s: float = 0.3
    overrun_s: float = 0.05
    brake_ramp_pct_per_s: float = 200.0
    brake_max_pct: float = 80.0
    estop_grace_s: float = 1.0
    # the watchdogs on the car's motion (full-size values; for_profile scales the distances)
    no_progress_s: float = 1.5
    no_progress_m: float = 0.15
    explore_m: float = 75.0  # before the first lap: this far driven without the map growing is no progress
    lap_time_factor: float = 2.0  # after it: a lap this many times the first one's (plus 5 s) is no progress
    vcu_msg_stale_s: float = 0.1  # each VCU2AI message the car needs (status, speeds, steer): as the VCU's own 10 periods
    lost_sigma_m: float = 1.0
    lost_corridor_m: float = 8.0
    lost_s: float = 0.3
    # the car's centre this far outside the mapped boundary, for off_track_s: off the track (race
    # control calls it after 1 s with the centre out; the car stops itself first)
    off_track_m: float = 0.3
    off_track_s: float = 0.5
    actuator_s: float = 0.5
    steer_follow_rad: float = 0.1
    torque_follow_frac: float = 0.2
    imu_window_s: float = 1.0
    # clean drives (rc-1-10, eight tracks) stay under 0.025 + 0.25 |kinematic| on every 1 s window
    imu_tol_radps: float = 0.08
    imu_tol_frac: float = 0.4
    imu_min_speed_mps: float = 1.0
    # nearly straight, side slip is small: clean drives (rc-1-10, 15 layouts) stay under 0.067 rad/s
    imu_straight_radps: float = 0.3
    imu_straight_window_s: float = 2.0
    imu_straight_tol_radps: float = 0.12
    imu_straight_min: int = 50  # samples (0.5 s at 100 Hz) before the mean counts
    # SLAM's corrections of the odometry (FastSlam Health, averaged over 2 s). Clean drives (rc-1-10 with
    # the shipped model, 16 layouts + 3 generated, 2 seeds; ads-dv with pure pursuit, 5 tracks): heading
    # <= 0.010 rad/s, travel <= 0.04 m/s at rc (0.09 ads-dv), new landmarks <= 105 /s (ads-dv, comp_2021);
    # a gyro bias of 0.05 rad/s shows as 0.018, +30 rpm on rc's wheels as 0.10-0.16 m/s, 20 false cones a
    # frame as 540-620 new landmarks /s (docs/results/reliability.md)
    fix_s: float = 1.0
    heading_fix_max_radps: float = 0.012
    travel_fix_max_mps: float = 0.3
    churn_max_ps: float = 250.0

    @classmethod
    def for_profile(cls, profile, **over) -> "SupervisorConfig":
        """The bounds for a profile, scaled to its track."""
        st, sc = profile.steering, profile.track.scale
        cfg = dict(steer_max_rad=st.max_rad, steer_rate_radps=st.rate_radps, speed_cap_mps=0.8 * profile.max_speed_mps,
                   no_progress_m=0.15 * sc, lost_sigma_m=1.0 * sc, lost_corridor_m=8.0 * sc, off_track_m=0.3 * sc,
                   explore_m=5.0 * profile.sensors.max_range_m,  # the map grew within 2.5 ranges on every clean lap tried
                   imu_min_speed_mps=1.0 * sc, travel_fix_max_mps=0.3 * sc,
                   # a tracking error the actuator's own lag makes at full rate is not a fault
                   steer_follow_rad=max(0.1, 0.25 * st.max_rad, 3.0 * st.rate_radps * st.lag_s))
        cfg.update(over)
        return cls(**cfg)


@dataclass
class Vitals:
    """What the motion watchdogs see each tick (the core fills it)."""
    speed_mps: float = 0.0
    pose: tuple = (0.0, 0.0, 0.0)
    pos_sd_m: float = 0.0  # SLAM's position standard deviation, sqrt(var x + var y)
    nearest_cone_m: float | None = None  # distance to the nearest mapped cone (None: too few mapped yet)
    steer_req_rad: float | None = None  # the request the VCU has been sent (None: none yet)
    steer_meas_rad: float = 0.0
    torque_req_nm: float | None = None
    torque_echo_nm: float | None = None
    torque_max_nm: float = 0.0
    yaw_gyro_radps: float | None = None  # the gyro's (bias-corrected), None without a fresh sample
    yaw_kin_radps: float = 0.0  # the wheels' kinematic yaw rate, v tan(steer) / L
    moving_mission: bool = True  # driving the mission (False during the run-out's braking)
    odometer_m: float = 0.0  # distance driven (SLAM's odometer)
    map_size: int = 0  # landmarks in the map
    laps: int = 0
    first_lap_s: float | None = None
    lap_elapsed_s: float | None = None  # since the last crossing of the line (None: not yet timing)
    heading_fix_radps: float = 0.0  # SLAM's corrections of the odometry (FastSlam Health)
    travel_fix_mps: float = 0.0
    new_landmarks_ps: float = 0.0
    beyond_boundary_m: float = 0.0  # how far the car's centre is outside the mapped boundary (0 inside)


@dataclass
class Limited:
    """A request after the supervisor's limits, and whether it is a safe stop or an e-stop."""
    steer_rad: float
    torque_front_nm: float
    torque_rear_nm: float
    brake_pct: float
    estop: bool
    safe_stop: bool


class Supervisor:
    """The watchdogs and limits of the module docstring; `fault` latches the first trip."""

    def __init__(self, cfg: SupervisorConfig):
        self.cfg = cfg
        self.fault: str | None = None
        self.fault_t: float | None = None
        self.faults: list[tuple[float, str]] = []
        self.steer = 0.0
        self.last_t: float | None = None
        self.since: dict[str, float] = {}  # condition -> when it began (cleared when it ends)
        self.track: deque = deque()  # (t, x, y) of the last no_progress_s while driving
        self.imu: deque = deque()  # (t, gyro - kinematic, |kinematic|) while moving
        self.imu_straight: deque = deque()  # (t, gyro - kinematic) while moving nearly straight
        self.driving_since: float | None = None
        self.map_max = (0, 0.0)  # (largest map so far, odometer when it grew)

    def trip(self, t: float, why: str) -> None:
        """Latch a fault (the first one stays `fault`; every trip is kept in `faults`)."""
        if self.fault is None:
            self.fault, self.fault_t = why, t
        self.faults.append((round(t, 3), why))

    def watch(self, t: float, *, driving: bool, last_vcu_t: float | None, last_detection_t: float | None,
              slam_healthy: bool, vitals: Vitals | None = None, oldest_needed_vcu_t: float | None = None) -> None:
        """One tick's check of every watchdog (the motion ones only while driving, with `vitals`)."""
        if not driving:
            self.driving_since = None
            self.since.clear()
            self.track.clear()
            self.imu.clear()
            self.imu_straight.clear()
            return
        if self.driving_since is None:
            self.driving_since = t
        if self.fault is not None:
            return
        c = self.cfg
        if (last_vcu_t is None or t - last_vcu_t > c.vcu_stale_s + 1e-9
                or oldest_needed_vcu_t is None or t - oldest_needed_vcu_t > c.vcu_msg_stale_s + 1e-9):
            self.trip(t, "vcu_stale")
        elif last_detection_t is None or t - last_detection_t > c.detections_stale_s + 1e-9:
            self.trip(t, "detections_stale")
        elif not slam_healthy:
            self.trip(t, "slam_unhealthy")
        elif vitals is not None and vitals.moving_mission:
            why = self._motion(t, vitals)
            if why is not None:
                self.trip(t, why)

    def _held(self, name: str, cond: bool, t: float, for_s: float) -> bool:
        """`cond` has held continuously for `for_s` (each condition keeps its own start time)."""
        if not cond:
            self.since.pop(name, None)
            return False
        t0 = self.since.setdefault(name, t)
        return t - t0 >= for_s - 1e-9

    def _motion(self, t: float, v: Vitals) -> str | None:
        c = self.cfg
        # no progress: over the last no_progress_s the pose moved less than no_progress_m, or the wheels stood
        self.track.append((t, v.pose[0], v.pose[1]))
        while self.track and self.track[0][0] < t - c.no_progress_s - 1e-9:
            self.track.popleft()
        t0, x0, y0 = self.track[0]
        if t - self.driving_since >= c.no_progress_s - 1e-9 and t - t0 >= c.no_progress_s - 0.02:
            if math.hypot(v.pose[0] - x0, v.pose[1] - y0) < c.no_progress_m:
                return "no_progress"
        if self._held("standing", v.speed_mps < 0.01, t, c.no_progress_s) and t - self.driving_since >= c.no_progress_s:
            return "no_progress"
        # ... or along the track: before the first lap the map grows as the car explores; after it, laps end
        if v.map_size > self.map_max[0]:
            self.map_max = (v.map_size, v.odometer_m)
        if v.laps == 0 and v.odometer_m - self.map_max[1] > c.explore_m:
            return "no_progress"
        if (v.laps >= 1 and v.first_lap_s and v.lap_elapsed_s is not None
                and v.lap_elapsed_s > c.lap_time_factor * v.first_lap_s + 5.0):
            return "no_progress"
        # lost: SLAM's own uncertainty, or no mapped cone near the car (off the mapped corridor)
        far = v.nearest_cone_m is not None and v.nearest_cone_m > c.lost_corridor_m
        if self._held("lost", v.pos_sd_m > c.lost_sigma_m or far, t, c.lost_s):
            return "lost"
        if self._held("off_track", v.beyond_boundary_m > c.off_track_m, t, c.off_track_s):
            return "off_track"
        # actuators: the measured steering against the request, the VCU's torque echo against the request
        if v.steer_req_rad is not None and self._held(
                "steer", abs(v.steer_meas_rad - v.steer_req_rad) > c.steer_follow_rad, t, c.actuator_s):
            return "steering_not_following"
        if v.torque_req_nm is not None and v.torque_echo_nm is not None and v.torque_max_nm > 0 and self._held(
                "torque", abs(v.torque_echo_nm - v.torque_req_nm) > c.torque_follow_frac * v.torque_max_nm, t, c.actuator_s):
            return "torque_not_following"
        # the IMU: its yaw rate against the wheels' (a constant disagreement is a gyro that lies)
        if v.yaw_gyro_radps is not None and v.speed_mps >= c.imu_min_speed_mps:
            self.imu.append((t, v.yaw_gyro_radps - v.yaw_kin_radps, abs(v.yaw_kin_radps)))
            if abs(v.yaw_kin_radps) < c.imu_straight_radps:
                self.imu_straight.append((t, v.yaw_gyro_radps - v.yaw_kin_radps))
        while self.imu and self.imu[0][0] < t - c.imu_window_s - 1e-9:
            self.imu.popleft()
        while self.imu_straight and self.imu_straight[0][0] < t - c.imu_straight_window_s - 1e-9:
            self.imu_straight.popleft()
        if (len(self.imu_straight) >= c.imu_straight_min
                and abs(sum(d for _, d in self.imu_straight) / len(self.imu_straight)) > c.imu_straight_tol_radps):
            return "imu_implausible"
        if len(self.imu) >= 0.8 * c.imu_window_s / 0.01:
            diff = sum(d for _, d, _ in self.imu) / len(self.imu)
            kin = sum(k for _, _, k in self.imu) / len(self.imu)
            if abs(diff) > c.imu_tol_radps + c.imu_tol_frac * kin:
                return "imu_implausible"
        # what the cameras keep correcting: a biased gyro or wheel, a flood of false cones
        if self._held("heading_fix", abs(v.heading_fix_radps) > c.heading_fix_max_radps, t, c.fix_s):
            return "imu_implausible"
        if self._held("travel_fix", abs(v.travel_fix_mps) > c.travel_fix_max_mps, t, c.fix_s):
            return "odometry_implausible"
        if self._held("churn", v.new_landmarks_ps > c.churn_max_ps, t, c.fix_s):
            return "perception_implausible"
        return None

    def limit(self, t: float, steer_rad: float, torque_f: float, torque_r: float, brake_pct: float,
              speed_mps: float) -> Limited:
        """The request made safe: limits always, and the safe stop once a fault has latched."""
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
