"""The CAN protocol: DBC conformance, codec round trips, fuzzed frames, the AI half's rules."""

from __future__ import annotations

import math

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.can.ai_half import AS_DRIVING, AS_READY, FINISHED, FORWARD, NEUTRAL, NOT_SELECTED, RUNNING, SELECTED, AiHalf, Request
from edge.can.codec import AI2VCU, DBC_PATH, RESERVED_IDS, VCU2AI, Codec, CodecError, Frame

from conftest import REPO

REFERENCE = REPO.parent / "shared" / "reference" / "ads-dv" / "ADSDV_2021_VCU_AI_interface_v2.dbc"
# the project's DBC carries the 2026 car's steering range; everything else is the reference's
WIDENED = {("VCU2AI_Steer", "ANGLE"): (-30, 30), ("VCU2AI_Steer", "ANGLE_MAX"): (0, 30),
           ("VCU2AI_Steer", "ANGLE_REQUEST"): (-30, 30), ("AI2VCU_Steer", "STEER_REQUEST"): (-30, 30)}


@pytest.mark.skipif(not REFERENCE.exists(), reason=f"reference DBC not found at {REFERENCE}")
def test_dbc_matches_the_reference_message_by_message_signal_by_signal():
    ours = cantools.database.load_file(str(DBC_PATH))
    ref = cantools.database.load_file(str(REFERENCE))
    assert sorted(m.name for m in ours.messages) == sorted(AI2VCU + VCU2AI)
    for m in ours.messages:
        r = ref.get_message_by_name(m.name)
        assert (m.frame_id, m.length, m.is_extended_frame, m.senders) == (r.frame_id, r.length, r.is_extended_frame, r.senders)
        assert sorted(s.name for s in m.signals) == sorted(s.name for s in r.signals), m.name
        for s in m.signals:
            rs = r.get_signal_by_name(s.name)
            for attr in ("start", "length", "byte_order", "is_signed", "scale", "offset", "unit"):
                assert getattr(s, attr) == getattr(rs, attr), (m.name, s.name, attr)
            expected = WIDENED.get((m.name, s.name), (rs.minimum, rs.maximum))
            assert (s.minimum, s.maximum) == expected, (m.name, s.name)


def _random_values(codec: Codec, name: str, draw) -> dict:
    msg = codec._by_name[name]
    out = {}
    for s, sig in zip(codec._sigs[name], msg.signals):
        lo = sig.minimum if sig.minimum is not None else (-(2 ** (sig.length - 1)) if sig.is_signed else 0) * sig.scale
        hi = sig.maximum if sig.maximum is not None else ((2 ** (sig.length - 1) - 1) if sig.is_signed else 2**sig.length - 1) * sig.scale
        steps = int(round((hi - lo) / sig.scale))
        out[s.si] = (lo + draw(st.integers(0, steps)) * sig.scale) * s.factor
    return out


@pytest.mark.parametrize("name", AI2VCU + VCU2AI)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_round_trip_every_message(name, data):
    codec = Codec()
    values = _random_values(codec, name, data.draw)
    frame = codec.decode(codec.encode(name, values))
    assert frame is not None and frame.name == name
    for k, v in values.items():
        sig = next(s for s in codec._sigs[name] if s.si == k)
        assert frame.values[k] == pytest.approx(v, abs=sig.scale * sig.factor * 0.51), k


def test_encode_refuses_what_the_protocol_cannot_carry():
    codec = Codec()
    with pytest.raises(CodecError, match="steer_request_rad"):
        codec.encode("AI2VCU_Steer", {"steer_request_rad": math.radians(45)})
    with pytest.raises(CodecError, match="not finite"):
        codec.encode("AI2VCU_Steer", {"steer_request_rad": float("nan")})
    # degrees and km/h exist only inside the codec
    m = codec.encode("AI2VCU_Steer", {"steer_request_rad": math.radians(10.0)})
    assert int.from_bytes(m.data[:2], "little", signed=True) == 100


def test_fuzzed_frames_never_raise_and_counters_add_up():
    codec = Codec()
    ai, rng = AiHalf(Codec()), np.random.default_rng(0)
    from edge.profile import load_profile
    from hil.vcu import Vcu

    vcu = Vcu(load_profile("ads-dv"))
    n = 100_000
    valid = np.array([codec.frame_id(x) for x in AI2VCU + VCU2AI])
    lengths = {codec.frame_id(x): codec._by_name[x].length for x in AI2VCU + VCU2AI}
    # half on the protocol's identifiers (mostly with the right DLC), the rest in and around its range
    u = rng.random(n)
    ids = np.where(u < 0.5, rng.choice(valid, n), np.where(u < 0.8, rng.integers(0x4F0, 0x540, n), rng.integers(0, 0x800, n)))
    dlcs = np.array([lengths.get(int(i), 8) if rng.random() < 0.7 else int(rng.integers(0, 9)) for i in ids])
    payload = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    decoded = 0
    for i in range(n):
        m = can.Message(arbitration_id=int(ids[i]), data=bytes(payload[i, : dlcs[i]]), is_extended_id=bool(i % 97 == 0))
        f = codec.decode(m)
        if f is not None:
            decoded += 1
            ai.on_frame(f, i * 1e-3)
            vcu.on_frame(f, i * 1e-3)
    s = codec.stats
    assert s.decoded == decoded and s.decoded + s.rejected == n
    assert s.unknown_id > 0 and s.bad_dlc > 0 and s.out_of_range > 0 and s.decoded > 1000


# -- the AI half ----------------------------------------------------------------------------


def vcu_frame(codec, name, **values):
    return codec.decode(codec.encode(name, values))


def test_ai_sends_zero_until_driving_and_clamps_to_what_the_vcu_allows():
    c = Codec()
    ai = AiHalf(c)
    ai.set_request(Request(steer_rad=0.5, torque_front_nm=150, torque_rear_nm=150))
    out = {f.name: f.values for f in (c.decode(m) for m in ai.tick(0.0))}
    assert set(out) == set(AI2VCU)
    assert out["AI2VCU_Steer"]["steer_request_rad"] == 0 and out["AI2VCU_Drive_F"]["front_axle_trq_request_nm"] == 0
    assert out["AI2VCU_Status"]["mission_status"] == NOT_SELECTED
    # DRIVING, but no VCU2AI_Steer / Drive frames yet: limits are 0
    ai.on_frame(vcu_frame(c, "VCU2AI_Status", as_state=AS_DRIVING, ami_state=4, handshake=1))
    out = {f.name: f.values for f in (c.decode(m) for m in ai.tick(0.01))}
    assert out["AI2VCU_Steer"]["steer_request_rad"] == 0 and out["AI2VCU_Drive_R"]["rear_axle_trq_request_nm"] == 0
    assert out["AI2VCU_Status"]["handshake"] == 1 and out["AI2VCU_Status"]["mission_status"] == RUNNING
    assert out["AI2VCU_Status"]["direction_request"] == FORWARD
    ai.on_frame(vcu_frame(c, "VCU2AI_Steer", angle_max_rad=math.radians(21)))
    ai.on_frame(vcu_frame(c, "VCU2AI_Drive_F", front_axle_trq_max_nm=100))
    ai.on_frame(vcu_frame(c, "VCU2AI_Drive_R", rear_axle_trq_max_nm=195))
    out = {f.name: f.values for f in (c.decode(m) for m in ai.tick(0.02))}
    assert out["AI2VCU_Steer"]["steer_request_rad"] == pytest.approx(math.radians(21), abs=1e-3)
    assert out["AI2VCU_Drive_F"]["front_axle_trq_request_nm"] == pytest.approx(100)
    assert out["AI2VCU_Drive_R"]["rear_axle_trq_request_nm"] == pytest.approx(150)
    # any brake zeroes torque
    ai.set_request(Request(torque_front_nm=50, torque_rear_nm=50, brake_pct=20))
    out = {f.name: f.values for f in (c.decode(m) for m in ai.tick(0.03))}
    assert out["AI2VCU_Drive_F"]["front_axle_trq_request_nm"] == 0 and out["AI2VCU_Brake"]["hyd_press_f_req_pct"] == 20


def test_mission_status_progression_and_finish_only_at_standstill():
    c = Codec()
    ai = AiHalf(c)
    status = lambda: next(f.values for f in (c.decode(m) for m in ai.tick(0.0)) if f.name == "AI2VCU_Status")  # noqa: E731
    ai.on_frame(vcu_frame(c, "VCU2AI_Status", as_state=AS_READY, ami_state=4))
    assert status()["mission_status"] == SELECTED and status()["direction_request"] == NEUTRAL
    ai.on_frame(vcu_frame(c, "VCU2AI_Status", as_state=AS_DRIVING, ami_state=4))
    assert status()["mission_status"] == RUNNING
    ai.set_request(Request(mission_done=True, brake_pct=50))
    ai.on_frame(vcu_frame(c, "VCU2AI_Speeds", fl_wheel_speed_rpm=100, fr_wheel_speed_rpm=100, rl_wheel_speed_rpm=100, rr_wheel_speed_rpm=100))
    s = status()
    assert s["mission_status"] == RUNNING and s["direction_request"] == FORWARD  # still rolling
    ai.on_frame(vcu_frame(c, "VCU2AI_Speeds", fl_wheel_speed_rpm=0, fr_wheel_speed_rpm=0, rl_wheel_speed_rpm=0, rr_wheel_speed_rpm=3))
    s = status()
    assert s["mission_status"] == FINISHED and s["direction_request"] == NEUTRAL


def test_ai_never_sends_a_reserved_identifier():
    c = Codec()
    ids = {m.arbitration_id for m in AiHalf(c).tick(0.0)}
    assert ids == {c.frame_id(n) for n in AI2VCU} and not ids & RESERVED_IDS


def test_a_value_equal_to_an_earlier_raw_value_is_still_checked_in_si():
    """The encoder caches by SI values and by raw values apart: after 1 deg (raw 1.0), a request of
    1.0 rad is 57 deg, outside the steering range, and raises; it is never sent as 1 deg."""
    c = Codec()
    c.encode("AI2VCU_Steer", {"steer_request_rad": math.radians(1.0)})
    with pytest.raises(CodecError, match="outside"):
        c.encode("AI2VCU_Steer", {"steer_request_rad": 1.0})
    # and SI values that quantise alike share one encoding, in either order of arrival
    a = c.encode("AI2VCU_Steer", {"steer_request_rad": math.radians(10.0)})
    b = c.encode("AI2VCU_Steer", {"steer_request_rad": math.radians(10.0) + 1e-7})
    assert bytes(a.data) == bytes(b.data)
    # integer signals take numpy scalars as plain numbers, and refuse what is not finite
    plain = c.encode("AI2VCU_Status", {"handshake": True, "mission_status": 2, "lap_counter": 3})
    numpy = c.encode("AI2VCU_Status", {"handshake": np.True_, "mission_status": np.int64(2), "lap_counter": np.float64(3.0)})
    assert bytes(plain.data) == bytes(numpy.data)
    for bad in (float("nan"), float("inf"), np.float64("-inf")):
        with pytest.raises(CodecError, match="not finite"):
            c.encode("VCU2AI_Speeds", {"fl_wheel_speed_rpm": bad})


def test_frame_dataclass_keeps_the_timestamp():
    c = Codec()
    m = c.encode("VCU2AI_Speeds", {}, timestamp=1.25)
    assert isinstance(c.decode(m), Frame) and c.decode(m).timestamp == 1.25


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.floats(0, 1e9), st.booleans(), st.booleans(),
       st.booleans(), st.booleans())
def test_make_message_builds_what_the_constructor_builds(can_id, data, ts, ext, remote, err, rx):
    """The codec's and the in-process bus's messages (slots set directly) against python-can's own
    constructor: every field equal, the data a copy."""
    from edge.can.codec import _MESSAGE_SLOTS, copy_message, make_message

    buf = bytearray(data)
    ours = make_message(can_id, buf, len(data), ts, is_extended_id=ext, is_remote_frame=remote, is_error_frame=err,
                        channel="c", is_rx=rx)
    theirs = can.Message(arbitration_id=can_id, data=buf, dlc=len(data), timestamp=ts, is_extended_id=ext,
                         is_remote_frame=remote, is_error_frame=err, channel="c", is_rx=rx, check=False)
    assert {k: getattr(ours, k) for k in _MESSAGE_SLOTS} == {k: getattr(theirs, k) for k in _MESSAGE_SLOTS}
    assert ours.data is not buf and type(ours.data) is bytearray
    c = copy_message(ours, 3.5, "d", True)
    assert c.data == ours.data and c.data is not ours.data and (c.timestamp, c.channel, c.is_rx) == (3.5, "d", True)
    assert repr(c) == repr(can.Message(arbitration_id=can_id, data=ours.data, dlc=ours.dlc, timestamp=3.5,
                                       is_extended_id=ext, is_remote_frame=remote, is_error_frame=err, channel="d",
                                       is_rx=True, check=False))


def test_the_in_process_bus_is_python_cans_virtual_bus_with_a_cheaper_copy():
    """The HIL's `virtual:NAME` opens InProcessBus: frames cross to and from python-can's own
    virtual interface on the same channel (what the edge daemon opens), each receiver gets its own
    copy (a sender that reuses its buffer changes nothing received), and a bus does not hear itself."""
    from hil.bus import InProcessBus, open_bus

    a = open_bus("virtual:inproc-test")
    plain = can.Bus(interface="virtual", channel="inproc-test", receive_own_messages=False)
    other = open_bus("virtual:inproc-test")
    try:
        assert isinstance(a, InProcessBus)
        data = bytearray(b"\x01\x02\x03\x04\x05\x06\x07\x08")
        msg = can.Message(arbitration_id=0x510, is_extended_id=False, data=data, timestamp=12.5)
        a.send(msg)
        data[0] = 0xFF  # the sender reuses its buffer
        got = [plain.recv(timeout=1.0), other.recv(timeout=1.0)]
        for m in got:
            assert m is not None and m.arbitration_id == 0x510 and not m.is_extended_id and m.dlc == 8
            assert bytes(m.data) == b"\x01\x02\x03\x04\x05\x06\x07\x08" and m.is_rx and m.channel == "inproc-test"
        assert got[0] is not got[1] and got[0].data is not got[1].data
        assert a.recv(timeout=0.05) is None  # not its own frame
        plain.send(can.Message(arbitration_id=0x511, is_extended_id=False, data=b"\x09"))
        back = a.recv(timeout=1.0)
        assert back is not None and back.arbitration_id == 0x511 and bytes(back.data) == b"\x09"
        # its receive queue is a SimpleQueue: a blocking recv wakes for a frame sent from another thread
        import queue
        import threading
        assert isinstance(a.queue, queue.SimpleQueue) and a.queue in a.channel
        later = threading.Timer(0.05, lambda: plain.send(can.Message(arbitration_id=0x512, is_extended_id=False, data=b"")))
        later.start()
        woke = a.recv(timeout=2.0)
        later.join()
        assert woke is not None and woke.arbitration_id == 0x512
        # a poll (timeout 0) returns at once; with filters set, python-can's own recv applies them
        assert a.recv(timeout=0.0) is None
        a.set_filters([{"can_id": 0x520, "can_mask": 0x7FF, "extended": False}])
        for i in (0x521, 0x520):
            plain.send(can.Message(arbitration_id=i, is_extended_id=False, data=b""))
        got = a.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x520 and a.recv(timeout=0.0) is None
    finally:
        for b in (a, plain, other):
            b.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(msg)  # closed
