"""Fuzz the edge core's input handlers: malformed CAN frames and zenoh payloads, counted.

An `EdgeCore` (rc-1-10, pure pursuit, 100 particles) takes --can-frames fuzzed CAN frames and
--payloads fuzzed detection, IMU and e-stop payloads (hil/attack.py: mutations of valid
messages, extreme values, deep nesting, huge arrays, random bytes), interleaved with valid
driving periods and ticks. A handler that raises is an escape; an AI2VCU output outside the safety
limits (steering past its maximum, torque with brake, a non-finite signal or pose) is a violation.
Beside it, as the in-process baseline, the same number of valid driving periods alone.

    python bench/fuzz.py [--can-frames 1000000] [--payloads 100000] [--seed 0] [--json]

--json prints {can_frames, payloads, escaped, limit_violations, slowest_handler_ms (CPU time of
the slowest handler call: its own work), slowest_handler_wall_ms (wall time, which a busy machine's
preemption adds to), slowest_handler, bad_counted, ticks, baseline_tick_p99_ms, by_handler_max_ms,
first_escape, first_violation, wall_s, prefaulted}. Exit 1 when anything escaped or a limit broke.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)
import argparse
import gc
import json
import sys
import time

import numpy as np

from edge.policy.runner import PurePursuitPolicy
from edge.profile import load_profile
from edge.runtime.core import CoreConfig, EdgeCore
from edge.runtime.memory import prefault_heap, slam_bytes
from hil.attack import hammer


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--can-frames", type=int, default=1_000_000)
    ap.add_argument("--payloads", type=int, default=100_000)
    ap.add_argument("--profile", default="rc-1-10")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-prefault", action="store_true", help="leave the heap as it is (the daemon touches it first)")
    ap.add_argument("--dump-slowest", metavar="FILE", help="write the slowest call's payload here")
    a = ap.parse_args()
    prof = load_profile(a.profile)
    pol = PurePursuitPolicy(prof)
    # warm the compiled kernels and first-call costs outside the timed handlers
    hammer(EdgeCore(prof, pol, CoreConfig()), np.random.default_rng(99), 200, 200)
    # baseline: valid driving periods alone, their tick time
    base = EdgeCore(prof, pol, CoreConfig())
    ticks = []
    c = base.codec
    for i in range(2000):
        t = i * 0.01
        base.on_can(t, c.encode("VCU2AI_Status", {"handshake": i % 2, "as_state": 3, "ami_state": 4}, t))
        t0 = time.perf_counter()
        base.tick(t)
        ticks.append(time.perf_counter() - t0)
    core = EdgeCore(prof, pol, CoreConfig(seed=a.seed))
    # as the edge daemon does before its loop: the heap SLAM's full map needs, touched now
    # (edge/runtime/memory.py), and start-up's objects frozen out of the garbage collector's way
    prefaulted = not a.no_prefault and prefault_heap(slam_bytes(core.slam.cfg.particles, core.slam.cfg.max_landmarks))
    gc.collect()
    gc.freeze()
    wall0 = time.perf_counter()
    rep = hammer(core, np.random.default_rng(a.seed), a.can_frames, a.payloads)
    res = rep.as_dict()
    if a.dump_slowest and rep.slowest_input is not None:
        with open(a.dump_slowest, "wb") as f:
            f.write(rep.slowest_input)
    res.update(baseline_tick_p99_ms=round(float(np.percentile(ticks, 99)) * 1e3, 3),
               wall_s=round(time.perf_counter() - wall0, 1), profile=a.profile, seed=a.seed, prefaulted=prefaulted)
    if a.json:
        print(json.dumps(res))
    else:
        print(f"fuzz: {rep.can_frames} CAN frames, {rep.payloads} payloads into the core ({a.profile}), {res['wall_s']} s")
        print(f"escaped {rep.escaped}, limit violations {rep.limit_violations}, counted as bad {rep.bad_counted}")
        print(f"slowest handler call {rep.slowest_handler_ms} ms of CPU ({rep.slowest_handler}; goal <= 20 ms), "
              f"{rep.slowest_handler_wall_ms} ms of wall time; a valid tick's p99 {res['baseline_tick_p99_ms']} ms")
        for k in ("first_escape", "first_violation"):
            if res[k]:
                print(f"{k}: {res[k]}")
    return 1 if rep.escaped or rep.limit_violations else 0


if __name__ == "__main__":
    sys.exit(main())
