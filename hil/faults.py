"""Fault injection for the HIL: what goes wrong, when, and for how long.

A `FaultPlan` is a list of `Fault`s, each with a `kind`, a `start_s` and a `duration_s` (simulated
time), read from a TOML or JSON file (`[[fault]]` tables / a list of objects) or from command-line
specs (`KIND:key=value:key=value`, e.g. `drop:ids=0x513:start=10:duration=0.2`).

CAN faults act on frames between the VCU and the AI (`ids` limits them to some identifiers; the
default is every frame; `direction` is `ai2vcu`, `vcu2ai` or `both`):

- `drop` (`probability`, default 1), `delay` (`delay_s`), `duplicate`, `corrupt` (flips one random
  bit of the payload, `probability`), `silence` (nothing crosses the bus at all),
  `stuck_handshake` (the AI's HANDSHAKE echo frozen at `value`, default 0).

Sensor and actuator faults act on the world:

- `detection_dropout` (no camera frames; each frame lost with `probability`, default 1), `false_positives` (`rate` extra false cones per
  frame), `pixel_noise` (`scale` times the profile's pixel noise), `sensor_bias` (`wheel_rpm`,
  `steer_rad`, `yaw_rate_radps` added to the readings), `wheel_slip` (`slip` fraction of extra
  wheel speed), `steering_saturation` (`limit_rad` on the applied steering angle).
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from edge.errors import ConeracerError

CAN_KINDS = {"drop", "delay", "duplicate", "corrupt", "silence", "stuck_handshake"}
WORLD_KINDS = {"detection_dropout", "false_positives", "pixel_noise", "sensor_bias", "wheel_slip", "steering_saturation"}
PARAMS = {
    "drop": {"probability"}, "delay": {"delay_s"}, "duplicate": set(), "corrupt": {"probability"}, "silence": set(),
    "stuck_handshake": {"value"}, "detection_dropout": {"probability"}, "false_positives": {"rate"}, "pixel_noise": {"scale"},
    "sensor_bias": {"wheel_rpm", "steer_rad", "yaw_rate_radps"}, "wheel_slip": {"slip"},
    "steering_saturation": {"limit_rad"},
}
COMMON = {"kind", "start_s", "duration_s", "ids", "direction"}


class FaultError(ConeracerError):
    """A fault plan or spec that cannot be injected, named."""


@dataclass(frozen=True)
class Fault:
    """One fault: its kind, when and for how long, on which frames or sensor, and its parameters."""
    kind: str
    start_s: float
    duration_s: float
    ids: tuple[int, ...] = ()
    direction: str = "both"
    params: dict = field(default_factory=dict)

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s

    def applies_to(self, frame_id: int, direction: str) -> bool:
        return (not self.ids or frame_id in self.ids) and self.direction in ("both", direction)

    def p(self, key: str, default: float) -> float:
        return float(self.params.get(key, default))


def _parse_id(v) -> int:
    try:
        return int(v, 0) if isinstance(v, str) else int(v)
    except (TypeError, ValueError):
        raise FaultError(f"fault ids: {v!r} is not a CAN identifier (use 0x513 or 1299)") from None


def make_fault(raw: dict, where: str = "fault") -> Fault:
    """A Fault from a dict (TOML table, JSON object or parsed spec), every key checked."""
    kind = raw.get("kind")
    if kind not in PARAMS:
        raise FaultError(f"{where}: unknown kind {kind!r}; use one of {', '.join(sorted(PARAMS))}")
    unknown = set(raw) - COMMON - PARAMS[kind]
    if unknown:
        raise FaultError(f"{where} ({kind}): unknown key(s) {', '.join(sorted(unknown))}; "
                         f"allowed: {', '.join(sorted(COMMON | PARAMS[kind]))}")
    try:
        start = float(raw.get("start_s", 0.0))
        duration = float(raw.get("duration_s", float("inf")))
        params = {k: float(raw[k]) for k in PARAMS[kind] if k in raw}
    except (TypeError, ValueError):
        raise FaultError(f"{where} ({kind}): start_s, duration_s and parameters must be numbers") from None
    if duration <= 0 or start < 0:
        raise FaultError(f"{where} ({kind}): start_s must be >= 0 and duration_s > 0")
    ids = raw.get("ids", ())
    ids = tuple(_parse_id(i) for i in (ids if isinstance(ids, (list, tuple)) else [ids]))
    direction = raw.get("direction", "both")
    if direction not in ("both", "ai2vcu", "vcu2ai"):
        raise FaultError(f"{where} ({kind}): direction must be both, ai2vcu or vcu2ai")
    return Fault(kind, start, duration, ids, direction, params)


def parse_spec(spec: str) -> Fault:
    """`KIND:key=value:...`, with `start`/`duration` short for start_s/duration_s and ids joined by commas."""
    kind, *parts = spec.split(":")
    raw: dict = {"kind": kind}
    for part in parts:
        key, eq, value = part.partition("=")
        if not eq:
            raise FaultError(f"fault {spec!r}: expected key=value, got {part!r}")
        key = {"start": "start_s", "duration": "duration_s", "delay": "delay_s"}.get(key, key)
        raw[key] = value.split(",") if key == "ids" else (value if key == "direction" else value)
    return make_fault(raw, f"fault {spec!r}")


@dataclass
class FaultPlan:
    """The faults of one drive, loaded from TOML [[fault]] tables or a JSON list."""
    faults: list[Fault] = field(default_factory=list)

    @classmethod
    def load(cls, path: str | Path) -> "FaultPlan":
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise FaultError(f"{path}: cannot read fault file ({e.strerror or e})") from None
        try:
            doc = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
            raise FaultError(f"{path}: cannot parse ({e})") from None
        items = doc if isinstance(doc, list) else doc.get("fault", [])
        if not isinstance(items, list) or not all(isinstance(i, dict) for i in items):
            raise FaultError(f"{path}: expected [[fault]] tables (TOML) or a list of objects (JSON)")
        return cls([make_fault(i, f"{path} fault {n}") for n, i in enumerate(items)])

    def active(self, t: float, kinds: set[str] | None = None) -> list[Fault]:
        return [f for f in self.faults if f.active(t) and (kinds is None or f.kind in kinds)]

    def describe(self) -> list[dict]:
        return [{"kind": f.kind, "start_s": f.start_s, "duration_s": f.duration_s, "ids": [hex(i) for i in f.ids],
                 "direction": f.direction, **f.params} for f in self.faults]


class CanFaults:
    """Applies a plan's CAN faults to frames crossing between VCU and AI (deterministic, seeded)."""

    def __init__(self, plan: FaultPlan, rng: np.random.Generator):
        self.plan = plan
        self.rng = rng
        self.held: list[tuple[float, str, can.Message]] = []
        self.counts = {k: 0 for k in sorted(CAN_KINDS)}
        self._can_faults = [f for f in plan.faults if f.kind in CAN_KINDS]

    def pass_frames(self, t: float, direction: str, frames: list[can.Message]) -> list[can.Message]:
        """The frames to put on the bus now (including delayed ones whose time has come)."""
        if not self.held and not self._can_faults:
            return frames
        active = self.plan.active(t, CAN_KINDS)
        out = []
        for m in frames:
            faults = [f for f in active if f.applies_to(m.arbitration_id, direction)]
            if any(f.kind == "silence" for f in faults):
                self.counts["silence"] += 1
                continue
            if any(f.kind == "drop" and self.rng.random() < f.p("probability", 1.0) for f in faults):
                self.counts["drop"] += 1
                continue
            for f in faults:
                if f.kind == "corrupt" and self.rng.random() < f.p("probability", 1.0) and len(m.data):
                    data = bytearray(m.data)
                    bit = int(self.rng.integers(len(data) * 8))
                    data[bit // 8] ^= 1 << (bit % 8)
                    m = can.Message(arbitration_id=m.arbitration_id, data=bytes(data), is_extended_id=False,
                                    dlc=m.dlc, timestamp=m.timestamp, check=False)
                    self.counts["corrupt"] += 1
            delay = max((f.p("delay_s", 0.0) for f in faults if f.kind == "delay"), default=0.0)
            copies = 2 if any(f.kind == "duplicate" for f in faults) else 1
            self.counts["duplicate"] += copies - 1
            for _ in range(copies):
                if delay > 0:
                    self.held.append((t + delay, direction, m))
                    self.counts["delay"] += 1
                else:
                    out.append(m)
        due = [h for h in self.held if h[0] <= t + 1e-9 and h[1] == direction]
        if due:
            self.held = [h for h in self.held if not (h[0] <= t + 1e-9 and h[1] == direction)]
            out.extend(m for _, _, m in due)
        return out

    def stuck_handshake(self, t: float) -> int | None:
        if not self._can_faults:
            return None
        f = next(iter(self.plan.active(t, {"stuck_handshake"})), None)
        if f is not None:
            self.counts["stuck_handshake"] += 1
            return int(f.p("value", 0.0))
        return None
