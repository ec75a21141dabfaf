"""The HIL through a real python-can bus (virtual interface, lock-step): whole missions."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from edge.errors import ConeracerError
from hil.generate import hard_track
from hil.lockstep import open_bus, run_lockstep
from hil.trackio import load_track
from hil.tracks import DEFAULT_TRACK


@pytest.mark.slow
@pytest.mark.parametrize("profile_name", ["ads-dv", "rc-1-10"])
def test_truth_driver_completes_a_two_lap_trackdrive_on_fsg(profile_name):
    from edge.profile import load_profile

    p = load_profile(profile_name)
    res = run_lockstep(load_track(DEFAULT_TRACK).scaled(p.track.scale), p, laps=2,
                       can_spec=f"virtual:fsg-{profile_name}").result
    states = [s for _, s in res["state_log"]]
    assert states == ["AS_OFF", "AS_READY", "AS_DRIVING", "AS_FINISHED"], res["state_log"]
    assert res["laps_completed"] == 2 and res["off_track"] == 0 and res["faults"] == []
    ready, driving = res["state_log"][1][0], res["state_log"][2][0]
    assert driving - ready >= 5.0
    for side in ("codec_vcu", "codec_ai"):
        assert res[side]["decoded"] > 0 and res[side]["unknown_id"] == 0 and res[side]["bad_dlc"] == 0


def test_remote_emergency_stop_brakes_at_the_ebs_rate(rc):
    track = hard_track(0).scaled(rc.track.scale)
    run = run_lockstep(track, rc, laps=1, res_at_s=9.0, can_spec="virtual:res")
    res = run.result
    assert res["final_state"] == "AS_EMERGENCY_BRAKE" and res["faults"] == ["RES"]
    # the car stopped; over the braking the deceleration is the EBS rate (minus nothing: EBS alone)
    path = run.path
    t_brake = float(res["state_log"][-1][0])
    k = np.searchsorted(path[:, 0], t_brake + 0.05)
    v0, t0 = path[k, 3], path[k, 0]
    moving = path[k:][path[k:, 3] > 0.05]
    decel = (v0 - moving[-1, 3]) / (moving[-1, 0] - t0)
    assert path[-1, 3] == 0.0
    assert decel == pytest.approx(rc.drive.ebs_decel_mps2, rel=0.15)


def test_killed_ai_means_comms_lost_and_emergency_brake(ads_dv):
    track = hard_track(1)
    res = run_lockstep(track, ads_dv, laps=1, ai_stop_at_s=8.0, can_spec="virtual:kill").result
    assert res["final_state"] == "AS_EMERGENCY_BRAKE"
    assert any(f.startswith("AI_COMMS_LOST") for f in res["faults"])
    t = float(res["state_log"][-1][0])
    assert 8.0 + 0.09 <= t <= 8.0 + 0.12


def test_socketcan_without_the_kernel_is_a_clear_error():
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
        pytest.skip("this kernel has SocketCAN: the error path is not reachable")
    except (OSError, AttributeError):
        pass
    with pytest.raises(ConeracerError, match="modprobe vcan"):
        open_bus("socketcan:vcan0")


def _with_peer(channel, fn, **peer):
    import threading

    from hil.ai_peer import run_ai_peer

    bus = open_bus(f"virtual:{channel}")
    result = {}
    stop = threading.Event()
    th = threading.Thread(target=lambda: result.update(run_ai_peer(bus, stop=stop, **peer)), daemon=True)
    th.start()
    try:
        out = fn()
    finally:
        stop.set()
        th.join(10)
        bus.shutdown()
    return out, result


def test_external_ai_in_lockstep_loses_comms_only_through_a_fault(ads_dv):
    """The AI as a separate peer on the bus (a thread here; a process on vcan0): the VCU reaches
    AS_DRIVING with it; when a fault drops its frames from 8 s of simulated time the VCU declares
    AI_COMMS_LOST at the same simulated time on every run, however slowly the peer answers."""
    from hil.faults import FaultPlan, parse_spec

    plan = FaultPlan([parse_spec("drop:direction=ai2vcu:start=8:duration=60")])
    res, peer = _with_peer("external1", lambda: run_lockstep(
        hard_track(2), ads_dv, laps=1, can_spec="virtual:external1", driver="external", max_time_s=60.0,
        faults=plan).result, duration_s=60.0)
    states = [s for _, s in res["state_log"]]
    assert states[:3] == ["AS_OFF", "AS_READY", "AS_DRIVING"]
    assert states[-1].startswith("AS_EMERGENCY_BRAKE") and any(f.startswith("AI_COMMS_LOST") for f in res["faults"])
    assert peer["answered"] > 800 and peer["codec"]["decoded"] > 0 and res["injected_counts"]["drop"] > 0
    lost = [t for t, st in res["state_log"] if st.startswith("AS_EMERGENCY_BRAKE")][0]
    assert 8.0 < lost < 8.5  # 10 missing periods after the last frame let through


def test_a_silent_external_ai_in_lockstep_is_a_harness_error_not_a_protocol_event(ads_dv):
    """Wall time never becomes a protocol event in lock-step: an AI that stops answering ends the run as
    a HarnessError naming the period and the liveness limit."""
    from edge.errors import HarnessError

    def run():
        with pytest.raises(HarnessError, match="did not answer period t=8.00 s within 1 s"):
            run_lockstep(hard_track(2), ads_dv, laps=1, can_spec="virtual:external2", driver="external",
                         max_time_s=60.0, liveness_s=1.0)
        return True

    ok, peer = _with_peer("external2", run, duration_s=30.0, max_answers=800)
    assert ok and peer["answered"] == 800


@pytest.mark.slow
def test_realtime_clock_runs_at_wall_speed(rc):
    res = run_lockstep(hard_track(0).scaled(rc.track.scale), rc, laps=1, can_spec="virtual:rt", clock="realtime",
                       res_at_s=6.0).result
    assert res["reached_driving"] and res["final_state"] == "AS_EMERGENCY_BRAKE"
    assert 0.85 <= res["x_realtime"] <= 1.05
