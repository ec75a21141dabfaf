"""The virtual VCU: the vehicle half of the ADS-DV protocol as a state machine (PROTOCOL.md).

A deterministic core. Every 10 ms `tick(t, car)` takes the AI2VCU frames received since the last
tick (`on_frame`), runs the AS state machine, and returns the VCU2AI frames to send and the
`Command` the actuators apply to the car.

States: AS_OFF -> AS_READY (AS and TS switches on, EBS armed, a mission selected, the AI reports
SELECTED) -> AS_DRIVING (>= 5 s in READY, zero torque and steer requests, direction NEUTRAL,
|actual steer| < 5 deg, then a rising edge of GO) -> AS_FINISHED (the AI reports FINISHED and
every wheel is below 10 rpm). AS_EMERGENCY_BRAKE from READY or DRIVING on AI_COMMS_LOST (the
handshake echo wrong for 100 ms, or any AI2VCU message missing for 10 periods), and from DRIVING
on the RES, GO withdrawn, ESTOP_REQUEST, EBS unavailable, FINISHED or NEUTRAL sent while a wheel
turns faster than 10 rpm, or torque and brake requested together. The emergency brake
decelerates the car at the profile's EBS rate; only a power cycle (a new VCU) leaves it.

The handshake: the VCU shows a bit and flips it once the AI has echoed it, so an AI that stops
echoing (or echoes a stuck bit) is caught within 100 ms.

Torque: the VCU advertises 195 Nm (the protocol's maximum) for each axle that has a motor and
maps requests linearly onto the profile's real axle torque, so one AI build drives both cars.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import can
import numpy as np

from edge.can.ai_half import (
    AS_DRIVING,
    AS_EMERGENCY,
    AS_FINISHED,
    AS_NAMES,
    AS_OFF,
    AS_READY,
    FINISHED,
    NEUTRAL,
    PERIOD_S,
    SELECTED,
    STANDSTILL_RPM,
)
from edge.can.codec import AI2VCU, Codec, Frame
from edge.planning.longitudinal import PROTOCOL_TRQ_MAX_NM
from edge.profile import Profile
from hil.vehicle import Command

COMMS_TIMEOUT_S = 10 * PERIOD_S
HANDSHAKE_TIMEOUT_S = 0.100
READY_MIN_S = 5.0
STEER_READY_RAD = math.radians(5.0)


# SHUTDOWN_CAUSE (the DBC's value table) for the emergencies this VCU raises; the RES and a GO
# withdrawn are the operator's, not a fault of the car's, and have no code (0, NO_SHUTDOWN)
_SHUTDOWN_CAUSES = (("AI ESTOP_REQUEST", 1), ("EBS unavailable", 4), ("AI_COMMS_LOST", 6), ("while moving", 8),
                    ("plausibility", 11))


def shutdown_cause_code(cause: str) -> int:
    """The VCU2AI_Status SHUTDOWN_CAUSE value for an emergency's reason (0 for none)."""
    return next((code for needle, code in _SHUTDOWN_CAUSES if needle in cause), 0) if cause else 0


@dataclass
class Operator:
    """Switches and buttons around the car (the scripted operator sets them)."""

    as_switch: bool = False
    ts_switch: bool = False
    ebs_armed: bool = False
    mission: int = 0  # AMI_STATE
    go: bool = False
    res_pressed: bool = False


@dataclass
class VcuOutputs:
    """One VCU period: the frames it sends, the command it applies and its AS state."""
    frames: list
    command: Command
    state: int


@dataclass
class Vcu:
    """The virtual VCU: the ADS-DV state machine, the handshake and the checks on the AI's requests."""
    profile: Profile
    codec: Codec = field(default_factory=Codec)
    operator: Operator = field(default_factory=Operator)

    def __post_init__(self):
        self.state = AS_OFF
        self.handshake = 0
        self.last_echo_ok_t = 0.0
        self.last_rx = {name: None for name in AI2VCU}
        self.ai: dict[str, dict] = {}
        self.ready_since: float | None = None
        self.go_prev = False
        self.go_armed = False  # GO must rise while in READY
        self.faults: set[str] = set()
        self.shutdown_cause = ""
        self.log: list[tuple[float, str]] = [(0.0, AS_NAMES[AS_OFF])]
        p = self.profile
        self.trq_max_f = PROTOCOL_TRQ_MAX_NM if p.drive.front_torque_share > 0.0 else 0.0
        self.trq_max_r = PROTOCOL_TRQ_MAX_NM if p.drive.front_torque_share < 1.0 else 0.0
        self.nm_per_protocol_nm = p.drive.max_axle_torque_nm / PROTOCOL_TRQ_MAX_NM
        self.steer_cmd = 0.0
        self.brake_pct = 0.0
        self.torque_f = 0.0
        self.torque_r = 0.0

    # -- inputs -----------------------------------------------------------------------------
    def on_frame(self, f: Frame, t: float) -> None:
        if f.name not in self.last_rx:
            return  # a VCU2AI frame (our own, echoed on some buses) or another node's
        self.last_rx[f.name] = t
        self.ai[f.name] = f.values
        if f.name == "AI2VCU_Status" and int(f.values["handshake"]) == self.handshake:
            self.last_echo_ok_t = t
            self.handshake ^= 1  # echoed: show the other bit next

    def _ai(self, name: str, key: str, default=0.0):
        return self.ai.get(name, {}).get(key, default)

    # -- the state machine ------------------------------------------------------------------
    def _enter(self, state: int, t: float, why: str = "") -> None:
        if state != self.state:
            self.state = state
            self.log.append((round(t, 3), AS_NAMES[state] + (f" ({why})" if why else "")))

    def _emergency(self, t: float, why: str) -> None:
        self.faults.add(why)
        self.shutdown_cause = self.shutdown_cause or why
        self._enter(AS_EMERGENCY, t, why)

    def _comms_lost(self, t: float) -> str | None:
        for name, last in self.last_rx.items():
            if last is None or t - last > COMMS_TIMEOUT_S + 1e-9:
                return f"AI_COMMS_LOST: {name} missing"
        if t - self.last_echo_ok_t > HANDSHAKE_TIMEOUT_S + 1e-9:
            return "AI_COMMS_LOST: handshake not echoed"
        return None

    def tick(self, t: float, car_state, wheel_rpm: np.ndarray, wheel_pulses: np.ndarray) -> VcuOutputs:
        op = self.operator
        wheel_rpm = wheel_rpm.tolist() if isinstance(wheel_rpm, np.ndarray) else list(wheel_rpm)
        moving = max(wheel_rpm) > STANDSTILL_RPM
        mission_status = int(self._ai("AI2VCU_Status", "mission_status", 0))
        direction = int(self._ai("AI2VCU_Status", "direction_request", 0))
        trq_f = float(self._ai("AI2VCU_Drive_F", "front_axle_trq_request_nm"))
        trq_r = float(self._ai("AI2VCU_Drive_R", "rear_axle_trq_request_nm"))
        brk = max(float(self._ai("AI2VCU_Brake", "hyd_press_f_req_pct")), float(self._ai("AI2VCU_Brake", "hyd_press_r_req_pct")))
        steer_req = float(self._ai("AI2VCU_Steer", "steer_request_rad"))
        go_rise = op.go and not self.go_prev
        self.go_prev = op.go

        if self.state == AS_OFF:
            self.last_echo_ok_t = t  # the handshake clock starts when READY can be entered
            if op.as_switch and op.ts_switch and op.ebs_armed and op.mission != 0 and mission_status == SELECTED:
                self.ready_since = t
                self._enter(AS_READY, t)
        elif self.state in (AS_READY, AS_DRIVING):
            lost = self._comms_lost(t)
            if lost:
                self._emergency(t, lost)
            elif not op.ebs_armed:
                self._emergency(t, "EBS unavailable")
            elif self.state == AS_READY:
                if op.res_pressed:
                    self._emergency(t, "RES")
                elif (go_rise and t - self.ready_since >= READY_MIN_S and trq_f == 0 and trq_r == 0 and steer_req == 0
                      and direction == NEUTRAL and abs(float(car_state.steer[0])) < STEER_READY_RAD):
                    self._enter(AS_DRIVING, t)
            else:  # DRIVING
                if op.res_pressed:
                    self._emergency(t, "RES")
                elif not op.go:
                    self._emergency(t, "GO withdrawn")
                elif self._ai("AI2VCU_Status", "estop_request", 0):
                    self._emergency(t, "AI ESTOP_REQUEST")
                elif (trq_f > 0 or trq_r > 0) and brk > 0:
                    self._emergency(t, "brake plausibility: torque with brake")
                elif mission_status == FINISHED and moving:
                    self._emergency(t, "FINISHED while moving")
                elif direction == NEUTRAL and moving:
                    self._emergency(t, "NEUTRAL while moving")
                elif mission_status == FINISHED:
                    self._enter(AS_FINISHED, t)

        # actuators: requests apply only in DRIVING; READY ignores them
        ebs = self.state == AS_EMERGENCY
        if self.state == AS_DRIVING:
            self.steer_cmd = max(-self.profile.steering.max_rad, min(self.profile.steering.max_rad, steer_req))
            self.torque_f = min(trq_f, self.trq_max_f)
            self.torque_r = min(trq_r, self.trq_max_r)
            self.brake_pct = brk
        else:
            self.torque_f = self.torque_r = 0.0
            self.brake_pct = 100.0 if self.state == AS_FINISHED else 0.0
        torque_nm = (self.torque_f + self.torque_r) * self.nm_per_protocol_nm
        cmd = Command(steer_rad=self.steer_cmd, torque_nm=torque_nm, brake=self.brake_pct / 100.0, ebs=ebs)
        return VcuOutputs(frames=self._frames(t, car_state, wheel_rpm, wheel_pulses), command=cmd, state=self.state)

    def _fault_bits(self) -> tuple[int, int, int, int, int, int, int]:
        """The status frame's fault bits and SHUTDOWN_CAUSE, recomputed only when a fault is added
        (the set only grows, and the cause is set with the first)."""
        cached = getattr(self, "_bits", None)
        if cached is None or cached[0] != len(self.faults):
            fl = self.faults
            cached = self._bits = (len(fl), (
                int(bool(fl)), int(any("AI_COMMS_LOST" in f for f in fl)), int("AI ESTOP_REQUEST" in fl),
                int("EBS unavailable" in fl), int(any("plausibility" in f for f in fl)),
                int(any("while moving" in f for f in fl)), shutdown_cause_code(self.shutdown_cause)))
        return cached[1]

    def _frames(self, t: float, s, wheel_rpm: list[float], wheel_pulses) -> list[can.Message]:
        c, op = self.codec, self.operator
        steer = float(s.steer[0])
        fault, lost, estop, ebs_fault, plausibility, mission_fault, cause = self._fault_bits()
        rpm = [float(min(max(v, 0.0), 1250.0)) for v in wheel_rpm]
        pulses = wheel_pulses.tolist() if isinstance(wheel_pulses, np.ndarray) else [int(p) for p in wheel_pulses]
        return [
            c.encode("VCU2AI_Status", {
                "handshake": self.handshake, "as_switch_status": int(op.as_switch), "ts_switch_status": int(op.ts_switch),
                "go_signal": int(op.go), "steering_status": 1 if self.state in (AS_READY, AS_DRIVING) else 0,
                "as_state": self.state, "ami_state": op.mission, "fault_status": fault,
                "ai_comms_lost": lost, "ai_estop_request": estop, "ebs_fault": ebs_fault,
                "brake_plausibility_fault": plausibility, "mission_status_fault": mission_fault,
                "shutdown_request": int(self.state == AS_EMERGENCY), "shutdown_cause": cause,
                # what this VCU does not model (battery, HVIL, charger, BMS, autonomous braking) never faults
                "warning_status": 0, "warn_batt_temp_high": 0, "warn_batt_soc_low": 0, "hvil_open_fault": 0,
                "hvil_short_fault": 0, "offboard_charger_fault": 0, "autonomous_braking_fault": 0,
                "charge_procedure_fault": 0, "bms_fault": 0,
            }, t),
            # actual = applied (no motor model)
            c.encode("VCU2AI_Drive_F", {"front_axle_trq_nm": self.torque_f, "front_axle_trq_request_nm": self.torque_f,
                                        "front_axle_trq_max_nm": self.trq_max_f}, t),
            c.encode("VCU2AI_Drive_R", {"rear_axle_trq_nm": self.torque_r, "rear_axle_trq_request_nm": self.torque_r,
                                        "rear_axle_trq_max_nm": self.trq_max_r}, t),
            c.encode("VCU2AI_Steer", {"angle_rad": max(-math.radians(30), min(math.radians(30), steer)),
                                      "angle_max_rad": self.profile.steering.max_rad,
                                      "angle_request_rad": self.steer_cmd}, t),
            c.encode("VCU2AI_Brake", {"hyd_press_f_pct": min(self.brake_pct, 100.0), "hyd_press_f_req_pct": min(self.brake_pct, 100.0),
                                      "hyd_press_r_pct": min(self.brake_pct, 100.0), "hyd_press_r_req_pct": min(self.brake_pct, 100.0),
                                      "status_brk": 1, "status_ebs": 3 if self.state == AS_EMERGENCY else (2 if op.ebs_armed else 1)}, t),
            c.encode("VCU2AI_Speeds", {"fl_wheel_speed_rpm": rpm[0], "fr_wheel_speed_rpm": rpm[1],
                                       "rl_wheel_speed_rpm": rpm[2], "rr_wheel_speed_rpm": rpm[3]}, t),
            c.encode("VCU2AI_Wheel_counts", {"fl_pulse_count": int(pulses[0]), "fr_pulse_count": int(pulses[1]),
                                             "rl_pulse_count": int(pulses[2]), "rr_pulse_count": int(pulses[3])}, t),
        ]
