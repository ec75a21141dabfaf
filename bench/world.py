"""Benchmark: car-steps per second of the dynamic vehicle model, vectorised over N cars.

One car-step = one world step (profile `sim.dt_s`, 10 ms) including its integration substeps.
Runs on one core (set OMP_NUM_THREADS=1 etc. before numpy loads, done below). Prints, for 1, 64
and 1024 cars, the median over repeats of the compiled kernel (the default) and of the numpy
reference implementation of the same equations run in the same process, with their ratio.

    python bench/world.py [--profile ads-dv] [--repeats 7] [--json]

--json prints a list of {"cars", "car_steps_per_s", "numpy_car_steps_per_s", "ratio"}.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from edge.profile import load_profile  # noqa: E402
from hil.vehicle import CarState, Command, VehicleModel  # noqa: E402


def rate(model: VehicleModel, n: int, steps: int, repeats: int) -> float:
    rng = np.random.default_rng(0)
    p = model.profile
    cmd = Command(steer_rad=rng.uniform(-0.3, 0.3, n),
                  torque_nm=rng.uniform(0.0, 0.5, n) * p.max_drive_force_n * p.vehicle.wheel_radius_m,
                  brake=np.zeros(n))
    results = []
    for _ in range(repeats):
        s = CarState.at(np.zeros((n, 3)), rng.uniform(0.0, 0.5 * p.max_speed_mps, n))
        model.step(s, cmd)  # warm (and, the first time, compile)
        t0 = time.perf_counter()
        for _ in range(steps):
            model.step(s, cmd)
        results.append(n * steps / (time.perf_counter() - t0))
    return statistics.median(results)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="ads-dv")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    profile = load_profile(args.profile)
    fast = VehicleModel(profile, "dynamic")
    ref = VehicleModel(profile, "dynamic", backend="numpy")
    rows = []
    for n in (1, 64, 1024):
        steps = max(50, 200_000 // n)
        a = rate(fast, n, steps, args.repeats)
        b = rate(ref, n, max(20, steps // 10), args.repeats)
        rows.append({"cars": n, "car_steps_per_s": round(a, 1), "numpy_car_steps_per_s": round(b, 1),
                     "ratio": round(a / b, 2), "backend": fast.backend})
    if args.json:
        print(json.dumps(rows))
        return
    print(f"dynamic model, profile {profile.name}, {profile.sim.substeps} substeps per {profile.sim.dt_s * 1e3:.0f} ms step, "
          f"one core, median of {args.repeats}")
    print(f"{'cars':>6} {'car-steps/s':>14} {'numpy ref':>14} {'ratio':>7}")
    for r in rows:
        print(f"{r['cars']:>6} {r['car_steps_per_s']:>14,.0f} {r['numpy_car_steps_per_s']:>14,.0f} {r['ratio']:>6.1f}x")


if __name__ == "__main__":
    main()
