"""Race control on a ring track where every answer is known, and the world's determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.race import CONE_PENALTY_S, RaceControl
from hil.track import Track
from hil.vehicle import CarState, Command
from hil.world import World

R_IN, R_OUT = 20.0, 24.0
R_MID = 0.5 * (R_IN + R_OUT)


def ring(n=40) -> Track:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    circle = np.column_stack([np.cos(a), np.sin(a)])
    # counter-clockwise, blue inside; start on the +x axis heading +y; orange cones at the line
    orange = np.array([[R_IN - 0.3, 0.0], [R_OUT + 0.3, 0.0]])
    return Track("ring", blue=R_IN * circle, yellow=R_OUT * circle, orange=orange,
                 start_pose=np.array([R_MID, -2.0, math.pi / 2]))


def at_angle(theta: float, radius: float = R_MID) -> CarState:
    return CarState.at([[radius * math.cos(theta), radius * math.sin(theta), theta + math.pi / 2]])


@pytest.fixture
def rc_ring(ads_dv):
    t = ring()
    race = RaceControl(t, 1, laps=2, car_size_m=(2.9, 1.45), wheel_pos_m=np.array([[0.8, 0.6], [0.8, -0.6], [-0.8, 0.6], [-0.8, -0.6]]),
                       cone_radius_m=0.114, stall_s=5.0)
    return t, race


def _drive(race, thetas, t0=0.0, dt=0.1, radius=R_MID):
    t = t0
    for th in thetas:
        t += dt
        race.update(t, at_angle(th, radius))
    return t


def test_geometry_of_the_ring():
    g = ring().geometry()
    assert g.length_m == pytest.approx(2 * math.pi * R_MID, rel=0.01)
    assert g.width.mean() == pytest.approx(R_OUT - R_IN, rel=0.02)


def test_laps_are_counted_and_timed_from_the_first_crossing(rc_ring):
    _, race = rc_ring
    start = at_angle(-0.1)  # just behind the line: timing starts at the crossing
    race.reset(start.x, start.y)
    thetas = np.linspace(-0.1, 2.3 * 2 * math.pi, 1000)
    _drive(race, thetas[1:])
    res = race.result()
    assert res["laps_completed"] == 2 and res["finished"]
    # 1000 steps of 0.1 s over 2.3 laps + 0.1 rad: one lap takes (2 pi) / (dtheta / 0.1 s)
    dtheta = thetas[1] - thetas[0]
    lap = 2 * math.pi / dtheta * 0.1
    assert res["lap_times_s"][0] == pytest.approx(lap, abs=0.25)
    assert res["lap_times_s"][1] == pytest.approx(lap, abs=0.25)
    assert res["off_track"] == 0 and res["cones_hit"] == 0
    assert res["checkpoints_claimed"] == res["checkpoints_total"]


def test_off_track_counts_excursions(rc_ring):
    _, race = rc_ring
    s = at_angle(0.2)
    race.reset(s.x, s.y)
    t = _drive(race, [0.25, 0.3])
    t = _drive(race, [0.35], t, radius=R_IN - 0.3)  # wheels inside the inner boundary
    t = _drive(race, [0.4, 0.45], t)
    t = _drive(race, [0.5, 0.55], t, radius=R_OUT + 0.2)
    _drive(race, [0.6], t)
    res = race.result()
    assert res["off_track"] == 2
    assert res["off_track_s"] == pytest.approx(0.3, abs=1e-9)
    assert not res["dnf"]


def test_cone_hit_counts_once_and_adds_two_seconds(rc_ring):
    track, race = rc_ring
    s = at_angle(-0.05)
    race.reset(s.x, s.y)
    t = _drive(race, np.linspace(0.0, 0.5, 10))
    # drive over the cone at angle ~ 2 pi * 3/40 on the inner circle, twice
    a = 2 * math.pi * 3 / 40
    t = _drive(race, [a, a], t, radius=R_IN + 0.6)
    t = _drive(race, np.linspace(a + 0.05, 2 * math.pi + 0.2, 200), t)
    res = race.result()
    assert res["cones_hit"] == 1
    assert res["lap_penalties_s"][0] == CONE_PENALTY_S


def test_dnf_when_the_car_stops(rc_ring):
    _, race = rc_ring
    s = at_angle(0.1)
    race.reset(s.x, s.y)
    _drive(race, [0.1] * 80)  # 8 s standing still, stall limit 5 s
    res = race.result()
    assert res["dnf"] and res["dnf_reason"] == "no progress"


def test_dnf_when_the_car_leaves_the_track(rc_ring):
    _, race = rc_ring
    s = at_angle(0.1)
    race.reset(s.x, s.y)
    _drive(race, np.linspace(0.1, 0.3, 20), radius=R_OUT + 5.0)
    assert race.result()["dnf_reason"] == "left the track"


def test_world_is_deterministic_per_seed(rc):
    track = ring().scaled(rc.track.scale)

    def run(seed):
        w = World(track, rc, laps=1, seed=seed)
        frames, poses = [], []
        for _ in range(300):
            out = w.step(Command(steer_rad=0.05, torque_nm=0.2))
            frames += [f.encode() for _, f in out.detections]
            poses.append(w.state.pose()[0].copy())
        return frames, np.array(poses), out.wheels

    a, b, c = run(5), run(5), run(6)
    assert a[0] == b[0] and np.array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2]["wheel_rpm"], b[2]["wheel_rpm"])
    assert a[0] != c[0]
    assert np.array_equal(a[1], c[1])  # noise never touches the true motion


def test_camera_rate_and_latency(ads_dv):
    w = World(ring(), ads_dv, laps=1, seed=0)
    delivered = []
    for _ in range(int(2.0 / w.dt)):
        out = w.step(Command(torque_nm=50.0))
        delivered += [(out.t, f.stamp_s) for _, f in out.detections]
    rate = ads_dv.sensors.camera_rate_hz
    assert len(delivered) == pytest.approx(2.0 * rate, abs=2)
    lat = np.array([t - stamp for t, stamp in delivered])
    assert np.all(lat >= ads_dv.sensors.latency_s - 1e-9)
    assert np.all(lat < ads_dv.sensors.latency_s + w.dt + 1e-9)


def _race_pair(track, n, laps=2, max_time_s=None):
    kw = dict(car_size_m=(2.9, 1.45), wheel_pos_m=np.array([[0.8, 0.6], [0.8, -0.6], [-0.8, 0.6], [-0.8, -0.6]]),
              cone_radius_m=0.114, stall_s=3.0, max_time_s=max_time_s)
    return RaceControl(track, n, laps, backend="numba", **kw), RaceControl(track, n, laps, backend="numpy", **kw)


def _weave(g, n, steps, dt, rng):
    """n cars along the centreline at their own speeds, weaving sideways by their own amplitudes (some
    off the track and through the cones), one stopping, one turning back, one drifting off for good,
    one too slow for the time limit: every race event happens."""
    L = g.length_m
    s = np.zeros(n) - 3.0
    amp = np.linspace(0.0, 1.6, n) * float(np.median(g.width))
    speed = rng.uniform(12.0, 20.0, n)
    speed[3] = 2.0
    freq = rng.uniform(0.2, 1.0, n)
    out = []
    for k in range(steps):
        t = (k + 1) * dt
        v = speed.copy()
        v[1] = speed[1] if t < 8.0 else 0.0  # stops: no progress
        v[2] = speed[2] if t < 6.0 else -speed[2]  # turns back: wrong way
        s = s + v * dt
        # between the centreline's points (a car exactly on a vertex's bisector is a tie that the two
        # backends may break to either side of the vertex)
        i = np.searchsorted(g.s, s % L) % len(g.s)
        hd = g.heading[i]
        closed = np.vstack([g.centreline, g.centreline[:1]])
        sc = np.append(g.s, L)
        cx, cy = np.interp(s % L, sc, closed[:, 0]), np.interp(s % L, sc, closed[:, 1])
        off = amp * np.sin(2 * np.pi * freq * t)
        off[4] = max(t - 4.0, 0.0) * 2.0
        x = cx - off * np.sin(hd)
        y = cy + off * np.cos(hd)
        yaw = hd + 0.3 * np.sin(2 * np.pi * freq * t + 1.0)
        out.append((t, CarState.at(np.column_stack([x, y, yaw]))))
    return out


@pytest.mark.parametrize("which", ["ring", "fsg"])
def test_the_compiled_race_control_agrees_with_numpy_step_by_step(which):
    if which == "ring":
        track = ring()
    else:
        from hil.trackio import load_track
        from hil.tracks import DEFAULT_TRACK
        track = load_track(DEFAULT_TRACK)
    n = 10
    fast, ref = _race_pair(track, n, max_time_s=40.0)
    g = track.geometry()
    start = CarState.at(np.repeat(g.start_pose[None, :], n, axis=0))
    fast.reset(start.x, start.y)
    ref.reset(start.x, start.y)
    fields = ["progress", "s_prev", "timing", "lap_start_t", "laps", "off", "off_track", "off_track_s", "centre_off_s",
              "cones_hit", "lap_cones", "best_progress", "best_progress_t", "dnf", "finished"]
    for t, st in _weave(g, n, 2500, 0.02, np.random.default_rng(3)):
        ea, eb = fast.update(t, st), ref.update(t, st)
        for k in eb:
            np.testing.assert_array_equal(ea[k], eb[k], err_msg=f"{k} at t={t}")
        for f in fields:
            np.testing.assert_allclose(getattr(fast.race, f), getattr(ref.race, f), rtol=0, atol=1e-9, err_msg=f"{f} at t={t}")
        np.testing.assert_array_equal(fast.hit_by, ref.hit_by)
        np.testing.assert_array_equal(fast.claimed, ref.claimed)
    for i in range(n):
        assert fast.result(i) == ref.result(i)
    # the drive exercised every event, so the agreement means something
    r = ref.race
    assert r.laps.max() >= 1 and r.finished.any() and r.off_track.sum() > 0 and r.cones_hit.sum() > 0
    assert ref.claimed.any()
    assert {"no progress", "wrong way"} <= set(r.dnf_reason) and ("left the track" in r.dnf_reason or "time limit" in r.dnf_reason)
