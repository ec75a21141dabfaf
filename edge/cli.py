"""`coneracer`: one command line for the car, the HIL and the trainer.

Subcommands are contributed by each package through the `coneracer.commands` entry-point group
(see pyproject.toml), so this module, which lives on the car, never imports `hil` or `training`.
Each registrar receives the subparsers object and adds its command with `set_defaults(func=...)`;
each package keeps its registrars in its own `cli.py` (this file holds the car's: `edge run`,
`replay`, `log`, `ground`).
A `ConeracerError` (bad input) prints one line naming the problem and exits 2; a `HarnessError` (the
test harness failed, e.g. a lock-step peer that never answered) one line and exit 3; no traceback.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
import tomllib
from dataclasses import replace
from importlib.metadata import entry_points
from pathlib import Path

from edge.errors import ConeracerError, HarnessError
from edge.runtime.config import CanConfig, ZenohConfig, check, load_config

GROUP = "coneracer.commands"


class Parser(argparse.ArgumentParser):
    """argparse, with a bad flag reported in one line (prog: error: ...) and exit 2, no usage dump."""

    def error(self, message: str):
        """One line naming the bad flag, exit 2."""
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def int_flag(text: str) -> int:
    """A whole-number flag (its range is checked where the value is used, naming the flag)."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want a whole number, got {text!r}") from None


def count(lo: int, hi: int):
    """An argparse type: a whole number in lo..hi."""
    def parse(text: str) -> int:
        v = int_flag(text)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is outside {lo}..{hi}")
        return v
    return parse


def seconds(lo: float, hi: float):
    """An argparse type: a finite number of seconds in lo..hi."""
    import math

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"want a number of seconds, got {text!r}") from None
        if not math.isfinite(v) or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text} is outside {lo:g}..{hi:g} s")
        return v
    return parse


def build_parser(registrars=None) -> argparse.ArgumentParser:
    """The `coneracer` parser with every registered command (or the given registrars')."""
    parser = Parser(
        prog="coneracer",
        description="Autonomous Formula Student runtime, HIL simulator and trainer.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    if registrars is None:
        registrars = [ep.load() for ep in sorted(entry_points(group=GROUP), key=lambda e: e.name)]
    for register in registrars:
        register(sub)
    return parser


def run(parser: argparse.ArgumentParser, argv=None) -> int:
    """Parse `argv` and run its command: bad input is one line and exit 2, a harness error exit 3."""
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConeracerError as e:
        print(f"{parser.prog} {args.command}: error: {e}", file=sys.stderr)
        return 2
    except HarnessError as e:
        print(f"{parser.prog} {args.command}: harness error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: interrupted", file=sys.stderr)
        return 130


def main(argv=None) -> int:
    """`coneracer` itself."""
    return run(build_parser(), argv)


# -- coneracer edge run ------------------------------------------------------------------------


def register_edge(sub) -> None:
    """`coneracer edge run`."""
    p = sub.add_parser("edge", help="the car's runtime (edge daemon)", description="The car's runtime.")
    esub = p.add_subparsers(dest="edge_command", metavar="SUBCOMMAND", required=True)
    run = esub.add_parser("run", help="run the edge daemon",
                          description="Detections and odometry in, ADS-DV frames out; see docs/edge-daemon.md.")
    run.add_argument("--config", metavar="TOML", help="config file (see edge/runtime/config.py); flags override it")
    run.add_argument("--can", metavar="SPEC", help="virtual:NAME | socketcan:CHANNEL (default: the config's [can], else ~/.canrc)")
    run.add_argument("--zenoh-connect", metavar="ENDPOINT", action="append", help="e.g. tcp/127.0.0.1:7447")
    run.add_argument("--zenoh-listen", metavar="ENDPOINT", action="append")
    run.add_argument("--car", help="zenoh key prefix car/<CAR>/")
    run.add_argument("--profile", help="vehicle profile name or TOML path")
    run.add_argument("--policy", choices=("pure-pursuit", "onnx"))
    run.add_argument("--model", metavar="ONNX")
    run.add_argument("--envelope", metavar="SETTING",
                     help="speed envelope: model (the model's own, default), off, or an aggressiveness in (0, 1]")
    run.add_argument("--laps", type=int_flag)
    run.add_argument("--particles", type=int_flag)
    run.add_argument("--seed", type=int_flag)
    run.add_argument("--log-dir", metavar="DIR", help="drive log folder ('' to disable)")
    run.add_argument("--clock", choices=("wall", "vcu"))
    run.add_argument("--duration", type=seconds(0.0, 1e7), metavar="S", help="stop after this many seconds of wall time")
    run.add_argument("--json", action="store_true", help="print a JSON summary on exit")
    run.set_defaults(func=cmd_edge_run)


def config_from_args(args):
    """The edge config from `--config` with the flags on top, checked against one schema."""
    cfg = load_config(args.config)
    over = {k: v for k, v in (("profile", args.profile), ("policy", args.policy), ("model", args.model), ("envelope", args.envelope),
                              ("laps", args.laps), ("particles", args.particles), ("seed", args.seed),
                              ("clock", args.clock)) if v is not None}
    if args.log_dir is not None:
        over["log_dir"] = args.log_dir or None
    if args.zenoh_connect or args.zenoh_listen or args.car:
        z = cfg.zenoh
        over["zenoh"] = ZenohConfig(car=args.car or z.car, connect=tuple(args.zenoh_connect or z.connect),
                                    listen=tuple(args.zenoh_listen or z.listen))
    if over.get("model") and "policy" not in over:
        over["policy"] = "onnx"
    cfg = replace(cfg, **over)
    if args.can:
        cfg = replace(cfg, can=CanConfig(interface=None, channel=None, bitrate=cfg.can.bitrate))
    # the flags are held to the same schema as the file: a value out of range names its flag
    flags = {"laps", "particles", "seed", "clock", "profile", "policy", "model", "envelope", "log_dir"}
    return check(cfg, lambda key: key.flag if (key.flag and (
        (key.attr in flags and over.get(key.attr) is not None) or (key.attr.startswith("zenoh.") and "zenoh" in over)))
        else (f"edge config {args.config}: {key.where()}" if args.config else key.where()))


def cmd_edge_run(args) -> int:
    """Run the edge daemon until stopped (SIGTERM, e-stop, --duration) and print its summary."""
    from edge.runtime.daemon import EdgeDaemon

    cfg = config_from_args(args)
    with EdgeDaemon(cfg, can_spec=args.can) as daemon:  # closed however the run ends
        signal.signal(signal.SIGTERM, lambda *_: daemon.stop())
        print(f"edge: policy {daemon.policy.name}, profile {daemon.profile.name}, clock {cfg.clock}, "
              f"log {daemon.log.dir if daemon.log else 'off'}", flush=True)
        res = daemon.run(duration_s=args.duration)
    summary = {"ticks": res.ticks, "frames_sent": res.frames_sent, "log": res.log, "as_state": res.health["as_state"],
               "laps": res.health["laps"], "lap_times_s": res.health["lap_times_s"], "fault": res.health["fault"],
               "counters": res.health["counters"]}
    print(json.dumps(summary) if args.json else f"edge: stopped in {summary['as_state']}, laps {summary['laps']}, "
          f"fault {summary['fault']}")
    return 0


# -- coneracer replay --------------------------------------------------------------------------


def register_replay(sub) -> None:
    """`coneracer replay LOG`."""
    p = sub.add_parser("replay", help="replay a drive log through the edge core and compare every output",
                       description="Feed a logged drive's inputs to a fresh edge core in log order and compare its "
                                   "frames, actions and poses with the logged ones. Exit 1 on any mismatch.")
    p.add_argument("log", metavar="LOG", help="a drive folder (drive-*/) or one seg-*.mcap file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--tolerance", type=float, default=1e-9, help="absolute tolerance for floats (default 1e-9)")
    p.add_argument("--model", help="replay through this ONNX model instead (A/B: summarise the differences)")
    p.add_argument("--envelope", metavar="SETTING",
                   help="replay under this speed envelope instead: model, off, or an aggressiveness in (0, 1] (A/B)")
    p.add_argument("--config", metavar="TOML", help="core parameters to change, e.g. recent_s = 2.0 (A/B)")
    p.add_argument("--export-can", metavar="FILE", help="write every CAN frame instead: .log (candump), .asc (Vector), .blf, .csv")
    p.add_argument("--export-csv", metavar="DIR", help="write detections.csv and pose.csv instead")
    p.add_argument("--to-bus", metavar="SPEC", help="re-inject the logged inputs instead: VCU2AI frames onto this CAN bus "
                                                    "(socketcan:vcan0, virtual:NAME), detections/IMU/e-stop over zenoh")
    p.add_argument("--realtime", action="store_true", help="with --to-bus: at the logged timing (else as fast as possible)")
    p.add_argument("--speed", type=float, default=1.0, help="with --realtime: time factor (2 = twice as fast)")
    p.add_argument("--car", default="sim", help="with --to-bus: zenoh keys car/<car>/... (default sim)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="EP", help="with --to-bus: e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="EP", help="with --to-bus: e.g. tcp/127.0.0.1:7447")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args) -> int:
    """Replay, A/B, export or re-inject a drive log; exit 1 on a mismatch of a plain replay."""
    from edge.errors import ConeracerError
    from edge.log.replay import replay

    if args.to_bus:
        from edge.log.reinject import reinject

        res = reinject(args.log, args.to_bus, realtime=args.realtime, speed=args.speed, car=args.car,
                       zenoh_listen=args.zenoh_listen, zenoh_connect=args.zenoh_connect)
        if args.json:
            print(json.dumps(res))
        else:
            print(f"re-injected {res['can_frames']} CAN frames onto {res['bus']} and {res['zenoh_messages']} zenoh messages "
                  f"({res['log_span_s']} s of drive in {res['wall_s']} s)"
                  + (f"; {res['zenoh_skipped']} detection/IMU payloads not sent (no --zenoh-listen/--zenoh-connect)"
                     if res["zenoh_skipped"] else ""))
        return 0
    if args.export_can or args.export_csv:
        from edge.log.convert import export_can, export_csv

        done = {}
        if args.export_can:
            done["can_frames"] = export_can(args.log, args.export_can)
            done["can_file"] = args.export_can
        if args.export_csv:
            done.update(export_csv(args.log, args.export_csv))
        print(json.dumps(done) if args.json else ", ".join(f"{k} {v}" for k, v in done.items()))
        return 0
    overrides = None
    if args.model or args.config or args.envelope:
        overrides = {"model": args.model}
        if args.envelope:
            overrides["envelope"] = args.envelope  # checked where the policy is built (edge/log/replay.py)
        if args.config:
            try:
                with open(args.config, "rb") as f:
                    overrides["core"] = tomllib.load(f)
            except (OSError, tomllib.TOMLDecodeError) as e:
                raise ConeracerError(f"replay config {args.config}: {e}") from None
    rep = replay(args.log, tolerance=args.tolerance, overrides=overrides)
    d = rep.as_dict()
    if args.json:
        print(json.dumps(d, default=str))
    else:
        print(f"replayed {d['inputs']} inputs ({d['log_duration_s']} s of drive) in {d['wall_s']} s, "
              f"{d['x_realtime']}x real time; {d['outputs_compared']} outputs compared, {d['mismatches']} mismatches")
        if d["truncated"]:
            print(f"note: {d['truncated']}")
        if d["first_mismatch"]:
            m = d["first_mismatch"]
            print(f"first mismatch at t={m['t']}: {m['channel']} {m['field']}: logged {m['logged']!r}, replayed {m['replayed']!r}")
        for k, v in d["differences"].items():
            print(f"  {k}: {v}")
    return 0 if overrides is not None or d["mismatches"] == 0 else 1


# -- coneracer log -----------------------------------------------------------------------------


def register_log(sub) -> None:
    """`coneracer log recover` and `coneracer log digest`."""
    p = sub.add_parser("log", help="drive log tools: recover a killed drive's open segment, digest a drive",
                       description="Drive log tools (docs/replay.md).")
    lsub = p.add_subparsers(dest="log_command", metavar="SUBCOMMAND", required=True)
    rec = lsub.add_parser("recover", help="rewrite a killed drive's open segment as a complete MCAP")
    rec.add_argument("segment", metavar="SEG", help="the seg-NNNN.mcap a killed drive left open")
    rec.add_argument("--out", metavar="FILE", help="default: SEG with .recovered.mcap")
    rec.add_argument("--json", action="store_true")
    rec.set_defaults(func=cmd_recover)
    dig = lsub.add_parser("digest", help="SHA-256 of a drive's records (the adapter's timing left out)")
    dig.add_argument("drive", metavar="DRIVE", help="a drive folder or one .mcap segment")
    dig.set_defaults(func=cmd_digest)


def cmd_recover(args) -> int:
    """Rewrite a killed drive's open segment as a complete MCAP."""
    from edge.log.recover import recover

    res = recover(args.segment, args.out)
    if args.json:
        print(json.dumps(res))
    else:
        cut = f", cut at {res['cut_at']}" if res["cut_at"] else ", it was whole"
        print(f"{res['out']}: {res['messages']} messages on {res['channels']} channels{cut}")
    return 0


def cmd_digest(args) -> int:
    """Print a drive's digest."""
    from edge.log.replay import digest

    print(digest(args.drive))
    return 0


# -- coneracer ground --------------------------------------------------------------------------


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
    """Print the car's health and pose (and map) as they come."""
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
    """Press the car's remote e-stop; exit 0 once its subscriber took it."""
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
    """`coneracer ground watch` and `coneracer ground estop`."""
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


if __name__ == "__main__":
    sys.exit(main())
