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
