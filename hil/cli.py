"""The HIL's commands: `sim`, `track`, `hil`, `slam eval`, `demo`, `report` and `faults`.

Argument parsing and printing only; the work is in the module each command calls (hil/sim.py,
hil/lockstep.py, hil/slam_eval.py, hil/demo.py, hil/report.py, hil/fault_matrix.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from edge.cli import count, seconds
from edge.errors import ConeracerError
from hil.tracks import DEFAULT_TRACK

GENERATORS = ("seed", "seed-simple", "hard", "tight", "twisty")


def _add_track_source(p: argparse.ArgumentParser, required: bool = True) -> None:
    src = p.add_mutually_exclusive_group(required=required)
    if not required:
        p.set_defaults(default_track=DEFAULT_TRACK)
    src.add_argument("track", nargs="?", metavar="FILE", help="track file: EUFS .csv or fssim .yaml")
    src.add_argument("--track", dest="track_opt", metavar="FILE", help="track file (same as the positional FILE)")
    src.add_argument("--generate", choices=GENERATORS, help="a random track from a generator instead of a file")
    p.add_argument("--seed", type=count(0, 2**32 - 1), default=0, help="generator seed, and the simulation's noise seed (default 0)")


def _load_source(args) -> "Track":  # noqa: F821
    from hil.generate import generate
    from hil.trackio import load_track

    path = args.track or getattr(args, "track_opt", None)
    if path:
        return load_track(path)
    if args.generate:
        return generate(args.generate, args.seed)
    if getattr(args, "default_track", None):
        return load_track(args.default_track)
    raise ConeracerError("give a track FILE or --generate KIND")


def _profile(args):
    from edge.profile import load_profile

    return load_profile(args.profile)


def _drivable(args):
    """The profile and the track it is to drive (scaled to the profile), or a one-line error."""
    from hil.validate import validate_track

    profile = _profile(args)
    track = _load_source(args).scaled(profile.track.scale)
    errors = validate_track(track, profile.track.min_width_m)
    if errors:
        raise ConeracerError(f"track {track.name} is not drivable: {errors[0]}")
    return profile, track


def _emit(obj: dict) -> None:
    json.dump(obj, sys.stdout, indent=None, default=float)
    sys.stdout.write("\n")


# -- coneracer sim ------------------------------------------------------------------------------


def register_sim(sub) -> None:
    """`coneracer sim`."""
    p = sub.add_parser(
        "sim",
        help="drive K laps with the ground-truth pure-pursuit driver (no CAN)",
        description="Closed loop without CAN: pure pursuit on the true centreline drives the world "
        "(vehicle model, sensors, race control) for K laps and reports lap times and incidents. "
        "Without a track it drives the built-in FSG layout.",
    )
    _add_track_source(p, required=False)
    p.add_argument("--profile", default="ads-dv", help="vehicle profile name or .toml path (default ads-dv)")
    p.add_argument("--laps", type=count(1, 1000), default=2, help="laps to drive (default 2)")
    p.add_argument("--model", choices=("dynamic", "kinematic"), default="dynamic", help="vehicle model (default dynamic)")
    p.add_argument("--no-stereo", action="store_true", help="skip the stereo camera model (faster)")
    p.add_argument("--max-time", type=seconds(0.01, 1e6), default=None, help="DNF after this many simulated seconds")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="PNG", help="draw cones, boundaries and the driven path to this file")
    p.set_defaults(func=cmd_sim)


def cmd_sim(args) -> int:
    """Drive the laps with the ground-truth driver and print (or emit) the result."""
    from hil.sim import run_sim

    if args.laps < 1:
        raise ConeracerError("--laps must be at least 1")
    profile, track = _drivable(args)
    run = run_sim(track, profile, laps=args.laps, seed=args.seed, model=args.model,
                  stereo=not args.no_stereo, max_time_s=args.max_time)
    res = run.result
    if args.plot:
        from hil.plot import plot_drive

        w = run.world
        plot_drive(track, run.path, args.plot, title=f"{track.name} ({profile.name})", hits=w.cones[w.race.hit_by[0]])
        res["plot"] = str(args.plot)
    if args.json:
        _emit(res)
    else:
        print(f"track {res['track']}  profile {res['profile']}  length {res['track_length_m']} m")
        for i, t in enumerate(res["lap_times_s"], 1):
            pen = res["lap_penalties_s"][i - 1]
            print(f"  lap {i}: {t:8.3f} s" + (f"  (+{pen:.0f} s cones)" if pen else ""))
        status = "completed" if res["completed"] else f"DNF ({res['dnf_reason']})"
        print(f"{status}: {res['laps_completed']}/{args.laps} laps, off-track {res['off_track']}, "
              f"cones hit {res['cones_hit']}, {res['sim_steps_per_s']:.0f} steps/s ({res['x_realtime']}x real time)")
    return 0 if res["completed"] else 1


# -- coneracer track ----------------------------------------------------------------------------


def register_track(sub) -> None:
    """`coneracer track show` and `coneracer track generate`."""
    p = sub.add_parser("track", help="inspect, validate and generate tracks",
                       description="Inspect, validate and generate tracks.")
    tsub = p.add_subparsers(dest="track_command", metavar="ACTION", required=True)
    show = tsub.add_parser("show", help="load or generate a track, validate it and print its figures",
                           description="Load (EUFS .csv, fssim .yaml) or generate a track, validate it "
                           "and print its figures. Exit 0 when valid, 1 when not, 2 when unreadable.")
    _add_track_source(show)
    show.add_argument("--profile", default=None, help="scale and minimum width from this profile (default: full size, FS rules)")
    show.add_argument("--json", action="store_true", help="print one JSON object")
    show.add_argument("--plot", metavar="PNG", help="draw the track to this file")
    show.set_defaults(func=cmd_track_show)
    gen = tsub.add_parser("generate", help="write a generated track as EUFS CSV",
                          description="Write a generated track (full size) as EUFS CSV.")
    gen.add_argument("kind", choices=GENERATORS)
    gen.add_argument("--seed", type=count(0, 2**32 - 1), default=0)
    gen.add_argument("--out", required=True, metavar="CSV", help="output file")
    gen.set_defaults(func=cmd_track_generate)


def track_summary(track, min_width_m: float | None) -> dict:
    """A track's size, width, spacing and validation errors, as `track show` prints them."""
    import numpy as np

    from hil.validate import validate_track

    errors = validate_track(track, min_width_m)
    out = {
        "name": track.name,
        "valid": not errors,
        "errors": errors,
        "n_blue": int(len(track.blue)),
        "n_yellow": int(len(track.yellow)),
        "n_orange": int(len(track.orange)),
        "length_m": None,
        "min_width_m": None,
        "max_width_m": None,
        "max_curvature_per_m": None,
        "start_pose": None,
        "min_width_required_m": min_width_m,
    }
    try:
        g = track.geometry()
    except ConeracerError:
        return out  # no geometry: the error is in `errors`
    out.update(
        length_m=round(g.length_m, 3),
        min_width_m=round(float(g.width.min()), 3),
        max_width_m=round(float(g.width.max()), 3),
        max_curvature_per_m=round(float(np.abs(g.curvature).max()), 4),
        start_pose=[round(float(v), 4) for v in g.start_pose],
    )
    return out


def cmd_track_show(args) -> int:
    """Print a track's summary (validated against a profile's rules when given)."""
    from hil.validate import FsRules

    track = _load_source(args)
    if args.profile:
        profile = _profile(args)
        track = track.scaled(profile.track.scale)
        min_w = profile.track.min_width_m
    else:
        min_w = FsRules().min_width_m if args.generate else None
    summary = track_summary(track, min_w)
    if args.plot:
        from hil.plot import plot_track

        plot_track(track, args.plot)
        summary["plot"] = str(args.plot)
    if args.json:
        _emit(summary)
    else:
        state = "valid" if summary["valid"] else "INVALID"
        print(f"{summary['name']}: {state}; {summary['n_blue']} blue, {summary['n_yellow']} yellow, "
              f"{summary['n_orange']} orange cones")
        if summary["length_m"] is not None:
            print(f"  length {summary['length_m']:.1f} m, width {summary['min_width_m']:.2f}-{summary['max_width_m']:.2f} m, "
                  f"max curvature {summary['max_curvature_per_m']:.3f} 1/m")
        for e in summary["errors"]:
            print(f"  error: {e}")
    return 0 if summary["valid"] else 1


def cmd_track_generate(args) -> int:
    """Write a generated track as an EUFS CSV."""
    from hil.generate import generate
    from hil.trackio import write_eufs_csv

    track = generate(args.kind, args.seed)
    out = Path(args.out)
    write_eufs_csv(track, out)
    print(f"wrote {out} ({track.name}: {len(track.blue)} blue, {len(track.yellow)} yellow, "
          f"{track.geometry().length_m:.1f} m)")
    return 0


# -- coneracer hil run --------------------------------------------------------------------------


def register_hil(sub) -> None:
    """`coneracer hil run`, `hil ai` and `hil estop`."""
    p = sub.add_parser("hil", help="the HIL simulator: the virtual car on a CAN bus",
                       description="The HIL simulator: the world and a virtual VCU speaking ADS-DV on CAN.")
    hsub = p.add_subparsers(dest="hil_command", metavar="ACTION", required=True)
    run = hsub.add_parser("run", help="run a mission in lock-step with the built-in AI on the bus",
                          description="Run a mission in lock-step: every 10 ms the VCU sends VCU2AI frames, the "
                          "AI answers with AI2VCU frames, then the world advances. Deterministic, as fast as the CPU "
                          "allows. Without a track it drives the built-in FSG layout.")
    _add_track_source(run, required=False)
    run.add_argument("--can", default="virtual:coneracer-hil", metavar="SPEC",
                     help="virtual:NAME (in-process, default) or socketcan:CHANNEL (vcan0, can0)")
    run.add_argument("--profile", default="ads-dv", help="vehicle profile (default ads-dv)")
    run.add_argument("--mission", default="trackdrive", help="mission selected by the operator (default trackdrive)")
    run.add_argument("--laps", type=count(1, 1000), default=2, help="laps of the mission (default 2)")
    run.add_argument("--driver", choices=("truth", "external"), default="truth",
                     help="the AI on the bus: truth = pure pursuit on ground truth through the AI half of the protocol, "
                     "in this process; external = another process on the bus (the edge daemon, coneracer hil ai)")
    run.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                     help="lockstep: the world waits for the AI's answer each 10 ms period (deterministic, fast); "
                     "realtime: 10 ms periods on the wall clock")
    run.add_argument("--res-at", type=seconds(0.0, 1e6), default=None, metavar="S", help="press the remote emergency stop at S seconds")
    run.add_argument("--ai-stop-at", type=seconds(0.0, 1e6), default=None, metavar="S", help="stop the AI at S seconds (comms loss)")
    run.add_argument("--faults", metavar="FILE", help="fault plan: TOML [[fault]] tables or a JSON list (see hil/faults.py)")
    run.add_argument("--fault", action="append", default=[], metavar="SPEC",
                     help="one fault, KIND:key=value:..., e.g. drop:ids=0x513:start=10:duration=0.2 (repeatable)")
    run.add_argument("--stereo", action="store_true", help="run the stereo camera model too (detection faults act on it)")
    run.add_argument("--zenoh", metavar="ENDPOINT", default=None,
                     help="listen on this zenoh endpoint (tcp/127.0.0.1:PORT): publish detections at the camera rate "
                     "on car/<car>/perception/cones, take a remote e-stop on car/<car>/control/estop")
    run.add_argument("--car", default="sim", help="car name in the zenoh keys (default sim)")
    run.add_argument("--max-time", type=seconds(0.01, 1e6), default=None, help="DNF after this many simulated seconds")
    run.add_argument("--json", action="store_true", help="print one JSON object")
    run.set_defaults(func=cmd_hil_run)
    peer = hsub.add_parser("ai", help="a minimal AI peer on the bus (holds the car still), for bench tests",
                           description="Run the AI half of the protocol as its own process: answers every VCU period "
                           "with the five AI2VCU frames, zero requests. Killing it must make the VCU brake.")
    peer.add_argument("--can", default="socketcan:vcan0", metavar="SPEC", help="socketcan:CHANNEL (default vcan0)")
    peer.add_argument("--duration", type=seconds(0.0, 1e7), default=None, metavar="S", help="stop after S seconds (default: run until killed)")
    peer.add_argument("--json", action="store_true", help="print a JSON summary on exit")
    peer.set_defaults(func=cmd_hil_ai)
    est = hsub.add_parser("estop", help="press the remote emergency stop of a running HIL over zenoh",
                          description="Press the remote emergency stop (RES) of a HIL run started with --zenoh.")
    est.add_argument("--zenoh", required=True, metavar="ENDPOINT", help="the HIL's zenoh endpoint, tcp/127.0.0.1:PORT")
    est.add_argument("--car", default="sim", help="car name (default sim)")
    est.add_argument("--repeat", type=count(1, 1000), default=3, help="send the press this many times (default 3)")
    est.add_argument("--settle", type=seconds(0.0, 600.0), default=0.5, help="seconds to wait for the session to connect (default 0.5)")
    est.set_defaults(func=cmd_hil_estop)


def cmd_hil_ai(args) -> int:
    """A minimal AI peer on the bus (holds the car still), for bench tests."""
    from hil.ai_peer import run_ai_peer
    from hil.lockstep import open_bus

    bus = open_bus(args.can)
    try:
        summary = run_ai_peer(bus, args.duration, announce=lambda state: print(f"AS_STATE {state}", flush=True))
    finally:
        bus.shutdown()
    if args.json:
        _emit(summary)
    else:
        print(f"answered {summary['answered']} VCU periods; last AS_STATE {summary['as_state']}")
    return 0


def cmd_hil_estop(args) -> int:
    """Press the car's remote e-stop over zenoh."""
    import time

    import zenoh

    from edge.runtime.zenoh_io import Keys, encode_estop, make_config

    session = zenoh.open(make_config(connect=[args.zenoh]))
    try:
        key = Keys(args.car).estop
        pub = session.declare_publisher(key)
        time.sleep(args.settle)  # let the peers match before the one sample goes out
        for _ in range(args.repeat):
            pub.put(encode_estop(True, "coneracer hil estop"))
            time.sleep(0.05)
        print(f"e-stop sent on {key} via {args.zenoh}")
    finally:
        session.close()
    return 0


def cmd_hil_run(args) -> int:
    """Run the lock-step HIL (world and virtual VCU) against an AI on the bus; exit 1 on a DNF."""
    from hil.lockstep import run_lockstep

    profile, track = _drivable(args)
    from hil.faults import FaultPlan, parse_spec

    plan = FaultPlan.load(args.faults) if args.faults else FaultPlan()
    plan.faults.extend(parse_spec(spec) for spec in args.fault)
    run = run_lockstep(track, profile, can_spec=args.can, laps=args.laps, mission=args.mission, seed=args.seed,
                       max_time_s=args.max_time, res_at_s=args.res_at, ai_stop_at_s=args.ai_stop_at,
                       stereo=args.stereo, faults=plan, zenoh_listen=args.zenoh, car=args.car,
                       driver=args.driver, clock=args.clock)
    res = run.result
    if args.json:
        _emit(res)
    else:
        print(f"track {res['track']}  profile {res['profile']}  mission {res['mission']}  bus {res['can']}")
        for t, state in res["state_log"]:
            print(f"  {t:8.2f} s  {state}")
        for i, t in enumerate(res["lap_times_s"], 1):
            print(f"  lap {i}: {t:8.3f} s")
        verdict = "completed" if res["completed"] else f"DNF ({res['dnf_reason']})"
        print(f"{res['final_state']}, {verdict}: {res['laps_completed']}/{args.laps} laps, off-track {res['off_track']}, "
              f"cones hit {res['cones_hit']}, faults {res['faults'] or 'none'}, {res['x_realtime']}x real time")
    return 0 if res["completed"] else 1


# -- coneracer slam eval ------------------------------------------------------------------------


def register_slam(sub) -> None:
    """`coneracer slam eval`."""
    p = sub.add_parser("slam", help="SLAM tools: evaluate the car's FastSLAM against the world's truth",
                       description="SLAM tools.")
    ssub = p.add_subparsers(dest="slam_command", metavar="ACTION", required=True)
    ev = ssub.add_parser("eval", help="drive with ground-truth pure pursuit and score FastSLAM 2.0 on the sensors",
                         description="Drive K laps with pure pursuit on the ground truth (so control does not depend "
                         "on SLAM), run the car's FastSLAM 2.0 on the simulated stereo detections and odometry, and "
                         "print pose and map errors. Without a track: the built-in FSG layout.")
    _add_track_source(ev, required=False)
    ev.add_argument("--profile", default="ads-dv")
    ev.add_argument("--laps", type=count(1, 1000), default=2)
    ev.add_argument("--particles", type=count(1, 5000), default=100)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument("--plot", metavar="PNG", help="true path, SLAM path, dead reckoning, cones, the map, error over time")
    ev.add_argument("--seeds", metavar="A:B", help="run seeds A..B-1 (each its own generated track with --generate) "
                    "and summarise them against the accuracy goals (scaled to the profile); replaces --seed")
    ev.add_argument("--jobs", type=count(1, 256), default=1, help="parallel runs with --seeds (default 1)")
    from edge.slam.odometry import SLIP_MODELS

    ev.add_argument("--slip-model", default="kinematic", choices=SLIP_MODELS,
                    help="odometry's side slip (edge/slam/odometry.py; default kinematic, as the car)")
    ev.add_argument("--slam", metavar="KEY=VALUE", action="append", default=[],
                    help="a SlamConfig setting (edge/slam/fastslam.py), as the car's CoreConfig.slam takes it; repeat for "
                    "more, e.g. --slam odometry_trapezoid=true --slam smooth_yaw_noise_share=0.5")
    ev.add_argument("--oracle", metavar="N", type=count(0, 10**6), default=0,
                    help="also a bound free of association errors: the back end's pose graph given the true cone of "
                    "every observation, solved over the drive so far at every N-th frame (and once over the whole "
                    "drive for the map); slower (default 0: off)")
    ev.set_defaults(func=cmd_slam_eval)


def _seed_range(text: str) -> range:
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise ConeracerError(f"--seeds {text!r}: use A:B (seeds A to B-1), e.g. 0:20") from None
    if b <= a or a < 0:
        raise ConeracerError(f"--seeds {text!r}: needs 0 <= A < B")
    return range(a, b)


def _slam_settings(args) -> dict:
    from edge.slam.fastslam import SlamConfig

    return SlamConfig.parse_overrides(args.slam)  # checked here, before any run


def cmd_slam_eval_seeds(args) -> int:
    """SLAM against the truth over many noise seeds, summarised."""
    from hil.slam_eval import run_seeds, summarise

    if args.plot:
        raise ConeracerError("--plot draws one run: give --seed N, not --seeds")
    if args.jobs < 1:
        raise ConeracerError("--jobs must be at least 1")
    seeds = _seed_range(args.seeds)
    if args.generate:  # each seed draws its own track, drivable by construction
        path, profile = None, _profile(args)
    else:  # one track file for every seed: checked here once
        path = args.track or getattr(args, "track_opt", None) or args.default_track
        profile, _ = _drivable(args)
    runs = run_seeds(path, args.generate, args.profile, seeds, laps=args.laps, particles=args.particles, jobs=args.jobs,
                     slip_model=args.slip_model, slam=_slam_settings(args), oracle_every=args.oracle)
    summ = summarise(runs, profile.track.scale)
    if args.json:
        _emit({"summary": summ, "runs": runs})
    else:
        print(f"{'seed':>4} {'track':24s} {'pose rmse':>9} {'map rmse':>9} {'final':>7} {'dr final':>8} {'false':>5} diverged")
        for r in runs:
            print(f"{r['seed']:>4} {r['track'][:24]:24s} {r['pose_rmse_m']:>9.3f} {r['map_rmse_m']:>9.3f} "
                  f"{r['final_pose_error_m']:>7.3f} {r['dead_reckoning_final_m']:>8.3f} {r['false_landmarks']:>5} {r['diverged']}")
        g = summ["goals"]
        n = summ["runs"]
        print(f"median pose RMSE {summ['median_pose_rmse_m']:.3f} m (worst {summ['worst_pose_rmse_m']:.3f}), "
              f"median map RMSE {summ['median_map_rmse_m']:.3f} m (worst {summ['worst_map_rmse_m']:.3f})")
        print(f"pose RMSE <= {g['pose_rmse_m']} m: {summ['pose_goal_met']} / {n}; map RMSE <= {g['map_rmse_m']} m: "
              f"{summ['map_goal_met']} / {n} ({summ.get('map_goal_met_before_finish')} before the end-of-drive solve); final error {g['dead_reckoning_ratio']:g}x below dead reckoning: "
              f"{summ['final_goal_met']} / {n}; diverged: {summ['diverged']} / {n}")
        if "oracle" in summ:
            o = summ["oracle"]
            print(f"oracle (true associations): median pose RMSE {o['median_pose_rmse_m']:.3f} m (worst "
                  f"{o['worst_pose_rmse_m']:.3f}), median map RMSE {o['median_map_rmse_m']:.3f} m (worst "
                  f"{o['worst_map_rmse_m']:.3f}); pose goal {o['pose_goal_met']} / {n}, map goal {o['map_goal_met']} / {n}")
    return 1 if summ["diverged"] else 0


def cmd_slam_eval(args) -> int:
    """SLAM against the truth on one drive (and its bound with the true associations)."""
    from hil.slam_eval import run_slam_eval

    if args.particles < 1 or args.laps < 1:
        raise ConeracerError("--particles and --laps must be at least 1")
    if args.oracle and _slam_settings(args).get("smooth") is False:
        raise ConeracerError("--oracle needs the back end's history: drop --slam smooth=false")
    if args.seeds:
        return cmd_slam_eval_seeds(args)
    profile, track = _drivable(args)
    res = run_slam_eval(track, profile, laps=args.laps, seed=args.seed, particles=args.particles, record=bool(args.plot),
                        slip_model=args.slip_model, slam=_slam_settings(args), oracle_every=args.oracle)
    paths = res.pop("_paths", None)
    if args.plot and paths is not None:
        from hil.plot import plot_slam

        plot_slam(track, paths, args.plot, title=f"{track.name} ({profile.name}), {args.particles} particles")
        res["plot"] = str(args.plot)
    if args.json:
        _emit(res)
    else:
        for k in ("pose_rmse_m", "final_pose_error_m", "dead_reckoning_rmse_m", "dead_reckoning_final_m", "map_rmse_m",
                  "landmarks", "false_landmarks", "missed_cones", "association_error_rate", "diverged", "slam_ms_per_frame",
                  *[k for k in res if "oracle" in k]):
            print(f"{k:26s} {res[k]}")
    return 1 if res["diverged"] else 0


# -- coneracer demo ----------------------------------------------------------------------------


def register_demo(sub) -> None:
    """`coneracer demo`, the main job."""
    p = sub.add_parser("demo", help="a HIL trackdrive driven by the edge daemon (the main job)",
                       description="The HIL on a virtual CAN bus with zenoh on loopback, driven by the edge daemon "
                                   "(SLAM, the shipped policy, the safety supervisor).")
    _add_track_source(p, required=False)
    p.add_argument("--profile", default=None, help="vehicle profile (default: rc-1-10)")
    p.add_argument("--laps", type=count(1, 1000), default=2)
    p.add_argument("--policy", choices=("onnx", "pure-pursuit"), default=None,
                   help="default: the shipped model (models/<profile>.onnx) where the profile has one, else pure-pursuit")
    p.add_argument("--model", default=None, help="an ONNX model (implies --policy onnx)")
    p.add_argument("--envelope", default="model", metavar="SETTING",
                   help="the model's speed envelope: model (its own, default), off, or an aggressiveness in (0, 1]")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault, as `hil run --fault` (KIND:key=value:..., e.g. steering_saturation:limit_rad=0:start=12)")
    p.add_argument("--faults", metavar="FILE", help="a fault plan: TOML [[fault]] tables or a JSON list (hil/faults.py)")
    p.add_argument("--max-time", type=seconds(1.0, 1e5), default=None, metavar="S", help="DNF after this many simulated seconds")
    p.add_argument("--slam", metavar="KEY=VALUE", action="append", default=[],
                   help="a SlamConfig setting for the car, as its [slam] section takes it, e.g. map_freeze_laps=1")
    p.add_argument("--log-dir", default="out/logs", help="drive log folder ('' for none)")
    p.add_argument("--plot", default="out/demo.png", help="PNG of the drive ('' for none)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_demo, profile_default="rc-1-10")


def cmd_demo(args) -> int:
    """Run the demo, print its lap table and write its log and plot; exit 1 on a DNF."""
    from hil.demo import plot_demo, run_demo

    if args.profile is None:
        args.profile = args.profile_default
    profile, track = _drivable(args)
    policy = "onnx" if args.model else args.policy
    if args.log_dir:
        from edge.runtime.config import check_log_dir

        check_log_dir(args.log_dir, "--log-dir")
        Path(args.log_dir).mkdir(parents=True, exist_ok=True)
    from hil.faults import FaultPlan, parse_spec

    plan = FaultPlan.load(args.faults) if args.faults else FaultPlan()
    plan.faults.extend(parse_spec(spec) for spec in args.fault)
    res = run_demo(track, profile, args.profile, laps=args.laps, policy=policy, model=args.model,
                   log_dir=args.log_dir or None, seed=args.seed, envelope=args.envelope, faults=plan,
                   max_time_s=args.max_time, slam=_slam_settings(args))
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_demo(track, res, args.plot)
    res.pop("_plot")
    if args.json:
        keep = ("laps_completed", "lap_times_s", "off_track", "cones_hit", "final_state", "policy", "model", "log",
                "track", "profile", "state_log", "faults", "x_realtime", "edge_laps", "edge_fault", "sim_time_s",
                "dnf", "dnf_reason", "completed", "final_speed_mps", "injected", "injected_counts")
        print(json.dumps({k: res.get(k) for k in keep}, default=float))
        return 0 if res["completed"] else 1
    print(f"{track.name} ({profile.name}), policy {res['policy']}: {res['final_state']}")
    print(" lap   time (s)")
    for i, lt in enumerate(res["lap_times_s"], 1):
        print(f" {i:>3}   {float(lt):8.2f}")
    print(f"off track {res['off_track']}, cones hit {res['cones_hit']}, {res['x_realtime']}x real time")
    if res["log"]:
        print(f"drive log: {res['log']}")
    if args.plot:
        print(f"plot: {args.plot}")
    if not res["completed"]:
        print(f"DNF: {res['dnf_reason']} ({', '.join(res['faults']) or 'no VCU fault'}; edge fault {res['edge_fault']}; "
              f"final speed {res['final_speed_mps']} m/s)", file=sys.stderr)
        return 1
    return 0


# -- coneracer report --------------------------------------------------------------------------


def register_report(sub) -> None:
    """`coneracer report LOG --out DIR`."""
    p = sub.add_parser("report", help="figures and an index page for a drive log",
                       description="Figures and an index page for a logged drive, from the drive log alone (no simulation truth).")
    p.add_argument("log", metavar="LOG", help="a drive folder (drive-*/) or one seg-*.mcap file")
    p.add_argument("--out", required=True, help="folder for the PNGs, report.json and index.html")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    """Write a drive log's figures and index page."""
    from hil.report import report

    s = report(args.log, args.out)
    if args.json:
        print(json.dumps(s, default=str))
    else:
        print(f"{args.out}/index.html: {s['laps']} laps {s['lap_times_s']}, {s['final_state']}, "
              f"{len(s['faults'])} fault events, figures {', '.join(s['figures'])}")
    return 0


# -- coneracer faults --------------------------------------------------------------------------


def register_faults(sub) -> None:
    """`coneracer faults run [MATRIX]`."""
    from hil.fault_matrix import MATRIX

    p = sub.add_parser("faults", help="the fault matrix: every fault with the edge daemon driving, judged for safety",
                       description="Fault scenarios with the edge daemon driving (hil/fault_matrix.py).")
    fsub = p.add_subparsers(dest="faults_command", metavar="SUBCOMMAND", required=True)
    run = fsub.add_parser("run", help="drive every scenario of a matrix and judge it")
    run.add_argument("matrix", nargs="?", default=str(MATRIX), metavar="MATRIX",
                     help="a matrix TOML (default: the shipped hil/fault_matrix.toml)")
    run.add_argument("--jobs", type=count(1, 64), default=1, help="scenarios in parallel (processes)")
    run.add_argument("--only", action="append", default=[], metavar="NAME", help="run only these scenarios")
    run.add_argument("--json", action="store_true")
    run.set_defaults(func=cmd_faults_run)


def cmd_faults_run(args) -> int:
    """Drive every scenario of the matrix and judge it; exit 1 if any is unsafe."""
    from hil.fault_matrix import load_matrix, run_matrix

    rows = load_matrix(args.matrix)
    if args.only:
        unknown = set(args.only) - {r["name"] for r in rows}
        if unknown:
            raise ConeracerError(f"--only: no scenario named {sorted(unknown)[0]!r} in {args.matrix}")
        rows = [r for r in rows if r["name"] in args.only]

    def show(r):
        if not args.json:
            mark = "safe  " if r["safe"] else "UNSAFE"
            how = "completed" if r["completed"] else f"{r['emergency']} after {r['time_to_safe_s']} s"
            print(f"{mark} {r['name']}: {how}; edge fault {r['edge_fault']}" + (f" -- {r['why']}" if r["why"] else ""),
                  flush=True)

    summary = run_matrix(rows, args.jobs, show)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['safe']} of {summary['scenarios']} safe ({summary['completed']} completed); "
              f"worst time to safe {summary['worst_time_to_safe_s']} s", file=sys.stdout)
    return 0 if not summary["unsafe"] else 1
