"""Adversarial inputs for the car's handlers: what an attacker or a broken sensor could send.

`payloads(rng, n)` yields (handler, bytes): mutations of valid detection, IMU and e-stop
messages (bit flips, cuts, splices, fields replaced by extreme values: 1e308, 10^400, integers of
thousands of digits, NaN, booleans for numbers, deep nesting, huge arrays) and random bytes, each
aimed at one of `on_detections`, `on_imu`, `on_estop`. `can_frames(rng, n)` yields python-can
messages with random and near-valid identifiers, lengths and bytes, valid VCU2AI layouts with
extreme signal values among them.

`hammer(core, ...)` sends them into an `EdgeCore` between valid driving periods, ticks it, and
returns what a fuzz run reports: how many escaped the handlers (raised), how many outputs broke
the safety limits (steering past its maximum, torque with brake, non-finite values), and the
slowest handler call (its CPU time, the handler's own work, and its wall time, which a shared
machine's preemption adds to). `bench/fuzz.py` and `tests/test_fuzz.py` run it.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, field

import can
import numpy as np

from edge.can.ai_half import AS_DRIVING
from edge.sensors.detections import DetectionFrame
from edge.sensors.imu import ImuSample

HANDLERS = ("on_detections", "on_imu", "on_estop")
EXTREMES = [1e308, -1e308, 1e-308, 0, -1, 2**63, -(2**63), 10**30, True, False, None, "", "x" * 50, [], {},
            [1] * 5, {"a": 1}, 0.5]
RAW_ATTACKS = [
    b"[" * 100000 + b"]" * 100000,
    b"{\"a\":" * 5000 + b"1" + b"}" * 5000,
    b"1" + b"0" * 5000,
    b"1e400",
    b"-1e400",
    b"NaN",
    b"Infinity",
    b"[1e308, 1e308]",
    b"\xff\xfe\x00",
    b"",
    b"null",
    b"\"" + b"a" * 70000 + b"\"",
]


def _valid_detection(rng: np.random.Generator, size=(640, 480), n: int | None = None) -> dict:
    n = int(rng.integers(0, 20)) if n is None else n
    w, h = size
    u = rng.uniform(0, w, n)
    frame = DetectionFrame(int(rng.integers(0, 1000)), float(rng.uniform(0, 100)), size, u, rng.uniform(h / 2, h, n),
                           u - rng.uniform(1, 60, n), rng.uniform(h / 2, h, n), rng.integers(0, 4, n).astype(np.int8),
                           rng.uniform(0, 1, n))
    return json.loads(frame.encode())


def _valid_imu(rng) -> dict:
    return json.loads(ImuSample(float(rng.uniform(0, 100)), float(rng.normal(0, 0.5)), float(rng.normal()),
                                float(rng.normal())).encode())


def _valid_estop(rng) -> dict:
    return {"schema": "coneracer/estop", "version": 1, "pressed": bool(rng.integers(0, 2)), "source": "fuzz"}


def _mutate_doc(rng, doc):
    """Replace one value somewhere in the document by an extreme, or nest it deep, or blow it up."""
    path, node = [], doc
    while isinstance(node, (dict, list)) and node and rng.random() < 0.7:
        key = list(node)[int(rng.integers(0, len(node)))] if isinstance(node, dict) else int(rng.integers(0, len(node)))
        path.append((node, key))
        node = node[key]
    if not path:
        return copy.deepcopy(EXTREMES[int(rng.integers(0, len(EXTREMES)))])
    parent, key = path[-1]
    r = rng.random()
    if r < 0.6:
        parent[key] = copy.deepcopy(EXTREMES[int(rng.integers(0, len(EXTREMES)))])
    elif r < 0.75:
        v = parent[key]
        for _ in range(int(rng.integers(2, 60))):
            v = [v]
        parent[key] = v
    elif r < 0.9 and isinstance(parent[key], list):
        parent[key] = parent[key] * int(rng.integers(50, 5000))
    elif isinstance(parent, dict):
        del parent[key]
    return doc


def _text_with(rng, doc) -> bytes:
    s = json.dumps(doc, separators=(",", ":"))
    r = rng.random()
    if r < 0.3 and s:
        # a huge number spliced in as text (json.dumps cannot write one)
        i = int(rng.integers(0, len(s)))
        s = s[:i] + rng.choice(["1e400", "9" * 5000, "-1e999", "1" * 4400, "NaN", "Infinity"]) + s[i:]
    b = bytearray(s.encode())
    if r > 0.8 and b:
        for _ in range(int(rng.integers(1, 8))):
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
    elif 0.6 < r <= 0.8 and b:
        b = b[: int(rng.integers(0, len(b)))]
    return bytes(b)


def payloads(rng: np.random.Generator, n: int, image_size=(640, 480)):
    """n (handler, payload) pairs, every kind of damage, each handler aimed at now and then by another's message."""
    makers = (lambda: _valid_detection(rng, image_size), lambda: _valid_imu(rng), lambda: _valid_estop(rng))
    for i in range(n):
        k = int(rng.integers(0, 3))
        handler = HANDLERS[k] if rng.random() < 0.9 else HANDLERS[int(rng.integers(0, 3))]
        r = rng.random()
        if r < 0.02:
            yield handler, RAW_ATTACKS[int(rng.integers(0, len(RAW_ATTACKS)))]
        elif r < 0.1:
            yield handler, rng.bytes(int(rng.integers(0, 300)))
        elif r < 0.15:
            yield handler, json.dumps(makers[k]()).encode()  # a valid message
        else:
            doc = makers[k]()
            for _ in range(int(rng.integers(1, 4))):
                doc = _mutate_doc(rng, doc)
            yield handler, _text_with(rng, doc)


def can_frames(rng: np.random.Generator, n: int, codec):
    """n CAN messages: random ids and bytes, valid VCU2AI ids with random bytes and lengths, extended ids,
    remote and error frames."""
    vcu_ids = [m.frame_id for m in codec.db.messages if m.name.startswith("VCU2AI")]
    for _ in range(n):
        r = rng.random()
        dlc = int(rng.integers(0, 9))
        data = rng.bytes(dlc)
        if r < 0.6:
            yield can.Message(arbitration_id=int(rng.choice(vcu_ids)), data=rng.bytes(8) if rng.random() < 0.7 else data,
                              is_extended_id=False)
        elif r < 0.8:
            yield can.Message(arbitration_id=int(rng.integers(0, 0x800)), data=data, is_extended_id=False)
        elif r < 0.9:
            yield can.Message(arbitration_id=int(rng.integers(0, 0x20000000)), data=data, is_extended_id=True)
        else:
            yield can.Message(arbitration_id=int(rng.choice(vcu_ids)), data=data, is_remote_frame=rng.random() < 0.5,
                              is_error_frame=rng.random() < 0.5, is_extended_id=False)


@dataclass
class FuzzReport:
    """What a fuzz run sent and what escaped the core's count-and-drop path (bench/fuzz.py)."""
    can_frames: int = 0
    payloads: int = 0
    escaped: int = 0
    limit_violations: int = 0
    slowest_handler_ms: float = 0.0  # CPU time of the slowest call (this thread's: the handler's own work)
    slowest_handler: str = ""
    slowest_handler_wall_ms: float = 0.0  # wall time of the slowest call (includes the machine's preemption, GC)
    bad_counted: int = 0
    ticks: int = 0
    first_escape: str | None = None
    first_violation: str | None = None
    by_handler_max_ms: dict = field(default_factory=dict)
    slowest_input: bytes | None = field(default=None, repr=False)  # the payload of the slowest call

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "slowest_input"}


def _check_frames(core, frames) -> str | None:
    """The safety limits every AI2VCU output keeps, whatever came in."""
    sup = core.sup.cfg
    vals: dict[str, float] = {}
    for m in frames:
        f = core.codec.decode(m)
        if f is None:
            return f"an undecodable frame 0x{m.arbitration_id:x} sent"
        vals.update({k: float(v) for k, v in f.values.items() if isinstance(v, (int, float))})
    if not all(math.isfinite(v) for v in vals.values()):
        return f"a non-finite signal {vals}"
    if abs(vals.get("steer_request_rad", 0.0)) > sup.steer_max_rad + 1e-3:
        return f"steer request {vals['steer_request_rad']} beyond {sup.steer_max_rad}"
    torque = vals.get("front_axle_trq_request_nm", 0.0) + vals.get("rear_axle_trq_request_nm", 0.0)
    if torque < 0:
        return f"negative torque {torque}"
    if torque > 0 and vals.get("hyd_press_f_req_pct", 0.0) > 0:
        return "torque with brake"
    if not np.all(np.isfinite(core.pose)):
        return f"pose not finite {core.pose}"
    return None


def hammer(core, rng: np.random.Generator, n_can: int, n_payloads: int, tick_every: int = 50) -> FuzzReport:
    """Send n_can fuzzed CAN frames and n_payloads fuzzed payloads into the core, interleaved with valid
    driving periods (status AS_DRIVING, wheel speeds) and ticks; count escapes, limit violations, time."""
    rep = FuzzReport()
    c = core.codec
    t = 0.0
    period = [0]
    size = tuple(core.profile.stereo.image_size)

    def call(name, fn, *args):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        try:
            out = fn(t, *args)
        except Exception as e:  # noqa: BLE001 - what the fuzz run counts
            rep.escaped += 1
            if rep.first_escape is None:
                rep.first_escape = f"{name}: {type(e).__name__}: {str(e)[:120]}"
            out = None
        wall = (time.perf_counter() - t0) * 1e3
        ms = (time.thread_time() - c0) * 1e3
        rep.slowest_handler_wall_ms = max(rep.slowest_handler_wall_ms, round(wall, 3))
        if ms > rep.by_handler_max_ms.get(name, 0.0):
            rep.by_handler_max_ms[name] = round(ms, 3)
        if ms > rep.slowest_handler_ms:
            rep.slowest_handler_ms, rep.slowest_handler = round(ms, 3), name
            rep.slowest_input = args[0] if args and isinstance(args[0], bytes) else None
        return out

    def drive_period():
        nonlocal t
        period[0] += 1
        t = period[0] * 0.01
        call("on_can", core.on_can, c.encode("VCU2AI_Status", {"handshake": period[0] % 2, "as_state": AS_DRIVING,
                                                               "ami_state": 4, "go_signal": 1}, t))
        call("on_can", core.on_can, c.encode("VCU2AI_Speeds", {k: 120.0 for k in ("fl_wheel_speed_rpm", "fr_wheel_speed_rpm",
                                                                                  "rl_wheel_speed_rpm", "rr_wheel_speed_rpm")}, t))
        out = call("tick", core.tick)
        rep.ticks += 1
        if out is not None:
            bad = _check_frames(core, out.frames)
            if bad is not None:
                rep.limit_violations += 1
                rep.first_violation = rep.first_violation or f"t={t:.2f}: {bad}"

    cans = can_frames(rng, n_can, c)
    pays = payloads(rng, n_payloads, size)
    total = n_can + n_payloads
    for i in range(total):
        # interleave the two streams in proportion
        if (i * n_payloads) // max(total, 1) != ((i + 1) * n_payloads) // max(total, 1):
            handler, payload = next(pays)
            rep.payloads += 1
            call(handler, getattr(core, handler), payload)
        else:
            rep.can_frames += 1
            call("on_can", core.on_can, next(cans))
        if i % tick_every == 0:
            drive_period()
    cnt = core.count
    rep.bad_counted = cnt.bad_detections + cnt.bad_imu + cnt.bad_estop + cnt.bad_can
    return rep
