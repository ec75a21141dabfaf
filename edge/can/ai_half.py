"""The AI half of the ADS-DV protocol: what the car's computer must say on the bus, and when.

A deterministic core: `on_frame(frame)` takes decoded VCU2AI frames, `set_request(...)` takes the
driver's wish (steering, torque, brake, e-stop, mission finished), `tick(t)` returns the five
AI2VCU messages due every 10 ms. It enforces the protocol whatever the driver asks:

- HANDSHAKE echoes the bit last received from the VCU.
- MISSION_STATUS: NOT_SELECTED until the VCU shows a mission (AMI_STATE != 0), then SELECTED;
  RUNNING on entering AS_DRIVING; FINISHED once the driver reports the mission done and every
  wheel is below 10 rpm (the VCU brakes the car to an emergency stop otherwise).
- DIRECTION_REQUEST: FORWARD only in AS_DRIVING, NEUTRAL otherwise (and never NEUTRAL while a
  wheel turns faster than 10 rpm in AS_DRIVING).
- Steering, torque and brake requests are zero outside AS_DRIVING; steering is clamped to
  +-ANGLE_MAX and torque to each axle's AXLE_TRQ_MAX, both 0 until the VCU has sent them; any
  brake request zeroes torque (never torque with brake).
- Only the five AI2VCU identifiers are ever produced, never a reserved one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can

from edge.can.codec import RESERVED_IDS, Codec, Frame

# AS_STATE
AS_OFF, AS_READY, AS_DRIVING, AS_EMERGENCY, AS_FINISHED = 1, 2, 3, 4, 5
AS_NAMES = {0: "UNKNOWN", AS_OFF: "AS_OFF", AS_READY: "AS_READY", AS_DRIVING: "AS_DRIVING",
            AS_EMERGENCY: "AS_EMERGENCY_BRAKE", AS_FINISHED: "AS_FINISHED"}
# AMI_STATE (mission)
MISSIONS = {"acceleration": 1, "skidpad": 2, "autocross": 3, "trackdrive": 4, "static-a": 5, "static-b": 6,
            "autonomous-demo": 7}
# MISSION_STATUS
NOT_SELECTED, SELECTED, RUNNING, FINISHED = 0, 1, 2, 3
# DIRECTION_REQUEST
NEUTRAL, FORWARD = 0, 1
STANDSTILL_RPM = 10.0
PERIOD_S = 0.010


@dataclass
class Request:
    """What the AI asks of the car this period: steering, axle torques and brake (SI units)."""
    steer_rad: float = 0.0
    torque_front_nm: float = 0.0
    torque_rear_nm: float = 0.0
    brake_pct: float = 0.0  # service brake, both axles
    estop: bool = False
    mission_done: bool = False
    lap_counter: int = 0
    cones_actual: int = 0
    cones_all: int = 0
    speed_actual_mps: float = 0.0  # for AI2VCU_Status (logging only)
    speed_demand_mps: float = 0.0
    motor_speed_max_rpm: float = 4000.0


class AiHalf:
    """The AI's half of the ADS-DV protocol: VCU frames in, the AI2VCU frames of each period out."""

    def __init__(self, codec: Codec | None = None):
        self.codec = codec or Codec()
        self.handshake = 0
        self.as_state = 0
        self.ami_state = 0
        self.angle_max_rad = 0.0
        self.trq_max_f_nm = 0.0
        self.trq_max_r_nm = 0.0
        self.wheel_rpm = (0.0, 0.0, 0.0, 0.0)
        self.steer_actual_rad = 0.0
        self.mission_status = NOT_SELECTED
        self.shutdown_cause = 0  # the VCU's SHUTDOWN_CAUSE (DBC value table; 0 NO_SHUTDOWN)
        self.request = Request()
        self.sent: tuple[float, float, float, float] | None = None  # (steer, torque F, torque R, brake) of the last tick
        self.vcu_frames = 0
        self.last_vcu_t: float | None = None

    # -- inputs ---------------------------------------------------------------------------------
    def on_frame(self, f: Frame, t: float | None = None) -> None:
        """Take one decoded VCU2AI frame: status, steering echo, torque limits or wheel speeds."""
        v = f.values
        self.vcu_frames += 1
        self.last_vcu_t = f.timestamp if t is None else t
        if f.name == "VCU2AI_Status":
            self.handshake = int(v["handshake"])
            self.as_state = int(v["as_state"])
            self.ami_state = int(v["ami_state"])
            self.shutdown_cause = int(v["shutdown_cause"])
        elif f.name == "VCU2AI_Steer":
            self.angle_max_rad = float(v["angle_max_rad"])
            self.steer_actual_rad = float(v["angle_rad"])
        elif f.name == "VCU2AI_Drive_F":
            self.trq_max_f_nm = float(v["front_axle_trq_max_nm"])
        elif f.name == "VCU2AI_Drive_R":
            self.trq_max_r_nm = float(v["rear_axle_trq_max_nm"])
        elif f.name == "VCU2AI_Speeds":
            self.wheel_rpm = (v["fl_wheel_speed_rpm"], v["fr_wheel_speed_rpm"], v["rl_wheel_speed_rpm"], v["rr_wheel_speed_rpm"])

    def set_request(self, request: Request) -> None:
        """The request the next AI2VCU frames carry."""
        self.request = request

    @property
    def standstill(self) -> bool:
        """Every wheel below the standstill speed."""
        return max(self.wheel_rpm) < STANDSTILL_RPM

    # -- outputs --------------------------------------------------------------------------------
    def _update_mission(self) -> None:
        if self.mission_status == NOT_SELECTED and self.ami_state != 0:
            self.mission_status = SELECTED
        if self.as_state == AS_DRIVING and self.mission_status == SELECTED:
            self.mission_status = RUNNING
        if self.mission_status == RUNNING and self.request.mission_done and self.standstill:
            self.mission_status = FINISHED

    def tick(self, t: float) -> list[can.Message]:
        """The AI2VCU frames due at time t (all five, every 10 ms)."""
        self._update_mission()
        r = self.request
        driving = self.as_state == AS_DRIVING
        steer = torque_f = torque_r = brake = 0.0
        if driving:
            lim = self.angle_max_rad
            steer = max(-lim, min(lim, r.steer_rad)) if math.isfinite(r.steer_rad) else 0.0
            brake = max(0.0, min(100.0, r.brake_pct)) if math.isfinite(r.brake_pct) else 100.0
            if brake <= 0.0:
                torque_f = max(0.0, min(self.trq_max_f_nm, r.torque_front_nm)) if math.isfinite(r.torque_front_nm) else 0.0
                torque_r = max(0.0, min(self.trq_max_r_nm, r.torque_rear_nm)) if math.isfinite(r.torque_rear_nm) else 0.0
        self.sent = (steer, torque_f, torque_r, brake) if driving else None  # what this tick asks for (after the clamps)
        # NEUTRAL while a wheel still turns is an emergency brake: stay FORWARD until standstill
        direction = FORWARD if driving and (self.mission_status != FINISHED or not self.standstill) else NEUTRAL
        c = self.codec
        msgs = [
            c.encode("AI2VCU_Status", {
                "handshake": self.handshake, "estop_request": int(bool(r.estop)), "mission_status": self.mission_status,
                "direction_request": direction, "lap_counter": min(max(int(r.lap_counter), 0), 15),
                "cones_count_actual": min(max(int(r.cones_actual), 0), 255),
                "cones_count_all": min(max(int(r.cones_all), 0), 65535),
                "veh_speed_actual_mps": min(max(r.speed_actual_mps, 0.0), 255 / 3.6),
                "veh_speed_demand_mps": min(max(r.speed_demand_mps, 0.0), 255 / 3.6) if driving else 0.0,
            }, t),
            c.encode("AI2VCU_Drive_F", {"front_axle_trq_request_nm": torque_f,
                                        "front_motor_speed_max_rpm": min(r.motor_speed_max_rpm, 4000.0) if driving else 0.0}, t),
            c.encode("AI2VCU_Drive_R", {"rear_axle_trq_request_nm": torque_r,
                                        "rear_motor_speed_max_rpm": min(r.motor_speed_max_rpm, 4000.0) if driving else 0.0}, t),
            c.encode("AI2VCU_Steer", {"steer_request_rad": steer}, t),
            c.encode("AI2VCU_Brake", {"hyd_press_f_req_pct": brake, "hyd_press_r_req_pct": brake}, t),
        ]
        assert not any(m.arbitration_id in RESERVED_IDS for m in msgs)
        return msgs
