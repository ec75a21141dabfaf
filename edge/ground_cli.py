"""`coneracer ground`: the ground station's side of the car's TLS link (edge/runtime/ground.py).

    coneracer ground watch --connect tls/CAR_IP:7448 --ca ca.pem --user pit --password-file pw.txt
    coneracer ground estop --connect tls/CAR_IP:7448 --ca ca.pem --user pit --password-file pw.txt

`watch` prints the car's health (and pose) as they come; `estop` presses the remote e-stop and
exits 0 once the car's subscriber took it. The password is read from a file, never a flag (a
flag is visible to every user in the process list). On the car itself `--connect
tcp/127.0.0.1:PORT` talks to the local session without TLS.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from edge.cli import count, seconds
from edge.errors import ConeracerError


def _password(path: str | None) -> str | None:
    if path is None:
        return None
    p = Path(path)
    try:
        pw = p.read_text().strip("\n")
    except (OSError, UnicodeDecodeError) as e:
        raise ConeracerError(f"--password-file {p}: not readable ({type(e).__name__})") from None
    if not pw:
        raise ConeracerError(f"--password-file {p}: empty")
    return pw


def _open(args):
    from edge.runtime.config import CAR_NAME

    if not CAR_NAME.match(args.car):
        raise ConeracerError(f"--car {args.car!r}: not a car name (letters, digits, - and _, up to 64)")
    from edge.runtime.ground import station_config
    from edge.runtime.zenoh_io import open_session

    return open_session(station_config(args.connect, args.ca, args.user, _password(args.password_file)))


def cmd_watch(args) -> int:
    from edge.runtime.zenoh_io import Keys

    keys = Keys(args.car)
    got = threading.Event()
    n = [0]
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            if args.count and n[0] >= args.count:
                return
            n[0] += 1
            topic = str(sample.key_expr).removeprefix(f"car/{args.car}/")
            text = sample.payload.to_bytes().decode("utf-8", "replace")
            print(json.dumps({"topic": topic, "msg": json.loads(text)}) if args.json else f"{topic} {text}", flush=True)
            if args.count and n[0] >= args.count:
                got.set()

    session = _open(args)
    try:
        for key in (keys.health, keys.pose) + ((keys.map,) if args.map else ()):
            session.declare_subscriber(key, on_sample)
        deadline = time.monotonic() + args.timeout
        while not got.is_set():
            if n[0] == 0 and time.monotonic() > deadline:
                raise ConeracerError(f"ground watch: no telemetry from car/{args.car} on {args.connect} in "
                                     f"{args.timeout:g} s (is the car's [ground] listen reachable, the user and "
                                     "password in its users file, the car's name right?)")
            got.wait(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


def cmd_estop(args) -> int:
    from edge.runtime.zenoh_io import Keys, encode_estop

    session = _open(args)
    try:
        pub = session.declare_publisher(Keys(args.car).estop)
        deadline = time.monotonic() + args.timeout
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise ConeracerError(f"ground estop: the car's e-stop subscriber (car/{args.car}) was not reached on "
                                     f"{args.connect} in {args.timeout:g} s; the e-stop was NOT delivered")
            time.sleep(0.01)
        for _ in range(3):  # best-effort transport: the car latches the first one it takes
            pub.put(encode_estop(True, source=f"ground:{args.user or 'local'}"))
            time.sleep(0.05)
    finally:
        session.close()
    print(f"e-stop sent to car/{args.car}", file=sys.stderr)
    return 0


def register_ground(sub) -> None:
    p = sub.add_parser("ground", help="the ground station: watch the car, press its e-stop (TLS link)",
                       description="The ground station's side of the car's TLS link (docs/ground-station.md).")
    gsub = p.add_subparsers(dest="ground_command", metavar="SUBCOMMAND", required=True)
    for name, fn, help_ in (("watch", cmd_watch, "print the car's health and pose as they come"),
                            ("estop", cmd_estop, "press the car's remote e-stop")):
        q = gsub.add_parser(name, help=help_)
        q.add_argument("--connect", required=True, metavar="ENDPOINT",
                       help="tls/CAR_IP:PORT (the car's [ground] listen), or tcp/127.0.0.1:PORT on the car")
        q.add_argument("--ca", metavar="PEM", help="the CA certificate the car's certificate is checked against")
        q.add_argument("--user", help="a user of the car's users file")
        q.add_argument("--password-file", metavar="FILE", help="a file holding that user's password")
        q.add_argument("--car", default="sim", help="the car's name (its key prefix car/<name>/)")
        q.add_argument("--timeout", type=seconds(0.1, 600.0), default=10.0, help="seconds to reach the car (default 10)")
        if name == "watch":
            q.add_argument("--count", type=count(0, 10**6), default=0, help="exit after this many messages (0: run until Ctrl-C)")
            q.add_argument("--map", action="store_true", help="the map (1 Hz) too")
            q.add_argument("--json", action="store_true", help="one JSON object per line")
        q.set_defaults(func=fn)
