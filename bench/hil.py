"""Benchmark: lock-step HIL speed with the protocol in the loop (simulated s per wall s).

Runs the built-in truth AI through the ADS-DV protocol over python-can's virtual bus on the
built-in FSG layout (one core) and reports the median over repeats.

    python bench/hil.py [--profile ads-dv] [--laps 1] [--repeats 3] [--json]

--json prints {"x_realtime", "sim_s", "runs"}.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402

from edge.profile import load_profile  # noqa: E402
from hil.cli import DEFAULT_TRACK  # noqa: E402
from hil.lockstep import run_lockstep  # noqa: E402
from hil.trackio import load_track  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="ads-dv")
    ap.add_argument("--laps", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    p = load_profile(args.profile)
    track = load_track(DEFAULT_TRACK).scaled(p.track.scale)
    runs = [run_lockstep(track, p, laps=args.laps, can_spec=f"virtual:bench{i}").result for i in range(args.repeats)]
    x = statistics.median(r["x_realtime"] for r in runs)
    out = {"x_realtime": x, "sim_s": runs[0]["sim_time_s"], "runs": [r["x_realtime"] for r in runs]}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"lock-step HIL, {p.name}, FSG, {args.laps} lap(s) ({out['sim_s']} simulated s): "
              f"median {x}x real time over {args.repeats} runs {out['runs']}")


if __name__ == "__main__":
    main()
