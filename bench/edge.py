"""Benchmark: the edge core's latency from a detection message in to the AI2VCU frames out.

Drives one lap of FSG (ads-dv, SLAM at 100 particles, pure pursuit on the SLAM map) through the
deterministic loop (hil/edge_loop.py) so the core holds a full-lap map, then, on the second lap,
times each detection message through `on_detections` (decode, triangulation, FastSLAM update)
and the next `tick` (pose, policy, supervisor, frames): what the car spends between a camera
frame arriving and the CAN frames that answer it. One core (the numeric libraries pinned);
p50/p99 over the frames of the timed stretch. Beside it, the same with the policy alone
(`tick` without a new detection) as the in-process baseline.

    python bench/edge.py [--frames 300] [--profile ads-dv] [--json]

--json prints {"p50_ms", "p99_ms", "tick_only_p50_ms", "tick_only_p99_ms", "frames", "landmarks", "particles"}.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)
import argparse
import json
import time

import numpy as np

from edge.policy.runner import PurePursuitPolicy
from edge.profile import load_profile
from edge.runtime.core import CoreConfig
from hil.edge_loop import run_edge_direct
from hil.trackio import load_track
from hil.tracks import DEFAULT_TRACK


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--profile", default="ads-dv")
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    prof = load_profile(a.profile)
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    lat, tick_only, state = [], [], {"timing": False}

    def tamper(t, kind, item):
        return item

    def stop_when(world, core, vcu):
        if not state["timing"] and core.laps.laps >= 1:
            state["timing"] = True
            orig_det, orig_tick = core.on_detections, core.tick
            pending = {"t0": None}

            def on_det(t, payload):
                pending["t0"] = time.perf_counter()
                return orig_det(t, payload)

            def tick(t):
                t0 = time.perf_counter()
                out = orig_tick(t)
                now = time.perf_counter()
                if pending["t0"] is not None:
                    lat.append(now - pending["t0"])
                    pending["t0"] = None
                else:
                    tick_only.append(now - t0)
                return out

            core.on_detections, core.tick = on_det, tick
        return len(lat) >= a.frames

    run = run_edge_direct(track, prof, PurePursuitPolicy(prof), laps=3, seed=0, tamper=tamper,
                          core_cfg=CoreConfig(laps=3, particles=a.particles), stop_when=stop_when)
    lm = int(run.core.slam.best_map()["xy"].shape[0])
    ms = np.array(lat) * 1e3
    tk = np.array(tick_only) * 1e3
    res = {"p50_ms": round(float(np.median(ms)), 3), "p99_ms": round(float(np.percentile(ms, 99)), 3),
           "tick_only_p50_ms": round(float(np.median(tk)), 3), "tick_only_p99_ms": round(float(np.percentile(tk, 99)), 3),
           "frames": len(ms), "landmarks": lm, "particles": a.particles, "profile": a.profile}
    if a.json:
        print(json.dumps(res))
    else:
        print(f"edge core, {a.profile}, {a.particles} particles, map of {lm} landmarks, {len(ms)} frames on one core")
        print(f"detection in -> CAN out: p50 {res['p50_ms']} ms, p99 {res['p99_ms']} ms (goal p99 <= 10 ms)")
        print(f"tick alone (policy, supervisor, frames): p50 {res['tick_only_p50_ms']} ms, p99 {res['tick_only_p99_ms']} ms")


if __name__ == "__main__":
    main()
