"""Tracks: cones as they come from a file or a generator, and the geometry derived from them.

A `Track` holds blue (left) cones, yellow (right) cones, orange start/finish cones and an optional
start pose, exactly as read. `Track.geometry()` orders each boundary, orients the loop so blue is
on the left, and derives the centreline, widths, curvature, length, start line and drivable area.
Geometry problems (too few cones, an open loop, crossing boundaries, a start pose facing the wrong
way) raise `TrackError` naming the problem and where; `hil.validate` turns them into a list.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np
import shapely

from edge.errors import ConeracerError
from edge.planning.polyline import resample_closed

MIN_CONES_PER_SIDE = 4


class TrackError(ConeracerError):
    """A track that cannot be used: the message names the problem and where it is."""


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def _crossing_penalty(points: np.ndarray, other: np.ndarray, d: np.ndarray, k: int = 12) -> np.ndarray:
    """Extra cost for joining two cones whose connecting segment passes close to an other-colour cone.

    Two parts of one boundary can lie closer to each other than neighbouring cones do (a narrow
    hairpin), so the shortest tour alone can jump across the track; such a jump passes over cones
    of the other colour, which a true boundary segment never does.
    """
    n = len(points)
    pen = np.zeros_like(d)
    k = min(k, n - 1)
    if not len(other) or k < 1:
        return pen
    nbr = np.argsort(d, axis=1)[:, 1 : k + 1]
    a = points[:, None, :]  # (n,1,2)
    b = points[nbr]  # (n,k,2)
    ab = b - a
    L2 = np.maximum((ab**2).sum(-1), 1e-12)
    ap = other[None, None, :, :] - a[:, :, None, :]  # (n,1,m,2)
    t = np.clip((ap * ab[:, :, None, :]).sum(-1) / L2[..., None], 0.0, 1.0)
    foot = a[:, :, None, :] + t[..., None] * ab[:, :, None, :]
    dist = np.linalg.norm(other[None, None] - foot, axis=-1).min(axis=-1)  # (n,k)
    near = dist < 0.25 * np.sqrt(L2)
    rows = np.repeat(np.arange(n), k)
    pen[rows, nbr.ravel()] = np.where(near.ravel(), 10.0 * d.max(), 0.0)
    return np.maximum(pen, pen.T)


def _is_simple_closed(ring: np.ndarray) -> bool:
    edges = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
    return bool(edges.max() <= 4.0 * np.median(edges)) and _crossing(ring) is None


def order_loop(points: np.ndarray, other: np.ndarray | None = None) -> np.ndarray:
    """Order one colour's cones into a closed tour.

    Files usually list cones in driving order: that order is kept when it already forms a simple
    closed loop. Otherwise the shortest tour (nearest neighbour, then 2-opt) is taken, with
    segments that pass over the other colour's cones penalised.
    """
    n = len(points)
    if n <= 3:
        return np.arange(n)
    if _is_simple_closed(points):
        return np.arange(n)
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    if other is not None:
        d = d + _crossing_penalty(points, other, d)
    # nearest-neighbour chain from the first cone
    tour = [0]
    free = np.ones(n, bool)
    free[0] = False
    for _ in range(n - 1):
        row = np.where(free, d[tour[-1]], np.inf)
        nxt = int(np.argmin(row))
        tour.append(nxt)
        free[nxt] = False
    tour = np.array(tour)
    # 2-opt on the closed tour until no reversal shortens it
    for _ in range(50):
        improved = False
        for i in range(n - 2):
            a, b = tour[i], tour[i + 1]
            c = tour[i + 2 :]
            dn = np.roll(tour, -1)[i + 2 :]
            gain = d[a, b] + d[c, dn] - d[a, c] - d[b, dn]
            if i == 0:
                gain = gain[:-1]  # edge (n-1, 0) shares cone a
            if len(gain) and gain.max() > 1e-9:
                j = i + 2 + int(np.argmax(gain))
                tour[i + 1 : j + 1] = tour[i + 1 : j + 1][::-1]
                improved = True
        if not improved:
            break
    return tour


def _smooth_closed(points: np.ndarray, window: int) -> np.ndarray:
    if window <= 1:
        return points
    k = np.ones(window) / window
    pad = window
    ext = np.vstack([points[-pad:], points, points[:pad]])
    out = np.column_stack([np.convolve(ext[:, i], k, mode="same") for i in range(points.shape[1])])
    return out[pad:-pad]


@dataclass(frozen=True)
class Geometry:
    """Everything derived from the cones, in the driving direction (blue on the left)."""

    blue_order: np.ndarray  # indices into Track.blue, in driving order
    yellow_order: np.ndarray
    centreline: np.ndarray  # (C, 2), closed loop, s = 0 on the start line
    s: np.ndarray  # (C,) arc length at each centreline point
    length_m: float
    heading: np.ndarray  # (C,) tangent direction
    curvature: np.ndarray  # (C,) 1/m, positive = left turn
    width_left: np.ndarray  # (C,) centreline to the blue boundary
    width_right: np.ndarray  # (C,) centreline to the yellow boundary
    start_pose: np.ndarray  # (3,) x, y, yaw
    start_line: tuple[np.ndarray, np.ndarray]  # the two end points of the start/finish line
    area: shapely.Geometry = field(repr=False)  # drivable region between the boundaries

    @property
    def width(self) -> np.ndarray:
        return self.width_left + self.width_right

    def project(self, xy: np.ndarray) -> np.ndarray:
        """Arc length of the nearest centreline point for each (x, y) (vectorised)."""
        ring = shapely.LinearRing(self.centreline)
        return shapely.line_locate_point(ring, shapely.points(np.atleast_2d(xy)))


@dataclass(frozen=True)
class Track:
    """A cone layout: blue, yellow and orange cones, start pose and the centreline."""
    name: str
    blue: np.ndarray  # (B, 2) left boundary cones, file order
    yellow: np.ndarray  # (Y, 2) right boundary cones
    orange: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # start/finish cones
    start_pose: np.ndarray | None = None  # (3,) x, y, yaw, as given by the file
    checkpoints: np.ndarray | None = None  # (K, 2) from the seed generator; else from geometry

    def scaled(self, k: float) -> "Track":
        """The same layout scaled about the origin (profiles map full-size tracks onto small cars)."""
        sp = None if self.start_pose is None else np.array([*(self.start_pose[:2] * k), self.start_pose[2]])
        cp = None if self.checkpoints is None else self.checkpoints * k
        return replace(self, blue=self.blue * k, yellow=self.yellow * k, orange=self.orange * k,
                       start_pose=sp, checkpoints=cp, name=self.name if k == 1.0 else f"{self.name}@{k:g}")

    @functools.cached_property
    def _geometry(self) -> Geometry:
        return _build_geometry(self)

    def geometry(self) -> Geometry:
        return self._geometry

    def checkpoint_positions(self, spacing_m: float | None = None) -> np.ndarray:
        """Seed-style checkpoints: the generator's own, or centreline points one cone spacing apart."""
        if self.checkpoints is not None:
            return self.checkpoints
        g = self.geometry()
        if spacing_m is None:
            spacing_m = float(np.median(np.linalg.norm(np.diff(self.blue[g.blue_order], axis=0), axis=1)))
        n = max(int(g.length_m / max(spacing_m, 1e-6)), 4)
        idx = np.linspace(0, len(g.centreline), n, endpoint=False).astype(int)
        return g.centreline[idx]


def check_cones(track: Track) -> None:
    """The raw checks every track must pass before any geometry is derived."""
    for colour, pts in (("blue", track.blue), ("yellow", track.yellow), ("orange", track.orange)):
        bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1)) if len(pts) else []
        if len(bad):
            i = int(bad[0])
            raise TrackError(f"{colour} cone {i} has a non-finite position ({pts[i, 0]}, {pts[i, 1]})")
    if track.start_pose is not None and not np.all(np.isfinite(track.start_pose)):
        raise TrackError(f"start pose is not finite: {list(track.start_pose)}")
    for colour, pts in (("blue", track.blue), ("yellow", track.yellow)):
        if len(pts) == 0:
            raise TrackError(f"missing colour: no {colour} cones ({'left' if colour == 'blue' else 'right'} boundary)")
        if len(pts) < MIN_CONES_PER_SIDE:
            raise TrackError(f"too few {colour} cones: {len(pts)}, need at least {MIN_CONES_PER_SIDE}")


def _ordered_boundary(pts: np.ndarray, other: np.ndarray, colour: str, labels: np.ndarray) -> np.ndarray:
    """Driving-order indices into `pts`; error messages name cones by `labels` (file indices)."""
    order = order_loop(pts, other)
    ring = pts[order]
    edges = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
    med = float(np.median(edges))
    worst = int(np.argmax(edges))
    if edges[worst] > max(4.0 * med, 1e-9) and edges[worst] > 2.0 * np.sort(edges)[-2]:
        a, b = order[worst], order[(worst + 1) % len(order)]
        raise TrackError(
            f"unclosed loop: the {colour} boundary has a {edges[worst]:.1f} m gap between {colour} cones "
            f"{labels[a]} at ({pts[a, 0]:.2f}, {pts[a, 1]:.2f}) and {labels[b]} at ({pts[b, 0]:.2f}, {pts[b, 1]:.2f}) "
            f"(median spacing {med:.1f} m); is this a closed circuit?"
        )
    return order


def _crossing(a: np.ndarray, b: np.ndarray | None = None) -> tuple[int, int, np.ndarray] | None:
    """First pair of crossing segments of closed polylines a (with itself, or with b)."""
    p1, p2 = a, np.roll(a, -1, axis=0)
    q1, q2 = (a, np.roll(a, -1, axis=0)) if b is None else (b, np.roll(b, -1, axis=0))

    def orient(p, q, r):
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    P1, P2 = p1[:, None], p2[:, None]
    Q1, Q2 = q1[None, :], q2[None, :]
    hit = (orient(P1, P2, Q1) * orient(P1, P2, Q2) < 0) & (orient(Q1, Q2, P1) * orient(Q1, Q2, P2) < 0)
    if b is None:
        n = len(a)
        i, j = np.indices(hit.shape)
        adjacent = (np.abs(i - j) <= 1) | (np.abs(i - j) == n - 1)
        hit &= ~adjacent
    ij = np.argwhere(hit)
    if not len(ij):
        return None
    i, j = ij[0]
    # intersection point of segment i of a with segment j of the other
    d1, d2 = p2[i] - p1[i], q2[j] - q1[j]
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if den == 0.0:  # strictly crossing segments are never parallel, but guard the division
        return int(i), int(j), p1[i]
    t = ((q1[j, 0] - p1[i, 0]) * d2[1] - (q1[j, 1] - p1[i, 1]) * d2[0]) / den
    return int(i), int(j), p1[i] + t * d1


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _first_of_each_position(pts: np.ndarray) -> np.ndarray:
    """Indices of the cones left once duplicates (a cone listed twice, within 1 mm) are dropped."""
    _, first = np.unique(np.round(pts / 1e-3), axis=0, return_index=True)
    return np.sort(first)


def _ordered_unique(pts: np.ndarray, other: np.ndarray, colour: str) -> np.ndarray:
    keep = _first_of_each_position(pts)
    if len(keep) < MIN_CONES_PER_SIDE:
        raise TrackError(f"too few distinct {colour} cones: {len(keep)}, need at least {MIN_CONES_PER_SIDE}")
    return keep[_ordered_boundary(pts[keep], other, colour, keep)]


def _build_geometry(track: Track) -> Geometry:
    check_cones(track)
    bo = _ordered_unique(track.blue, track.yellow, "blue")
    yo = _ordered_unique(track.yellow, track.blue, "yellow")
    blue, yellow = track.blue[bo], track.yellow[yo]
    for colour, ring, order in (("blue", blue, bo), ("yellow", yellow, yo)):
        hit = _crossing(ring)
        if hit:
            i, j, p = hit
            raise TrackError(
                f"self-intersecting boundary: the {colour} boundary crosses itself between {colour} cones "
                f"{order[i]} and {order[j]} near ({p[0]:.2f}, {p[1]:.2f})"
            )
    hit = _crossing(blue, yellow)
    if hit:
        i, j, p = hit
        raise TrackError(
            f"self-intersecting boundaries: the blue and yellow boundaries cross between blue cone {bo[i]} "
            f"and yellow cone {yo[j]} near ({p[0]:.2f}, {p[1]:.2f})"
        )
    pb, py = shapely.Polygon(blue), shapely.Polygon(yellow)
    if pb.contains(py):
        outer, inner, blue_inner = pb, py, False
    elif py.contains(pb):
        outer, inner, blue_inner = py, pb, True
    else:
        c = blue[0]
        raise TrackError(
            f"the blue and yellow boundaries do not enclose one another (blue cone {bo[0]} at "
            f"({c[0]:.2f}, {c[1]:.2f})): not a closed circuit between two boundaries"
        )
    # blue on the left: counter-clockwise when blue is the inner boundary, clockwise otherwise
    want_ccw = blue_inner
    if (_signed_area(blue) > 0) != want_ccw:
        bo, blue = bo[::-1], blue[::-1]
    if (_signed_area(yellow) > 0) != want_ccw:
        yo, yellow = yo[::-1], yellow[::-1]

    lb, ly = shapely.LinearRing(blue), shapely.LinearRing(yellow)
    spacing = float(np.median(np.linalg.norm(np.diff(yellow, axis=0), axis=1)))
    ds = max(spacing / 8.0, 1e-3)
    dense_b, dense_y = resample_closed(blue, ds), resample_closed(yellow, ds)
    foot_b = shapely.get_coordinates(shapely.line_interpolate_point(ly, shapely.line_locate_point(ly, shapely.points(dense_b))))
    foot_y = shapely.get_coordinates(shapely.line_interpolate_point(lb, shapely.line_locate_point(lb, shapely.points(dense_y))))
    mid_y = 0.5 * (dense_y + foot_y)  # ordered along yellow: a first centreline
    mids = np.vstack([mid_y, 0.5 * (dense_b + foot_b)])
    first = shapely.LinearRing(mid_y)
    order = np.argsort(shapely.line_locate_point(first, shapely.points(mids)), kind="stable")
    centre = _smooth_closed(mids[order], 9)
    centre = resample_closed(centre, ds * 2.0)
    if (_signed_area(centre) > 0) != want_ccw:
        centre = centre[::-1]

    # start/finish line: at the orange cones if any, else at the given start pose
    ring_c = shapely.LinearRing(centre)
    if len(track.orange):
        anchor = track.orange.mean(axis=0)
    elif track.start_pose is not None:
        anchor = track.start_pose[:2]
    else:
        anchor = centre[0]
    s_line = float(shapely.line_locate_point(ring_c, shapely.Point(anchor)))
    k0 = int(np.argmin(np.linalg.norm(centre - shapely.get_coordinates(shapely.line_interpolate_point(ring_c, s_line)), axis=1)))
    centre = np.roll(centre, -k0, axis=0)
    seg = np.linalg.norm(np.diff(np.vstack([centre, centre[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    length = float(seg.sum())
    tangent = np.roll(centre, -1, axis=0) - np.roll(centre, 1, axis=0)
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    dh = _wrap(np.roll(heading, -1) - np.roll(heading, 1))
    dsl = np.roll(s, -1) - np.roll(s, 1)
    dsl[0] += length
    dsl[-1] += length
    curvature = _smooth_closed((dh / dsl)[:, None], 5)[:, 0]
    pts = shapely.points(centre)
    width_left = shapely.distance(lb, pts)
    width_right = shapely.distance(ly, pts)
    normal = np.column_stack([-np.sin(heading[0]), np.cos(heading[0])])[0]
    line = (centre[0] + normal * width_left[0], centre[0] - normal * width_right[0])

    if track.start_pose is not None:
        start = np.asarray(track.start_pose, float)
        s_car = float(shapely.line_locate_point(shapely.LinearRing(centre), shapely.Point(start[:2])))
        k = int(np.searchsorted(s, s_car, side="right") - 1) % len(centre)
        if abs(_wrap(start[2] - heading[k])) > math.pi / 2:
            raise TrackError(
                f"start pose ({start[0]:.2f}, {start[1]:.2f}, yaw {start[2]:.2f} rad) faces against the "
                f"driving direction (blue cones must be on the car's left)"
            )
    else:
        back = min(5.0 * spacing / 4.0, 0.05 * length)  # about one cone gap behind the line
        k = int(np.searchsorted(s, length - back)) % len(centre)
        start = np.array([centre[k, 0], centre[k, 1], heading[k]])
    area = outer.difference(inner)
    shapely.prepare(area)
    return Geometry(
        blue_order=bo, yellow_order=yo, centreline=centre, s=s, length_m=length, heading=heading,
        curvature=curvature, width_left=width_left, width_right=width_right, start_pose=start,
        start_line=line, area=area,
    )
