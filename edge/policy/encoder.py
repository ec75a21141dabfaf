"""Observation encoders: the SLAM map and the car's motion as the Q-network's input.

Versioned; the id and version travel in the ONNX metadata (`encoder`, e.g. `boundary/4`) and the
car refuses a model trained on another encoding. Both take the same inputs: the SLAM pose, the
most likely particle's map (positions, colours, sighting counts), speed, yaw rate and the measured
steering angle, and the profile (for scale and limits). What each kept version carries is one
record (`BOUNDARY_VERSIONS`); retired versions and why: docs/decisions/006-kept-versions.md.

- `boundary/4`: the left (blue) and right (yellow) track boundaries ahead, each ordered from the
  car and resampled to K points at a fixed spacing, in the car frame, divided by the horizon; then
  speed / v_max, yaw rate / 2 rad/s, steer / steer_max; then the car's planner's suggestion: the
  steering angle and the speed that pure pursuit on the same SLAM map (edge/planning/map_pursuit.py,
  at the envelope's lateral budget `HINT_AGGRESSIVENESS`) would ask for now, as steer / steer_max
  and v_ref / v_max. Shape (4K + 5,), float32. Each side is ordered on its own cones
  (`order_boundary`): from the one nearest the car (one just behind it allowed), then cone to cone,
  each step at most ~1.2 rad off the last, so the inner boundary of a hairpin stays one boundary;
  orange cones (a start/finish line) may continue either side's chain. A side mapped for fewer
  than K points repeats its last one. The runner computes the hint (`hint=(steer_rad, v_ref_mps)`,
  edge/planning/envelope.py `SpeedEnvelope.plan`) and passes it in; the encoder keeps no state.
- `bitmap/1` (the seed's input, at a size a small network can use): an egocentric raster, the car
  at the bottom centre facing up, 0.5 m cells at full scale; blue cones 1, yellow 2, car 3.
  Shape (1, H, W), float32.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from edge.planning.polyline import to_car_frame
from edge.sensors.detections import COLOUR_CODE

BLUE, YELLOW, ORANGE = COLOUR_CODE["blue"], COLOUR_CODE["yellow"], COLOUR_CODE["orange"]


def _resample(path: np.ndarray, k: int, ds: float) -> np.ndarray:
    if len(path) == 0:
        return np.zeros((k, 2))
    if len(path) == 1:
        return np.repeat(path, k, axis=0)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(np.arange(k) * ds, cum[-1])
    return np.column_stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])


def order_boundary(pts: np.ndarray, scale: float, max_turn_rad: float = 1.2, n_own: int | None = None) -> np.ndarray:
    """One side's cones (car frame) ordered along the boundary, starting near the car. With
    `n_own`, only `pts[:n_own]` are the side's own cones (the chain starts from one of them) and the
    rest (orange) may continue it."""
    n_own = len(pts) if n_own is None else n_own
    if n_own == 0:
        return pts[:0]
    step_max = 6.0 * scale
    # the first: the nearest, with cones behind the car counted farther than they are
    own = pts[:n_own]
    k0 = int(np.argmin(np.hypot(own[:, 0], own[:, 1]) + 3.0 * np.maximum(-own[:, 0], 0.0)))
    path = [pts[k0]]
    used = np.zeros(len(pts), bool)
    used[k0] = True
    heading = np.array([1.0, 0.0])  # the first step is judged against the car's heading
    first = True
    while len(path) < 200:
        cur = path[-1]
        d = pts - cur
        dist = np.hypot(d[:, 0], d[:, 1])
        cosang = (d @ heading) / np.maximum(dist, 1e-9)
        lim = math.cos(1.6 if first else max_turn_rad)
        ok = ~used & (dist < step_max) & (dist > 1e-6) & (cosang > lim)
        if not ok.any():
            break
        k = int(np.argmin(np.where(ok, dist * (2.0 - cosang), np.inf)))
        new_heading = d[k] / dist[k]
        used |= ~used & (dist < dist[k]) & (((pts - pts[k]) @ new_heading) < 0)  # passed by
        used[k] = True
        heading, first = new_heading, False
        path.append(pts[k])
    return np.array(path)


@dataclass(frozen=True)
class BoundaryVersion:
    """What one version of the boundary encoding carries."""
    orange_continues: bool  # orange cones may continue either side's chain (start/finish lines)
    planner_hint: bool  # the car's planner's steering and speed as two more inputs


BOUNDARY_VERSIONS = {4: BoundaryVersion(orange_continues=True, planner_hint=True)}  # the versions this build encodes


@dataclass(frozen=True)
class BoundaryEncoder:
    """The boundary encoding (module docstring): the mapped boundaries ahead, motion and the planner's hint."""
    scale: float
    v_max: float
    steer_max: float
    k: int = 8
    spacing_m: float = 2.5  # at full scale
    horizon_m: float = 20.0  # at full scale
    min_seen: int = 2
    id: str = "boundary"
    version: int = 4

    @property
    def features(self) -> BoundaryVersion:
        """What this version carries (BOUNDARY_VERSIONS)."""
        return BOUNDARY_VERSIONS[self.version]

    @classmethod
    def for_profile(cls, profile, **kw) -> "BoundaryEncoder":
        """The encoder at a profile's scale and limits."""
        return cls(scale=profile.track.scale, v_max=profile.max_speed_mps, steer_max=profile.steering.max_rad, **kw)

    @property
    def name(self) -> str:
        """`id/version`, as the metadata names it."""
        return f"{self.id}/{self.version}"

    @property
    def shape(self) -> tuple[int, ...]:
        """The observation's shape, (4K + 5,) with the hint."""
        return (4 * self.k + (5 if self.needs_hint else 3),)

    @property
    def needs_hint(self) -> bool:
        """The encoding carries the planner's suggestion: the runner must pass `hint`."""
        return self.features.planner_hint

    def encode(self, pose, xy, colour, seen, speed_mps: float, yaw_rate_radps: float, steer_rad: float,
               hint: tuple[float, float] | None = None) -> np.ndarray:
        """The observation of the map from the pose, with the car's motion (and the planner's hint)."""
        h = self.horizon_m * self.scale
        local = to_car_frame(pose, xy)
        colour = np.asarray(colour)
        keep = (np.linalg.norm(local, axis=1) < 1.5 * h) & (local[:, 0] > -2.0 * self.scale)
        if seen is not None:
            keep &= np.asarray(seen) >= self.min_seen
        out = []
        w = 1.5 * self.scale
        orange = local[keep & (colour == ORANGE)] if self.features.orange_continues else local[:0]
        for code, default in ((BLUE, (0.0, w)), (YELLOW, (0.0, -w))):
            pts = local[keep & (colour == code)]
            side = order_boundary(np.vstack([pts, orange]), self.scale, n_own=len(pts)) if len(pts) \
                else np.array([default], float)
            out.append(_resample(side, self.k, self.spacing_m * self.scale) / h)
        parts = [out[0].ravel(), out[1].ravel(), [speed_mps / self.v_max, yaw_rate_radps / 2.0, steer_rad / self.steer_max]]
        if self.needs_hint:
            if hint is None:
                raise ValueError(f"encoder {self.name} needs the planner's hint (steer_rad, v_ref_mps)")
            steer_h, v_h = float(hint[0]), float(hint[1])
            if not (math.isfinite(steer_h) and math.isfinite(v_h)):
                steer_h, v_h = 0.0, 0.0  # no usable suggestion: say "straight, stop", the planner's own fallback
            parts.append([min(max(steer_h / self.steer_max, -1.0), 1.0), min(max(v_h / self.v_max, 0.0), 1.0)])
        v = np.concatenate(parts)
        return np.clip(v, -5.0, 5.0).astype(np.float32)


@dataclass(frozen=True)
class BitmapEncoder:
    """The bitmap encoding: an egocentric raster of the mapped cones (the seed's input)."""
    scale: float
    height: int = 48
    width: int = 48
    cell_m: float = 0.5  # at full scale
    car_row: int = 40  # the car's row (0 at the top)
    min_seen: int = 2
    id: str = "bitmap"
    version: int = 1

    @classmethod
    def for_profile(cls, profile, **kw) -> "BitmapEncoder":
        """The encoder at a profile's scale."""
        return cls(scale=profile.track.scale, **kw)

    @property
    def name(self) -> str:
        """`id/version`, as the metadata names it."""
        return f"{self.id}/{self.version}"

    @property
    def shape(self) -> tuple[int, ...]:
        """The raster's shape, (1, H, W)."""
        return (1, self.height, self.width)

    needs_hint = False

    def encode(self, pose, xy, colour, seen, speed_mps: float = 0.0, yaw_rate_radps: float = 0.0,
               steer_rad: float = 0.0, hint=None) -> np.ndarray:
        """The raster of the map around the pose (the motion inputs are not part of it)."""
        img = np.zeros(self.shape, np.float32)
        local = to_car_frame(pose, xy)
        colour = np.asarray(colour)
        cell = self.cell_m * self.scale
        rows = (self.car_row - np.floor(local[:, 0] / cell)).astype(int)
        cols = (self.width // 2 - np.floor(local[:, 1] / cell)).astype(int)
        ok = (rows >= 0) & (rows < self.height) & (cols >= 0) & (cols < self.width) & np.isin(colour, (BLUE, YELLOW))
        if seen is not None:
            ok &= np.asarray(seen) >= self.min_seen
        img[0, rows[ok], cols[ok]] = np.where(colour[ok] == BLUE, 1.0, 2.0)
        img[0, self.car_row, self.width // 2] = 3.0
        return img


ENCODERS = {"boundary": BoundaryEncoder, "bitmap": BitmapEncoder}
VERSIONS = {"boundary": tuple(BOUNDARY_VERSIONS), "bitmap": (1,)}  # the versions this build can encode
DEFAULT_VERSION = {"boundary": 4, "bitmap": 1}  # what a bare `boundary` or `bitmap` means


def make_encoder(name: str, profile):
    """`boundary` / `boundary/4` or `bitmap` / `bitmap/1` for this profile; a retired or unknown
    version is refused, naming the ones this build has."""
    from edge.errors import ConeracerError

    ident, _, ver = name.partition("/")
    if ident not in ENCODERS:
        raise ConeracerError(f"unknown observation encoder {name!r}: use one of {', '.join(ENCODERS)}")
    have = VERSIONS[ident]
    if ver and (not ver.isdigit() or int(ver) not in have):
        raise ConeracerError(f"encoder {name}: this build has {', '.join(f'{ident}/{v}' for v in have)}")
    version = int(ver) if ver else DEFAULT_VERSION[ident]
    enc = ENCODERS[ident].for_profile(profile)
    return enc if version == enc.version else dataclasses.replace(enc, version=version)
