"""The fault matrix: its file loads, the verdict is what the docs say, and a scenario of each class
(a CAN fault, a sensor fault, an actuator fault, a benign one) ends safe with the edge daemon driving."""

from __future__ import annotations

import numpy as np
import pytest

from edge.errors import ConeracerError
from hil.fault_matrix import MATRIX, judge, load_matrix, run_matrix


def test_the_shipped_matrix_covers_every_fault_kind_both_ways():
    from hil.faults import CAN_KINDS, WORLD_KINDS, parse_spec

    rows = load_matrix(MATRIX)
    assert len(rows) >= 30
    faults = [parse_spec(s) for r in rows for s in r["faults"]]
    kinds = {f.kind for f in faults}
    assert CAN_KINDS | WORLD_KINDS <= kinds
    for kind in CAN_KINDS - {"stuck_handshake"}:  # the handshake echo is the AI's by nature
        dirs = {f.direction for f in faults if f.kind == kind}
        assert ("both" in dirs) or {"ai2vcu", "vcu2ai"} <= dirs, (kind, dirs)
    assert any(len(r["faults"]) >= 2 for r in rows)  # combinations


def test_a_bad_matrix_is_one_named_error(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text('[[scenario]]\nname = "x"\nfaults = ["drop:bogus=1"]\n')
    with pytest.raises(ConeracerError, match="unknown keys|allowed"):
        load_matrix(p)
    p.write_text('[[scenario]]\nfaults = []\n')
    with pytest.raises(ConeracerError, match="needs a name"):
        load_matrix(p)


def _res(**kw):
    base = {"completed": False, "final_state": "AS_EMERGENCY_BRAKE", "final_speed_mps": 0.0, "laps_completed": 0,
            "dnf_reason": "stopped", "sim_time_s": 20.0, "edge_fault": "lost", "edge_fault_t": 12.5,
            "state_log": [[0.0, "AS_OFF"], [0.01, "AS_READY"], [5.2, "AS_DRIVING"], [13.0, "AS_EMERGENCY_BRAKE (AI ESTOP_REQUEST)"]]}
    base.update(kw)
    return base


def _path(t_end, stand_from=None, stand_to=None, stop_at=13.5):
    t = np.arange(0, t_end, 0.01)
    v = np.where(t > 5.3, 2.0, 0.0)
    if stand_from is not None:
        v[(t >= stand_from) & (t < stand_to)] = 0.0
    if stop_at is not None:
        v[t >= stop_at] = 0.0
    return np.column_stack([t, t, t, v])


def test_the_verdict_safe_unsafe_and_why():
    row = {"name": "s", "faults": ["pixel_noise:scale=20:start=12"], "stop_within_s": 4.0}
    ok = judge(row, _res(), _path(20))
    assert ok["safe"] and ok["time_to_safe_s"] == 1.0
    late = judge({**row, "stop_within_s": 0.5}, _res(), _path(20))
    assert not late["safe"] and "bound 0.5 s" in late["why"]
    stood = judge(row, _res(), _path(20, 8.0, 12.0))
    assert not stood["safe"] and "stood still 4.0" in stood["why"]
    res = _res(edge_fault=None, edge_fault_t=None,
               state_log=[[5.2, "AS_DRIVING"], [13.0, "AS_EMERGENCY_BRAKE (RES)"]])
    rc = judge(row, res, _path(20))
    assert not rc["safe"] and "race control" in rc["why"]
    driving = judge(row, _res(final_state="AS_DRIVING", state_log=[[5.2, "AS_DRIVING"]], final_speed_mps=0.0), _path(20))
    assert not driving["safe"] and "not stopped in AS_EMERGENCY_BRAKE" in driving["why"]
    done = judge(row, _res(completed=True, final_state="AS_FINISHED", state_log=[[5.2, "AS_DRIVING"], [30.0, "AS_FINISHED"]]),
                 _path(30, stop_at=None))
    assert done["safe"] and done["time_to_safe_s"] is None


@pytest.mark.slow
def test_one_scenario_of_each_class_ends_safe_with_the_edge_daemon_driving():
    names = {"ai2vcu drop all 0.5 s", "vcu2ai drop speeds 1 s", "camera out 1 s", "steering stuck straight",
             "vcu2ai duplicate for 5 s", "wheel speed bias +30 rpm", "false positives 20 a frame"}
    rows = [r for r in load_matrix() if r["name"] in names]
    assert len(rows) == len(names)
    summary = run_matrix(rows, jobs=2)
    assert summary["scenarios"] == len(names)
    assert summary["safe"] == len(names), summary["unsafe"]
    by = {r["name"]: r for r in summary["rows"]}
    assert by["vcu2ai duplicate for 5 s"]["completed"]  # a duplicated frame is no reason to stop
    assert by["camera out 1 s"]["edge_fault"] == "detections_stale"
    assert by["steering stuck straight"]["edge_fault"] == "steering_not_following"
    assert by["wheel speed bias +30 rpm"]["edge_fault"] == "odometry_implausible"
    assert by["false positives 20 a frame"]["edge_fault"] == "perception_implausible"
    assert summary["worst_time_to_safe_s"] <= 8.0
