"""Soak: one long trackdrive with the edge daemon driving, watching its memory and its tick.

The README's demo (the HIL in lock-step, the edge daemon with the shipped model on SLAM's map,
its drive log written) run for `--sim-hours` of simulated time on one track. Every `--sample-s`
of sim time, inside the daemon's own thread (so it sees a quiet core), it samples:

- `rss`: the process's resident set (/proc/self/statm). python-can's `virtual` bus is in-process
  only, so the HIL shares this process: the figure is an upper bound on the daemon's own growth
  (the HIL keeps its driven path at 1 Hz here, so it does not grow with the drive);
- `heap`: the bytes of every Python object (numpy arrays' buffers included) reachable from the
  daemon object: the daemon's own memory, whoever shares the process. It has bounded parts that
  fill after the first lap (the back end's history, `smooth_max_frames`, ~5 min; the codec's
  frame caches, cleared at 4096 entries), so beside its growth since the first lap the bench
  gives the growth of its peak from the first half of the samples after the first lap to the
  second: a leak's figure.

RSS growth is measured from the first sample after the first lap (start-up, warm-up and the
first map are behind it) to the largest later sample, and again from the sample at ten minutes
(half a shorter drive; the bounded buffers are full by then) to the largest later one: the
leak's figure, which sets the exit code (< 5 %, with the heap's second-half figure). The core's
tick is timed (perf_counter) in the first and in the last ten minutes the drive ran (however it
ended); the lap times (the car's own, from the edge core) give a trend (least-squares slope in
seconds per lap, first and last ten laps).

    python bench/soak.py [--sim-hours 1] [--profile rc-1-10] [--track FSG] [--policy onnx|pure-pursuit]
                         [--slam KEY=VALUE] [--json]

The drive ends early at a DNF (`dnf_reason`, `dnf_at_s`): a soak of the runtime needs a driver
that keeps lapping. With the map mapped on and on, neither driver laps FSG for an hour (the map's
twins, docs/results/reliability.md), so the soak's car maps, then localises: `map_freeze_laps=1`
(docs/slam.md) unless `--slam map_freeze_laps=0` says otherwise.

--json prints {"sim_s", "wall_s", "laps", "rss_mb_first_lap", "rss_growth_pct", "rss_growth_pct_after_10min", "heap_mb_first_lap",
"heap_growth_pct", "heap_peak_growth_pct_second_half", "tick_p50_ms_first10", "tick_p99_ms_first10", "tick_p50_ms_last10",
"tick_p99_ms_last10", "lap_s_first10", "lap_s_last10", "lap_slope_s_per_lap", "final_state",
"log_mb", "samples": [[sim_s, rss_mb, heap_mb, laps], ...]}.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)
import argparse
import gc
import json
import resource
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

from edge.profile import load_profile
from edge.slam.fastslam import SlamConfig
from hil.demo import run_demo
from hil.trackio import load_track
from hil.tracks import DEFAULT_TRACK

WINDOW_S = 600.0  # the first and last ten minutes (halves of a shorter drive)
PAGE = resource.getpagesize()
SKIP = (types.ModuleType, type, types.FunctionType, types.BuiltinFunctionType, types.MethodType,
        types.CodeType, types.FrameType)


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def reachable_bytes(root) -> int:
    """Bytes of the objects reachable from `root` (modules, classes, functions and frames are
    shared code, not the daemon's state, and are not followed)."""
    seen, stack, total = set(), [root], 0
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, SKIP):
            continue
        seen.add(id(obj))
        total += sys.getsizeof(obj)
        if isinstance(obj, np.ndarray) and obj.base is not None:
            stack.append(obj.base)  # a view: its memory is its base's
        stack.extend(gc.get_referents(obj))
    return total


class Probe:
    """Wraps the daemon core's tick: times it in the two windows, samples memory every sample_s."""

    def __init__(self, sim_s: float, sample_s: float):
        self.sim_s, self.sample_s = sim_s, sample_s
        self.window = min(WINDOW_S, sim_s / 2)
        n = int(self.window * 100 * 1.2) + 1000  # preallocated: the probe itself must not grow
        self.first, self.last, self.ring_t = np.zeros(n), np.zeros(n), np.full(n, -np.inf)
        self.n_first = self.n_last = 0
        self.samples: list[list[float]] = []
        self.next_sample = sample_s
        self.daemon = None

    def attach(self, daemon) -> None:
        self.daemon = daemon
        core = daemon.core
        orig = core.tick

        def tick(t):
            t0 = time.perf_counter()
            out = orig(t)
            ms = (time.perf_counter() - t0) * 1e3
            if t < self.window and self.n_first < len(self.first):
                self.first[self.n_first] = ms
                self.n_first += 1
            else:  # a ring of the latest ticks: the last window of the drive, however it ends
                self.last[self.n_last % len(self.last)] = ms
                self.ring_t[self.n_last % len(self.last)] = t
                self.n_last += 1
            if t >= self.next_sample:
                self.next_sample += self.sample_s
                self.samples.append([round(t, 1), rss_bytes() / 2**20, reachable_bytes(daemon) / 2**20, core.laps.laps])
            return out

        core.tick = tick


def growth(samples: list, col: int, from_s: float | None = None) -> tuple[float | None, float | None]:
    after = [s for s in samples if s[3] >= 1 and (from_s is None or s[0] >= from_s)]
    if len(after) < 2:
        return None, None
    base = after[0][col]
    return round(base, 2), round(100.0 * (max(s[col] for s in after[1:]) - base) / base, 2)


def peak_growth(samples: list, col: int) -> float | None:
    """The peak of the second half of the samples after the first lap against the first half's."""
    after = [s[col] for s in samples if s[3] >= 1]
    if len(after) < 2:
        return None
    a, b = after[: len(after) // 2], after[len(after) // 2:]
    return round(100.0 * (max(b) - max(a)) / max(a), 2)


def pct(a: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(a, q)), 4) if len(a) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-hours", type=float, default=1.0)
    ap.add_argument("--profile", default="rc-1-10")
    ap.add_argument("--track", default=DEFAULT_TRACK)
    ap.add_argument("--policy", choices=("onnx", "pure-pursuit"), help="default: the demo's (the shipped model)")
    ap.add_argument("--sample-s", type=float, default=60.0, help="sim seconds between memory samples")
    ap.add_argument("--log-dir", help="where the drive log goes (default: a temporary directory, removed)")
    ap.add_argument("--slam", metavar="KEY=VALUE", action="append", default=[],
                    help="a SlamConfig setting for the car (default: map_freeze_laps=1, map then localise)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    slam = {"map_freeze_laps": 1, **SlamConfig.parse_overrides(a.slam)}
    sim_s = a.sim_hours * 3600.0
    prof = load_profile(a.profile)
    track = load_track(a.track).scaled(prof.track.scale)
    probe = Probe(sim_s, a.sample_s)
    with tempfile.TemporaryDirectory(prefix="coneracer-soak-") as tmp:
        log_dir = a.log_dir or tmp
        t0 = time.perf_counter()
        res = run_demo(track, prof, a.profile, laps=1000, log_dir=log_dir, max_time_s=sim_s, policy=a.policy,
                       on_daemon=probe.attach, path_every=100, slam=slam)
        wall = time.perf_counter() - t0
        log_mb = sum(p.stat().st_size for p in Path(log_dir).rglob("*.mcap")) / 2**20
    laps = res["edge_lap_times_s"]
    rss0, rss_g = growth(probe.samples, 1)
    _, rss_late = growth(probe.samples, 1, probe.window)
    heap0, heap_g = growth(probe.samples, 2)
    heap_leak = peak_growth(probe.samples, 2)
    first = probe.first[:probe.n_first]
    end_t = float(probe.ring_t.max()) if probe.n_last else 0.0
    keep = probe.ring_t > max(end_t - probe.window, probe.window)  # the drive's last window, not overlapping the first
    last = probe.last[keep]
    out = {
        "sim_s": res["sim_time_s"], "wall_s": round(wall, 1), "profile": a.profile, "track": track.name,
        "policy": res["policy"], "slam": slam,
        "laps": len(laps), "rss_mb_first_lap": rss0, "rss_growth_pct": rss_g, "rss_growth_pct_after_10min": rss_late,
        "heap_mb_first_lap": heap0, "heap_growth_pct": heap_g,
        "heap_peak_growth_pct_second_half": heap_leak, "window_s": probe.window,
        "tick_p50_ms_first10": pct(first, 50), "tick_p99_ms_first10": pct(first, 99),
        "tick_p50_ms_last10": pct(last, 50), "tick_p99_ms_last10": pct(last, 99),
        "ticks_first10": len(first), "ticks_last10": len(last),
        "lap_s_first10": round(float(np.mean(laps[:10])), 3) if laps else None,
        "lap_s_last10": round(float(np.mean(laps[-10:])), 3) if laps else None,
        "lap_slope_s_per_lap": round(float(np.polyfit(np.arange(len(laps)), laps, 1)[0]), 5) if len(laps) >= 3 else None,
        "final_state": res["final_state"], "dnf_reason": res.get("dnf_reason"), "dnf_at_s": res.get("dnf_at_s"),
        "edge_fault": res["edge_fault"], "vcu_faults": res.get("faults"), "log_mb": round(log_mb, 1),
        "samples": [[s[0], round(s[1], 2), round(s[2], 2), s[3]] for s in probe.samples],
    }
    if a.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            if k != "samples":
                print(f"{k:>22}: {v}")
    sys.exit(0 if rss_late is not None and rss_late < 5.0 and heap_leak is not None and heap_leak < 5.0 else 1)


if __name__ == "__main__":
    main()
