"""The FastSLAM 2.0 association and proposal step compiled with numba: the same equations as the
numpy path in `edge/slam/fastslam.py` (which stays as the reference and the fallback where numba is
missing), per particle and per observation in one compiled loop instead of one numpy pass per
observation over all particles.

For each particle, observations in frame order: the `kk` nearest compatible landmarks (colour,
not yet used in this frame) among the near slots are the candidates; the one with the least
Mahalanobis distance (pose uncertainty included) is the match if it is inside the gate. A match
refines the particle's pose proposal (Sigma = (Hx' S^-1 Hx + Sigma^-1)^-1, mu += Sigma Hx' S^-1 nu)
and multiplies its weight by the likelihood; a miss weighs the new-landmark threshold and, beyond
it, marks a new landmark (-2). Before its observations, a particle near landmarks it last saw long
ago runs the loop-closure search (`_closure_correction`), which may move its prior onto them; after
a match, a twin of the matched landmark inside the same gate is merged away.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - the car's base install has it; the numpy path remains
    HAVE_NUMBA = False

LOG_2PI_SQ = math.log((2.0 * math.pi) ** 2)
CLOSURE_CHI2 = 11.34  # 3 dof, 99 %: how far (in drift sd) a loop-closure correction may move the pose


class Settings(NamedTuple):
    """The filter's settings the kernels read (SlamConfig's names), one record numba passes by value.
    Built once per filter with the types fixed, so a TOML `9` for a float never recompiles a kernel."""
    unknown: int  # the colour code of an unknown cone
    gate_chi2: float
    new_landmark_chi2: float
    merge_chi2: float
    loop_closure_after_m: float
    drift_pos_frac: float
    drift_heading_radpm: float
    drift_max_pos_m: float
    drift_max_heading_rad: float
    loop_closure_min_obs: int
    existence_seen: float
    existence_missed: float
    existence_min: float
    max_view_m: float  # existence: a cone nearer than this (and beyond min_range_m, inside half_fov_rad) is in view
    min_range_m: float
    half_fov_rad: float

    @classmethod
    def of(cls, cfg, unknown: int) -> "Settings":
        """The record for a SlamConfig."""
        f = float
        return cls(int(unknown), f(cfg.gate_chi2), f(cfg.new_landmark_chi2), f(cfg.merge_chi2),
                   f(cfg.loop_closure_after_m), f(cfg.drift_pos_frac), f(cfg.drift_heading_radpm), f(cfg.drift_max_pos_m),
                   f(cfg.drift_max_heading_rad), int(cfg.loop_closure_min_obs), f(cfg.existence_seen),
                   f(cfg.existence_missed), f(cfg.existence_min), 0.9 * f(cfg.max_range_m), f(cfg.min_range_m),
                   f(cfg.half_fov_rad))


class Landmarks(NamedTuple):
    """Every particle's map, (particles, slots, ...) arrays the kernels update in place."""
    xy: np.ndarray  # (N, M, 2) mean
    cov: np.ndarray  # (N, M, 2, 2)
    colour: np.ndarray  # (N, M) int8 colour code
    seen: np.ndarray  # (N, M) int32 times matched
    exist: np.ndarray  # (N, M) existence count
    active: np.ndarray  # (N, M) bool: the slot holds a landmark
    last: np.ndarray  # (N, M) time last matched or created
    odo: np.ndarray  # (N, M) odometer when last matched or created


def _predict_obs(c, s, px, py, lx, ly, p00, p01, p10, p11, r00, r01, r10, r11):  # pragma: no cover - compiled
    """A landmark (lx, ly; covariance P) seen from the pose (px, py, heading with cos c, sin s): the
    expected observation zh = Hm (l - p), Hm P and the innovation covariance S = Hm P Hm' + R, with
    Hm = R(heading)' = [[c, s], [-s, c]]."""
    dx, dy = lx - px, ly - py
    zh0 = c * dx + s * dy
    zh1 = -s * dx + c * dy
    a00 = c * p00 + s * p10
    a01 = c * p01 + s * p11
    a10 = -s * p00 + c * p10
    a11 = -s * p01 + c * p11
    S00 = a00 * c + a01 * s + r00
    S01 = -a00 * s + a01 * c + r01
    S10 = a10 * c + a11 * s + r10
    S11 = -a10 * s + a11 * c + r11
    return zh0, zh1, a00, a01, a10, a11, S00, S01, S10, S11


def _k_smallest(e2, kk, cand, cande):  # pragma: no cover - compiled
    """The kk smallest of e2 (indices in cand, values in cande, ascending): insertion into a short
    sorted list."""
    for a in range(kk):
        cand[a] = -1
        cande[a] = np.inf
    filled = 0
    for q in range(e2.shape[0]):
        v = e2[q]
        if filled < kk:
            pos = filled
            filled += 1
        elif v < cande[kk - 1]:
            pos = kk - 1
        else:
            continue
        while pos > 0 and cande[pos - 1] > v:
            cande[pos] = cande[pos - 1]
            cand[pos] = cand[pos - 1]
            pos -= 1
        cande[pos] = v
        cand[pos] = q


def _with_pose_cov(S00, S01, S10, S11, c, s, zh0, zh1, sg):  # pragma: no cover - compiled
    """L = S + Hx sg Hx' with Hx = [[-c, -s, zh1], [s, -c, -zh0]]: the innovation covariance with the
    pose's uncertainty sg (3x3) in it."""
    h0 = (-c, -s, zh1)
    h1 = (s, -c, -zh0)
    L00 = S00
    L01 = S01
    L10 = S10
    L11 = S11
    for u in range(3):
        for w in range(3):
            sv = sg[u, w]
            L00 += h0[u] * sv * h0[w]
            L01 += h0[u] * sv * h1[w]
            L10 += h1[u] * sv * h0[w]
            L11 += h1[u] * sv * h1[w]
    return L00, L01, L10, L11


def _mahalanobis(c, s, px, py, lx, ly, p00, p01, p10, p11, r00, r01, r10, r11, z0, z1, sg):  # pragma: no cover - compiled
    """d2 and det of L = Hm P Hm' + R + Hx sg Hx' for one landmark seen from one pose."""
    zh0, zh1, _, _, _, _, S00, S01, S10, S11 = _predict_obs(c, s, px, py, lx, ly, p00, p01, p10, p11, r00, r01, r10, r11)
    nu0, nu1 = z0 - zh0, z1 - zh1
    L00, L01, L10, L11 = _with_pose_cov(S00, S01, S10, S11, c, s, zh0, zh1, sg)
    ldet = L00 * L11 - L01 * L10
    return (nu0 * (L11 * nu0 - L01 * nu1) + nu1 * (-L10 * nu0 + L00 * nu1)) / ldet, ldet


def _closure_correction(i, mu, sig, lmk, slots, ncol, xy, cov, colour, kk, odo_now, st,
                        work):  # pragma: no cover - compiled
    """Loop closure for particle i: a rigid correction of its pose prior when it comes back to
    landmarks it last saw long ago (`slots`, colours `ncol`: its near landmarks last matched more
    than the configured distance of driving ago, the only ones searched) with more drift than its
    own proposal covariance knows of. Writes (dx, dy, dheading) into corr and returns True if found.

    1. Hits: observations that no old candidate matches inside the gate at the particle's own
       proposal covariance, but one does once the drift accrued since it was last seen is added
       (position sd min(pos_frac * d, max_pos), heading sd min(head_per_m * d, max_head)). A recent
       landmark may explain the observation meanwhile: the copy of an old cone that the drifted
       particle mapped a moment ago.
    2. Consensus: every pair of hits proposes a rotation about the car and a translation that maps
       its observations onto its landmarks; the proposal that brings the most hits inside the gate
       at the observation noise alone wins, and it must bring at least `min_obs`. Along a row of
       evenly spaced cones a single hit could match the neighbouring cone; several hits that agree
       on one rigid correction rarely do. A proposal must also be one the drift could have made:
       inside chi-square CLOSURE_CHI2 (3 dof) of the drift sd at the hits' mean distance since they
       were last seen. A large turn found among a few hits is a match to the wrong cones.

    `work` holds the caller's scratch arrays (e2, cand, cande, sg, hz, hl, hc, corr)."""
    lm, lm_cov, lm_odo = lmk.xy, lmk.cov, lmk.odo
    unknown, gate, min_obs = st.unknown, st.gate_chi2, st.loop_closure_min_obs
    pos_frac, head_per_m = st.drift_pos_frac, st.drift_heading_radpm
    max_pos, max_head = st.drift_max_pos_m, st.drift_max_heading_rad
    e2, cand, cande, sg, hz, hl, hc, corr = work
    ns = slots.shape[0]
    c, s = math.cos(mu[i, 2]), math.sin(mu[i, 2])
    px, py = mu[i, 0], mu[i, 1]
    nh = 0
    ds_sum = 0.0
    for j in range(xy.shape[0]):
        z0, z1 = xy[j, 0], xy[j, 1]
        zwx = px + c * z0 - s * z1
        zwy = py + s * z0 + c * z1
        oc = colour[j]
        for q in range(ns):
            lc = ncol[q]
            if oc == unknown or lc == oc or lc == unknown:
                sl = slots[q]
                dx = lm[i, sl, 0] - zwx
                dy = lm[i, sl, 1] - zwy
                e2[q] = dx * dx + dy * dy
            else:
                e2[q] = np.inf
        _k_smallest(e2, kk, cand, cande)
        explained = False
        best_sl = -1
        best_ds = 0.0
        d2_hit = np.inf
        for a in range(kk):
            q = cand[a]
            if q < 0 or not math.isfinite(cande[a]):
                continue
            sl = slots[q]
            d2, _ = _mahalanobis(c, s, px, py, lm[i, sl, 0], lm[i, sl, 1], lm_cov[i, sl, 0, 0],
                                 lm_cov[i, sl, 0, 1], lm_cov[i, sl, 1, 0], lm_cov[i, sl, 1, 1], cov[j, 0, 0], cov[j, 0, 1],
                                 cov[j, 1, 0], cov[j, 1, 1], z0, z1, sig[i])
            if d2 < gate:
                explained = True  # an old landmark that gates unaided: no drift to correct
                break
            ds = odo_now - lm_odo[i, sl]
            sp, sh = min(pos_frac * ds, max_pos), min(head_per_m * ds, max_head)
            for u in range(3):
                for w in range(3):
                    sg[u, w] = sig[i, u, w]
            sg[0, 0] += sp * sp
            sg[1, 1] += sp * sp
            sg[2, 2] += sh * sh
            d2i, _ = _mahalanobis(c, s, px, py, lm[i, sl, 0], lm[i, sl, 1], lm_cov[i, sl, 0, 0],
                                  lm_cov[i, sl, 0, 1], lm_cov[i, sl, 1, 0], lm_cov[i, sl, 1, 1], cov[j, 0, 0],
                                  cov[j, 0, 1], cov[j, 1, 0], cov[j, 1, 1], z0, z1, sg)
            if d2i < gate and d2i < d2_hit:
                d2_hit, best_sl, best_ds = d2i, sl, ds
        if not explained and best_sl >= 0:
            hz[nh, 0], hz[nh, 1] = z0, z1  # car frame
            hl[nh, 0], hl[nh, 1] = lm[i, best_sl, 0], lm[i, best_sl, 1]
            hc[nh] = j
            ds_sum += best_ds
            nh += 1
    if nh < min_obs:
        return False
    # the drift a correction may remove: the model's sd at the hits' mean distance since last seen
    ds_mean = ds_sum / nh
    sp2 = max(min(pos_frac * ds_mean, max_pos), 1e-6) ** 2
    sh2 = max(min(head_per_m * ds_mean, max_head), 1e-9) ** 2
    best_in = 0
    best_t0 = best_t1 = best_r = 0.0
    for a in range(nh):
        for b in range(a + 1, nh):
            # heading that turns the observed baseline (a -> b) onto the mapped one
            ozx, ozy = hz[b, 0] - hz[a, 0], hz[b, 1] - hz[a, 1]
            olx, oly = hl[b, 0] - hl[a, 0], hl[b, 1] - hl[a, 1]
            if ozx * ozx + ozy * ozy < 1e-6:
                continue
            th = math.atan2(oly, olx) - math.atan2(ozy * c + ozx * s, ozx * c - ozy * s)
            th = (th + math.pi) % (2.0 * math.pi) - math.pi
            if th * th > CLOSURE_CHI2 * sh2:
                continue  # the turn alone is past the bound below: no need to count its inliers
            n_in, t0, t1 = _consensus(mu[i, 2] + th, hz, hl, hc, nh, cov, a, b, gate)
            if ((t0 - px) ** 2 + (t1 - py) ** 2) / sp2 + th * th / sh2 > CLOSURE_CHI2:
                continue  # more than that drift could have made: a match to the wrong cones
            if n_in > best_in:
                best_in, best_t0, best_t1, best_r = n_in, t0, t1, th
    if best_in < min_obs:
        return False
    corr[0], corr[1], corr[2] = best_t0 - px, best_t1 - py, best_r
    return True


def _consensus(th, hz, hl, hc, nh, cov, a, b, gate):  # pragma: no cover - compiled
    """The car position that puts hits a and b onto their landmarks at heading th (the mean of the
    two positions it gives), and how many of all hits then fall inside the gate (observation noise
    only: the correction is meant to leave no drift)."""
    c, s = math.cos(th), math.sin(th)
    t0 = 0.5 * ((hl[a, 0] - (c * hz[a, 0] - s * hz[a, 1])) + (hl[b, 0] - (c * hz[b, 0] - s * hz[b, 1])))
    t1 = 0.5 * ((hl[a, 1] - (s * hz[a, 0] + c * hz[a, 1])) + (hl[b, 1] - (s * hz[b, 0] + c * hz[b, 1])))
    n_in = 0
    for k in range(nh):
        j = hc[k]
        # residual in the car frame against R' (l - p), at the observation's covariance
        dx, dy = hl[k, 0] - t0, hl[k, 1] - t1
        zh0, zh1 = c * dx + s * dy, -s * dx + c * dy
        nu0, nu1 = hz[k, 0] - zh0, hz[k, 1] - zh1
        S00, S01, S10, S11 = cov[j, 0, 0], cov[j, 0, 1], cov[j, 1, 0], cov[j, 1, 1]
        det = S00 * S11 - S01 * S10
        d2 = (nu0 * (S11 * nu0 - S01 * nu1) + nu1 * (-S10 * nu0 + S00 * nu1)) / det
        if d2 < gate:
            n_in += 1
    return n_in, t0, t1


def _associate(mu, sig, lmk, slots, xy, cov, colour, kk, odo_now, st, logw, matched, used, closures,
               merged):  # pragma: no cover - compiled
    """FastSLAM 2.0's proposal and data association for every particle (the module docstring):
    refines mu and sig in place, adds to logw, writes matched (K, N: landmark slot, -1 none, -2 new)
    and used, marks closures (a loop closure moved the particle's prior) and counts merged twins."""
    lm, lm_cov, lm_colour, active, lm_odo, lm_seen = lmk.xy, lmk.cov, lmk.colour, lmk.active, lmk.odo, lmk.seen
    unknown, gate, new_chi2, merge_chi2 = st.unknown, st.gate_chi2, st.new_landmark_chi2, st.merge_chi2
    old_after_m = st.loop_closure_after_m
    n = mu.shape[0]
    nobs = xy.shape[0]
    ns = slots.shape[0]
    taken = np.zeros(ns, np.bool_)
    e2 = np.empty(ns)
    cand = np.empty(max(kk, 1), np.int64)
    cande = np.empty(max(kk, 1))
    cd2 = np.empty(max(kk, 1))
    inv_sig = np.empty((3, 3))
    new_sig = np.empty((3, 3))
    h = np.empty((2, 3))
    # this particle's near landmarks, gathered once into contiguous arrays for the per-observation scan
    nx = np.empty(ns)
    ny = np.empty(ns)
    ncol = np.empty(ns, np.int64)
    nact = np.empty(ns, np.bool_)
    sg = np.empty((3, 3))
    old_slots = np.empty(ns, np.int64)  # this particle's near landmarks last seen long ago
    old_col = np.empty(ns, np.int64)
    hz = np.empty((nobs, 2))  # loop-closure hits: observation (car frame), landmark (map), observation index
    hl = np.empty((nobs, 2))
    hc = np.empty(nobs, np.int64)
    corr = np.zeros(3)
    miss_ws = np.empty(nobs)  # the new-landmark weight of each observation (the same in every particle)
    for j in range(nobs):
        r_det = cov[j, 0, 0] * cov[j, 1, 1] - cov[j, 0, 1] * cov[j, 1, 0]
        miss_ws[j] = -0.5 * (new_chi2 + LOG_2PI_SQ + math.log(r_det))
    for i in range(n):
        taken[:] = False
        for q in range(ns):
            sl = slots[q]
            nx[q] = lm[i, sl, 0]
            ny[q] = lm[i, sl, 1]
            ncol[q] = lm_colour[i, sl]
            nact[q] = active[i, sl]
        n_old = 0
        if old_after_m > 0.0 and kk > 0:
            for q in range(ns):
                if nact[q] and odo_now - lm_odo[i, slots[q]] > old_after_m:
                    old_slots[n_old] = slots[q]
                    old_col[n_old] = ncol[q]
                    n_old += 1
        if n_old > 0:
            if _closure_correction(i, mu, sig, lmk, old_slots[:n_old], old_col[:n_old], xy, cov, colour,
                                   min(kk, n_old), odo_now, st, (e2[:n_old], cand, cande, sg, hz, hl, hc, corr)):
                # the prior moves onto the old map; its covariance grows by a quarter of the step
                mu[i, 0] += corr[0]
                mu[i, 1] += corr[1]
                mu[i, 2] += corr[2]
                sig[i, 0, 0] += (0.25 * corr[0]) ** 2
                sig[i, 1, 1] += (0.25 * corr[1]) ** 2
                sig[i, 2, 2] += (0.25 * corr[2]) ** 2
                closures[i] = True
        for j in range(nobs):
            z0, z1 = xy[j, 0], xy[j, 1]
            r00, r01, r10, r11 = cov[j, 0, 0], cov[j, 0, 1], cov[j, 1, 0], cov[j, 1, 1]
            miss_w = miss_ws[j]
            if kk == 0:
                matched[j, i] = -2
                logw[i] += miss_w
                continue
            c, s = math.cos(mu[i, 2]), math.sin(mu[i, 2])
            zwx = mu[i, 0] + c * z0 - s * z1
            zwy = mu[i, 1] + s * z0 + c * z1
            oc = colour[j]
            for q in range(ns):
                lc = ncol[q]
                if nact[q] and not taken[q] and (oc == unknown or lc == oc or lc == unknown):
                    dx = nx[q] - zwx
                    dy = ny[q] - zwy
                    e2[q] = dx * dx + dy * dy
                else:
                    e2[q] = np.inf
            _k_smallest(e2, kk, cand, cande)
            best_d2 = np.inf
            best_q = -1
            b_s00 = b_s01 = b_s10 = b_s11 = 0.0
            b_nu0 = b_nu1 = b_ldet = 0.0
            b_zh0 = b_zh1 = 0.0
            for a in range(kk):
                q = cand[a]
                if q < 0 or not math.isfinite(cande[a]):
                    continue
                sl = slots[q]
                zh0, zh1, _, _, _, _, S00, S01, S10, S11 = _predict_obs(
                    c, s, mu[i, 0], mu[i, 1], lm[i, sl, 0], lm[i, sl, 1], lm_cov[i, sl, 0, 0], lm_cov[i, sl, 0, 1],
                    lm_cov[i, sl, 1, 0], lm_cov[i, sl, 1, 1], r00, r01, r10, r11)
                nu0, nu1 = z0 - zh0, z1 - zh1
                L00, L01, L10, L11 = _with_pose_cov(S00, S01, S10, S11, c, s, zh0, zh1, sig[i])
                ldet = L00 * L11 - L01 * L10
                d2 = (nu0 * (L11 * nu0 - L01 * nu1) + nu1 * (-L10 * nu0 + L00 * nu1)) / ldet
                cd2[a] = d2
                if d2 < best_d2:
                    best_d2, best_q = d2, q
                    b_s00, b_s01, b_s10, b_s11 = S00, S01, S10, S11
                    b_nu0, b_nu1, b_ldet = nu0, nu1, ldet
                    b_zh0, b_zh1 = zh0, zh1
            if best_q >= 0 and best_d2 < gate:
                sdet = b_s00 * b_s11 - b_s01 * b_s10
                i00, i01, i10, i11 = b_s11 / sdet, -b_s01 / sdet, -b_s10 / sdet, b_s00 / sdet
                h[0, 0], h[0, 1], h[0, 2] = -c, -s, b_zh1
                h[1, 0], h[1, 1], h[1, 2] = s, -c, -b_zh0
                # Sigma^-1 + Hx' S^-1 Hx
                _inv3(sig[i], inv_sig)
                for u in range(3):
                    for w in range(3):
                        inv_sig[u, w] += (h[0, u] * (i00 * h[0, w] + i01 * h[1, w]) + h[1, u] * (i10 * h[0, w] + i11 * h[1, w]))
                _inv3(inv_sig, new_sig)
                # gain = new_sig Hx' S^-1 (3x2); mu += gain nu
                sn0 = i00 * b_nu0 + i01 * b_nu1
                sn1 = i10 * b_nu0 + i11 * b_nu1
                for u in range(3):
                    acc = 0.0
                    for w in range(3):
                        acc += new_sig[u, w] * (h[0, w] * sn0 + h[1, w] * sn1)
                    mu[i, u] += acc
                sig[i] = new_sig
                logw[i] += -0.5 * (best_d2 + LOG_2PI_SQ + math.log(b_ldet))
                sl = slots[best_q]
                win_q = best_q
                if merge_chi2 > 0.0:
                    # two landmarks of compatible colour inside this observation's gate that are one
                    # point by their own covariances: the same cone mapped twice (a drifted pose
                    # mapped it again before a loop closure moved it back). The one seen fewer times goes.
                    for a in range(kk):
                        q = cand[a]
                        if q < 0 or q == best_q or not math.isfinite(cande[a]) or not cd2[a] < gate or not nact[q]:
                            continue
                        sb = slots[q]
                        wq = slots[win_q]
                        cw, cb = lm_colour[i, wq], lm_colour[i, sb]
                        if cw != cb and cw != unknown and cb != unknown:
                            continue  # a blue and a yellow landmark stay two: the wrong one fades unmatched
                        dx, dy = lm[i, wq, 0] - lm[i, sb, 0], lm[i, wq, 1] - lm[i, sb, 1]
                        P00 = lm_cov[i, wq, 0, 0] + lm_cov[i, sb, 0, 0]
                        P01 = lm_cov[i, wq, 0, 1] + lm_cov[i, sb, 0, 1]
                        P10 = lm_cov[i, wq, 1, 0] + lm_cov[i, sb, 1, 0]
                        P11 = lm_cov[i, wq, 1, 1] + lm_cov[i, sb, 1, 1]
                        pdet = P00 * P11 - P01 * P10
                        if (dx * (P11 * dx - P01 * dy) + dy * (-P10 * dx + P00 * dy)) / pdet < merge_chi2:
                            if lm_seen[i, sb] > lm_seen[i, wq]:
                                lose_q, win_q = win_q, q
                            else:
                                lose_q = q
                            active[i, slots[lose_q]] = False
                            nact[lose_q] = False
                            merged[i] += 1
                sl = slots[win_q]
                matched[j, i] = sl
                used[i, sl] = True
                taken[win_q] = True
                taken[best_q] = True
            else:
                logw[i] += miss_w
                if best_d2 > new_chi2:
                    matched[j, i] = -2


def _inv3(a, out):  # pragma: no cover - compiled
    det = (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
           + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))
    out[0, 0] = (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) / det
    out[0, 1] = (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) / det
    out[0, 2] = (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) / det
    out[1, 0] = (a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]) / det
    out[1, 1] = (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) / det
    out[1, 2] = (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) / det
    out[2, 0] = (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]) / det
    out[2, 1] = (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) / det
    out[2, 2] = (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) / det


def _update_landmarks(pose, lmk, used, xy, cov, colour, matched, st):  # pragma: no cover - compiled
    """Landmark EKFs at the sampled poses (matched >= 0) and new landmarks in the first free slot
    (matched == -2); the caller has made room. Returns the number of new landmarks."""
    lm, lm_cov, lm_colour, lm_seen, lm_exist, active = lmk.xy, lmk.cov, lmk.colour, lmk.seen, lmk.exist, lmk.active
    unknown, existence_seen = st.unknown, st.existence_seen
    n = pose.shape[0]
    m = lm.shape[1]
    added = 0
    for i in range(n):
        c, s = math.cos(pose[i, 2]), math.sin(pose[i, 2])
        free = 0
        for j in range(xy.shape[0]):
            k = matched[j, i]
            z0, z1 = xy[j, 0], xy[j, 1]
            r00, r01, r10, r11 = cov[j, 0, 0], cov[j, 0, 1], cov[j, 1, 0], cov[j, 1, 1]
            if k >= 0:
                p00, p01, p10, p11 = lm_cov[i, k, 0, 0], lm_cov[i, k, 0, 1], lm_cov[i, k, 1, 0], lm_cov[i, k, 1, 1]
                zh0, zh1, a00, a01, a10, a11, S00, S01, S10, S11 = _predict_obs(
                    c, s, pose[i, 0], pose[i, 1], lm[i, k, 0], lm[i, k, 1], p00, p01, p10, p11, r00, r01, r10, r11)
                # K = P Hm' S^-1
                det = S00 * S11 - S01 * S10
                i00, i01, i10, i11 = S11 / det, -S01 / det, -S10 / det, S00 / det
                # P hm' = (hm P')' ; with P symmetric: b = P hm'
                b00 = p00 * c + p01 * s
                b01 = -p00 * s + p01 * c
                b10 = p10 * c + p11 * s
                b11 = -p10 * s + p11 * c
                g00 = b00 * i00 + b01 * i10
                g01 = b00 * i01 + b01 * i11
                g10 = b10 * i00 + b11 * i10
                g11 = b10 * i01 + b11 * i11
                nu0, nu1 = z0 - zh0, z1 - zh1
                lm[i, k, 0] += g00 * nu0 + g01 * nu1
                lm[i, k, 1] += g10 * nu0 + g11 * nu1
                # P - K hm P ; hm P = a
                lm_cov[i, k, 0, 0] = p00 - (g00 * a00 + g01 * a10)
                lm_cov[i, k, 0, 1] = p01 - (g00 * a01 + g01 * a11)
                lm_cov[i, k, 1, 0] = p10 - (g10 * a00 + g11 * a10)
                lm_cov[i, k, 1, 1] = p11 - (g10 * a01 + g11 * a11)
                lm_seen[i, k] += 1
                lm_exist[i, k] += existence_seen
                if colour[j] != unknown and lm_colour[i, k] == unknown:
                    lm_colour[i, k] = colour[j]
            elif k == -2:
                while free < m and active[i, free]:
                    free += 1
                if free >= m:
                    continue  # the caller grows the map first; never reached
                lm[i, free, 0] = pose[i, 0] + c * z0 - s * z1
                lm[i, free, 1] = pose[i, 1] + s * z0 + c * z1
                # R r R'
                q00 = c * r00 - s * r10
                q01 = c * r01 - s * r11
                q10 = s * r00 + c * r10
                q11 = s * r01 + c * r11
                lm_cov[i, free, 0, 0] = q00 * c - q01 * s
                lm_cov[i, free, 0, 1] = q00 * s + q01 * c
                lm_cov[i, free, 1, 0] = q10 * c - q11 * s
                lm_cov[i, free, 1, 1] = q10 * s + q11 * c
                lm_colour[i, free] = colour[j]
                lm_seen[i, free] = 1
                lm_exist[i, free] = existence_seen
                active[i, free] = True
                used[i, free] = True
                added += 1
    return added


def _existence(pose, lmk, used, slots, t, has_t, odo_now, st):  # pragma: no cover - compiled
    """Existence counts after a frame: near landmarks in view that nothing matched lose
    `existence_missed`, those below `existence_min` are deleted (returns how many); matched ones get
    the frame time and the odometer reading. The same as the numpy lines in `FastSlam._update_landmarks`."""
    lm, active, lm_exist, lm_last, lm_odo = lmk.xy, lmk.active, lmk.exist, lmk.last, lmk.odo
    max_view_m, min_range_m, half_fov_rad = st.max_view_m, st.min_range_m, st.half_fov_rad
    missed_cost, exist_min = st.existence_missed, st.existence_min
    n = pose.shape[0]
    m = lm.shape[1]
    deleted = 0
    for i in range(n):
        c, s = math.cos(pose[i, 2]), math.sin(pose[i, 2])
        for k in range(m):
            if used[i, k]:
                lm_odo[i, k] = odo_now
                if has_t:
                    lm_last[i, k] = t
        for q in range(slots.shape[0]):
            sl = slots[q]
            if not active[i, sl]:
                continue
            dx, dy = lm[i, sl, 0] - pose[i, 0], lm[i, sl, 1] - pose[i, 1]
            fwd = c * dx + s * dy
            left = -s * dx + c * dy
            rng_m = math.hypot(fwd, left)
            if (not used[i, sl]) and rng_m < max_view_m and rng_m > min_range_m and abs(math.atan2(left, fwd)) < half_fov_rad:
                lm_exist[i, sl] -= missed_cost
            if lm_exist[i, sl] < exist_min:
                active[i, sl] = False
                deleted += 1
    return deleted


def _near_slots(lm, active, mu, reach2, out):  # pragma: no cover - compiled
    """The numpy path's prefilter in one pass: the slots (ascending, into `out`; returns how many)
    holding a landmark that some particle has active within `reach2` (squared) of its proposal mean."""
    n, cap = active.shape
    k = 0
    for j in range(cap):
        for i in range(n):
            if active[i, j]:
                dx = lm[i, j, 0] - mu[i, 0]
                dy = lm[i, j, 1] - mu[i, 1]
                if dx**2 + dy**2 < reach2:
                    out[k] = j
                    k += 1
                    break
    return k


closure_correction_py = _closure_correction  # the numpy reference calls it per particle, as Python

if HAVE_NUMBA:
    existence = numba.njit(cache=True, fastmath=False)(_existence)
    _inv3 = numba.njit(cache=True, fastmath=False)(_inv3)
    _predict_obs = numba.njit(cache=True, fastmath=False, inline="always")(_predict_obs)
    _with_pose_cov = numba.njit(cache=True, fastmath=False, inline="always")(_with_pose_cov)
    _k_smallest = numba.njit(cache=True, fastmath=False)(_k_smallest)
    _mahalanobis = numba.njit(cache=True, fastmath=False)(_mahalanobis)
    _consensus = numba.njit(cache=True, fastmath=False)(_consensus)
    _closure_correction = numba.njit(cache=True, fastmath=False)(_closure_correction)
    associate = numba.njit(cache=True, fastmath=False)(_associate)
    update_landmarks = numba.njit(cache=True, fastmath=False)(_update_landmarks)
    near_slots = numba.njit(cache=True, fastmath=False)(_near_slots)
else:  # pragma: no cover
    associate = update_landmarks = existence = near_slots = None
