"""The world: a track, N cars with their dynamics and sensors, and race control, stepped in lock.

`World` is a deterministic core: `step(command)` advances simulated time by one world step
(`profile.sim.dt_s`) and returns the sensor outputs due by then. It never reads the wall clock,
and all randomness comes from one generator seeded at construction, so a seed replays exactly.
Camera frames are captured at the profile's camera rate and delivered after its latency.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.profile import Profile
from edge.sensors.detections import COLOUR_CODE, DetectionFrame
from hil.faults import FaultPlan
from hil.race import RaceControl
from hil.sensors import StereoRig, WheelSensors
from hil.track import Track
from hil.vehicle import CarState, Command, VehicleModel


@dataclass
class StepOutput:
    """What one world step produced: wheel readings, detections, race events."""
    t: float
    wheels: dict[str, np.ndarray]  # wheel sensor readings of every car at t
    detections: list[tuple[int, DetectionFrame]]  # (car, frame) delivered during this step
    race: dict  # race-control events of this step


def default_time_limit(track: Track, profile: Profile, laps: int) -> float:
    """Generous: every lap at a tenth of the profile's top speed, plus a minute."""
    return laps * track.geometry().length_m / (0.1 * profile.max_speed_mps) + 60.0


class World:
    """The simulated world: cars, track, sensors and race control, stepped at the profile's rate."""

    def __init__(self, track: Track, profile: Profile, *, n: int = 1, laps: int = 1, seed: int = 0,
                 model: str = "dynamic", stereo: bool = True, max_time_s: float | None = None,
                 faults: FaultPlan | None = None):
        self.track = track
        self.profile = profile
        self.n = n
        self.rng = np.random.default_rng(seed)
        self.fault_rng = np.random.default_rng([seed, 0xFA17])  # faults' own draws: the world's stream is untouched
        self.geometry = track.geometry()
        self.vehicle = VehicleModel(profile, model)
        self.state = CarState.at(np.repeat(self.geometry.start_pose[None, :], n, axis=0))
        self.wheels = WheelSensors(profile, n, self.rng)
        self.stereo = [StereoRig(profile, self.rng) for _ in range(n)] if stereo else []
        v = profile.vehicle
        self.race = RaceControl(track, n, laps, (v.length_m, v.width_m), self.wheels.pos, profile.track.cone_radius_m,
                                max_time_s=default_time_limit(track, profile, laps) if max_time_s is None else max_time_s)
        self.race.reset(self.state.x, self.state.y)
        self.cones = np.vstack([track.blue, track.yellow, track.orange])
        self.cone_colour = np.concatenate([
            np.full(len(track.blue), COLOUR_CODE["blue"]), np.full(len(track.yellow), COLOUR_CODE["yellow"]),
            np.full(len(track.orange), COLOUR_CODE["orange"])]).astype(np.int8)
        self.faults = faults or FaultPlan()
        self.dt = profile.sim.dt_s
        self.steps = 0
        self.t = 0.0
        self.next_frame_t = 0.0
        self._in_flight: list[tuple[float, int, DetectionFrame]] = []

    @property
    def done(self) -> np.ndarray:
        return self.race.race.finished | self.race.race.dnf

    def _fault(self, kind: str):
        if not self.faults.faults:
            return None
        return next(iter(self.faults.active(self.t, {kind})), None)

    def step(self, cmd: Command) -> StepOutput:
        sat = self._fault("steering_saturation")
        if sat is not None:
            lim = sat.p("limit_rad", 0.0)
            cmd = Command(steer_rad=np.clip(cmd.steer_rad, -lim, lim), torque_nm=cmd.torque_nm, brake=cmd.brake, ebs=cmd.ebs)
        self.vehicle.step(self.state, cmd)
        slip_f = self._fault("wheel_slip")
        slip = slip_f.p("slip", 0.0) if slip_f is not None else 0.0
        speed = self.wheels.speed_and_advance(self.state, self.dt, slip)  # the state read_wheels sees below, too
        self.steps += 1
        self.t = self.steps * self.dt
        race = self.race.update(self.t, self.state)
        delivered = []
        if self.stereo:
            while self.next_frame_t <= self.t + 1e-9:
                drop = self._fault("detection_dropout")
                if drop is None or self.fault_rng.random() >= drop.p("probability", 1.0):
                    noise = self._fault("pixel_noise")
                    fp = self._fault("false_positives")
                    pose = self.state.pose()
                    for i, rig in enumerate(self.stereo):
                        frame = rig.capture(pose[i], self.cones, self.cone_colour, self.t,  # stamped at capture
                                            pixel_noise_scale=noise.p("scale", 1.0) if noise else 1.0,
                                            extra_false_positives=fp.p("rate", 0.0) if fp else 0.0)
                        self._in_flight.append((self.t + self.profile.sensors.latency_s, i, frame))
                self.next_frame_t += self.stereo[0].period_s
            due = [f for f in self._in_flight if f[0] <= self.t + 1e-9]
            if due:
                self._in_flight = [f for f in self._in_flight if f[0] > self.t + 1e-9]
                delivered = [(i, frame) for _, i, frame in due]
        return StepOutput(t=self.t, wheels=self.read_wheels(speed), detections=delivered, race=race)

    def read_wheels(self, speed: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Wheel sensor readings now, with any active slip and bias faults (`speed`: the wheels'
        true rolling speeds in this state, when the caller has them)."""
        slip_f = self._fault("wheel_slip")
        out = self.wheels.read(self.state, slip_f.p("slip", 0.0) if slip_f is not None else 0.0, speed)
        bias = self._fault("sensor_bias")
        if bias is not None:
            out["wheel_rpm"] = np.maximum(out["wheel_rpm"] + np.round(bias.p("wheel_rpm", 0.0)), 0.0)
            out["steer_rad"] = out["steer_rad"] + bias.p("steer_rad", 0.0)
            if "yaw_rate_radps" in out:
                out["yaw_rate_radps"] = out["yaw_rate_radps"] + bias.p("yaw_rate_radps", 0.0)
        return out
