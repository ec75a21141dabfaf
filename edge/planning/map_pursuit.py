"""Pure pursuit on the SLAM map: the car's classical driver, the fallback and the policies' baseline.

From the map (blue landmarks on the left, yellow on the right, car-frame after transforming by the
SLAM pose) it builds a local centreline ahead of the car each decision:

1. Centre points: the midpoint of each blue cone and its nearest yellow one (and each yellow and
   its nearest blue) when they are a plausible track width apart; merged where they coincide.
   Where only one side is mapped, the cone shifted half a nominal width inwards stands in.
2. Ordering: a greedy chain from the rear axle, each step to the nearest unused centre point
   ahead within a step length and a turning angle, clear of the cones and not across the
   boundary (the segments joining neighbouring cones of one colour), turning further only at a
   square corner; the chain stops where the map does.
3. Pure pursuit on the chain at a speed-dependent lookahead; the speed asked for is the least of
   the curvature limit (lateral budget), the profile's cap, and the speed from which the car can
   still stop before the chain (the part of the track not yet mapped) ends, and the curvature the
   car is steering now (below).

Nothing here knows the track: it drives what SLAM has mapped, on any layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.planning.polyline import to_car_frame, to_map_frame
from edge.planning.pure_pursuit import PursuitParams, path_curvature
from edge.sensors.detections import COLOUR_CODE

BLUE, YELLOW = COLOUR_CODE["blue"], COLOUR_CODE["yellow"]
FULL_SIZE_WIDTH_M = 3.0  # nominal FS track width at scale 1
# The speed for the curvature the pursuit steering asks for now, tan(steer) / wheelbase, is at most
# sqrt(STEER_SPEED_SHARE x a_lat / kappa): mid-corner the path's own limit can come from the exit.
# Why 1.5 (the spins it stopped): docs/decisions/006-kept-versions.md.
STEER_SPEED_SHARE = 1.5
# A chain step may not cross the boundary: the segment from a cone to one of its two nearest cones of
# the same colour, at most BOUNDARY_GAP_WIDTHS track widths apart (real layouts space cones up to
# 10 m on a straight), that passes no cone of the other colour.
BOUNDARY_GAP_WIDTHS = 3.4
# At a square corner a step may turn up to SHARP_TURN_RAD, only where no ordinary step is left, from
# the chain's third point on (the car's own heading is not the track's), onto a cone pair whose own
# direction (yellow -> blue turned right) lies within SHARP_PAIR_ALIGN_RAD of the step, where the
# boundary segment nearest that pair runs within SHARP_EDGE_ALIGN_RAD of it (the boundary turns too).
SHARP_TURN_RAD = 0.5 * math.pi
SHARP_AFTER_STEPS = 2
SHARP_PAIR_ALIGN_RAD = 0.5
SHARP_EDGE_ALIGN_RAD = 0.35


@dataclass(frozen=True)
class MapPursuitParams:
    """Map pursuit's settings: the pursuit's, the planning horizon and the planner version's features."""
    pursuit: PursuitParams
    scale: float  # track scale of the profile (1.0 full size)
    horizon_m: float  # plan this far around the car
    min_seen: int = 2  # landmarks seen fewer times are not trusted yet
    stop_margin_m: float = 1.0  # keep this much chain in hand when braking for its end
    first_step_m: float | None = None  # the chain's first step may reach this far (the cameras' range)
    # the speed for the curvature the car is steering now: at most sqrt(share x a_lat / kappa_steer)
    # (0: no such limit). See STEER_SPEED_SHARE.
    steer_speed_share: float = STEER_SPEED_SHARE
    # the chain does not step across a boundary segment (False: map-pursuit/2). See BOUNDARY_GAP_WIDTHS.
    boundary_edges: bool = True
    # the most the chain turns in one step at a square corner (0: never past the usual 1 rad,
    # map-pursuit/2). See SHARP_TURN_RAD.
    sharp_turn_rad: float = SHARP_TURN_RAD

    @classmethod
    def for_profile(cls, profile, aggressiveness: float = 0.45, steer_speed_share: float = STEER_SPEED_SHARE,
                    boundary_edges: bool = True, sharp_turn_rad: float = SHARP_TURN_RAD) -> "MapPursuitParams":
        """The settings for a profile at a lateral budget `aggressiveness` (share of mu g)."""
        s = profile.track.scale
        return cls(pursuit=PursuitParams.for_profile(profile, aggressiveness), scale=s,
                   horizon_m=max(2.0 * profile.sensors.max_range_m, 25.0 * s), stop_margin_m=1.0 * s,
                   first_step_m=profile.sensors.max_range_m, steer_speed_share=steer_speed_share,
                   boundary_edges=boundary_edges, sharp_turn_rad=sharp_turn_rad)


def centre_points(xy: np.ndarray, colour: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Candidate centreline points from blue/yellow cones (car frame in, car frame out), each with
    the vector from its yellow cone to its blue one (which must point left of the direction of
    travel: that is what rejects a pair across two neighbouring lanes), zero for one-sided points."""
    blue, yellow = xy[colour == BLUE], xy[colour == YELLOW]
    w = FULL_SIZE_WIDTH_M * scale
    pts, lrs = [], []
    if len(blue) and len(yellow):
        d = np.linalg.norm(blue[:, None, :] - yellow[None, :, :], axis=-1)
        lo, hi = 0.4 * w, 2.8 * w
        jb = d.argmin(axis=1)
        db = d[np.arange(len(blue)), jb]
        keep = (db > lo) & (db < hi)
        pts.append(0.5 * (blue[keep] + yellow[jb[keep]]))
        lrs.append(blue[keep] - yellow[jb[keep]])
        jy = d.argmin(axis=0)
        dy = d[jy, np.arange(len(yellow))]
        keep = (dy > lo) & (dy < hi)
        pts.append(0.5 * (yellow[keep] + blue[jy[keep]]))
        lrs.append(blue[jy[keep]] - yellow[keep])
    if not pts or sum(len(p) for p in pts) < 2:
        # one side only: blue is on the left (+y in the car frame), yellow on the right
        if len(blue):
            pts.append(blue - [0.0, 0.5 * w])
            lrs.append(np.zeros_like(blue))
        if len(yellow):
            pts.append(yellow + [0.0, 0.5 * w])
            lrs.append(np.zeros_like(yellow))
    if not pts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    p, lr = np.concatenate(pts), np.concatenate(lrs)
    # merge near-duplicates (both pairings of the same two cones give the same midpoint)
    out = merge_near(p, 0.25 * w)
    return p[out], lr[out]


def merge_near(p: np.ndarray, radius: float) -> list[int]:
    """Greedy thinning in order of x: the indices of the points kept, each kept unless it lies within
    `radius` of one kept before it (NaN distances count as within). The pairwise test is one array
    operation; the greedy pass runs on bit masks of the points that would block each one."""
    far = np.linalg.norm(p[None, :, :] - p[:, None, :], axis=2) > radius  # [i, j]: p[j] is clear of p[i]
    rows = np.packbits(~far, axis=1, bitorder="little")
    out: list[int] = []
    kept = 0
    for i in np.argsort(p[:, 0], kind="stable").tolist():
        if not kept & int.from_bytes(rows[i].tobytes(), "little"):
            out.append(i)
            kept |= 1 << i
    return out


def _clear_of(a: np.ndarray, b: np.ndarray, cones: np.ndarray, clearance: float) -> np.ndarray:
    """For each segment a[k] -> b[k] (`a` may be one point, the start of every segment): does it
    keep `clearance` from every cone?"""
    if len(cones) == 0:
        return np.ones(len(b), bool)
    a = np.broadcast_to(a, b.shape)
    d = b - a  # (S, 2)
    L2 = np.maximum((d * d).sum(axis=1), 1e-12)
    rel = cones[None, :, :] - a[:, None, :]  # (S, C, 2)
    u = np.clip((rel * d[:, None, :]).sum(axis=2) / L2[:, None], 0.0, 1.0)
    off = a[:, None, :] + u[:, :, None] * d[:, None, :] - cones[None, :, :]
    return np.einsum("sck,sck->sc", off, off).min(axis=1) > clearance * clearance


def boundary_edges(xy: np.ndarray, colour: np.ndarray, scale: float) -> np.ndarray:
    """The track's boundary as segments (E, 2, 2): each blue or yellow cone joined to its two nearest
    cones of the same colour within BOUNDARY_GAP_WIDTHS track widths, unless the segment passes within
    a tenth of a width of a cone of the other colour (then it lies across the track, not along it)."""
    w = FULL_SIZE_WIDTH_M * scale
    out = []
    for c, other in ((BLUE, YELLOW), (YELLOW, BLUE)):
        pts, opp = xy[colour == c], xy[colour == other]
        if len(pts) < 2:
            continue
        diff = pts[:, None, :] - pts[None, :, :]
        d = np.einsum("ijk,ijk->ij", diff, diff)  # squared distances
        np.fill_diagonal(d, np.inf)
        n, k = len(pts), min(2, len(pts) - 1)
        nbr = np.argpartition(d, k - 1, axis=1)[:, :k] if n > k else np.argsort(d, axis=1)[:, :k]
        i = np.repeat(np.arange(n), k)
        j = nbr.ravel()
        keep = d[i, j] <= (BOUNDARY_GAP_WIDTHS * w) ** 2
        i, j = i[keep], j[keep]
        code = np.unique(np.minimum(i, j) * n + np.maximum(i, j))  # each segment once
        i, j = code // n, code % n
        if len(i):
            ok = _clear_of(pts[i], pts[j], opp, 0.1 * w)
            i, j = i[ok], j[ok]
        out.append(np.stack([pts[i], pts[j]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2, 2))


def _crosses(cur: np.ndarray, pts: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """For each step cur -> pts[k]: does it properly cross any segment of `edges`?"""
    if len(edges) == 0:
        return np.zeros(len(pts), bool)
    return _crossing(cur, pts, edges).any(axis=1)


def _crossing(cur: np.ndarray, pts: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(P, E): does the step cur -> pts[k] properly cross edges[e]?"""
    a, b = edges[:, 0], edges[:, 1]  # (E, 2)

    def orient(p, q, r):  # sign of cross(q - p, r - p), broadcast
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    q = pts[:, None, :]  # (P, 1, 2)
    o1 = orient(cur, q, a[None]) * orient(cur, q, b[None])  # (P, E): a and b on either side of the step
    o2 = orient(a[None], b[None], cur) * orient(a[None], b[None], q)  # cur and the point on either side of the edge
    return (o1 < 0.0) & (o2 < 0.0)


def _along_boundary(cur: np.ndarray, pts: np.ndarray, edges: np.ndarray, max_rad: float) -> np.ndarray:
    """For each step cur -> pts[k]: does the boundary segment nearest pts[k] run within `max_rad`
    of the step's direction (either way along it)?"""
    if len(edges) == 0:
        return np.zeros(len(pts), bool)
    a, e = edges[:, 0], edges[:, 1] - edges[:, 0]  # (E, 2)
    L2 = np.maximum((e * e).sum(axis=1), 1e-12)
    rel = pts[:, None, :] - a[None, :, :]  # (P, E, 2)
    u = np.clip((rel * e[None]).sum(axis=2) / L2, 0.0, 1.0)
    off = rel - u[:, :, None] * e[None]
    j = np.einsum("pek,pek->pe", off, off).argmin(axis=1)
    step = pts - cur
    cos = np.abs((step * e[j]).sum(axis=1)) / np.maximum(np.linalg.norm(step, axis=1) * np.sqrt(L2[j]), 1e-12)
    return cos > math.cos(max_rad)


def chain(points: np.ndarray, start: np.ndarray, scale: float, max_turn_rad: float = 1.0,
          cones: np.ndarray | None = None, lr: np.ndarray | None = None,
          first_step_m: float | None = None, edges: np.ndarray | None = None,
          sharp_turn_rad: float = 0.0) -> np.ndarray:
    """Order centre points into a path from `start` heading +x (car frame), greedily. With `cones`,
    a step that would pass closer than a fifth of the track width to a cone is not taken; with
    `edges` (boundary_edges), nor one that crosses the boundary. With `sharp_turn_rad` (and `lr` and
    `edges`), where no step within `max_turn_rad` is left, one may turn up to it at a square corner
    (SHARP_TURN_RAD).
    `first_step_m` (default: a step's length) bounds the first step: the cameras do not see the
    cones beside the car, so the nearest mapped pair can lie further ahead than a step (a car
    standing on the start line with its first pair out of view)."""
    step_max = 8.0 * scale
    first = max(first_step_m or step_max, step_max)
    path = [np.asarray(start, float)]
    heading = np.array([1.0, 0.0])
    used = np.zeros(len(points), bool)
    while True:
        cur = path[-1]
        d = points - cur
        dist = np.linalg.norm(d, axis=1)
        cosang = (d @ heading) / np.maximum(dist, 1e-9)
        sharp = sharp_turn_rad > max_turn_rad and lr is not None and edges is not None and len(path) > SHARP_AFTER_STEPS
        turn = sharp_turn_rad if sharp else max_turn_rad
        ok = ~used & (dist < (first if len(path) == 1 else step_max)) & (dist > 1e-6) & (cosang > math.cos(turn))
        if lr is not None and ok.any():
            # blue must lie left of travel, yellow right: cross(step, yellow->blue) > 0
            side = d[:, 0] * lr[:, 1] - d[:, 1] * lr[:, 0]
            ok &= (side > 0.0) | (np.abs(lr).sum(axis=1) == 0.0)
        if cones is not None and ok.any():
            idx = np.flatnonzero(ok)
            ok[idx] = _clear_of(cur, points[idx], cones, 0.2 * FULL_SIZE_WIDTH_M * scale)
        if edges is not None and len(edges) and ok.any():
            idx = np.flatnonzero(ok)
            ok[idx] = ~_crosses(cur, points[idx], edges)
        if sharp and ok.any():
            ordinary = ok & (cosang > math.cos(max_turn_rad))
            if ordinary.any():
                ok = ordinary
            else:  # a square corner: onto a pair that runs the way of the step, by a boundary that does too
                idx = np.flatnonzero(ok)
                travel = np.stack([lr[idx, 1], -lr[idx, 0]], axis=1)  # the pair's own direction of travel
                tn = np.linalg.norm(travel, axis=1)
                c = (d[idx] * travel).sum(axis=1) / np.maximum(dist[idx] * tn, 1e-12)
                good = (tn > 0.0) & (c > math.cos(SHARP_PAIR_ALIGN_RAD))
                good[good] = _along_boundary(cur, points[idx[good]], edges, SHARP_EDGE_ALIGN_RAD)
                ok[idx] = good
        if not ok.any():
            break
        # nearest, but penalise turning so a point across a hairpin loses to the one ahead
        cost = np.where(ok, dist * (2.0 - cosang), np.inf)
        k = int(np.argmin(cost))
        used[k] = True
        # skip points that this step passes by (they are behind the new heading)
        new_heading = d[k] / dist[k]
        behind = ~used & (dist < dist[k]) & (((points - points[k]) @ new_heading) < 0)
        used |= behind
        heading = new_heading
        path.append(points[k])
        if len(path) > 2000:
            break
    return np.array(path)


def _length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


class MapPursuit:
    """`command(pose, speed, map_xy, map_colour, map_seen)` -> (steer_rad, accel_mps2, info)."""

    def __init__(self, params: MapPursuitParams):
        self.p = params
        self.last_path = np.zeros((0, 2))
        self.map_version: int | None = None
        self.points = 0
        self.kept = 0  # rebuilds that kept the previous, longer path
        self.last_steer = 0.0

    def _ahead(self, pose: np.ndarray, rear: np.ndarray) -> np.ndarray:
        """The kept path (map frame) in the car frame from the rear axle on."""
        if len(self.last_path) < 2:
            return rear[None, :]
        path = to_car_frame(pose, self.last_path)
        ahead = np.flatnonzero(path[:, 0] > rear[0])
        return np.vstack([rear, path[ahead[0]:]]) if len(ahead) else rear[None, :]

    def command(self, pose: np.ndarray, speed: float, xy: np.ndarray, colour: np.ndarray,
                seen: np.ndarray | None = None, map_version: int | None = None) -> tuple[float, float, dict]:
        """With `map_version`, the centreline is rebuilt only when the map has changed; in between the
        last one (kept in the map frame) is followed from the current pose."""
        pp = self.p.pursuit
        rear = np.array([-pp.cg_to_rear_m, 0.0])
        kept = self._ahead(pose, rear)
        if map_version is None or map_version != self.map_version or len(self.last_path) < 2:
            local = to_car_frame(pose, xy)
            keep = np.linalg.norm(local, axis=1) < self.p.horizon_m
            if seen is not None:
                keep &= np.asarray(seen) >= self.p.min_seen
            local, col = local[keep], np.asarray(colour)[keep]
            pts, lr = centre_points(local, col, self.p.scale)
            cones = local[(col == BLUE) | (col == YELLOW)]
            edges = boundary_edges(local, col, self.p.scale) if self.p.boundary_edges else None
            path = chain(pts, rear, self.p.scale, cones=cones, lr=lr, first_step_m=self.p.first_step_m, edges=edges,
                         sharp_turn_rad=self.p.sharp_turn_rad) \
                if len(pts) else rear[None, :]
            self.map_version = map_version
            self.points = len(pts)
            # a chain that breaks off early (a cone pairing the planner cannot place this frame)
            # does not replace a longer path it had a moment ago: that one is followed on
            if _length(path) < 0.5 * _length(kept) and _length(kept) > self.p.stop_margin_m:
                path = kept
                self.kept += 1
            else:
                self.last_path = to_map_frame(pose, path)
        else:
            path = kept  # follow the kept path from where the car is now
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        length = float(seg.sum())
        ld = pp.lookahead_min_m + pp.lookahead_gain_s * max(speed, 0.0)
        if len(path) < 2:  # nothing to follow: brake, steering held
            return self.last_steer, -pp.a_brake_mps2, {"path_m": 0.0, "points": self.points, "v_ref": 0.0}
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        target = np.array([np.interp(min(ld, length), cum, path[:, 0]), np.interp(min(ld, length), cum, path[:, 1])])
        dx, dy = target - rear
        alpha = math.atan2(dy, dx)
        dist = max(math.hypot(dx, dy), 1e-3)
        steer = math.atan2(2.0 * pp.wheelbase_m * math.sin(alpha), dist)
        steer = max(-pp.steer_max_rad, min(pp.steer_max_rad, steer))
        # speed: curvature of the chain (least over the stretch ahead), then stopping before its end
        v_ref = pp.v_max_mps
        if len(path) >= 3:
            kappa = np.abs(path_curvature(path))[1:-1]  # the open path: its interior vertices
            # each corner limits the speed now by what braking can shed before reaching it
            dist_to = cum[1:-1]
            v_corner = np.sqrt(pp.a_lat_mps2 / np.maximum(kappa, 1e-6))
            v_now = np.sqrt(v_corner**2 + 2.0 * pp.a_brake_mps2 * np.maximum(dist_to - ld * 0.5, 0.0))
            v_ref = min(v_ref, float(v_now.min()))
        # and the corner the car is in: the path's own curvature limits only its interior vertices,
        # which the car leaves behind mid-corner (then the exit's straight set v_ref and the car
        # accelerated at the limit of grip and spun: STEER_SPEED_SHARE)
        kappa_steer = abs(math.tan(steer)) / pp.wheelbase_m if self.p.steer_speed_share > 0.0 else 0.0
        if kappa_steer > 1e-6:
            v_ref = min(v_ref, math.sqrt(self.p.steer_speed_share * pp.a_lat_mps2 / kappa_steer))
        # and the car must be able to stop before the mapped path ends
        v_ref = min(v_ref, math.sqrt(2.0 * pp.a_brake_mps2 * max(length - self.p.stop_margin_m, 0.0)))
        accel = pp.speed_gain * (v_ref - speed)
        accel = max(-pp.a_brake_mps2 * 1.5, min(pp.a_accel_mps2, accel))
        self.last_steer = steer
        return steer, accel, {"path_m": round(length, 3), "points": int(self.points), "v_ref": round(v_ref, 3)}


def beyond_boundary_m(xy: np.ndarray, colour: np.ndarray, scale: float, p: np.ndarray) -> float:
    """How far the point `p` (map frame) lies outside the mapped track, 0.0 inside or where the map
    around it does not say: the segment from `p` to the nearest centre point of a blue-yellow pair
    within two track widths crosses a boundary segment (`boundary_edges`), and the distance from `p`
    to the nearest such crossed segment is the answer. The supervisor's `off_track` watchdog."""
    w = FULL_SIZE_WIDTH_M * scale
    near = np.einsum("ij,ij->i", xy - p, xy - p) < (2.0 * w) ** 2
    local, col = xy[near] - p, colour[near]  # p at the origin
    if not ((col == BLUE).sum() >= 2 and (col == YELLOW).sum() >= 2):
        return 0.0
    pts, lr = centre_points(local, col, scale)
    pts = pts[np.any(lr != 0.0, axis=1)]  # pairs only: a one-sided point's "inwards" is a guess
    edges = boundary_edges(local, col, scale)
    if len(pts) == 0 or len(edges) == 0:
        return 0.0
    q = pts[np.argmin(np.einsum("ij,ij->i", pts, pts))][None, :]
    crossed = _crossing(np.zeros(2), q, edges)[0]
    if not crossed.any():
        return 0.0
    a, e = edges[crossed, 0], edges[crossed, 1] - edges[crossed, 0]
    u = np.clip(-(a * e).sum(axis=1) / np.maximum((e * e).sum(axis=1), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + u[:, None] * e, axis=1).min())
