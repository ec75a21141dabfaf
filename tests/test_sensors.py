"""Sensors: the stereo rig against OpenCV triangulation, noise statistics, the detection schema."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from edge.sensors.detections import COLOUR_CODE, DetectionFrame, PayloadError, decode
from edge.sensors.stereo import StereoTriangulator
from hil.sensors import BLUE, UNKNOWN, YELLOW, StereoRig, WheelSensors
from hil.vehicle import CarState


def _ideal(profile, **kw):
    """The profile's rig with every error source off (unless overridden)."""
    s = replace(profile.sensors, pixel_noise_px=0.0, detect_prob_near=1.0, detect_prob_far=1.0,
                false_positive_rate=0.0, colour_confusion=0.0, colour_unknown=0.0, **kw)
    return replace(profile, sensors=s)


def _grid(profile, n=40, seed=0):
    rng = np.random.default_rng(seed)
    r = rng.uniform(2.0, 0.9 * profile.sensors.max_range_m, n)
    a = rng.uniform(-0.4, 0.4, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def test_noise_free_pixels_triangulate_back_to_the_cones(profile):
    p = _ideal(profile)
    rig = StereoRig(p, np.random.default_rng(0))
    cones = _grid(p)
    f = rig.capture(np.zeros(3), cones, np.full(len(cones), BLUE), 0.0)
    assert len(f) == len(cones)
    cal = p.stereo
    P1 = cal.K1 @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = cal.K2 @ np.hstack([cal.R, cal.T[:, None]])
    X = cv2.triangulatePoints(P1, P2, np.vstack([f.u_left, f.v_left]), np.vstack([f.u_right, f.v_right]))
    X = (X[:3] / X[3]).T  # left-camera frame
    r_cl, t_cl = cal.car_to_left_camera()
    car = (X - t_cl) @ r_cl  # back to the car frame (r_cl is orthonormal)
    # detections come shuffled: match each back to its cone
    for pt in car:
        d = np.linalg.norm(cones - pt[:2], axis=1)
        assert d.min() < 1e-6
        assert pt[2] == pytest.approx(p.track.cone_height_m / 2, abs=1e-6)
    # rectified pair: same row, disparity = f B / Z
    np.testing.assert_allclose(f.v_left, f.v_right, atol=1e-9)
    z = X[:, 2]
    np.testing.assert_allclose(f.u_left - f.u_right, cal.K1[0, 0] * cal.baseline_m / z, rtol=1e-9)


def test_field_of_view_and_range(ads_dv):
    p = _ideal(ads_dv)
    rig = StereoRig(p, np.random.default_rng(0))
    r = p.sensors.max_range_m
    cones = np.array([[5.0, 0.0], [-5.0, 0.0], [r * 1.05, 0.0], [2.0, 8.0], [0.9 * r, 0.0]])
    f = rig.capture(np.zeros(3), cones, np.arange(5) % 2, 0.0)
    assert len(f) == 2  # ahead at 5 m, and at 0.9 range; not behind, too far, or off to the side
    w, h = p.stereo.image_size
    assert np.all((f.u_left >= 0) & (f.u_left < w) & (f.v_left >= 0) & (f.v_left < h))


def test_pose_moves_the_view(ads_dv):
    """The same cone seen from a moved and turned car lands on the same pixels."""
    p = _ideal(ads_dv)
    rig = StereoRig(p, np.random.default_rng(0))
    a = rig.capture(np.zeros(3), np.array([[8.0, 1.0]]), np.array([BLUE]), 0.0)
    yaw = 0.7
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.array([10.0, -3.0, yaw])
    cone_world = pose[:2] + np.array([8.0 * c - 1.0 * s, 8.0 * s + 1.0 * c])
    b = rig.capture(pose, cone_world[None], np.array([BLUE]), 0.0)
    assert a.u_left[0] == pytest.approx(b.u_left[0]) and a.v_right[0] == pytest.approx(b.v_right[0])


def test_misses_rise_with_range(ads_dv):
    p = replace(ads_dv, sensors=replace(_ideal(ads_dv).sensors, detect_prob_near=0.98, detect_prob_far=0.6))
    rig = StereoRig(p, np.random.default_rng(1))
    r = p.sensors.max_range_m
    near = np.column_stack([np.full(200, 0.25 * r), np.linspace(-0.5, 0.5, 200)])
    far = np.column_stack([np.full(200, 0.95 * r), np.linspace(-1.0, 1.0, 200)])
    n_near = sum(len(rig.capture(np.zeros(3), near, np.zeros(200, np.int8), 0.0)) for _ in range(20)) / 4000
    n_far = sum(len(rig.capture(np.zeros(3), far, np.zeros(200, np.int8), 0.0)) for _ in range(20)) / 4000
    assert n_near == pytest.approx(0.98 + (0.6 - 0.98) * 0.25**2, abs=0.02)
    assert n_far == pytest.approx(0.98 + (0.6 - 0.98) * 0.95**2, abs=0.03)


def test_false_positives_colour_confusion_and_pixel_noise(ads_dv):
    s = ads_dv.sensors
    rig = StereoRig(ads_dv, np.random.default_rng(2))
    empty = np.zeros((0, 2))
    fp = [len(rig.capture(np.zeros(3), empty, np.zeros(0, np.int8), 0.0)) for _ in range(4000)]
    assert np.mean(fp) == pytest.approx(s.false_positive_rate, rel=0.25)
    # colours: 2 % swapped, 3 % unknown (profile figures)
    p = replace(ads_dv, sensors=replace(s, false_positive_rate=0.0, detect_prob_near=1.0, detect_prob_far=1.0))
    rig = StereoRig(p, np.random.default_rng(3))
    cones = _grid(p, 50)
    col = []
    for _ in range(200):
        col.extend(rig.capture(np.zeros(3), cones, np.full(50, BLUE), 0.0).colour)
    col = np.array(col)
    assert np.mean(col == YELLOW) == pytest.approx(s.colour_confusion, abs=0.01)
    assert np.mean(col == UNKNOWN) == pytest.approx(s.colour_unknown, abs=0.01)
    # pixel noise: left-image error standard deviation is the profile's sigma
    clean = StereoRig(_ideal(ads_dv), np.random.default_rng(0)).capture(np.zeros(3), cones[:1], np.array([BLUE]), 0.0)
    noisy = StereoRig(replace(_ideal(ads_dv), sensors=replace(_ideal(ads_dv).sensors, pixel_noise_px=s.pixel_noise_px)),
                      np.random.default_rng(4))
    du = [noisy.capture(np.zeros(3), cones[:1], np.array([BLUE]), 0.0).u_left[0] - clean.u_left[0] for _ in range(3000)]
    assert np.std(du) == pytest.approx(s.pixel_noise_px, rel=0.1)


def test_same_seed_same_frames(rc):
    cones = _grid(rc)
    a = StereoRig(rc, np.random.default_rng(9)).capture(np.zeros(3), cones, np.zeros(len(cones), np.int8), 1.0)
    b = StereoRig(rc, np.random.default_rng(9)).capture(np.zeros(3), cones, np.zeros(len(cones), np.int8), 1.0)
    assert a.encode() == b.encode()


def test_the_rig_can_say_which_cone_each_detection_is_without_changing_the_frames(rc):
    """`truth_ids` (for `slam eval --oracle`): per frame seq, the true cone of each detection in the
    frame's own (shuffled) order, -1 for a false positive; the frames themselves stay the same."""
    cones = _grid(rc)
    p = replace(rc, sensors=replace(rc.sensors, false_positive_rate=3.0))
    plain, told = StereoRig(p, np.random.default_rng(5)), StereoRig(p, np.random.default_rng(5))
    told.truth_ids = {}
    tri = StereoTriangulator(p)
    fp, m2, m2_wrong = 0, [], []
    for k in range(20):
        a = plain.capture(np.zeros(3), cones, np.zeros(len(cones), np.int8), 0.1 * k)
        b = told.capture(np.zeros(3), cones, np.zeros(len(cones), np.int8), 0.1 * k)
        assert a.encode() == b.encode()
        ids = told.truth_ids[b.seq]
        assert len(ids) == len(b)
        obs = tri.observe(b)
        hit = ids[obs.index]
        real = hit >= 0
        # each detection triangulates where the cone it is said to be is, by its own covariance
        inv = np.linalg.inv(obs.cov[real])
        for other, out in ((hit[real], m2), ((hit[real] + 1) % len(cones), m2_wrong)):
            d = obs.xy[real] - cones[other]
            out.extend(np.einsum("ni,nij,nj->n", d, inv, d))
        fp += int((ids < 0).sum())
    assert np.mean(np.array(m2) < 9.21) > 0.97  # chi-square 2 dof, 99 %
    assert np.mean(np.array(m2_wrong) < 9.21) < 0.1
    assert fp > 20  # false positives were there, and were told apart
    assert plain.truth_ids is None


# -- the detection message ----------------------------------------------------------------------


def test_detection_round_trip(ads_dv):
    f = StereoRig(ads_dv, np.random.default_rng(0)).capture(np.zeros(3), _grid(ads_dv), np.zeros(40, np.int8), 3.25)
    g = decode(f.encode())
    assert g.seq == f.seq and g.stamp_s == 3.25 and g.image_size == f.image_size
    np.testing.assert_allclose(g.u_left, f.u_left, atol=1e-3)
    np.testing.assert_array_equal(g.colour, f.colour)


def _payload(**over):
    doc = json.loads(DetectionFrame(seq=1, stamp_s=0.5, image_size=(640, 480), u_left=np.array([1.0]),
                                    v_left=np.array([2.0]), u_right=np.array([0.5]), v_right=np.array([2.0]),
                                    colour=np.array([COLOUR_CODE["blue"]], np.int8),
                                    confidence=np.array([0.9])).encode())
    for k, v in over.items():
        if k.startswith("cones."):
            doc["cones"][k[6:]] = v
        else:
            doc[k] = v
    return json.dumps(doc)


@pytest.mark.parametrize(
    "payload, needle",
    [
        (b"\x00\xff", "not JSON"),
        ("[1, 2]", "JSON object"),
        (_payload(schema="other"), "schema"),
        (_payload(version=2), "version 2 not supported"),
        (_payload(seq=-1), "seq"),
        (_payload(stamp_s="soon"), "stamp_s"),
        (_payload(image_size=[640]), "image_size"),
        (_payload(**{"cones.u_right": [1.0, 2.0]}), "cones.u_right has 2 entries"),
        (_payload(**{"cones.colour": ["green"]}), "unknown colour 'green'"),
        (_payload(**{"cones.confidence": ["high"]}), "cones.confidence must hold numbers"),
        (_payload(cones=None), "'cones' must be an object"),
    ],
)
def test_bad_payloads_are_named(payload, needle):
    with pytest.raises(PayloadError) as e:
        decode(payload)
    assert needle in str(e.value)


# -- wheels, steering, IMU ----------------------------------------------------------------------


def test_wheel_speeds_and_encoders(rc):
    rng = np.random.default_rng(0)
    ws = WheelSensors(rc, 2, rng)
    s = CarState.at(np.zeros((2, 3)), np.array([2.0, 0.0]))
    out = ws.read(s)
    expected = 2.0 / rc.vehicle.wheel_radius_m * 60 / (2 * math.pi)
    assert np.all(np.abs(out["wheel_rpm"][0] - expected) < 4 * rc.sensors.wheel_speed_noise_rpm + 1)
    assert np.all(out["wheel_rpm"] == np.round(out["wheel_rpm"]))  # 1 rpm, as on CAN
    assert np.all(out["wheel_rpm"][1] <= 4 * rc.sensors.wheel_speed_noise_rpm + 1)
    # pulses: one revolution = pulses_per_rev; the 16-bit counter wraps
    rev_time = 2 * math.pi * rc.vehicle.wheel_radius_m / 2.0
    ws.advance(s, rev_time)
    assert np.all(ws.read(s)["wheel_pulses"][0] == rc.encoder.pulses_per_rev)
    ws.advance(s, rev_time * (65536 // rc.encoder.pulses_per_rev))
    assert np.all(ws.read(s)["wheel_pulses"][0] < 65536)
    # in a left turn the right wheels roll faster than the left ones
    s = CarState.at(np.zeros((1, 3)), 2.0)
    s.r[:] = 2.0
    v = ws.true_wheel_speed(s)[0]
    assert v[1] > v[0] and v[3] > v[2]
    # IMU: yaw rate plus a per-car bias
    s.r[:] = 0.0
    imu = np.mean([ws.read(s)["yaw_rate_radps"][0] for _ in range(2000)])
    assert imu == pytest.approx(ws.bias[0], abs=3 * rc.sensors.yaw_rate_noise_radps / math.sqrt(2000) + 1e-4)


@pytest.mark.parametrize("slip", [0.0, 0.3])
def test_compiled_wheel_sensors_draw_and_compute_what_the_numpy_path_does(rc, ads_dv, slip):
    """The wheel sensors' kernels (speed, advance, read) against their numpy expressions: the same
    generator state in, the same numbers out, bit for bit, for several cars, both profiles (rc-1-10
    without an IMU, ads-dv with one), a steered car sliding sideways, and a wheel-slip fault."""
    for profile in (rc, ads_dv):
        a, b, c = (WheelSensors(profile, 3, np.random.default_rng(7)) for _ in range(3))
        assert a.compiled
        b.compiled = False
        s = CarState.at(np.zeros((3, 3)), np.array([4.0, 0.0, 11.0]))
        s.vy[:] = [0.3, 0.0, -0.8]
        s.r[:] = [0.5, 0.0, -1.2]
        s.steer[:] = [0.2, 0.0, -0.35]
        for _ in range(20):
            ws_a, ws_b = a.true_wheel_speed(s), b.true_wheel_speed(s)
            assert np.array_equal(ws_a, ws_b)
            a.advance(s, 0.01, slip, ws_a)
            b.advance(s, 0.01, slip, ws_b)
            assert np.array_equal(a.angle, b.angle)
            assert np.array_equal(c.speed_and_advance(s, 0.01, slip), ws_a) and np.array_equal(c.angle, a.angle)
            ra, rb = a.read(s, slip, ws_a), b.read(s, slip, ws_b)
            assert ra.keys() == rb.keys() and ("yaw_rate_radps" in ra) == bool(profile.sensors.imu)
            for k in ra:
                assert ra[k].dtype == rb[k].dtype and np.array_equal(ra[k], rb[k]), k
        assert a.rng.random() == b.rng.random()  # and the generators stand at the same place
