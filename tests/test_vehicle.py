"""Vehicle models against analytic cases, and the compiled kernel against the numpy reference."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from edge.planning.pure_pursuit import PurePursuit, PursuitParams
from hil.vehicle import CarState, Command, G, VehicleModel

MODELS = ["kinematic", "dynamic"]


def _circle_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) circle fit: centre and radius."""
    a = np.column_stack([x, y, np.ones_like(x)])
    b = x**2 + y**2
    c = np.linalg.lstsq(a, b, rcond=None)[0]
    cx, cy = c[0] / 2, c[1] / 2
    return cx, cy, math.sqrt(c[2] + cx**2 + cy**2)


@pytest.mark.parametrize("model", MODELS)
def test_low_speed_circle_radius_is_wheelbase_over_tan_delta(profile, model):
    m = VehicleModel(profile, model)
    delta = 0.6 * profile.steering.max_rad
    v = 0.8 * profile.sim.kinematic_below_mps
    s = CarState.at([[0.0, 0.0, 0.0]], v)
    s.steer[:] = delta
    xs, ys = [], []
    for k in range(6000):
        tq, br = m.accel_to_command(np.array([3.0 * (v - s.vx[0])]), s.vx)
        m.step(s, Command(steer_rad=delta, torque_nm=tq, brake=br))
        if k > 500:
            rx, ry = m.rear_axle(s)
            xs.append(rx[0])
            ys.append(ry[0])
    _, _, radius = _circle_fit(np.array(xs), np.array(ys))
    expected = profile.vehicle.wheelbase_m / math.tan(delta)
    assert radius == pytest.approx(expected, rel=0.01)


def _no_resistance(profile):
    return replace(profile, resistance=replace(profile.resistance, drag_area_m2=0.0, rolling_coeff=0.0))


@pytest.mark.parametrize("model", MODELS)
def test_straight_line_acceleration(profile, model):
    p = _no_resistance(profile)
    m = VehicleModel(p, model)
    torque = 0.3 * p.max_drive_force_n * p.vehicle.wheel_radius_m
    s = CarState.at([[0.0, 0.0, 0.0]])
    t_end = 0.5 * p.max_speed_mps / (torque / p.vehicle.wheel_radius_m / p.vehicle.mass_kg)
    steps = int(t_end / p.sim.dt_s)
    for _ in range(steps):
        m.step(s, Command(torque_nm=torque))
    t = steps * p.sim.dt_s
    a = torque / p.vehicle.wheel_radius_m / p.vehicle.mass_kg
    assert s.vx[0] == pytest.approx(a * t, rel=0.005)
    assert s.x[0] == pytest.approx(0.5 * a * t * t, rel=0.01)
    assert abs(s.y[0]) < 1e-9 and abs(s.yaw[0]) < 1e-12


def test_terminal_speed_under_drag(ads_dv):
    p = replace(ads_dv, resistance=replace(ads_dv.resistance, rolling_coeff=0.0))
    m = VehicleModel(p)
    f = 400.0
    s = CarState.at([[0.0, 0.0, 0.0]])
    for _ in range(int(200 / p.sim.dt_s)):
        m.step(s, Command(torque_nm=f * p.vehicle.wheel_radius_m))
    v_t = math.sqrt(f / (0.5 * p.resistance.air_density_kgpm3 * p.resistance.drag_area_m2))
    assert v_t < p.max_speed_mps
    assert s.vx[0] == pytest.approx(v_t, rel=0.01)


def _drive_circle(profile, radius: float, speed: float, seconds: float = 25.0):
    m = VehicleModel(profile, "dynamic")
    ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    path = np.column_stack([radius * np.sin(ang), radius * (1 - np.cos(ang))])  # CCW, starts at origin
    params = replace(PursuitParams.for_profile(profile), lookahead_min_m=0.4 * radius, lookahead_gain_s=0.0,
                     v_max_mps=speed, a_lat_mps2=1e3)
    pp = PurePursuit(path, params)
    s = CarState.at([[0.0, 0.0, 0.0]], speed)
    dist, ay = [], []
    v_prev = None
    for k in range(int(seconds / profile.sim.dt_s)):
        steer, _ = pp.command(s.pose()[0], float(s.vx[0]))
        tq, br = m.accel_to_command(np.array([4.0 * (speed - s.vx[0])]), s.vx)
        m.step(s, Command(steer_rad=steer, torque_nm=tq, brake=br))
        c, sn = math.cos(s.yaw[0]), math.sin(s.yaw[0])
        v_world = np.array([s.vx[0] * c - s.vy[0] * sn, s.vx[0] * sn + s.vy[0] * c])
        if k * profile.sim.dt_s > seconds / 2:
            dist.append(math.hypot(s.x[0], s.y[0] - radius))
            ay.append(np.linalg.norm(v_world - v_prev) / profile.sim.dt_s)  # |acceleration| of the CG
        v_prev = v_world
    return np.array(dist), np.array(ay)


def test_friction_limited_cornering_speed(ads_dv):
    """Below sqrt(mu g R) the car holds the circle; above it, it cannot, and never exceeds mu g."""
    radius = 20.0
    v_lim = math.sqrt(ads_dv.tyre.mu * G * radius)
    assert v_lim < ads_dv.max_speed_mps
    d_ok, ay_ok = _drive_circle(ads_dv, radius, 0.85 * v_lim)
    assert np.abs(d_ok - radius).max() < 0.05 * radius
    d_fast, ay_fast = _drive_circle(ads_dv, radius, 1.15 * v_lim)
    assert np.abs(d_fast - radius).max() > 0.1 * radius  # slides off the circle
    # the CG's acceleration stays within the friction circle (plus what drag adds); the
    # kinematic blend at low speed bounds each velocity component separately, hence the max
    assert np.percentile(ay_fast, 99) <= 1.12 * ads_dv.tyre.mu * G
    assert ay_fast.max() <= 1.3 * ads_dv.tyre.mu * G
    assert ay_ok.mean() == pytest.approx((0.85 * v_lim) ** 2 / radius, rel=0.1)


def test_steering_actuator_rate_and_limit(profile):
    m = VehicleModel(profile)
    s = CarState.at([[0.0, 0.0, 0.0]], 2.0)
    prev, rates = 0.0, []
    for _ in range(300):
        m.step(s, Command(steer_rad=10.0))  # far beyond the limit
        rates.append((s.steer[0] - prev) / profile.sim.dt_s)
        prev = s.steer[0]
    assert max(rates) <= profile.steering.rate_radps * (1 + 1e-9)
    assert s.steer[0] == pytest.approx(profile.steering.max_rad)


def test_brakes_stop_but_never_reverse(profile):
    m = VehicleModel(profile)
    s = CarState.at([[0.0, 0.0, 0.0]], 5.0)
    speeds = []
    for _ in range(500):
        m.step(s, Command(brake=1.0))
        speeds.append(s.vx[0])
    assert min(speeds) >= 0.0 and speeds[-1] == 0.0
    x_stop = s.x[0]
    for _ in range(100):
        m.step(s, Command(brake=1.0))
    assert s.x[0] == x_stop
    # from 5 m/s at the profile's full brake deceleration (plus resistance) it stops within v^2 / 2a
    assert x_stop <= 25.0 / (2 * profile.drive.max_brake_decel_mps2) * 1.05


def test_ebs_decelerates_at_the_profile_rate(ads_dv):
    p = _no_resistance(ads_dv)
    m = VehicleModel(p)
    s = CarState.at([[0.0, 0.0, 0.0]], 10.0)
    m.step(s, Command(ebs=True))
    assert s.ax[0] == pytest.approx(-p.drive.ebs_decel_mps2, rel=1e-6)


@pytest.mark.parametrize("model", MODELS)
def test_numba_kernel_matches_numpy_reference(profile, model):
    pytest.importorskip("numba")
    rng = np.random.default_rng(3)
    n = 16
    states = {}
    for backend in ("numpy", "numba"):
        m = VehicleModel(profile, model, backend=backend)
        r = np.random.default_rng(3)
        s = CarState.at(np.zeros((n, 3)), 5.0 * r.random(n))
        for _ in range(400):
            # out-of-range requests too (steer past the lock, negative torque, brake outside 0..1,
            # the EBS): the kernel clips and converts them itself
            cmd = Command(steer_rad=r.uniform(-1.0, 1.0, n), torque_nm=r.uniform(-0.1, 0.5, n) * profile.max_drive_force_n
                          * profile.vehicle.wheel_radius_m, brake=(r.random(n) < 0.1) * r.choice([-0.2, 0.5, 1.5], n),
                          ebs=r.random(n) < 0.02)
            m.step(s, cmd)
        states[backend] = s
    a, b = states["numpy"], states["numba"]
    for f in ("x", "y", "yaw", "vx", "vy", "r", "steer"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-8, err_msg=f)
    assert rng is not None


def test_vectorised_cars_are_independent(rc):
    m = VehicleModel(rc)
    n = 5
    steer = np.linspace(-0.3, 0.3, n)
    torque = np.linspace(0.0, 0.5, n)
    together = CarState.at(np.zeros((n, 3)), 1.0)
    for _ in range(200):
        m.step(together, Command(steer_rad=steer, torque_nm=torque))
    for i in range(n):
        alone = CarState.at(np.zeros((1, 3)), 1.0)
        for _ in range(200):
            m.step(alone, Command(steer_rad=steer[i:i + 1], torque_nm=torque[i:i + 1]))
        assert alone.x[0] == pytest.approx(together.x[i], abs=1e-12)
        assert alone.yaw[0] == pytest.approx(together.yaw[i], abs=1e-12)


def test_accel_to_command_never_drives_and_brakes(profile):
    m = VehicleModel(profile)
    accel = np.linspace(-20, 20, 201)
    torque, brake = m.accel_to_command(accel, np.full_like(accel, 5.0))
    assert np.all((torque == 0) | (brake == 0))
    assert torque.max() <= profile.max_drive_force_n * profile.vehicle.wheel_radius_m + 1e-9
    assert brake.max() <= 1.0
    # the one-car float version (the lock-step HIL's truth driver) gives the same bits
    for a, v in zip(accel, np.linspace(0.0, 12.0, len(accel))):
        t1, b1 = m.accel_to_command_one(float(a), float(v))
        tn, bn = m.accel_to_command(np.array([a]), np.array([v]))
        assert (t1, b1) == (float(tn[0]), float(bn[0]))


def test_compiled_pure_pursuit_matches_its_numpy_reference(profile):
    """`PurePursuit.command` (the kernel) against `command_reference` along a drive on the FSG
    racing line with the car thrown off it now and then (the global search), and on a path shorter
    than the local window: the same steer, acceleration and nearest index, bit for bit."""
    from hil.sim import TruthDriver
    from hil.trackio import load_track
    from hil.tracks import DEFAULT_TRACK

    track = load_track(DEFAULT_TRACK).scaled(profile.track.scale)
    line = TruthDriver(track, profile).line
    params = PursuitParams.for_profile(profile)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    for path in (line, np.column_stack([5 * np.cos(ang), 5 * np.sin(ang)])):
        a, b = PurePursuit(path, params), PurePursuit(path, params)
        rng = np.random.default_rng(3)
        for k in range(600):
            i = (k * 7) % len(path)
            nxt = path[(i + 1) % len(path)]
            yaw = math.atan2(nxt[1] - path[i][1], nxt[0] - path[i][0]) + rng.normal(0, 0.3)
            jump = 20.0 if k % 97 == 0 else 0.3
            pose = np.array([*(path[i] + rng.normal(0, jump, 2)), yaw])
            speed = float(rng.uniform(0, 1.2 * params.v_max_mps))
            assert a.command(pose, speed) == b.command_reference(pose, speed)
            assert a.idx == b.idx


@pytest.mark.parametrize("name", ["rc-1-10", "ads-dv"])
def test_odometry_side_slip_follows_the_car_when_cornering_hard(name):
    """The car's odometry (edge.slam.odometry.side_slip, from speed, gyro yaw rate and steering) against
    the slip the HIL's dynamic model really has on steady circles from 0.3 to 0.9 of mu g: within
    0.005 rad (the same single-track model, so under 1 mrad here), where the kinematic bicycle's
    angle is off by 0.04-0.14 rad."""
    from edge.profile import load_profile
    from edge.slam.odometry import side_slip

    p = load_profile(name)
    m = VehicleModel(p, "dynamic")
    mu_g = p.tyre.mu * G
    kin_err, dyn_err = [], []
    for share in (0.3, 0.6, 0.9):
        delta = 0.5 * p.steering.max_rad
        radius = p.vehicle.wheelbase_m / math.tan(delta)  # about: the car understeers onto a wider one
        v = math.sqrt(share * mu_g * radius)
        s = CarState.at([[0.0, 0.0, 0.0]], v)
        for _ in range(int(6.0 / p.sim.dt_s)):
            tq, br = m.accel_to_command(np.array([3.0 * (v - s.vx[0])]), s.vx)
            m.step(s, Command(steer_rad=delta, torque_nm=tq, brake=br))
        true_beta = math.atan2(s.vy[0], s.vx[0])
        a_lat = s.vx[0] * s.r[0]
        assert 0.2 * mu_g < abs(a_lat) < 1.0 * mu_g
        kin = math.atan(p.vehicle.cg_to_rear_m / p.vehicle.wheelbase_m * math.tan(s.steer[0]))
        kin_err.append(abs(kin - true_beta))
        dyn_err.append(abs(side_slip(p, float(s.vx[0]), float(s.r[0]), float(s.steer[0]), "single-track") - true_beta))
    assert max(dyn_err) < 0.005, dyn_err
    assert max(kin_err) > 3.0 * max(dyn_err), (kin_err, dyn_err)
    # at walking pace, and by default, it is the kinematic angle
    kin02 = math.atan(p.vehicle.cg_to_rear_m / p.vehicle.wheelbase_m * math.tan(0.2))
    assert side_slip(p, 0.3, 0.5, 0.2, "single-track") == pytest.approx(kin02)
    assert side_slip(p, 5.0, 3.0, 0.2) == pytest.approx(kin02)


def test_odometry_side_slip_stays_bounded_in_a_spin():
    """Spinning (yaw rate far beyond what speed and full lock allow), the slip is held to what the
    tyres can do instead of growing with r / v."""
    from edge.profile import load_profile
    from edge.slam.odometry import side_slip

    p = load_profile("rc-1-10")
    bound = (p.vehicle.cg_to_rear_m * math.tan(p.steering.max_rad) / p.vehicle.wheelbase_m
             + p.tyre.mu / p.tyre.cornering_stiffness_rear)
    for v, r in ((0.8, 9.2), (2.0, -12.0), (3.0, 6.0)):
        assert abs(side_slip(p, v, r, 0.4, "single-track")) <= bound + 1e-12


def test_an_unknown_slip_model_is_refused_naming_the_choices():
    from edge.errors import ConeracerError
    from edge.policy.runner import PurePursuitPolicy
    from edge.profile import load_profile
    from edge.runtime.core import CoreConfig, EdgeCore

    p = load_profile("rc-1-10")
    with pytest.raises(ConeracerError, match="kinematic, single-track"):
        EdgeCore(p, PurePursuitPolicy(p), CoreConfig(slip_model="magic"))
