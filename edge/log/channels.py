"""The car's channels, in one table: every input the core takes and every record it makes, with
where each travels (the drive log, zenoh, CAN) and what replay and re-injection do with it.

The daemon, the drive log, replay, re-injection, the log converter and the HIL's drive report
take their lists from here, and `dispatch` is the one place an input is handed to the core, live
or replayed. A channel is a log channel name; its zenoh key, where it has one, is
`car/<car>/<zenoh>` (`zenoh_io.Keys.of`): the daemon subscribes to those of inputs and of the
HIL's clock, and publishes those of outputs (telemetry).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Channel:
    """One channel of the car: its name, kind, rate, and who logs, compares and re-injects it."""
    name: str
    kind: str  # "input" (to the core, logged as it arrived), "output" (the core's), "adapter", "meta"
    rate: str  # nominal, for the reader
    handler: str | None = None  # the core method an input goes to
    zenoh: str | None = None  # its key under car/<car>/ (None: not on zenoh)
    compared: bool = False  # replay compares what it produces with the log
    reinjected: bool = False  # `coneracer log reinject` sends it again
    digested: bool = True  # part of `coneracer log digest` (what a drive did)
    logged: bool = True


CAN_RX, CAN_TX = "/can/rx", "/can/tx"
DETECTIONS, IMU, ESTOP, CLOCK = "/perception/cones", "/sensors/imu", "/control/estop", "/sim/clock"
OVERRUN, SLAM_READY, TICK, LATENCY = "/loop/overrun", "/slam/ready", "/loop/tick", "/loop/latency"
META = "/meta/drive"
ACTION, POSE, LAP, AS_STATE, MAP, HEALTH = ("/control/action", "/state/pose", "/state/lap", "/state/as", "/state/map",
                                           "/state/health")

CHANNELS = (
    Channel(META, "meta", "once a segment", digested=False),
    Channel(CAN_RX, "input", "the VCU's frames, 100 Hz each", "on_can", reinjected=True),
    Channel(DETECTIONS, "input", "each camera frame", "on_detections", "perception/cones", reinjected=True),
    Channel(IMU, "input", "100 Hz", "on_imu", "sensors/imu", reinjected=True),
    Channel(ESTOP, "input", "on an operator's e-stop", "on_estop", "control/estop", reinjected=True),
    Channel(OVERRUN, "input", "when the loop ran late", "on_overrun"),
    Channel(SLAM_READY, "input", "when a back-end solve finished", "on_slam_ready"),
    Channel(TICK, "input", "100 Hz", "tick"),
    Channel(CLOCK, "adapter", "a lock-step HIL's period", zenoh="sim/clock", logged=False),
    Channel(LATENCY, "adapter", "each core step's compute time", digested=False),
    Channel(CAN_TX, "output", "AI2VCU frames, 100 Hz each", compared=True),
    Channel(ACTION, "output", "100 Hz (zenoh: the latest, with each pose)", zenoh="control/action", compared=True),
    Channel(POSE, "output", "10 Hz", zenoh="state/pose", compared=True),
    Channel(LAP, "output", "each lap", compared=True),
    Channel(AS_STATE, "output", "each AS state change", compared=True),
    Channel(MAP, "output", "1 Hz", zenoh="state/map"),
    Channel(HEALTH, "output", "10 Hz", zenoh="health"),
    Channel("/health/bad_payload", "output", "each input dropped as malformed (counted, with why)"),
    Channel("/health/overrun", "output", "each overrun input"),
    Channel("/health/policy_fault", "output", "when the policy raised"),
)
BY_NAME = {c.name: c for c in CHANNELS}
INPUTS = tuple(c.name for c in CHANNELS if c.kind == "input")
PAYLOAD_INPUTS = {c.name: c.handler for c in CHANNELS if c.kind == "input" and c.zenoh}  # logged as received bytes
SUBSCRIBED = {c.zenoh: c.name for c in CHANNELS if c.zenoh and c.kind in ("input", "adapter")}  # zenoh key -> channel
TELEMETRY = {c.name: c.zenoh for c in CHANNELS if c.zenoh and c.kind == "output"}  # channel -> zenoh key
COMPARED = tuple(c.name for c in CHANNELS if c.compared)
REINJECTED = tuple(c.name for c in CHANNELS if c.reinjected)
NOT_DIGESTED = tuple(c.name for c in CHANNELS if not c.digested)


def can_doc(t: float, msg) -> dict:
    """The record of a CAN frame on `/can/rx` or `/can/tx`."""
    return {"t": t, "id": int(msg.arbitration_id), "data": bytes(msg.data).hex(), "dlc": int(msg.dlc)}


def doc_message(doc: dict, **kw):
    """The can.Message a `/can/rx` or `/can/tx` record holds (`can_doc`'s inverse)."""
    import can

    return can.Message(timestamp=doc["t"], arbitration_id=doc["id"], data=bytes.fromhex(doc["data"]), dlc=doc["dlc"],
                       is_extended_id=False, check=False, **kw)


def input_of(channel: str, doc: dict):
    """What a logged input record hands the core (`dispatch`'s `item`): the can.Message, the
    payload's bytes, the overrun's seconds, the solve's job, or None for a tick."""
    if channel == CAN_RX:
        return doc_message(doc)
    if channel in PAYLOAD_INPUTS:
        return doc["payload"].encode()
    if channel == OVERRUN:
        return doc["seconds"]
    if channel == SLAM_READY:
        return doc["job"]
    if channel == TICK:
        return None
    raise KeyError(f"{channel} is not an input of the core (edge/log/channels.py)")


def dispatch(core, channel: str, t: float, item=None):
    """Hand one input to the core at time t (`input_of` gives `item` for a logged record); returns
    the core's Out. The daemon, replay and the deterministic HIL loop all come through here."""
    handler = BY_NAME[channel].handler
    if handler is None:
        raise KeyError(f"{channel} is not an input of the core (edge/log/channels.py)")
    step = getattr(core, handler)
    return step(t) if channel == TICK else step(t, item)
