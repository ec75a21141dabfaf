"""Vehicle profiles: the data file that describes one car (geometry, limits, tyres, sensors).

A profile is a TOML file plus an OpenCV FileStorage stereo calibration beside it. Two ship in
`edge/profiles/`: `ads-dv` (the full-size FS-AI car) and `rc-1-10` (the 1:10 test car). The car,
the HIL and the trainer all read profiles through this module, so they agree on every number.
Every key is required and unknown keys are rejected, so a typo cannot silently fall back to a
default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.errors import ConeracerError

PROFILE_DIR = Path(__file__).parent / "profiles"


class ProfileError(ConeracerError):
    """A profile file is missing, unreadable or has a wrong or missing value."""


@dataclass(frozen=True)
class Vehicle:
    """The car's geometry and mass."""
    wheelbase_m: float
    cg_to_front_m: float
    track_width_m: float
    length_m: float
    width_m: float
    mass_kg: float
    yaw_inertia_kgm2: float
    cg_height_m: float
    wheel_radius_m: float

    @property
    def cg_to_rear_m(self) -> float:
        """Centre of gravity to the rear axle."""
        return self.wheelbase_m - self.cg_to_front_m


@dataclass(frozen=True)
class Steering:
    """The steering's limit, rate and lag."""
    max_rad: float
    rate_radps: float
    lag_s: float


@dataclass(frozen=True)
class Drive:
    """Motors, gearing and brakes."""
    max_axle_torque_nm: float
    front_torque_share: float
    gear_ratio: float
    max_motor_rpm: float
    max_brake_decel_mps2: float
    front_brake_share: float
    ebs_decel_mps2: float


@dataclass(frozen=True)
class Tyre:
    """Friction and cornering stiffnesses."""
    mu: float
    cornering_stiffness_front: float
    cornering_stiffness_rear: float


@dataclass(frozen=True)
class Resistance:
    """Drag and rolling resistance."""
    drag_area_m2: float
    air_density_kgpm3: float
    rolling_coeff: float


@dataclass(frozen=True)
class Sim:
    """The simulator's step and its kinematic/dynamic blend speeds."""
    dt_s: float
    substeps: int
    kinematic_below_mps: float
    dynamic_above_mps: float


@dataclass(frozen=True)
class Encoder:
    """The wheel encoders."""
    pulses_per_rev: int


@dataclass(frozen=True)
class Sensors:
    """Cameras, range, latency and the sensors' noise."""
    stereo_calibration: str
    camera_rate_hz: float
    latency_s: float
    pixel_noise_px: float
    max_range_m: float
    detect_prob_near: float
    detect_prob_far: float
    false_positive_rate: float
    colour_confusion: float
    colour_unknown: float
    wheel_speed_noise_rpm: float
    steer_noise_rad: float
    imu: bool
    yaw_rate_noise_radps: float
    yaw_rate_bias_radps: float
    odom_speed_noise_frac: float
    odom_yaw_rate_noise_radps: float


@dataclass(frozen=True)
class TrackScale:
    """The car's track scale: width, cone size."""
    scale: float
    min_width_m: float
    cone_radius_m: float
    cone_height_m: float


@dataclass(frozen=True)
class StereoCalibration:
    """A calibrated stereo pair in OpenCV conventions (left camera is the reference)."""

    image_size: tuple[int, int]  # (width, height) in pixels
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray  # rotation left -> right camera
    T: np.ndarray  # X_right = R @ X_left + T (cv2.stereoCalibrate convention), metres
    mount_xyz_m: np.ndarray  # left camera position in the car frame (x fwd, y left, z up)
    mount_pitch_rad: float  # camera pitched down by this angle

    @property
    def baseline_m(self) -> float:
        """Distance between the two cameras."""
        return float(np.linalg.norm(self.T))

    def car_to_left_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotation and translation taking car-frame points into the left camera frame."""
        # car axes (x fwd, y left, z up) -> camera axes (x right, y down, z fwd)
        base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
        c, s = math.cos(self.mount_pitch_rad), math.sin(self.mount_pitch_rad)
        pitch = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # tilt the view down
        rot = pitch @ base
        return rot, -rot @ self.mount_xyz_m


@dataclass(frozen=True)
class Profile:
    """A vehicle profile (edge/profiles/*.toml): every number the car and the HIL need of one car."""
    name: str
    description: str
    vehicle: Vehicle
    steering: Steering
    drive: Drive
    tyre: Tyre
    resistance: Resistance
    sim: Sim
    encoder: Encoder
    sensors: Sensors
    track: TrackScale
    stereo: StereoCalibration
    path: Path

    @property
    def max_speed_mps(self) -> float:
        """Top speed allowed by the motor speed limit."""
        wheel_rpm = self.drive.max_motor_rpm / self.drive.gear_ratio
        return wheel_rpm * 2.0 * math.pi / 60.0 * self.vehicle.wheel_radius_m

    @property
    def max_drive_force_n(self) -> float:
        """Force at the ground with both axles at their torque limit (front share may be 0)."""
        axles = 2 if 0.0 < self.drive.front_torque_share < 1.0 else 1
        return axles * self.drive.max_axle_torque_nm / self.vehicle.wheel_radius_m

    @property
    def max_accel_mps2(self) -> float:
        """The drive's full force over the mass."""
        return self.max_drive_force_n / self.vehicle.mass_kg


_SECTIONS = {
    "vehicle": Vehicle,
    "steering": Steering,
    "drive": Drive,
    "tyre": Tyre,
    "resistance": Resistance,
    "sim": Sim,
    "encoder": Encoder,
    "sensors": Sensors,
    "track": TrackScale,
}


def available_profiles() -> list[str]:
    """The names of the shipped profiles."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


def resolve_profile_path(name_or_path: str | Path) -> Path:
    """A profile TOML path from a path or a shipped profile's name."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    candidate = PROFILE_DIR / f"{name_or_path}.toml"
    if not candidate.exists():
        raise ProfileError(
            f"unknown profile {str(name_or_path)!r}: use one of {', '.join(available_profiles())} "
            "or a path to a profile .toml file"
        )
    return candidate


def _section(cls, raw: dict, where: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ProfileError(f"{where}: unknown key(s) {', '.join(unknown)}; expected {', '.join(fields)}")
    missing = [n for n in fields if n not in raw]
    if missing:
        raise ProfileError(f"{where}: missing key(s) {', '.join(missing)}")
    values = {}
    for name, f in fields.items():
        v = raw[name]
        kind = f.type if isinstance(f.type, str) else f.type.__name__
        if kind == "bool":
            ok = isinstance(v, bool)
        elif kind == "int":
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif kind == "float":
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            v = float(v) if ok else v
        else:
            ok = isinstance(v, str)
        if not ok:
            raise ProfileError(f"{where}.{name}: expected {kind}, got {v!r}")
        values[name] = v
    return cls(**values)


def load_stereo(path: Path) -> StereoCalibration:
    """The stereo calibration (OpenCV YAML) at `path`."""
    import cv2

    if not path.exists():
        raise ProfileError(f"stereo calibration {path} not found")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise ProfileError(f"stereo calibration {path}: not an OpenCV FileStorage file")

        def mat(key: str, shape: tuple[int, int]) -> np.ndarray:
            m = fs.getNode(key).mat()
            if m is None or m.shape != shape or not np.all(np.isfinite(m)):
                raise ProfileError(f"stereo calibration {path}: {key} must be a finite {shape} matrix")
            return m.astype(np.float64)

        w = int(fs.getNode("image_width").real())
        h = int(fs.getNode("image_height").real())
        if w <= 0 or h <= 0:
            raise ProfileError(f"stereo calibration {path}: image_width/image_height missing or not positive")
        return StereoCalibration(
            image_size=(w, h),
            K1=mat("K1" if not fs.getNode("K1").empty() else "M1", (3, 3)),
            D1=mat("D1", (1, 5)),
            K2=mat("K2" if not fs.getNode("K2").empty() else "M2", (3, 3)),
            D2=mat("D2", (1, 5)),
            R=mat("R", (3, 3)),
            T=mat("T", (3, 1)).ravel(),
            mount_xyz_m=mat("mount_xyz_m", (3, 1)).ravel(),
            mount_pitch_rad=float(fs.getNode("mount_pitch_rad").real()),
        )
    finally:
        fs.release()


def load_profile(name_or_path: str | Path) -> Profile:
    """Load a shipped profile by name (`ads-dv`, `rc-1-10`) or any profile file by path."""
    path = resolve_profile_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ProfileError(f"profile {path} not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ProfileError(f"profile {path}: cannot parse TOML ({e})") from None
    where = str(path)
    for key in ("name", "description"):
        if not isinstance(raw.get(key), str):
            raise ProfileError(f"{where}: missing string key {key!r}")
    unknown = sorted(set(raw) - set(_SECTIONS) - {"name", "description"})
    if unknown:
        raise ProfileError(f"{where}: unknown section(s) {', '.join(unknown)}")
    sections = {}
    for key, cls in _SECTIONS.items():
        if not isinstance(raw.get(key), dict):
            raise ProfileError(f"{where}: missing section [{key}]")
        sections[key] = _section(cls, raw[key], f"{where} [{key}]")
    v = sections["vehicle"]
    if not 0.0 < v.cg_to_front_m < v.wheelbase_m:
        raise ProfileError(f"{where} [vehicle]: cg_to_front_m must lie inside the wheelbase")
    if sections["sim"].substeps < 1 or sections["sim"].dt_s <= 0:
        raise ProfileError(f"{where} [sim]: dt_s must be > 0 and substeps >= 1")
    stereo = load_stereo(path.parent / sections["sensors"].stereo_calibration)
    return Profile(name=raw["name"], description=raw["description"], stereo=stereo, path=path, **sections)
