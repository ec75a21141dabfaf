"""SLAM against the truth: drive with ground-truth pure pursuit, run the car's FastSLAM on the
simulated sensors, and measure pose and map errors (what `coneracer slam eval` prints).

Odometry for SLAM: speed from the rear (unsteered) wheels' rpm, yaw rate from the IMU less its
bias (learnt while the car stands for `standstill_s` at the start, as an FS car waits in
AS_READY; edge.sensors.imu.GyroBias, the car's own), or v tan(steer) / L without an IMU. Errors are
measured from the moment the car moves. Camera frames arrive after their latency; SLAM is advanced through
the odometry up to each frame's capture stamp before the frame is applied, so the filter never
mixes a late frame with a newer pose. Dead reckoning integrates the same odometry alone.

`oracle_every=N` (`--oracle N`) adds a bound for the same measurements, odometry model and noise
model, free of association errors: the back end's pose graph (`edge.slam.pose_graph.solve`: every frame's odometry with
the filter's own covariance, every observation with the stereo covariance) given the true cone of
each observation, solved over all frames up to t at every N-th frame t once the car moves. The
error at t is what a smoother that never misassociates and re-solves the whole drive each time
would make in real time (`oracle_pose_rmse_m`, `oracle_pose_max_m`; the filter's own error at the
same frames beside it, `pose_rmse_at_oracle_frames_m`). The solve over the whole drive gives the
map bound (`oracle_map_rmse_m`, every cone observed) and the smoothed path's error
(`oracle_path_rmse_m`, which no car has while driving).
"""

from __future__ import annotations

import math
import time

import numpy as np

from edge.profile import Profile
from edge.sensors.imu import GyroBias
from edge.sensors.stereo import StereoTriangulator
from edge.slam.fastslam import FastSlam, SlamConfig
from edge.slam.odometry import check_slip_model, side_slip
from hil.sim import TruthDriver
from hil.track import Track
from hil.vehicle import Command
from hil.world import World


def odometry(profile: Profile, wheels: dict, gyro: GyroBias | None = None,
             standstill: bool = False, slip_model: str = "kinematic") -> tuple[float, float, float, bool]:
    """(speed, yaw rate, side slip, whether the yaw rate is a gyro's with its bias learnt) from the
    wheel sensors, the IMU and the measured steering."""
    veh = profile.vehicle
    v = float(np.mean(wheels["wheel_rpm"][0, 2:])) * 2 * math.pi / 60.0 * veh.wheel_radius_m
    steer = float(wheels["steer_rad"][0])
    learnt = False
    if "yaw_rate_radps" in wheels:
        w = float(wheels["yaw_rate_radps"][0])
        if gyro is not None:
            gyro.update(w, standstill)
            w = gyro.correct(w)
            learnt = gyro.learnt
    else:
        w = v * math.tan(steer) / veh.wheelbase_m
    beta = side_slip(profile, v, w, steer, slip_model)
    return v, w, beta, learnt


def run_slam_eval(track: Track, profile: Profile, laps: int = 2, seed: int = 0, particles: int = 100,
                  record: bool = True, standstill_s: float = 5.0, slip_model: str = "kinematic",
                  slam: dict | None = None, oracle_every: int = 0) -> dict:
    """slam: SlamConfig overrides (as CoreConfig.slam); oracle_every: see the module's doc (0: off)."""
    check_slip_model(slip_model)
    world = World(track, profile, laps=laps, seed=seed, stereo=True)
    if oracle_every:
        world.stereo[0].truth_ids = {}
    oracle_ids, oracle_truth, oracle_moving = [], [], []  # per frame given to SLAM
    driver = TruthDriver(track, profile)
    start = world.state.pose()[0].copy()
    slam = FastSlam(SlamConfig.for_profile(profile, particles=particles, seed=seed,
                                           **SlamConfig.parse_overrides(slam or {})), start_pose=start)
    tri = StereoTriangulator(profile)
    slam.predict(0.0, 0.0, 0.0)
    odo: list[tuple[float, float, float, float, bool]] = []  # (t, v, yaw rate, slip, gyro) not yet given to SLAM
    truth = {0: start.copy()}
    dr = start.copy()
    dr_err, errs, times, dr_at_frames = [], [], [], []
    dr_hist = {0: start.copy()}
    assoc_total = assoc_wrong = 0
    cones = world.cones
    slam_path, dr_path, true_path = [], [], []
    wall = time.perf_counter()
    slam_wall = 0.0
    gyro = GyroBias()
    world.race.stall_s += standstill_s
    if world.race.max_time_s is not None:
        world.race.max_time_s += standstill_s
    while not world.done[0]:
        st = world.state
        still = world.t < standstill_s
        if still:  # AS_READY: brakes on, the car sees the cones and learns its gyro's bias
            steer, torque, brake = 0.0, np.zeros(1), np.ones(1)
        else:
            steer, accel = driver(st.pose()[0], float(st.vx[0]))
            torque, brake = world.vehicle.accel_to_command(np.array([accel]), st.vx)
        out = world.step(Command(steer_rad=steer, torque_nm=torque, brake=brake))
        k = world.steps
        truth[k] = world.state.pose()[0].copy()
        v, w, beta, learnt = odometry(profile, out.wheels, gyro, standstill=still, slip_model=slip_model)
        odo.append((out.t, v, w, beta, learnt))
        # dead reckoning with the same odometry
        dr[0] += v * world.dt * math.cos(dr[2] + 0.5 * w * world.dt + beta)
        dr[1] += v * world.dt * math.sin(dr[2] + 0.5 * w * world.dt + beta)
        dr[2] += w * world.dt
        true_now = truth[k]
        if not still:
            dr_err.append(math.hypot(dr[0] - true_now[0], dr[1] - true_now[1]))
        dr_hist[k] = dr.copy()
        for _, frame in out.detections:
            t0 = time.perf_counter()
            while odo and odo[0][0] <= frame.stamp_s + 1e-9:
                tt, vv, ww, bb, gg = odo.pop(0)
                slam.predict(vv, ww, tt, bb, gyro=gg)
            obs = tri.observe(frame)
            slam.update(obs.xy, obs.cov, obs.colour, t=frame.stamp_s)
            slam_wall += time.perf_counter() - t0
            if oracle_every:
                oracle_ids.append(world.stereo[0].truth_ids.pop(frame.seq)[obs.index])
                oracle_truth.append(truth[int(round(frame.stamp_s / world.dt))].copy())
                oracle_moving.append(frame.stamp_s >= standstill_s)
            if frame.stamp_s < standstill_s:
                continue  # errors count from the moment the car moves
            est, _ = slam.estimate()
            ks = int(round(frame.stamp_s / world.dt))
            tp = truth[ks]
            errs.append(math.hypot(est[0] - tp[0], est[1] - tp[1]))
            dr_at_frames.append(math.hypot(dr_hist[ks][0] - tp[0], dr_hist[ks][1] - tp[1]))
            times.append(frame.stamp_s)
            if record:
                slam_path.append(est.copy())
                true_path.append(tp.copy())
                dr_path.append(dr.copy())
            # association against the truth, for the most likely particle
            if len(obs) and getattr(slam, "last_matched", None) is not None:
                best = int(np.argmax(slam.logw))
                c, s = math.cos(tp[2]), math.sin(tp[2])
                obs_world = tp[:2] + obs.xy @ np.array([[c, s], [-s, c]])
                for j, kk in enumerate(slam.last_matched[:, best]):
                    if kk < 0:
                        continue
                    lm = slam.lm[best, kk]
                    assoc_total += 1
                    if np.argmin(np.linalg.norm(cones - lm, axis=1)) != np.argmin(np.linalg.norm(cones - obs_world[j], axis=1)):
                        assoc_wrong += 1
    wall = time.perf_counter() - wall
    tol = 1.0 * profile.track.scale

    def map_error(m):
        if not len(m["xy"]):
            return float("nan")
        near = np.linalg.norm(m["xy"][:, None, :] - cones[None, :, :], axis=-1).min(axis=1)
        return round(float(np.sqrt(np.mean(near[near < tol] ** 2))), 4) if (near < tol).any() else float("nan")

    # the drive is over: as the car does at the end of its mission, the whole drive solved once
    # more (FastSlam.finish); the map before it is the one the car drove its last metres on
    online_map = map_error(slam.best_map())
    slam.finish(wait=True)
    m = slam.best_map()
    d = np.linalg.norm(m["xy"][:, None, :] - cones[None, :, :], axis=-1) if len(m["xy"]) else np.zeros((0, len(cones)))
    nearest = d.argmin(axis=1) if len(d) else np.zeros(0, int)
    near_d = d.min(axis=1) if len(d) else np.zeros(0)
    good = near_d < tol
    # cones the car passed close enough to see
    path = np.array([truth[i][:2] for i in range(0, world.steps + 1, 10)])
    seen_range = 0.6 * profile.sensors.max_range_m
    passed = np.array([np.min(np.linalg.norm(path - cpos, axis=1)) < seen_range for cpos in cones])
    mapped = np.zeros(len(cones), bool)
    mapped[nearest[good]] = True
    errs_a = np.array(errs) if errs else np.zeros(1)
    # "final": at the last frame SLAM has processed, against the truth and dead reckoning then
    final_err = float(errs_a[-1])
    final_dr = dr_at_frames[-1] if dr_at_frames else 0.0
    res = {
        "track": track.name, "profile": profile.name, "particles": particles, "seed": seed, "laps": laps,
        "laps_completed": world.race.result(0)["laps_completed"],
        "pose_rmse_m": round(float(np.sqrt(np.mean(errs_a**2))), 4),
        "final_pose_error_m": round(final_err, 4),
        "dead_reckoning_rmse_m": round(float(np.sqrt(np.mean(np.square(dr_err)))), 4),
        "dead_reckoning_final_m": round(final_dr, 4),
        "map_rmse_m": map_error(m),
        "map_rmse_before_finish_m": online_map,
        "landmarks": int(len(m["xy"])),
        "false_landmarks": int((~good).sum()),
        "missed_cones": int((passed & ~mapped).sum()),
        "cones_passed": int(passed.sum()),
        "association_error_rate": round(assoc_wrong / assoc_total, 4) if assoc_total else 0.0,
        "diverged": bool(errs_a.max() > 2.0 * profile.track.scale or not slam.health.healthy),
        "max_pose_error_m": round(float(errs_a.max()), 4),
        "frames": len(errs),
        "slam_ms_per_frame": round(1e3 * slam_wall / max(len(errs), 1), 3),
        "wall_s": round(wall, 2),
        "health": slam.health.as_dict(),
        "gyro_bias_radps": round(gyro.bias, 6), "gyro_bias_true_radps": round(float(world.wheels.bias[0]), 6),
    }
    if oracle_every:
        res.update(oracle_bound(slam.history(), oracle_ids, np.array(oracle_truth), np.array(oracle_moving), cones,
                                int(oracle_every), errs_a))
    if record:
        res["_paths"] = {"slam": np.array(slam_path), "truth": np.array(true_path), "dead_reckoning": np.array(dr_path),
                         "times": np.array(times), "errors": errs_a, "map": m, "cones": cones}
    return res


def oracle_bound(hist: dict, ids: list, truth: np.ndarray, moving: np.ndarray, cones: np.ndarray, every: int,
                 slam_errors: np.ndarray) -> dict:
    """The bound of `oracle_every` (module doc). hist: FastSlam.history(); ids: per frame, the true cone
    of each observation SLAM was given (-1: false positive); truth (K, 3): the true pose per frame;
    moving (K,): frames errors count at; slam_errors: SLAM's error at those frames, in order."""
    from edge.slam.pose_graph import SmootherConfig, solve

    k = len(hist["obs"])
    if hist["forgotten"] or k != len(ids) or any(len(o[0]) != len(i) for o, i in zip(hist["obs"], ids)):
        from edge.errors import ConeracerError

        raise ConeracerError("--oracle: SLAM's history does not hold every frame of the drive (longer than "
                             "smooth_max_frames, or frames refused): drive fewer laps or raise --slam smooth_max_frames")
    frame_of = np.concatenate([np.full(len(i), f) for f, i in enumerate(ids)]).astype(np.int64)
    cone = np.concatenate(ids).astype(np.int64)
    z = np.concatenate([o[0] for o in hist["obs"]]).reshape(-1, 2)
    z_cov = np.concatenate([o[1] for o in hist["obs"]]).reshape(-1, 2, 2)
    z_col = np.concatenate([o[2] for o in hist["obs"]]).astype(np.int8)
    odo, odo_cov = hist["odo"], hist["odo_cov"] + np.diag([1e-10, 1e-10, 1e-12])
    cfg = SmootherConfig()

    def up_to(t: int):
        use = (frame_of <= t) & (cone >= 0)
        seen, a = np.unique(cone[use], return_inverse=True)
        # start from the truth: the optimum does not depend on it, and Gauss-Newton gets there in its few steps
        r = solve(truth[: t + 1], odo[1: t + 1], odo_cov[1: t + 1], frame_of[use], z[use], z_cov[use], z_col[use],
                  cones[seen], np.tile(np.eye(2), (len(seen), 1, 1)), np.zeros(len(seen), np.int8), cfg, assoc=a)
        return r.poses, r.landmarks, seen

    first = int(np.argmax(moving)) if moving.any() else k
    at = np.arange(first, k, max(1, every))
    err = np.array([float(np.hypot(*(up_to(int(t))[0][t, :2] - truth[t, :2]))) for t in at])
    poses, lms, seen = up_to(k - 1)
    path = np.hypot(*(poses[first:, :2] - truth[first:, :2]).T)
    slam_at = slam_errors[at - first] if len(at) else np.zeros(0)
    rms = lambda e: round(float(np.sqrt(np.mean(np.square(e)))), 4) if len(e) else float("nan")  # noqa: E731
    return {"oracle_every_frames": int(every), "oracle_pose_rmse_m": rms(err),
            "oracle_pose_max_m": round(float(err.max()), 4) if len(err) else float("nan"),
            "pose_rmse_at_oracle_frames_m": rms(slam_at), "oracle_path_rmse_m": rms(path),
            "oracle_map_rmse_m": rms(np.hypot(*(lms - cones[seen]).T))}


# -- many seeds ---------------------------------------------------------------------------------

# the accuracy goals at full scale (ads-dv); a profile's are these times its track scale
GOAL_POSE_RMSE_M = 0.2
GOAL_MAP_RMSE_M = 0.15
GOAL_DR_RATIO = 5.0


def summarise(runs: list[dict], scale: float = 1.0) -> dict:
    """Medians, worst cases and how many runs meet each goal (scaled by the track scale)."""
    if not runs:
        raise ValueError("summarise: no runs")
    pose = np.array([r["pose_rmse_m"] for r in runs], float)
    mapr = np.array([r["map_rmse_m"] for r in runs], float)
    before = np.array([r.get("map_rmse_before_finish_m", np.nan) for r in runs], float)
    extra = {}
    if np.isfinite(before).any():  # the map as the car drove its last metres on it, before FastSlam.finish
        extra["median_map_rmse_before_finish_m"] = round(float(np.nanmedian(before)), 4)
        extra["map_goal_met_before_finish"] = int((before <= GOAL_MAP_RMSE_M * scale).sum())
    if all("oracle_pose_rmse_m" in r for r in runs):
        op = np.array([r["oracle_pose_rmse_m"] for r in runs], float)
        om = np.array([r["oracle_map_rmse_m"] for r in runs], float)
        extra["oracle"] = {"median_pose_rmse_m": round(float(np.median(op)), 4), "worst_pose_rmse_m": round(float(op.max()), 4),
                           "median_map_rmse_m": round(float(np.median(om)), 4), "worst_map_rmse_m": round(float(om.max()), 4),
                           "pose_goal_met": int((op <= GOAL_POSE_RMSE_M * scale).sum()),
                           "map_goal_met": int((om <= GOAL_MAP_RMSE_M * scale).sum())}
    return {
        "runs": len(runs), "scale": scale,
        "goals": {"pose_rmse_m": round(GOAL_POSE_RMSE_M * scale, 4), "map_rmse_m": round(GOAL_MAP_RMSE_M * scale, 4),
                  "dead_reckoning_ratio": GOAL_DR_RATIO},
        "median_pose_rmse_m": round(float(np.median(pose)), 4),
        "worst_pose_rmse_m": round(float(pose.max()), 4),
        "median_map_rmse_m": round(float(np.nanmedian(mapr)), 4) if np.isfinite(mapr).any() else float("nan"),
        "worst_map_rmse_m": round(float(np.nanmax(mapr)), 4) if np.isfinite(mapr).any() else float("nan"),
        "pose_goal_met": int((pose <= GOAL_POSE_RMSE_M * scale).sum()),
        "map_goal_met": int((mapr <= GOAL_MAP_RMSE_M * scale).sum()),  # NaN (nothing mapped) never meets it
        "final_goal_met": int(sum(r["final_pose_error_m"] * GOAL_DR_RATIO <= r["dead_reckoning_final_m"] for r in runs)),
        "diverged": int(sum(bool(r["diverged"]) for r in runs)),
        **extra,
    }


def _one_seed(job: tuple) -> dict:
    """One seeded run in a worker process: (track file or None, generator or None, profile, laps, particles, seed,
    slip model, SLAM overrides, oracle_every)."""
    from edge.profile import load_profile
    from hil.generate import generate
    from hil.trackio import load_track

    path, gen, profile_name, laps, particles, seed, slip_model, slam, oracle_every = job
    profile = load_profile(profile_name)
    track = (generate(gen, seed) if gen else load_track(path)).scaled(profile.track.scale)
    return run_slam_eval(track, profile, laps=laps, seed=seed, particles=particles, record=False, slip_model=slip_model,
                         slam=slam, oracle_every=oracle_every)


def run_seeds(path: str | None, generator: str | None, profile_name: str, seeds: range, laps: int = 2,
              particles: int = 100, jobs: int = 1, slip_model: str = "kinematic", slam: dict | None = None,
              oracle_every: int = 0) -> list[dict]:
    """`run_slam_eval` for each seed (the generator's seed too, with `generator`), in order; with
    jobs > 1 in that many worker processes."""
    work = [(path, generator, profile_name, laps, particles, s, slip_model, slam or {}, oracle_every) for s in seeds]
    if jobs <= 1:
        return [_one_seed(w) for w in work]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(jobs) as ex:
        return list(ex.map(_one_seed, work))
