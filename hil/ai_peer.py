"""A minimal AI on the bus, in its own process: the AI half of the protocol holding the car still.

`coneracer hil ai --can socketcan:vcan0` answers every VCU2AI_Status with the five AI2VCU frames
(handshake echoed, mission SELECTED -> RUNNING, zero requests), as the FS-AI library's loop does.
It is the bench peer for a HIL VCU in another process: the pair reaches AS_DRIVING, and killing
this process must bring the VCU to AS_EMERGENCY_BRAKE (AI_COMMS_LOST).
"""

from __future__ import annotations

import time

from edge.can.ai_half import AiHalf, Request
from edge.can.codec import Codec


def run_ai_peer(bus, duration_s: float | None = None, brake_pct: float = 0.0, announce=None,
                max_answers: int | None = None, stop=None) -> dict:
    """Answer the VCU until `duration_s` (wall) passes or it has answered `max_answers` periods (a
    silence that falls at the same simulated time however fast a lock-step world runs);
    `announce(state_name)` on each AS_STATE change; `stop` (a threading.Event) ends it early."""
    from edge.can.ai_half import AS_NAMES

    last_state = None
    ai = AiHalf(Codec())
    ai.set_request(Request(brake_pct=brake_pct))
    start = time.monotonic()
    answered = 0
    status_id = ai.codec.frame_id("VCU2AI_Status")
    while ((duration_s is None or time.monotonic() - start < duration_s) and (max_answers is None or answered < max_answers)
           and not (stop is not None and stop.is_set())):
        m = bus.recv(timeout=0.1)
        if m is None:
            continue
        f = ai.codec.decode(m)
        if f is None:
            continue
        ai.on_frame(f, time.monotonic() - start)
        if announce is not None and ai.as_state != last_state:
            last_state = ai.as_state
            announce(AS_NAMES.get(ai.as_state, str(ai.as_state)))
        if m.arbitration_id == status_id:  # one answer per VCU period
            for out in ai.tick(time.monotonic() - start):
                bus.send(out)
            answered += 1
    return {"answered": answered, "as_state": ai.as_state, "mission_status": ai.mission_status,
            "codec": ai.codec.stats.as_dict()}
