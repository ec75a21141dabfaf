"""What must run against a real SocketCAN vcan0 (inside the vcan guest, or on a host that has it).

1. A socketcan round trip through the project's CAN adapter (`hil.lockstep.open_bus`) and codec:
   every ADS-DV message, encoded, sent, received by a second socket, decoded, compared.
2. The HIL's VCU and the AI half as two separate processes on vcan0: they reach AS_DRIVING; the AI
   process is then killed (SIGKILL) and the VCU must end in AS_EMERGENCY_BRAKE (AI_COMMS_LOST).
3. The edge daemon (`coneracer edge run`, lock-step clock) and the HIL as two processes on vcan0:
   the handshake completes and the VCU reaches AS_DRIVING. There are no cameras in this run (no
   zenoh), so the daemon's supervisor then trips `detections_stale`, holds a safe stop and asks
   for the emergency stop: the VCU must end in AS_EMERGENCY_BRAKE (AI ESTOP_REQUEST).

Prints one JSON line with the findings and exits 0 when both hold.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from edge.can.codec import AI2VCU, VCU2AI, Codec
from hil.lockstep import open_bus

CHANNEL = os.environ.get("CONERACER_VCAN", "vcan0")
BIN = Path(sys.executable).parent / "coneracer"


def round_trip() -> dict:
    codec, rng = Codec(), np.random.default_rng(0)
    tx, rx = open_bus(f"socketcan:{CHANNEL}"), open_bus(f"socketcan:{CHANNEL}")
    ok = 0
    try:
        for name in AI2VCU + VCU2AI:
            msg = codec._by_name[name]
            values = {}
            for s, sig in zip(codec._sigs[name], msg.signals):
                lo = sig.minimum if sig.minimum is not None else 0.0
                hi = sig.maximum if sig.maximum is not None else (2**sig.length - 1) * sig.scale
                values[s.si] = round(rng.uniform(lo, hi) / sig.scale) * sig.scale * s.factor
            out = codec.encode(name, values)
            tx.send(out)
            got = rx.recv(timeout=5.0)
            assert got is not None, f"{name}: nothing received on {CHANNEL}"
            assert got.arbitration_id == out.arbitration_id and bytes(got.data) == bytes(out.data), name
            f = codec.decode(got)
            assert f is not None and f.name == name
            ok += 1
    finally:
        tx.shutdown()
        rx.shutdown()
    return {"round_trip_messages": ok}


def two_processes() -> dict:
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    ai = subprocess.Popen([str(BIN), "hil", "ai", "--can", f"socketcan:{CHANNEL}"], stdout=subprocess.PIPE,
                          text=True, env=env)
    # real time: a killed AI misses its periods on the wall clock, as on the car (in lock-step the
    # world would wait for it and end the run as a harness error)
    hil = subprocess.Popen([str(BIN), "hil", "run", "--driver", "external", "--can", f"socketcan:{CHANNEL}",
                            "--clock", "realtime", "--profile", "rc-1-10", "--laps", "1", "--max-time", "60", "--json"],
                           stdout=subprocess.PIPE, text=True, env=env)
    seen = []
    t0 = time.monotonic()
    try:
        for line in ai.stdout:  # the AI announces each AS_STATE it sees from the VCU
            seen.append(line.strip())
            if "AS_DRIVING" in line:
                break
        ai.send_signal(signal.SIGKILL)
        killed_after = time.monotonic() - t0
        out, _ = hil.communicate(timeout=600)
    finally:
        for p in (ai, hil):
            if p.poll() is None:
                p.kill()
    res = json.loads(out)
    states = [s for _, s in res["state_log"]]
    return {"ai_saw": seen, "killed_after_s": round(killed_after, 1), "vcu_states": states, "faults": res["faults"]}


def edge_and_hil() -> dict:
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    # the guest is an emulated CPU and numba's JIT is off there: a small filter keeps the warm-up short
    edge = subprocess.Popen([str(BIN), "edge", "run", "--can", f"socketcan:{CHANNEL}", "--clock", "vcu", "--profile",
                             "rc-1-10", "--particles", "10", "--log-dir", "", "--json"], stdout=subprocess.PIPE, text=True,
                            env=env)
    try:
        ready = edge.stdout.readline()  # printed after the warm-up, once it is listening
        hil = subprocess.run([str(BIN), "hil", "run", "--driver", "external", "--can", f"socketcan:{CHANNEL}",
                              "--profile", "rc-1-10", "--laps", "1", "--max-time", "30", "--json"],
                             capture_output=True, text=True, env=env, timeout=900)
        edge.send_signal(signal.SIGTERM)
        out, _ = edge.communicate(timeout=60)
    finally:
        if edge.poll() is None:
            edge.kill()
    res = json.loads(hil.stdout)
    summary = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    return {"edge_ready": ready.strip(), "edge_vcu_states": [s for _, s in res["state_log"]], "edge_vcu_faults": res["faults"],
            "edge_fault": summary.get("fault"), "edge_ticks": summary.get("ticks")}


def main() -> int:
    report = {"channel": CHANNEL}
    report.update(round_trip())
    report.update(two_processes())
    report.update(edge_and_hil())
    states = report["vcu_states"]
    edge_states = report["edge_vcu_states"]
    ok = (report["round_trip_messages"] == len(AI2VCU + VCU2AI) and "AS_DRIVING" in states
          and states[-1].startswith("AS_EMERGENCY_BRAKE") and any(f.startswith("AI_COMMS_LOST") for f in report["faults"])
          and "AS_DRIVING" in edge_states and report["edge_fault"] == "detections_stale"
          and "AI ESTOP_REQUEST" in report["edge_vcu_faults"])
    report["ok"] = ok
    print(json.dumps(report))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
