"""From a wanted acceleration to ADS-DV axle torque and brake requests (never both).

The car's side of the inverse the VCU applies: the force the car needs is m a plus drag and rolling
resistance at the current speed; positive force becomes axle torque (force x wheel radius, split
over the driven axles) expressed in the protocol's units, where the VCU's advertised AXLE_TRQ_MAX
(195 Nm) stands for the profile's real axle limit, so one AI build drives both cars; negative force
becomes hydraulic brake pressure as a share of the profile's full braking deceleration.
"""

from __future__ import annotations

import math

PROTOCOL_TRQ_MAX_NM = 195.0
G = 9.81


def accel_to_request(accel_mps2: float, speed_mps: float, profile) -> tuple[float, float, float]:
    """(front torque, rear torque) in protocol Nm and brake in %, for a wanted acceleration."""
    if not math.isfinite(accel_mps2):
        return 0.0, 0.0, 100.0
    m = profile.vehicle.mass_kg
    r = profile.resistance
    v = max(float(speed_mps), 0.0)
    resist = 0.5 * r.air_density_kgpm3 * r.drag_area_m2 * v * v + (r.rolling_coeff * m * G if v > 1e-3 else 0.0)
    need = m * accel_mps2 + resist  # N
    if need > 0.0:
        real = min(need * profile.vehicle.wheel_radius_m, profile.max_drive_force_n * profile.vehicle.wheel_radius_m)
        protocol = real * PROTOCOL_TRQ_MAX_NM / profile.drive.max_axle_torque_nm
        share = profile.drive.front_torque_share
        if 0.0 < share < 1.0:
            return protocol / 2.0, protocol / 2.0, 0.0
        return (protocol, 0.0, 0.0) if share >= 1.0 else (0.0, protocol, 0.0)
    brake = min(-need / (m * profile.drive.max_brake_decel_mps2), 1.0) * 100.0
    return 0.0, 0.0, brake if brake > 0.5 else 0.0
