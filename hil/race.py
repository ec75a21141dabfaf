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

`RaceControl.update` runs in a numba-compiled per-car kernel (`_update_kernel`: the nearest point
of the centreline by a scan of its segments, point-in-area by crossings of the area's rings);
`RaceControl(..., backend="numpy")` runs the same accounting vectorised in numpy and shapely (the
fallback without numba, and the reference the kernel is tested against). For one car the numpy
path's cost is call overhead, not arithmetic: the kernel is one call per step.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import shapely

from hil.track import Track

try:  # numba compiles the per-car kernel; without it the numpy path runs
    import numba
except ImportError:  # pragma: no cover - numba is part of the hil extra
    numba = None

CONE_PENALTY_S = 2.0
DNF_REASONS = ("left the track", "no progress", "wrong way", "time limit")  # kernel codes 1..4, in this order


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
    """The race's judge: laps, lap times, cones hit, off track and DNFs from the true state."""

    def __init__(self, track: Track, n: int, laps: int, car_size_m: tuple[float, float],
                 wheel_pos_m: np.ndarray, cone_radius_m: float,
                 max_time_s: float | None = None, stall_s: float = 10.0, dnf_off_s: float = 1.0,
                 backend: str = "auto"):
        if backend == "auto":
            # with NUMBA_DISABLE_JIT the kernel would run as plain Python loops: numpy is faster
            backend = "numba" if numba is not None and not numba.config.DISABLE_JIT else "numpy"
        if backend not in ("numba", "numpy"):
            raise ValueError(f"unknown backend {backend!r}: use numba or numpy")
        self.backend = backend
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
        if backend == "numba":
            # the ring's segments (closed) with their start arc lengths, the area's ring edges
            ring = np.asarray(self.ring.coords, float)
            a, b = ring[:-1], ring[1:]
            seg_len = np.linalg.norm(b - a, axis=1)
            self._seg = np.ascontiguousarray(np.column_stack([a, b - a, np.concatenate([[0.0], np.cumsum(seg_len)[:-1]]),
                                                              seg_len]))
            polys = getattr(self.g.area, "geoms", [self.g.area])
            edges = []
            for poly in polys:
                for r in [poly.exterior, *poly.interiors]:
                    c = np.asarray(r.coords, float)
                    edges.append(np.column_stack([c[:-1], c[1:]]))
            self._edges = np.ascontiguousarray(np.vstack(edges))
            self.checkpoints = np.ascontiguousarray(self.checkpoints, float).reshape(-1, 2)
            self.cones = np.ascontiguousarray(self.cones, float)
            _warm_up()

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
        if self.backend == "numba":
            return self._update_numba(t, state)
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

    def _update_numba(self, t: float, state) -> dict:
        r = self.race
        dt = t - self.t
        self.t = t
        n = self.n
        lap_done, new_off = np.zeros(n, bool), np.zeros(n, bool)
        lap_time, lap_pen = np.zeros(n), np.zeros(n)
        n_hits, dnf_code = np.zeros(n, np.int64), np.zeros(n, np.int64)
        new_cp = np.zeros(self.claimed.shape, bool)
        lim = math.inf if self.max_time_s is None else float(self.max_time_s)
        events = _update_numba(
            float(t), float(dt), _contiguous(state.x), _contiguous(state.y), _contiguous(state.yaw), self._seg,
            float(self.L), self._edges, self.wheel_pos,
            self.cones, self.car_size[0] / 2.0 + self.cone_r, self.car_size[1] / 2.0 + self.cone_r,
            self.checkpoints, float(self.cp_radius) ** 2, float(self.stall_s), float(self.dnf_off_s), lim,
            int(self.target_laps), CONE_PENALTY_S,
            r.progress, r.s_prev, r.timing, r.lap_start_t, r.laps, r.off, r.off_track, r.off_track_s,
            r.centre_off_s, r.cones_hit, r.lap_cones, r.best_progress, r.best_progress_t, r.dnf, r.finished,
            self.hit_by, self.claimed, lap_done, lap_time, lap_pen, new_off, n_hits, new_cp, dnf_code)
        if events:
            for i in np.flatnonzero(lap_done):
                r.lap_times[i].append(float(lap_time[i]))
                r.lap_penalties[i].append(float(lap_pen[i]))
            for i in np.flatnonzero(dnf_code):
                r.dnf_reason[i] = DNF_REASONS[dnf_code[i] - 1]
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


def _locate(px, py, seg):  # pragma: no cover - compiled
    """Arc length of the point of the ring nearest to (px, py): the first segment at least distance."""
    best, s = np.inf, 0.0
    for k in range(seg.shape[0]):
        ax, ay, dx, dy, s0, ln = seg[k, 0], seg[k, 1], seg[k, 2], seg[k, 3], seg[k, 4], seg[k, 5]
        ll = dx * dx + dy * dy
        u = ((px - ax) * dx + (py - ay) * dy) / ll if ll > 0.0 else 0.0
        u = min(max(u, 0.0), 1.0)
        ex, ey = ax + u * dx - px, ay + u * dy - py
        d2 = ex * ex + ey * ey
        if d2 < best:
            best, s = d2, s0 + u * ln
    return s


def _inside(px, py, edges):  # pragma: no cover - compiled
    """Even-odd crossing test over every ring of the area (exterior and holes)."""
    c = False
    for k in range(edges.shape[0]):
        x1, y1, x2, y2 = edges[k, 0], edges[k, 1], edges[k, 2], edges[k, 3]
        if (y1 > py) != (y2 > py) and px < (x2 - x1) * (py - y1) / (y2 - y1) + x1:
            c = not c
    return c


def _update_kernel(t, dt, x, y, yaw, seg, L, edges, wheel_pos, cones, half_l, half_w, cps, cp_r2, stall_s,
                   dnf_off_s, max_time, target_laps, cone_pen, progress, s_prev, timing, lap_start_t, laps, off,
                   off_track, off_track_s, centre_off_s, cones_hit, lap_cones, best_progress, best_progress_t,
                   dnf, finished, hit_by, claimed, lap_done, lap_time, lap_pen, new_off, n_hits, new_cp,
                   dnf_code):  # pragma: no cover - compiled
    """`RaceControl.update`'s accounting per car, in place, in the numpy path's order. Returns how
    many cars completed a lap or were given a DNF (the caller's bookkeeping runs only then)."""
    events = 0
    for i in range(x.shape[0]):
        active = not (dnf[i] or finished[i])
        s = _locate(x[i], y[i], seg)
        ds = (s - s_prev[i] + L / 2) % L - L / 2
        s_prev[i] = s
        old = progress[i]
        if active:
            progress[i] = progress[i] + ds
        start = active and not timing[i] and old < 0.0 and progress[i] >= 0.0
        if start:
            timing[i] = True
            lap_start_t[i] = t
        if active and timing[i] and math.floor(progress[i] / L) > math.floor(old / L) and progress[i] > 0 and not start:
            lap_done[i] = True
            lap_time[i] = t - lap_start_t[i]
            lap_pen[i] = cone_pen * lap_cones[i]
            lap_cones[i] = 0
            lap_start_t[i] = t
            laps[i] += 1
        if laps[i] >= target_laps:
            finished[i] = True
        c, sn = math.cos(yaw[i]), math.sin(yaw[i])
        all_in = True
        for w in range(wheel_pos.shape[0]):
            wx = x[i] + wheel_pos[w, 0] * c - wheel_pos[w, 1] * sn
            wy = y[i] + wheel_pos[w, 0] * sn + wheel_pos[w, 1] * c
            if not _inside(wx, wy, edges):
                all_in = False
                break
        o = active and not all_in
        new_off[i] = o and not off[i]
        if new_off[i]:
            off_track[i] += 1
        if o:
            off_track_s[i] += dt
        off[i] = o
        if active and not _inside(x[i], y[i], edges):
            centre_off_s[i] += dt
        else:
            centre_off_s[i] = 0.0
        nh = 0
        if active:
            for k in range(cones.shape[0]):
                if hit_by[i, k]:
                    continue
                dx, dy = cones[k, 0] - x[i], cones[k, 1] - y[i]
                if abs(dx * c + dy * sn) <= half_l and abs(-dx * sn + dy * c) <= half_w:
                    hit_by[i, k] = True
                    nh += 1
            for k in range(cps.shape[0]):
                dx, dy = cps[k, 0] - x[i], cps[k, 1] - y[i]
                if dx * dx + dy * dy < cp_r2 and not claimed[i, k]:
                    claimed[i, k] = True
                    new_cp[i, k] = True
        n_hits[i] = nh
        cones_hit[i] += nh
        lap_cones[i] += nh
        if progress[i] > best_progress[i] + 0.5:
            best_progress[i] = progress[i]
            best_progress_t[i] = t
        if active and not dnf[i]:
            code = 0
            if centre_off_s[i] > dnf_off_s:
                code = 1
            elif (t - best_progress_t[i]) > stall_s:
                code = 2
            elif progress[i] < best_progress[i] - 0.25 * L:
                code = 3
            elif t > max_time:
                code = 4
            if code:
                dnf[i] = True
                dnf_code[i] = code
        events += lap_done[i] or dnf_code[i] != 0
    return events


if numba is not None:
    _locate = numba.njit(cache=True)(_locate)
    _inside = numba.njit(cache=True)(_inside)
    _update_numba = numba.njit(cache=True)(_update_kernel)
else:  # pragma: no cover
    _update_numba = None


def _contiguous(a: np.ndarray) -> np.ndarray:
    """`a` itself when it is already a contiguous float64 array (the vehicle model's state), else a copy that is."""
    return a if type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous else np.ascontiguousarray(a, float)


@functools.cache  # once per process
def _warm_up() -> None:
    """Load the compiled kernel (from numba's cache, or compile it) with the argument types of a
    real call (`reset`'s arrays), so a run's first step does not pay for it."""
    if _update_numba is None:
        return
    f, b, i = (lambda k: np.zeros(k)), (lambda *k: np.zeros(k, bool)), (lambda k: np.zeros(k, np.int64))
    sq = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 1.0, 1.0], [1.0, 1.0, 0.0, 0.0]])
    seg = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 1.0]])
    _update_numba(0.01, 0.01, f(1), f(1), f(1), seg, 1.0, sq, np.zeros((4, 2)), np.zeros((1, 2)), 0.1, 0.1,
                  np.zeros((1, 2)), 1.0, 10.0, 1.0, math.inf, 1, CONE_PENALTY_S, f(1), f(1), b(1), f(1), i(1), b(1),
                  i(1), f(1), f(1), i(1), i(1), f(1), f(1), b(1), b(1), b(1, 1), b(1, 1), b(1), f(1), f(1), b(1),
                  i(1), b(1, 1), i(1))


def outcome(res: dict, laps_target: int, final_speed_mps: float, protocol: bool = True) -> dict:
    """The mission's verdict from a drive's result: `completed` only when the car did all its laps,
    never left the track (an excursion counts), and (over the protocol) reached AS_FINISHED; else a
    DNF with the first reason that applies. Adds `dnf`, `dnf_reason`, `completed`, `final_speed_mps`."""
    laps = int(res.get("laps_completed", 0))
    state = res.get("final_state")
    reason = res.get("dnf_reason")
    if reason is None:
        if protocol and state != "AS_FINISHED":
            cause = next((s for _, s in reversed(res.get("state_log", [])) if str(s).startswith(str(state))), state)
            reason = f"stopped in {cause}"
        elif laps < laps_target:
            reason = f"{laps} of {laps_target} laps"
        elif res.get("off_track", 0):
            reason = f"off the track {res['off_track']} time(s)"
    return {**res, "dnf": reason is not None, "dnf_reason": reason, "completed": reason is None,
            "final_speed_mps": round(float(final_speed_mps), 3)}
