"""The side-slip angle for odometry: the angle between where the car points and where it goes.

Two models (`SLIP_MODELS`): `kinematic` (the default) and `single-track`. The single track follows
the car far better (below), and SLAM measured against the truth gains from it on rc-1-10's hard
tracks, but the car drove worse with it: over 105 eval tracks the shipped model lapped 89 against
91 and the car's pure pursuit 93-95 against 99, and the model shipped later 13 against 15 of the 15
real layouts (docs/slam.md). So it is an option (`CoreConfig.slip_model`, `coneracer slam eval
--slip-model`) until that is understood.

The motion model moves the car along heading + slip. The kinematic bicycle's slip,
atan(l_r / L tan(steer)), is right only at walking pace: cornering, the rear tyres run at a slip
angle that carries the car outwards, and the wheel odometry alone cannot see it. Measured on 6 of
the HIL's generated hard tracks, driven on the truth (docs/slam.md): at 0.6-1.0 of mu g of lateral
acceleration the kinematic slip was off by 0.07-0.14 rad on average (0.12 rad sd) at
rc-1-10 and 0.05-0.06 rad at the ADS-DV, enough to put the car 0.4 m off within a second of a
hairpin at rc-1-10 scale, where too few cones were in view to pull it back.

Here the steady-state single-track model: with the yaw rate r measured (the gyro), the slip at the
centre of gravity is

    beta = l_r r / v  -  v r / (C_r g)

where C_r is the rear axle's cornering stiffness normalised by its load (the profile's
`tyre.cornering_stiffness_rear`, 1/rad: the rear tyres' slip angle is the lateral acceleration in
g over C_r). It leaves 0.014-0.03 rad (sd) at rc-1-10 and 0.007-0.012 rad at the ADS-DV over the
same range. The curvature r / v is held to full lock's and the lateral acceleration to mu g: past
them the car is sliding or spinning and the formula means nothing (unbounded, it put a spinning
car's slip at +1.3 rad where it was -1.2). Below `V_KINEMATIC` the kinematic angle is used (r / v
is gyro noise there), blended into the dynamic one up to `V_DYNAMIC`. A real car needs its own
identified C_r in its profile.
"""

from __future__ import annotations

import math

from edge.errors import ConeracerError

G = 9.81
V_KINEMATIC = 0.5  # m/s
V_DYNAMIC = 1.0
SLIP_MODELS = ("kinematic", "single-track")


def check_slip_model(model: str) -> None:
    """Refuse a model `side_slip` does not know (it is not checked there, at 100 Hz)."""
    if model not in SLIP_MODELS:
        raise ConeracerError(f"slip model {model!r}: use one of {', '.join(SLIP_MODELS)}")


def side_slip(profile, speed_mps: float, yaw_rate_radps: float, steer_rad: float, model: str = "kinematic") -> float:
    """Side slip (rad, positive to the left) at the centre of gravity, by `model`."""
    veh = profile.vehicle
    kinematic = math.atan(veh.cg_to_rear_m / veh.wheelbase_m * math.tan(steer_rad))
    v = abs(speed_mps)
    if model == "kinematic" or v <= V_KINEMATIC:
        return kinematic
    # bounded to what the tyres can do: a path no tighter than full lock, a lateral acceleration of
    # at most mu g (in a spin r / v grows without bound and the formula means nothing)
    k_max = math.tan(profile.steering.max_rad) / veh.wheelbase_m
    curvature = min(max(yaw_rate_radps / v, -k_max), k_max)
    a_max = profile.tyre.mu * G
    a_lat = min(max(v * yaw_rate_radps, -a_max), a_max)
    dynamic = veh.cg_to_rear_m * curvature - a_lat / (profile.tyre.cornering_stiffness_rear * G)
    share = min((v - V_KINEMATIC) / (V_DYNAMIC - V_KINEMATIC), 1.0)
    return share * dynamic + (1.0 - share) * kinematic
