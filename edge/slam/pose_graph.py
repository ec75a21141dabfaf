"""Pose-graph smoothing of the drive so far: the back end that FastSLAM lacks.

A filter fixes each cone where the car thought it was when it first saw it. The drift of lap 1
(a few mrad of heading, tenths of a metre) is therefore built into the map, and lap 2 localises
against that map and repeats lap 1's error. When a loop closure shows how far the car had drifted,
a smoother can spread that correction over the whole path, as the odometry and the cone
observations between them say it should be spread.

The graph: one pose per camera frame (x, y, heading), one position per cone of the map. Factors:
- odometry between consecutive frames: the motion FastSLAM predicted, in the earlier frame's
  coordinates, with its covariance;
- each observation: the cone's position in the car frame with the stereo front end's covariance,
  against the landmark it belongs to (re-associated to the final map at the frame's own pose,
  gated by Mahalanobis distance and colour, so the graph needs no per-particle bookkeeping);
- a prior that holds the first pose where the drive started.

It is solved by Gauss-Newton on the sparse normal equations (scipy's SuperLU), with Huber weights
on the observations so that a stray observation cannot pull the map (a consistent set of wrong
matches at a loop closure can: docs/slam.md). `solve` is pure: the same inputs give the same
result, so a drive replays exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from edge.sensors.detections import COLOUR_CODE

UNKNOWN = COLOUR_CODE["unknown"]


@dataclass(frozen=True)
class SmootherConfig:
    """The pose graph's association gate and noise settings."""
    assoc_chi2: float = 9.21  # 2 dof, 99 %: an observation belongs to the map's landmark inside this
    assoc_radius_m: float = 1.0  # candidates within this of the observation's world position
    pose_sd_m: float = 0.05  # the frame pose's own uncertainty, added when associating
    pose_sd_rad: float = 0.003
    huber: float = 2.5  # Mahalanobis distance beyond which an observation's weight falls off
    iterations: int = 6
    tol: float = 1e-4  # stop when no pose moves more than this (m or rad)
    # twins: landmarks nearer than this that are one cone mapped twice (`merge_twins`; 0: never merged)
    twin_radius_m: float = 0.0


@dataclass
class SmoothResult:
    """A solved pose graph: the smoothed path, map, and which landmarks it constrained or merged."""
    poses: np.ndarray  # (K, 3) the smoothed path
    landmarks: np.ndarray  # (M, 2) the smoothed map, in the order given
    observed: np.ndarray  # (M,) bool: landmarks that any observation constrained (the rest stay put)
    merged_into: np.ndarray  # (M,) int: the landmark a twin's observations went to (-1: none); a twin's place
    # in `landmarks` is that landmark's
    associations: int  # observations used
    iterations: int
    cost_before: float
    cost_after: float


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _whiten(cov: np.ndarray) -> np.ndarray:
    """L^-1 for each covariance (..., d, d) = L L' (a residual times it has unit covariance)."""
    d = cov.shape[-1]
    sym = 0.5 * (cov + np.swapaxes(cov, -1, -2)) + np.eye(d) * 1e-12
    return np.linalg.inv(np.linalg.cholesky(sym))


def associate(poses: np.ndarray, frame_of: np.ndarray, z: np.ndarray, z_cov: np.ndarray, z_colour: np.ndarray,
              lm: np.ndarray, lm_cov: np.ndarray, lm_colour: np.ndarray, cfg: SmootherConfig) -> np.ndarray:
    """Landmark index per observation (-1: none inside the gate). Observation i was made from
    poses[frame_of[i]], in the car frame."""
    n = len(z)
    out = np.full(n, -1, np.int64)
    if n == 0 or len(lm) == 0:
        return out
    p = poses[frame_of]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    rot = np.empty((n, 2, 2))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
    world = p[:, :2] + np.einsum("nij,nj->ni", rot, z)
    k = min(3, len(lm))
    dist, idx = cKDTree(lm).query(world, k=k, distance_upper_bound=cfg.assoc_radius_m)
    dist, idx = dist.reshape(n, k), idx.reshape(n, k)
    rng2 = np.einsum("ni,ni->n", z, z)
    cov_w = rot @ z_cov @ np.swapaxes(rot, 1, 2)
    cov_w = cov_w + np.eye(2) * (cfg.pose_sd_m ** 2 + rng2 * cfg.pose_sd_rad ** 2)[:, None, None]
    best = np.full(n, np.inf)
    for j in range(k):
        ok = np.isfinite(dist[:, j])
        li = np.where(ok, idx[:, j], 0)
        col_ok = (z_colour == UNKNOWN) | (lm_colour[li] == UNKNOWN) | (lm_colour[li] == z_colour)
        ok &= col_ok
        tot = cov_w + lm_cov[li]
        det = tot[:, 0, 0] * tot[:, 1, 1] - tot[:, 0, 1] * tot[:, 1, 0]
        d = world - lm[li]
        m2 = (tot[:, 1, 1] * d[:, 0] ** 2 - 2 * tot[:, 0, 1] * d[:, 0] * d[:, 1] + tot[:, 0, 0] * d[:, 1] ** 2) / det
        take = ok & (m2 < cfg.assoc_chi2) & (m2 < best)
        best[take] = m2[take]
        out[take] = li[take]
    return out


def solve(poses: np.ndarray, odo: np.ndarray, odo_cov: np.ndarray, frame_of: np.ndarray, z: np.ndarray,
          z_cov: np.ndarray, z_colour: np.ndarray, lm: np.ndarray, lm_cov: np.ndarray, lm_colour: np.ndarray,
          cfg: SmootherConfig = SmootherConfig(), assoc: np.ndarray | None = None) -> SmoothResult:
    """Smooth a path and its map.

    poses (K, 3): the filter's estimate at each frame (the initial guess; pose 0 is held).
    odo (K-1, 3), odo_cov (K-1, 3, 3): motion from frame k to k+1 in frame k's coordinates.
    frame_of (N,), z (N, 2), z_cov (N, 2, 2), z_colour (N,): every observation, car frame.
    lm (M, 2), lm_cov (M, 2, 2), lm_colour (M,): the map to smooth (the filter's best particle's).
    assoc (N,): the landmark of each observation (-1: none), given instead of found (`slam eval
    --oracle` gives the truth's); then no twins are merged.
    """
    kf, m = len(poses), len(lm)
    x = np.array(poses, float)
    l = np.array(lm, float)
    if assoc is None:
        a = associate(x, frame_of, z, z_cov, z_colour, l, lm_cov, lm_colour, cfg)
        merged_into = merge_twins(a, frame_of, l, lm_colour, cfg.twin_radius_m)
    else:
        a = np.asarray(assoc, np.int64)
        if a.shape != (len(z),) or (len(a) and (a.min() < -1 or a.max() >= m)):
            raise ValueError(f"solve: assoc must hold one landmark index in [-1, {m}) per observation")
        merged_into = np.full(m, -1)
    twin_of = merged_into[np.maximum(a, 0)]
    a = np.where((a >= 0) & (twin_of >= 0), twin_of, a)  # a twin's observations go to the landmark it joins
    use = a >= 0
    fo, zz, li = frame_of[use], z[use], a[use]
    wz = _whiten(z_cov[use]) if use.any() else np.zeros((0, 2, 2))
    wo = _whiten(odo_cov) if kf > 1 else np.zeros((0, 3, 3))
    observed = np.zeros(m, bool)
    observed[li] = True
    n_pose, n_var = 3 * kf, 3 * kf + 2 * m
    no, nz = kf - 1, len(zz)
    # pose 0 is held by a stiff prior; landmarks nothing observed by a weak one (the system stays regular)
    free_lm = np.flatnonzero(~observed)

    def residuals(x, l):
        k0, k1 = np.arange(no), np.arange(1, kf)
        c, s = np.cos(x[k0, 2]), np.sin(x[k0, 2])
        dp = x[k1, :2] - x[k0, :2]
        eo = np.column_stack([c * dp[:, 0] + s * dp[:, 1] - odo[:, 0], -s * dp[:, 0] + c * dp[:, 1] - odo[:, 1],
                              _wrap(x[k1, 2] - x[k0, 2] - odo[:, 2])])
        cz, sz = np.cos(x[fo, 2]), np.sin(x[fo, 2])
        dl = l[li] - x[fo, :2]
        ez = np.column_stack([cz * dl[:, 0] + sz * dl[:, 1] - zz[:, 0], -sz * dl[:, 0] + cz * dl[:, 1] - zz[:, 1]])
        return eo, ez, (c, s, dp), (cz, sz, dl)

    def cost(x, l):
        eo, ez, _, _ = residuals(x, l)
        ro = np.einsum("nij,nj->ni", wo, eo)
        rz = np.einsum("nij,nj->ni", wz, ez)
        e = np.sqrt(np.einsum("ni,ni->n", rz, rz))
        hub = np.where(e < cfg.huber, 0.5 * e * e, cfg.huber * (e - 0.5 * cfg.huber))
        return float(0.5 * np.sum(ro * ro) + hub.sum())

    cost0 = cost(x, l)
    it = 0
    for it in range(1, cfg.iterations + 1):
        eo, ez, (c, s, dp), (cz, sz, dl) = residuals(x, l)
        # odometry rows: d e / d (p_k, th_k, p_k+1, th_k+1), 3 x 6 per factor
        jo = np.zeros((no, 3, 6))
        jo[:, 0, 0], jo[:, 0, 1], jo[:, 1, 0], jo[:, 1, 1] = -c, -s, s, -c
        jo[:, 0, 2] = -s * dp[:, 0] + c * dp[:, 1]
        jo[:, 1, 2] = -c * dp[:, 0] - s * dp[:, 1]
        jo[:, 0, 3], jo[:, 0, 4], jo[:, 1, 3], jo[:, 1, 4] = c, s, -s, c
        jo[:, 2, 2], jo[:, 2, 5] = -1.0, 1.0
        jo = wo @ jo
        ro = np.einsum("nij,nj->ni", wo, eo)
        # observation rows: d e / d (p_k, th_k, l_j), 2 x 5 per factor; Huber weights
        jz = np.zeros((nz, 2, 5))
        jz[:, 0, 0], jz[:, 0, 1], jz[:, 1, 0], jz[:, 1, 1] = -cz, -sz, sz, -cz
        jz[:, 0, 2] = -sz * dl[:, 0] + cz * dl[:, 1]
        jz[:, 1, 2] = -cz * dl[:, 0] - sz * dl[:, 1]
        jz[:, 0, 3], jz[:, 0, 4], jz[:, 1, 3], jz[:, 1, 4] = cz, sz, -sz, cz
        rz = np.einsum("nij,nj->ni", wz, ez)
        e = np.sqrt(np.einsum("ni,ni->n", rz, rz))
        hw = np.sqrt(np.where(e < cfg.huber, 1.0, cfg.huber / np.maximum(e, 1e-12)))
        jz = (wz @ jz) * hw[:, None, None]
        rz = rz * hw[:, None]
        # sparse Jacobian
        k0 = np.arange(no)
        col_o = np.concatenate([3 * k0[:, None] + np.arange(3), 3 * (k0 + 1)[:, None] + np.arange(3)], axis=1)
        col_z = np.concatenate([3 * fo[:, None] + np.arange(3), n_pose + 2 * li[:, None] + np.arange(2)], axis=1)
        rows_o = np.arange(3 * no).reshape(no, 3)
        rows_z = 3 * no + np.arange(2 * nz).reshape(nz, 2)
        r_prior = 3 * no + 2 * nz
        rows = [np.broadcast_to(rows_o[:, :, None], jo.shape).ravel(), np.broadcast_to(rows_z[:, :, None], jz.shape).ravel(),
                r_prior + np.arange(3), r_prior + 3 + np.arange(2 * len(free_lm))]
        cols = [np.broadcast_to(col_o[:, None, :], jo.shape).ravel(), np.broadcast_to(col_z[:, None, :], jz.shape).ravel(),
                np.arange(3), (n_pose + 2 * free_lm[:, None] + np.arange(2)).ravel()]
        vals = [jo.ravel(), jz.ravel(), np.full(3, 1e4), np.full(2 * len(free_lm), 1e-3)]
        res = np.concatenate([ro.ravel(), rz.ravel(), 1e4 * (x[0] - poses[0]), np.zeros(2 * len(free_lm))])
        jac = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                            shape=(r_prior + 3 + 2 * len(free_lm), n_var))
        h = (jac.T @ jac).tocsc()
        g = jac.T @ res
        step = spla.spsolve(h, -g)
        if not np.all(np.isfinite(step)):
            break
        x = x + step[:n_pose].reshape(kf, 3)
        x[:, 2] = _wrap(x[:, 2])
        l = l + step[n_pose:].reshape(m, 2)
        if np.max(np.abs(step[:n_pose])) < cfg.tol:
            break
    twin = merged_into >= 0
    l[twin] = l[merged_into[twin]]
    return SmoothResult(poses=x, landmarks=l, observed=observed, merged_into=merged_into, associations=int(use.sum()),
                        iterations=it, cost_before=cost0, cost_after=cost(x, l))


def merge_twins(assoc: np.ndarray, frame_of: np.ndarray, lm: np.ndarray, lm_colour: np.ndarray,
                radius_m: float) -> np.ndarray:
    """For each landmark, the one it is a twin of (-1: none). A camera sees a cone once per frame,
    so two landmarks are one cone mapped twice when they have compatible colours, lie nearer than
    `radius_m`, are both observed, and never had two observations between them in one frame (not
    one each, and not two on either: a landmark that takes two observations in a frame stands for
    two cones, as where cones stand close in a hairpin). Nearest pairs first; the landmark with
    fewer observations goes into the other, whose frames it then adds to for later pairs (three
    copies of one cone become one; a landmark between two real cones joins at most one)."""
    m = len(lm)
    into = np.full(m, -1, np.int64)
    if m < 2 or radius_m <= 0:
        return into
    use = assoc >= 0
    frames: list[set] = [set() for _ in range(m)]
    double = np.zeros(m, bool)  # a frame gave this landmark two observations
    for f, j in zip(frame_of[use].tolist(), assoc[use].tolist()):
        if f in frames[j]:
            double[j] = True
        frames[j].add(f)
    pairs = cKDTree(lm).query_pairs(radius_m, output_type="ndarray")
    if len(pairs) == 0:
        return into
    dist = np.hypot(*(lm[pairs[:, 0]] - lm[pairs[:, 1]]).T)
    root = np.arange(m)
    for i, j in pairs[np.argsort(dist, kind="stable")].tolist():
        while root[i] != i:
            i = int(root[i])
        while root[j] != j:
            j = int(root[j])
        if i == j or double[i] or double[j] or not frames[i] or not frames[j] or not frames[i].isdisjoint(frames[j]):
            continue
        ci, cj = int(lm_colour[i]), int(lm_colour[j])
        if ci != cj and UNKNOWN not in (ci, cj):
            continue
        if len(frames[j]) > len(frames[i]):
            i, j = j, i
        root[j] = i
        frames[i] |= frames[j]
        frames[j] = set()
    for j in range(m):
        r = j
        while root[r] != r:
            r = int(root[r])
        if r != j:
            into[j] = r
    return into


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose a (x, y, th) followed by b given in a's coordinates."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1], a[..., 1] + s * b[..., 0] + c * b[..., 1],
                     _wrap(a[..., 2] + b[..., 2])], axis=-1)


def smooth_frames(est: np.ndarray, odo: np.ndarray, odo_cov: np.ndarray, frame_of: np.ndarray, z: np.ndarray,
                  z_cov: np.ndarray, z_colour: np.ndarray, lm: np.ndarray, lm_cov: np.ndarray, lm_colour: np.ndarray,
                  every: int = 1, cfg: SmootherConfig = SmootherConfig()) -> tuple[np.ndarray, SmoothResult]:
    """`solve` over keyframes: every `every`-th frame (and the last) is a pose of the graph; the
    frames between ride on their keyframe through the odometry, their observations moved into its
    coordinates. est (K, 3) the filter's pose per frame; odo[f], odo_cov[f] the motion from frame
    f - 1 to f in f - 1's coordinates (odo[0] unused). Returns every frame's smoothed pose."""
    k = len(est)
    every = max(1, int(every))
    if every == 1:  # every frame a pose: nothing to compound (the same numbers as the loop below gives)
        res = solve(est, odo[1:], odo_cov[1:] + np.diag([1e-10, 1e-10, 1e-12]), frame_of, z, z_cov, z_colour,
                    lm, lm_cov, lm_colour, cfg)
        poses = res.poses.copy()
        poses[:, 2] = _wrap(poses[:, 2])
        return poses, res
    is_kf = np.zeros(k, bool)
    is_kf[::every] = True
    is_kf[-1] = True
    owner = np.cumsum(is_kf) - 1  # keyframe index of each frame
    rel_of = np.zeros((k, 3))
    rel_cov = np.zeros((k, 3, 3))
    kodo, kcov = [], []
    rel, cov = np.zeros(3), np.zeros((3, 3))
    for f in range(1, k):
        # rel (+) odo[f], first-order covariance compounding
        c, s = np.cos(rel[2]), np.sin(rel[2])
        d = odo[f]
        j1 = np.array([[1.0, 0.0, -s * d[0] - c * d[1]], [0.0, 1.0, c * d[0] - s * d[1]], [0.0, 0.0, 1.0]])
        j2 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        cov = j1 @ cov @ j1.T + j2 @ odo_cov[f] @ j2.T
        rel = np.array([rel[0] + c * d[0] - s * d[1], rel[1] + s * d[0] + c * d[1], rel[2] + d[2]])
        if is_kf[f]:
            kodo.append(rel)
            kcov.append(cov + np.diag([1e-10, 1e-10, 1e-12]))
            rel, cov = np.zeros(3), np.zeros((3, 3))
        rel_of[f] = rel
        rel_cov[f] = cov
    r = rel_of[frame_of]
    c, s = np.cos(r[:, 2]), np.sin(r[:, 2])
    rot = np.empty((len(r), 2, 2))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
    rz = np.einsum("nij,nj->ni", rot, z)
    zk = r[:, :2] + rz
    # the observation in keyframe coordinates carries the odometry's uncertainty since the keyframe:
    # d zk / d rel = [I | dR/dth z]
    jr = np.zeros((len(r), 2, 3))
    jr[:, 0, 0] = jr[:, 1, 1] = 1.0
    jr[:, 0, 2], jr[:, 1, 2] = -rz[:, 1], rz[:, 0]
    ck = rot @ z_cov @ np.swapaxes(rot, 1, 2) + jr @ rel_cov[frame_of] @ np.swapaxes(jr, 1, 2)
    res = solve(est[is_kf], np.array(kodo).reshape(-1, 3), np.array(kcov).reshape(-1, 3, 3), owner[frame_of], zk, ck,
                z_colour, lm, lm_cov, lm_colour, cfg)
    return _compose(res.poses[owner], rel_of), res
