"""Track validation: every check a track must pass before a car is sent onto it.

`validate_track` returns a list of errors (empty = valid), each naming the problem and where (cone
index and position). It covers non-finite positions, a missing colour, too few cones, an unclosed
loop, self-intersecting boundaries, a start pose facing the wrong way and width under the profile
minimum. `check_fs_rules` adds the Formula Student layout rules the generators must respect
(full scale: width >= 3 m, cone spacing <= 5 m, hairpin outer radius >= 9 m), scaled by `scale`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.track import Track, TrackError


@dataclass(frozen=True)
class FsRules:
    """The Formula Student track rules a layout is held to (width, spacing, radius), at full size."""
    min_width_m: float = 3.0
    max_cone_spacing_m: float = 5.0
    min_outer_radius_m: float = 9.0

    def scaled(self, k: float) -> "FsRules":
        return FsRules(self.min_width_m * k, self.max_cone_spacing_m * k, self.min_outer_radius_m * k)


def _nearest_cone(track: Track, xy: np.ndarray) -> str:
    best = None
    for colour, pts in (("blue", track.blue), ("yellow", track.yellow)):
        if len(pts):
            i = int(np.argmin(np.linalg.norm(pts - xy, axis=1)))
            d = float(np.linalg.norm(pts[i] - xy))
            if best is None or d < best[0]:
                best = (d, colour, i, pts[i])
    _, colour, i, p = best
    return f"{colour} cone {i} at ({p[0]:.2f}, {p[1]:.2f})"


def validate_track(track: Track, min_width_m: float | None = None) -> list[str]:
    """All problems of a track; an empty list means it is valid."""
    try:
        g = track.geometry()
    except TrackError as e:
        return [str(e)]
    errors = []
    if min_width_m is not None:
        w = g.width
        k = int(np.argmin(w))
        if w[k] < min_width_m:
            errors.append(
                f"track too narrow: {w[k]:.2f} m < minimum {min_width_m:.2f} m near {_nearest_cone(track, g.centreline[k])}"
            )
    return errors


def check_fs_rules(track: Track, rules: FsRules = FsRules()) -> list[str]:
    """Formula Student layout rules (for generated tracks; real layouts are taken as they are)."""
    errors = validate_track(track, rules.min_width_m)
    if errors:
        return errors
    g = track.geometry()
    for colour, pts, order in (("blue", track.blue, g.blue_order), ("yellow", track.yellow, g.yellow_order)):
        ring = pts[order]
        gaps = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
        k = int(np.argmax(gaps))
        if gaps[k] > rules.max_cone_spacing_m + 1e-6:
            a = order[k]
            errors.append(
                f"cone spacing {gaps[k]:.2f} m > {rules.max_cone_spacing_m:.2f} m after {colour} cone {a} "
                f"at ({pts[a, 0]:.2f}, {pts[a, 1]:.2f})"
            )
    # outer radius of each turn: centreline radius plus the half-width on the outside of the turn
    kappa = g.curvature
    outside = np.where(kappa > 0, g.width_right, g.width_left)
    with np.errstate(divide="ignore"):
        outer_r = 1.0 / np.abs(kappa) + outside
    k = int(np.argmin(outer_r))
    if outer_r[k] < rules.min_outer_radius_m:
        errors.append(
            f"turn too tight: outer radius {outer_r[k]:.2f} m < {rules.min_outer_radius_m:.2f} m near "
            f"{_nearest_cone(track, g.centreline[k])}"
        )
    return errors
