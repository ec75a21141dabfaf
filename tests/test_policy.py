"""The policy runner: it refuses models that do not fit the car, and a NaN output is a fault."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from edge.policy.actions import ActionTable
from edge.policy.runner import OnnxPolicy, PolicyError, PolicyFault, PolicyView, PurePursuitPolicy, load_policy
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
    ({"encoder": "boundary/9"}, "model expects encoder boundary/9, this car gives boundary/4"),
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
    with pytest.raises(PolicyError, match="the action table has 105 actions"):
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


def test_a_model_with_nan_q_values_is_refused_at_warm_up(tmp_path, rc):
    b = np.zeros(len(ActionTable.for_profile(rc)), np.float32)
    b[3] = np.nan
    with pytest.raises(PolicyError, match="warm-up gives non-finite Q-values"):
        OnnxPolicy(linear_q_model(tmp_path / "nan.onnx", rc, b=b), rc)


def test_nan_or_a_runtime_error_while_driving_is_a_policy_fault(tmp_path, rc):
    pol = OnnxPolicy(linear_q_model(tmp_path / "ok.onnx", rc), rc)
    n = len(ActionTable.for_profile(rc))
    pol.session = type("S", (), {"run": lambda self, *a: [np.full((1, n), np.nan, np.float32)]})()
    with pytest.raises(PolicyFault, match="non-finite"):
        pol.decide(view(rc))

    def boom(*a):
        raise RuntimeError("[ONNXRuntimeError] : 6 : RUNTIME_EXCEPTION")

    pol.session = type("S", (), {"run": lambda self, *a: boom()})()
    with pytest.raises(PolicyFault, match="onnxruntime failed: RuntimeError"):
        pol.decide(view(rc))


def test_a_model_over_the_decision_budget_is_refused(tmp_path, rc):
    path = linear_q_model(tmp_path / "ok.onnx", rc)
    assert OnnxPolicy(path, rc).inference_p99_ms < 5.0
    with pytest.raises(PolicyError, match=r"inference p99 .* over the decision budget of 1e-06 ms"):
        OnnxPolicy(path, rc, budget_ms=1e-6)


def test_a_pinned_sha256_refuses_any_other_model(tmp_path, rc):
    from edge.policy.runner import file_sha256

    path = linear_q_model(tmp_path / "ok.onnx", rc)
    assert OnnxPolicy(path, rc, sha256=file_sha256(path).upper()).model_sha256 == file_sha256(path)
    with pytest.raises(PolicyError, match=r"pinned to 0000000000000000\.\.\. \(\[policy\] sha256\)"):
        OnnxPolicy(path, rc, sha256="0" * 64)


def test_pure_pursuit_on_a_straight_map_drives_straight_and_accelerates(rc):
    d = PurePursuitPolicy(rc).decide(view(rc))
    assert abs(d.steer_rad) < 0.05
    assert d.accel_mps2 > 0


def test_a_model_trained_to_hold_its_action_holds_it_on_the_car(tmp_path, rc):
    """decision_period_s in the metadata: the car decides at the rate the model was trained at."""
    import dataclasses

    table = ActionTable.for_profile(rc)
    d_in = 4 * 8 + 5  # boundary/4: the boundaries, speed, yaw rate, steer, the planner's hint
    w = np.zeros((d_in, len(table)), np.float32)
    w[4 * 8, 3] = 10.0  # the speed input picks action 3 ...
    b = np.zeros(len(table), np.float32)
    b[5] = 5.0  # ... over action 5 once speed / v_max > 0.5
    m = linear_q_model(tmp_path / "hold.onnx", rc, w=w, b=b, meta_over={"decision_period_s": "0.05"})
    pol = OnnxPolicy(m, rc)
    slow, fast = view(rc), dataclasses.replace(view(rc), speed_mps=0.9 * rc.max_speed_mps)
    assert pol.decide(dataclasses.replace(slow, t=1.00)).action == 5
    assert pol.decide(dataclasses.replace(fast, t=1.03)).action == 5, "held for the 50 ms period"
    assert pol.decide(dataclasses.replace(fast, t=1.05)).action == 3, "a new decision once the period is up"
    pol.reset()
    assert pol.decide(dataclasses.replace(slow, t=1.06)).action == 5, "reset forgets the held action"
    free = OnnxPolicy(linear_q_model(tmp_path / "free.onnx", rc, w=w, b=b), rc)  # no period: every call decides
    assert free.decide(dataclasses.replace(slow, t=1.0)).action == 5
    assert free.decide(dataclasses.replace(fast, t=1.001)).action == 3
    with pytest.raises(PolicyError, match="decision_period_s"):
        OnnxPolicy(linear_q_model(tmp_path / "bad.onnx", rc, meta_over={"decision_period_s": "soon"}), rc)


def test_pure_pursuit_starts_when_the_first_mapped_pair_is_beyond_a_step(rc):
    """On a start line the cones beside the car are outside the cameras' view: the nearest mapped
    pair can lie further ahead than one step of the centreline chain (within the cameras' range).
    The car must still drive off (it once stood on the line until race control gave up)."""
    s = rc.track.scale
    first = 0.9 * rc.sensors.max_range_m  # beyond a chain step (8 m at full scale), within range
    assert first > 8.0 * s
    xs = first + np.arange(0, 6) * 2.0 * s
    xy = np.concatenate([np.column_stack([xs, np.full_like(xs, 1.5 * s)]), np.column_stack([xs, np.full_like(xs, -1.5 * s)])])
    colour = np.array([0] * len(xs) + [1] * len(xs))
    d = PurePursuitPolicy(rc).decide(PolicyView(np.zeros(3), xy, colour, np.full(len(xy), 5), 0.0, 0.0, 0.0, 1))
    assert abs(d.steer_rad) < 0.05
    assert d.accel_mps2 > 0
    # and a pair beyond the cameras' range is still not jumped to
    d = PurePursuitPolicy(rc).decide(PolicyView(np.zeros(3), xy + [rc.sensors.max_range_m, 0.0], colour,
                                                np.full(len(xy), 5), 0.0, 0.0, 0.0, 1))
    assert d.accel_mps2 <= 0


def test_centre_point_thinning_keeps_what_the_plain_greedy_loop_keeps():
    """`merge_near` (bit masks over one pairwise test) against the plain loop it replaced: in
    order of x, keep a point unless it is within the radius of one kept already. Random sets
    with near-duplicates, a NaN point and exact ties."""
    from edge.planning.map_pursuit import merge_near

    def plain(p, radius):
        out = []
        for i in np.argsort(p[:, 0], kind="stable"):
            if not out or np.min(np.linalg.norm(p[out] - p[i], axis=1)) > radius:
                out.append(int(i))
        return out

    rng = np.random.default_rng(3)
    for trial in range(200):
        n = int(rng.integers(1, 90))
        p = rng.uniform(-10, 10, (n, 2))
        p = np.concatenate([p, p[: n // 3] + rng.normal(0, 0.3, (n // 3, 2)), p[:2]])  # twins and exact copies
        if trial % 7 == 0:
            p[rng.integers(len(p))] = np.nan
        assert merge_near(p, 0.75) == plain(p, 0.75)
    assert merge_near(np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]]), 0.75) == [0, 2]


def test_a_model_trained_under_the_speed_envelope_gets_it_on_the_car(tmp_path, rc):
    """`speed_envelope` in the metadata: the runner caps the chosen acceleration by the planner's
    speed on the mapped path; the steering stays the network's. A model without the key, or one
    loaded with envelope=None, drives the table's value. Bad metadata is refused, named."""
    import dataclasses
    import json

    from edge.planning.envelope import EnvelopeSpec, SpeedEnvelope

    table = ActionTable.for_profile(rc)
    k = int(np.flatnonzero((table.accel_mps2 == table.accel_mps2.max()) & (table.steer_rad > 0))[0])
    b = np.zeros(len(table), np.float32)
    b[k] = 10.0  # full throttle, steering left
    spec = EnvelopeSpec(0.35).to_json()
    pol = OnnxPolicy(linear_q_model(tmp_path / "env.onnx", rc, b=b, meta_over={"speed_envelope": spec}), rc)
    fast = dataclasses.replace(view(rc), speed_mps=0.75 * rc.max_speed_mps)  # over what a 6 m mapped straight allows
    v_ref = SpeedEnvelope(rc).limit(fast)
    assert 0.0 < v_ref < fast.speed_mps
    d = pol.decide(fast)
    assert d.action == k and d.steer_rad == table[k][0], "the steering is the network's"
    assert d.accel_mps2 < 0.0 and d.info["v_ref"] == pytest.approx(v_ref, abs=1e-3), "above v_ref: braking"
    slow = dataclasses.replace(view(rc), speed_mps=0.0)
    assert pol.decide(slow).accel_mps2 == table[k][1], "well below v_ref: the table's value"
    plain = OnnxPolicy(linear_q_model(tmp_path / "plain.onnx", rc, b=b), rc)
    assert plain.envelope is None and plain.decide(fast).accel_mps2 == table[k][1]
    assert OnnxPolicy(tmp_path / "env.onnx", rc, envelope=None).decide(fast).accel_mps2 == table[k][1]
    assert OnnxPolicy(tmp_path / "plain.onnx", rc, envelope=EnvelopeSpec(0.35)).decide(fast).accel_mps2 < 0.0
    for bad, needle in ((json.dumps({"id": "other/1", "aggressiveness": 0.3}), "map-pursuit/2, map-pursuit/4 only"),
                        (json.dumps({"id": "map-pursuit/1", "aggressiveness": 0.3}), "map-pursuit/2, map-pursuit/4 only"),
                        ("{", "not valid"), (json.dumps({"id": "map-pursuit/2", "aggressiveness": 3}), "must be in")):
        with pytest.raises(PolicyError, match=needle):
            OnnxPolicy(linear_q_model(tmp_path / "bad.onnx", rc, b=b, meta_over={"speed_envelope": bad}), rc)


def test_a_boundary_4_model_is_fed_the_planners_suggestion(tmp_path, rc):
    """A boundary/4 model's last two inputs are what the car's map pursuit (at the hint's budget)
    asks for on the same view: the runner computes it and passes it to the encoder. With the
    model's envelope at that budget the two share one planner; under another envelope (a team's
    --envelope 0.3) the hint stays the encoding's and only the cap changes."""
    from edge.planning.envelope import HINT_AGGRESSIVENESS, EnvelopeSpec, SpeedEnvelope

    spec = EnvelopeSpec(HINT_AGGRESSIVENESS).to_json()
    path = linear_q_model(tmp_path / "h.onnx", rc, encoder="boundary/4", meta_over={"speed_envelope": spec})
    pol = OnnxPolicy(path, rc)
    assert pol.encoder.name == "boundary/4" and pol.hinter is pol.envelope
    fed = []
    q = pol.q
    pol.q = lambda obs: (fed.append(obs), q(obs))[1]
    v = view(rc)
    v.map_xy[:, 1] += 0.05 * v.map_xy[:, 0] ** 2  # bending left: a steer to see
    d = pol.decide(v)
    steer, v_ref = SpeedEnvelope(rc, EnvelopeSpec(HINT_AGGRESSIVENESS)).plan(v)
    assert steer > 0.02 and v_ref > 0.0
    assert fed[-1][-2:] == pytest.approx([steer / rc.steering.max_rad, min(v_ref / rc.max_speed_mps, 1.0)], abs=1e-6)
    assert d.info["v_ref"] == pytest.approx(v_ref, abs=1e-3)
    other = OnnxPolicy(path, rc, envelope=EnvelopeSpec(0.3))
    assert other.hinter is not other.envelope and other.hinter.spec.aggressiveness == HINT_AGGRESSIVENESS
    other.q = lambda obs: (fed.append(obs), q(obs))[1]
    other.decide(v)
    assert np.array_equal(fed[-1], fed[-2]), "the hint is the encoding's, whatever the envelope"
    assert OnnxPolicy(path, rc, envelope=None).hinter is not None


def test_the_planner_slows_for_the_curvature_it_is_steering(rc):
    """Mid-corner the path's own curvature limit can come from the exit (the corner's vertices are
    behind the rear axle): the speed asked for is also held to sqrt(share x a_lat / kappa) of the
    steering itself (map-pursuit/2 and /4). It spun the car before (docs/decisions/006-kept-versions.md)."""
    import dataclasses
    import math

    from edge.planning.envelope import ENVELOPE_ID, EnvelopeSpec, SpeedEnvelope, hint_planner
    from edge.planning.map_pursuit import STEER_SPEED_SHARE, MapPursuit, MapPursuitParams

    s = rc.track.scale
    v = view(rc)
    a = math.radians(35.0)  # the mapped straight leaves to the left of the car's heading
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    v = dataclasses.replace(v, map_xy=(v.map_xy - [1.0 * s, 0.0]) @ rot.T, speed_mps=3.0)
    p = MapPursuitParams.for_profile(rc, 0.35)
    assert p.steer_speed_share == STEER_SPEED_SHARE > 0
    steer, _, info = MapPursuit(p).command(v.pose, v.speed_mps, v.map_xy, v.map_colour, v.map_seen, v.map_version)
    _, _, off = MapPursuit(dataclasses.replace(p, steer_speed_share=0.0)).command(
        v.pose, v.speed_mps, v.map_xy, v.map_colour, v.map_seen, v.map_version)
    kappa = math.tan(abs(steer)) / p.pursuit.wheelbase_m
    bound = math.sqrt(STEER_SPEED_SHARE * p.pursuit.a_lat_mps2 / kappa)
    assert steer > 0.1, "turning in towards the straight"
    assert info["v_ref"] == pytest.approx(bound, abs=1e-3) and off["v_ref"] > 1.3 * bound
    assert PurePursuitPolicy(rc).decide(v).info["v_ref"] == pytest.approx(bound, abs=1e-3)
    assert ENVELOPE_ID == "map-pursuit/4" and EnvelopeSpec().id == ENVELOPE_ID
    assert SpeedEnvelope(rc, EnvelopeSpec(0.35)).limit(v) == pytest.approx(bound, abs=1e-3)
    two = SpeedEnvelope(rc, EnvelopeSpec(0.35, "map-pursuit/2"))
    assert two.planner.p.steer_speed_share == STEER_SPEED_SHARE
    assert hint_planner(rc, two) is two and hint_planner(rc, None, "map-pursuit/2").spec == two.spec


def test_a_model_names_the_planner_of_its_hint(tmp_path, rc):
    """A boundary/4 model trained under map-pursuit/2 gets that planner's suggestion, under any
    envelope a team drives it with."""
    from edge.planning.envelope import ENVELOPE_ID, HINT_AGGRESSIVENESS, EnvelopeSpec

    spec = EnvelopeSpec(HINT_AGGRESSIVENESS, "map-pursuit/2").to_json()
    path = linear_q_model(tmp_path / "h1.onnx", rc, encoder="boundary/4", meta_over={"speed_envelope": spec})
    pol = OnnxPolicy(path, rc)
    assert pol.hinter is pol.envelope and pol.envelope.spec.id == "map-pursuit/2"
    assert ENVELOPE_ID != "map-pursuit/2"
    for env in (EnvelopeSpec(0.3), EnvelopeSpec(HINT_AGGRESSIVENESS), None):
        other = OnnxPolicy(path, rc, envelope=env)
        assert other.hinter.spec == EnvelopeSpec(HINT_AGGRESSIVENESS, "map-pursuit/2")
        assert other.envelope is None or other.envelope.spec.id == ENVELOPE_ID



def test_a_model_drives_under_the_planner_its_metadata_names(tmp_path, rc):
    """`planner` in the metadata (coneracer export MODEL.onnx --planner ID): the envelope and the
    boundary/4 hint use that planner, at the trained envelope's budget; a team's envelope setting
    still replaces the envelope, not the hint's planner. An unknown id, or a planner with no envelope
    to drive it, is refused naming the model."""
    from edge.planning.envelope import HINT_AGGRESSIVENESS, EnvelopeSpec

    spec = EnvelopeSpec(0.3, "map-pursuit/2").to_json()
    path = linear_q_model(tmp_path / "p4.onnx", rc, encoder="boundary/4",
                          meta_over={"speed_envelope": spec, "planner": "map-pursuit/4"})
    pol = OnnxPolicy(path, rc)
    assert pol.planner_id == "map-pursuit/4" and pol.envelope.spec == EnvelopeSpec(0.3, "map-pursuit/4")
    assert pol.envelope.planner.p.sharp_turn_rad > 1.0 and pol.hinter.spec == EnvelopeSpec(HINT_AGGRESSIVENESS, "map-pursuit/4")
    off = OnnxPolicy(path, rc, envelope=None)
    assert off.envelope is None and off.hinter.spec.id == "map-pursuit/4"
    plain = OnnxPolicy(linear_q_model(tmp_path / "p2.onnx", rc, encoder="boundary/4", meta_over={"speed_envelope": spec}), rc)
    assert plain.planner_id == "map-pursuit/2" and plain.envelope.planner.p.sharp_turn_rad == 0.0
    with pytest.raises(PolicyError, match="planner 'map-pursuit/9'"):
        OnnxPolicy(linear_q_model(tmp_path / "bad.onnx", rc, meta_over={"speed_envelope": spec, "planner": "map-pursuit/9"}), rc)
    with pytest.raises(PolicyError, match="no speed_envelope"):
        OnnxPolicy(linear_q_model(tmp_path / "bare.onnx", rc, meta_over={"planner": "map-pursuit/4"}), rc)

def test_the_centreline_chain_does_not_step_across_the_boundary():
    """map-pursuit/3: a chain step that crosses the segment between two neighbouring yellow cones is
    refused. The scene is the car's own map where map-pursuit/2's chain stepped through the yellow
    cones to the hairpin's next leg (ads-dv, EUFS comp 2021, noise seed 0, tests/data)."""
    import json
    from pathlib import Path

    from edge.planning.map_pursuit import _crosses, boundary_edges, centre_points, chain

    d = json.loads((Path(__file__).parent / "data" / "hairpin-crossing.json").read_text())
    xy, colour = np.array(d["xy"]), np.array(d["colour"])
    rear = np.array(d["rear_axle_m"])
    pts, lr = centre_points(xy, colour, 1.0)
    edges = boundary_edges(xy, colour, 1.0)
    old = chain(pts, rear, 1.0, cones=xy, lr=lr, first_step_m=d["first_step_m"])
    new = chain(pts, rear, 1.0, cones=xy, lr=lr, first_step_m=d["first_step_m"], edges=edges)
    steps = lambda p: [_crosses(a, b[None], edges)[0] for a, b in zip(p[:-1], p[1:])]
    assert any(steps(old)), "map-pursuit/2's chain crosses the boundary here"
    assert not any(steps(new))
    # the step it took: into the next leg, beyond the yellow cones on the car's right
    assert old[:, 1].min() < -4.0 and new[:, 1].min() > -2.0, (old, new)


def test_boundary_segments_join_neighbours_along_a_side_not_across_the_track():
    from edge.planning.map_pursuit import boundary_edges

    xs = np.arange(0.0, 20.0, 2.0)
    xy = np.concatenate([np.column_stack([xs, np.full_like(xs, 1.5)]), np.column_stack([xs, np.full_like(xs, -1.5)]),
                         [[6.0, 0.0]]])  # a stray blue landmark in the middle of the track
    colour = np.array([0] * len(xs) + [1] * len(xs) + [0])
    e = boundary_edges(xy, colour, 1.0)
    segs = {tuple(sorted((tuple(a), tuple(b)))) for a, b in e.tolist()}
    for y in (1.5, -1.5):  # each side is joined cone to next cone
        assert all(((x, y), (x + 2.0, y)) in segs for x in xs[:-1])
    # the stray cone's segments to the blue side are kept (the chain keeps clear of it), none reaches the yellow side
    assert not any((min(a[1], b[1]) < -1.0) and (max(a[1], b[1]) > -1.0) for a, b in e if not np.isclose(a[1], b[1]))
    # cones further apart than BOUNDARY_GAP_WIDTHS track widths are not joined
    far = np.array([[0.0, 1.5], [20.0, 1.5]])
    assert len(boundary_edges(far, np.array([0, 0]), 1.0)) == 0
    assert len(boundary_edges(far * 0.2, np.array([0, 0]), 1.0)) == 1
    assert boundary_edges(np.zeros((0, 2)), np.zeros(0, int), 1.0).shape == (0, 2, 2)


def test_boundary_segments_do_not_block_a_real_layout(rc):
    """On every closed layout in shared/tracks, from the start pose, the chain with the boundary
    check reaches as far along the track as the chain without it (the boundary lies along the track,
    never across it), and the one that turns square corners too."""
    from edge.planning.map_pursuit import (
        FULL_SIZE_WIDTH_M,
        SHARP_TURN_RAD,
        _crosses,
        boundary_edges,
        centre_points,
        chain,
    )
    from edge.planning.polyline import to_car_frame
    from hil.trackio import load_track
    from tests.conftest import closed_track_files

    files = closed_track_files()
    if not files:
        pytest.skip("the real layouts (../shared/tracks) are not here")
    for f in files:
        t = load_track(f)
        assert t.start_pose is not None, f
        xy = np.concatenate([t.blue, t.yellow])
        colour = np.array([0] * len(t.blue) + [1] * len(t.yellow))
        local = to_car_frame(np.asarray(t.start_pose, float), xy)
        keep = np.linalg.norm(local, axis=1) < 30.0
        local, col = local[keep], colour[keep]
        pts, lr = centre_points(local, col, 1.0)
        edges = boundary_edges(local, col, 1.0)
        rear = np.array([-0.8, 0.0])
        old = chain(pts, rear, 1.0, cones=local, lr=lr, first_step_m=12.0)
        new = chain(pts, rear, 1.0, cones=local, lr=lr, first_step_m=12.0, edges=edges)
        L = lambda p: float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
        assert L(new) >= 0.8 * L(old) - FULL_SIZE_WIDTH_M, (f, L(new), L(old))
        assert not any(_crosses(a, b[None], edges)[0] for a, b in zip(new[:-1], new[1:])), f
        # map-pursuit/4 turns further only where that chain stops: the same chain, perhaps longer
        sharp = chain(pts, rear, 1.0, cones=local, lr=lr, first_step_m=12.0, edges=edges, sharp_turn_rad=SHARP_TURN_RAD)
        assert len(sharp) >= len(new) and np.array_equal(sharp[:len(new)], new), f
        assert not any(_crosses(a, b[None], edges)[0] for a, b in zip(sharp[:-1], sharp[1:])), f


def _square_corner():
    """A track along +x that turns left by 85 degrees round one blue cone (EUFS rectangle's corners
    are about square), cones 2 m apart, 4 m wide, at full size."""
    lean = math.tan(math.radians(5.0))
    bx = np.arange(0.0, 20.1, 2.0)
    by = np.arange(4.0, 16.1, 2.0)
    yx = np.arange(0.0, 24.1, 2.0)
    yy = np.arange(0.0, 16.1, 2.0)
    blue = np.concatenate([np.column_stack([bx, np.full_like(bx, 2.0)]), np.column_stack([20.0 + lean * (by - 2.0), by])])
    yellow = np.concatenate([np.column_stack([yx, np.full_like(yx, -2.0)]), np.column_stack([24.0 + lean * (yy + 2.0), yy])])
    return np.concatenate([blue, yellow]), np.array([0] * len(blue) + [1] * len(yellow))


def test_the_centreline_chain_turns_a_square_corner():
    """map-pursuit/4: the chain goes round a 90-degree corner; map-pursuit/3's stopped at it (its
    steps turn at most 1 rad), and the car braked for the chain's end and ran on into the corner."""
    from edge.planning.map_pursuit import SHARP_TURN_RAD, _crosses, boundary_edges, centre_points, chain

    xy, colour = _square_corner()
    pts, lr = centre_points(xy, colour, 1.0)
    edges = boundary_edges(xy, colour, 1.0)
    rear = np.array([-1.0, 0.0])
    old = chain(pts, rear, 1.0, cones=xy, lr=lr, edges=edges)
    new = chain(pts, rear, 1.0, cones=xy, lr=lr, edges=edges, sharp_turn_rad=SHARP_TURN_RAD)
    assert old[:, 1].max() < 1.0 and old[:, 0].max() > 18.0, "the old chain reaches the corner and stops"
    assert new[:, 1].max() > 12.0, "round the corner and up the next leg"
    assert np.all((new[:, 0] > 20.5 + (new[:, 1] - 2.0) * math.tan(math.radians(5.0))) | (new[:, 1] < 1.5)), \
        "the chain keeps to the track (right of the blue cones on the new leg)"
    assert not any(_crosses(a, b[None], edges)[0] for a, b in zip(new[:-1], new[1:]))
    # only where no ordinary step is left: on the straight before it the two chains are the same
    n = int(np.argmax(old[:, 0] > 16.0))
    assert np.allclose(old[:n], new[:n])


def test_a_sharp_turn_needs_a_boundary_that_turns_too():
    """The sharp step is refused onto a pair beside which the boundary runs across the step, and onto
    a one-sided centre point (no pair to say which way the track runs)."""
    from edge.planning.map_pursuit import (
        SHARP_EDGE_ALIGN_RAD,
        SHARP_TURN_RAD,
        _along_boundary,
        boundary_edges,
        centre_points,
        chain,
    )

    edges = np.array([[[20.0, 4.0], [20.0, 6.0]]])  # a boundary along +y
    cur = np.array([22.0, 0.0])
    assert _along_boundary(cur, np.array([[22.0, 5.0], [26.0, 1.0]]), edges, SHARP_EDGE_ALIGN_RAD).tolist() == [True, False]
    assert not _along_boundary(cur, np.array([[22.0, 5.0]]), np.zeros((0, 2, 2)), SHARP_EDGE_ALIGN_RAD).any()
    xy, colour = _square_corner()
    pts, lr = centre_points(xy, colour, 1.0)
    edges = boundary_edges(xy, colour, 1.0)
    rear = np.array([-1.0, 0.0])
    one_sided = chain(pts, rear, 1.0, cones=xy, lr=np.zeros_like(lr), edges=edges, sharp_turn_rad=SHARP_TURN_RAD)
    assert one_sided[:, 1].max() < 1.0
    # the same corner with only the yellow cones' bottom row as the boundary: next to the corner's
    # pairs the boundary runs along the old leg, across the step, and the chain stops as /3's does
    flat = edges[(edges[:, :, 1] < -1.0).all(axis=1)]
    assert len(flat) and chain(pts, rear, 1.0, cones=xy, lr=lr, edges=flat, sharp_turn_rad=SHARP_TURN_RAD)[:, 1].max() < 1.0


def test_the_kept_versions_are_those_the_shipped_artifacts_name():
    """The build keeps the encoder and planner versions that the models in models/ and the shipped
    training configs name, and no others (docs/decisions/006-kept-versions.md)."""
    import tomllib

    import onnx

    from edge.planning.envelope import ENVELOPE_ID, ENVELOPES
    from edge.policy.encoder import DEFAULT_VERSION, VERSIONS

    repo = Path(__file__).resolve().parent.parent
    kept_encoders = {f"{k}/{v}" for k, vs in VERSIONS.items() for v in vs}
    named_encoders, named_planners = set(), {ENVELOPE_ID}  # pure pursuit drives the newest
    models = sorted((repo / "models").glob("*.onnx"))
    assert models, "the shipped model"
    for path in models:
        meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
        named_encoders.add(meta["encoder"])
        if "speed_envelope" in meta:
            named_planners.add(json.loads(meta["speed_envelope"])["id"])
        if "planner" in meta:
            named_planners.add(meta["planner"])
        OnnxPolicy(path, load_profile(meta["profile"]))  # and each loads
    for cfg in sorted((repo / "training" / "configs").glob("*.toml")):
        env = tomllib.loads(cfg.read_text()).get("env", {})
        name = env.get("encoder", "boundary")
        named_encoders.add(name if "/" in name else f"{name}/{DEFAULT_VERSION[name]}")
        named_planners.add(env.get("speed_envelope_id", ENVELOPE_ID))
    assert named_encoders == kept_encoders
    assert named_planners == set(ENVELOPES)
