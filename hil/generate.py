"""Random tracks, seeded and reproducible, always validated before they are returned.

- `seed_track`: the seed report's generator, faithfully: 10-30 random points, their concave hull,
  one extra point per hull edge at a random place along it pushed a random distance along the
  edge normal with a random sign (skipped for `simple`), cones at a fixed spacing along that outer
  boundary, the inner boundary by scaling 0.75 towards the centre (eq. 13/14), checkpoints halfway
  between each outer cone and its inner copy. Blue is the inner boundary (the car drives
  counter-clockwise); the layout is shifted so the car starts at the origin, as in the seed (cone
  0, and so the start, in the middle of the longest edge rather than on a corner).
- `hard_track`: a star polygon whose corners are filleted with arcs (long straights, corners of
  every radius, one forced hairpin), a chicane on the longest straight and a width that varies
  along the lap, inside FS rules (width >= 3 m, cone spacing <= 5 m) and a stricter hairpin bound
  (outer radius >= 9 m, where the rules ask for a 9 m outer diameter).
- `tight`: the same construction on a compact lap (120-200 m) with 6-10 corners and hairpins down
  to the rules' minimum (outer radius 4.5 m): what real autocross layouts look like (FSG, the EUFS
  and QUT test tracks have a quarter to a half of their lap under 10 m radius; `hard` has a tenth).
- `twisty`: the same construction off FS rules, like the EUFS and QUT test layouts are: hairpins
  to a 3 m outer radius (full scale; about the tightest either car turns), lanes from 2.6 m to over
  6 m wide, cone gaps drawn per track from 1.6 to 6 m, and often a meander: the lane folded into
  parallel lanes joined by hairpins, once or twice. Those layouts have 1.8-2.5 m centreline radii,
  10-30 % of the lap under 5 m, 2.6-7.6 m widths and 1.6-3.6 m median gaps; `tight` stops at
  3.4 m, 6 % and 4.3 m gaps.

Every candidate is checked (`hil.validate`); a failed draw is redrawn from the same generator, so a
seed always gives the same track. All lengths are full scale: profiles scale them (`Track.scaled`).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
import shapely.geometry

from edge.errors import ConeracerError
from edge.planning.polyline import resample_closed
from hil.track import Track
from hil.validate import FsRules, check_fs_rules, validate_track

MAX_ATTEMPTS = 400


class GenerationError(ConeracerError):
    """A generator that could not make a valid track."""


def _seed_candidate(rng: np.random.Generator, simple: bool, size_m: tuple[float, float], spacing_m: float):
    n = int(rng.integers(10, 31))
    w, h = size_m
    pts = rng.uniform([-w / 2, -h / 2], [w / 2, h / 2], size=(n, 2))
    hull = shapely.concave_hull(shapely.MultiPoint(pts), ratio=0.5)
    if hull.geom_type != "Polygon":
        return None
    ring = np.asarray(shapely.geometry.polygon.orient(hull, 1.0).exterior.coords)[:-1]  # counter-clockwise
    if not simple:
        out = []
        for a, b in zip(ring, np.roll(ring, -1, axis=0)):
            out.append(a)
            seg = b - a
            length = float(np.linalg.norm(seg))
            if length < 1e-6:
                continue
            normal = np.array([-seg[1], seg[0]]) / length
            t = rng.uniform(0.0, 1.0)
            out.append(a + t * seg + normal * rng.uniform(0.0, 0.15 * length) * rng.choice([-1.0, 1.0]))
        ring = np.array(out)
    # start (cone 0, hence the car) in the middle of the longest edge rather than on a corner
    edges = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
    k = int(np.argmax(edges))
    ring = np.vstack([0.5 * (ring[k] + ring[(k + 1) % len(ring)]), np.roll(ring, -(k + 1), axis=0)])
    outer = resample_closed(ring, spacing_m)
    centre = np.asarray(shapely.Polygon(outer).centroid.coords)[0]
    inner = 0.75 * (outer - centre) + centre
    checkpoints = 0.5 * (outer + inner)
    # start midway between the first outer/inner pair, facing the next checkpoint
    start = checkpoints[0]
    d = checkpoints[1] - checkpoints[0]
    yaw = math.atan2(d[1], d[0])
    shift = -start
    return Track(name="", blue=inner + shift, yellow=outer + shift, orange=np.zeros((0, 2)),
                 start_pose=np.array([0.0, 0.0, yaw]), checkpoints=checkpoints + shift)


def seed_track(seed: int, simple: bool = False, size_m: tuple[float, float] = (120.0, 65.6),
               spacing_m: float = 4.0, min_width_m: float = 3.0) -> Track:
    """The seed report's random track (see module docstring)."""
    rng = np.random.default_rng([seed, 0x5EED])
    rules = FsRules(min_width_m=min_width_m)
    for _ in range(MAX_ATTEMPTS):
        t = _seed_candidate(rng, simple, size_m, spacing_m)
        if t is None:
            continue
        errors = validate_track(t, rules.min_width_m)
        if not errors:
            t = _with_name(t, f"seed{'-simple' if simple else ''}-{seed}")
            # the polygon corners are the seed's own: only spacing is held to the FS rules here
            if not any("spacing" in e for e in check_fs_rules(t, FsRules(min_width_m, rules.max_cone_spacing_m, 0.0))):
                return t
    raise GenerationError(f"seed generator found no valid track for seed {seed} in {MAX_ATTEMPTS} draws")


def _with_name(t: Track, name: str) -> Track:
    from dataclasses import replace

    return replace(t, name=name)


def _turns(verts: np.ndarray):
    prev, nxt = np.roll(verts, 1, axis=0), np.roll(verts, -1, axis=0)
    u_in, u_out = verts - prev, nxt - verts
    len_out = np.linalg.norm(u_out, axis=1)
    turn = np.arctan2(u_in[:, 0] * u_out[:, 1] - u_in[:, 1] * u_out[:, 0], (u_in * u_out).sum(1))
    return turn, len_out


def _fit_radii(verts: np.ndarray, radii: np.ndarray) -> np.ndarray | None:
    """Shrink corner radii until both tangent lengths of every edge fit on it."""
    turn, len_out = _turns(verts)
    radii = radii.copy()
    k = np.tan(np.abs(turn) / 2.0)
    for _ in range(30):
        t = radii * k
        need = t + np.roll(t, -1)
        f = np.minimum(1.0, 0.9 * len_out / np.maximum(need, 1e-9))
        if np.all(f >= 1.0):
            return radii
        radii = radii * np.minimum(f, np.roll(f, 1))
    return None


def _fillet_path(verts: np.ndarray, radii: np.ndarray, ds: float) -> np.ndarray | None:
    """A closed path along the polygon with each corner replaced by a tangent arc."""
    n = len(verts)
    prev, nxt = np.roll(verts, 1, axis=0), np.roll(verts, -1, axis=0)
    u_in = verts - prev
    u_out = nxt - verts
    len_in = np.linalg.norm(u_in, axis=1)
    len_out = np.linalg.norm(u_out, axis=1)
    u_in /= len_in[:, None]
    u_out /= len_out[:, None]
    turn = np.arctan2(u_in[:, 0] * u_out[:, 1] - u_in[:, 1] * u_out[:, 0], (u_in * u_out).sum(1))
    tan_len = radii * np.tan(np.abs(turn) / 2.0)
    # tangent lengths of both ends of an edge must fit on it, with a little straight left over
    if np.any(tan_len + np.roll(tan_len, -1) > 0.95 * len_out):
        return None
    pts = []
    for i in range(n):
        a = verts[i] - u_in[i] * tan_len[i]  # arc start
        side = np.sign(turn[i]) or 1.0
        normal = np.array([-u_in[i, 1], u_in[i, 0]]) * side
        c = a + normal * radii[i]
        phi0 = math.atan2(a[1] - c[1], a[0] - c[0])
        m = max(int(abs(turn[i]) * radii[i] / ds), 2)
        phi = phi0 + np.linspace(0.0, turn[i], m, endpoint=False)
        pts.append(np.column_stack([c[0] + radii[i] * np.cos(phi), c[1] + radii[i] * np.sin(phi)]))
        b = verts[i] + u_out[i] * tan_len[i]  # arc end, straight to the next arc
        e = nxt[(i) % n] - u_out[i] * tan_len[(i + 1) % n]
        m = max(int(np.linalg.norm(e - b) / ds), 1)
        pts.append(b + (e - b) * np.linspace(0.0, 1.0, m, endpoint=False)[:, None])
    return np.vstack(pts)


def _place_cones(boundary: np.ndarray, max_spacing: float, min_spacing: float) -> np.ndarray:
    """Cones along a dense closed boundary: closer where it bends, at most `max_spacing` apart."""
    boundary = resample_closed(boundary, 0.1)
    d = np.roll(boundary, -1, axis=0) - boundary
    seg = np.linalg.norm(d, axis=1)
    heading = np.arctan2(d[:, 1], d[:, 0])
    dh = np.abs((np.roll(heading, -1) - heading + np.pi) % (2 * np.pi) - np.pi)
    kappa = np.convolve(np.concatenate([dh[-5:], dh, dh[:5]]), np.ones(11) / 11, "same")[5:-5] / np.maximum(seg, 1e-9)
    radius = 1.0 / np.maximum(kappa, 1e-6)
    step = np.clip(0.4 * radius, min_spacing, max_spacing)
    cones, acc = [0], 0.0
    for i in range(1, len(boundary)):
        acc += seg[i - 1]
        if acc >= step[i]:
            cones.append(i)
            acc = 0.0
    # the closing gap: drop the last cone if it sits too close to the first
    closing = float(np.linalg.norm(boundary[cones[-1]] - boundary[0]))
    if closing < 0.5 * min_spacing:
        cones.pop()
    elif closing > max_spacing:
        cones.append((cones[-1] + len(boundary)) // 2)
    return boundary[cones]


def _straight_runs(straight: np.ndarray) -> list[tuple[int, int]]:
    """(start index, length) of each cyclic run of True, longest first."""
    n = len(straight)
    if straight.all():
        return [(0, n)]
    k0 = int(np.argmin(straight))  # start scanning at a bend so no run wraps unseen
    runs, start, length = [], None, 0
    for step in range(1, n + 1):
        i = (k0 + step) % n
        if straight[i]:
            if start is None:
                start, length = i, 0
            length += 1
        elif start is not None:
            runs.append((start, length))
            start = None
    if start is not None:
        runs.append((start, length))
    return sorted(runs, key=lambda r: -r[1])


def _meander(rng: np.random.Generator, verts: np.ndarray, radii: np.ndarray, r_min: float, w_max: float):
    """The polygon's longest edge folded into one or two teeth of a comb: the lane leaves the edge
    at a right angle, runs 10-24 m, turns back through a U of two quarter turns at its tightest
    radius, runs back beside itself one lane pitch over, and so on: hairpin after hairpin with the
    lanes side by side (the EUFS test layouts' slaloms). None where the edge is too short."""
    nxt = np.roll(verts, -1, axis=0)
    length = np.linalg.norm(nxt - verts, axis=1)
    i = int(np.argmax(length))
    u = (nxt[i] - verts[i]) / length[i]
    v = np.array([-u[1], u[0]])
    if v @ (verts[i] + nxt[i]) < 0.0:  # outwards, mostly
        v = -v
    if rng.uniform() < 0.3:
        v = -v
    r = r_min * rng.uniform(1.0, 1.25)
    pitch = max(w_max + rng.uniform(1.8, 3.5), 2.35 * r)  # lane centre to lane centre
    teeth = int(rng.integers(1, 3))
    depth = rng.uniform(10.0, 24.0)
    span = teeth * 2.0 * pitch - pitch
    turn, _ = _turns(verts)
    t_in = radii[i] * math.tan(abs(turn[i]) / 2.0) + r  # both corners' tangents on each end piece
    t_out = radii[(i + 1) % len(verts)] * math.tan(abs(turn[(i + 1) % len(verts)]) / 2.0) + r
    room = length[i] - span - (t_in + t_out) / 0.85
    if room <= 0.0:
        return None
    a0 = t_in / 0.85 + rng.uniform(0.0, room)
    pts = []
    for k in range(teeth):
        base = verts[i] + u * (a0 + 2.0 * pitch * k)
        pts += [base, base + v * depth, base + v * depth + u * pitch, base + u * pitch]
    verts = np.vstack([verts[: i + 1], pts, verts[i + 1:]])
    radii = np.concatenate([radii[: i + 1], np.full(len(pts), r), radii[i + 1:]])
    return verts, radii


def _hard_candidate(rng: np.random.Generator, rules: FsRules, ds: float = 0.5, size_m: tuple = (60.0, 80.0),
                    corners: tuple = (5, 9), inner_clear_m: float = 2.0, spread: float = 2.2,
                    width_m: tuple | None = None, width_extra_m: tuple = (0.5, 2.0),
                    spacing_m: tuple | None = None, meander: float = 0.0):
    """`width_m`: the narrowest width is drawn from this range (default: just over the rules'
    minimum); the widest is that plus a draw from `width_extra_m`. `spacing_m`: the largest cone
    spacing is drawn per track from this range (default: 0.85 of the rules' maximum).
    `meander`: the chance of a meander on the longest edge (`_meander`)."""
    w_min = rules.min_width_m + 0.3 if width_m is None else rng.uniform(*width_m)
    w_max = w_min + rng.uniform(*width_extra_m)
    max_spacing = rules.max_cone_spacing_m * 0.85 if spacing_m is None else rng.uniform(*spacing_m)
    r_min = max(rules.min_outer_radius_m - w_min / 2.0, w_max / 2.0 + inner_clear_m) + 0.5
    nv = int(rng.integers(*corners))
    R = rng.uniform(*size_m)
    folded = meander > 0.0 and rng.uniform() < meander
    if folded:  # a lap with a meander is drawn larger, with fewer corners, so an edge has room for it
        nv, R = corners[0], 1.4 * R
    ang = (np.arange(nv) + rng.uniform(-0.3, 0.3, nv)) * 2 * np.pi / nv + rng.uniform(0, 2 * np.pi)
    rad = R * rng.uniform(0.45, 1.0, nv)
    # one forced hairpin: a far vertex with its neighbours pulled in and close by in angle
    h = int(rng.integers(nv))
    rad[h] = R * 1.3
    for j, sgn in (((h - 1) % nv, -1), ((h + 1) % nv, 1)):
        ang[j] = ang[h] + sgn * rng.uniform(0.35, 0.5)
        rad[j] = R * rng.uniform(0.35, 0.5)
    order = np.argsort(ang % (2 * np.pi))
    ang, rad = ang[order] % (2 * np.pi), rad[order]
    h = int(np.flatnonzero(order == h)[0])
    verts = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    radii = r_min * rng.uniform(1.0, spread, nv)
    radii[h] = r_min
    if folded:
        got = _meander(rng, verts, radii, r_min, w_max)
        if got is None:
            return None
        verts, radii = got
    radii = _fit_radii(verts, radii)
    if radii is None or np.any(radii < r_min):
        return None
    centre = _fillet_path(verts, radii, ds)
    if centre is None:
        return None
    centre = resample_closed(centre, ds)
    L = len(centre) * ds
    tangent = np.roll(centre, -1, axis=0) - np.roll(centre, 1, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    turnrate = np.abs((np.roll(heading, -1) - heading + np.pi) % (2 * np.pi) - np.pi) / ds
    runs = _straight_runs(turnrate < 1e-3)
    if not runs:
        return None
    (start_best, best), rest = runs[0], runs[1:]
    s_idx = np.arange(len(centre))
    offset = np.zeros(len(centre))
    # a chicane on the second-longest straight if it is long enough, else early on the longest
    host = next(((a, n) for a, n in rest if n * ds > 45.0), None)
    if host is None and best * ds > 60.0:
        host = (start_best, best)
    chicane = host is not None and rng.uniform() < 0.9
    if chicane:
        Lc = rng.uniform(28.0, 40.0)
        A = rng.uniform(2.0, 3.5)
        a0 = host[0] + int(5.0 / ds)
        u = ((s_idx - a0) % len(centre)) * ds / Lc
        offset = np.where(u < 1.0, A * np.sin(2 * np.pi * u) * np.sin(np.pi * u) ** 2, 0.0)
    if chicane and host[0] == start_best:
        start_k = (a0 + int((Lc + 0.6 * (best * ds - Lc - 5.0)) / ds)) % len(centre)
    else:
        start_k = (start_best + best // 2) % len(centre)
    centre = centre + normal * offset[:, None]
    # width varying smoothly along the lap
    phase = rng.uniform(0, 2 * np.pi, 2)
    s = s_idx * ds
    wave = 0.5 * (1 + 0.6 * np.sin(2 * np.pi * 2 * s / L + phase[0]) + 0.4 * np.sin(2 * np.pi * 5 * s / L + phase[1]))
    width = w_min + (w_max - w_min) * np.clip(wave, 0.0, 1.0)
    tangent = np.roll(centre, -1, axis=0) - np.roll(centre, 1, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    left = centre + normal * (width / 2)[:, None]
    right = centre - normal * (width / 2)[:, None]
    # clearance between parts of the track that are far apart along the lap
    sub = np.arange(0, len(centre), 4)
    dd = np.linalg.norm(centre[sub, None] - centre[None, sub], axis=-1)
    gap = np.abs(sub[:, None] - sub[None, :])
    gap = np.minimum(gap, len(centre) - gap) * ds
    need = (width[sub, None] + width[None, sub]) / 2.0 + 2.0
    if np.any((gap > 3.0 * need) & (dd < need)):
        return None
    # roll so the start line sits on the chosen straight
    left, right = np.roll(left, -start_k, axis=0), np.roll(right, -start_k, axis=0)
    c0, t0 = np.roll(centre, -start_k, axis=0), np.roll(tangent, -start_k, axis=0)
    blue = _place_cones(left, max_spacing, min(1.2, max_spacing))
    yellow = _place_cones(right, max_spacing, min(1.2, max_spacing))
    n0 = normal[start_k]
    w0 = width[start_k] / 2
    orange = np.array([c0[0] + n0 * (w0 + 0.3) + t0[0] * k for k in (-0.3, 0.3)] +
                      [c0[0] - n0 * (w0 + 0.3) + t0[0] * k for k in (-0.3, 0.3)])
    back = int(6.0 / ds)
    start = c0[-back]
    return Track(name="", blue=blue, yellow=yellow, orange=orange,
                 start_pose=np.array([start[0], start[1], math.atan2(t0[-back, 1], t0[-back, 0])]))


def hard_track(seed: int, rules: FsRules = FsRules()) -> Track:
    """A harder random track (see module docstring), inside `rules`."""
    rng = np.random.default_rng([seed, 0x4A4D])
    for _ in range(MAX_ATTEMPTS):
        t = _hard_candidate(rng, rules)
        if t is None:
            continue
        if not check_fs_rules(t, rules):
            return _with_name(t, f"hard-{seed}")
    raise GenerationError(f"hard generator found no valid track for seed {seed} in {MAX_ATTEMPTS} draws")


# FS rules allow hairpins down to a 9 m outside diameter; `tight` goes there
TIGHT_RULES = FsRules(min_outer_radius_m=4.5)


def tight_track(seed: int, rules: FsRules = TIGHT_RULES) -> Track:
    """A compact track of many tight corners (see module docstring), inside `rules`."""
    rng = np.random.default_rng([seed, 0x5449])
    for _ in range(MAX_ATTEMPTS):
        t = _hard_candidate(rng, rules, size_m=(22.0, 40.0), corners=(6, 11), inner_clear_m=1.0, spread=3.0)
        if t is None:
            continue
        if not check_fs_rules(t, rules):
            return _with_name(t, f"tight-{seed}")
    raise GenerationError(f"tight generator found no valid track for seed {seed} in {MAX_ATTEMPTS} draws")


# test-track layouts go below FS rules: hairpins of 3 m outer radius (the 1:10 car's and the
# ADS-DV's tightest turn is about 2.5 m at the rear axle, full scale), 2.6 m lanes, 6 m gaps
TWISTY_RULES = FsRules(min_width_m=2.5, max_cone_spacing_m=6.5, min_outer_radius_m=3.0)


def twisty_track(seed: int, rules: FsRules = TWISTY_RULES) -> Track:
    """A compact lap of many very tight corners, off FS rules (see module docstring), inside `rules`."""
    rng = np.random.default_rng([seed, 0x5457])
    for _ in range(MAX_ATTEMPTS):
        t = _hard_candidate(rng, rules, size_m=(22.0, 40.0), corners=(7, 13), inner_clear_m=0.5,
                            width_m=(2.6, 3.6), width_extra_m=(0.3, 3.0), spacing_m=(1.6, 6.0),
                            meander=0.6)
        if t is None:
            continue
        if not check_fs_rules(t, rules):
            return _with_name(t, f"twisty-{seed}")
    raise GenerationError(f"twisty generator found no valid track for seed {seed} in {MAX_ATTEMPTS} draws")


def generate(kind: str, seed: int) -> Track:
    """`seed`, `seed-simple`, `hard`, `tight` or `twisty`."""
    if kind == "seed":
        return seed_track(seed)
    if kind in ("seed-simple", "simple"):
        return seed_track(seed, simple=True)
    if kind == "hard":
        return hard_track(seed)
    if kind == "tight":
        return tight_track(seed)
    if kind == "twisty":
        return twisty_track(seed)
    raise ValueError(f"unknown generator {kind!r}: use seed, seed-simple, hard, tight or twisty")
