"""The virtual VCU: one test per transition and fault of PROTOCOL.md, in simulated time."""

from __future__ import annotations

import numpy as np
import pytest

from edge.can.ai_half import (AS_DRIVING, AS_EMERGENCY, AS_FINISHED, AS_OFF, AS_READY, FINISHED, FORWARD, NEUTRAL,
                              NOT_SELECTED, RUNNING, SELECTED)
from edge.can.codec import AI2VCU, Codec
from edge.profile import load_profile
from hil.vcu import Vcu
from hil.vehicle import CarState

DT = 0.01


class Bench:
    """The VCU with a scripted AI answering every period (values set per test)."""

    def __init__(self, armed=True):
        self.vcu = Vcu(load_profile("ads-dv"))
        self.c = Codec()
        self.t = 0.0
        self.car = CarState.zeros(1)
        self.rpm = np.zeros(4)
        op = self.vcu.operator
        op.as_switch = op.ts_switch = True
        op.ebs_armed = armed
        op.mission = 4
        self.ai = dict(echo=True, mission_status=SELECTED, direction=NEUTRAL, torque=0.0, brake=0.0, steer=0.0,
                       estop=0, stuck_bit=None)
        self.send = set(AI2VCU)
        self.out = None

    def tick(self):
        self.out = self.vcu.tick(self.t, self.car, self.rpm, np.zeros(4))
        status = next(self.c.decode(m) for m in self.out.frames if m.arbitration_id == 0x520).values
        a = self.ai
        hs = int(status["handshake"]) if a["echo"] else (a["stuck_bit"] if a["stuck_bit"] is not None else 1 - int(status["handshake"]))
        vals = {
            "AI2VCU_Status": {"handshake": hs, "mission_status": a["mission_status"], "direction_request": a["direction"],
                              "estop_request": a["estop"]},
            "AI2VCU_Drive_F": {"front_axle_trq_request_nm": a["torque"]},
            "AI2VCU_Drive_R": {"rear_axle_trq_request_nm": a["torque"]},
            "AI2VCU_Steer": {"steer_request_rad": a["steer"]},
            "AI2VCU_Brake": {"hyd_press_f_req_pct": a["brake"], "hyd_press_r_req_pct": a["brake"]},
        }
        for name in sorted(self.send):
            self.vcu.on_frame(self.c.decode(self.c.encode(name, vals[name])), self.t)
        self.t = round(self.t + DT, 10)
        return self.out

    def run(self, seconds):
        for _ in range(int(round(seconds / DT))):
            self.tick()
        return self.out

    @property
    def state(self):
        return self.vcu.state

    def go_driving(self):
        self.run(0.05)
        assert self.state == AS_READY
        self.run(5.0)
        self.vcu.operator.go = True
        self.run(0.03)
        assert self.state == AS_DRIVING
        self.ai.update(mission_status=RUNNING, direction=FORWARD)
        self.run(0.05)
        assert self.state == AS_DRIVING


def test_off_to_ready_needs_switches_ebs_mission_and_selected():
    b = Bench(armed=False)
    b.run(0.5)
    assert b.state == AS_OFF  # EBS not armed
    b.ai["mission_status"] = NOT_SELECTED
    b.run(0.02)
    b.vcu.operator.ebs_armed = True
    b.run(0.5)
    assert b.state == AS_OFF
    b.ai["mission_status"] = SELECTED
    b.run(0.02)
    assert b.state == AS_READY


def test_go_before_five_seconds_in_ready_is_ignored_and_must_rise():
    b = Bench()
    b.run(0.05)
    b.vcu.operator.go = True  # pressed at once and held
    b.run(6.0)
    assert b.state == AS_READY  # no rising edge after the 5 s
    b.vcu.operator.go = False
    b.run(0.02)
    b.vcu.operator.go = True
    b.run(0.02)
    assert b.state == AS_DRIVING


def test_ready_ignores_drive_requests_and_needs_them_zero_for_go():
    b = Bench()
    b.run(0.05)
    b.ai.update(torque=100.0, steer=0.2)
    out = b.run(5.5)
    assert out.command.torque_nm == 0.0 and out.command.steer_rad == 0.0
    b.vcu.operator.go = True
    b.run(0.05)
    assert b.state == AS_READY  # GO with non-zero requests is refused
    b.ai.update(torque=0.0, steer=0.0)
    b.vcu.operator.go = False
    b.run(0.02)
    b.vcu.operator.go = True
    b.run(0.02)
    assert b.state == AS_DRIVING


def test_driving_applies_requests():
    b = Bench()
    b.go_driving()
    b.ai.update(torque=97.5, steer=0.1)
    out = b.run(0.03)
    assert out.command.torque_nm == pytest.approx(2 * 97.5, abs=0.2)
    assert out.command.steer_rad == pytest.approx(0.1, abs=1e-3)
    assert not out.command.ebs


def _time_to_emergency(b: Bench, start: float) -> float:
    for _ in range(100):
        b.tick()
        if b.state == AS_EMERGENCY:
            return b.vcu.log[-1][0] - start
    raise AssertionError("no emergency brake")


@pytest.mark.parametrize("stuck", [None, 0, 1])
def test_handshake_not_echoed_brakes_between_100_and_110_ms(stuck):
    b = Bench()
    b.go_driving()
    t_stop = b.t
    b.ai.update(echo=False, stuck_bit=stuck)
    dt = _time_to_emergency(b, t_stop)
    assert 0.100 - 1e-9 <= dt <= 0.110 + 1e-9
    assert "AI_COMMS_LOST: handshake not echoed" in b.vcu.faults
    assert b.out.command.ebs


@pytest.mark.parametrize("missing", AI2VCU)
def test_any_ai_message_missing_ten_periods_brakes(missing):
    b = Bench()
    b.go_driving()
    t_stop = b.t
    b.send.discard(missing)
    dt = _time_to_emergency(b, t_stop)
    assert 0.100 - 1e-9 <= dt <= 0.110 + 1e-9
    assert f"AI_COMMS_LOST: {missing} missing" in b.vcu.faults


def test_comms_lost_in_ready_brakes_too():
    b = Bench()
    b.run(0.5)
    assert b.state == AS_READY
    b.send.clear()
    b.run(0.2)
    assert b.state == AS_EMERGENCY


@pytest.mark.parametrize(
    "change, fault",
    [
        (lambda b: b.ai.update(torque=50.0, brake=10.0), "brake plausibility: torque with brake"),
        (lambda b: b.ai.update(estop=1), "AI ESTOP_REQUEST"),
        (lambda b: setattr(b.vcu.operator, "res_pressed", True), "RES"),
        (lambda b: setattr(b.vcu.operator, "go", False), "GO withdrawn"),
        (lambda b: setattr(b.vcu.operator, "ebs_armed", False), "EBS unavailable"),
    ],
)
def test_faults_in_driving_brake(change, fault):
    b = Bench()
    b.go_driving()
    change(b)
    b.run(0.03)
    assert b.state == AS_EMERGENCY and fault in b.vcu.faults
    assert b.out.command.ebs and b.out.command.torque_nm == 0.0


@pytest.mark.parametrize(
    "change, bit, cause",
    [
        (lambda b: b.ai.update(torque=50.0, brake=10.0), "brake_plausibility_fault", 11),
        (lambda b: b.ai.update(estop=1), "ai_estop_request", 1),
        (lambda b: setattr(b.vcu.operator, "ebs_armed", False), "ebs_fault", 4),
        (lambda b: b.ai.update(echo=False), "ai_comms_lost", 6),
        (lambda b: setattr(b.vcu.operator, "res_pressed", True), None, 0),
    ],
)
def test_the_status_frame_names_the_fault_and_its_shutdown_cause(change, bit, cause):
    """VCU2AI_Status after an emergency: SHUTDOWN_REQUEST, FAULT_STATUS, the fault's own bit and
    SHUTDOWN_CAUSE from the DBC's value table (the RES is the operator's, NO_SHUTDOWN); before it,
    every fault bit clear and the cause 0. Drive frames echo the applied torque as the request."""
    b = Bench()
    b.go_driving()
    b.ai.update(torque=40.0)
    b.run(0.03)
    frames = {b.c.decode(m).name: b.c.decode(m).values for m in b.out.frames}
    st = frames["VCU2AI_Status"]
    assert st["shutdown_cause"] == 0 and st["fault_status"] == 0 and st["shutdown_request"] == 0
    assert not any(v for k, v in st.items() if k.endswith("_fault") or k.startswith("warn"))
    for axle in ("front", "rear"):
        drive = frames[f"VCU2AI_Drive_{axle[0].upper()}"]
        assert drive[f"{axle}_axle_trq_request_nm"] == drive[f"{axle}_axle_trq_nm"] > 0.0
    change(b)
    b.run(0.15)
    assert b.state == AS_EMERGENCY
    st = next(b.c.decode(m) for m in b.out.frames if m.arbitration_id == 0x520).values
    assert st["shutdown_request"] == 1 and st["shutdown_cause"] == cause
    assert st["fault_status"] == 1
    if bit is not None:
        assert st[bit] == 1


def test_finished_or_neutral_while_moving_brake():
    for change in (dict(mission_status=FINISHED), dict(direction=NEUTRAL)):
        b = Bench()
        b.go_driving()
        b.rpm[:] = 50.0
        b.ai.update(**change)
        b.run(0.03)
        assert b.state == AS_EMERGENCY


def test_finished_at_standstill_ends_the_mission():
    b = Bench()
    b.go_driving()
    b.rpm[:] = [0, 0, 5, 9]  # every wheel under 10 rpm
    b.ai.update(mission_status=FINISHED)
    b.run(0.03)
    assert b.state == AS_FINISHED and not b.vcu.faults
    assert b.out.command.brake == 1.0 and not b.out.command.ebs


def test_emergency_is_final():
    b = Bench()
    b.go_driving()
    b.vcu.operator.res_pressed = True
    b.run(0.02)
    b.vcu.operator.res_pressed = False
    b.ai.update(mission_status=FINISHED)
    b.run(1.0)
    assert b.state == AS_EMERGENCY
