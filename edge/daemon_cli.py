"""`coneracer edge run`: the edge daemon from a TOML config, with flags that override it."""

from __future__ import annotations

import json
import signal
from dataclasses import replace

from edge.cli import int_flag, seconds
from edge.runtime.config import CanConfig, ZenohConfig, check, load_config


def register_edge(sub) -> None:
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
