"""Race control: laps, timing, off-track, cone hits, DNF and the seed's checkpoints, for N cars.

- Progress is the car's arc length along the centreline, unwrapped; s = 0 is the start/finish
  line (through the orange cones, else the start pose). Timing starts when a car first crosses the
  line (at once if it starts on or past it); each further crossing completes a lap.
- Off-track: any wheel's contact point outside the drivable area between the boundaries (FS
  rules call a car off course only when all four wheels are out; one is stricter).
  `off_track` counts excursions (on -> off transitions); `off_track_s` the time spent off.
- Cone hits: a cone inside the footprint grown by the cone radius; each cone counts once, and each
  hit adds 2 s to the lap it happened in (FS rules, "DOO").
- DNF: the car leaves the track entirely (its centre outside the drivable area for longer than
  `dnf_off_s`), stops making progress for `stall_s`, drives the wrong way, or runs out of time.
- Checkpoints (the seed's reward): claimed once, in any order, when the car's centre passes
  within one cone spacing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from hil.track import Track

CONE_PENALTY_S = 2.0


@dataclass
class CarRace:
    """Per-car race state as arrays (N,) (lists for variable-length records)."""

    progress: np.ndarray
    s_prev: np.ndarray
    timing: np.ndarray  # bool: lap timer running
    lap_start_t: np.ndarray
    laps: np.ndarray
    lap_times: list = field(default_factory=list)
    lap_penalties: list = field(default_factory=list)
    off: np.ndarray = None
    off_track: np.ndarray = None
    off_track_s: np.ndarray = None
    centre_off_s: np.ndarray = None
    cones_hit: np.ndarray = None
    lap_cones: np.ndarray = None
    best_progress: np.ndarray = None
    best_progress_t: np.ndarray = None
    dnf: np.ndarray = None
    dnf_reason: list = field(default_factory=list)
    finished: np.ndarray = None


class RaceControl:
    def __init__(self, track: Track, n: int, laps: int, car_size_m: tuple[float, float],
                 wheel_pos_m: np.ndarray, cone_radius_m: float,
                 max_time_s: float | None = None, stall_s: float = 10.0, dnf_off_s: float = 1.0):
        self.track = track
        self.g = track.geometry()
        self.n, self.target_laps = n, laps
        self.car_size = car_size_m  # (length, width) of the body, for cone hits
        self.wheel_pos = np.asarray(wheel_pos_m, float)  # (4, 2) wheel centres in the car frame
        self.cone_r = cone_radius_m
        self.ring = shapely.LinearRing(self.g.centreline)
        self.L = self.g.length_m
        self.stall_s, self.dnf_off_s = stall_s, dnf_off_s
        self.max_time_s = max_time_s
        self.cones = np.vstack([track.blue, track.yellow, track.orange])
        self.hit_by = np.full((n, len(self.cones)), False)
        cp = track.checkpoint_positions()
        self.checkpoints = cp
        spacing = float(np.median(np.linalg.norm(np.diff(track.blue[self.g.blue_order], axis=0), axis=1)))
        self.cp_radius = max(spacing, 0.5 * float(np.median(self.g.width)))
        self.claimed = np.zeros((n, len(cp)), bool)
        self.t = 0.0
        self.race: CarRace | None = None

    def _s(self, x, y):
        return shapely.line_locate_point(self.ring, shapely.points(np.column_stack([x, y])))

    def reset(self, x: np.ndarray, y: np.ndarray, t: float = 0.0) -> None:
        n = self.n
        s0 = self._s(x, y)
        p0 = (s0 + self.L / 2) % self.L - self.L / 2  # behind the line is negative
        z = lambda dt=float: np.zeros(n, dt)  # noqa: E731
        self.race = CarRace(
            progress=p0.copy(), s_prev=s0, timing=p0 >= 0.0, lap_start_t=np.full(n, t), laps=z(int),
            lap_times=[[] for _ in range(n)], lap_penalties=[[] for _ in range(n)], off=z(bool),
            off_track=z(int), off_track_s=z(), centre_off_s=z(), cones_hit=z(int), lap_cones=z(int),
            best_progress=p0.copy(), best_progress_t=np.full(n, t), dnf=z(bool),
            dnf_reason=[None] * n, finished=z(bool),
        )
        self.hit_by[:] = False
        self.claimed[:] = False
        self.t = t

    def update(self, t: float, state) -> dict:
        """Account one step at time t for every car. Returns this step's events as arrays."""
        r = self.race
        dt = t - self.t
        self.t = t
        active = ~(r.dnf | r.finished)
        s = self._s(state.x, state.y)
        ds = (s - r.s_prev + self.L / 2) % self.L - self.L / 2
        r.s_prev = s
        old = r.progress.copy()
        r.progress = np.where(active, r.progress + ds, r.progress)
        # start of timing: first crossing of the line from behind
        start = active & ~r.timing & (old < 0.0) & (r.progress >= 0.0)
        r.timing |= start
        r.lap_start_t = np.where(start, t, r.lap_start_t)
        # lap completed when progress passes the next multiple of the lap length
        lap_done = active & r.timing & (np.floor(r.progress / self.L) > np.floor(old / self.L)) & (r.progress > 0) & ~start
        for i in np.flatnonzero(lap_done):
            r.lap_times[i].append(t - r.lap_start_t[i])
            r.lap_penalties[i].append(CONE_PENALTY_S * r.lap_cones[i])
            r.lap_cones[i] = 0
            r.lap_start_t[i] = t
            r.laps[i] += 1
        r.finished |= r.laps >= self.target_laps
        # off-track: any wheel outside the drivable area
        c, sn = np.cos(state.yaw)[:, None], np.sin(state.yaw)[:, None]
        wx = state.x[:, None] + self.wheel_pos[None, :, 0] * c - self.wheel_pos[None, :, 1] * sn
        wy = state.y[:, None] + self.wheel_pos[None, :, 0] * sn + self.wheel_pos[None, :, 1] * c
        inside = shapely.contains_xy(self.g.area, wx, wy)
        off = active & ~inside.all(axis=1)
        new_off = off & ~r.off
        r.off_track += new_off
        r.off_track_s += np.where(off, dt, 0.0)
        r.off = off
        centre_in = shapely.contains_xy(self.g.area, state.x, state.y)
        r.centre_off_s = np.where(active & ~centre_in, r.centre_off_s + dt, 0.0)
        # cone hits
        hits = self._cone_hits(state) & active[:, None] & ~self.hit_by
        self.hit_by |= hits
        n_hits = hits.sum(axis=1)
        r.cones_hit += n_hits
        r.lap_cones += n_hits
        # checkpoints
        d2 = (self.checkpoints[None, :, 0] - state.x[:, None]) ** 2 + (self.checkpoints[None, :, 1] - state.y[:, None]) ** 2
        new_cp = (d2 < self.cp_radius**2) & ~self.claimed & active[:, None]
        self.claimed |= new_cp
        # DNF
        better = r.progress > r.best_progress + 0.5
        r.best_progress = np.where(better, r.progress, r.best_progress)
        r.best_progress_t = np.where(better, t, r.best_progress_t)
        reasons = {
            "left the track": r.centre_off_s > self.dnf_off_s,
            "no progress": (t - r.best_progress_t) > self.stall_s,
            "wrong way": r.progress < r.best_progress - 0.25 * self.L,
        }
        if self.max_time_s is not None:
            reasons["time limit"] = np.full(self.n, t > self.max_time_s)
        for why, mask in reasons.items():
            for i in np.flatnonzero(mask & active & ~r.dnf):
                r.dnf[i] = True
                r.dnf_reason[i] = why
        return {"lap_done": lap_done, "new_off_track": new_off, "cone_hits": n_hits, "checkpoints": new_cp}

    def _cone_hits(self, state) -> np.ndarray:
        half_l = self.car_size[0] / 2.0 + self.cone_r
        half_w = self.car_size[1] / 2.0 + self.cone_r
        dx = self.cones[None, :, 0] - state.x[:, None]
        dy = self.cones[None, :, 1] - state.y[:, None]
        c, s = np.cos(state.yaw)[:, None], np.sin(state.yaw)[:, None]
        lx = dx * c + dy * s
        ly = -dx * s + dy * c
        return (np.abs(lx) <= half_l) & (np.abs(ly) <= half_w)

    def result(self, i: int = 0) -> dict:
        r = self.race
        return {
            "laps_completed": int(r.laps[i]),
            "lap_times_s": [round(v, 3) for v in r.lap_times[i]],
            "lap_penalties_s": [round(v, 1) for v in r.lap_penalties[i]],
            "off_track": int(r.off_track[i]),
            "off_track_s": round(float(r.off_track_s[i]), 3),
            "cones_hit": int(r.cones_hit[i]),
            "checkpoints_claimed": int(self.claimed[i].sum()),
            "checkpoints_total": int(self.claimed.shape[1]),
            "dnf": bool(r.dnf[i]),
            "dnf_reason": r.dnf_reason[i],
            "finished": bool(r.finished[i]),
        }
