"""The edge daemon through the HIL: python-can `virtual` bus, zenoh on loopback, SLAM in the loop."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from edge.profile import load_profile
from edge.runtime.config import EdgeConfig, ZenohConfig
from edge.runtime.daemon import EdgeDaemon
from hil.demo import free_port, run_demo
from hil.trackio import load_track
from hil.tracks import DEFAULT_TRACK


def read_log(folder: Path) -> dict:
    topics: dict[str, list] = {}
    for seg in sorted(folder.glob("seg-*.mcap")):
        with open(seg, "rb") as f:
            for _, ch, msg in make_reader(f).iter_messages(log_time_order=False):
                topics.setdefault(ch.topic, []).append(json.loads(msg.data))
    return topics


def mission(track_path, profile_name, tmp_path):
    prof = load_profile(profile_name)
    track = load_track(track_path).scaled(prof.track.scale)
    res = run_demo(track, prof, profile_name, laps=2, policy="pure-pursuit", log_dir=str(tmp_path))
    return res


def assert_mission_done(res):
    assert res["final_state"] == "AS_FINISHED", (res["state_log"], res["faults"], res["edge_fault"])
    assert res["laps_completed"] == 2
    assert res["off_track"] == 0
    assert res["edge_fault"] is None
    assert res["edge_laps"] == 2  # the car counted its own laps from SLAM, and agreed


@pytest.fixture(scope="module")
def rc_fsg_direct():
    """rc-1-10 on FSG scaled, 2 laps, seed 0, in the deterministic loop (same events, no bus/zenoh)."""
    from edge.policy.runner import PurePursuitPolicy
    from hil.edge_loop import run_edge_direct

    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    return run_edge_direct(track, prof, PurePursuitPolicy(prof), laps=2, seed=0).result


@pytest.mark.slow
def test_fsg_scaled_rc_1_10_full_mission_on_the_slam_map_deterministic(rc_fsg_direct):
    """The full mission, SLAM in the loop, in the deterministic loop."""
    assert_mission_done(rc_fsg_direct)
    assert rc_fsg_direct["cones_hit"] == 0


@pytest.mark.slow
def test_fsg_scaled_rc_1_10_mission_through_the_bus_and_zenoh(tmp_path, rc_fsg_direct):
    """The same mission through the real adapters: python-can virtual bus, zenoh on loopback, the
    daemon in its own thread, the drive log on disk. In lock-step the daemon takes each period's
    zenoh inputs in publication order, up to the HIL's clock message that closes it, so the drive is the
    deterministic loop's, lap for lap, whatever the scheduling."""
    res = mission(DEFAULT_TRACK, "rc-1-10", tmp_path)
    assert_mission_done(res)
    assert res["zenoh"]["subscriber_matched"]
    assert res["lap_times_s"] == rc_fsg_direct["lap_times_s"], (res["lap_times_s"], rc_fsg_direct["lap_times_s"])
    assert (res["off_track"], res["cones_hit"]) == (rc_fsg_direct["off_track"], rc_fsg_direct["cones_hit"])
    assert res["zenoh"]["detections_published"] > 1000 and res["zenoh"]["imu_published"] > 4000
    log = read_log(Path(res["log"]))
    meta = log["/meta/drive"][0]
    assert meta["policy"] == "pure-pursuit" and meta["profile"] == "rc-1-10" and meta["seed"] == 0
    assert len(log["/can/tx"]) >= 5 * len(log["/loop/tick"]) - 5  # five AI2VCU frames every tick
    assert len(log["/perception/cones"]) > 1000 and len(log["/sensors/imu"]) > 4000
    assert log["/state/lap"][0]["lap"] == 1


EUFS_COMP = Path(DEFAULT_TRACK).parent / "eufs_comp_2021.csv"  # shipped beside FSG (MIT, hil/tracks/SOURCES.md)


@pytest.mark.slow
def test_eufs_comp_2021_ads_dv_full_mission_on_the_slam_map_deterministic():
    """The full-size car on the layout with six 3 m hairpins, SLAM in the loop, deterministic."""
    from edge.policy.runner import PurePursuitPolicy
    from hil.edge_loop import run_edge_direct

    prof = load_profile("ads-dv")
    res = run_edge_direct(load_track(EUFS_COMP), prof, PurePursuitPolicy(prof), laps=2, seed=1).result
    assert_mission_done(res)
    # the hairpins are about as narrow as the car's swept width at full lock: the truth driver on the
    # ground-truth centreline clips cones there too (docs/edge-daemon.md); a regression shows as more
    assert res["cones_hit"] <= 20, res["cones_hit"]


@pytest.mark.slow
def test_eufs_comp_2021_ads_dv_mission_through_the_bus_and_zenoh(tmp_path):
    """The same through python-can virtual and zenoh on loopback, the daemon in its own thread."""
    res = mission(EUFS_COMP, "ads-dv", tmp_path)
    assert res["final_state"] == "AS_FINISHED", (res["state_log"], res["faults"], res["edge_fault"])
    assert res["laps_completed"] == 2 and res["edge_laps"] == 2 and res["edge_fault"] is None
    assert res["off_track"] == 0, res["off_track"]
    assert res["policy"] == "pure-pursuit" and res["profile"] == "ads-dv"


@pytest.mark.slow
def test_the_planners_chain_keeps_to_its_own_leg_of_a_hairpin():
    """ads-dv on EUFS comp 2021, noise seed 0 (the drive of the test above, deterministic): at 58.7 s
    map-pursuit/2's centreline chain stepped through the yellow cones to the hairpin's next leg, the
    pursuit steered -0.5 rad and a wheel left the track at 59.3 s. map-pursuit/3's chain does not
    cross the boundary (test_policy has the map of that moment)."""
    from edge.policy.runner import PurePursuitPolicy
    from hil.edge_loop import run_edge_direct

    prof = load_profile("ads-dv")
    res = run_edge_direct(load_track(EUFS_COMP), prof, PurePursuitPolicy(prof), laps=2, seed=0, max_time_s=62.0).result
    assert res["off_track"] == 0


@pytest.mark.slow
def test_pure_pursuit_goes_round_the_square_corners_of_eufs_rectangle():
    """rc-1-10 on EUFS rectangle, noise seed 0, SLAM in the loop: map-pursuit/3's chain stopped at the
    first 90-degree corner (it turns at most 1 rad a step), the car braked for its end and ran on into
    the corner ("left the track"). map-pursuit/4's chain turns square corners."""
    from edge.policy.runner import PurePursuitPolicy
    from hil.edge_loop import run_edge_direct

    prof = load_profile("rc-1-10")
    track = load_track(Path(DEFAULT_TRACK).parent / "eufs_rectangle.csv").scaled(prof.track.scale)
    res = run_edge_direct(track, prof, PurePursuitPolicy(prof), laps=1, seed=0, max_time_s=40.0).result
    assert res["laps_completed"] == 1, res["dnf_reason"]
    assert res["off_track"] <= 1 and res["cones_hit"] <= 4, (res["off_track"], res["cones_hit"])


@pytest.mark.slow
def test_wall_clock_daemon_with_a_real_time_hil_reaches_driving():
    """The separate-process arrangement (edge on the car's clock, HIL in real time), in one process."""
    from hil.lockstep import run_lockstep

    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = EdgeConfig(profile="rc-1-10", log_dir=None, clock="wall", zenoh=ZenohConfig(connect=(endpoint,)))
    d = EdgeDaemon(cfg, can_spec="virtual:wallclock")
    th = threading.Thread(target=d.run, daemon=True)
    res = run_lockstep(track, prof, can_spec="virtual:wallclock", driver="external", clock="realtime",
                       zenoh_listen=endpoint, max_time_s=7.5, on_ready=th.start)
    d.stop()
    th.join(5)
    assert res.result["reached_driving"], res.result["state_log"]
    # no trouble while the mission ran (after the 7.5 s time limit the world stops and so do the cameras)
    assert not any("EMERGENCY" in s and t < 7.5 for t, s in res.result["state_log"]), (res.result["state_log"], d.core.sup.faults)
    assert d.core.count.detections > 100 and d.core.count.imu > 300
    assert res.world.state.x[0] != res.world.geometry.start_pose[0]  # it drove


def test_kill_9_loses_at_most_about_a_second_and_closed_segments_stay_whole(tmp_path):
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f'[vehicle]\nprofile = "rc-1-10"\n[log]\ndir = "{tmp_path / "logs"}"\nsegment_s = 1.0\n')
    p = subprocess.Popen([sys.executable, "-m", "edge", "edge", "run", "--config", str(cfg), "--can", "virtual:kill9"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()  # printed once the daemon is up
    assert "edge: policy pure-pursuit" in line, line + p.stderr.read()
    time.sleep(3.5)
    t_kill = time.monotonic()
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    segs = sorted((tmp_path / "logs").glob("drive-*/seg-*.mcap"))
    assert len(segs) >= 3
    for seg in segs[:-1]:  # closed segments: whole, with a summary
        with open(seg, "rb") as f:
            r = make_reader(f)
            assert r.get_summary() is not None
            assert sum(1 for _ in r.iter_messages()) > 100
    # the open one: readable record by record up to where it was cut
    last_t = None
    with open(segs[-1], "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if type(rec).__name__ == "Message":
                    last_t = json.loads(rec.data).get("t", last_t)
        except Exception:  # noqa: BLE001 - the truncated tail
            pass
    if last_t is None:  # killed right after a rotation: the previous segment ends the log
        with open(segs[-2], "rb") as f:
            last_t = max(json.loads(m.data).get("t", 0.0) for _, _, m in make_reader(f).iter_messages())
    assert t_kill - last_t < 1.6, (t_kill, last_t)


@pytest.mark.slow
def test_demo_command_prints_the_documented_json_and_writes_log_and_plot(tmp_path):
    """The main job on its defaults: the shipped model drives, through the bus, and finishes."""
    from hil.demo import shipped_model

    p = subprocess.run([sys.executable, "-m", "edge", "demo", "--laps", "1", "--json", "--log-dir", str(tmp_path / "logs"),
                        "--plot", str(tmp_path / "demo.png")], capture_output=True, text=True, timeout=600)
    assert p.returncode in (0, 1), p.stderr[-2000:]  # 1: the mission did not finish (the JSON says why)
    out = json.loads(p.stdout.strip().splitlines()[-1])
    for key in ("laps_completed", "lap_times_s", "off_track", "cones_hit", "final_state", "policy", "log"):
        assert key in out, key
    assert out["policy"] == "onnx" and out["model"] == shipped_model("rc-1-10") and out["profile"] == "rc-1-10"
    assert p.returncode == 0 and out["final_state"] == "AS_FINISHED" and out["laps_completed"] == 1, out
    assert Path(out["log"]).is_dir() and list(Path(out["log"]).glob("seg-*.mcap"))
    assert (tmp_path / "demo.png").stat().st_size > 10_000


def test_telemetry_over_zenoh_pose_action_health_map():
    """A ground-station session on the same zenoh network sees the car's pose, action and health at
    about 10 Hz and its map at about 1 Hz, as JSON with the documented fields."""
    import zenoh

    from edge.runtime.zenoh_io import Keys, make_config
    from hil.lockstep import run_lockstep

    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # the HIL listens here, the car connects
    car_ep = f"tcp/127.0.0.1:{free_port()}"  # the car listens here, the ground station connects
    keys = Keys("sim")
    got: dict[str, list] = {k: [] for k in (keys.pose, keys.action, keys.health, keys.map)}
    station = zenoh.open(make_config(listen=[], connect=[car_ep]))
    try:
        for k in got:
            station.declare_subscriber(k, lambda s, k=k: got[k].append(json.loads(s.payload.to_bytes())))
        cfg = EdgeConfig(profile="rc-1-10", log_dir=None, clock="vcu",
                         zenoh=ZenohConfig(car="sim", connect=(endpoint,), listen=(car_ep,)))
        d = EdgeDaemon(cfg, can_spec="virtual:telemetry")
        th = threading.Thread(target=d.run, daemon=True)
        res = run_lockstep(track, prof, can_spec="virtual:telemetry", driver="external", zenoh_listen=endpoint,
                           car="sim", max_time_s=8.0, on_ready=th.start)
        time.sleep(0.3)  # the last samples in flight
        d.stop()
        th.join(5)
    finally:
        station.close()
    assert res.result["reached_driving"], res.result["state_log"]
    sim_s = res.result["sim_time_s"]
    drive_s = sim_s - next(t for t, s in res.result["state_log"] if s == "AS_DRIVING")  # actions come while driving
    for k, hz, span in ((keys.pose, 10, sim_s), (keys.action, 10, drive_s), (keys.health, 10, sim_s), (keys.map, 1, sim_s)):
        assert 0.7 * hz * span <= len(got[k]) <= 1.2 * hz * span + 2, (k, len(got[k]), span)
    assert {"t", "x", "y", "yaw", "speed_mps", "cov_xy"} <= set(got[keys.pose][-1])
    act = got[keys.action][-1]
    assert {"t", "steer_rad", "accel_mps2", "torque_front_nm", "brake_pct", "safe_stop"} <= set(act)
    assert max(a["torque_front_nm"] + a["torque_rear_nm"] for a in got[keys.action]) > 0.0  # it drove
    assert got[keys.health][-1]["as_state"] and len(got[keys.map][-1]["x"]) > 10


def _busy(stop_at: float) -> None:
    while time.monotonic() < stop_at:
        pass


@pytest.mark.slow
def test_a_lock_step_demo_drive_is_the_same_on_an_idle_and_a_saturated_machine(tmp_path):
    """Wall time never becomes a protocol event in lock-step: the same demo drive (the shipped model,
    through the bus and zenoh, SLAM's back end in its worker) on an idle machine and with every core
    kept busy by other processes gives the same result and the same drive log (digest over every
    record but the adapter's own timing). The wall-clock figure x_realtime is the only field left out."""
    import multiprocessing as mp

    from edge.log.replay import digest
    from hil.demo import default_policy

    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    policy, model = default_policy("rc-1-10")

    def drive(tag):
        res = run_demo(track, prof, "rc-1-10", laps=1, policy=policy, model=model, log_dir=str(tmp_path / tag))
        res.pop("_plot")
        log = res.pop("log")
        res.pop("x_realtime")
        return res, digest(log)

    quiet, quiet_digest = drive("idle")
    stop_at = time.monotonic() + 600
    hogs = [mp.get_context("fork").Process(target=_busy, args=(stop_at,), daemon=True) for _ in range(2 * (os.cpu_count() or 2))]
    for h in hogs:
        h.start()
    try:
        loaded, loaded_digest = drive("loaded")
    finally:
        for h in hogs:
            h.terminate()
    assert quiet["completed"] and quiet["edge"]["slam"]["smoothings"] >= 1  # the back end ran during the drive
    assert json.dumps(quiet, sort_keys=True, default=str) == json.dumps(loaded, sort_keys=True, default=str)
    assert quiet_digest == loaded_digest


def test_the_demo_hands_its_slam_settings_to_the_car_and_its_log(tmp_path):
    """`coneracer demo --slam KEY=VALUE` (run_demo's `slam`): the car's SLAM runs with it, and the
    drive log's meta carries it, so a replay builds the same SLAM."""
    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    got = []
    res = run_demo(track, prof, "rc-1-10", laps=1, policy="pure-pursuit", log_dir=str(tmp_path), max_time_s=3.0,
                   slam={"map_freeze_laps": 1}, on_daemon=lambda d: got.append(d.core.slam.cfg.map_freeze_laps))
    assert got == [1]
    meta = read_log(Path(res["log"]))["/meta/drive"][0]
    assert json.dumps(meta).count('"map_freeze_laps": 1') >= 1, meta.keys()
