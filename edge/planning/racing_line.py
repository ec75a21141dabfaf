"""A racing line inside the track corridor: lower curvature than the centreline.

The line is the centreline shifted along its normal by an offset e(s) bounded by the corridor
(left and right widths less a margin for the car). The offset minimises the sum of squared second
differences of the path (a discrete curvature energy): a box-constrained linear least-squares
problem, sparse and periodic, solved by ADMM over one banded factorisation (scipy `splu`). Tight hairpins that the car cannot
turn on the centreline become turnable by entering wide, apexing and exiting wide; every corner
gets faster.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from edge.planning.polyline import normals, resample_closed


def racing_line(centre: np.ndarray, width_left: np.ndarray, width_right: np.ndarray, margin_m: float,
                ds: float | None = None, iterations: int = 400) -> np.ndarray:
    """A closed low-curvature path inside [-(width_right - margin), width_left - margin] of `centre`.

    `centre` (C, 2) is closed, widths are per centreline point (distance to the left/right
    boundary). `ds` is the working resolution (default: a tenth of the median width).
    """
    centre = np.asarray(centre, float)
    seg = np.linalg.norm(np.roll(centre, -1, axis=0) - centre, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    length = float(seg.sum())
    if ds is None:
        ds = max(float(np.median(width_left + width_right)) / 6.0, 1e-3)
    c = resample_closed(centre, ds, min_points=16)
    # widths at the resampled points (interpolated along arc length, periodic)
    sc = np.linspace(0.0, length, len(c), endpoint=False)
    wl = np.interp(sc, s, width_left, period=length) - margin_m
    wr = np.interp(sc, s, width_right, period=length) - margin_m
    lo, hi = np.minimum(-wr, 0.0), np.maximum(wl, 0.0)
    n = normals(c)
    m = len(c)
    # periodic second difference operator
    d2 = sparse.diags([np.ones(m), -2.0 * np.ones(m), np.ones(m)], [-1, 0, 1], shape=(m, m), format="lil")
    d2[0, m - 1] = 1.0
    d2[m - 1, 0] = 1.0
    d2 = d2.tocsr()
    a = sparse.vstack([d2 @ sparse.diags(n[:, 0]), d2 @ sparse.diags(n[:, 1])]).tocsc()
    b = -np.concatenate([d2 @ c[:, 0], d2 @ c[:, 1]])
    # min 1/2 e'He - f'e  s.t. lo <= e <= hi, by ADMM (the e-step is one banded solve)
    h = (a.T @ a).tocsc()
    f = a.T @ b
    rho = 1.0
    solve = splu((h + rho * sparse.identity(m, format="csc")).tocsc()).solve
    z = np.clip(np.zeros(m), lo, hi)
    u = np.zeros(m)
    for _ in range(iterations):
        e = solve(f + rho * (z - u))
        z = np.clip(e + u, lo, hi)
        u += e - z
    e = z
    return c + n * e[:, None]
