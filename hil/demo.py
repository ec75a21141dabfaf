"""`coneracer demo`: the HIL and the edge daemon together, the README's main job.

The HIL (world, virtual VCU, scripted operator) runs in lock-step on a python-can `virtual` bus
and publishes detections and IMU over zenoh on 127.0.0.1; the edge daemon, with its own bus
handle and zenoh session, drives the trackdrive mission from SLAM (never the ground truth), with
the shipped policy unless told otherwise. Prints a lap table, writes the drive log (MCAP) and a
plot of the drive with the SLAM map.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from edge.errors import ConeracerError
from edge.runtime.config import EdgeConfig, ZenohConfig

MODELS = Path(__file__).resolve().parent.parent / "models"  # the shipped models, <profile>.onnx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The demo's default driver: the shipped Q-network for the profile (models/<profile>.onnx, under
# the speed envelope its metadata names), or pure pursuit on the SLAM map for a profile that has
# no shipped model (ads-dv). docs/training.md: what the shipped model laps.


def shipped_model(profile_name: str) -> str | None:
    model = MODELS / f"{profile_name}.onnx"
    return str(model) if model.is_file() else None


def default_policy(profile_name: str, policy: str | None = None) -> tuple[str, str | None]:
    """(policy, model) for the demo: `onnx` means the shipped model for this profile; no policy
    given: the shipped model where there is one, else pure pursuit."""
    model = shipped_model(profile_name)
    if policy is None:
        policy = "onnx" if model else "pure-pursuit"
    if policy == "onnx":
        if model is None:
            from edge.errors import ConeracerError

            raise ConeracerError(f"no shipped model for {profile_name} under {MODELS} (give --model FILE)")
        return "onnx", model
    return policy, None


def run_demo(track, profile, profile_arg: str, *, laps: int = 2, policy: str | None = None, model: str | None = None,
             log_dir: str | None = "out/logs", seed: int = 0, faults=None, max_time_s: float | None = None,
             particles: int = 100, res_at_s: float | None = None, envelope: str = "model", on_daemon=None,
             path_every: int = 1) -> dict:
    from edge.runtime.daemon import EdgeDaemon
    from hil.lockstep import run_lockstep

    if model is None:
        policy, model = default_policy(profile.name, policy)
    elif policy is None:
        policy = "onnx"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    channel = f"coneracer-demo-{os.getpid()}-{threading.get_ident()}"
    cfg = replace(EdgeConfig(), profile=profile_arg, policy=policy, model=model, envelope=envelope, laps=laps, particles=particles,
                  seed=seed, log_dir=log_dir, clock="vcu", zenoh=ZenohConfig(car="sim", connect=(endpoint,)))
    daemon = EdgeDaemon(cfg, can_spec=f"virtual:{channel}")  # loads and checks the policy before the HIL starts
    if on_daemon is not None:
        on_daemon(daemon)  # a bench's probe, before the drive starts
    errors: list[BaseException] = []
    thread = threading.Thread(target=lambda: _run(daemon, errors), name="edge-daemon", daemon=True)

    def start_daemon():
        thread.start()
        for _ in range(500):  # until its zenoh session is up and subscribed
            if daemon.ready:
                break
            threading.Event().wait(0.01)

    try:
        hil = run_lockstep(track, profile, can_spec=f"virtual:{channel}", laps=laps, seed=seed, driver="external",
                           clock="lockstep", zenoh_listen=endpoint, car="sim", faults=faults, max_time_s=max_time_s,
                           res_at_s=res_at_s, on_ready=start_daemon, ai_alive=thread.is_alive, path_every=path_every)
    finally:
        daemon.stop()
        thread.join(timeout=10)
        if not thread.is_alive():
            daemon.close()  # run() closed it already, unless the HIL failed before the daemon started
    if errors:
        raise errors[0]
    res = hil.result
    core = daemon.core
    res.update(policy=daemon.policy.name, model=getattr(daemon.policy, "path", None) and str(daemon.policy.path),
               log=str(daemon.log.dir) if daemon.log else None, edge=core.health(round(hil.world.t, 3)),
               edge_laps=core.laps.laps, edge_lap_times_s=core.laps.lap_times, edge_fault=core.fault,
               edge_fault_t=core.sup.fault_t)
    start = hil.world.geometry.start_pose
    res["_plot"] = {"path": hil.path, "map": core.slam.best_map(), "start": start}
    return res


def _run(daemon, errors) -> None:
    try:
        daemon.run()
    except BaseException as e:  # noqa: BLE001 - surfaced by run_demo
        errors.append(e)


def plot_demo(track, res: dict, out: str | Path) -> Path:
    """The drive coloured by speed on the true cones, with the car's SLAM map (map frame -> world)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.plot import draw_track

    p = res["_plot"]
    fig, ax = plt.subplots(figsize=(9, 7))
    draw_track(ax, track)
    path = p["path"]
    if len(path):
        sc = ax.scatter(path[:, 1], path[:, 2], c=path[:, 3], s=2, cmap="viridis", label="driven")
        fig.colorbar(sc, ax=ax, label="speed (m/s)")
    m = p["map"]
    if len(m["xy"]):
        x0, y0, th = p["start"]
        c, s = np.cos(th), np.sin(th)
        w = m["xy"] @ np.array([[c, s], [-s, c]]) + [x0, y0]
        colours = np.array(["tab:blue", "gold", "orange", "grey"])[np.clip(m["colour"], 0, 3)]
        ax.scatter(w[:, 0], w[:, 1], marker="x", c=colours, s=18, label="SLAM map")
    ax.set_aspect("equal")
    ax.set_title(f"{track.name}: {res['laps_completed']} laps, {res['policy']}, {res['final_state']}")
    ax.legend(loc="best", fontsize=8)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return Path(out)


def register_demo(sub) -> None:
    from edge.cli import count, seconds
    from hil.cli import _add_track_source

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
    p.add_argument("--log-dir", default="out/logs", help="drive log folder ('' for none)")
    p.add_argument("--plot", default="out/demo.png", help="PNG of the drive ('' for none)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_demo, profile_default="rc-1-10")


def cmd_demo(args) -> int:
    from hil.cli import _drivable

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
                   max_time_s=args.max_time)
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
