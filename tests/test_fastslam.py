"""FastSLAM 2.0: synthetic cases with known answers, robustness, and the closed loop against truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.sensors.detections import COLOUR_CODE
from edge.sensors.stereo import StereoTriangulator
from edge.slam import kernels as fk
from edge.slam.fastslam import FastSlam, SlamConfig
from hil.sensors import StereoRig

BLUE, YELLOW, UNKNOWN = COLOUR_CODE["blue"], COLOUR_CODE["yellow"], COLOUR_CODE["unknown"]


def ring(radius, spacing=3.0):
    a = np.linspace(0, 2 * np.pi, int(2 * np.pi * radius / spacing), endpoint=False)
    inner = np.column_stack([(radius - 1.5) * np.sin(a), radius - (radius - 1.5) * np.cos(a)])
    outer = np.column_stack([(radius + 1.5) * np.sin(a), radius - (radius + 1.5) * np.cos(a)])
    return np.vstack([inner, outer]), np.array([BLUE] * len(a) + [YELLOW] * len(a), np.int8)


def drive_circle(profile, radius, speed, particles=30, seed=0, odo_bias=0.0, laps=1, freeze_at_lap=None, after_freeze=None,
                 **config):
    """Drive `laps` round a ring of cones; with `freeze_at_lap`, freeze_map() there, and once the
    map is frozen `after_freeze(slam, cones, col)` (called once) may change the world's cones."""
    rig, tri = StereoRig(profile, np.random.default_rng(seed)), StereoTriangulator(profile)
    cones, col = ring(radius)
    slam = FastSlam(SlamConfig.for_profile(profile, particles=particles, seed=seed, **config))
    slam.predict(0.0, 0.0, 0.0)
    w, t, errs, dr_err = speed / radius, 0.0, [], []
    dr = np.zeros(3)
    frames_per_lap = 2 * np.pi * radius / speed / 0.04
    for k in range(int(laps * frames_per_lap)):
        if freeze_at_lap is not None and k == int(freeze_at_lap * frames_per_lap):
            slam.freeze_map()
        if after_freeze is not None and slam.frozen:
            cones, col = after_freeze(slam, cones, col)
            after_freeze = None
        for _ in range(4):
            t += 0.01
            slam.predict(speed, w + odo_bias, t)
            dr += [speed * 0.01 * math.cos(dr[2]), speed * 0.01 * math.sin(dr[2]), (w + odo_bias) * 0.01]
        th = w * t
        pose = np.array([radius * math.sin(th), radius - radius * math.cos(th), th])
        obs = tri.observe(rig.capture(pose, cones, col, t))
        slam.update(obs.xy, obs.cov, obs.colour, t=t)
        est, _ = slam.estimate()
        errs.append(math.hypot(*(est - pose)[:2]))
        dr_err.append(math.hypot(*(dr - pose)[:2]))
    return slam, np.array(errs), np.array(dr_err), cones


@pytest.mark.parametrize("use_numba", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_a_frozen_map_stays_as_it_is_and_the_filter_localises_on_it(ads_dv, use_numba, monkeypatch):
    """Map, then localise (map_freeze_laps): freeze_map after a lap asks for one more solve of the
    whole drive and freezes the map once it is applied, keeping the landmarks seen twice or more.
    Half a lap more, with three false cones put beside the track after the freeze: the map's
    landmarks are the ones it froze with, where they were (none added, moved or deleted), what the
    false cones show is counted as unmapped, the pose stays on the map, the back end gets nothing
    more, and finish has nothing to solve."""
    from edge.slam import back_end

    seen, radii = {}, []
    solve = back_end._smooth_job

    def spy(*args):
        radii.append(args[-1].twin_radius_m)
        return solve(*args)

    monkeypatch.setattr(back_end, "_smooth_job", spy)

    def add_false_cones(slam, cones, col):
        m = slam.best_map()
        seen.update(xy=m["xy"].copy(), n=len(m["xy"]), smoothings=slam.health.smoothings, frames=slam.back._frames)
        fake = np.array([[3.0, 6.0], [-3.0, 9.0], [0.0, 18.5]])
        return np.vstack([cones, fake]), np.concatenate([col, np.array([BLUE, YELLOW, BLUE], np.int8)])

    slam, errs, _, cones = drive_circle(ads_dv, 12.0, 6.0, particles=20, laps=1.6, freeze_at_lap=1.05,
                                        after_freeze=add_false_cones, use_numba=use_numba)
    assert slam.frozen and slam.health.map_frozen and seen, "frozen once the solve of the whole drive was applied"
    assert seen["smoothings"] >= 1
    assert radii[-1] == ads_dv.track.scale and set(radii[:-1]) == {0.0}, "the freeze's solve alone merges twins"
    m = slam.best_map()
    assert len(m["xy"]) == seen["n"] and np.array_equal(m["xy"], seen["xy"]), "not a landmark added, moved or deleted"
    assert m["seen"].min() >= 2
    assert slam.health.unmapped_observations > 10, "the false cones are seen and not mapped"
    assert slam.back._frames == seen["frames"], "the back end gets nothing after the freeze"
    assert np.sqrt(np.mean(errs[-50:] ** 2)) < 0.15
    assert slam.finish() is False
    plain, *_ = drive_circle(ads_dv, 12.0, 6.0, particles=20, laps=1.6, use_numba=use_numba)
    assert not plain.frozen and plain.health.unmapped_observations == 0


def test_a_lap_of_a_ring_maps_every_cone_and_keeps_the_pose(ads_dv):
    slam, errs, _, cones = drive_circle(ads_dv, 12.0, 6.0)
    m = slam.best_map()
    d = np.linalg.norm(m["xy"][:, None] - cones[None], axis=-1)
    assert np.sqrt(np.mean(errs**2)) < 0.1
    matched = d.min(axis=1) < 0.5
    assert np.sqrt(np.mean(d.min(axis=1)[matched] ** 2)) < 0.15
    assert (d.min(axis=0) < 0.5).mean() > 0.9  # nearly every true cone is in the map
    assert (~matched).sum() <= 0.1 * len(cones)  # few false landmarks


@pytest.mark.slow
def test_slam_corrects_biased_odometry(ads_dv):
    """A yaw-rate bias (0.005 rad/s) drifts dead reckoning 1.5 m off over two laps; the map holds
    SLAM's pose. (At 0.01 rad/s, beyond the filter's yaw-rate noise, the second lap's loop closure
    still brings it back: measured 0.26 m against 2.95 m; 0.77 m before loop closure.)"""
    _, errs, dr_err, _ = drive_circle(ads_dv, 12.0, 6.0, particles=100, odo_bias=0.005, laps=2)
    assert dr_err[-1] > 1.0
    assert errs[-1] < dr_err[-1] / 5 and np.sqrt(np.mean(errs**2)) < 0.3


def test_loop_closure_pulls_the_pose_back_onto_the_first_laps_map(ads_dv):
    """A yaw-rate bias bends the first lap's map; back at the start, the particles' own covariance
    is too small for the first landmarks to gate, so without loop closure the filter maps them
    again where its drifted pose puts them. With it, several observations agreeing on one rigid
    correction move the particles' prior onto the old map. (The back end off: it alone brings the
    first case back too, test_pose_graph.py.)"""
    runs = {after: drive_circle(ads_dv, 20.0, 8.0, particles=30, odo_bias=0.005, laps=1.3, loop_closure_after_m=after,
                                smooth=False)
            for after in (0.0, 30.0)}
    (off, off_err, _, _), (on, on_err, _, _) = runs[0.0], runs[30.0]
    assert off.health.loop_closures == 0 and on.health.loop_closures > 0
    assert off_err[-1] > 0.2  # measured 0.28 m
    assert on_err[-1] < 0.12  # measured 0.05 m
    assert SlamConfig.for_profile(ads_dv).loop_closure_after_m == 30.0  # on by default: twice the cameras' range


def test_the_kernel_and_numpy_loop_closures_agree(ads_dv):
    """The numpy reference runs the kernel's closure search as Python: the same corrections."""
    fast, ref = (drive_circle(ads_dv, 20.0, 8.0, particles=20, odo_bias=0.005, laps=1.15, use_numba=u)[0]
                 for u in (True, False))
    assert ref.health.loop_closures > 10 and fast.health.loop_closures == ref.health.loop_closures
    assert np.abs(fast.pose - ref.pose).max() < 1e-9
    assert np.abs(fast.logw - ref.logw).max() < 1e-9
    assert np.abs(fast.lm[fast.active] - ref.lm[ref.active]).max() < 1e-9


def _closure_search(landmarks, observations, fn, odo_now=100.0):
    """Run the kernel's loop-closure search for one particle at the origin whose landmarks (map
    frame, last seen 100 m ago) and observations (car frame) are given; returns (found, correction)."""
    n = len(landmarks)
    mu, sig = np.zeros((1, 3)), np.tile(np.diag([1e-6, 1e-6, 1e-8]), (1, 1, 1))
    lmk = fk.Landmarks(xy=np.asarray(landmarks, float)[None], cov=np.tile(np.eye(2) * 1e-4, (1, n, 1, 1)),
                       colour=np.full((1, n), UNKNOWN, np.int8), seen=np.ones((1, n), np.int32), exist=np.ones((1, n)),
                       active=np.ones((1, n), bool), last=np.zeros((1, n)), odo=np.zeros((1, n)))
    slots = np.arange(n)
    ncol = np.full(n, UNKNOWN, np.int64)
    xy = np.asarray(observations, float)
    cov, col = np.tile(np.eye(2) * 1e-4, (len(xy), 1, 1)), np.full(len(xy), UNKNOWN, np.int8)
    kk, corr = 4, np.zeros(3)
    work = (np.empty(n), np.empty(kk, np.int64), np.empty(kk), np.empty((3, 3)), np.empty((len(xy), 2)),
            np.empty((len(xy), 2)), np.empty(len(xy), np.int64), corr)
    found = fn(0, mu, sig, lmk, slots, ncol, xy, cov, col, kk, odo_now, fk.Settings.of(SlamConfig(), UNKNOWN), work)
    return bool(found), corr


@pytest.mark.parametrize("compiled", [True, False])
def test_loop_closure_needs_observations_that_agree_on_one_correction(compiled):
    """Four old landmarks seen from a pose 0.2 m and 10 mrad off the particle's: the correction is
    found exactly. Two of them moved by half a metre in different directions (a match to the wrong
    cone): the two that still agree are fewer than `loop_closure_min_obs`, and no correction."""
    fn = fk._closure_correction if compiled else fk.closure_correction_py
    true = np.array([0.2, -0.1, 0.01])
    lms = np.array([[6.0, 2.0], [7.0, -2.0], [9.0, 2.5], [10.0, -1.5]])
    c, s = math.cos(true[2]), math.sin(true[2])
    obs = (lms - true[:2]) @ np.array([[c, -s], [s, c]])  # R(true)' (l - p), row-wise
    found, corr = _closure_search(lms, obs, fn)
    assert found and np.allclose(corr, true, atol=1e-9)
    moved = lms.copy()
    moved[2] += [0.5, 0.0]
    moved[3] += [0.0, 0.5]
    found, _ = _closure_search(moved, obs, fn)
    assert not found


@pytest.mark.parametrize("compiled", [True, False])
def test_a_loop_closure_larger_than_the_drift_could_make_is_refused(compiled):
    """A 30 mrad turn agreed by four hits: after ~100 m of driving the drift model's heading sd is
    5 mrad, so the correction is six sd out (a match to the wrong cones) and refused; after 300 m
    (sd at its 15 mrad cap) the same correction is found."""
    fn = fk._closure_correction if compiled else fk.closure_correction_py
    true = np.array([0.1, 0.05, 0.03])
    lms = np.array([[6.0, 2.0], [7.0, -2.0], [9.0, 2.5], [10.0, -1.5]])
    c, s = math.cos(true[2]), math.sin(true[2])
    obs = (lms - true[:2]) @ np.array([[c, -s], [s, c]])
    found, _ = _closure_search(lms, obs, fn, odo_now=100.0)
    assert not found
    found, corr = _closure_search(lms, obs, fn, odo_now=300.0)
    assert found and np.allclose(corr[:3], true, atol=1e-9)


@pytest.mark.parametrize("use_numba", [True, False])
def test_a_cone_mapped_twice_is_merged_into_the_landmark_seen_more(use_numba):
    """Twins: two landmarks 3 cm apart, one seen 12 times, one 2 times (a drifted pose mapped the
    cone again). An observation inside both gates keeps the first and drops the second. A blue and a
    yellow landmark in the same place are not merged (colour decides which one the detections match)."""
    def filter_with(colours, seen_as=BLUE):
        slam = FastSlam(SlamConfig(particles=8, seed=0, use_numba=use_numba))
        slam.predict(0.0, 0.0, 0.0)
        slam.lm[:, :3] = [[8.0, 1.0], [8.03, 1.0], [8.0, -4.0]]
        slam.lm_cov[:, :3] = np.eye(2) * 0.01
        slam.lm_colour[:, :3] = colours
        slam.lm_seen[:, :3] = [12, 2, 5]
        slam.lm_exist[:, :3] = 5.0
        slam.active[:, :3] = True
        slam.predict(0.0, 0.0, 0.04)
        slam.update(np.array([[8.02, 1.0], [8.0, -4.0]]), np.tile(np.eye(2) * 0.01, (2, 1, 1)), np.array([seen_as, YELLOW]), t=0.04)
        return slam

    slam = filter_with([BLUE, BLUE, YELLOW])
    assert slam.health.merged_landmarks == 8
    assert slam.active[:, :3].tolist() == [[True, False, True]] * 8
    assert (slam.lm_seen[:, 0] == 13).all()  # the observation went to the survivor
    slam = filter_with([BLUE, UNKNOWN, YELLOW])  # an unknown colour is compatible: merged
    assert slam.health.merged_landmarks == 8 and not slam.active[:, 1].any()
    slam = filter_with([BLUE, YELLOW, YELLOW], seen_as=UNKNOWN)  # matches either, merges neither
    assert slam.health.merged_landmarks == 0 and slam.active[:, :3].all()


def test_odometry_between_two_readings_can_be_integrated_with_their_mean():
    """odometry_trapezoid: the readings as samples at their stamps. A yaw rate rising from 0 to 1
    rad/s over 1 s turns the car 0.5 rad; holding each reading over the interval before it (the
    default) turns it 0.505 rad, a heading r dt / 2 ahead. Speed the same: 0 -> 2 m/s covers 1 m."""
    for trapezoid, turn, dist in ((True, 0.5, 1.0), (False, 0.505, 1.01)):
        slam = FastSlam(SlamConfig(particles=4, smooth=False, odometry_trapezoid=trapezoid))
        slam.predict(0.0, 0.0, 0.0)
        slam.predict(0.0, 0.0, 0.0)  # a repeated stamp moves nothing
        for k in range(1, 101):
            slam.predict(0.02 * k, 0.01 * k, 0.01 * k)
        np.testing.assert_allclose(slam.pose[:, 2], turn, atol=1e-9)
        assert slam.odo_m == pytest.approx(dist, abs=1e-9)


def test_the_back_end_can_take_a_share_of_the_filters_yaw_noise_for_a_learnt_gyro():
    """smooth_yaw_noise_share applies to the graph's odometry only, and only for a gyro whose bias
    was learnt (with an unlearnt bias it made the ring below worse than no back end: docs/slam.md)."""
    for gyro, share in ((True, 0.5), (False, 1.0)):
        slam = FastSlam(SlamConfig(particles=2, yaw_rate_noise_radps=0.02, smooth_yaw_noise_share=0.5))
        slam.predict(0.0, 0.0, 0.0)
        for k in range(1, 11):
            slam.predict(1.0, 0.1, 0.01 * k, gyro=gyro)
        assert slam.back.odo_cov[2, 2] == pytest.approx(10 * (share * 0.02 * 0.01) ** 2, rel=1e-9)
        assert slam.pose_cov[2, 2] == pytest.approx(10 * (0.02 * 0.01) ** 2, rel=1e-9)


def test_slam_settings_are_checked_by_name_and_type():
    from edge.errors import ConeracerError

    got = SlamConfig.parse_overrides(["odometry_trapezoid=true", "smooth_yaw_noise_share=0.5", "particles=50",
                                      "smooth_twin_radius_m = 0.3"])
    assert got == {"odometry_trapezoid": True, "smooth_yaw_noise_share": 0.5, "particles": 50, "smooth_twin_radius_m": 0.3}
    assert SlamConfig.parse_overrides({"odometry_trapezoid": False, "particles": 20.0}) == {"odometry_trapezoid": False,
                                                                                          "particles": 20}
    for bad, says in (("no_such=1", "does not exist"), ("odometry_trapezoid=maybe", "want true or false"),
                      ("particles=2.5", "want a whole number"), ("smooth_yaw_noise_share=x", "want a number"),
                      ("smooth_yaw_noise_share", "KEY=VALUE")):
        with pytest.raises(ConeracerError, match=says):
            SlamConfig.parse_overrides([bad])


def test_the_cars_core_passes_its_slam_settings_on(rc):
    from edge.errors import ConeracerError
    from edge.policy.runner import load_policy
    from edge.runtime.core import CoreConfig, EdgeCore

    pol = load_policy("pure-pursuit", rc, None, None)
    core = EdgeCore(rc, pol, CoreConfig(slam={"odometry_trapezoid": True, "smooth_yaw_noise_share": 0.5}))
    assert core.slam.cfg.odometry_trapezoid and core.slam.cfg.smooth_yaw_noise_share == 0.5
    assert core.slam.cfg.max_range_m == rc.sensors.max_range_m  # the profile's settings stay
    assert not EdgeCore(rc, pol, CoreConfig()).slam.cfg.odometry_trapezoid
    with pytest.raises(ConeracerError, match="does not exist"):
        EdgeCore(rc, pol, CoreConfig(slam={"odometry": True}))


def test_colour_gates_association(ads_dv):
    slam = FastSlam(SlamConfig.for_profile(ads_dv, particles=10))
    slam.predict(0, 0, 0)
    cov = np.tile(np.eye(2) * 0.01, (1, 1, 1))
    slam.update(np.array([[8.0, 1.0]]), cov, np.array([BLUE]), t=0.0)
    slam.update(np.array([[8.0, 1.0]]), cov, np.array([YELLOW]), t=0.0)  # same place, other colour: new
    assert slam.active.sum(axis=1).tolist() == [2] * 10
    slam.update(np.array([[8.0, 1.0]]), cov, np.array([UNKNOWN]), t=0.0)  # unknown matches either
    assert slam.active.sum(axis=1).tolist() == [2] * 10


def test_resampled_particles_own_their_maps(ads_dv):
    slam, _, _, _ = drive_circle(ads_dv, 10.0, 5.0, particles=20)
    assert slam.health.resamples > 0
    for a in (slam.lm, slam.lm_cov, slam.active):
        assert not any(np.shares_memory(a[i], a[j]) for i in range(3) for j in range(i + 1, 4))
    # writing one particle's map leaves the others alone
    before = slam.lm[1].copy()
    slam.lm[0] += 1.0
    np.testing.assert_array_equal(slam.lm[1], before)


def test_bad_input_is_counted_never_raised(ads_dv):
    slam = FastSlam(SlamConfig.for_profile(ads_dv, particles=10, max_observations=50))
    slam.predict(0, 0, 0.0)
    slam.predict(float("nan"), 0.0, 0.01)
    slam.predict(1.0, 0.0, -1.0)  # time going backwards
    slam.update(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), t=0.02)
    xy = np.column_stack([np.linspace(3, 14, 500), np.linspace(-3, 3, 500)])
    xy[0] = np.nan
    cov = np.tile(np.eye(2) * 0.05, (500, 1, 1))
    slam.update(xy, cov, np.zeros(500, np.int8), t=0.03)
    h = slam.health
    assert h.non_finite_inputs == 2 and h.time_backwards == 1 and h.empty_frames == 1
    assert h.capped_observations == 499 - 50 and h.healthy
    assert np.all(np.isfinite(slam.pose))


def test_same_seed_same_estimate(rc):
    a, _, _, _ = drive_circle(rc, 4.0, 2.0, particles=10, seed=3)
    b, _, _, _ = drive_circle(rc, 4.0, 2.0, particles=10, seed=3)
    np.testing.assert_array_equal(a.pose, b.pose)


@pytest.mark.slow
def test_slam_eval_on_fsg_meets_the_pose_goals(ads_dv):
    """A regression guard on three fixed seeds (2 laps of FSG, the car standing 5 s first): the gyro
    bias is learnt at standstill, none diverges, each ends >= 5x nearer the truth than dead
    reckoning and meets the issue's goals, 0.2 m pose and 0.15 m map RMSE (measured with the
    back end: 0.089 / 0.073, 0.073 / 0.056, 0.066 / 0.057 m; without it the medians were 0.21 m;
    the 20-seed tables are in the docs/slam.md)."""
    from hil.slam_eval import run_slam_eval
    from hil.trackio import load_track
    from hil.tracks import DEFAULT_TRACK

    runs = [run_slam_eval(load_track(DEFAULT_TRACK), ads_dv, laps=2, particles=100, seed=s, record=False)
            for s in range(3)]
    for r in runs:
        assert not r["diverged"] and r["laps_completed"] == 2
        assert abs(r["gyro_bias_radps"] - r["gyro_bias_true_radps"]) < 2e-4
        assert r["final_pose_error_m"] * 5 <= r["dead_reckoning_final_m"]
        assert r["association_error_rate"] < 0.01
        assert r["pose_rmse_m"] <= 0.2 and r["map_rmse_m"] <= 0.15, r
        assert r["health"]["smoothings"] > 0


def test_the_gyro_bias_is_learnt_at_standstill_only():
    from edge.sensors.imu import GyroBias

    rng = np.random.default_rng(0)
    g = GyroBias(min_samples=50)
    assert g.correct(0.1) == 0.1, "no estimate before enough standstill samples"
    for _ in range(500):
        g.update(0.004 + rng.normal(0.0, 0.01), standstill=True)
    for _ in range(500):
        g.update(0.5, standstill=False)  # turning: not the bias
    g.update(float("nan"), standstill=True)
    assert abs(g.bias - 0.004) < 0.0015
    assert g.correct(0.2) == pytest.approx(0.2 - g.bias)


def test_the_numba_kernel_and_the_numpy_path_agree():
    """The compiled association/proposal and landmark EKFs against the numpy reference: same
    poses, weights and maps over a drive with new landmarks, unknown colours and map growth."""
    rng = np.random.default_rng(0)
    cones = (rng.uniform(-10, 10, (300, 2)) + [8.0, 0.0]) * 3.0
    colour = rng.integers(0, 4, 300).astype(np.int8)
    fast, ref = (FastSlam(SlamConfig(particles=40, seed=1, use_numba=u)) for u in (True, False))
    for f in (fast, ref):
        f.predict(0.0, 0.0, 0.0)
    for k in range(60):
        t = 0.05 * (k + 1)
        for f in (fast, ref):
            f.predict(3.0, 0.2, t)
        pose = ref.estimate()[0]
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rel = (cones - pose[:2]) @ np.array([[c, -s], [s, c]])
        vis = (rel[:, 0] > 0) & (np.hypot(rel[:, 0], rel[:, 1]) < 12)
        z = rel[vis] + rng.normal(0, 0.05, (int(vis.sum()), 2))
        col = colour[vis]
        if k % 5 == 0:  # false positives, seen once: in view later and never matched, so deleted
            z = np.vstack([z, rng.uniform([2.0, -3.0], [6.0, 3.0], (2, 2))])
            col = np.concatenate([col, [0, 1]]).astype(np.int8)
        cov = np.tile(np.array([[0.01, 0.002], [0.002, 0.02]]), (len(z), 1, 1))
        for f in (fast, ref):
            f.update(z, cov, col, t=t)
    assert ref.health.new_landmarks > 500 and ref.health.resamples > 0 and ref.health.deleted_landmarks > 0
    assert np.abs(fast.pose - ref.pose).max() < 1e-9
    assert np.abs(fast.logw - ref.logw).max() < 1e-9
    assert fast.active.sum() == ref.active.sum()
    assert np.abs(fast.lm[fast.active] - ref.lm[ref.active]).max() < 1e-9
    assert np.abs(fast.lm_cov[fast.active] - ref.lm_cov[ref.active]).max() < 1e-12
    assert (fast.lm_colour[fast.active] == ref.lm_colour[ref.active]).all()
    assert fast.health.new_landmarks == ref.health.new_landmarks
    # existence counts, deletions and last-seen times (the compiled existence step)
    assert fast.health.deleted_landmarks == ref.health.deleted_landmarks
    assert np.abs(fast.lm_exist[fast.active] - ref.lm_exist[ref.active]).max() < 1e-12
    assert (fast.lm_last[fast.active] == ref.lm_last[ref.active]).all()


def test_the_seed_summary_counts_each_goal_at_the_profile_scale():
    from hil.slam_eval import summarise

    runs = [dict(pose_rmse_m=p, map_rmse_m=m, final_pose_error_m=f, dead_reckoning_final_m=d, diverged=v)
            for p, m, f, d, v in ((0.05, 0.04, 0.01, 1.0, False), (0.07, 0.05, 0.3, 1.0, False),
                                  (0.06, float("nan"), 0.1, 0.5, True))]
    s = summarise(runs, scale=0.3)
    assert s["goals"] == {"pose_rmse_m": 0.06, "map_rmse_m": 0.045, "dead_reckoning_ratio": 5.0}
    assert (s["pose_goal_met"], s["map_goal_met"], s["final_goal_met"], s["diverged"]) == (2, 1, 2, 1)
    assert s["median_pose_rmse_m"] == 0.06 and s["worst_pose_rmse_m"] == 0.07
    assert s["median_map_rmse_m"] == pytest.approx(0.045) and s["worst_map_rmse_m"] == 0.05


def test_the_compiled_near_slot_prefilter_is_the_numpy_one():
    """The slots the association searches (a landmark some particle has active within reach of
    its proposal mean): the kernel against the numpy path's expression, over maps with holes, a
    particle far off, and landmarks at exactly the reach."""
    from edge.slam.kernels import near_slots

    rng = np.random.default_rng(4)
    for trial in range(30):
        n, cap = int(rng.integers(1, 40)), int(rng.integers(1, 200))
        lm = rng.uniform(-50, 50, (n, cap, 2))
        active = rng.random((n, cap)) < rng.uniform(0.0, 1.0)
        mu = rng.uniform(-20, 20, (n, 3))
        reach = float(rng.uniform(5, 40))
        if trial % 3 == 0 and cap > 1:
            lm[0, 0] = mu[0, :2] + [reach, 0.0]  # exactly at the reach: outside (strict)
            active[:, -1] = False
        in_use = np.flatnonzero(active.any(axis=0))
        m = int(in_use[-1]) + 1 if len(in_use) else 0
        near = (lm[:, :m, 0] - mu[:, :1]) ** 2 + (lm[:, :m, 1] - mu[:, 1:2]) ** 2 < reach * reach
        want = np.flatnonzero((near & active[:, :m]).any(axis=0))
        out = np.empty(cap, np.int64)
        got = out[:near_slots(lm, active, mu, reach * reach, out)]
        assert np.array_equal(got, want)


@pytest.mark.parametrize("use_numba", [True, False])
def test_a_flood_of_false_cones_fills_the_map_to_its_cap_and_slam_says_unhealthy(use_numba):
    """Random detections (an attacker, a broken detector) grow the map; past max_landmarks the new
    ones are dropped and SLAM reports itself unhealthy (the supervisor's safe stop), so no update
    grows slower without bound."""
    slam = FastSlam(SlamConfig(particles=10, max_landmarks=128, use_numba=use_numba, smooth=False, seed=1))
    rng = np.random.default_rng(0)
    unhealthy = 0
    for k in range(20):
        slam.predict(0.0, 0.0, 0.04 * k)
        xy = np.column_stack([rng.uniform(2.5, 12.0, 100), rng.uniform(-4.0, 4.0, 100)])
        slam.update(xy, np.tile(np.eye(2) * 1e-3, (100, 1, 1)), np.zeros(100, np.int8), t=0.04 * k)
        unhealthy += not slam.health.healthy
    assert slam.capacity <= 128
    assert slam.health.map_full_frames > 0 and unhealthy > 0
