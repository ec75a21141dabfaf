"""Zenoh on the car: one configuration (peer, loopback, no multicast), key expressions, e-stop schema.

Key expressions live under `car/<name>/`:

| key | payload | who publishes |
|---|---|---|
| `car/<name>/perception/cones` | `coneracer/detections` v1 (edge/sensors/detections.py) | perception (the HIL's stereo rig) |
| `car/<name>/sensors/imu` | `coneracer/imu` v1 (edge/sensors/imu.py) | the IMU (the HIL, 100 Hz) |
| `car/<name>/state/pose` | JSON `{t, x, y, yaw, speed_mps, cov_xy}` (map frame, 10 Hz) | the edge daemon |
| `car/<name>/state/map` | JSON `{t, x[], y[], colour[], seen[]}` (1 Hz) | the edge daemon |
| `car/<name>/health` | JSON `{t, ok, fault, as_state, laps, slam, counters}` (10 Hz) | the edge daemon |
| `car/<name>/sim/clock` | `coneracer/clock` v1: `{"schema": "coneracer/clock", "version": 1, "period": 17, "t": 0.17}` | a lock-step HIL, after each period's sensor data and VCU frames (edge daemon `--clock vcu` keeps time by it) |
| `car/<name>/control/estop` | `coneracer/estop` v1: `{"schema": "coneracer/estop", "version": 1, "pressed": true}` | a remote e-stop (`coneracer hil estop`) |

Every session has multicast and gossip scouting disabled and talks over TCP on loopback only:
one side listens (`tcp/127.0.0.1:PORT`), the others connect to it. Endpoints are parsed, never
prefix-matched: the host must be an IP literal in 127.0.0.0/8 or [::1].
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from edge.errors import ConeracerError
from edge.sensors.payload import PayloadError, exact_int, load

ESTOP_SCHEMA = "coneracer/estop"
ESTOP_VERSION = 1


@dataclass(frozen=True)
class Keys:
    """The zenoh keys of one car, car/<car>/..."""
    car: str

    def of(self, key: str) -> str:
        """The full zenoh key of a channel's key (`edge.log.channels`): car/<car>/<key>."""
        return f"car/{self.car}/{key}"

    @property
    def cones(self) -> str:
        """Detections in."""
        return f"car/{self.car}/perception/cones"

    @property
    def estop(self) -> str:
        """The remote e-stop in."""
        return f"car/{self.car}/control/estop"

    @property
    def imu(self) -> str:
        """IMU samples in."""
        return f"car/{self.car}/sensors/imu"

    @property
    def clock(self) -> str:
        """The lock-step HIL's period clock in."""
        return f"car/{self.car}/sim/clock"

    @property
    def pose(self) -> str:
        """SLAM's pose out."""
        return f"car/{self.car}/state/pose"

    @property
    def map(self) -> str:
        """SLAM's map out (1 Hz)."""
        return f"car/{self.car}/state/map"

    @property
    def action(self) -> str:
        """The policy's action out."""
        return f"car/{self.car}/control/action"

    @property
    def health(self) -> str:
        """The car's health out."""
        return f"car/{self.car}/health"


def parse_endpoint(ep, proto: str, use: str):
    """(IP address, port) of `PROTO/HOST:PORT`, parsed, not prefix-matched: HOST an IP literal (a
    name could resolve anywhere), PORT 1..65535; anything else a ConeracerError naming it and `use`."""
    import ipaddress

    if not isinstance(ep, str):
        raise ConeracerError(f"zenoh endpoint {ep!r}: want a string such as {use}")
    p, slash, rest = ep.partition("/")
    host, colon, port = rest.rpartition(":")
    if p != proto or not slash or not colon or "#" in rest or "?" in rest:
        raise ConeracerError(f"zenoh endpoint {ep!r}: use {use}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ConeracerError(f"zenoh endpoint {ep!r}: {host!r} is not an IP address; use {use} "
                             "(a name could resolve anywhere)") from None
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ConeracerError(f"zenoh endpoint {ep!r}: port {port!r} is not 1..65535")
    return addr, int(port)


def check_endpoint(ep: str) -> tuple[str, str, int]:
    """(protocol, host, port) of a loopback endpoint `tcp/HOST:PORT`: HOST an IP literal in
    127.0.0.0/8 or [::1]; anything else is a ConeracerError naming it."""
    addr, port = parse_endpoint(ep, "tcp", "tcp/127.0.0.1:PORT (this project talks on loopback)")
    if not addr.is_loopback:
        raise ConeracerError(f"zenoh endpoint {ep!r}: {addr} is not a loopback address (127.0.0.0/8 or ::1)")
    return "tcp", str(addr), port


def peer_config(listen: list[str] | None = None, connect: list[str] | None = None):
    """A zenoh 1.x config: peer mode, multicast and gossip scouting off, these endpoints only
    (checked by the caller)."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")  # peers learn of no one beyond the endpoints given
    c.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    c.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    return c


def make_config(listen: list[str] | None = None, connect: list[str] | None = None):
    """A peer config (`peer_config`) with explicit loopback endpoints only."""
    for ep in list(listen or []) + list(connect or []):
        check_endpoint(ep)
    return peer_config(listen, connect)


def open_session(config):
    """A zenoh session on `config` (`make_config`, or the ground station's TLS one): in edge, sessions
    are opened here and in the daemon only (tests/test_boundaries.py)."""
    import zenoh

    return zenoh.open(config)


def encode_estop(pressed: bool = True, source: str = "cli") -> bytes:
    """An e-stop message (schema coneracer/estop v1)."""
    return json.dumps({"schema": ESTOP_SCHEMA, "version": ESTOP_VERSION, "pressed": bool(pressed), "source": source}).encode()


SMALL_MAX_BYTES = 1024  # an e-stop or clock message
CLOCK_SCHEMA = "coneracer/clock"
CLOCK_VERSION = 1


def encode_clock(period: int, t: float) -> bytes:
    """A lock-step clock message: the period and its simulated time."""
    return json.dumps({"schema": CLOCK_SCHEMA, "version": CLOCK_VERSION, "period": int(period), "t": round(t, 6)}).encode()


def decode_clock(payload: bytes) -> int:
    """The period a lock-step HIL's clock message closes; PayloadError when it is malformed."""
    doc = load(payload, "clock", SMALL_MAX_BYTES)
    if not isinstance(doc, dict) or doc.get("schema") != CLOCK_SCHEMA or not exact_int(doc.get("version"), CLOCK_VERSION):
        raise PayloadError(f"clock: expected schema {CLOCK_SCHEMA!r} version {CLOCK_VERSION}")
    k = doc.get("period")
    if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k < 2**40:
        raise PayloadError(f"clock: period must be a non-negative integer, got {k!r}")
    return k


def decode_estop(payload: bytes) -> bool:
    """True when the payload presses the e-stop; raises PayloadError (a ConeracerError) when it is malformed."""
    doc = load(payload, "estop", SMALL_MAX_BYTES)
    if not isinstance(doc, dict) or doc.get("schema") != ESTOP_SCHEMA or not exact_int(doc.get("version"), ESTOP_VERSION):
        raise PayloadError(f"estop: expected schema {ESTOP_SCHEMA!r} version {ESTOP_VERSION}")
    if not isinstance(doc.get("pressed"), bool):
        raise PayloadError("estop: 'pressed' must be true or false")
    return doc["pressed"]
