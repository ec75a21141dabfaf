"""Re-injection of a logged drive onto a bus: `coneracer replay LOG --to-bus SPEC`.

The logged inputs go out again as the car first received them, so a bench edge daemon (or any
tool on the bus) can be exercised with a real drive: every `/can/rx` frame (the VCU2AI side) onto
the CAN bus, and every detection, IMU and e-stop payload published on its zenoh key (`car/<car>/...`)
byte for byte. With `realtime` each input goes out at its logged time offset (divided by `speed`);
without it, as fast as the bus takes them. The daemon's own outputs (`/can/tx`) are not sent: the
edge under test makes its own.
"""

from __future__ import annotations

import time
from pathlib import Path

from edge.errors import ConeracerError
from edge.log.channels import BY_NAME, CAN_RX, REINJECTED, doc_message
from edge.log.replay import read_log
from edge.runtime.canbus import open_bus
from edge.runtime.zenoh_io import Keys, make_config, open_session


def reinject(log: str | Path, can_spec: str, *, realtime: bool = True, speed: float = 1.0, car: str = "sim",
             zenoh_listen: list[str] | None = None, zenoh_connect: list[str] | None = None,
             start_s: float = 0.0, duration_s: float | None = None) -> dict:
    """Send a logged drive's inputs again: VCU2AI frames onto a CAN bus, detections, IMU and e-stop over zenoh."""
    if speed <= 0:
        raise ConeracerError(f"--speed {speed}: must be > 0")
    rr = read_log(log)
    todo = [(r.doc["t"], r.channel, r.doc) for r in rr.records if r.channel in REINJECTED]
    if not todo:
        raise ConeracerError(f"drive log {log}: no inputs to re-inject")
    t_log0 = todo[0][0] + start_s
    todo = [x for x in todo if x[0] >= t_log0 and (duration_s is None or x[0] < t_log0 + duration_s)]
    keys = Keys(car)
    key_of = {ch: keys.of(BY_NAME[ch].zenoh) for ch in REINJECTED if BY_NAME[ch].zenoh}
    session = None
    if any(ch != CAN_RX for _, ch, _ in todo) and (zenoh_listen or zenoh_connect):
        session = open_session(make_config(listen=zenoh_listen, connect=zenoh_connect))
    bus = open_bus(can_spec)
    sent = {"can": 0, "zenoh": 0, "skipped_zenoh": 0}
    late_max = 0.0
    wall0 = time.perf_counter()
    try:
        for t, ch, d in todo:
            if realtime:
                due = wall0 + (t - t_log0) / speed
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                else:
                    late_max = max(late_max, -wait)
            if ch == CAN_RX:
                msg = doc_message(d)
                try:
                    bus.send(msg)
                except Exception as e:  # a full queue or a bus-off: say where, do not go on silently
                    raise ConeracerError(f"--to-bus {can_spec}: send failed at log t={t:.3f} s ({e})") from None
                sent["can"] += 1
            elif session is not None:
                session.put(key_of[ch], d["payload"].encode())
                sent["zenoh"] += 1
            else:
                sent["skipped_zenoh"] += 1
    finally:
        bus.shutdown()
        if session is not None:
            session.close()
    wall = time.perf_counter() - wall0
    span = (todo[-1][0] - todo[0][0]) if todo else 0.0
    return {"log": str(log), "bus": can_spec, "can_frames": sent["can"], "zenoh_messages": sent["zenoh"],
            "zenoh_skipped": sent["skipped_zenoh"], "log_span_s": round(span, 3), "wall_s": round(wall, 3),
            "realtime": realtime, "speed": speed, "max_late_ms": round(late_max * 1e3, 3), "truncated": rr.truncated}
