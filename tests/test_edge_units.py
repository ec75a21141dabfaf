"""Small pieces of the edge daemon: config, lap counting, the acceleration -> request mapping,
the supervisor's limits, the encoders."""

import math

import numpy as np
import pytest

from edge.errors import ConeracerError
from edge.planning.longitudinal import PROTOCOL_TRQ_MAX_NM, accel_to_request
from edge.policy.encoder import make_encoder
from edge.profile import load_profile
from edge.runtime.config import EdgeConfig, load_config
from edge.runtime.laps import LapCounter
from edge.runtime.supervisor import Supervisor, SupervisorConfig
from edge.sensors.detections import COLOUR_CODE


def test_config_errors_name_the_key_and_the_file(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text("[can]\nchanel = 'can0'\n")
    with pytest.raises(ConeracerError, match=r"unknown key \[can\] chanel"):
        load_config(p)
    p.write_text("[mission]\nlaps = 3\nspeed = 2\n")
    with pytest.raises(ConeracerError, match=r"unknown key \[mission\] speed"):
        load_config(p)
    p.write_text("[loop\n")
    with pytest.raises(ConeracerError, match="not valid TOML"):
        load_config(p)
    p.write_text("[loop]\nclock = 'sundial'\n")
    with pytest.raises(ConeracerError, match=r"\[loop\] clock: want wall or vcu, got 'sundial'"):
        load_config(p)
    p.write_text("[mission]\nlaps = 3\n[log]\ndir = ''\n")
    cfg = load_config(p)
    assert cfg.laps == 3 and cfg.log_dir is None


def test_the_slam_section_takes_any_slam_setting_and_the_car_gets_it(tmp_path):
    from edge.runtime.daemon import EdgeDaemon

    p = tmp_path / "e.toml"
    p.write_text("[slam]\nparticles = 30\nodometry_trapezoid = true\nsmooth_yaw_noise_share = 0.5\n")
    cfg = load_config(p)
    assert cfg.particles == 30 and cfg.slam == {"odometry_trapezoid": True, "smooth_yaw_noise_share": 0.5}
    assert cfg.as_dict()["slam"] == cfg.slam  # logged in /meta/drive, so a replay runs the same SLAM
    assert load_config(None).slam == {}
    for text, says in (("odometry = true", r"\[slam\] SLAM setting 'odometry' does not exist"),
                       ("odometry_trapezoid = 'yes'", r"\[slam\] SLAM setting odometry_trapezoid='yes': want true or false")):
        p.write_text(f"[slam]\n{text}\n")
        with pytest.raises(ConeracerError, match=says):
            load_config(p)
    from dataclasses import replace

    d = EdgeDaemon(replace(cfg, profile="rc-1-10", log_dir=None), can_spec="virtual:slam-settings")
    try:
        assert d.core.slam.cfg.odometry_trapezoid and d.core.slam.cfg.smooth_yaw_noise_share == 0.5
        # on the wall clock the car applies the back end's solves when they are ready (never waiting)
        assert d.core.slam.cfg.particles == 30 and d.core.cfg.slam == {**cfg.slam, "smooth_apply": "ready"}
    finally:
        d.close()


def test_closing_the_daemon_leaves_no_slam_solve_in_flight():
    """The process has one SLAM worker: an end-of-drive solve still running when the daemon closes
    is waited for (FastSlam.settle), not left for the next drive in the process to wait behind."""
    from edge.runtime.daemon import EdgeDaemon

    d = EdgeDaemon(EdgeConfig(profile="rc-1-10", log_dir=None), can_spec="virtual:settle")
    slam = d.core.slam
    for k in range(30):
        slam.predict(1.0, 0.0, 0.04 * k)
        slam.update(np.array([[2.0, 0.5], [2.5, -0.5]]) - [0.04 * k, 0.0], np.tile(np.eye(2) * 1e-3, (2, 1, 1)),
                    np.zeros(2, np.int8), t=0.04 * k)
    assert slam.finish() and slam.back._pending is not None
    d.close()
    assert slam.back._pending is None and slam.health.smoothings + slam.health.smoothings_refused >= 1


def test_the_speed_envelope_setting_is_model_off_or_an_aggressiveness(tmp_path):
    from edge.planning.envelope import EnvelopeSpec, parse_setting

    assert load_config(None).envelope == "model"
    p = tmp_path / "e.toml"
    for text, want in (("'off'", None), ("0.3", EnvelopeSpec(0.3)), ("'0.25'", EnvelopeSpec(0.25)), ("'model'", "model")):
        p.write_text(f"[policy]\nkind = 'onnx'\nenvelope = {text}\n")
        cfg = load_config(p)
        assert parse_setting(cfg.envelope) == want and cfg.as_dict()["envelope"] == cfg.envelope  # logged in /meta/drive
    for text in ("1.5", "'fast'", "0", "true"):
        p.write_text(f"[policy]\nenvelope = {text}\n")
        with pytest.raises(ConeracerError, match=r"\[policy\] envelope: speed envelope .*use model, off or an aggressiveness"):
            load_config(p)


def test_laps_count_forward_crossings_after_a_lap_of_travel():
    lc = LapCounter(np.zeros(3), 1.0)
    lc.place_line(np.array([[5.0, 2.0], [5.0, -2.0]]))  # the line 5 m ahead: the car starts behind it
    r = 20.0
    done = []
    for i in range(3 * 400 + 30):  # three circles through the line (centre (5, r))
        a = -math.pi / 2 + 2 * math.pi * (i / 400) - 0.2
        done.append(lc.update(i * 0.05, np.array([5.0 + r * math.cos(a), r + r * math.sin(a)])))
    assert lc.started_behind and lc.laps == 3 and sum(done) == 3
    assert all(abs(t - 20.0) < 0.1 for t in lc.lap_times)


def test_acceleration_becomes_torque_or_brake_never_both():
    ads, rc = load_profile("ads-dv"), load_profile("rc-1-10")
    f, r, b = accel_to_request(2.0, 5.0, rc)
    assert f == 0.0 and r > 0.0 and b == 0.0  # rear drive
    f, r, b = accel_to_request(100.0, 5.0, rc)
    assert r == pytest.approx(PROTOCOL_TRQ_MAX_NM)  # the real limit is the protocol's full scale
    f, r, b = accel_to_request(-5.0, 5.0, ads)
    assert f == r == 0.0 and 0.0 < b <= 100.0
    assert accel_to_request(float("nan"), 1.0, ads) == (0.0, 0.0, 100.0)


def test_supervisor_limits_steering_rate_and_range_and_latches_a_fault():
    rc = load_profile("rc-1-10")
    s = Supervisor(SupervisorConfig.for_profile(rc))
    out = [s.limit(0.01 * i, 10.0, 5.0, 0.0, 0.0, 1.0) for i in range(100)]
    steps = np.diff([o.steer_rad for o in out])
    assert np.all(steps <= rc.steering.rate_radps * 0.01 + 1e-9)
    assert out[-1].steer_rad == pytest.approx(rc.steering.max_rad)
    assert s.limit(1.0, 0.0, 5.0, 0.0, 20.0, 1.0).torque_rear_nm == 0.0  # brake wins
    s.watch(1.01, driving=True, last_vcu_t=0.9, last_detection_t=1.0, slam_healthy=True)
    assert s.fault == "vcu_stale"
    late = s.limit(1.02, -1.0, 5.0, 5.0, 0.0, 1.0)
    assert late.safe_stop and late.torque_rear_nm == 0.0 and late.brake_pct > 0 and not late.estop
    assert s.limit(2.1, 0.0, 5.0, 5.0, 0.0, 1.0).estop  # after the grace
    s.watch(3.0, driving=True, last_vcu_t=3.0, last_detection_t=3.0, slam_healthy=True)
    assert s.fault == "vcu_stale"  # latched


@pytest.mark.parametrize("name, shape", [("boundary", (37,)), ("bitmap/1", (1, 48, 48))])
def test_encoders_have_their_documented_shape_and_see_the_track(name, shape):
    rc = load_profile("rc-1-10")
    enc = make_encoder(name, rc)
    xs = np.arange(1, 10) * 0.6
    xy = np.concatenate([np.column_stack([xs, np.full(9, 0.45)]), np.column_stack([xs, np.full(9, -0.45)])])
    colour = np.array([0] * 9 + [1] * 9)
    hint = {"hint": (0.0, 1.0)} if name == "boundary" else {}
    obs = enc.encode(np.zeros(3), xy, colour, np.full(18, 3), 1.0, 0.1, 0.05, **hint)
    assert obs.shape == shape and obs.dtype == np.float32 and np.all(np.isfinite(obs))
    if name == "boundary":
        left, right = obs[:16].reshape(8, 2), obs[16:32].reshape(8, 2)
        assert np.all(left[:, 1] > 0) and np.all(right[:, 1] < 0)  # blue left, yellow right
    else:
        assert set(np.unique(obs)) == {0.0, 1.0, 2.0, 3.0}
    with pytest.raises(ConeracerError, match="unknown observation encoder"):
        make_encoder("pixels", rc)


def test_boundary_continues_a_side_through_orange_cones_and_retired_versions_are_refused():
    """At a start/finish line lined with orange cones in place of blue and yellow ones, the encoding
    carries each boundary on through them (each on its own side); without its orange feature it
    stops the boundary at the last blue/yellow cone. Retired and unknown versions are refused, named."""
    import dataclasses

    from edge.policy.encoder import BOUNDARY_VERSIONS, BoundaryVersion

    rc = load_profile("rc-1-10")
    v4 = make_encoder("boundary", rc)
    assert v4.name == "boundary/4" and v4.features == BOUNDARY_VERSIONS[4] and v4.features.orange_continues
    plain = dataclasses.replace(v4, version=99)
    BOUNDARY_VERSIONS[99] = BoundaryVersion(orange_continues=False, planner_hint=True)  # a feature off, to see it act
    xs = np.arange(0, 12) * 0.5
    left, right = np.column_stack([xs, np.full(12, 0.45)]), np.column_stack([xs, np.full(12, -0.45)])
    colour = np.array([0] * 12 + [1] * 12)
    colour[[3, 4, 5, 6]] = 2  # orange on the left, 1.5-3 m ahead
    colour[[12 + 2, 12 + 3, 12 + 4, 12 + 5, 12 + 6]] = 2  # and on the right, 1-3 m ahead
    xy = np.concatenate([left, right])
    h = v4.horizon_m * v4.scale
    try:
        for enc, reaches in ((v4, True), (plain, False)):
            obs = enc.encode(np.zeros(3), xy, colour, np.full(24, 3), 1.0, 0.0, 0.0, hint=(0.0, 1.0))
            lb, rb = obs[:16].reshape(8, 2) * h, obs[16:32].reshape(8, 2) * h
            assert np.all(lb[:, 1] > 0.3) and np.all(rb[:, 1] < -0.3), "each side stays on its side"
            assert (lb[-1, 0] > 4.0) == reaches and (rb[-1, 0] > 4.0) == reaches, (enc.name, lb[-1], rb[-1])
    finally:
        del BOUNDARY_VERSIONS[99]
    for gone in ("boundary/2", "boundary/3", "boundary/9"):
        with pytest.raises(ConeracerError, match="this build has boundary/4$"):
            make_encoder(gone, rc)


def test_boundary_4_carries_the_planners_hint_after_the_map_and_motion():
    """boundary/4 is the boundaries and the motion (4K + 3) and two more: the planner's steering /
    steer_max and its speed / v_max, clipped to [-1, 1] and [0, 1]. Without a hint it refuses to
    encode (a runner that forgot it would feed the network zeros); a non-finite hint reads as the
    planner's own fallback (straight, stop). A bare `boundary` is version 4."""
    rc = load_profile("rc-1-10")
    v4 = make_encoder("boundary/4", rc)
    assert make_encoder("boundary", rc) == v4 and v4.needs_hint
    assert v4.shape == (4 * v4.k + 5,)
    xs = np.arange(1, 10) * 0.6
    xy = np.concatenate([np.column_stack([xs, np.full(9, 0.45)]), np.column_stack([xs, np.full(9, -0.45)])])
    colour = np.array([0] * 9 + [1] * 9)
    args = (np.zeros(3), xy, colour, np.full(18, 3), 1.0, 0.1, 0.05)
    base = v4.encode(*args, hint=(0.0, 0.0))
    obs = v4.encode(*args, hint=(0.5 * rc.steering.max_rad, 0.25 * rc.max_speed_mps))
    assert obs.shape == v4.shape and np.array_equal(obs[:-2], base[:-2]), "the hint changes its two inputs only"
    assert obs[-2:] == pytest.approx([0.5, 0.25])
    assert v4.encode(*args, hint=(-9.0, 99.0))[-2:] == pytest.approx([-1.0, 1.0])
    assert list(v4.encode(*args, hint=(np.nan, 1.0))[-2:]) == [0.0, 0.0]
    with pytest.raises(ValueError, match="needs the planner's hint"):
        v4.encode(*args)


def test_lock_step_without_zenoh_counts_vcu_periods_not_status_frames():
    """A duplicated VCU2AI_Status (a bus fault) is not a second period: one period, one tick, one
    answer; the next status (new bytes) opens the next period."""
    import threading
    import time

    from edge.runtime.config import EdgeConfig
    from edge.runtime.daemon import EdgeDaemon
    from hil.bus import open_bus

    d = EdgeDaemon(EdgeConfig(profile="rc-1-10", log_dir=None, clock="vcu"), can_spec="virtual:dup-status")
    vcu = open_bus("virtual:dup-status")
    th = threading.Thread(target=d.run, daemon=True)
    th.start()
    c = d.core.codec
    answers = []
    try:
        for k in range(3):
            t = k * 0.01
            status = c.encode("VCU2AI_Status", {"handshake": k % 2, "as_state": 1, "ami_state": 4}, t)
            for m in (status, status, c.encode("VCU2AI_Speeds", {}, t), c.encode("VCU2AI_Wheel_counts", {}, t)):
                vcu.send(m)
            got = []
            deadline = time.monotonic() + 10
            while len(got) < 5 and time.monotonic() < deadline:
                m = vcu.recv(timeout=0.1)
                if m is not None:
                    got.append(m)
            answers.append(len(got))
        time.sleep(0.2)
        assert vcu.recv(timeout=0.2) is None  # nothing more than one answer per period
    finally:
        d.stop()
        th.join(5)
        vcu.shutdown()
    assert answers == [5, 5, 5] and d.core.count.ticks == 3 and d.vcu_periods == 3


@pytest.mark.parametrize("field, value, why", [
    ("heading_fix_radps", -0.02, "imu_implausible"),
    ("travel_fix_mps", -0.12, "odometry_implausible"),
    ("new_landmarks_ps", 400.0, "perception_implausible"),
])
def test_slams_corrections_of_the_odometry_trip_only_when_they_persist(field, value, why):
    """A biased gyro or wheel, or a flood of false cones, shows as what the cameras keep correcting;
    a clean drive's values (docs/reliability.md) and a short excursion never trip."""
    from dataclasses import replace

    from edge.runtime.supervisor import Vitals

    rc = load_profile("rc-1-10")
    cfg = SupervisorConfig.for_profile(rc)
    clean = {"heading_fix_radps": 0.006, "travel_fix_mps": 0.03, "new_landmarks_ps": 30.0}

    def drive(values, seconds):
        s = Supervisor(cfg)
        for i in range(int(seconds / 0.01)):
            t = 0.01 * i
            v = replace(Vitals(speed_mps=2.0, pose=(2.0 * t, 0.0, 0.0), nearest_cone_m=0.5, odometer_m=2.0 * t, map_size=100),
                        **values(t))
            s.watch(t, driving=True, last_vcu_t=t, last_detection_t=t, slam_healthy=True, vitals=v, oldest_needed_vcu_t=t)
            if s.fault:
                return s.fault, t
        return None, None

    assert drive(lambda t: {field: clean[field]}, 10.0) == (None, None)
    assert drive(lambda t: {field: value if 3.0 <= t < 3.5 else 0.0}, 10.0) == (None, None)  # 0.5 s: not held
    fault, at = drive(lambda t: {field: value if t >= 3.0 else 0.0}, 10.0)
    assert fault == why and at == pytest.approx(3.0 + cfg.fix_s, abs=0.02)


def test_slam_sees_a_wheel_speed_bias_and_a_gyro_bias_in_its_corrections():
    """Static cones seen from a car whose odometry lies: the filter's corrections average to the lie."""
    from edge.slam.fastslam import FastSlam, SlamConfig

    rng = np.random.default_rng(0)
    cones = np.c_[np.arange(0.0, 200.0, 2.0), np.tile([-1.5, 1.5], 50)]

    def run(speed_bias, yaw_bias):
        s = FastSlam(SlamConfig(particles=30, smooth=False))
        x = 0.0
        for k in range(1, 300):
            t = k / 30.0
            x += 2.0 / 30.0
            s.predict(2.0 + speed_bias, yaw_bias, t)
            rel = cones - [x, 0.0]
            seen = rel[(rel[:, 0] > 2.0) & (rel[:, 0] < 12.0)]
            xy = seen + rng.normal(0, 0.02, seen.shape)
            s.update(xy, np.tile(np.eye(2) * 0.02**2, (len(xy), 1, 1)), np.zeros(len(xy), int), t)
        return s.health

    clean, slow, turn = run(0.0, 0.0), run(0.3, 0.0), run(0.0, 0.05)
    assert abs(clean.travel_fix_mps) < 0.05 and abs(clean.heading_fix_radps) < 0.005
    assert -0.35 < slow.travel_fix_mps < -0.25  # the wheels say 2.3 m/s, the cones 2.0
    assert -0.06 < turn.heading_fix_radps < -0.04  # the gyro turns left at 0.05 rad/s, the cones do not


def test_the_daemon_touches_slams_heap_before_its_loop():
    """glibc keeps freed memory once mallopt says so; the daemon sizes the touch from its SLAM settings."""
    import platform

    from edge.runtime.memory import LANDMARK_BYTES, prefault_heap, slam_bytes

    assert slam_bytes(100, 2048) == 3 * 100 * 2048 * LANDMARK_BYTES + (16 << 20)
    assert prefault_heap(0) is False
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert prefault_heap(1 << 20) is True
    from dataclasses import replace

    from edge.runtime.daemon import EdgeDaemon

    d = EdgeDaemon(replace(EdgeConfig(), profile="rc-1-10", log_dir=None, particles=20, prefault_mb=0), can_spec="virtual:pf-test")
    assert d.prefaulted_mb == 0  # 0: off
    d.close()


_ARENAS = """
import ctypes, sys, threading
import numpy as np
sys.path.insert(0, {root!r})
from edge.runtime.memory import prefault_heap
if sys.argv[1] == "touch":
    assert prefault_heap(8 << 20)
def work():
    keep = [np.ones(40_000) for _ in range(50)]  # 320 kB blocks: heap, not mmap, under mallopt
    del keep
threads = [threading.Thread(target=work) for _ in range(4)]
[t.start() for t in threads]
[t.join() for t in threads]
ctypes.CDLL("libc.so.6").malloc_stats()
"""


def test_one_arena_so_every_threads_memory_comes_from_the_touched_heap(tmp_path):
    """glibc gives threads arenas of their own, which the start-up touch never reached (the soak's
    RSS grew 5.9 % after lap 1 with them); prefault_heap leaves one, which malloc_stats shows."""
    import platform
    import subprocess
    import sys
    from pathlib import Path

    if not (platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"):
        pytest.skip("mallopt arenas are glibc's")
    script = tmp_path / "arenas.py"
    script.write_text(_ARENAS.format(root=str(Path(__file__).resolve().parents[1])))

    def arenas(mode):
        r = subprocess.run([sys.executable, str(script), mode], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        return r.stderr.count("Arena ")

    assert arenas("plain") > 1  # the threads made their own (the check can see them)
    assert arenas("touch") == 1


def _straight(scale=1.0):
    """A 3 m wide straight (full size), cones every 2 m: blue on the left (+y), yellow on the right."""
    w, xs = 3.0 * scale, np.arange(0.0, 12.01, 2.0) * scale
    xy = np.array([(x, w / 2) for x in xs] + [(x, -w / 2) for x in xs])
    colour = np.array([COLOUR_CODE["blue"]] * len(xs) + [COLOUR_CODE["yellow"]] * len(xs))
    return xy, colour


@pytest.mark.parametrize("scale", [1.0, 0.3])
def test_beyond_the_mapped_boundary_is_measured_outside_only(scale):
    from edge.planning.map_pursuit import beyond_boundary_m

    xy, colour = _straight(scale)
    at = lambda x, y: beyond_boundary_m(xy, colour, scale, np.array([x, y]) * scale)  # noqa: E731
    assert at(5.0, 0.0) == 0.0 and at(5.0, 1.3) == 0.0 and at(5.0, -1.3) == 0.0  # inside, near either line
    assert at(5.0, 2.0) == pytest.approx(0.5 * scale, abs=1e-9)  # past the blue line by 0.5 m (full size)
    assert at(7.0, -2.5) == pytest.approx(1.0 * scale, abs=1e-9)  # past the yellow line by 1 m
    assert at(5.0, 1.5 + 2 * 3.0) == 0.0  # two widths out: no map there (the `lost` corridor's case)
    one_side = colour == COLOUR_CODE["blue"]
    assert beyond_boundary_m(xy[one_side], colour[one_side], scale, np.array([5.0, 2.0]) * scale) == 0.0  # cannot say


def test_off_track_trips_when_the_centre_stays_outside_the_mapped_boundary():
    from dataclasses import replace

    from edge.runtime.supervisor import Vitals

    rc = load_profile("rc-1-10")
    cfg = SupervisorConfig.for_profile(rc)
    assert cfg.off_track_m == pytest.approx(0.3 * rc.track.scale)

    def drive(beyond):
        s = Supervisor(cfg)
        for i in range(1000):
            t = 0.01 * i
            v = replace(Vitals(speed_mps=2.0, pose=(2.0 * t, 0.0, 0.0), nearest_cone_m=0.3, odometer_m=2.0 * t,
                               map_size=100), beyond_boundary_m=beyond(t))
            s.watch(t, driving=True, last_vcu_t=t, last_detection_t=t, slam_healthy=True, vitals=v, oldest_needed_vcu_t=t)
            if s.fault:
                return s.fault, t
        return None, None

    out = 2.0 * cfg.off_track_m
    assert drive(lambda t: 0.9 * cfg.off_track_m) == (None, None)  # a wheel over the line is not off the track
    assert drive(lambda t: out if 3.0 <= t < 3.4 else 0.0) == (None, None)  # a brief excursion, back in
    fault, at = drive(lambda t: out if t >= 3.0 else 0.0)
    assert fault == "off_track" and at == pytest.approx(3.0 + cfg.off_track_s, abs=0.02)


def test_the_daemon_is_a_context_manager_and_closes_once():
    from edge.runtime.daemon import EdgeDaemon

    with EdgeDaemon(EdgeConfig(profile="rc-1-10", log_dir=None, particles=20), can_spec="virtual:ctx-test") as d:
        assert not d._closed
    assert d._closed
    d.close()  # a second close does nothing
