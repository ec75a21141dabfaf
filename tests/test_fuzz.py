"""Property tests: bad input of any shape gives a named error, never a crash."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.sensors.detections import DetectionFrame, PayloadError, decode
from hil.track import Track
from hil.validate import validate_track

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)


@given(st.binary(max_size=200))
def test_decode_never_crashes_on_bytes(raw):
    try:
        assert isinstance(decode(raw), DetectionFrame)
    except PayloadError:
        pass


@given(json_values)
def test_decode_never_crashes_on_json(value):
    try:
        decode(json.dumps(value))
    except PayloadError:
        pass


@given(st.dictionaries(st.sampled_from(["u_left", "v_left", "u_right", "v_right", "colour", "confidence"]),
                       json_values, max_size=6))
def test_decode_never_crashes_on_cone_arrays(cones):
    doc = {"schema": "coneracer/detections", "version": 1, "seq": 0, "stamp_s": 0.0, "image_size": [10, 10],
           "cones": cones}
    try:
        decode(json.dumps(doc))
    except PayloadError:
        pass


coords = st.floats(min_value=-200, max_value=200) | st.sampled_from([float('nan'), float('inf'), -float('inf')])
clouds = st.lists(st.tuples(coords, coords), max_size=40).map(lambda v: np.array(v, float).reshape(-1, 2))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(clouds, clouds, st.booleans())
def test_validation_returns_errors_never_raises(blue, yellow, with_start):
    start = np.array([0.0, 0.0, 0.3]) if with_start else None
    errors = validate_track(Track("fuzz", blue=blue, yellow=yellow, start_pose=start), 2.5)
    assert isinstance(errors, list) and all(isinstance(e, str) and e for e in errors)


_A = np.linspace(0, 2 * np.pi, 30, endpoint=False)
_RING_IN = np.column_stack([np.cos(_A), np.sin(_A)]) * 20.0
_RING_OUT = np.column_stack([np.cos(_A), np.sin(_A)]) * 24.0


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.integers(0, 29), max_size=20), st.lists(st.integers(0, 29), max_size=5),
       st.floats(0.0, 3.0), st.integers(0, 2**32 - 1))
def test_damaged_real_looking_tracks_give_errors_not_crashes(drop, dup, jitter, seed):
    """A good ring with cones dropped, duplicated and jittered: valid or a named error."""
    rng = np.random.default_rng(seed)
    keep = np.setdiff1d(np.arange(30), drop)
    blue = np.vstack([_RING_IN[keep], _RING_IN[dup]]) + rng.normal(0, jitter, (len(keep) + len(dup), 2))
    yellow = _RING_OUT + rng.normal(0, jitter, (30, 2))
    errors = validate_track(Track("damaged", blue=blue, yellow=yellow), 2.5)
    assert isinstance(errors, list)
    if not errors:
        g = Track("damaged", blue=blue, yellow=yellow).geometry()
        assert np.all(np.isfinite(g.centreline)) and g.length_m > 0


# -- the core's handlers: nothing gets past count-and-drop ---------------------------------------

from edge.can.ai_half import AS_DRIVING, AS_READY  # noqa: E402
from edge.policy.runner import PurePursuitPolicy  # noqa: E402
from edge.profile import load_profile  # noqa: E402
from edge.runtime.core import CoreConfig, EdgeCore  # noqa: E402
from edge.runtime.zenoh_io import decode_estop  # noqa: E402
from edge.sensors.imu import ImuLimits, ImuSample  # noqa: E402
from edge.sensors.imu import decode as decode_imu  # noqa: E402
from hil.attack import RAW_ATTACKS, hammer  # noqa: E402

_RC = load_profile("rc-1-10")


def _core():
    return EdgeCore(_RC, PurePursuitPolicy(_RC), CoreConfig())


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["on_detections", "on_imu", "on_estop"]), st.binary(max_size=400) | json_values.map(
    lambda v: json.dumps(v).encode()))
def test_no_payload_escapes_a_core_handler(handler, payload):
    core = _core()
    out = getattr(core, handler)(1.0, payload)
    bad = [d for ch, d in out.records if ch == "health/bad_payload"]
    c = core.count
    assert len(bad) == c.bad_detections + c.bad_imu + c.bad_estop  # every refusal is counted and noted
    assert all(isinstance(d["error"], str) and d["error"] for d in bad)


@pytest.mark.parametrize("payload", RAW_ATTACKS, ids=lambda p: repr(p[:12]))
def test_the_known_attacks_are_counted_and_dropped_fast(payload):
    import time

    core = _core()
    for handler in ("on_detections", "on_imu", "on_estop"):
        t0 = time.perf_counter()
        out = getattr(core, handler)(1.0, payload)
        assert time.perf_counter() - t0 < 1.0  # bounded before parsing (a loose bound: not a timing test)
        assert [ch for ch, _ in out.records] == ["health/bad_payload"]
    assert core.count.bad_detections == core.count.bad_imu == core.count.bad_estop == 1


def _det(n, size=(640, 480)):
    return {"schema": "coneracer/detections", "version": 1, "seq": 1, "stamp_s": 1.0, "image_size": list(size),
            "cones": {"u_left": [300.0] * n, "v_left": [300.0] * n, "u_right": [290.0] * n, "v_right": [300.0] * n,
                      "colour": ["blue"] * n, "confidence": [0.9] * n}}


@pytest.mark.parametrize("change, what", [
    (lambda d: d.update(version=True), "version"),
    (lambda d: d.update(seq=10 ** 30), "integer of"),
    (lambda d: d["cones"].update({k: v * 500 for k, v in d["cones"].items()}), "over the limit"),
    (lambda d: d["cones"]["u_left"].__setitem__(0, 1e308), "u_left[0]"),
    (lambda d: d["cones"]["confidence"].__setitem__(0, 7.0), "confidence[0]"),
    (lambda d: d.update(image_size=[True, 480]), "image_size"),
    (lambda d: d.update(stamp_s=1e300), "stamp_s"),
])
def test_detection_limits_name_what_broke(change, what):
    d = _det(3)
    change(d)
    with pytest.raises(PayloadError, match=what.replace("[", r"\[")):
        decode(json.dumps(d))


def test_a_frame_of_the_wrong_image_size_is_refused_by_the_core():
    core = _core()
    out = core.on_detections(1.0, json.dumps(_det(2, size=(1920, 1080))).encode())
    assert core.count.bad_detections == 1 and "calibrated" in out.records[0][1]["error"]


def test_an_implausible_yaw_rate_is_a_bad_sample_and_the_pose_stays_finite():
    core = _core()
    lim = ImuLimits.for_profile(_RC)
    with pytest.raises(PayloadError, match="yaw_rate_radps"):
        decode_imu(ImuSample(1.0, 1e308).encode(), lim)
    assert decode_imu(ImuSample(1.0, 0.9 * lim.yaw_rate_radps).encode(), lim).yaw_rate_radps > 0
    c = core.codec
    for i in range(200):  # standing in READY with an IMU that reads 1e308: the gyro bias must not overflow
        t = i * 0.01
        core.on_imu(t, ImuSample(t, 1e308).encode())
        core.on_can(t, c.encode("VCU2AI_Status", {"handshake": i % 2, "as_state": AS_READY, "ami_state": 4}, t))
        core.on_can(t, c.encode("VCU2AI_Speeds", {}, t))
        core.tick(t)
    assert core.count.bad_imu == 200 and np.all(np.isfinite(core.current_pose()[0]))


def test_estop_refuses_version_true():
    with pytest.raises(PayloadError):
        decode_estop(json.dumps({"schema": "coneracer/estop", "version": True, "pressed": True}).encode())


def test_the_fuzz_harness_finds_no_escape_and_no_broken_limit():
    rep = hammer(_core(), np.random.default_rng(3), 3000, 1500)
    assert rep.can_frames == 3000 and rep.payloads == 1500 and rep.ticks > 50
    assert rep.escaped == 0, rep.first_escape
    assert rep.limit_violations == 0, rep.first_violation
    assert rep.bad_counted > 500  # most of what it sends is refused, and counted


def test_the_fuzz_harness_would_see_an_escape():
    core = _core()

    def boom(t, payload):
        raise RuntimeError("handler bug")

    core.on_imu = boom
    rep = hammer(core, np.random.default_rng(0), 10, 200)
    assert rep.escaped > 0 and "handler bug" in rep.first_escape
