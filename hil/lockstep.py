"""The HIL in lock-step: the world, the virtual VCU and an AI, talking ADS-DV over a real bus.

Every 10 ms of simulated time: the VCU sends its VCU2AI frames on the bus, the AI side reads
them, decides and answers with its AI2VCU frames, the VCU reads those, and only then does the
world advance (with the command the VCU applied from the previous answers). Nothing waits on the
wall clock, so a run is deterministic and as fast as the CPU allows.

The built-in AI (`--driver truth`) is `edge.can.ai_half.AiHalf` driven by pure pursuit on the
ground truth, so the whole protocol is exercised before the edge daemon exists. A scripted
operator selects the mission, switches AS/TS on, arms the EBS and gives GO 5 s after READY.

With an external AI and zenoh, the first period waits (up to 5 s) until the AI's subscriber is
matched, and each period's camera frames and IMU sample are published before its VCU frames; an
AI that takes them in that order (the edge daemon with `--clock vcu`) drives the same drive on
every run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import can
import numpy as np

from edge.can.ai_half import AS_DRIVING, AS_EMERGENCY, AS_FINISHED, AS_NAMES, MISSIONS, AiHalf, Request
from edge.can.codec import AI2VCU, Codec
from edge.errors import ConeracerError, HarnessError
from edge.planning.longitudinal import PROTOCOL_TRQ_MAX_NM
from edge.profile import Profile
from edge.runtime.zenoh_io import Keys, decode_estop, encode_clock, make_config
from edge.sensors.imu import ImuSample
from hil.bus import open_bus  # noqa: F401  (re-exported: hil.lockstep.open_bus)
from hil.faults import CanFaults, FaultPlan
from hil.race import outcome
from hil.sim import TruthDriver
from hil.track import Track
from hil.vcu import Vcu
from hil.world import World

GO_DELAY_S = 5.2  # after entering READY (the VCU needs >= 5 s)
LIVENESS_S = 30.0  # lock-step: an external AI silent this long (wall time) ends the run as a harness error
REALTIME_SLIP_S = 0.02  # a real-time HIL this far behind the wall clock slips instead of catching up
ZENOH_MATCH_TIMEOUT_S = 5.0  # an external AI's zenoh subscriber must show up within this (else go on)


class TruthAi:
    """The AI half driven by ground-truth pure pursuit: the HIL's built-in test driver."""

    def __init__(self, track: Track, profile: Profile, world: World):
        self.world = world
        self.profile = profile
        self.ai = AiHalf(Codec())
        self.driver = TruthDriver(track, profile)
        self.protocol_nm_per_nm = PROTOCOL_TRQ_MAX_NM / profile.drive.max_axle_torque_nm
        self.alive = True

    def step(self, t: float) -> Request:
        w = self.world
        st = w.state
        if w.race.race.finished[0]:  # a DNF is not a finish: race control's RES stops the car
            return Request(brake_pct=60.0, mission_done=True, lap_counter=int(w.race.race.laps[0]))
        vx = float(st.vx[0])
        steer, accel = self.driver((st.x[0], st.y[0], st.yaw[0]), vx)
        torque, brake = w.vehicle.accel_to_command_one(accel, vx)
        share = self.profile.drive.front_torque_share
        total = torque * self.protocol_nm_per_nm / (2.0 if 0.0 < share < 1.0 else 1.0)
        return Request(steer_rad=steer, torque_front_nm=total if share > 0 else 0.0,
                       torque_rear_nm=total if share < 1 else 0.0, brake_pct=brake * 100.0,
                       lap_counter=int(w.race.race.laps[0]), speed_actual_mps=float(st.vx[0]))


def _drain(bus: can.BusABC, vcu: Vcu, t: float) -> int:
    """Feed the VCU what is on the bus now, no waiting (the built-in AI has answered already)."""
    n = 0
    decode, on_frame = vcu.codec.decode, vcu.on_frame
    while (m := bus.recv(timeout=0.0)) is not None:
        n += 1
        if (f := decode(m)) is not None:
            on_frame(f, t)
    return n


def _await_answer(bus: can.BusABC, codec: Codec, t: float, liveness_s: float, alive=None) -> list[can.Message]:
    """Lock-step with an external AI: wait for its whole answer to this period (every AI2VCU message
    once), as long as it takes. Wall time never makes a period pass unanswered; past `liveness_s`
    without an answer, or once `alive()` says the AI is gone, the run ends as a HarnessError."""
    got: list[can.Message] = []
    seen: set[str] = set()
    deadline = time.monotonic() + liveness_s
    while len(seen) < len(AI2VCU):
        m = bus.recv(timeout=min(max(deadline - time.monotonic(), 0.0), 0.5))
        if m is None:
            if alive is not None and not alive():
                raise HarnessError(f"the AI process ended without answering period t={t:.2f} s")
            if time.monotonic() >= deadline:
                raise HarnessError(f"the AI did not answer period t={t:.2f} s within {liveness_s:g} s of wall time "
                                   f"(the lock-step liveness limit, --liveness; got {sorted(seen) or 'nothing'})")
            continue
        got.append(m)
        f = codec.decode(m)
        if f is not None:
            seen.add(f.name)
    return got


class ZenohLink:
    """The HIL's zenoh side: publishes detections, listens for a remote e-stop (peer, loopback)."""

    def __init__(self, listen: str, car: str):
        import threading

        import zenoh

        self.keys = Keys(car)
        self.session = zenoh.open(make_config(listen=[listen]))
        self.pub = self.session.declare_publisher(self.keys.cones)
        self.estop = threading.Event()
        self.published = 0
        self.bad_estop = 0

        def on_estop(sample) -> None:
            try:
                if decode_estop(sample.payload.to_bytes()):
                    self.estop.set()
            except ConeracerError:
                self.bad_estop += 1  # counted and dropped, never fatal

        self.sub = self.session.declare_subscriber(self.keys.estop, on_estop)

        self.imu_pub = self.session.declare_publisher(self.keys.imu)
        self.imu_published = 0
        self.clock_pub = self.session.declare_publisher(self.keys.clock)

    def wait_matched(self, timeout_s: float) -> bool:
        """Wait (bounded) until a subscriber takes both the detections and the IMU: samples put
        before the route to the AI is up are lost, and in lock-step which ones would depend on
        the wall clock."""
        deadline = time.monotonic() + timeout_s
        while not (self.pub.matching_status.matching and self.imu_pub.matching_status.matching
                   and self.clock_pub.matching_status.matching):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    def publish(self, frame) -> None:
        self.pub.put(frame.encode())
        self.published += 1

    def publish_imu(self, t: float, wheels: dict) -> None:
        if "yaw_rate_radps" in wheels:
            self.imu_pub.put(ImuSample(t, float(wheels["yaw_rate_radps"][0])).encode())
            self.imu_published += 1

    def publish_clock(self, period: int, t: float) -> None:
        """Lock-step: this period's sensor data and VCU frames are all out; an AI on the sim clock answers now."""
        self.clock_pub.put(encode_clock(period, t))

    def stats(self) -> dict:
        return {"detections_published": self.published, "imu_published": self.imu_published, "estop_received": self.estop.is_set(),
                "bad_estop_payloads": self.bad_estop, "cones_key": self.keys.cones, "estop_key": self.keys.estop}

    def close(self) -> None:
        self.session.close()


@dataclass
class HilResult:
    """A lock-step HIL drive: its result, the path and the world."""
    result: dict
    path: np.ndarray
    world: World


def run_lockstep(track: Track, profile: Profile, *, can_spec: str = "virtual:coneracer-hil", laps: int = 2,
                 mission: str = "trackdrive", seed: int = 0, max_time_s: float | None = None,
                 res_at_s: float | None = None, ai_stop_at_s: float | None = None, stereo: bool = False,
                 faults: FaultPlan | None = None, zenoh_listen: str | None = None, car: str = "sim",
                 driver: str = "truth", clock: str = "lockstep", liveness_s: float = LIVENESS_S,
                 on_ready=None, ai_alive=None, path_every: int = 1) -> HilResult:
    """Run a mission. `driver`: `truth` (the built-in AI, in this process) or `external` (an AI
    process on the bus, e.g. the edge daemon or `coneracer hil ai`). `clock`: `lockstep` (the world
    waits for the AI's answer each period as long as it takes: an AI silent for `liveness_s` of wall
    time, or one `ai_alive()` reports gone, ends the run as a HarnessError, never as a protocol
    event) or `realtime` (10 ms periods on the wall clock: an AI that does not answer in time is
    missing, as on the car). CAN faults in the AI2VCU direction act on the external AI's frames
    between the bus and the VCU. `path_every`: keep every n-th step of the driven path (a long
    soak keeps its memory flat)."""
    if mission not in MISSIONS:
        raise ConeracerError(f"unknown mission {mission!r}: use one of {', '.join(MISSIONS)}")
    if driver not in ("truth", "external") or clock not in ("lockstep", "realtime"):
        raise ConeracerError(f"driver must be truth or external, clock lockstep or realtime (got {driver}, {clock})")
    plan = faults or FaultPlan()
    world = World(track, profile, n=1, laps=laps, seed=seed, stereo=stereo or zenoh_listen is not None,
                  max_time_s=max_time_s, faults=plan)
    link = ZenohLink(zenoh_listen, car) if zenoh_listen else None
    can_faults = CanFaults(plan, np.random.default_rng([seed, 0xCA4]))
    vcu = Vcu(profile)
    ai = TruthAi(track, profile, world) if driver == "truth" else None
    vcu_bus = open_bus(can_spec)
    ai_bus = open_bus(can_spec) if ai is not None else None
    if on_ready is not None:
        on_ready()  # the bus and zenoh are up: an AI in this process may connect now
    matched = None
    if link is not None and driver == "external":
        matched = link.wait_matched(ZENOH_MATCH_TIMEOUT_S)  # the AI's subscriber, before the first period
    op = vcu.operator
    op.as_switch = op.ts_switch = op.ebs_armed = True
    op.mission = MISSIONS[mission]
    limit = world.race.max_time_s + 30.0
    sent = received = 0
    trace = []
    t0 = time.perf_counter()
    wall0 = time.monotonic()
    last_wheels = None
    slips = 0
    period = 0
    dnf_at = None  # when race control declared the DNF (it then presses the RES)
    status_id = vcu.codec.frame_id("VCU2AI_Status")
    try:
        while True:
            t = world.t
            if clock == "realtime":
                delay = wall0 + t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -REALTIME_SLIP_S:
                    # behind the wall clock (a stall): slip, never burst periods to catch up, which
                    # would starve a real-time AI of the time the protocol gives it to answer
                    wall0 -= delay
                    slips += 1
            wheels = last_wheels if last_wheels is not None else world.read_wheels()
            out = vcu.tick(t, world.state, wheels["wheel_rpm"][0], wheels["wheel_pulses"][0])
            passed = can_faults.pass_frames(t, "vcu2ai", out.frames)
            for m in passed:
                vcu_bus.send(m)
                sent += 1
            if ai is not None:
                # the built-in AI: read, decide, answer (unless it has been stopped)
                while (m := ai_bus.recv(timeout=0.0)) is not None:
                    received += 1
                    if ai.alive and (f := ai.ai.codec.decode(m)) is not None:
                        ai.ai.on_frame(f, t)
                if ai_stop_at_s is not None and t >= ai_stop_at_s:
                    ai.alive = False
                answer = []
                if ai.alive:
                    ai.ai.set_request(ai.step(t))
                    answer = ai.ai.tick(t)
                    stuck = can_faults.stuck_handshake(t)
                    if stuck is not None:
                        codec = ai.ai.codec
                        answer = [codec.encode("AI2VCU_Status", {**codec.decode(m).values, "handshake": stuck}, t)
                                  if m.arbitration_id == codec.frame_id("AI2VCU_Status") else m for m in answer]
                for m in can_faults.pass_frames(t, "ai2vcu", answer):
                    ai_bus.send(m)
                    sent += 1
                received += _drain(vcu_bus, vcu, t)
            else:
                if link is not None:
                    link.publish_clock(period, t)  # the period's inputs are all out: an AI on the sim clock answers
                # lock-step: wait for the answer, unless a fault kept this period's status (which a
                # frame-clocked AI answers) from it; an AI on the sim clock answers every period
                if clock == "lockstep" and (link is not None or status_id in {m.arbitration_id for m in passed}):
                    answer = _await_answer(vcu_bus, vcu.codec, t, liveness_s, ai_alive)
                else:
                    answer = []
                    while (m := vcu_bus.recv(timeout=0.0)) is not None:
                        answer.append(m)
                received += len(answer)
                stuck = can_faults.stuck_handshake(t)
                for m in can_faults.pass_frames(t, "ai2vcu", answer):
                    f = vcu.codec.decode(m)
                    if f is not None:
                        if stuck is not None and f.name == "AI2VCU_Status":
                            f.values["handshake"] = stuck  # the AI's echo frozen (the frame's own copy of its values)
                        vcu.on_frame(f, t)
            period += 1
            # the operator: GO once READY has lasted long enough; the remote e-stop if asked
            if vcu.ready_since is not None and t >= vcu.ready_since + GO_DELAY_S:
                op.go = True
            if (res_at_s is not None and t >= res_at_s) or (link is not None and link.estop.is_set()):
                op.res_pressed = True
            if world.race.race.dnf[0]:
                op.res_pressed = True  # race control stops a DNF with the remote emergency stop
            if out.state in (AS_FINISHED,) or (out.state == AS_EMERGENCY and world.state.vx[0] <= 0.0):
                break
            if t > limit:
                break
            step = world.step(out.command)
            last_wheels = step.wheels
            if link is not None:
                for _, frame in step.detections:
                    link.publish(frame)
                link.publish_imu(world.t, step.wheels)  # last: an AI in lock-step waits for it
            if period % path_every == 0:
                trace.append((world.t, world.state.x[0], world.state.y[0], world.state.vx[0]))
            if dnf_at is None and world.race.race.dnf[0]:
                dnf_at = round(world.t, 3)
    finally:
        vcu_bus.shutdown()
        if ai_bus is not None:
            ai_bus.shutdown()
        if link is not None:
            link.close()
    wall = time.perf_counter() - t0
    res = world.race.result(0)
    res.update(
        track=track.name, profile=profile.name, mission=mission, can=can_spec, laps_target=laps,
        dnf_at_s=dnf_at,
        final_state=AS_NAMES[vcu.state], state_log=[list(e) for e in vcu.log], faults=sorted(vcu.faults),
        sim_time_s=round(world.t, 3), x_realtime=round(world.t / max(wall, 1e-9), 1),
        frames_sent=sent, frames_received=received,
        codec_vcu=vcu.codec.stats.as_dict(), codec_ai=ai.ai.codec.stats.as_dict() if ai is not None else None,
        driver=driver, clock=clock, realtime_slips=slips,
        reached_driving=any(AS_NAMES[AS_DRIVING] in s for _, s in vcu.log),
        injected=plan.describe(), injected_counts=can_faults.counts,
        zenoh={**link.stats(), "subscriber_matched": matched} if link is not None else None,
    )
    res = outcome(res, laps, float(world.state.vx[0]))
    return HilResult(result=res, path=np.array(trace).reshape(-1, 4), world=world)
