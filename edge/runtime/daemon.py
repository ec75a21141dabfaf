"""The edge daemon: the core between its adapters (python-can, zenoh, the clock, the drive log).

`EdgeDaemon(config).run()` opens the bus and a zenoh session (peer, loopback, multicast scouting
off), loads the policy (refusing a model that does not fit), warms it up, tells systemd READY=1,
and loops:

- CAN frames from the bus and zenoh samples (detections, IMU, e-stop; queued by one zenoh
  subscriber, so in publication order) are stamped with the clock and handed to the core in
  arrival order;
- every 10 ms the core ticks and its AI2VCU frames go on the bus; telemetry (pose, action and
  health at 10 Hz, the map at 1 Hz) goes out over zenoh; everything in and out goes to the drive log;
- WATCHDOG=1 goes to systemd only while the loop is healthy (ticking on time, no fault latched);
- a tick that comes later than 50 ms after its due time is reported to the core as an overrun.

Clocks: `wall` (time.monotonic(), the car and a real-time HIL; SLAM's back-end result is applied
when the worker is done, reported as a logged `/slam/ready` input) or `vcu` (lock-step with a HIL:
a period is closed by the HIL's `car/<name>/sim/clock` message, or without zenoh by the VCU's
burst of frames; see `_run_lockstep`), so the daemon keeps pace with a simulation that runs
faster than real time and a drive does not depend on machine load.

On any exception inside the loop the daemon sends safe frames (zero torque, brake, steering held)
for as long as it can before it exits, never leaving the last command standing.
"""

from __future__ import annotations

import gc
import json
import queue
import threading
import time
from dataclasses import dataclass

import can

from edge import __version__
from edge.can.ai_half import PERIOD_S
from edge.log.channels import (
    CAN_RX,
    CAN_TX,
    CLOCK,
    DETECTIONS,
    ESTOP,
    LATENCY,
    OVERRUN,
    SLAM_READY,
    SUBSCRIBED,
    TELEMETRY,
    TICK,
    can_doc,
    dispatch,
)
from edge.log.drivelog import DriveLog
from edge.planning.envelope import parse_setting
from edge.policy.runner import load_policy, model_info
from edge.profile import load_profile
from edge.runtime.canbus import open_bus
from edge.runtime.config import EdgeConfig
from edge.runtime.core import CoreConfig, EdgeCore
from edge.runtime.memory import prefault_heap, slam_bytes
from edge.runtime.sdnotify import Notifier
from edge.runtime.zenoh_io import Keys, decode_clock, make_config
from edge.sensors.payload import PayloadError

# the core's records published over zenoh: record channel (no leading slash) -> zenoh key (edge/log/channels.py)
TELEMETRY_CHANNELS = {name.lstrip("/"): key for name, key in TELEMETRY.items()}
OVERRUN_S = 0.05


@dataclass
class DaemonResult:
    """How a daemon run ended: ticks, frames sent, the log and the last health."""
    ticks: int
    frames_sent: int
    log: str | None
    health: dict


class EdgeDaemon:
    """The car's process: the core between its CAN bus, zenoh session, drive log and sd_notify."""

    def __init__(self, config: EdgeConfig, can_spec: str | None = None, bus: can.BusABC | None = None,
                 notifier: Notifier | None = None, log_name: str | None = None):
        self._closed = False
        self.cfg = config
        self.profile = load_profile(config.profile)
        # refuses a mismatch, warms up; the envelope setting is in the log's config, so replay applies it too
        self.policy = load_policy(config.policy, self.profile, config.model, parse_setting(config.envelope),
                                  sha256=config.model_sha256, budget_ms=config.budget_ms)
        # on the wall clock the back end's solve is applied at the first frame after it is ready (the car's
        # step never waits on it); in lock-step at its fixed frame, the world waiting for it
        slam = {**config.slam, "smooth_apply": "ready" if config.clock == "wall" else "frames"}
        self.core = EdgeCore(self.profile, self.policy, CoreConfig(laps=config.laps, particles=config.particles,
                                                                   seed=config.seed, slam=slam))
        c = config.can
        self.bus = bus or open_bus(can_spec, interface=c.interface, channel=c.channel, bitrate=c.bitrate)
        self.keys = Keys(config.zenoh.car)
        self.inbox: queue.Queue = queue.Queue()
        self.session = None
        self.ground = None  # the ground station's TLS session (edge/runtime/ground.py), if configured
        self.pubs: dict = {}
        self.latest_action: dict | None = None  # not yet published over zenoh
        self.notifier = notifier or Notifier()
        self.stop_event = threading.Event()
        self.frames_sent = 0
        self.vcu_periods = 0
        self.bad_clock = 0  # malformed lock-step clock messages (counted, dropped)
        self.log = None
        if config.log_dir:
            meta = {"config": config.as_dict(), "profile": self.profile.name, **model_info(self.policy),
                    "seed": config.seed, "coneracer": __version__, "core": self.core.cfg.as_dict()}
            tr = self.profile.track
            self.log = DriveLog(config.log_dir, meta, segment_s=config.segment_s, name=log_name,
                                cone_size_m=(2.0 * tr.cone_radius_m, tr.cone_height_m))
        self.ready = False
        # the memory SLAM's map may need at its cap, touched now, not in a step (edge/runtime/memory.py)
        sc = self.core.slam.cfg
        want = slam_bytes(sc.particles, sc.max_landmarks) if config.prefault_mb is None else config.prefault_mb << 20
        self.prefaulted_mb = round(want / 2**20) if prefault_heap(want) else 0
        self.warm_up()
        # what start-up made (modules, the model, the warm-up's garbage) out of the collector's way:
        # a full collection over it in the loop is a pause of tens of ms (bench/fuzz.py saw 78 ms)
        gc.collect()
        gc.freeze()
        self._open_zenoh()  # before run(): opening a session takes a while, the loop must not wait on it

    def warm_up(self, ticks: int = 30) -> None:
        """Run a scratch core through a few driving periods with synthetic detections so that every
        first-call cost (OpenCV, numpy, onnxruntime, the planner) is paid before READY=1, not in
        the first 100 ms of a mission, where a stall is AI_COMMS_LOST."""
        import numpy as np

        from edge.can.ai_half import AS_DRIVING
        from edge.sensors.detections import DetectionFrame

        scratch = EdgeCore(self.profile, self.policy, CoreConfig(laps=1, particles=self.core.cfg.particles, seed=0))
        c = scratch.codec
        w, h = self.profile.stereo.image_size
        k = np.arange(12)
        u = w / 2 + (k - 6) * w / 20
        disp = 20.0 + 5.0 * (k % 4)
        frame = DetectionFrame(0, 0.0, (w, h), u, np.full(12, 0.6 * h), u - disp, np.full(12, 0.6 * h),
                               (k % 2).astype(np.int8), np.ones(12))
        for i in range(ticks):
            t = i * PERIOD_S
            scratch.on_can(t, c.encode("VCU2AI_Status", {"handshake": i % 2, "as_state": AS_DRIVING, "ami_state": 4}, t))
            scratch.on_can(t, c.encode("VCU2AI_Speeds", {"rl_wheel_speed_rpm": 100.0, "rr_wheel_speed_rpm": 100.0}, t))
            if i % 3 == 0:
                frame.stamp_s = t
                scratch.on_detections(t, frame.encode())
            scratch.tick(t)
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    # -- zenoh ------------------------------------------------------------------------------
    def _open_zenoh(self) -> None:
        z = self.cfg.zenoh
        if self.cfg.ground.listen is not None:
            from edge.runtime.ground import GroundLink

            # its e-stop is an input like the local one: through the inbox, into the drive log
            self.ground = GroundLink(self.cfg.ground, self.keys, TELEMETRY_CHANNELS,
                                     lambda payload: self.inbox.put((ESTOP, payload)))
        if not z.connect and not z.listen:
            return
        import zenoh

        self.session = zenoh.open(make_config(listen=list(z.listen), connect=list(z.connect)))
        # One subscriber for every input key, not one per key: zenoh runs each subscriber's callback
        # on its own, so samples on two keys (a camera frame, then the IMU sample after it) can reach
        # the inbox swapped; through one callback they arrive in the order they were published.
        channels = {self.keys.of(key): name for key, name in SUBSCRIBED.items()}

        def on_sample(sample) -> None:
            ch = channels.get(str(sample.key_expr))
            if ch is not None:  # anything else under the car's prefix (our own telemetry) is not an input
                self.inbox.put((ch, sample.payload.to_bytes()))

        self.session.declare_subscriber(f"car/{self.keys.car}/**", on_sample)
        for ch, key in TELEMETRY_CHANNELS.items():
            self.pubs[ch] = self.session.declare_publisher(self.keys.of(key))

    # -- the loop ---------------------------------------------------------------------------
    def _now(self) -> float:
        if self.cfg.clock == "vcu":
            return max(self.vcu_periods - 1, 0) * PERIOD_S
        return time.monotonic()

    def _emit(self, out, t: float) -> None:
        for m in out.frames:
            try:
                self.bus.send(m)
                self.frames_sent += 1
            except can.CanError:
                pass  # a full TX queue drops this period's frame; the next period sends again
            if self.log:
                self.log.write(CAN_TX, can_doc(t, m), t)
        for ch, doc in out.records:
            if self.log:
                self.log.write("/" + ch, doc, t)
            if ch == "control/action":  # 100 Hz in the log; over zenoh the latest one goes with each pose (10 Hz)
                self.latest_action = doc
                continue
            self._publish(ch, doc)
            if ch == "state/pose" and self.latest_action is not None:
                self._publish("control/action", self.latest_action)
                self.latest_action = None

    def _publish(self, ch: str, doc: dict) -> None:
        pub = self.pubs.get(ch)
        if pub is None and self.ground is None:
            return
        payload = json.dumps(doc, separators=(",", ":")).encode()
        if pub is not None:
            pub.put(payload)
        if self.ground is not None:
            self.ground.publish(ch, payload)

    def _input(self, channel: str, doc: dict, t: float) -> None:
        if self.log:
            self.log.write(channel, doc, t)

    def _drain_zenoh(self) -> None:
        while True:
            try:
                self._handle(*self.inbox.get_nowait())
            except queue.Empty:
                return

    def _timed(self, what: str, channel: str, t: float, item=None):
        """Hand one input to the core (`dispatch`) and log its compute time (`/loop/latency`, for the drive report)."""
        t0 = time.perf_counter()
        out = dispatch(self.core, channel, t, item)
        if self.log:
            self.log.write(LATENCY, {"t": t, "what": what, "ms": round((time.perf_counter() - t0) * 1e3, 4)}, t)
        return out

    def _handle(self, channel: str, payload: bytes) -> None:
        if channel == CLOCK:
            return  # a lock-step HIL's clock, taken by _run_lockstep only
        t = self._now()
        if self.cfg.clock == "vcu" and channel == DETECTIONS:
            self.core.wait_due()  # lock-step: the world waits for a back-end solve this frame applies
        self._input(channel, {"t": t, "payload": payload.decode("utf-8", "replace")}, t)
        what = "detections" if channel == DETECTIONS else channel.rsplit("/", 1)[-1]
        self._emit(self._timed(what, channel, t, payload), t)

    def _can(self, t: float, msg: can.Message) -> None:
        self._input(CAN_RX, can_doc(t, msg), t)
        self._emit(dispatch(self.core, CAN_RX, t, msg), t)

    def _tick(self, t: float) -> None:
        self._input(TICK, {"t": t}, t)
        self._emit(self._timed("tick", TICK, t), t)

    def _report_slam(self, t: float) -> None:
        """Wall clock: a back-end solve that has finished is an input like any other (logged, so replay
        applies it at the same frame); the core applies it at its next detection frame, never waiting."""
        job = self.core.slam_ready()
        if job is not None:
            self._input(SLAM_READY, {"t": t, "job": job}, t)
            self._emit(dispatch(self.core, SLAM_READY, t, job), t)

    def run(self, duration_s: float | None = None, until=None) -> DaemonResult:
        """Loop until stopped (`stop()`, `until()` true, or `duration_s` of wall time)."""
        self.ready = True
        self.notifier.notify("READY=1")
        self.notifier.notify(f"STATUS=policy {self.policy.name}, profile {self.profile.name}")
        wall0 = time.monotonic()

        def stopped() -> bool:
            return (self.stop_event.is_set() or (duration_s is not None and time.monotonic() - wall0 > duration_s)
                    or (until is not None and until()))

        try:
            (self._run_lockstep if self.cfg.clock == "vcu" else self._run_wall)(stopped)
        except Exception:
            self._safe_frames()
            raise
        finally:
            self.close()
        return DaemonResult(self.core.count.ticks, self.frames_sent, str(self.log.dir) if self.log else None,
                            self.core.health(self._now()))

    def _watchdog(self, healthy: bool) -> None:
        if self._wd is not None and time.monotonic() >= self._next_wd:
            self._next_wd = time.monotonic() + self._wd
            if healthy and self.core.fault is None:
                self.notifier.notify("WATCHDOG=1")

    def _run_wall(self, stopped) -> None:
        """The car: a tick every 10 ms of time.monotonic(); inputs stamped as they arrive."""
        self._wd, self._next_wd = Notifier.watchdog_interval(), time.monotonic()
        next_tick = time.monotonic()
        late = 0.0
        while not stopped():
            msg = self.bus.recv(timeout=max(0.0, min(next_tick - time.monotonic(), 0.002)))
            self._drain_zenoh()
            if msg is not None:
                self._can(self._now(), msg)
            now = time.monotonic()
            self._report_slam(now)
            if now >= next_tick:
                late = now - next_tick
                if late > OVERRUN_S:
                    self._input(OVERRUN, {"t": now, "seconds": round(late, 4)}, now)
                    self._emit(dispatch(self.core, OVERRUN, now, late), now)
                    next_tick = now
                self._tick(now)
                next_tick += PERIOD_S
            self._watchdog(late <= OVERRUN_S)

    def _run_lockstep(self, stopped) -> None:
        """Lock-step with a HIL: time is the VCU's period count, never the wall clock. With zenoh the
        HIL's clock message (`car/<name>/sim/clock`, after each period's sensor data and VCU frames)
        closes a period: the zenoh inputs before it, then the CAN frames on the bus, then the tick,
        all stamped with that period, the same on every run at any machine load (a HIL on zenoh
        must send them: nothing here waits on the wall clock to guess otherwise). Without zenoh a
        period is the VCU's burst of frames: a VCU2AI_Status opens it (a byte-identical copy of the
        period's status does not: a duplicated frame), VCU2AI_Wheel_counts (or the next status)
        closes it."""
        self._wd, self._next_wd = Notifier.watchdog_interval(), time.monotonic()
        status_id = self.core.codec.frame_id("VCU2AI_Status")
        last_id = self.core.codec.frame_id("VCU2AI_Wheel_counts")
        sim_clock = self.session is not None
        waiting: list = []  # zenoh inputs of the period its clock message has not closed yet
        ticked = 0
        status_data = None  # this period's VCU2AI_Status bytes, until it ticks
        while not stopped():
            self._watchdog(True)
            if sim_clock:
                try:
                    ch, payload = self.inbox.get(timeout=0.05)
                except queue.Empty:
                    continue
                if ch != CLOCK:
                    waiting.append((ch, payload))
                    continue
                try:
                    k = decode_clock(payload)
                except PayloadError:
                    self.bad_clock += 1
                    continue
                self.vcu_periods = k + 1
                t = self._now()
                for item in waiting:
                    self._handle(*item)
                waiting.clear()
                while (msg := self.bus.recv(timeout=0.0)) is not None:
                    self._can(t, msg)
                self._tick(t)
                continue
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                continue
            if msg.arbitration_id == status_id and not (ticked < self.vcu_periods and bytes(msg.data) == status_data):
                if ticked < self.vcu_periods:
                    self._tick(self._now())
                    ticked = self.vcu_periods
                self.vcu_periods += 1
                status_data = bytes(msg.data)
            self._can(self._now(), msg)
            if msg.arbitration_id == last_id and ticked < self.vcu_periods:
                self._drain_zenoh()
                self._tick(self._now())
                ticked = self.vcu_periods

    def _safe_frames(self, periods: int = 20) -> None:
        """After a crash in the loop: brake, zero torque, steering held, for a few periods."""
        try:
            self.core.on_exception(self._now())
            for _ in range(periods):
                for m in self.core.tick(self._now()).frames:
                    self.bus.send(m)
                time.sleep(PERIOD_S)
        except Exception:  # noqa: BLE001 - the bus itself may be what failed
            pass

    def stop(self) -> None:
        """Ask the loop to end (signal-safe)."""
        self.stop_event.set()

    def __enter__(self) -> "EdgeDaemon":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop: finish SLAM's solve, close the log, zenoh and the bus. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self.notifier.notify("STOPPING=1")
        try:
            self.core.close()  # the end-of-drive solve, if still in flight: not left to the next run
        except Exception:  # noqa: BLE001 - a failed solve is refused when applied; nothing to save here
            pass
        if self.log:
            self.log.close()
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.ground is not None:
            self.ground.close()
            self.ground = None
        try:
            self.bus.shutdown()
        except Exception:  # noqa: BLE001
            pass

