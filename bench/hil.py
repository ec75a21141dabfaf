"""Benchmark: lock-step HIL speed with the protocol in the loop (simulated s per wall s).

Runs the built-in truth AI through the ADS-DV protocol over the in-process virtual bus
(`virtual:NAME`, hil.bus.InProcessBus) on the built-in FSG layout (one core) and reports the
median over repeats; alternating with those runs, the same over python-can's plain virtual bus
(which deep-copies every frame it delivers) as the in-process baseline, and the ratio.

    python bench/hil.py [--profile ads-dv] [--laps 1] [--repeats 3] [--no-baseline] [--json]

--json prints {"x_realtime", "sim_s", "runs", "baseline_x_realtime", "baseline_runs", "ratio"}.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)
import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402

import can  # noqa: E402

import hil.lockstep as lockstep  # noqa: E402
from edge.profile import load_profile  # noqa: E402
from hil.lockstep import run_lockstep  # noqa: E402
from hil.trackio import load_track  # noqa: E402
from hil.tracks import DEFAULT_TRACK  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="ads-dv")
    ap.add_argument("--laps", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-baseline", action="store_true", help="skip the python-can plain virtual bus runs")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    p = load_profile(args.profile)
    track = load_track(DEFAULT_TRACK).scaled(p.track.scale)
    ours = lockstep.open_bus

    def plain(spec, **kw):  # python-can's own virtual interface on the same channel
        return can.Bus(interface="virtual", channel=spec.partition(":")[2], receive_own_messages=False)

    runs, base = [], []
    for i in range(args.repeats):
        lockstep.open_bus = ours
        runs.append(run_lockstep(track, p, laps=args.laps, can_spec=f"virtual:bench{i}").result)
        if not args.no_baseline:
            lockstep.open_bus = plain
            base.append(run_lockstep(track, p, laps=args.laps, can_spec=f"virtual:base{i}").result)
    lockstep.open_bus = ours
    x = statistics.median(r["x_realtime"] for r in runs)
    out = {"x_realtime": x, "sim_s": runs[0]["sim_time_s"], "runs": [r["x_realtime"] for r in runs]}
    if base:
        bx = statistics.median(r["x_realtime"] for r in base)
        out.update(baseline_x_realtime=bx, baseline_runs=[r["x_realtime"] for r in base], ratio=round(x / bx, 3))
    if args.json:
        print(json.dumps(out))
    else:
        print(f"lock-step HIL, {p.name}, FSG, {args.laps} lap(s) ({out['sim_s']} simulated s): "
              f"median {x}x real time over {args.repeats} runs {out['runs']}")
        if base:
            print(f"  python-can's plain virtual bus, same process: median {out['baseline_x_realtime']}x "
                  f"{out['baseline_runs']}; ratio {out['ratio']}")


if __name__ == "__main__":
    main()
