"""`coneracer demo`: the HIL and the edge daemon together, the README's main job.

The HIL (world, virtual VCU, scripted operator) runs in lock-step on a python-can `virtual` bus
and publishes detections and IMU over zenoh on 127.0.0.1; the edge daemon, with its own bus
handle and zenoh session, drives the trackdrive mission from SLAM (never the ground truth), with
the shipped policy unless told otherwise. Prints a lap table, writes the drive log (MCAP) and a
plot of the drive with the SLAM map.
"""

from __future__ import annotations

import os
import socket
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from edge.runtime.config import EdgeConfig, ZenohConfig

MODELS = Path(__file__).resolve().parent.parent / "models"  # the shipped models, <profile>.onnx


def free_port() -> int:
    """A TCP port on 127.0.0.1 free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The demo's default driver: the shipped Q-network for the profile (models/<profile>.onnx, under
# the speed envelope its metadata names), or pure pursuit on the SLAM map for a profile that has
# no shipped model (ads-dv). docs/training.md: what the shipped model laps.


def shipped_model(profile_name: str) -> str | None:
    """The shipped model of a profile (models/<profile>.onnx), or None."""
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
             path_every: int = 1, slam: dict | None = None) -> dict:
    """The HIL in lock-step with the edge daemon on a virtual bus and loopback zenoh; the drive's result.
    `slam`: SlamConfig settings for the car (its `[slam]` section)."""
    from edge.runtime.daemon import EdgeDaemon
    from hil.lockstep import run_lockstep

    if model is None:
        policy, model = default_policy(profile.name, policy)
    elif policy is None:
        policy = "onnx"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    channel = f"coneracer-demo-{os.getpid()}-{threading.get_ident()}"
    cfg = replace(EdgeConfig(), profile=profile_arg, policy=policy, model=model, envelope=envelope, laps=laps, particles=particles,
                  seed=seed, log_dir=log_dir, clock="vcu", zenoh=ZenohConfig(car="sim", connect=(endpoint,)),
                  slam=dict(slam or {}))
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
