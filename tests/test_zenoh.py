"""Zenoh on loopback: the HIL publishes detections and takes a remote e-stop; bad payloads are dropped."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from edge.errors import ConeracerError
from edge.runtime.zenoh_io import Keys, decode_estop, encode_estop, make_config
from edge.sensors.detections import decode
from hil.generate import hard_track
from hil.lockstep import run_lockstep

zenoh = pytest.importorskip("zenoh")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_config_is_loopback_only_and_never_multicast():
    with pytest.raises(ConeracerError, match="loopback"):
        make_config(listen=["tcp/0.0.0.0:7447"])
    c = make_config(listen=["tcp/127.0.0.1:7447"])
    assert '"enabled":false' in c.get_json("scouting/multicast").replace(" ", "")


def test_estop_payloads():
    assert decode_estop(encode_estop(True)) is True
    assert decode_estop(encode_estop(False)) is False
    for bad in (b"1", b"{}", b'{"schema": "coneracer/estop", "version": 1, "pressed": "yes"}', b"\xff"):
        with pytest.raises(ConeracerError):
            decode_estop(bad)


def test_detections_published_and_remote_estop(rc):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys("t1")
    got: list[bytes] = []
    result = {}

    def run():
        # on the wall clock: in lock-step the built-in driver's 3 laps may be over (in a few seconds)
        # before the subscriber below is up; the e-stop ends the run
        result["res"] = run_lockstep(hard_track(0).scaled(rc.track.scale), rc, laps=3, can_spec="virtual:zenoh1",
                                     zenoh_listen=endpoint, car="t1", clock="realtime").result

    hil = threading.Thread(target=run)
    hil.start()
    time.sleep(1.0)
    client = zenoh.open(make_config(connect=[endpoint]))
    try:
        sub = client.declare_subscriber(keys.cones, lambda s: got.append(s.payload.to_bytes()))
        pub = client.declare_publisher(keys.estop)
        deadline = time.monotonic() + 60
        while len(got) < 50 and time.monotonic() < deadline:
            time.sleep(0.05)
        pub.put(b"garbage")  # counted and dropped
        time.sleep(0.2)
        for _ in range(3):
            pub.put(encode_estop(True, "test"))
            time.sleep(0.05)
        hil.join(timeout=120)
        del sub
    finally:
        client.close()
    res = result["res"]
    assert len(got) >= 50
    frames = [decode(p) for p in got]
    assert all(f.image_size == rc.stereo.image_size for f in frames)
    assert [f.seq for f in frames] == sorted(f.seq for f in frames)
    assert res["final_state"] == "AS_EMERGENCY_BRAKE" and res["faults"] == ["RES"]
    assert res["zenoh"]["estop_received"] and res["zenoh"]["bad_estop_payloads"] >= 1
