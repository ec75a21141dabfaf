"""Pure pursuit (ground truth) on every real circuit with both profiles: the table in docs/results/measured.md.

    python bench/circuits.py [--tracks ../shared/tracks] [--laps 2] [--json]

Prints a markdown table: lap times, off-track excursions, cones hit, simulation steps per second.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)
import argparse
import json
from pathlib import Path

from edge.profile import load_profile
from hil.sim import run_sim
from hil.trackio import track_files, load_track
from hil.validate import validate_track


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", default=str(Path(__file__).resolve().parents[2] / "shared" / "tracks"))
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--profiles", nargs="+", default=["ads-dv", "rc-1-10"])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for name in args.profiles:
        profile = load_profile(name)
        for path in track_files(args.tracks):
            track = load_track(path).scaled(profile.track.scale)
            errors = validate_track(track, profile.track.min_width_m)
            if errors:
                rows.append({"profile": name, "track": path.name, "valid": False, "error": errors[0]})
                continue
            r = run_sim(track, profile, laps=args.laps, stereo=False, record=False).result
            rows.append({"profile": name, "track": path.name, "valid": True, **{k: r[k] for k in (
                "laps_completed", "lap_times_s", "off_track", "cones_hit", "sim_steps_per_s", "track_length_m")}})
    if args.json:
        print(json.dumps(rows))
        return
    print("| track | profile | length m | laps | lap times s | off-track | cones hit | steps/s |")
    print("|---|---|---:|---:|---|---:|---:|---:|")
    for r in rows:
        if not r["valid"]:
            print(f"| {r['track']} | {r['profile']} | | | not a circuit: {r['error'][:60]}... | | | |")
            continue
        times = ", ".join(f"{t:.2f}" for t in r["lap_times_s"])
        print(f"| {r['track']} | {r['profile']} | {r['track_length_m']:.1f} | {r['laps_completed']} | {times} | "
              f"{r['off_track']} | {r['cones_hit']} | {r['sim_steps_per_s']:.0f} |")


if __name__ == "__main__":
    main()
