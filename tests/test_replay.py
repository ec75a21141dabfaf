"""Process replay: a drive logged by the daemon (through the bus and zenoh) replays exactly through
a fresh core; a change in the core's behaviour is caught; cut and corrupt logs are handled."""

import json
import shutil
from pathlib import Path

import pytest

from edge.errors import ConeracerError
from edge.log.replay import read_log, replay
from edge.profile import load_profile
from hil.demo import run_demo
from hil.trackio import load_track
from hil.tracks import DEFAULT_TRACK


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    res = run_demo(track, prof, "rc-1-10", laps=1, policy="pure-pursuit", log_dir=str(tmp), max_time_s=14.0)
    assert res["reached_driving"]
    return Path(res["log"])


def test_a_logged_drive_replays_exactly(drive):
    rep = replay(drive)
    assert rep.mismatches == 0, rep.first_mismatch
    assert rep.inputs > 5000 and rep.outputs_compared > 4000
    assert rep.truncated is None


def test_a_model_drive_under_the_cars_own_envelope_setting_replays_exactly(tmp_path):
    """[policy] envelope overrides the model's envelope on the car; the log's config carries it, so
    replay drives the same; replaying under the model's own envelope shows the decisions differ."""
    from hil.demo import shipped_model

    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    res = run_demo(track, prof, "rc-1-10", laps=1, model=shipped_model("rc-1-10"), envelope="0.2",
                   log_dir=str(tmp_path), max_time_s=12.0)
    assert res["reached_driving"]
    log = read_log(res["log"])
    assert log.records[0].doc["config"]["envelope"] == "0.2"
    rep = replay(res["log"])
    assert rep.mismatches == 0, rep.first_mismatch
    ab = replay(res["log"], overrides={"envelope": "model"})
    assert ab.mismatches > 0 and any(k.startswith("/can/tx") or "accel" in k for k in ab.differences), ab.differences


def test_a_change_in_the_core_is_caught_with_the_first_divergence(drive):
    rep = replay(drive, overrides={"model": None, "core": {"recent_s": 0.5}})  # the planner sees less of the map
    assert rep.mismatches > 0
    m = rep.first_mismatch
    assert m["channel"] in ("/control/action", "/can/tx") and m["t"] > 5.0  # only once it drives
    assert m["logged"] != m["replayed"]


def test_a_cut_log_replays_to_its_last_record_and_says_where(drive, tmp_path):
    cut = tmp_path / "cut"
    shutil.copytree(drive, cut)
    last = sorted(cut.glob("seg-*.mcap"))[-1]
    data = last.read_bytes()
    last.write_bytes(data[: len(data) * 2 // 3])
    rep = replay(cut)
    assert rep.truncated and last.name in rep.truncated and "ends at byte" in rep.truncated
    assert rep.mismatches == 0 and rep.inputs > 1000


def test_a_corrupt_file_is_one_clear_error(tmp_path):
    bad = tmp_path / "seg-0000.mcap"
    bad.write_bytes(b"not mcap at all")
    with pytest.raises(ConeracerError, match="not an MCAP file .bad magic at offset 0"):
        replay(bad)
    with pytest.raises(ConeracerError, match="no seg-"):
        replay(tmp_path / "nothing")


@pytest.mark.parametrize("ext", ["log", "asc"])
def test_can_export_reads_back_with_python_can(drive, tmp_path, ext):
    import can

    from edge.log.convert import export_can

    out = tmp_path / f"drive.{ext}"
    n = export_can(drive, out)
    frames = [r.doc for r in read_log(drive).records if r.channel in ("/can/rx", "/can/tx")]
    back = list(can.LogReader(str(out)))
    assert n == len(frames) == len(back) > 1000
    for f, m in zip(frames[:200], back[:200]):
        assert m.arbitration_id == f["id"] and bytes(m.data).hex() == f["data"]


def test_csv_export_has_every_detection_and_pose(drive, tmp_path):
    import csv

    from edge.log.convert import export_csv

    res = export_csv(drive, tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "pose.csv")))
    assert len(rows) == res["poses"] > 50 and res["detections"] > 1000
    assert {"t", "x", "y", "yaw", "speed_mps"} <= set(rows[0])


def test_report_draws_the_drive_from_its_log(drive, tmp_path):
    import json

    from hil.report import report

    s = report(drive, tmp_path / "rep")
    for name in ("trajectory.png", "timeseries.png", "laps.png", "latency.png", "report.json", "index.html"):
        f = tmp_path / "rep" / name
        assert f.is_file() and f.stat().st_size > 500, name
    recs = read_log(drive).records
    assert s["laps"] == sum(r.channel == "/state/lap" for r in recs)
    assert [st for _, st in s["as_states"]][:1] and "AS_DRIVING" in [st for _, st in s["as_states"]]
    assert s["latency"]["tick"]["n"] > 100 and s["latency"]["detections"]["p50_ms"] > 0
    page = (tmp_path / "rep" / "index.html").read_text()
    assert all(f"src='{n}'" in page for n in s["figures"])
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["duration_s"] == s["duration_s"]


def test_the_report_names_the_vcus_last_shutdown_cause():
    """The summary takes SHUTDOWN_CAUSE from the last health record that carries it (None in a log
    from before the car kept it, such as the committed drive)."""
    from edge.log.replay import LogRecord
    from hil.report import summarise

    recs = [LogRecord("/meta/drive", {"profile": "rc-1-10"}),
            LogRecord("/state/health", {"t": 1.0, "vcu_shutdown_cause": "NO_SHUTDOWN"}),
            LogRecord("/state/health", {"t": 2.0, "vcu_shutdown_cause": "AI_COMMS_FAULT"}),
            LogRecord("/state/health", {"t": 3.0})]
    assert summarise(recs)["vcu_shutdown_cause"] == "AI_COMMS_FAULT"
    assert summarise(recs[:1] + recs[3:])["vcu_shutdown_cause"] is None


def test_the_log_carries_foxglove_schemas_for_a_3d_view(drive):
    import json

    from mcap.reader import make_reader

    seg = sorted(Path(drive).glob("seg-*.mcap"))[0]
    with open(seg, "rb") as f:
        reader = make_reader(f)
        schemas = {ch.topic: reader.get_summary().schemas[ch.schema_id].name for ch in reader.get_summary().channels.values()}
        assert schemas["/foxglove/tf"] == "foxglove.FrameTransform"
        assert schemas["/foxglove/pose"] == "foxglove.PoseInFrame"
        assert schemas["/foxglove/cones"] == "foxglove.SceneUpdate"
        last = {}
        for _, ch, msg in reader.iter_messages(topics=["/state/map", "/foxglove/cones", "/state/pose", "/foxglove/tf"]):
            last[ch.topic] = json.loads(msg.data)
    tf, pose = last["/foxglove/tf"], last["/state/pose"]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("map", "base_link")
    assert tf["translation"]["x"] == pose["x"] and abs(tf["rotation"]["z"] ** 2 + tf["rotation"]["w"] ** 2 - 1) < 1e-9
    (entity,) = last["/foxglove/cones"]["entities"]
    assert len(entity["cylinders"]) == len(last["/state/map"]["x"]) > 50


def test_to_bus_reinjects_the_logged_inputs_with_their_timing(drive):
    """The logged VCU2AI frames onto a CAN bus and the detections and IMU over zenoh, in real time."""
    import queue
    import socket
    import time

    import can
    import zenoh

    from edge.log.reinject import reinject
    from edge.runtime.zenoh_io import Keys, make_config

    recs = read_log(drive).records
    s0 = next(r.doc["t"] for r in recs if r.channel in ("/can/rx", "/perception/cones", "/sensors/imu", "/control/estop"))
    window = [r for r in recs if r.channel in ("/can/rx", "/perception/cones", "/sensors/imu") and s0 + 5.0 <= r.doc["t"] < s0 + 7.0]
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    got = queue.Queue()
    sub_sess = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{port}"]))
    keys = Keys("bench")
    subs = [sub_sess.declare_subscriber(k, lambda s: got.put((str(s.key_expr), bytes(s.payload.to_bytes()), time.perf_counter())))
            for k in (keys.cones, keys.imu)]
    rx = can.Bus(interface="virtual", channel="reinject-test", receive_own_messages=False)
    try:
        time.sleep(0.5)
        res = reinject(drive, "virtual:reinject-test", realtime=True, car="bench", zenoh_connect=[f"tcp/127.0.0.1:{port}"],
                       start_s=5.0, duration_s=2.0)
        frames = []
        while (m := rx.recv(timeout=0.2)) is not None:
            frames.append(m)
    finally:
        rx.shutdown()
        for sb in subs:
            sb.undeclare()
        sub_sess.close()
    want_can = [r.doc for r in window if r.channel == "/can/rx"]
    assert res["can_frames"] == len(want_can) == len(frames) > 1000
    assert [(m.arbitration_id, m.data.hex()) for m in frames[:50]] == [(d["id"], d["data"]) for d in want_can[:50]]
    assert 1.9 <= res["wall_s"] <= 3.0, "2 s of drive take about 2 s in real time"
    time.sleep(0.3)
    n_z = got.qsize()
    want_z = [r for r in window if r.channel != "/can/rx"]
    assert res["zenoh_messages"] == len(want_z) and n_z >= 0.95 * len(want_z)
    first = got.get()
    sent = next(r for r in want_z if (keys.cones if r.channel == "/perception/cones" else keys.imu) == first[0])
    assert first[1] == sent.doc["payload"].encode()


DATA = Path(__file__).resolve().parent / "data"


def test_the_committed_drive_replays_exactly_and_a_change_is_caught():
    """tests/data/drive-rc-fsg: the demo's first 16 s recorded (re-record: tests/data/record_drive.py)."""
    import json
    import sys

    sys.path.insert(0, str(DATA))
    from record_drive import build_id

    log = DATA / "drive-rc-fsg"
    assert sum(p.stat().st_size for p in log.iterdir()) < 2_000_000
    recorded = json.loads((DATA / "recorded_on.json").read_text())
    here = build_id()
    if recorded != here:
        diff = {k: (recorded.get(k), here[k]) for k in here if recorded.get(k) != here[k]}
        pytest.skip(f"exact replay is promised on the build that recorded the drive; this one differs: {str(diff)[:300]}")
    rep = replay(log)
    assert rep.mismatches == 0, f"the core's behaviour changed (re-record if deliberate): {rep.first_mismatch}"
    # 16 s simulated (11 s of driving; race control stops the drive at its time limit, a DNF)
    assert rep.inputs > 12_000 and rep.outputs_compared > 8_000
    changed = replay(log, overrides={"model": None, "core": {"recent_s": 0.5}})
    assert changed.mismatches > 0 and changed.first_mismatch["t"] > 5.0


def test_an_open_segment_of_a_killed_drive_is_recovered_into_a_complete_mcap(tmp_path):
    """A drive killed mid-segment leaves no summary or footer (and perhaps half a chunk):
    `coneracer log recover` rewrites what is readable so that mcap's own make_reader reads it all."""
    import shutil as sh

    from mcap.reader import make_reader

    from edge.log.drivelog import DriveLog
    from edge.log.recover import recover

    log = DriveLog(tmp_path / "logs", {"profile": "rc-1-10"}, segment_s=1000.0, flush_s=0.1, name="d")
    for i in range(3000):
        log.write("/loop/tick", {"t": i * 0.01}, i * 0.01)
        log.write("/state/pose", {"t": i * 0.01, "x": i * 0.1, "y": 0.0, "yaw": 0.0, "speed_mps": 1.0,
                                  "cov_xy": [0.0, 0.0, 0.0]}, i * 0.01)
    seg = log.paths[-1]
    killed = tmp_path / "killed.mcap"
    sh.copyfile(seg, killed)  # as a kill -9 leaves it: flushed chunks, no summary, no footer
    with open(killed, "ab") as f:
        f.write(b"\x06\x40\x00\x00")  # and the first bytes of a chunk that never finished
    log.close()
    with open(killed, "rb") as f, pytest.raises(Exception):
        list(make_reader(f).iter_messages())  # the standard reader cannot take it as it is
    res = recover(killed)
    assert res["cut_at"] is not None and res["messages"] > 5000
    with open(res["out"], "rb") as f:
        r = make_reader(f)
        assert r.get_summary() is not None
        msgs = list(r.iter_messages())
    assert len(msgs) == res["messages"]
    topics = {ch.topic for _, ch, _ in msgs}
    assert {"/meta/drive", "/loop/tick", "/state/pose", "/foxglove/pose"} <= topics
    ticks = [m for _, ch, m in msgs if ch.topic == "/loop/tick"]
    assert [json.loads(m.data)["t"] for m in ticks[:3]] == [0.0, 0.01, 0.02]  # in order, from the start
    with pytest.raises(ConeracerError, match="not an MCAP file"):
        recover(_write(tmp_path / "junk.mcap", b"junk" * 10))


def _write(p, data):
    p.write_bytes(data)
    return p


def test_every_channel_of_a_drive_is_in_the_channel_table():
    """edge/log/channels.py is the one list: a drive's log holds nothing the table does not name
    (Foxglove's derived views aside), and its zenoh keys are the documented ones."""
    from edge.log import channels as chs
    from edge.log.foxglove import CHANNELS as FOXGLOVE
    from edge.runtime.zenoh_io import Keys

    seen = {r.channel for r in read_log(DATA / "drive-rc-fsg").records}
    assert seen - set(chs.BY_NAME) - set(FOXGLOVE) == set()
    assert {chs.CAN_RX, chs.DETECTIONS, chs.IMU, chs.TICK, chs.CAN_TX, chs.POSE} <= seen
    k = Keys("sim")
    assert {k.of(key): ch for key, ch in chs.SUBSCRIBED.items()} == {
        k.cones: chs.DETECTIONS, k.imu: chs.IMU, k.estop: chs.ESTOP, k.clock: chs.CLOCK}
    assert {k.of(key) for key in chs.TELEMETRY.values()} == {k.pose, k.map, k.health, k.action}
    assert set(chs.COMPARED) <= {c.name for c in chs.CHANNELS if c.kind == "output"}
    assert set(chs.REINJECTED) <= set(chs.INPUTS)


def test_dispatch_hands_inputs_to_the_core_and_refuses_anything_else():
    from edge.log.channels import CAN_TX, OVERRUN, TICK, dispatch, input_of

    calls = []

    class Core:
        def tick(self, t):
            calls.append(("tick", t))
            return "out"

        def on_overrun(self, t, seconds):
            calls.append(("overrun", t, seconds))
            return "out"

    assert dispatch(Core(), TICK, 1.0) == "out"
    assert dispatch(Core(), OVERRUN, 2.0, input_of(OVERRUN, {"t": 2.0, "seconds": 0.07})) == "out"
    assert calls == [("tick", 1.0), ("overrun", 2.0, 0.07)]
    with pytest.raises(KeyError, match="not an input"):
        dispatch(Core(), CAN_TX, 3.0, None)
    with pytest.raises(KeyError, match="not an input"):
        input_of(CAN_TX, {})


def test_the_table_names_every_record_the_core_makes():
    import ast

    from edge.log.channels import BY_NAME

    src = (Path(__file__).resolve().parents[1] / "edge" / "runtime" / "core.py").read_text()
    made = {n.value for n in ast.walk(ast.parse(src)) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and n.value.split("/")[0] in ("state", "health", "control") and n.value.count("/") == 1}
    assert len(made) >= 8 and {"/" + m for m in made} - set(BY_NAME) == set()


@pytest.mark.slow
def test_a_drive_that_freezes_its_map_replays_exactly(tmp_path):
    """map_freeze_laps = 1: the freeze lands at a frame a replay reproduces (the solve before it is
    applied as any other), so the drive replays exactly; replayed without the freeze it differs
    only after lap 1."""
    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    res = run_demo(track, prof, "rc-1-10", laps=2, policy="pure-pursuit", log_dir=str(tmp_path), max_time_s=36.0,
                   slam={"map_freeze_laps": 1})
    log = read_log(res["log"])
    health = [r.doc for r in log.records if r.channel == "/state/health"]
    assert health[-1]["slam"]["map_frozen"] and health[-1]["laps"] == 1
    frozen_at = next(h["t"] for h in health if h["slam"]["map_frozen"])
    rep = replay(res["log"])
    assert rep.mismatches == 0, rep.first_mismatch
    slam = dict(log.records[0].doc["core"]["slam"], map_freeze_laps=0)
    ab = replay(res["log"], overrides={"model": None, "core": {"slam": slam}})
    assert ab.mismatches > 0 and ab.first_mismatch["t"] >= frozen_at - 1.0, (ab.first_mismatch, frozen_at)
