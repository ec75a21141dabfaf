"""The ground station link: the only way off the car's loopback, TLS and user/password only.

The car's own zenoh session stays on 127.0.0.1 (edge/runtime/zenoh_io.py). With `[ground] listen` set the
daemon opens a second session that listens on one explicitly configured `tls/IP:PORT` with the
car's certificate and zenoh's user/password authentication (a peer without a listed user and
password is refused at the handshake). Over it the car publishes its telemetry (pose, map,
health, the action at 10 Hz) and takes one input, the e-stop: the ground station can watch and can
stop the car, nothing else it sends reaches the core. The e-stop goes through the daemon's inbox
and the drive log like the local one, so replay stays exact.

`coneracer ground watch|estop` is the station's side (`--connect tls/CAR:PORT --ca CA.pem --user U
--password-file F`); docs/ground-station.md: certificates, the users file, systemd's IPAddressAllow.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from edge.errors import ConeracerError
from edge.runtime.zenoh_io import make_config, parse_endpoint, peer_config

MIN_PASSWORD = 12  # characters: a users file with a shorter one is refused


def parse_tls_endpoint(ep: str) -> tuple[str, int]:
    """(IP, port) of `tls/IP:PORT`: TLS only, an IP literal of one interface (not 0.0.0.0, ::, nor
    multicast), port 1..65535; else a ConeracerError naming it."""
    addr, port = parse_endpoint(ep, "tls", "tls/IP:PORT (the ground station link is TLS only)")
    if addr.is_unspecified or addr.is_multicast:
        raise ConeracerError(f"ground endpoint {ep!r}: {addr} is not one interface; give the address of the one "
                             "the ground station reaches")
    return str(addr), port


def _readable(path: str, what: str, marker: str) -> None:
    p = Path(path)
    if not p.is_file():
        raise ConeracerError(f"{what}: {p} is not a file")
    try:
        text = p.read_text(errors="replace")
    except PermissionError:
        raise ConeracerError(f"{what}: {p} is not readable (permission denied)") from None
    if marker not in text:
        raise ConeracerError(f"{what}: {p} holds no PEM '{marker}' block")


def read_users(path: str, what: str = "users file") -> list[str]:
    """The user names of a zenoh usrpwd dictionary (`user:password` per line), every line checked;
    errors never print a password."""
    p = Path(path)
    if not p.is_file():
        raise ConeracerError(f"{what}: {p} is not a file")
    try:
        lines = p.read_text().splitlines()
    except (PermissionError, UnicodeDecodeError) as e:
        raise ConeracerError(f"{what}: {p} is not readable ({type(e).__name__})") from None
    users = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        user, colon, pw = line.partition(":")
        if not colon or not user or user != user.strip():
            raise ConeracerError(f"{what}: {p} line {i}: want user:password")
        if len(pw) < MIN_PASSWORD:
            raise ConeracerError(f"{what}: {p} line {i}: the password of {user!r} is shorter than {MIN_PASSWORD} "
                                 "characters")
        users.append(user)
    if not users:
        raise ConeracerError(f"{what}: {p} lists no user (one user:password per line)")
    if os.name == "posix" and p.stat().st_mode & 0o007:
        raise ConeracerError(f"{what}: {p} is readable by every user on the car; chmod 600 (or 640 for the "
                             "daemon's group)")
    return users


def check_ground(g, where) -> None:
    """A GroundConfig (edge/runtime/config.py) that can open, or a ConeracerError naming the key via
    `where(field)`: either off (no key set) or listen, certificate, private key and users all set."""
    fields = ("listen", "certificate", "private_key", "users")
    if g.listen is None:
        for f in fields[1:]:
            if getattr(g, f) is not None:
                raise ConeracerError(f"{where(f)}: set without [ground] listen; give listen = \"tls/IP:PORT\" "
                                     "or remove it")
        return
    try:
        parse_tls_endpoint(g.listen)
    except ConeracerError as e:
        raise ConeracerError(f"{where('listen')}: {e}") from None
    for f in fields[1:]:
        if getattr(g, f) is None:
            raise ConeracerError(f"{where(f)}: required with [ground] listen (TLS and user/password only)")
    _readable(g.certificate, where("certificate"), "BEGIN CERTIFICATE")
    _readable(g.private_key, where("private_key"), "PRIVATE KEY")
    read_users(g.users, where("users"))


def car_config(g):
    """The car's ground session: TLS listener with its certificate, every peer authenticated."""
    c = peer_config(listen=[g.listen])
    c.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(g.certificate)))
    c.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(g.private_key)))
    c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(g.users)))
    return c


def station_config(connect: str, ca: str | None = None, user: str | None = None, password: str | None = None):
    """The station's session: to `tls/CAR:PORT` (the car's certificate checked against `ca`) with a
    user and password; or, on the car itself, to a loopback `tcp/127.0.0.1:PORT`."""
    if connect.startswith("tcp/"):
        return make_config(connect=[connect])
    parse_tls_endpoint(connect)
    if ca is None or user is None or password is None:
        raise ConeracerError(f"{connect}: a TLS link needs --ca, --user and --password-file")
    _readable(ca, "--ca", "BEGIN CERTIFICATE")
    c = peer_config(connect=[connect])
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return c


class GroundLink:
    """The car's side: telemetry out, the e-stop in (to `on_estop(payload)`)."""

    def __init__(self, g, keys, channels: dict, on_estop):
        import zenoh

        try:
            self.session = zenoh.open(car_config(g))
        except Exception as e:  # noqa: BLE001 - zenoh's own error (a bad certificate, the port taken)
            raise ConeracerError(f"[ground] listen {g.listen}: zenoh could not open the TLS listener ({e})") from None
        self.pubs = {ch: self.session.declare_publisher(keys.of(key)) for ch, key in channels.items()}
        self.session.declare_subscriber(keys.estop, lambda s: on_estop(s.payload.to_bytes()))

    def publish(self, ch: str, payload: bytes) -> None:
        """Send a telemetry payload to the ground station, if it takes that channel."""
        pub = self.pubs.get(ch)
        if pub is not None:
            pub.put(payload)

    def close(self) -> None:
        """Close the ground station's session."""
        self.session.close()
