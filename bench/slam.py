"""Benchmark: FastSLAM 2.0 update time (compiled kernel), against its numpy path and a per-particle Python loop.

For (particles, visible observations, map size) = (100, 30, 300), (500, 30, 300), (100, 60, 600)
it builds a filter whose particles already hold the map, then times one update (the observations
of one camera frame, after one odometry step) on one core; median and p99 over repeats (after a
warm-up: numba compiles on the first call). Beside it: the same filter through the numpy
reference path (`use_numba=False`, one numpy pass per observation over all particles), and the
baseline, the same update run particle by particle in a Python loop: one single-particle filter
per particle (the numpy code with N = 1), the way a plain implementation iterates.

    python bench/slam.py [--repeats 30] [--json]

--json prints a list of {"particles", "observations", "landmarks", "median_ms", "p99_ms",
"numpy_median_ms", "baseline_median_ms"}.
"""

from __future__ import annotations

import _path  # noqa: F401  (first: import path and one-core pinning)
import argparse
import json
import time

import numpy as np

from edge.slam.fastslam import FastSlam, SlamConfig

CASES = ((100, 30, 300), (500, 30, 300), (100, 60, 600))


def make(particles: int, landmarks: int, seed: int = 0, use_numba: bool = True) -> tuple[FastSlam, np.ndarray]:
    rng = np.random.default_rng(seed)
    cfg = SlamConfig(particles=particles, max_range_m=15.0, seed=seed, use_numba=use_numba)
    slam = FastSlam(cfg)
    while slam.capacity < landmarks:
        slam._grow()
    world = np.column_stack([rng.uniform(-60, 60, landmarks), rng.uniform(-60, 60, landmarks)])
    slam.lm[:, :landmarks] = world + rng.normal(0, 0.05, (particles, landmarks, 2))
    slam.lm_cov[:, :landmarks] = np.eye(2) * 0.02
    slam.lm_colour[:, :landmarks] = rng.integers(0, 2, landmarks)
    slam.active[:, :landmarks] = True
    slam.lm_exist[:, :landmarks] = 5.0
    slam.predict(0.0, 0.0, 0.0)
    # the map was last seen a lap ago (1 km of driving): every frame also runs the loop-closure
    # search, as on the second lap (its worst case; on the first lap it is skipped)
    slam.odo_m = 1000.0
    return slam, world


def frame(slam: FastSlam, world: np.ndarray, k: int, rng) -> tuple:
    """k observations of the nearest mapped cones from a random pose, in the car frame."""
    pose = np.array([rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(-np.pi, np.pi)])
    d = world - pose[:2]
    near = np.argsort(np.hypot(d[:, 0], d[:, 1]))[:k]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    xy = np.column_stack([c * d[near, 0] + s * d[near, 1], -s * d[near, 0] + c * d[near, 1]])
    xy += rng.normal(0, 0.05, xy.shape)
    cov = np.tile(np.eye(2) * 0.01, (k, 1, 1))
    return pose, xy, cov, slam.lm_colour[0, near].copy()


def time_update(slam: FastSlam, world, k: int, repeats: int, rng) -> list[float]:
    out = []
    for r in range(repeats):
        pose, xy, cov, col = frame(slam, world, k, rng)
        slam.pose[:] = pose
        slam.logw[:] = 0.0
        t = (r + 1) * 0.04
        slam.predict(0.0, 0.0, t)
        t0 = time.perf_counter()
        slam.update(xy, cov, col, t=t)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for n, k, m in CASES:
        rng = np.random.default_rng(1)
        slam, world = make(n, m)
        time_update(slam, world, k, 2, np.random.default_rng(99))  # warm-up: numba's first call compiles
        times = time_update(slam, world, k, args.repeats, rng)
        # the same filter through the numpy reference path (one numpy pass per observation)
        ref, _ = make(n, m, use_numba=False)
        ref_times = time_update(ref, world, k, max(5, args.repeats // 3), np.random.default_rng(1))
        # baseline: one single-particle filter per particle, updated in a Python loop (numpy, no kernel)
        singles = [make(1, m, seed=i, use_numba=False)[0] for i in range(n)]
        base = []
        for r in range(max(3, args.repeats // 10)):
            pose, xy, cov, col = frame(slam, world, k, rng)
            t0 = time.perf_counter()
            for f in singles:
                f.pose[:] = pose
                f.predict(0.0, 0.0, (r + 1) * 0.04)
                f.update(xy, cov, col, t=(r + 1) * 0.04)
            base.append((time.perf_counter() - t0) * 1e3)
        rows.append({"particles": n, "observations": k, "landmarks": m,
                     "median_ms": round(float(np.median(times)), 2), "p99_ms": round(float(np.percentile(times, 99)), 2),
                     "numpy_median_ms": round(float(np.median(ref_times)), 2),
                     "baseline_median_ms": round(float(np.median(base)), 2)})
    if args.json:
        print(json.dumps(rows))
        return
    print("FastSLAM 2.0 update, one core (compiled kernel vs numpy path vs per-particle loop)")
    print(f"{'particles':>9} {'obs':>4} {'map':>5} {'median ms':>10} {'p99 ms':>8} {'numpy ms':>9} {'loop ms':>9} {'vs loop':>8}")
    for r in rows:
        print(f"{r['particles']:>9} {r['observations']:>4} {r['landmarks']:>5} {r['median_ms']:>10.2f} {r['p99_ms']:>8.2f} "
              f"{r['numpy_median_ms']:>9.2f} {r['baseline_median_ms']:>9.1f} {r['baseline_median_ms'] / r['median_ms']:>7.1f}x")


if __name__ == "__main__":
    main()
