"""Lap counting on the car, from the SLAM pose: crossings of the start/finish line.

The line is where FS puts it: through the big orange cones when the map holds them near the
start (their mean, perpendicular to the start heading), else through the start pose. A car that
starts behind the line starts timing when it first crosses it; each further forward crossing,
at least `min_lap_m` of travel after the last one, completes a lap.
"""

from __future__ import annotations

import math

import numpy as np


class LapCounter:
    """Laps from the SLAM pose crossing the start line, in the start's direction."""

    def __init__(self, start_pose: np.ndarray, scale: float):
        self.start = np.asarray(start_pose, float)[:3].copy()
        self.dir = np.array([math.cos(self.start[2]), math.sin(self.start[2])])
        self.point = self.start[:2].copy()
        self.scale = scale
        self.min_lap_m = 30.0 * scale
        self.lateral_m = 6.0 * scale
        self.crossings = 0
        self.started_behind: bool | None = None
        self.prev_s: float | None = None
        self.travel = 0.0
        self.travel_at_crossing = 0.0
        self.prev_xy: np.ndarray | None = None
        self.lap_times: list[float] = []
        self.timing_t: float | None = None
        self.locked = False

    def place_line(self, orange_xy: np.ndarray) -> None:
        """Before the car moves: put the line through the orange cones near the start, if mapped."""
        if self.locked or len(orange_xy) < 2:
            return
        d = np.linalg.norm(orange_xy - self.start[:2], axis=1)
        near = orange_xy[d < 15.0 * self.scale]
        if len(near) >= 2:
            self.point = near.mean(axis=0)

    @property
    def laps(self) -> int:
        """Laps completed (a start behind the line does not count its first crossing)."""
        return max(self.crossings - (1 if self.started_behind else 0), 0)

    def update(self, t: float, xy: np.ndarray) -> bool:
        """Feed the pose; True when a lap has just been completed."""
        xy = np.asarray(xy, float)[:2]
        rel = xy - self.point
        s = float(rel @ self.dir)
        lat = abs(float(rel[0] * self.dir[1] - rel[1] * self.dir[0]))
        if self.started_behind is None:
            self.locked = True
            self.started_behind = s < -0.3 * self.scale
            if not self.started_behind:
                self.timing_t = t
        if self.prev_xy is not None:
            self.travel += float(np.linalg.norm(xy - self.prev_xy))
        self.prev_xy = xy
        done = False
        # the first crossing of a car that started behind the line only starts the timing
        need = self.min_lap_m if self.crossings or not self.started_behind else 0.0
        if (self.prev_s is not None and self.prev_s < 0.0 <= s and lat < self.lateral_m
                and self.travel - self.travel_at_crossing > need):
            self.crossings += 1
            self.travel_at_crossing = self.travel
            if self.timing_t is not None and (self.crossings > 1 or not self.started_behind):
                self.lap_times.append(round(t - self.timing_t, 3))
                done = True
            self.timing_t = t
        self.prev_s = s
        return done
