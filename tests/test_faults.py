"""Fault injection: each fault has the effect it names, and the VCU answers safely."""

from __future__ import annotations

import numpy as np
import pytest

from hil.faults import FaultError, FaultPlan, parse_spec
from hil.generate import hard_track
from hil.lockstep import run_lockstep
from hil.vehicle import Command
from hil.world import World


def hil(profile, *specs, **kw):
    plan = FaultPlan([parse_spec(s) for s in specs])
    return run_lockstep(hard_track(0).scaled(profile.track.scale), profile, laps=1, faults=plan,
                        can_spec=f"virtual:faults-{abs(hash(specs)) % 10**6}", **kw).result


@pytest.mark.parametrize(
    "spec, expect_state, fault_prefix",
    [
        ("drop:ids=0x513:start=8:duration=0.2", "AS_EMERGENCY_BRAKE", "AI_COMMS_LOST: AI2VCU_Steer missing"),
        ("drop:ids=0x513:start=8:duration=0.05", "AS_FINISHED", None),  # shorter than 10 periods
        ("silence:start=8:duration=0.3", "AS_EMERGENCY_BRAKE", "AI_COMMS_LOST"),
        ("stuck_handshake:start=8:duration=1", "AS_EMERGENCY_BRAKE", "AI_COMMS_LOST: handshake not echoed"),
        ("delay:delay_s=0.03:start=8:duration=2", "AS_FINISHED", None),  # inside the 100 ms tolerance
        ("duplicate:start=8:duration=2", "AS_FINISHED", None),
    ],
)
def test_can_faults(rc, spec, expect_state, fault_prefix):
    res = hil(rc, spec)
    assert res["final_state"] == expect_state, res["faults"]
    if fault_prefix:
        assert any(f.startswith(fault_prefix) for f in res["faults"])
    kind = spec.split(":")[0]
    assert res["injected_counts"][kind] > 0


def test_corrupted_frames_are_caught_and_end_safe(rc):
    res = hil(rc, "corrupt:direction=ai2vcu:probability=0.2:start=8:duration=3")
    assert res["injected_counts"]["corrupt"] > 0
    c = res["codec_vcu"]
    # a flipped bit either decodes out of range (dropped, counted) or changes a value the VCU judges
    assert c["out_of_range"] > 0 or res["final_state"] == "AS_EMERGENCY_BRAKE"
    assert res["final_state"] in ("AS_FINISHED", "AS_EMERGENCY_BRAKE")


def test_sensor_faults_change_the_readings(rc):
    track = hard_track(0).scaled(rc.track.scale)
    plan = FaultPlan([parse_spec("detection_dropout:start=1:duration=1"),
                      parse_spec("sensor_bias:wheel_rpm=200:steer_rad=0.1:start=0:duration=10"),
                      parse_spec("wheel_slip:slip=0.5:start=3:duration=1"),
                      parse_spec("false_positives:rate=20:start=4:duration=1")])
    w = World(track, rc, seed=0, faults=plan)
    frames_at, rpm, fp = [], {}, []
    for _ in range(500):
        out = w.step(Command(torque_nm=0.1))
        frames_at += [out.t for _, f in out.detections]
        if 4.2 < out.t < 4.8:
            fp += [len(f) for _, f in out.detections]
        rpm[round(out.t, 2)] = out.wheels["wheel_rpm"][0].mean()
    frames_at = np.array(frames_at)
    assert not np.any((frames_at > 1.0 + 0.05) & (frames_at < 2.0))  # dropout (plus latency)
    assert np.any(frames_at > 2.1)
    clean = World(track, rc, seed=0)
    clean_rpm = {}
    for _ in range(500):
        c_out = clean.step(Command(torque_nm=0.1))
        clean_rpm[round(c_out.t, 2)] = c_out.wheels["wheel_rpm"][0].mean()
    assert out.wheels["steer_rad"][0] - c_out.wheels["steer_rad"][0] == pytest.approx(0.1, abs=0.02)
    # bias everywhere (+200 rpm), slip (x1.5) between 3 and 4 s; the true motion is the same
    before = np.mean([rpm[k] - 200 - clean_rpm[k] for k in rpm if 2.0 < k < 2.9])
    assert before == pytest.approx(0.0, abs=2.0)
    ratio = np.mean([(rpm[k] - 200) / clean_rpm[k] for k in rpm if 3.2 < k < 3.9])
    assert ratio == pytest.approx(1.5, abs=0.05)
    assert np.mean(fp) > 10


def test_steering_saturation_limits_the_wheel(ads_dv):
    plan = FaultPlan([parse_spec("steering_saturation:limit_rad=0.05:start=0:duration=5")])
    w = World(hard_track(0), ads_dv, faults=plan)
    for _ in range(200):
        w.step(Command(steer_rad=0.4, torque_nm=10.0))
    assert abs(w.state.steer[0]) <= 0.05 + 1e-9


def test_fault_files_and_specs_are_checked(tmp_path):
    f = tmp_path / "plan.toml"
    f.write_text('[[fault]]\nkind = "drop"\nids = ["0x510", 1299]\nstart_s = 1\nduration_s = 0.5\n')
    plan = FaultPlan.load(f)
    assert plan.faults[0].ids == (0x510, 1299) and plan.faults[0].active(1.2) and not plan.faults[0].active(1.6)
    (tmp_path / "plan.json").write_text('[{"kind": "wheel_slip", "slip": 0.3}]')
    assert FaultPlan.load(tmp_path / "plan.json").faults[0].p("slip", 0) == 0.3
    for bad, needle in [("explode:start=1", "unknown kind"), ("drop:ids=zz", "not a CAN identifier"),
                        ("drop:sped=1", "unknown key"), ("drop:start=1:duration=-1", "duration_s > 0"),
                        ("drop:start", "expected key=value")]:
        with pytest.raises(FaultError, match=needle):
            parse_spec(bad)
    (tmp_path / "bad.toml").write_text("[[fault]\n")
    with pytest.raises(FaultError, match="cannot parse"):
        FaultPlan.load(tmp_path / "bad.toml")
