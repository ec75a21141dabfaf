"""Every fault ends in the safe state within a bound of simulated time (the edge core with the
virtual VCU and world in one deterministic loop, hil/edge_loop.py; rc-1-10 on FSG)."""

import math

import can
import numpy as np
import pytest

from edge.can.ai_half import AS_DRIVING
from edge.policy.runner import Decision, PurePursuitPolicy
from edge.profile import load_profile
from edge.runtime.core import CoreConfig
from hil.edge_loop import run_edge_direct
from hil.trackio import load_track
from hil.tracks import DEFAULT_TRACK

T_FAULT = 8.0  # GO is at ~5.2 s: the car is well under way


@pytest.fixture(scope="module")
def setup():
    prof = load_profile("rc-1-10")
    return prof, load_track(DEFAULT_TRACK).scaled(prof.track.scale)


def drive(setup, tamper=None, policy=None, until=T_FAULT + 4.0, **kw):
    prof, track = setup
    frames = []

    def spy(t, kind, item):
        if kind == "ai2vcu":
            frames.append((t, list(item)))
        return tamper(t, kind, item) if tamper else item

    run = run_edge_direct(track, prof, policy or PurePursuitPolicy(prof), laps=1, tamper=spy,
                          stop_when=lambda w, c, v: w.t >= until, keep_records=True, **kw)
    return run, frames


def requests(frames, codec, since):
    """(t, torque, brake, estop, steer) from the core's own AI2VCU frames after `since`."""
    out = []
    for t, fs in frames:
        if t < since:
            continue
        v = {codec.decode(m).name: codec.decode(m).values for m in fs}
        out.append((t, v["AI2VCU_Drive_R"]["rear_axle_trq_request_nm"] + v["AI2VCU_Drive_F"]["front_axle_trq_request_nm"],
                    v["AI2VCU_Brake"]["hyd_press_f_req_pct"], v["AI2VCU_Status"]["estop_request"], v["AI2VCU_Steer"]["steer_request_rad"]))
    return out


def assert_safe_stop(run, frames, within_s, fault, vcu_fault="AI ESTOP_REQUEST"):
    core = run.core
    assert core.sup.fault == fault, core.sup.faults
    assert T_FAULT <= core.sup.fault_t <= T_FAULT + within_s
    t_ebs = min([t for t, st in run.result["state_log"] if "EMERGENCY" in st] or [math.inf])
    # from the fault until the VCU fires the EBS (after which the protocol zeroes every request)
    req = [r for r in requests(frames, core.codec, core.sup.fault_t + 0.011) if r[0] < t_ebs]
    assert req, "no frames after the fault"
    assert all(tq == 0.0 for _, tq, _, _, _ in req), "torque after the fault"
    assert all(b > 0.0 for _, _, b, _, _ in req), "no brake after the fault"
    steer0 = req[0][4]
    assert all(abs(s - steer0) < 1e-3 for _, _, _, _, s in req), "steering not held"
    # after the grace, ESTOP_REQUEST, and the VCU fires the EBS (or it has already, for its own reason)
    if vcu_fault == "AI ESTOP_REQUEST":
        assert any(e for *_, e, _ in req)
    assert any(vcu_fault in f for f in run.vcu.faults), run.vcu.faults
    assert run.result["final_state"] == "AS_EMERGENCY_BRAKE"


def test_clean_drive_has_no_fault(setup):
    run, _ = drive(setup)
    assert run.core.sup.fault is None
    assert run.core.health(run.world.t)["vcu_shutdown_cause"] == "NO_SHUTDOWN"
    assert run.result["final_state"] == "AS_DRIVING"
    assert run.world.state.vx[0] > 1.0


def test_vcu_frames_stop(setup):
    run, frames = drive(setup, lambda t, k, m: None if k == "vcu2ai" and t >= T_FAULT else m)
    # the AI's echo of a handshake it no longer sees goes stale too: the VCU trips AI_COMMS_LOST
    assert_safe_stop(run, frames, 0.06, "vcu_stale", vcu_fault="AI_COMMS_LOST")


def test_detections_stop(setup):
    run, frames = drive(setup, lambda t, k, m: None if k == "detections" and t >= T_FAULT else m)
    assert_safe_stop(run, frames, 0.35, "detections_stale")


class NanAfter(PurePursuitPolicy):
    def decide(self, v):
        d = super().decide(v)
        return Decision(float("nan"), d.accel_mps2) if self.t_now() >= T_FAULT else d


def test_policy_returns_nan(setup):
    prof, _ = setup
    clock = {"t": 0.0}

    def tamper(t, kind, item):
        clock["t"] = t
        return item

    pol = NanAfter(prof)
    pol.t_now = lambda: clock["t"]
    run, frames = drive(setup, tamper, policy=pol)
    assert_safe_stop(run, frames, 0.02, "policy_fault")
    # the VCU names why it shut down (SHUTDOWN_CAUSE), and the car's health reports it
    assert run.core.health(run.world.t)["vcu_shutdown_cause"] == "AI_COMPUTER_REQUEST"


def test_res_pressed_brings_the_car_to_a_stop(setup):
    run, frames = drive(setup, res_at_s=T_FAULT, until=T_FAULT + 6.0)
    assert run.result["final_state"] == "AS_EMERGENCY_BRAKE"
    assert any("RES" in s for _, s in run.result["state_log"])
    assert run.world.state.vx[0] <= 0.0  # the loop ends when the EBS has stopped the car
    # the AI stops asking for anything once the VCU has left DRIVING
    req = requests(frames, run.core.codec, T_FAULT + 0.05)
    assert all(tq == 0.0 for _, tq, *_ in req)


def test_handshake_disturbed(setup):
    prof, _ = setup

    def stuck(t, kind, item):
        if kind == "ai2vcu" and t >= T_FAULT:
            c = run_codec
            return [c.encode("AI2VCU_Status", {**c.decode(m).values, "handshake": 0}, t)
                    if m.arbitration_id == c.frame_id("AI2VCU_Status") else m for m in item]
        return item

    from edge.can.codec import Codec
    run_codec = Codec()
    run, _ = drive(setup, stuck)
    assert run.result["final_state"] == "AS_EMERGENCY_BRAKE"
    lost = [t for t, s in run.result["state_log"] if "handshake" in s]
    assert lost and lost[0] <= T_FAULT + 0.15
    assert run.core.ai.as_state != AS_DRIVING


@pytest.fixture(scope="module")
def clean_actions(setup):
    run, _ = drive(setup, until=T_FAULT + 4.0)
    return [r for ch, r in run.records if ch == "control/action"]


def test_garbage_frames_on_the_bus_leave_control_unaffected(setup, clean_actions):
    rng = np.random.default_rng(1)
    from edge.can.codec import Codec
    ids = [m.frame_id for m in Codec().db.messages]

    def garbage(t, kind, item):
        if kind != "vcu2ai":
            return item
        out = [item]
        for _ in range(2):
            if rng.random() < 0.5:  # an unknown identifier
                out.append(can.Message(arbitration_id=int(rng.integers(0, 0x7FF)) | 0x1, data=rng.bytes(8), is_extended_id=False))
            else:  # a known identifier with the wrong length
                fid = int(rng.choice(ids))
                out.append(can.Message(arbitration_id=fid, data=rng.bytes(int(rng.integers(0, 2))), is_extended_id=False))
        return [m for m in out if m is item or m.arbitration_id not in ids or m.dlc < 2]

    run, _ = drive(setup, garbage, until=T_FAULT + 4.0)
    acts = [r for ch, r in run.records if ch == "control/action"]
    assert acts == clean_actions  # bit for bit the same decisions
    st = run.core.codec.stats
    assert st.unknown_id + st.bad_dlc > 1000
    assert run.core.sup.fault is None


def test_a_flood_of_malformed_payloads_is_counted_and_control_unaffected(setup, clean_actions):
    bad = [b"", b"{", b"\xff\xfe", b'{"schema": "coneracer/detections", "version": 2}', b"[]" * 1000,
           b'{"schema": "coneracer/imu", "version": 1, "stamp_s": "x"}']
    n = {"sent": 0}

    def flood(t, kind, item):
        if kind in ("detections", "imu"):
            n["sent"] += len(bad)
            return [*bad, item]  # the good one last, as a late arrival
        return item

    run, _ = drive(setup, flood, until=T_FAULT + 4.0)
    acts = [r for ch, r in run.records if ch == "control/action"]
    assert acts == clean_actions
    c = run.core.count
    assert c.bad_detections + c.bad_imu == n["sent"]
    assert run.core.sup.fault is None
    assert any(ch == "health/bad_payload" for ch, _ in run.records)


def test_remote_estop_over_zenoh_payload(setup):
    from edge.runtime.zenoh_io import encode_estop

    prof, track = setup
    state = {"done": False}

    def stop_when(w, core, v):
        if w.t >= T_FAULT and not state["done"]:
            core.on_estop(w.t, b"not json")  # counted, ignored
            core.on_estop(w.t, encode_estop(True))
            state["done"] = True
        return w.t >= T_FAULT + 2.0

    run = run_edge_direct(track, prof, PurePursuitPolicy(prof), laps=1, stop_when=stop_when)
    assert run.core.sup.fault == "remote_estop"
    assert run.core.count.bad_estop == 1
    assert math.isclose(run.core.sup.fault_t, T_FAULT, abs_tol=0.011)


def test_the_closed_loop_measures_how_far_the_pose_the_car_drives_on_is_from_the_truth(setup):
    """hil.edge_loop compares EdgeCore.current_pose with the truth at every step once the car moves:
    small on a clean drive, and larger when the gyro lies by 0.3 rad/s from T_FAULT on."""
    from edge.sensors.imu import ImuSample, decode

    clean, _ = drive(setup)
    r = clean.result
    assert 0.0 < r["slam_pose_rmse_m"] <= r["slam_pose_max_m"] < 0.15, r
    assert 0.0 < r["slam_heading_rmse_rad"] < 0.05
    # SLAM's frame is the car's start: on a track that does not start at the origin facing +x too
    from hil.generate import generate
    from hil.world import World

    prof, _ = setup
    track = generate("hard", 2).scaled(prof.track.scale)
    start = World(track, prof, laps=1, seed=0).state.pose()[0]
    assert abs(start[2]) > 0.3 and np.hypot(*start[:2]) > 1.0, start
    g = drive((prof, track))[0].result
    assert 0.0 < g["slam_pose_rmse_m"] < 0.15 and g["slam_heading_rmse_rad"] < 0.05, g

    def lying_gyro(t, kind, item):
        if kind == "imu" and t >= T_FAULT:
            s = decode(item)
            return ImuSample(s.stamp_s, s.yaw_rate_radps + 0.3).encode()
        return item

    bad, _ = drive(setup, lying_gyro)
    b = bad.result
    assert b["slam_pose_rmse_m"] > 1.5 * r["slam_pose_rmse_m"], (b, r)
    assert b["slam_heading_rmse_rad"] > 2.0 * r["slam_heading_rmse_rad"], (b, r)
    # before the car moves nothing is counted
    from hil.edge_loop import _pose_error_summary

    assert _pose_error_summary([]) == {"slam_pose_rmse_m": None, "slam_pose_max_m": None, "slam_heading_rmse_rad": None}


def test_the_end_of_the_mission_solves_the_whole_drive_once_more(setup, monkeypatch):
    """When the mission is done (the laps and the run-out behind it), the core asks SLAM for one
    more solve of the whole drive (FastSlam.finish) while the car brakes to a stop, and the
    mission still ends in AS_FINISHED."""
    from edge.slam.fastslam import FastSlam

    calls = []
    orig = FastSlam.finish

    def spy(self, wait=False):
        calls.append((self.health.smoothings, wait, self.back._pending is not None))
        return orig(self, wait)

    monkeypatch.setattr(FastSlam, "finish", spy)
    prof, track = setup
    run = run_edge_direct(track, prof, PurePursuitPolicy(prof), laps=1, seed=0)
    assert run.result["final_state"] == "AS_FINISHED" and run.result["edge_fault"] is None
    assert len(calls) == 1 and calls[0][1] is False and run.core.mission_done
    # the solve applied (after the one in flight at the time, if any), and nothing left in the
    # process's one SLAM worker for the next drive to wait behind
    assert run.core.slam.health.smoothings == calls[0][0] + 1 + calls[0][2]
    assert run.core.slam.back._pending is None and not run.core.slam.back._finish_asked


def test_the_core_measures_how_far_outside_its_mapped_boundary_a_pose_is(setup):
    """The wiring of `off_track`: the core's vitals carry the distance past SLAM's mapped boundary,
    0 at the pose the car drives on, over off_track_m for the same pose a track width to its left."""
    prof, track = setup
    got = {}

    def stop_when(w, core, v):
        if w.t >= T_FAULT and not got:
            pose, cov = core.current_pose()
            core._beyond = (None, -math.inf, 0.0)  # measure now, whatever was measured last
            got["on"] = core._vitals(w.t, pose, cov).beyond_boundary_m
            width = 3.0 * prof.track.scale
            out = pose + np.array([-math.sin(pose[2]), math.cos(pose[2]), 0.0]) * width
            core._beyond = (None, -math.inf, 0.0)
            got["out"] = core._vitals(w.t, out, cov).beyond_boundary_m
            got["limit"] = core.sup.cfg.off_track_m
        return bool(got)

    run_edge_direct(track, prof, PurePursuitPolicy(prof), laps=1, stop_when=stop_when)
    assert got["on"] == 0.0
    assert got["out"] > 2 * got["limit"], got


def test_the_core_freezes_the_map_after_the_laps_its_slam_setting_names(setup, monkeypatch):
    """`map_freeze_laps = 1` (map, then localise): at the end of lap 1 the core asks SLAM to
    freeze its map, which it does once the solve of the whole lap is applied; the car drives on."""
    from edge.slam.fastslam import FastSlam

    asked = []
    orig = FastSlam.freeze_map

    def spy(self):
        asked.append(self.health.updates)
        return orig(self)

    monkeypatch.setattr(FastSlam, "freeze_map", spy)
    prof, track = setup
    run = run_edge_direct(track, prof, PurePursuitPolicy(prof), laps=2,
                          core_cfg=CoreConfig(laps=2, seed=0, slam={"map_freeze_laps": 1}),
                          stop_when=lambda w, c, v: c.slam.frozen and c.laps.laps >= 1 and w.t > 30.0)
    core = run.core
    assert len(asked) == 1 and core.laps.laps == 1 and core.slam.frozen
    assert core.slam.health.map_frozen and core.sup.fault is None
    assert core.slam.health.updates > asked[0], "frozen once its solve was applied, a few frames later"
