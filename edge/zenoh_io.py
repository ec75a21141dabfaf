"""Zenoh on the car: one configuration (peer, loopback, no multicast), key expressions, e-stop schema.

Key expressions live under `car/<name>/`:

| key | payload | who publishes |
|---|---|---|
| `car/<name>/perception/cones` | `coneracer/detections` v1 (edge/detections.py) | perception (the HIL's stereo rig) |
| `car/<name>/sensors/imu` | `coneracer/imu` v1 (edge/imu.py) | the IMU (the HIL, 100 Hz) |
| `car/<name>/state/pose` | JSON `{t, x, y, yaw, speed_mps, cov_xy}` (map frame, 10 Hz) | the edge daemon |
| `car/<name>/state/map` | JSON `{t, x[], y[], colour[], seen[]}` (1 Hz) | the edge daemon |
| `car/<name>/health` | JSON `{t, ok, fault, as_state, laps, slam, counters}` (10 Hz) | the edge daemon |
| `car/<name>/control/estop` | `coneracer/estop` v1: `{"schema": "coneracer/estop", "version": 1, "pressed": true}` | a remote e-stop (`coneracer hil estop`) |

Every session has multicast scouting disabled and talks over TCP on 127.0.0.1 unless told
otherwise: one side listens (`tcp/127.0.0.1:PORT`), the others connect to it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from edge.errors import ConeracerError
from edge.payload import PayloadError, exact_int, load

ESTOP_SCHEMA = "coneracer/estop"
ESTOP_VERSION = 1


@dataclass(frozen=True)
class Keys:
    car: str

    @property
    def cones(self) -> str:
        return f"car/{self.car}/perception/cones"

    @property
    def estop(self) -> str:
        return f"car/{self.car}/control/estop"

    @property
    def imu(self) -> str:
        return f"car/{self.car}/sensors/imu"

    @property
    def pose(self) -> str:
        return f"car/{self.car}/state/pose"

    @property
    def map(self) -> str:
        return f"car/{self.car}/state/map"

    @property
    def action(self) -> str:
        return f"car/{self.car}/control/action"

    @property
    def health(self) -> str:
        return f"car/{self.car}/health"


def make_config(listen: list[str] | None = None, connect: list[str] | None = None):
    """A zenoh 1.x config: peer mode, multicast scouting off, explicit endpoints only."""
    import zenoh

    for ep in (listen or []) + (connect or []):
        if not ep.startswith(("tcp/127.", "tcp/localhost:", "tcp/[::1]:")):
            raise ConeracerError(f"zenoh endpoint {ep!r}: use tcp/127.0.0.1:PORT (this project talks on loopback)")
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/endpoints", json.dumps(connect or []))
    return c


def encode_estop(pressed: bool = True, source: str = "cli") -> bytes:
    return json.dumps({"schema": ESTOP_SCHEMA, "version": ESTOP_VERSION, "pressed": bool(pressed), "source": source}).encode()


ESTOP_MAX_BYTES = 1024


def decode_estop(payload: bytes) -> bool:
    """True when the payload presses the e-stop; raises PayloadError (a ConeracerError) when it is malformed."""
    doc = load(payload, "estop", ESTOP_MAX_BYTES)
    if not isinstance(doc, dict) or doc.get("schema") != ESTOP_SCHEMA or not exact_int(doc.get("version"), ESTOP_VERSION):
        raise PayloadError(f"estop: expected schema {ESTOP_SCHEMA!r} version {ESTOP_VERSION}")
    if not isinstance(doc.get("pressed"), bool):
        raise PayloadError("estop: 'pressed' must be true or false")
    return doc["pressed"]
