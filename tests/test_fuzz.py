"""Property tests: bad input of any shape gives a named error, never a crash."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge.detections import DetectionFrame, PayloadError, decode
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
