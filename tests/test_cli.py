"""The command line as a user meets it: help everywhere, JSON contracts, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO


def run(*args, check=None):
    p = subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=300)
    if check is not None:
        assert p.returncode == check, p.stderr
    return p


@pytest.mark.parametrize(
    "args",
    [
        ("edge", "--help"),
        ("edge", "sim", "--help"),
        ("edge", "track", "--help"),
        ("edge", "track", "show", "--help"),
        ("edge", "track", "generate", "--help"),
        ("hil", "--help"),
        ("hil", "sim", "--help"),
        ("edge", "hil", "--help"),
        ("edge", "hil", "run", "--help"),
        ("edge", "hil", "ai", "--help"),
        ("edge", "hil", "estop", "--help"),
        ("edge", "slam", "--help"),
        ("edge", "slam", "eval", "--help"),
        ("training", "--help"),
    ],
)
def test_every_command_has_help(args):
    p = run(*args, check=0)
    assert "usage:" in p.stdout


def test_console_script_is_installed():
    exe = Path(sys.executable).parent / "coneracer"  # beside the interpreter running the tests
    p = subprocess.run([exe, "--help"], capture_output=True, text=True)
    assert p.returncode == 0 and "sim" in p.stdout and "track" in p.stdout


def test_sim_json_contract():
    p = run("edge", "sim", "--generate", "hard", "--seed", "1", "--profile", "rc-1-10", "--laps", "1", "--json", check=0)
    res = json.loads(p.stdout)
    for key in ("laps_completed", "lap_times_s", "off_track", "cones_hit", "sim_steps_per_s"):
        assert key in res
    assert res["laps_completed"] == 1 and len(res["lap_times_s"]) == 1 and res["lap_times_s"][0] > 0
    assert res["sim_steps_per_s"] > 0


def test_sim_plot(tmp_path):
    out = tmp_path / "drive.png"
    run("edge", "sim", "--generate", "seed", "--seed", "0", "--profile", "rc-1-10", "--laps", "1", "--no-stereo",
        "--plot", str(out), check=0)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_lap_with_a_wheel_off_is_a_dnf_and_exits_1():
    """Off the track counts: the lap is done, the mission is not completed cleanly."""
    p = run("edge", "sim", "--generate", "seed", "--seed", "2", "--profile", "rc-1-10", "--laps", "1", "--no-stereo",
            "--json", check=1)
    res = json.loads(p.stdout)
    assert res["laps_completed"] == 1 and res["off_track"] >= 1
    assert res["dnf"] and not res["completed"] and res["dnf_reason"].startswith("off the track")
    assert res["final_speed_mps"] > 0


def test_track_show_json_contract(tmp_path):
    p = run("edge", "track", "show", "--generate", "hard", "--seed", "3", "--json", check=0)
    res = json.loads(p.stdout)
    for key in ("valid", "n_blue", "n_yellow", "length_m", "min_width_m", "errors"):
        assert key in res
    assert res["valid"] is True and res["errors"] == [] and res["min_width_m"] >= 3.0
    out = tmp_path / "t.csv"
    run("edge", "track", "generate", "hard", "--seed", "3", "--out", str(out), check=0)
    again = json.loads(run("edge", "track", "show", str(out), "--json", check=0).stdout)
    assert again["length_m"] == pytest.approx(res["length_m"], rel=1e-6)


def test_invalid_track_reports_errors_and_exits_1(tmp_path):
    bad = tmp_path / "open.csv"
    rows = ["tag,x,y,direction,x_variance,y_variance,xy_covariance"]
    rows += [f"blue,{x},2,0,0,0,0" for x in range(0, 60, 4)] + [f"yellow,{x},-2,0,0,0,0" for x in range(0, 60, 4)]
    bad.write_text("\n".join(rows) + "\n")
    p = run("edge", "track", "show", str(bad), "--json", check=1)
    res = json.loads(p.stdout)
    assert res["valid"] is False and "unclosed loop" in res["errors"][0]


@pytest.mark.parametrize("content", [b"\x00\x01\x02garbage", b"tag,x\nblue,1\n", b"cones_left: [[1, 2]\n"])
@pytest.mark.parametrize("command", ["sim", "track show"])
def test_corrupt_file_one_line_error_no_traceback(tmp_path, content, command):
    suffix = ".yaml" if content.startswith(b"cones") else ".csv"
    path = tmp_path / f"corrupt{suffix}"
    path.write_bytes(content)
    p = run("edge", *command.split(), str(path), check=2)
    assert "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path.stem) in lines[0] and "error" in lines[0]


def test_unknown_profile_is_a_clear_error():
    p = run("edge", "sim", "--profile", "go-kart", check=2)
    assert "unknown profile 'go-kart'" in p.stderr and "ads-dv" in p.stderr


def test_slam_eval_json_contract():
    p = run("edge", "slam", "eval", "--generate", "hard", "--seed", "2", "--profile", "ads-dv", "--laps", "1",
            "--particles", "20", "--json")
    assert p.returncode in (0, 1), p.stderr  # 1 = diverged, still a report
    res = json.loads(p.stdout)
    for key in ("pose_rmse_m", "final_pose_error_m", "dead_reckoning_rmse_m", "map_rmse_m", "false_landmarks",
                "missed_cones", "association_error_rate", "diverged"):
        assert key in res
    assert res["frames"] > 100 and res["landmarks"] > 50


def test_slam_eval_over_seeds_summarises_against_the_scaled_goals():
    """`slam eval --seeds A:B --jobs J --json`: one run per seed (each its own generated track) and
    a summary whose counts are those of the runs, against goals scaled by the profile's track scale."""
    p = run("edge", "slam", "eval", "--generate", "hard", "--seeds", "3:5", "--jobs", "2", "--profile", "rc-1-10",
            "--laps", "1", "--particles", "20", "--json")
    assert p.returncode in (0, 1), p.stderr
    res = json.loads(p.stdout)
    runs, summ = res["runs"], res["summary"]
    assert [r["seed"] for r in runs] == [3, 4] and [r["track"] for r in runs] == ["hard-3@0.3", "hard-4@0.3"]
    assert summ["runs"] == 2 and summ["goals"]["pose_rmse_m"] == pytest.approx(0.06)
    assert summ["pose_goal_met"] == sum(r["pose_rmse_m"] <= 0.06 for r in runs)
    assert summ["worst_pose_rmse_m"] == max(r["pose_rmse_m"] for r in runs)
    # the map after the end-of-drive solve (FastSlam.finish), and the one the car drove its last metres on
    assert summ["map_goal_met"] == sum(r["map_rmse_m"] <= 0.045 for r in runs)
    assert summ["map_goal_met_before_finish"] == sum(r["map_rmse_before_finish_m"] <= 0.045 for r in runs)
    assert summ["diverged"] == sum(r["diverged"] for r in runs) and p.returncode == (1 if summ["diverged"] else 0)


def test_slam_eval_oracle_bounds_the_filter_with_the_true_associations():
    """`--oracle N`: the pose graph given every observation's true cone, solved over the drive so
    far every N frames (a real-time bound) and over the whole drive (the map bound). The filter,
    which must find its associations, is not better than the bound at the same frames."""
    p = run("edge", "slam", "eval", "--generate", "hard", "--seeds", "3:5", "--jobs", "2", "--profile", "rc-1-10",
            "--laps", "1", "--particles", "20", "--oracle", "30", "--json")
    assert p.returncode in (0, 1), p.stderr
    res = json.loads(p.stdout)
    for r in res["runs"]:
        assert r["oracle_every_frames"] == 30
        assert 0.0 < r["oracle_pose_rmse_m"] <= r["pose_rmse_at_oracle_frames_m"], r
        assert 0.0 < r["oracle_map_rmse_m"] < r["map_rmse_m"], r
        assert r["oracle_path_rmse_m"] < r["oracle_pose_rmse_m"]  # hindsight beats real time
        assert abs(r["pose_rmse_at_oracle_frames_m"] - r["pose_rmse_m"]) < 0.5 * r["pose_rmse_m"]
    o = res["summary"]["oracle"]
    assert o["pose_goal_met"] == sum(r["oracle_pose_rmse_m"] <= 0.06 for r in res["runs"])
    assert o["worst_map_rmse_m"] == max(r["oracle_map_rmse_m"] for r in res["runs"])
    p = run("edge", "slam", "eval", "--oracle", "-1", check=2)
    assert "--oracle: -1 is outside" in p.stderr
    p = run("edge", "slam", "eval", "--oracle", "30", "--slam", "smooth=false", check=2)
    assert "--oracle needs the back end's history" in p.stderr
    # a drive longer than the history the back end keeps has no bound, and says so
    p = run("edge", "slam", "eval", "--profile", "rc-1-10", "--laps", "1", "--particles", "20", "--oracle", "30",
            "--slam", "smooth_max_frames=100", check=2)
    assert "does not hold every frame" in p.stderr and "smooth_max_frames" in p.stderr


def test_slam_eval_seeds_needs_a_range():
    p = run("edge", "slam", "eval", "--seeds", "5", check=2)
    assert "--seeds '5': use A:B" in p.stderr


def test_slam_eval_takes_the_cars_slam_settings():
    """`--slam KEY=VALUE` reaches the filter (the same run comes out different), and a setting that
    does not exist is refused before any run, naming it."""
    args = ("edge", "slam", "eval", "--profile", "rc-1-10", "--laps", "1", "--particles", "20", "--json")
    base = json.loads(run(*args, check=None).stdout)
    alt = json.loads(run(*args, "--slam", "odometry_trapezoid=true", "--slam", "smooth_yaw_noise_share=0.5",
                         check=None).stdout)
    assert base["frames"] == alt["frames"] > 100 and base["pose_rmse_m"] != alt["pose_rmse_m"]
    p = run(*args, "--slam", "odometry=true", check=2)
    assert "SLAM setting 'odometry' does not exist" in p.stderr and "odometry_trapezoid" in p.stderr


def test_eval_drives_with_the_slam_settings_and_records_them():
    p = run("training", "eval", "--model", "models/rc-1-10.onnx", "--tracks", "generated:tight:1", "--no-baseline",
            "--jobs", "1", "--slam", "odometry_trapezoid=true", "--json")
    res = json.loads(p.stdout)
    assert res["slam"] == {"odometry_trapezoid": True} and res["tracks"] == 1
    p = run("training", "eval", "--model", "models/rc-1-10.onnx", "--tracks", "generated:tight:1", "--slam", "x=1",
            check=2)
    assert "SLAM setting 'x' does not exist" in p.stderr


# -- bad input: one line naming the key or flag, exit 2 ------------------------------------------

BAD_CONFIGS = [
    ("[slam]\nparticles = 'many'\n", r"\[slam\] particles: want a whole number"),
    ("[log]\nsegment_s = '60'\n", r"\[log\] segment_s: want a number"),
    ("[zenoh]\nconnect = 7447\n", r"\[zenoh\] connect: want a list of strings"),
    ("[zenoh]\ncar = 'a/**'\n", r"\[zenoh\] car: 'a/\*\*' is not a car name"),
    ("[mission]\nlaps = 'two'\n", r"\[mission\] laps: want a whole number"),
    ("[slam]\nparticles = 100000000\n", r"\[slam\] particles: 100000000 is outside 1..5000"),
    ("[zenoh]\nconnect = ['tcp/127.evil.example.com:7447']\n", r"\[zenoh\] connect: .* is not an IP address"),
    ("[policy]\nsha256 = 'abc'\n", r"\[policy\] sha256: want the model's SHA-256"),
]


@pytest.mark.parametrize("text, says", BAD_CONFIGS, ids=[c[0].split("\n")[1] for c in BAD_CONFIGS])
def test_a_bad_config_key_is_one_line_and_exit_2(tmp_path, capsys, text, says):
    import re

    from edge.cli import main

    cfg = tmp_path / "edge.toml"
    cfg.write_text(text)
    assert main(["edge", "run", "--config", str(cfg), "--can", "virtual:badcfg"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(says, err), err
    assert str(cfg) in err


BAD_FLAGS = [
    (["edge", "run", "--particles", "0"], "--particles: 0 is outside 1..5000"),
    (["edge", "run", "--particles", "-5"], "--particles: -5 is outside 1..5000"),
    (["edge", "run", "--particles", "100000000"], "--particles: 100000000 is outside"),
    (["edge", "run", "--particles", "many"], "argument --particles: want a whole number"),
    (["edge", "run", "--seed", "-1"], "--seed: -1 is outside 0..4294967295"),
    (["edge", "run", "--laps", "0"], "--laps: 0 is outside 1..1000"),
    (["edge", "run", "--laps", "-1"], "--laps: -1 is outside 1..1000"),
    (["edge", "run", "--duration", "-1"], "argument --duration: -1 is outside"),
    (["edge", "run", "--config", "{tmp}"], "is a folder"),
    (["edge", "run", "--log-dir", "{tmp}/afile"], "--log-dir: {tmp}/afile exists and is not a folder"),
    (["edge", "run", "--log-dir", "{tmp}/afile/logs"], "is not writable"),
    (["edge", "run", "--car", "a/**"], "--car: 'a/**' is not a car name"),
    (["edge", "run", "--zenoh-connect", "tcp/127.evil.example.com:7447"], "--zenoh-connect: zenoh endpoint"),
    (["hil", "run", "--laps", "-1"], "argument --laps: -1 is outside 1..1000"),
    (["hil", "run", "--max-time", "-5"], "argument --max-time: -5 is outside"),
    (["sim", "--laps", "0"], "argument --laps: 0 is outside 1..1000"),
    (["sim", "--max-time", "-5"], "argument --max-time: -5 is outside"),
    (["demo", "--laps", "0"], "argument --laps: 0 is outside 1..1000"),
    (["demo", "--log-dir", "{tmp}/afile"], "--log-dir: {tmp}/afile exists and is not a folder"),
    (["sim", "--seed", "-1"], "argument --seed: -1 is outside"),
    (["demo", "--slam", "no_such=1"], "SLAM setting 'no_such' does not exist"),
    (["demo", "--slam", "map_freeze_laps=one"], "SLAM setting map_freeze_laps"),
    (["eval", "--model", "m.onnx", "--jobs", "0"], "argument --jobs: 0 is outside 1..256"),
    (["slam", "eval", "--oracle", "-1"], "argument --oracle: -1 is outside"),
]


@pytest.mark.parametrize("argv, says", BAD_FLAGS, ids=[" ".join(a) for a, _ in BAD_FLAGS])
def test_a_bad_flag_is_one_line_and_exit_2(tmp_path, capsys, argv, says):
    from edge.cli import main

    (tmp_path / "afile").write_text("not a folder")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if argv[:2] == ["edge", "run"]:
        argv += ["--can", "virtual:badflag"]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own type errors
        rc = e.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert says.replace("{tmp}", str(tmp_path)) in err, err
