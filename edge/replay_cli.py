"""`coneracer replay LOG`: process replay of a drive log (edge/log/replay.py)."""

from __future__ import annotations

import json
import tomllib


def register_replay(sub) -> None:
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
