"""The real socketcan path: on a host with vcan0 directly, else inside the tiny emulated guest.

This machine's kernel has no SocketCAN; tests/vcan/ boots Debian's kernel under qemu (software
emulation) with vcan0 up and runs tests/vcan/guest_job.py there: a socketcan round trip through
the project's adapter, the VCU and the AI half as two processes on vcan0 (the AI killed), and
the edge daemon and the HIL as two processes on vcan0.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys

import pytest

from conftest import REPO

VCAN = REPO / "tests" / "vcan"


def host_has_vcan0() -> bool:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    try:
        s.bind(("vcan0",))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _report(text: str) -> dict:
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    assert lines, text[-2000:]
    return json.loads(lines[-1])


@pytest.mark.slow
def test_socketcan_round_trip_and_two_processes_on_a_real_vcan0(tmp_path):
    if host_has_vcan0():
        p = subprocess.run([sys.executable, str(VCAN / "guest_job.py")], cwd=REPO, capture_output=True, text=True,
                           timeout=900)
        report = _report(p.stdout)
    else:
        if shutil.which("qemu-system-x86_64") is None:
            pytest.skip("no SocketCAN on this kernel and qemu-system-x86_64 is not installed "
                        "(apt-get install qemu-system-x86 cpio; .ci/run does this)")
        build = subprocess.run([str(VCAN / "build.sh")], capture_output=True, text=True, timeout=900)
        if build.returncode != 0:
            pytest.skip(f"cannot build the vcan guest: {build.stderr.strip()[-300:]}")
        (tmp_path / "job.sh").write_text(f"cd '{REPO}'\nexec '{sys.executable}' tests/vcan/guest_job.py\n")
        p = subprocess.run([str(VCAN / "run.sh"), str(tmp_path)], capture_output=True, text=True, timeout=1200)
        log = (tmp_path / "job.log").read_text() if (tmp_path / "job.log").exists() else p.stderr
        report = _report(log)
    assert report["round_trip_messages"] == 12
    assert "AS_DRIVING" in report["vcu_states"]
    assert report["vcu_states"][-1].startswith("AS_EMERGENCY_BRAKE")
    assert any(f.startswith("AI_COMMS_LOST") for f in report["faults"])
    # the edge daemon and the HIL as separate processes: handshake, AS_DRIVING, then (no cameras
    # in this run) the supervisor's detections watchdog and the emergency stop it asks for
    assert "AS_DRIVING" in report["edge_vcu_states"], report
    assert report["edge_fault"] == "detections_stale" and "AI ESTOP_REQUEST" in report["edge_vcu_faults"], report
    assert report["ok"] and p.returncode == 0
