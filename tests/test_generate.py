"""Generators: seeded, reproducible, always valid; the hard one inside FS rules with its features."""

from __future__ import annotations

import numpy as np
import pytest

from hil.generate import TIGHT_RULES, TWISTY_RULES, generate, hard_track, seed_track, tight_track
from hil.validate import FsRules, check_fs_rules, validate_track

SEEDS = range(100)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["seed", "seed-simple", "hard", "tight", "twisty"])
def test_hundred_seeded_tracks_validate(kind):
    for seed in SEEDS:
        t = generate(kind, seed)
        assert validate_track(t, TWISTY_RULES.min_width_m if kind == "twisty" else FsRules().min_width_m) == [], (kind, seed)
        if kind == "hard":
            assert check_fs_rules(t) == [], seed
        if kind == "tight":
            assert check_fs_rules(t, TIGHT_RULES) == [], seed
        if kind == "twisty":
            assert check_fs_rules(t, TWISTY_RULES) == [], seed


@pytest.mark.parametrize("kind", ["seed", "seed-simple", "hard", "tight", "twisty"])
def test_same_seed_same_track_other_seed_other_track(kind):
    a, b, c = generate(kind, 11), generate(kind, 11), generate(kind, 12)
    np.testing.assert_array_equal(a.blue, b.blue)
    np.testing.assert_array_equal(a.yellow, b.yellow)
    assert a.blue.shape != c.blue.shape or not np.allclose(a.blue, c.blue)


def test_seed_generator_follows_the_report():
    for seed in range(10):
        t = seed_track(seed)
        g = t.geometry()
        # inner boundary = outer scaled by 0.75 towards the centre: one inner cone per outer cone
        assert len(t.blue) == len(t.yellow)
        centre_guess = 4.0 * t.blue - 3.0 * t.yellow  # c from inner = 0.75 (outer - c) + c
        assert np.allclose(centre_guess, centre_guess[0], atol=1e-9)
        # checkpoints halfway between each outer cone and its inner copy
        np.testing.assert_allclose(t.checkpoints, 0.5 * (t.blue + t.yellow), atol=1e-9)
        # the car starts at the origin, as in the report
        assert np.allclose(t.start_pose[:2], 0.0)
        # outer cones at the fixed spacing
        spacing = np.linalg.norm(np.diff(t.yellow[g.yellow_order], axis=0), axis=1)
        assert np.median(spacing) == pytest.approx(4.0, rel=0.05)


def test_simple_seed_tracks_skip_the_perturbation():
    """Without midpoint perturbation the outer boundary is the concave hull itself: fewer corners."""
    def corners(t):
        g = t.geometry()
        ring = t.yellow[g.yellow_order]
        d = np.roll(ring, -1, axis=0) - ring
        h = np.arctan2(d[:, 1], d[:, 0])
        turn = np.abs((np.roll(h, -1) - h + np.pi) % (2 * np.pi) - np.pi)
        return int((turn > 0.05).sum())

    simple = np.mean([corners(seed_track(s, simple=True)) for s in range(10)])
    full = np.mean([corners(seed_track(s)) for s in range(10)])
    assert simple < full


def test_hard_tracks_have_hairpins_chicanes_straights_and_varying_width():
    n, hairpins, chicanes, straights, width_span = 30, 0, 0, 0, []
    for seed in range(n):
        t = hard_track(seed)
        g = t.geometry()
        ds = float(np.mean(np.diff(g.s)))
        h = np.unwrap(g.heading)
        total = h[-1] - h[0] + (h[1] - h[0])
        hh = np.concatenate([h, h + total])
        w = int(40.0 / ds)
        hairpins += np.abs(hh[w:w + len(h)] - hh[: len(h)]).max() > np.radians(150)  # 150 deg in 40 m
        k = g.curvature
        sign = np.sign(k) * (np.abs(k) > 0.03)
        nz = np.flatnonzero(sign)
        chicanes += bool(np.any((sign[nz[1:]] != sign[nz[:-1]]) & (np.diff(nz) * ds < 20.0)))
        flat = np.concatenate([np.abs(k) < 0.01] * 2)
        run = best = 0
        for v in flat:
            run = run + 1 if v else 0
            best = max(best, run)
        straights += best * ds >= 30.0
        width_span.append(g.width.max() - g.width.min())
    assert hairpins >= 0.8 * n
    assert chicanes >= 0.6 * n
    assert straights >= 0.8 * n
    assert np.median(width_span) > 0.5


def test_tight_tracks_are_compact_with_hairpins_down_to_the_fs_minimum():
    """`tight` covers what real autocross layouts have and `hard` does not: a short lap with many
    corners, hairpins down to the rules' 9 m outside diameter (hard keeps a 9 m outer radius)."""
    lengths, tight_frac, r_min, r_min_hard = [], [], [], []
    for seed in range(20):
        g = tight_track(seed).geometry()
        assert check_fs_rules(tight_track(seed), TIGHT_RULES) == []
        lengths.append(g.length_m)
        tight_frac.append(np.mean(np.abs(g.curvature) > 0.1))  # radius under 10 m
        r_min.append(1.0 / np.abs(g.curvature).max())
        r_min_hard.append(1.0 / np.abs(hard_track(seed).geometry().curvature).max())
    assert np.median(lengths) < 220.0
    assert np.median(tight_frac) > 0.15
    assert np.median(r_min) < 0.6 * np.median(r_min_hard)
    assert min(r_min) > TIGHT_RULES.min_outer_radius_m - 0.5 * 5.0  # inner edge never folds


def test_twisty_tracks_cover_the_test_layouts_that_fs_rules_rule_out():
    """`twisty` goes where the EUFS / QUT test layouts go and `tight` does not: more of the lap in
    hairpins, and tighter ones, lanes under 3 m and over 5.5 m wide, cone gaps from under 2.5 m to
    over 4 m, and meanders that fold the lane back on itself (U-turns both ways: the heading swings by more
    than 150 degrees within 20 m one way, and somewhere the other way)."""
    from hil.generate import twisty_track

    r_min, r_min_tight, under5, under5_tight, w_min, w_max, gaps, slaloms = [], [], [], [], [], [], [], 0
    for seed in range(30):
        t = twisty_track(seed)
        assert check_fs_rules(t, TWISTY_RULES) == [], seed
        g = t.geometry()
        r_min.append(1.0 / np.abs(g.curvature).max())
        gt = tight_track(seed).geometry()
        r_min_tight.append(1.0 / np.abs(gt.curvature).max())
        under5.append(np.mean(np.abs(g.curvature) > 0.2))  # radius under 5 m
        under5_tight.append(np.mean(np.abs(gt.curvature) > 0.2))
        w_min.append(g.width.min())
        w_max.append(g.width.max())
        b = t.blue[g.blue_order]
        gaps.append(np.median(np.linalg.norm(np.diff(b, axis=0), axis=1)))
        ds = np.median(np.diff(g.s))
        h = np.unwrap(g.heading)
        k = int(20.0 / ds)
        swing = h[k:] - h[:-k]  # heading change over 20 m
        if (swing > np.radians(150)).any() and (swing < -np.radians(150)).any():
            slaloms += 1
    assert np.median(r_min) < 0.95 * np.median(r_min_tight) and min(r_min) < 0.8 * min(r_min_tight)
    assert np.median(under5) > 1.5 * np.median(under5_tight)
    assert min(r_min) > 2.0  # never tighter than the cars turn (about 2.5 m at the rear axle)
    assert min(w_min) < 3.0 and max(w_max) > 5.5
    assert min(gaps) < 2.5 and max(gaps) > 4.0
    assert slaloms >= 4
