"""The pose-graph back end (edge/slam/pose_graph.py) on synthetic loops with known answers, and its
place in FastSLAM: applied after a loop closure, deterministic, refused when it would not help."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.sensors.detections import COLOUR_CODE
from edge.slam.fastslam import FastSlam, SlamConfig
from edge.slam.pose_graph import SmootherConfig, associate, merge_twins, smooth_frames, solve

BLUE, YELLOW, UNKNOWN = COLOUR_CODE["blue"], COLOUR_CODE["yellow"], COLOUR_CODE["unknown"]


def drifted_loop(seed=0, laps=1.25, bias=0.004, radius=20.0, speed=8.0, dt=0.04):
    """A car circling a ring of cones; its "filter" path drifts by a yaw-rate bias until it is
    back at the start, where a loop closure puts it onto the first landmarks again (what FastSLAM
    gives the back end). The map is what the drifted path saw first. Returns the inputs of
    `smooth_frames` and the truth."""
    rng = np.random.default_rng(seed)
    a = np.linspace(0, 2 * np.pi, 42, endpoint=False)
    cones = np.vstack([np.column_stack([r * np.sin(a), radius - r * np.cos(a)]) for r in (radius - 1.5, radius + 1.5)])
    colour = np.array([BLUE] * len(a) + [YELLOW] * len(a), np.int8)
    w = speed / radius
    k = int(laps * 2 * np.pi / (w * dt))
    th = w * dt * np.arange(k)
    truth = np.column_stack([radius * np.sin(th), radius - radius * np.cos(th), th])
    odo = np.zeros((k, 3))  # each step's chord in the earlier frame's coordinates, with a biased yaw
    h = 0.5 * w * dt
    odo[1:] = [2 * radius * math.sin(h) * math.cos(h), 2 * radius * math.sin(h) * math.sin(h), (w + bias) * dt]
    odo_cov = np.tile(np.diag([0.02**2, 0.02**2, (0.01 * dt) ** 2 * 25]), (k, 1, 1))
    est = truth.copy()
    drift = np.cumsum(np.r_[0.0, np.full(k - 1, bias * dt)])
    lap = int(2 * np.pi / (w * dt))
    closed = np.arange(k) >= lap
    est[:, 2] += np.where(closed, 0.0, drift)
    # the drifted path: the true positions rotated about the start by the drift so far
    c, s = np.cos(drift), np.sin(drift)
    est[~closed, 0] = (c * truth[:, 0] - s * truth[:, 1])[~closed]
    est[~closed, 1] = (s * truth[:, 0] + c * truth[:, 1])[~closed]
    frame_of, z, z_col, cone_of = [], [], [], []
    first = {}
    for f in range(k):
        cf, sf = math.cos(truth[f, 2]), math.sin(truth[f, 2])
        rel = (cones - truth[f, :2]) @ np.array([[cf, -sf], [sf, cf]])
        vis = np.flatnonzero((rel[:, 0] > 1.0) & (np.hypot(*rel.T) < 12.0))
        for j in vis:
            zz = rel[j] + rng.normal(0.0, 0.03, 2)
            frame_of.append(f)
            z.append(zz)
            z_col.append(colour[j])
            cone_of.append(j)
            if j not in first:
                ce, se = math.cos(est[f, 2]), math.sin(est[f, 2])
                first[j] = est[f, :2] + np.array([ce * zz[0] - se * zz[1], se * zz[0] + ce * zz[1]])
    ids = np.array(sorted(first))
    lm = np.array([first[j] for j in ids])
    slot = {j: i for i, j in enumerate(ids)}
    return dict(truth_assoc=np.array([slot[j] for j in cone_of]), est=est, odo=odo, odo_cov=odo_cov, frame_of=np.array(frame_of), z=np.array(z),
                z_cov=np.tile(np.eye(2) * 0.03**2, (len(z), 1, 1)), z_colour=np.array(z_col, np.int8), lm=lm,
                lm_cov=np.tile(np.eye(2) * 0.03**2, (len(lm), 1, 1)), lm_colour=colour[ids]), truth, cones[ids]


def _rmse(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


def _smooth(inp, every=1):
    return smooth_frames(inp["est"], inp["odo"], inp["odo_cov"], inp["frame_of"], inp["z"], inp["z_cov"],
                         inp["z_colour"], inp["lm"], inp["lm_cov"], inp["lm_colour"], every)


def test_smoothing_takes_the_first_laps_drift_out_of_the_map_and_the_path():
    inp, truth, cones = drifted_loop()
    before_map, before_path = _rmse(inp["lm"], cones), _rmse(inp["est"][:, :2], truth[:, :2])
    assert before_map > 0.3  # the yaw-rate bias bent lap 1 by ~0.1 rad
    poses, res = _smooth(inp)
    after_map, after_path = _rmse(res.landmarks, cones), _rmse(poses[:, :2], truth[:, :2])
    assert res.cost_after < 0.25 * res.cost_before  # what is left is the noise (chi-square ~ its dimensions)
    assert after_map < 0.2 * before_map, (before_map, after_map)  # measured 0.79 -> 0.11 m
    assert after_path < 0.2 * before_path, (before_path, after_path)  # 0.85 -> 0.11 m
    assert res.observed.all()
    # pure: the same inputs give the same answer
    poses2, res2 = _smooth(inp)
    np.testing.assert_array_equal(poses, poses2)
    np.testing.assert_array_equal(res.landmarks, res2.landmarks)


def test_keyframes_give_the_every_frame_solution():
    inp, truth, cones = drifted_loop(seed=1)
    p1, r1 = _smooth(inp, every=1)
    p3, r3 = _smooth(inp, every=3)
    assert np.abs(r3.landmarks - r1.landmarks).max() < 0.05  # measured 0.024 m
    assert np.abs(p3[:, :2] - p1[:, :2]).max() < 0.06  # 0.042 m
    assert _rmse(r3.landmarks, cones) < 0.2 * _rmse(inp["lm"], cones)


def test_association_keeps_colours_apart_and_gates_by_distance():
    poses = np.zeros((1, 3))
    lm = np.array([[5.0, 0.0], [5.0, 3.0], [5.0, -3.0]])
    lm_cov = np.tile(np.eye(2) * 0.01, (3, 1, 1))
    lm_col = np.array([YELLOW, UNKNOWN, BLUE], np.int8)
    z = np.array([[5.02, 0.0], [5.0, 3.02], [5.0, 0.01], [5.0, -2.0], [5.0, -3.0]])
    col = np.array([BLUE, BLUE, UNKNOWN, BLUE, YELLOW], np.int8)
    a = associate(poses, np.zeros(5, np.int64), z, np.tile(np.eye(2) * 0.01, (5, 1, 1)), col, lm, lm_cov, lm_col,
                  SmootherConfig(assoc_radius_m=2.0))
    # blue never takes the yellow cone; blue takes one of unknown colour; unknown takes either;
    # a metre off is outside the gate; yellow never takes the blue cone
    assert a.tolist() == [-1, 1, 0, -1, -1]


def test_outlying_observations_are_held_by_the_huber_weights():
    """40 observations a quarter-metre off (sd) are down-weighted (Huber): the map stays about
    where the others put it. (A consistent set of wrong matches at a loop closure is not caught:
    docs/slam.md, back end.)"""
    inp, truth, cones = drifted_loop(seed=2)
    _, good = _smooth(inp)
    bad = dict(inp)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(inp["z"]), 40, replace=False)
    bad["z"] = inp["z"].copy()
    bad["z"][pick] += rng.normal(0.0, 0.25, (40, 2))  # a quarter-metre outlier on 40 of the observations
    _, res = _smooth(bad)
    assert _rmse(res.landmarks, cones) < 1.5 * _rmse(good.landmarks, cones) + 0.01


def test_given_associations_replace_the_search():
    """`solve(..., assoc=)` (the oracle of `slam eval --oracle`): the graph takes the associations it
    is given, every one of them, and wrong ones bend the map."""
    inp, truth, cones = drifted_loop(seed=3)
    args = [inp[k] for k in ("est", "odo", "odo_cov", "frame_of", "z", "z_cov", "z_colour", "lm", "lm_cov", "lm_colour")]
    args[1], args[2] = inp["odo"][1:], inp["odo_cov"][1:] + np.diag([1e-10, 1e-10, 1e-12])
    true_a = inp["truth_assoc"]
    right = solve(*args, assoc=true_a)
    assert right.associations == len(true_a)
    assert _rmse(right.landmarks, cones) < 0.2 * _rmse(inp["lm"], cones)
    wrong_a = true_a.copy()
    pick = np.random.default_rng(0).choice(len(true_a), len(true_a) // 5, replace=False)
    wrong_a[pick] = (wrong_a[pick] + 1) % len(cones)  # a fifth of them on the neighbouring landmark
    wrong = solve(*args, assoc=wrong_a)
    assert _rmse(wrong.landmarks, cones) > 2 * _rmse(right.landmarks, cones)
    dropped = true_a.copy()
    dropped[::2] = -1
    assert solve(*args, assoc=dropped).associations == int((dropped >= 0).sum())
    with pytest.raises(ValueError, match="assoc"):
        solve(*args, assoc=true_a[:-1])


def test_solve_with_no_observations_keeps_the_odometry_chain():
    est = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.5, 0.1]])
    odo = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    res = solve(est, odo, np.tile(np.eye(3) * 1e-4, (2, 1, 1)), np.zeros(0, np.int64), np.zeros((0, 2)),
                np.zeros((0, 2, 2)), np.zeros(0, np.int8), np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0, np.int8))
    np.testing.assert_allclose(res.poses, [[0, 0, 0], [1, 0, 0], [2, 0, 0]], atol=1e-6)
    assert res.associations == 0


def test_twins_are_landmarks_that_no_frame_saw_together():
    """merge_twins: compatible colours, within the radius, both observed, and never in one frame."""
    lm = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.2], [5.0, 0.0], [5.1, 0.0], [9.0, 0.0], [9.05, 0.0], [9.0, 0.5],
                   [12.0, 0.0], [12.1, 0.0]])
    col = np.array([BLUE, BLUE, UNKNOWN, BLUE, BLUE, BLUE, YELLOW, BLUE, BLUE, BLUE], np.int8)
    # (frame, landmark): 0 in frames 0-5, its copy 1 in 6-8, an unknown-coloured copy 2 in 9;
    # 3 and 4 seen together in frame 3 (two cones); 5 and 6 colours apart; 7 never observed;
    # 8 took two observations in frame 1 (it stands for two cones), 9 is seen in frames 2-3
    obs = [(f, 0) for f in range(6)] + [(f, 1) for f in (6, 7, 8)] + [(9, 2)] + [(3, 3), (3, 4), (4, 3), (5, 4)]
    obs += [(1, 5), (2, 6), (1, 8), (1, 8), (2, 9), (3, 9)]
    frame_of, assoc = (np.array(x, np.int64) for x in zip(*obs))
    into = merge_twins(assoc, frame_of, lm, col, radius_m=0.5)
    assert into.tolist() == [-1, 0, 0, -1, -1, -1, -1, -1, -1, -1]
    assert (merge_twins(assoc, frame_of, lm, col, radius_m=0.0) == -1).all()
    assert (merge_twins(assoc, frame_of, lm, col, radius_m=0.05) == -1).all()  # 0.1 m apart: out of reach
    # the copy seen more keeps its place: with 1 seen in more frames than 0, 0 goes into 1
    more = [(f, 1) for f in range(10, 20)]
    fo2, a2 = (np.array(x, np.int64) for x in zip(*(obs + more)))
    assert merge_twins(a2, fo2, lm, col, radius_m=0.5).tolist()[:3] == [1, -1, 1]
    # an observation that -1 (no landmark) is ignored
    assert merge_twins(np.r_[assoc, -1], np.r_[frame_of, 6], lm, col, radius_m=0.5).tolist()[:3] == [-1, 0, 0]


def test_the_graph_gives_a_twin_observations_to_one_cone():
    """A row of cones passed once, one of them mapped twice, 0.06 m either side of it: each
    observation of it goes to the nearer copy. Merged, the cone is one landmark that all its observations place;
    without the merge each copy keeps half of them and neither lies where the cone is."""
    rng = np.random.default_rng(4)
    k = 60
    poses = np.column_stack([0.1 * np.arange(k), np.zeros(k), np.zeros(k)])
    odo = np.tile([0.1, 0.0, 0.0], (k - 1, 1))
    odo_cov = np.tile(np.diag([1e-4, 1e-4, 1e-6]), (k - 1, 1, 1))
    cones = np.array([[4.0, 1.5], [6.0, 1.5], [8.0, -1.5]])
    frame_of, z = [], []
    for f in range(k):
        for j, c in enumerate(cones):
            rel = c - poses[f, :2]
            if 0.5 < rel[0] < 6.0:
                frame_of.append(f)
                z.append(rel + rng.normal(0.0, 0.03, 2))
    frame_of, z = np.array(frame_of), np.array(z)
    n = len(z)
    lm = np.vstack([cones, cones[1] + [0.0, 0.06]])  # landmark 3: cone 1 mapped again
    lm[1] -= [0.0, 0.06]
    args = (poses, odo, odo_cov, frame_of, z, np.tile(np.eye(2) * 0.03**2, (n, 1, 1)), np.full(n, BLUE, np.int8),
            lm, np.tile(np.eye(2) * 0.05**2, (4, 1, 1)), np.full(4, BLUE, np.int8))
    merged = solve(*args, SmootherConfig(twin_radius_m=0.5))
    apart = solve(*args, SmootherConfig(twin_radius_m=0.0))
    assert merged.merged_into.tolist() == [-1, -1, -1, 1] and (apart.merged_into == -1).all()
    assert merged.observed.tolist() == [True, True, True, False] and apart.observed.all()
    assert merged.associations == apart.associations == n  # every observation used, once
    np.testing.assert_array_equal(merged.landmarks[3], merged.landmarks[1])
    err = np.linalg.norm(merged.landmarks[1] - cones[1])
    err_apart = [np.linalg.norm(apart.landmarks[j] - cones[1]) for j in (1, 3)]
    assert err < 0.02 and max(err_apart) > 1.5 * err, (err, err_apart)  # measured 0.017 against 0.020 and 0.034 m
    assert np.linalg.norm(apart.landmarks[1] - apart.landmarks[3]) > 0.03  # two landmarks for one cone


# -- inside FastSLAM ------------------------------------------------------------------------

def _circle(ads_dv, **config):
    from test_fastslam import drive_circle

    slam, errs, _, cones = drive_circle(ads_dv, 20.0, 8.0, particles=30, odo_bias=0.005, laps=1.5, **config)
    m = slam.best_map()
    d = np.linalg.norm(m["xy"][:, None] - cones[None], axis=-1).min(axis=1)
    return slam, float(np.sqrt(np.mean(d[d < 0.5] ** 2))), errs


@pytest.fixture(scope="module")
def circle_runs(ads_dv):
    return {name: _circle(ads_dv, **cfg) for name, cfg in
            {"off": dict(smooth=False), "loop": dict(smooth_every_m=0.0), "on": {},
             "inline": dict(smooth_threaded=False),
             # a correction of the car is bounded by the drift the closure search allows
             "refused": dict(drift_max_pos_m=1e-6), "off_tight": dict(smooth=False, drift_max_pos_m=1e-6)}.items()}


def test_fastslam_smooths_once_the_loop_closes_and_the_map_improves(circle_runs):
    """A ring with an uncorrected 0.005 rad/s gyro bias, 1.5 laps: with smoothing only at loops
    there is one (where lap 1 closes); by default also every smooth_every_m while exploring."""
    off, loop, on = circle_runs["off"], circle_runs["loop"], circle_runs["on"]
    assert off[0].health.smoothings == 0
    assert loop[0].health.smoothings == 1 and loop[0].health.smoothings_refused == 0
    assert loop[1] < 0.3 * off[1], (off[1], loop[1])  # map RMSE, measured 0.097 -> 0.018 m
    assert on[0].health.smoothings > 5 and on[0].health.smoothings_refused == 0  # 9: lap 1 in 15 m steps, then the loop
    assert on[1] < 0.7 * off[1], (off[1], on[1])  # 0.053 m
    assert np.sqrt(np.mean(on[2] ** 2)) < np.sqrt(np.mean(off[2] ** 2))  # pose RMSE 0.072 -> 0.060 m


def test_the_worker_thread_changes_nothing_but_where_it_runs(circle_runs):
    on, inline = circle_runs["on"][0], circle_runs["inline"][0]
    assert on.health.smoothings == inline.health.smoothings > 0
    np.testing.assert_array_equal(on.pose, inline.pose)
    np.testing.assert_array_equal(on.lm[on.active], inline.lm[inline.active])


def test_a_refused_smoothing_leaves_the_filter_exactly_as_without_one(circle_runs):
    off, on, refused = circle_runs["off_tight"][0], circle_runs["on"][0], circle_runs["refused"][0]
    assert refused.health.smoothings == 0 and refused.health.smoothings_refused > 5
    np.testing.assert_array_equal(off.pose, refused.pose)
    np.testing.assert_array_equal(off.logw, refused.logw)


def test_a_failing_solve_is_counted_and_the_drive_goes_on(ads_dv, monkeypatch):
    import edge.slam.pose_graph as ls

    def broken(*a, **k):
        raise np.linalg.LinAlgError("singular")

    monkeypatch.setattr(ls, "smooth_frames", broken)
    slam, _, errs = _circle(ads_dv)
    assert slam.health.smoothings == 0 and slam.health.smoothings_refused > 0
    assert slam.health.healthy and np.isfinite(errs).all()


def test_a_smoothing_that_merges_a_twin_drops_it_from_every_particle(ads_dv):
    """BackEnd._apply with a result that gave one landmark's observations to another: the twin
    leaves every particle's map, the landmark it joined takes its count and its last sighting, and
    the particles still own their storage."""
    from concurrent.futures import Future

    from test_fastslam import drive_circle

    from edge.slam.pose_graph import SmoothResult

    slam, _, _, _ = drive_circle(ads_dv, 20.0, 8.0, particles=10, laps=0.2, smooth_every_m=0.0)
    i = int(np.argmax(slam.logw))
    slots = np.flatnonzero(slam.active[i])
    assert len(slots) > 4 and slam.health.smoothings == 0 and len(slam.back._hist_obs) > 10
    a, b = int(slots[1]), int(slots[3])
    seen_a, seen_b = int(slam.lm_seen[i, a]), int(slam.lm_seen[i, b])
    last = max(slam.lm_last[i, a], slam.lm_last[i, b])
    n = len(slam.back._hist_obs)
    lm = slam.lm[i, slots].copy()
    into = np.full(len(slots), -1)
    into[3] = 1
    moved = lm.copy()
    moved[3] = moved[1]
    observed = into < 0
    done = Future()
    done.set_result((slam.back._hist_pose[:n].copy(), SmoothResult(
        poses=slam.back._hist_pose[:n].copy(), landmarks=moved, observed=observed, merged_into=into, associations=1,
        iterations=1, cost_before=2.0, cost_after=1.0)))
    slam.back._apply({"job": done, "frames": n, "est": slam.back._hist_pose[n - 1].copy(), "slots": slots, "lm": lm})
    assert slam.health.smoothings == 1 and slam.health.merged_landmarks == 1
    assert not slam.active[:, b].any() and slam.active[:, a].all()
    assert (slam.lm_seen[:, a] == seen_a + seen_b).all() and (slam.lm_last[:, a] == last).all()
    assert slam.active.sum() == 10 * (len(slots) - 1)
    assert not np.shares_memory(slam.lm[0], slam.lm[1]) and not np.shares_memory(slam.active[0], slam.active[1])


def test_the_history_is_the_drive_frame_by_frame(circle_runs):
    from edge.errors import ConeracerError

    slam = circle_runs["on"][0]
    h = slam.history()
    assert h["forgotten"] == 0 and len(h["obs"]) == len(h["odo"]) == slam.back._frames
    # the odometry rows add up to the distance driven
    assert np.hypot(h["odo"][:, 0], h["odo"][:, 1]).sum() == pytest.approx(slam.odo_m, rel=1e-3)
    assert sum(len(o[0]) for o in h["obs"]) > 3 * len(h["obs"])  # 7 a frame on this ring
    h["odo"][:] = 0.0  # a copy
    assert slam.history()["odo"].any()
    with pytest.raises(ConeracerError, match="smooth=True"):
        FastSlam(SlamConfig(smooth=False)).history()


def _map_error(slam):
    from test_fastslam import ring

    cones, _ = ring(20.0)
    d = np.linalg.norm(slam.best_map()["xy"][:, None] - cones[None], axis=-1).min(axis=1)
    return float(np.sqrt(np.mean(d[d < 0.5] ** 2)))


def _stand(slam, frames):
    """Frames with nothing in view while the car stands (the end of a drive)."""
    t = slam.t
    for _ in range(frames):
        t += 0.04
        slam.predict(0.0, 0.0, t)
        slam.update(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0, np.int8), t=t)


def test_finish_solves_the_whole_drive_once_more(ads_dv):
    """FastSlam.finish at the end of a drive: the last half lap, driven after the loop's smoothing,
    is solved in too (the ring: map 0.054 -> 0.019 m). Applied on a later frame like any
    smoothing, or at once with wait=True; one already in flight goes first."""
    now, _, _ = _circle(ads_dv, smooth_threaded=False)
    later, _, _ = _circle(ads_dv, smooth_threaded=False)
    before, n = _map_error(now), now.health.smoothings
    assert now.finish(wait=True) and now.health.smoothings == n + 1
    assert _map_error(now) < 0.6 * before, (before, _map_error(now))
    assert later.finish() and later.back._pending is not None and later.health.smoothings == n
    _stand(later, 60)
    assert later.health.smoothings == n + 1 and later.back._pending is None
    np.testing.assert_allclose(later.best_map()["xy"], now.best_map()["xy"], atol=1e-9)
    # a smoothing in flight: it is applied first, then the drive is solved once more
    busy, _, _ = _circle(ads_dv, smooth_threaded=False)
    busy.back._submit()
    assert busy.finish() and busy.back._finish_asked
    _stand(busy, 120)
    assert busy.health.smoothings == n + 2 and busy.back._pending is None and not busy.back._finish_asked
    assert not FastSlam(SlamConfig(smooth=False)).finish()


def test_the_history_is_bounded(ads_dv):
    slam, _, _ = _circle(ads_dv, smooth_max_frames=200)
    assert 200 <= len(slam.back._hist_obs) <= 250 and slam.health.updates > 500 and slam.health.smoothings > 0
