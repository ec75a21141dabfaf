"""Stereo front end: detection pixel pairs -> cone observations in the car frame, with covariance.

Each detection's left/right pixel pair is triangulated with OpenCV (`cv2.triangulatePoints`) from
the profile's calibration into the left camera frame, moved into the car frame (x forward, y
left), and reduced to the ground plane. Its 2x2 covariance comes from the pixel noise pushed
through the triangulation (a numerical Jacobian over the four pixel coordinates), so depth error
grows with range squared as stereo geometry says it must.

Detections with non-positive disparity, behind the car, beyond the maximum range or with
non-finite numbers are dropped and counted (`StereoStats`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from edge.profile import Profile
from edge.sensors.detections import DetectionFrame


@dataclass
class StereoStats:
    """Counts of triangulated detections and of those dropped, by why."""
    triangulated: int = 0
    non_finite: int = 0
    bad_disparity: int = 0
    behind: int = 0
    too_far: int = 0

    def as_dict(self) -> dict:
        """As plain data (health)."""
        return dict(self.__dict__)


@dataclass
class Observations:
    """Cones seen in one frame, car frame, struct-of-arrays."""

    stamp_s: float
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2) metres
    cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))  # (K, 2, 2)
    colour: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # codes into edge.sensors.detections.COLOURS
    confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # the frame's row each came from

    def __len__(self) -> int:
        return len(self.xy)

    @property
    def range_bearing(self) -> np.ndarray:
        """The observations as (range, bearing) rows."""
        return np.column_stack([np.hypot(self.xy[:, 0], self.xy[:, 1]), np.arctan2(self.xy[:, 1], self.xy[:, 0])])


class StereoTriangulator:
    """Detections to car-frame cone positions with covariances (OpenCV triangulation on the calibration)."""

    def __init__(self, profile: Profile, pixel_sigma_px: float | None = None, max_range_m: float | None = None):
        cal = profile.stereo
        self.P1 = cal.K1 @ np.hstack([np.eye(3), np.zeros((3, 1))])
        self.P2 = cal.K2 @ np.hstack([cal.R, cal.T[:, None]])
        r_cl, t_cl = cal.car_to_left_camera()
        self.cam_to_car_r = r_cl.T
        self.cam_to_car_t = -r_cl.T @ t_cl
        self.sigma = profile.sensors.pixel_noise_px if pixel_sigma_px is None else pixel_sigma_px
        self.sigma = max(self.sigma, 0.05)  # never claim perfect pixels
        self.max_range = profile.sensors.max_range_m * 1.1 if max_range_m is None else max_range_m
        self.stats = StereoStats()

    def _car_xy(self, ul, vl, ur, vr) -> np.ndarray:
        X = cv2.triangulatePoints(self.P1, self.P2, np.vstack([ul, vl]).astype(np.float64),
                                  np.vstack([ur, vr]).astype(np.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            cam = (X[:3] / X[3]).T
        car = cam @ self.cam_to_car_r.T + self.cam_to_car_t
        return car[:, :2]

    def observe(self, frame: DetectionFrame) -> Observations:
        """The frame's cones in the car frame, with a covariance each; implausible ones dropped and counted."""
        n = len(frame)
        obs = Observations(stamp_s=frame.stamp_s)
        if n == 0:
            return obs
        uv = np.column_stack([frame.u_left, frame.v_left, frame.u_right, frame.v_right])
        finite = np.all(np.isfinite(uv), axis=1)
        self.stats.non_finite += int((~finite).sum())
        disp = uv[:, 0] - uv[:, 2]
        good_disp = finite & (disp > 0.0)
        self.stats.bad_disparity += int((finite & ~good_disp).sum())
        idx = np.flatnonzero(good_disp)
        if len(idx) == 0:
            return obs
        uv = uv[idx]
        xy = self._car_xy(*uv.T)
        ok = np.all(np.isfinite(xy), axis=1)
        self.stats.non_finite += int((~ok).sum())
        behind = ok & (xy[:, 0] <= 0.0)
        far = ok & ~behind & (np.hypot(xy[:, 0], xy[:, 1]) > self.max_range)
        self.stats.behind += int(behind.sum())
        self.stats.too_far += int(far.sum())
        keep = ok & ~behind & ~far
        if not keep.any():
            return obs
        uv, xy, idx = uv[keep], xy[keep], idx[keep]
        # covariance: J (2x4) of the ground-plane point w.r.t. the four pixels, Sigma = s^2 J J'
        h = 0.25
        jac = np.empty((len(uv), 2, 4))
        for k in range(4):
            d = np.zeros(4)
            d[k] = h
            jac[:, :, k] = (self._car_xy(*(uv + d).T) - self._car_xy(*(uv - d).T)) / (2 * h)
        cov = self.sigma**2 * np.einsum("nik,njk->nij", jac, jac)
        cov += np.eye(2) * 1e-6  # keep it positive definite for cones seen almost edge-on
        self.stats.triangulated += len(idx)
        obs.xy, obs.cov = xy, cov
        obs.colour = frame.colour[idx].astype(np.int8)
        obs.confidence = frame.confidence[idx]
        obs.index = idx
        return obs
