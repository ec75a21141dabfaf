"""Process replay: a drive logged by the daemon (through the bus and zenoh) replays exactly through
a fresh core; a change in the core's behaviour is caught; cut and corrupt logs are handled."""

import shutil
from pathlib import Path

import pytest

from edge.errors import ConeracerError
from edge.profile import load_profile
from edge.replay import replay
from hil.cli import DEFAULT_TRACK
from hil.demo import run_demo
from hil.trackio import load_track


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    res = run_demo(track, prof, "rc-1-10", laps=1, policy="pure-pursuit", log_dir=str(tmp), max_time_s=9.0)
    assert res["reached_driving"]
    return Path(res["log"])


def test_a_logged_drive_replays_exactly(drive):
    rep = replay(drive)
    assert rep.mismatches == 0, rep.first_mismatch
    assert rep.inputs > 5000 and rep.outputs_compared > 4000
    assert rep.truncated is None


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

    from edge.export import export_can
    from edge.replay import read_log

    out = tmp_path / f"drive.{ext}"
    n = export_can(drive, out)
    frames = [r.doc for r in read_log(drive).records if r.channel in ("/can/rx", "/can/tx")]
    back = list(can.LogReader(str(out)))
    assert n == len(frames) == len(back) > 1000
    for f, m in zip(frames[:200], back[:200]):
        assert m.arbitration_id == f["id"] and bytes(m.data).hex() == f["data"]


def test_csv_export_has_every_detection_and_pose(drive, tmp_path):
    import csv

    from edge.export import export_csv

    res = export_csv(drive, tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "pose.csv")))
    assert len(rows) == res["poses"] > 50 and res["detections"] > 1000
    assert {"t", "x", "y", "yaw", "speed_mps"} <= set(rows[0])
