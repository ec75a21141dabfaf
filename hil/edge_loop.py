"""The edge core and the virtual car in one deterministic loop, without a bus or zenoh in between.

The same events the daemon's adapters would deliver (VCU2AI frames, detection and IMU payloads,
10 ms ticks), handed to `edge.runtime.core.EdgeCore` directly, with the core's AI2VCU frames handed back
to the VCU. Same seed, same drive, bit for bit: the fault tests and quick experiments use it; the
demo and the closed-loop tests go through the real bus and zenoh (hil/demo.py).

`tamper(t, kind, payload)` sees every event before the core does (kind: "vcu2ai" with a
can.Message, "detections"/"imu" with bytes, "ai2vcu" with the list of frames) and returns what
to deliver: the same, a changed one, a list of several, or None to drop it.

SLAM in the closed loop: at every step from the car's first motion on, the pose the core would
drive on (`EdgeCore.current_pose`, SLAM advanced through the odometry received up to this step, in the
frame the car starts in: the pose the tick drove on) is compared with the truth in that frame; the result carries `slam_pose_rmse_m` and
`slam_pose_max_m` (position), `slam_heading_rmse_rad` (None where the car never moved).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from edge.can.ai_half import AS_DRIVING, AS_EMERGENCY, AS_FINISHED, AS_NAMES, MISSIONS
from edge.log.channels import CAN_RX, DETECTIONS, IMU, TICK, dispatch
from edge.runtime.core import CoreConfig, EdgeCore
from edge.sensors.imu import ImuSample
from hil.lockstep import GO_DELAY_S
from hil.race import outcome
from hil.vcu import Vcu
from hil.world import World


@dataclass
class EdgeRun:
    """A deterministic edge-core drive: its result, the core, world and VCU it ran, and the path."""
    result: dict
    core: EdgeCore
    world: World
    vcu: Vcu
    path: np.ndarray
    records: list = field(default_factory=list)


def _deliver(tamper, t, kind, item):
    if tamper is None:
        return [item]
    got = tamper(t, kind, item)
    if got is None:
        return []
    return got if isinstance(got, list) and kind != "ai2vcu" else [got]


def run_edge_direct(track, profile, policy, *, laps: int = 2, seed: int = 0, mission: str = "trackdrive",
                    max_time_s: float | None = None, core_cfg: CoreConfig | None = None, tamper=None,
                    res_at_s: float | None = None, stop_when=None, keep_records: bool = False, faults=None) -> EdgeRun:
    """`faults`: a FaultPlan whose world faults (sensors, actuators) act on the drive (CAN faults need
    the bus: hil/lockstep.py)."""
    world = World(track, profile, laps=laps, seed=seed, stereo=True, max_time_s=max_time_s, faults=faults)
    core = EdgeCore(profile, policy, core_cfg or CoreConfig(laps=laps, seed=seed))
    vcu = Vcu(profile)
    op = vcu.operator
    op.as_switch = op.ts_switch = op.ebs_armed = True
    op.mission = MISSIONS[mission]
    limit = world.race.max_time_s + 30.0
    wheels = world.read_wheels()
    trace, records = [], []
    pose_err: list[tuple[float, float]] = []  # (position, heading) error of the pose the core drives on
    moved = False
    x0, y0, th0 = (float(v) for v in world.state.pose()[0])  # SLAM's origin: where the car starts
    c0, s0 = np.cos(th0), np.sin(th0)
    while True:
        t = world.t
        out = vcu.tick(t, world.state, wheels["wheel_rpm"][0], wheels["wheel_pulses"][0])
        for m in out.frames:
            for mm in _deliver(tamper, t, "vcu2ai", m):
                dispatch(core, CAN_RX, t, mm)
        moved = moved or (core.ai.as_state == AS_DRIVING and abs(float(world.state.vx[0])) > 1e-3)
        o = dispatch(core, TICK, t)
        if moved and core.slam.t is not None:
            est = core.pose  # what the tick drove on: EdgeCore.current_pose at t
            x, y, th = world.state.pose()[0]
            dx, dy = x - x0, y - y0  # the truth in the start frame
            pose_err.append((float(np.hypot(est[0] - (c0 * dx + s0 * dy), est[1] - (-s0 * dx + c0 * dy))),
                             float((est[2] - (th - th0) + np.pi) % (2 * np.pi) - np.pi)))
        if keep_records:
            records.extend(o.records)
        frames = o.frames
        if tamper is not None:
            frames = tamper(t, "ai2vcu", frames) or []
        for m in frames:
            f = vcu.codec.decode(m)
            if f is not None:
                vcu.on_frame(f, t)
        if vcu.ready_since is not None and t >= vcu.ready_since + GO_DELAY_S:
            op.go = True
        if (res_at_s is not None and t >= res_at_s) or world.race.race.dnf[0]:
            op.res_pressed = True  # (race control stops a DNF with the remote emergency stop)
        if out.state == AS_FINISHED or (out.state == AS_EMERGENCY and world.state.vx[0] <= 0.0):
            break
        if t > limit or (stop_when is not None and stop_when(world, core, vcu)):
            break
        step = world.step(out.command)
        wheels = step.wheels
        tn = world.t
        if "yaw_rate_radps" in wheels:
            for p in _deliver(tamper, tn, "imu", ImuSample(tn, float(wheels["yaw_rate_radps"][0])).encode()):
                dispatch(core, IMU, tn, p)
        for _, frame in step.detections:
            for p in _deliver(tamper, tn, "detections", frame.encode()):
                core.wait_due()  # the world waits for a back-end solve this frame applies, not the core
                o = dispatch(core, DETECTIONS, tn, p)
                if keep_records:
                    records.extend(o.records)
        trace.append((tn, world.state.x[0], world.state.y[0], world.state.vx[0]))
    core.close()  # an end-of-drive solve still in flight: done here, not behind the next run's
    res = world.race.result(0)
    res.update(final_state=AS_NAMES[vcu.state], state_log=[list(e) for e in vcu.log], faults=sorted(vcu.faults),
               sim_time_s=round(world.t, 3), edge_fault=core.sup.fault, edge_faults=list(core.sup.faults),
               edge_laps=core.laps.laps, counters=core.count.as_dict(), **_pose_error_summary(pose_err))
    res = outcome(res, laps, float(world.state.vx[0]))
    return EdgeRun(res, core, world, vcu, np.array(trace).reshape(-1, 4), records)


def _pose_error_summary(pose_err: list[tuple[float, float]]) -> dict:
    if not pose_err:
        return {"slam_pose_rmse_m": None, "slam_pose_max_m": None, "slam_heading_rmse_rad": None}
    e = np.array(pose_err)
    return {"slam_pose_rmse_m": round(float(np.sqrt(np.mean(e[:, 0] ** 2))), 4),
            "slam_pose_max_m": round(float(e[:, 0].max()), 4),
            "slam_heading_rmse_rad": round(float(np.sqrt(np.mean(e[:, 1] ** 2))), 5)}
