"""The edge daemon's core: timestamped events in, CAN frames and records out. No I/O, no wall clock.

    core = EdgeCore(profile, policy, CoreConfig(...))
    out = core.on_can(t, msg)            # a VCU2AI frame (anything else is counted and ignored)
    out = core.on_detections(t, bytes)   # a coneracer/detections payload
    out = core.on_imu(t, bytes)          # a coneracer/imu payload
    out = core.on_estop(t, bytes)        # a coneracer/estop payload
    out = core.on_overrun(t, seconds)    # the adapter's loop ran late
    out = core.tick(t)                   # every 10 ms: the five AI2VCU frames

`t` is the receive time on the car's clock, given by the adapter. Each call returns an `Out`:
`frames` (can.Message to send) and `records` ((channel, dict) for the drive log and telemetry).
Everything the core does follows from the events and their order, and its only randomness is
SLAM's seeded generator, so a logged drive replays to the same frames.

Pipeline: VCU2AI speeds + steer (+ IMU yaw rate) -> odometry -> FastSLAM predict; detections ->
stereo triangulation -> FastSLAM update; on each tick in AS_DRIVING: pose (SLAM, advanced by the
odometry since its last frame) and map -> policy -> acceleration to torque/brake -> safety
supervisor -> the AI half of the protocol. Laps are counted at the start line from the SLAM pose;
after the mission's laps the car runs out a little, brakes to a stop and reports FINISHED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import can
import numpy as np

from edge.can.ai_half import AS_DRIVING, AS_NAMES, AiHalf, Request
from edge.can.codec import Codec
from edge.planning.longitudinal import accel_to_request
from edge.planning.map_pursuit import beyond_boundary_m
from edge.policy.runner import PolicyFault, PolicyView
from edge.runtime.laps import LapCounter
from edge.runtime.supervisor import Supervisor, SupervisorConfig, Vitals
from edge.runtime.zenoh_io import decode_estop
from edge.sensors.detections import COLOUR_CODE, PayloadError
from edge.sensors.detections import decode as decode_detections
from edge.sensors.imu import GyroBias, ImuLimits
from edge.sensors.imu import decode as decode_imu
from edge.sensors.stereo import StereoTriangulator
from edge.slam.fastslam import FastSlam, SlamConfig
from edge.slam.odometry import check_slip_model, side_slip

STANDSTILL_RPM = 10.0
ODO_MIN_DT_S = 0.004  # odometry readings closer than this are one (the VCU sends one every 10 ms)
NEEDED_VCU = ("VCU2AI_Status", "VCU2AI_Speeds", "VCU2AI_Steer")  # the car cannot drive on stale ones  # the VCU's own standstill threshold (ADS-DV)

ORANGE = COLOUR_CODE["orange"]
MIN_SEEN_BOUNDARY = 2  # landmarks seen fewer times do not draw the boundary (as the planner's min_seen)
# how often the off-track distance is measured (~0.3 ms a time on a lap's map: at every SLAM update
# it was ~10 ms a simulated second on the tick's path); off_track holds for 0.5 s, so 10 Hz is enough
BOUNDARY_CHECK_S = 0.1


@dataclass(frozen=True)
class CoreConfig:
    """The core's settings (the daemon's `[loop]`/`[slam]`/`[supervisor]` sections and flags end here)."""
    laps: int = 2
    particles: int = 100
    seed: int = 0
    telemetry_period_s: float = 0.1
    map_period_s: float = 1.0
    imu_stale_s: float = 0.05
    runout_m: float = 4.0  # at full scale: keep driving past the line before braking
    finish_brake_pct: float = 50.0
    recent_s: float = 3.0  # the policy sees landmarks matched within this long
    slip_model: str = "kinematic"  # odometry's side slip: kinematic | single-track (edge/slam/odometry.py)
    supervisor: dict = field(default_factory=dict)  # overrides of SupervisorConfig
    slam: dict = field(default_factory=dict)  # overrides of SlamConfig (edge/slam/fastslam.py), e.g. {"odometry_trapezoid": True}

    def as_dict(self) -> dict:
        """As plain data (the drive log's meta)."""
        return dict(self.__dict__)


@dataclass
class Out:
    """What one step of the core produced: CAN frames to send and (channel, record) pairs to log."""
    frames: list = field(default_factory=list)
    records: list = field(default_factory=list)  # (channel, dict)


@dataclass
class Counters:
    """Inputs seen, dropped and acted on, by kind: the health record's `counters`."""
    can_rx: int = 0
    can_unknown: int = 0
    detections: int = 0
    bad_detections: int = 0
    imu: int = 0
    bad_imu: int = 0
    bad_estop: int = 0
    bad_can: int = 0
    stale_slam_ready: int = 0
    overruns: int = 0
    ticks: int = 0
    policy_runs: int = 0

    def as_dict(self) -> dict:
        """As plain data (health)."""
        return dict(self.__dict__)


class EdgeCore:
    """The car between its inputs and its AI2VCU frames: one method per input, `tick` every 10 ms."""

    def __init__(self, profile, policy, cfg: CoreConfig = CoreConfig()):
        self.profile = profile
        self.policy = policy
        self.cfg = cfg
        check_slip_model(cfg.slip_model)
        self.codec = Codec()
        self.ai = AiHalf(self.codec)
        self.slam = FastSlam(SlamConfig.for_profile(profile, particles=cfg.particles, seed=cfg.seed,
                                                    **SlamConfig.parse_overrides(cfg.slam)))
        self.tri = StereoTriangulator(profile)
        self.imu_limits = ImuLimits.for_profile(profile)
        self.sup = Supervisor(SupervisorConfig.for_profile(profile, **cfg.supervisor))
        self.laps = LapCounter(np.zeros(3), profile.track.scale)
        self.count = Counters()
        self.odo: list[tuple[float, float, float, float, bool]] = []  # (t, v, yaw rate, slip, gyro) not yet in SLAM
        self.last_odo_t: float | None = None
        self.speed = 0.0
        self.yaw_rate = 0.0
        self.steer_meas = 0.0
        self.imu: tuple[float, float] | None = None  # (receive t, yaw rate)
        self.imu_stamp = -math.inf  # capture stamp of the latest IMU sample
        self.gyro = GyroBias()  # the gyro's bias, learnt at standstill (AS_READY, stops)
        self.last_detection_t: float | None = None
        self.last_vcu_t: float | None = None
        self.next_telemetry_t = 0.0
        self.next_map_t = 0.0
        self.finish_travel: float | None = None
        self.mission_done = False
        self.prev_as = 0
        self.pose = np.zeros(3)
        self._map_cache = None
        self._beyond = (None, -math.inf, 0.0)  # (SLAM update, core time, metres beyond the mapped boundary)
        self.vcu_seen: dict[str, float] = {}  # VCU2AI message -> when it last came
        self.torque_echo = [0.0, 0.0]  # the VCU's applied axle torques (VCU2AI_Drive_F/R), protocol N m
        self.torque_max = [0.0, 0.0]
        self.yaw_gyro: float | None = None  # the latest bias-corrected gyro rate (None: no fresh sample)
        self.yaw_kin = 0.0  # the wheels' kinematic yaw rate at the latest speeds

    # -- inputs ----------------------------------------------------------------------------
    def on_can(self, t: float, msg: can.Message) -> Out:
        """A VCU2AI frame received at t; anything that is not one is counted and ignored."""
        self.count.can_rx += 1
        try:
            f = self.codec.decode(msg)
            if f is None or not f.name.startswith("VCU2AI"):
                self.count.can_unknown += 1
                return Out()
            self.ai.on_frame(f, t)
            self.last_vcu_t = t
            self.vcu_seen[f.name] = t
            v = f.values
            if f.name == "VCU2AI_Steer":
                self.steer_meas = float(v["angle_rad"])
            elif f.name == "VCU2AI_Speeds":
                self._odometry(t, v)
            elif f.name == "VCU2AI_Drive_F":
                self.torque_echo[0], self.torque_max[0] = float(v["front_axle_trq_nm"]), float(v["front_axle_trq_max_nm"])
            elif f.name == "VCU2AI_Drive_R":
                self.torque_echo[1], self.torque_max[1] = float(v["rear_axle_trq_nm"]), float(v["rear_axle_trq_max_nm"])
        except Exception as e:  # noqa: BLE001 - no frame may stop the car's loop: counted, noted, dropped
            return self._bad_payload(t, "can", e)
        return Out()

    def _odometry(self, t: float, v: dict) -> None:
        veh = self.profile.vehicle
        rpm = 0.5 * (float(v["rl_wheel_speed_rpm"]) + float(v["rr_wheel_speed_rpm"]))
        speed = rpm * 2.0 * math.pi / 60.0 * veh.wheel_radius_m
        if self.imu is not None and t - self.imu[0] <= self.cfg.imu_stale_s + 1e-9:
            # standing: not yet (or no longer) driving, and every wheel below the VCU's 10 rpm
            still = self.ai.as_state != AS_DRIVING and max(float(v[k]) for k in (
                "fl_wheel_speed_rpm", "fr_wheel_speed_rpm", "rl_wheel_speed_rpm", "rr_wheel_speed_rpm")) < STANDSTILL_RPM
            self.gyro.update(self.imu[1], standstill=still)
            w = self.gyro.correct(self.imu[1])
            gyro = self.gyro.learnt
            self.yaw_gyro = w
        else:
            gyro = False
            w = speed * math.tan(self.steer_meas) / veh.wheelbase_m
            self.yaw_gyro = None
        self.yaw_kin = speed * math.tan(self.steer_meas) / veh.wheelbase_m
        beta = side_slip(self.profile, speed, w, self.steer_meas, self.cfg.slip_model)
        self.speed, self.yaw_rate = speed, w
        if self.odo and t - self.odo[-1][0] < ODO_MIN_DT_S:
            # a second reading within a few ms (a duplicated or flooded frame): the latest stands for
            # both, so a flood cannot queue up predictions for the next camera frame to pay for
            self.odo[-1] = (t, speed, w, beta, gyro)
        else:
            self.odo.append((t, speed, w, beta, gyro))
        if self.last_odo_t is None:
            self.slam.predict(0.0, 0.0, t)
        self.last_odo_t = t
        if len(self.odo) > 400:  # no camera for 4 s: keep SLAM moving with odometry alone
            self._advance_slam(self.odo[-200][0])

    def _advance_slam(self, until: float) -> None:
        while self.odo and self.odo[0][0] <= until + 1e-9:
            tt, vv, ww, bb, gg = self.odo.pop(0)
            self.slam.predict(vv, ww, tt, bb, gyro=gg)

    def _bad_payload(self, t: float, source: str, e: Exception) -> Out:
        """An input that does not parse, or that its handler could not take: counted, noted in the
        log (`/health/bad_payload`), dropped. Anything but a PayloadError is a handler error, named."""
        setattr(self.count, f"bad_{source}", getattr(self.count, f"bad_{source}") + 1)
        err = str(e) if isinstance(e, PayloadError) else f"{type(e).__name__} in the {source} handler: {e}"
        return Out(records=[("health/bad_payload", {"t": t, "source": source, "error": err[:200]})])

    def on_imu(self, t: float, payload: bytes) -> Out:
        """An IMU sample's payload (edge/sensors/imu.py); a bad one is counted, logged and dropped."""
        try:
            s = decode_imu(payload, self.imu_limits)
        except Exception as e:  # noqa: BLE001 - counted and dropped, never fatal
            return self._bad_payload(t, "imu", e)
        self.count.imu += 1
        self.imu = (t, s.yaw_rate_radps)
        self.imu_stamp = s.stamp_s
        return Out()

    def on_detections(self, t: float, payload: bytes) -> Out:
        """A camera frame's cone detections: triangulated, then a FastSLAM update; a bad one is dropped."""
        try:
            return self._detections(t, payload)
        except Exception as e:  # noqa: BLE001 - counted and dropped, never fatal
            return self._bad_payload(t, "detections", e)

    def _detections(self, t: float, payload: bytes) -> Out:
        frame = decode_detections(payload)
        if tuple(frame.image_size) != tuple(self.profile.stereo.image_size):
            raise PayloadError(f"detections: image_size {list(frame.image_size)} is not the rig's calibrated "
                               f"{list(self.profile.stereo.image_size)} (profile {self.profile.name})")
        self.count.detections += 1
        self.last_detection_t = t
        # capture time: the message's stamp when it is plausible on our clock, else receive - latency
        stamp = frame.stamp_s
        if not (t - 1.0 <= stamp <= t + 0.02):
            stamp = t - self.profile.sensors.latency_s
        self._advance_slam(stamp)
        obs = self.tri.observe(frame)
        self.slam.update(obs.xy, obs.cov, obs.colour, t=stamp)
        if self.ai.as_state != AS_DRIVING and not self.laps.locked:
            m = self.best_map()
            self.laps.place_line(m["xy"][m["colour"] == ORANGE])
        return Out()

    def on_estop(self, t: float, payload: bytes) -> Out:
        """An operator's e-stop message: pressed latches `remote_estop`."""
        try:
            pressed = decode_estop(payload)
        except Exception as e:  # noqa: BLE001 - counted and dropped, never fatal
            return self._bad_payload(t, "estop", e)
        if pressed:
            self.sup.trip(t, "remote_estop")
        return Out()

    def on_slam_ready(self, t: float, job: int) -> Out:
        """The adapter saw SLAM's back-end solve `job` finish (SlamConfig smooth_apply = "ready"): it is
        applied at the next detection frame. Logged as an input, so replay applies it at that frame too."""
        if not self.slam.mark_ready(int(job)):
            self.count.stale_slam_ready += 1
        return Out()

    def on_exception(self, t: float, why: str = "daemon_exception") -> None:
        """The adapter around the core failed: latch the supervisor's safe stop (the ticks that
        follow brake, zero torque, steering held)."""
        self.sup.trip(t, why)

    def slam_ready(self) -> int | None:
        """A back-end solve that has finished in its worker (the adapter logs it as `/slam/ready`)."""
        return self.slam.poll_ready()

    @property
    def fault(self) -> str | None:
        """The supervisor's latched fault, None while healthy."""
        return self.sup.fault

    def close(self) -> None:
        """The drive is over: finish a back-end solve still in flight, so nothing is left running."""
        self.slam.settle()

    def wait_due(self) -> None:
        """For a harness whose world waits (lock-step, replay, the deterministic loop): wait for any worker
        result the next input will apply, so that no step of the core itself waits."""
        self.slam.wait_due()

    def on_overrun(self, t: float, seconds: float) -> Out:
        """The adapter's loop ran `seconds` late: counted, and a trip while driving past the bound."""
        self.count.overruns += 1
        if seconds > self.sup.cfg.overrun_s and self.ai.as_state == AS_DRIVING:
            self.sup.trip(t, "loop_overrun")
        return Out(records=[("health/overrun", {"t": t, "seconds": seconds})])

    # -- the 10 ms tick ----------------------------------------------------------------------
    def current_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """SLAM's pose at its last frame, advanced through the odometry received since, and SLAM's
        pose covariance."""
        pose, cov = self.slam.estimate()
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        prev = self.slam.t
        for tt, vv, ww, bb, _ in self.odo:
            if prev is None:
                prev = tt
                continue
            dt = tt - prev
            if dt > 0:
                a = th + 0.5 * ww * dt + bb
                x += vv * dt * math.cos(a)
                y += vv * dt * math.sin(a)
                th += ww * dt
            prev = tt
        return np.array([x, y, th]), cov

    def tick(self, t: float) -> Out:
        """The 10 ms step: pose, policy, supervisor, the AI half; returns the five AI2VCU frames."""
        out = Out()
        self.count.ticks += 1
        driving = self.ai.as_state == AS_DRIVING
        if self.ai.as_state != self.prev_as:
            out.records.append(("state/as", {"t": t, "as_state": AS_NAMES.get(self.ai.as_state, str(self.ai.as_state))}))
            self.prev_as = self.ai.as_state
        pose, cov = self.current_pose()
        self.pose = pose
        self.sup.watch(t, driving=driving, last_vcu_t=self.last_vcu_t, last_detection_t=self.last_detection_t,
                       slam_healthy=self.slam.health.healthy, vitals=self._vitals(t, pose, cov) if driving else None,
                       oldest_needed_vcu_t=min((self.vcu_seen.get(n, -math.inf) for n in NEEDED_VCU), default=None))
        decision = None
        lap_done = False
        if driving:
            lap_done = self.laps.update(t, pose[:2])
            if lap_done and 0 < self.slam.cfg.map_freeze_laps <= self.laps.laps:
                self.slam.freeze_map()  # map, then localise: the map is fixed once its solve lands
            if self.laps.laps >= self.cfg.laps and self.finish_travel is None:
                self.finish_travel = self.laps.travel
            if (self.finish_travel is not None and not self.mission_done
                    and self.laps.travel - self.finish_travel >= self.cfg.runout_m * self.profile.track.scale):
                self.mission_done = True
                self.slam.finish()  # the map the car ends with: the whole drive solved once more
        if driving and self.sup.fault is None and not self.mission_done:
            m = self.best_map()
            # plan on what SLAM has seen lately: the map as it is around the car now, not a stale
            # copy from the last lap a few decimetres off
            recent = m["last_seen_s"] >= (self.slam.t or 0.0) - self.cfg.recent_s
            view = PolicyView(pose, m["xy"][recent], m["colour"][recent], m["seen"][recent], self.speed,
                              self.yaw_rate, self.steer_meas, self.slam.health.updates, t)
            try:
                decision = self.policy.decide(view)
                self.count.policy_runs += 1
                if not (math.isfinite(decision.steer_rad) and math.isfinite(decision.accel_mps2)):
                    raise PolicyFault(f"non-finite action ({decision.steer_rad}, {decision.accel_mps2})")
            except Exception as e:  # noqa: BLE001 - PolicyFault, or anything the runtime raised: a safe stop
                self.sup.trip(t, "policy_fault")
                out.records.append(("health/policy_fault", {"t": t, "error": str(e)[:200]}))
                decision = None
        if decision is not None:
            tf, tr, brake = accel_to_request(decision.accel_mps2, self.speed, self.profile)
            lim = self.sup.limit(t, decision.steer_rad, tf, tr, brake, self.speed)
        elif driving and self.mission_done and self.sup.fault is None:
            lim = self.sup.limit(t, self.sup.steer, 0.0, 0.0, self.cfg.finish_brake_pct, self.speed)
        elif driving:
            lim = self.sup.limit(t, self.sup.steer, 0.0, 0.0, 0.0, self.speed)  # a fault: safe stop
        else:
            self.sup.hold(self.steer_meas)
            self.sup.last_t = t
            lim = None
        req = Request(lap_counter=self.laps.laps, speed_actual_mps=self.speed, mission_done=self.mission_done,
                      cones_all=len(self.best_map()["xy"]))
        if lim is not None:
            req.steer_rad, req.torque_front_nm, req.torque_rear_nm = lim.steer_rad, lim.torque_front_nm, lim.torque_rear_nm
            req.brake_pct, req.estop = lim.brake_pct, lim.estop
            req.speed_demand_mps = decision.info.get("v_ref", 0.0) if decision is not None else 0.0
        self.ai.set_request(req)
        out.frames = self.ai.tick(t)
        if lim is not None:
            out.records.append(("control/action", {
                "t": t, "steer_rad": round(req.steer_rad, 6), "accel_mps2": round(decision.accel_mps2, 5) if decision else None,
                "action": decision.action if decision else None, "torque_front_nm": round(req.torque_front_nm, 4),
                "torque_rear_nm": round(req.torque_rear_nm, 4), "brake_pct": round(req.brake_pct, 3),
                "estop": req.estop, "safe_stop": lim.safe_stop, "mission_done": self.mission_done}))
        if lap_done:
            out.records.append(("state/lap", {"t": t, "lap": self.laps.laps, "lap_time_s": self.laps.lap_times[-1]}))
        if t >= self.next_telemetry_t - 1e-9:
            self.next_telemetry_t = t + self.cfg.telemetry_period_s
            out.records.append(("state/pose", {"t": t, "x": round(float(pose[0]), 4), "y": round(float(pose[1]), 4),
                                               "yaw": round(float(pose[2]), 5), "speed_mps": round(self.speed, 4),
                                               "cov_xy": [round(float(cov[0, 0]), 6), round(float(cov[0, 1]), 6), round(float(cov[1, 1]), 6)]}))
            out.records.append(("state/health", self.health(t)))
        if t >= self.next_map_t - 1e-9:
            self.next_map_t = t + self.cfg.map_period_s
            m = self.best_map()
            out.records.append(("state/map", {"t": t, "x": np.round(m["xy"][:, 0], 3).tolist(), "y": np.round(m["xy"][:, 1], 3).tolist(),
                                              "colour": m["colour"].tolist(), "seen": m["seen"].tolist()}))
        return out

    def _vitals(self, t: float, pose, cov) -> Vitals:
        """What the supervisor's motion watchdogs look at this tick."""
        m = self.best_map()
        xy = m["xy"]
        near = float(np.min(np.hypot(xy[:, 0] - pose[0], xy[:, 1] - pose[1]))) if len(xy) >= 4 else None
        v = self.slam.health.updates  # how far outside the mapped boundary: on a new map, at most at 10 Hz
        if self._beyond[0] != v and t - self._beyond[1] >= BOUNDARY_CHECK_S - 1e-9:
            trusted = m["seen"] >= MIN_SEEN_BOUNDARY
            self._beyond = (v, t, beyond_boundary_m(xy[trusted], m["colour"][trusted], self.profile.track.scale,
                                                    np.array(pose[:2], float)))
        sent = self.ai.sent  # the last tick's frames (what the VCU has received and applies now)
        torque_req = None if sent is None else sent[1] + sent[2]
        h = self.slam.health
        return Vitals(speed_mps=self.speed, pose=(float(pose[0]), float(pose[1]), float(pose[2])),
                      pos_sd_m=math.sqrt(max(float(cov[0, 0] + cov[1, 1]), 0.0)), nearest_cone_m=near,
                      steer_req_rad=None if sent is None else sent[0], steer_meas_rad=self.steer_meas,
                      torque_req_nm=torque_req, torque_echo_nm=sum(self.torque_echo), torque_max_nm=sum(self.torque_max),
                      yaw_gyro_radps=self.yaw_gyro, yaw_kin_radps=self.yaw_kin,
                      moving_mission=self.finish_travel is None and not self.mission_done,
                      odometer_m=self.slam.odo_m, map_size=len(xy), laps=self.laps.laps,
                      first_lap_s=self.laps.lap_times[0] if self.laps.lap_times else None,
                      lap_elapsed_s=None if self.laps.timing_t is None else t - self.laps.timing_t,
                      heading_fix_radps=h.heading_fix_radps, travel_fix_mps=h.travel_fix_mps,
                      new_landmarks_ps=h.new_landmarks_ps, beyond_boundary_m=self._beyond[2])

    def best_map(self) -> dict:
        """The most likely particle's map, rebuilt only when SLAM has changed it."""
        v = self.slam.health.updates  # only an update changes the map (or which particle is best)
        if self._map_cache is None or self._map_cache[0] != v:
            self._map_cache = (v, self.slam.best_map())
        return self._map_cache[1]

    def health(self, t: float) -> dict:
        """The `/state/health` record: fault, AS state, laps, SLAM's health, counters."""
        return {"t": t, "ok": self.sup.fault is None and self.slam.health.healthy, "fault": self.sup.fault,
                "faults": self.sup.faults[-5:], "as_state": AS_NAMES.get(self.ai.as_state, str(self.ai.as_state)),
                "mission_status": self.ai.mission_status,
                "vcu_shutdown_cause": self.codec.choice("VCU2AI_Status", "shutdown_cause", self.ai.shutdown_cause),
                "laps": self.laps.laps, "lap_times_s": list(self.laps.lap_times),
                "slam": self.slam.health.as_dict(), "counters": self.count.as_dict(), "codec": self.codec.stats.as_dict()}
