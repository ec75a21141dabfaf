"""The policy runner: it refuses models that do not fit the car, and a NaN output is a fault."""

import re

import numpy as np
import pytest

from edge.actions import ActionTable
from edge.policy import OnnxPolicy, PolicyError, PolicyFault, PolicyView, PurePursuitPolicy, load_policy
from edge.profile import load_profile
from tests.onnx_models import linear_q_model


@pytest.fixture(scope="module")
def rc():
    return load_profile("rc-1-10")


def view(profile):
    s = profile.track.scale
    xs = np.arange(1, 12) * 2.0 * s
    xy = np.concatenate([np.column_stack([xs, np.full_like(xs, 1.5 * s)]), np.column_stack([xs, np.full_like(xs, -1.5 * s)])])
    colour = np.array([0] * len(xs) + [1] * len(xs))
    return PolicyView(np.zeros(3), xy, colour, np.full(len(xy), 5), 1.0, 0.0, 0.0, 1)


def test_a_fitting_model_loads_and_picks_from_the_action_table(tmp_path, rc):
    table = ActionTable.for_profile(rc)
    k = 7
    b = np.zeros(len(table), np.float32)
    b[k] = 10.0  # this action wins whatever the (small) weights say
    pol = OnnxPolicy(linear_q_model(tmp_path / "m.onnx", rc, b=b), rc)
    d = pol.decide(view(rc))
    assert d.action == k
    assert (d.steer_rad, d.accel_mps2) == table[k]
    assert len(pol.model_sha256) == 64


@pytest.mark.parametrize("over, needle", [
    ({"profile": "ads-dv"}, "trained for profile ads-dv, the car runs rc-1-10"),
    ({"encoder": "boundary/9"}, "model expects encoder boundary/9, this car gives boundary/1"),
    ({"encoder": "bitmap/1"}, "model input shape"),
    ({"encoder": None}, "metadata has no 'encoder'"),
    ({"action_table": '{"profile": "rc-1-10", "steer_rad": [0.0], "accel_mps2": [1.0]}'}, "action table of 1 actions"),
    ({"action_table": "not json"}, "action_table metadata is not valid"),
])
def test_a_mismatched_model_is_refused_naming_both_sides(tmp_path, rc, over, needle):
    path = linear_q_model(tmp_path / "m.onnx", rc, meta_over=over)
    with pytest.raises(PolicyError, match=re.escape(needle)):
        OnnxPolicy(path, rc)


def test_wrong_shapes_and_names_are_refused(tmp_path, rc):
    with pytest.raises(PolicyError, match="model input shape"):
        OnnxPolicy(linear_q_model(tmp_path / "a.onnx", rc, in_shape=(20,)), rc)
    with pytest.raises(PolicyError, match="the action table has 45 actions"):
        OnnxPolicy(linear_q_model(tmp_path / "b.onnx", rc, n_actions=9), rc)
    with pytest.raises(PolicyError, match="one input 'obs'"):
        OnnxPolicy(linear_q_model(tmp_path / "c.onnx", rc, input_name="x"), rc)


def test_a_corrupt_or_missing_file_is_a_clear_error(tmp_path, rc):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(PolicyError, match="onnxruntime cannot load it"):
        OnnxPolicy(bad, rc)
    with pytest.raises(PolicyError, match="no such file"):
        OnnxPolicy(tmp_path / "none.onnx", rc)
    with pytest.raises(PolicyError, match="needs a model file"):
        load_policy("onnx", rc)


def test_a_nan_q_value_is_a_policy_fault(tmp_path, rc):
    b = np.zeros(45, np.float32)
    b[3] = np.nan
    pol = OnnxPolicy(linear_q_model(tmp_path / "nan.onnx", rc, b=b), rc)
    with pytest.raises(PolicyFault, match="non-finite"):
        pol.decide(view(rc))


def test_pure_pursuit_on_a_straight_map_drives_straight_and_accelerates(rc):
    d = PurePursuitPolicy(rc).decide(view(rc))
    assert abs(d.steer_rad) < 0.05
    assert d.accel_mps2 > 0
