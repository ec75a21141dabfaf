"""Benchmark: car-steps per second of the dynamic vehicle model and of race control, over N cars.

One car-step = one world step (profile `sim.dt_s`, 10 ms) including its integration substeps.
Runs on one core (set OMP_NUM_THREADS=1 etc. before numpy loads, done below). Prints, for 1, 64
and 1024 cars, the median over repeats of the compiled kernel (the default) and of the numpy
reference implementation of the same equations run in the same process, with their ratio; then
the same for race control's update (laps, off-track, cone hits, checkpoints, DNF) on FSG, the
cars weaving along the centreline.

    python bench/world.py [--profile ads-dv] [--repeats 7] [--json]

--json prints a list of {"cars", "car_steps_per_s", "numpy_car_steps_per_s", "ratio",
"race_updates_per_s", "numpy_race_updates_per_s", "race_ratio"}.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)
import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from edge.profile import load_profile  # noqa: E402
from hil.race import RaceControl  # noqa: E402
from hil.sensors import WheelSensors  # noqa: E402
from hil.trackio import load_track  # noqa: E402
from hil.tracks import DEFAULT_TRACK  # noqa: E402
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


def race_states(track, n: int, steps: int) -> list:
    """n cars along the centreline at 10-20 m/s, weaving up to a lane's width either side."""
    g = track.geometry()
    rng = np.random.default_rng(1)
    speed, amp, freq = rng.uniform(10, 20, n), rng.uniform(0, 1.0, n) * float(np.median(g.width)), rng.uniform(0.2, 1, n)
    out = []
    for k in range(steps):
        t = 0.01 * (k + 1)
        i = np.searchsorted(g.s, (speed * t) % g.length_m) % len(g.s)
        off = amp * np.sin(2 * np.pi * freq * t)
        hd = g.heading[i]
        out.append((t, CarState.at(np.column_stack([g.centreline[i, 0] - off * np.sin(hd),
                                                    g.centreline[i, 1] + off * np.cos(hd), hd]))))
    return out


def race_rate(track, profile, backend: str, n: int, states: list, repeats: int) -> float:
    v = profile.vehicle
    wheels = WheelSensors(profile, 1, np.random.default_rng(0)).pos  # the world's wheel centres
    results = []
    for _ in range(repeats):
        rc = RaceControl(track, n, 100, (v.length_m, v.width_m), wheels, profile.track.cone_radius_m, backend=backend)
        rc.reset(states[0][1].x, states[0][1].y)
        rc.update(states[0][0], states[0][1])  # warm
        t0 = time.perf_counter()
        for t, st in states[1:]:
            rc.update(t, st)
        results.append(n * (len(states) - 1) / (time.perf_counter() - t0))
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
    track = load_track(DEFAULT_TRACK).scaled(profile.track.scale)
    rows = []
    for n in (1, 64, 1024):
        steps = max(50, 200_000 // n)
        a = rate(fast, n, steps, args.repeats)
        b = rate(ref, n, max(20, steps // 10), args.repeats)
        states = race_states(track, n, max(20, 20_000 // n))
        ra = race_rate(track, profile, "numba", n, states, args.repeats)
        rb = race_rate(track, profile, "numpy", n, states[: max(10, len(states) // 5)], args.repeats)
        rows.append({"cars": n, "car_steps_per_s": round(a, 1), "numpy_car_steps_per_s": round(b, 1),
                     "ratio": round(a / b, 2), "backend": fast.backend, "race_updates_per_s": round(ra, 1),
                     "numpy_race_updates_per_s": round(rb, 1), "race_ratio": round(ra / rb, 2)})
    if args.json:
        print(json.dumps(rows))
        return
    print(f"dynamic model, profile {profile.name}, {profile.sim.substeps} substeps per {profile.sim.dt_s * 1e3:.0f} ms step, "
          f"one core, median of {args.repeats}")
    print(f"{'cars':>6} {'car-steps/s':>14} {'numpy ref':>14} {'ratio':>7}")
    for r in rows:
        print(f"{r['cars']:>6} {r['car_steps_per_s']:>14,.0f} {r['numpy_car_steps_per_s']:>14,.0f} {r['ratio']:>6.1f}x")
    print(f"race control on {track.name}, car-updates/s, one core, median of {args.repeats}")
    print(f"{'cars':>6} {'kernel':>14} {'numpy ref':>14} {'ratio':>7}")
    for r in rows:
        print(f"{r['cars']:>6} {r['race_updates_per_s']:>14,.0f} {r['numpy_race_updates_per_s']:>14,.0f} {r['race_ratio']:>6.1f}x")


if __name__ == "__main__":
    main()
