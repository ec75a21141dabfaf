"""A closed loop without CAN: the ground-truth pure-pursuit driver drives the world for K laps.

This is what `coneracer sim` runs. The driver sees the true pose and the true centreline (so the
loop exercises the world, not perception); its steering and acceleration pass through the same
`Command` the VCU applies on the bus.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from edge.planning.pure_pursuit import PurePursuit, PursuitParams
from edge.planning.racing_line import racing_line
from edge.profile import Profile
from hil.race import outcome
from hil.track import Track
from hil.vehicle import Command
from hil.world import World


class TruthDriver:
    """Pure pursuit on a racing line inside the ground-truth corridor (the baseline's truth twin)."""

    def __init__(self, track: Track, profile: Profile, params: PursuitParams | None = None):
        self.params = params or PursuitParams.for_profile(profile)
        g = track.geometry()
        # keep the body (plus a cone's radius and a tracking allowance) inside the cone lines
        margin = 0.5 * profile.vehicle.width_m + profile.track.cone_radius_m + 0.1 * profile.vehicle.wheelbase_m
        self.line = racing_line(g.centreline, g.width_left, g.width_right, margin_m=margin)
        self.pp = PurePursuit(self.line, self.params)

    def __call__(self, pose: np.ndarray, speed: float) -> tuple[float, float]:
        return self.pp.command(pose, speed)


@dataclass
class SimRun:
    """A `coneracer sim` drive: its result, car 0's path and the world."""
    result: dict
    path: np.ndarray  # (T, 4): t, x, y, speed of car 0
    world: World = field(repr=False)


def run_sim(track: Track, profile: Profile, laps: int = 2, seed: int = 0, model: str = "dynamic",
            stereo: bool = True, max_time_s: float | None = None, record: bool = True) -> SimRun:
    """Drive the laps with the ground-truth pure pursuit (no CAN, no SLAM)."""
    world = World(track, profile, n=1, laps=laps, seed=seed, model=model, stereo=stereo, max_time_s=max_time_s)
    driver = TruthDriver(track, profile)
    trace = []
    frames = 0
    t0 = time.perf_counter()
    while not world.done[0]:
        st = world.state
        steer, accel = driver(st.pose()[0], float(st.vx[0]))
        torque, brake = world.vehicle.accel_to_command(np.array([accel]), st.vx)
        out = world.step(Command(steer_rad=steer, torque_nm=torque, brake=brake))
        frames += len(out.detections)
        if record:
            trace.append((world.t, st.x[0], st.y[0], st.vx[0]))
    wall = time.perf_counter() - t0
    res = world.race.result(0)
    res.update(
        track=track.name,
        profile=profile.name,
        model=model,
        seed=seed,
        laps_target=laps,
        track_length_m=round(world.geometry.length_m, 2),
        sim_time_s=round(world.t, 3),
        sim_steps=world.steps,
        sim_steps_per_s=round(world.steps / max(wall, 1e-9), 1),
        x_realtime=round(world.t / max(wall, 1e-9), 1),
        detection_frames=frames,
        max_speed_mps=round(float(max((p[3] for p in trace), default=0.0)), 2),
    )
    res = outcome(res, laps, float(world.state.vx[0]), protocol=False)
    return SimRun(result=res, path=np.array(trace).reshape(-1, 4), world=world)
