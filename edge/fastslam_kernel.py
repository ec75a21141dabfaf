"""The FastSLAM 2.0 association and proposal step compiled with numba: the same equations as the
numpy path in `edge/fastslam.py` (which stays as the reference and the fallback where numba is
missing), per particle and per observation in one compiled loop instead of one numpy pass per
observation over all particles.

For each particle, observations in frame order: the `kk` nearest compatible landmarks (colour,
not yet used in this frame) among the near slots are the candidates; the one with the least
Mahalanobis distance (pose uncertainty included) is the match if it is inside the gate. A match
refines the particle's pose proposal (Sigma = (Hx' S^-1 Hx + Sigma^-1)^-1, mu += Sigma Hx' S^-1 nu)
and multiplies its weight by the likelihood; a miss weighs the new-landmark threshold and, beyond
it, marks a new landmark (-2).
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - the car's base install has it; the numpy path remains
    HAVE_NUMBA = False

LOG_2PI_SQ = math.log((2.0 * math.pi) ** 2)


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


def _associate(mu, sig, lm, lm_cov, lm_colour, active, slots, xy, cov, colour, unknown, gate, new_chi2, kk,
               logw, matched, used):  # pragma: no cover - compiled
    n = mu.shape[0]
    nobs = xy.shape[0]
    ns = slots.shape[0]
    taken = np.zeros(ns, np.bool_)
    e2 = np.empty(ns)
    cand = np.empty(max(kk, 1), np.int64)
    cande = np.empty(max(kk, 1))
    inv_sig = np.empty((3, 3))
    new_sig = np.empty((3, 3))
    h = np.empty((2, 3))
    # this particle's near landmarks, gathered once into contiguous arrays for the per-observation scan
    nx = np.empty(ns)
    ny = np.empty(ns)
    ncol = np.empty(ns, np.int64)
    nact = np.empty(ns, np.bool_)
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
            # the kk smallest (insertion into a short sorted list)
            for a in range(kk):
                cand[a] = -1
                cande[a] = np.inf
            filled = 0
            for q in range(ns):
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
                # L = S + Hx sig Hx', Hx = [[-c, -s, zh1], [s, -c, -zh0]]
                h0 = (-c, -s, zh1)
                h1 = (s, -c, -zh0)
                L00 = S00
                L01 = S01
                L10 = S10
                L11 = S11
                for u in range(3):
                    for w in range(3):
                        sv = sig[i, u, w]
                        L00 += h0[u] * sv * h0[w]
                        L01 += h0[u] * sv * h1[w]
                        L10 += h1[u] * sv * h0[w]
                        L11 += h1[u] * sv * h1[w]
                ldet = L00 * L11 - L01 * L10
                d2 = (nu0 * (L11 * nu0 - L01 * nu1) + nu1 * (-L10 * nu0 + L00 * nu1)) / ldet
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
                matched[j, i] = sl
                used[i, sl] = True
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


def _update_landmarks(pose, lm, lm_cov, lm_colour, lm_seen, lm_exist, active, used, xy, cov, colour, unknown,
                      matched, existence_seen):  # pragma: no cover - compiled
    """Landmark EKFs at the sampled poses (matched >= 0) and new landmarks in the first free slot
    (matched == -2); the caller has made room. Returns the number of new landmarks."""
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


def _existence(pose, lm, active, used, lm_exist, lm_last, slots, t, has_t, max_view_m, min_range_m, half_fov_rad,
               missed_cost, exist_min):  # pragma: no cover - compiled
    """Existence counts after a frame: near landmarks in view that nothing matched lose
    `missed_cost`, those below `exist_min` are deleted (returns how many); matched ones get the
    frame time. The same as the numpy lines in `FastSlam._update_landmarks`."""
    n = pose.shape[0]
    m = lm.shape[1]
    deleted = 0
    for i in range(n):
        c, s = math.cos(pose[i, 2]), math.sin(pose[i, 2])
        if has_t:
            for k in range(m):
                if used[i, k]:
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


if HAVE_NUMBA:
    existence = numba.njit(cache=True, fastmath=False)(_existence)
    _inv3 = numba.njit(cache=True, fastmath=False)(_inv3)
    _predict_obs = numba.njit(cache=True, fastmath=False, inline="always")(_predict_obs)
    associate = numba.njit(cache=True, fastmath=False)(_associate)
    update_landmarks = numba.njit(cache=True, fastmath=False)(_update_landmarks)
else:  # pragma: no cover
    associate = update_landmarks = existence = None
