"""The stereo front end: triangulation recovers cones, its covariance matches the real scatter."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from edge.sensors.detections import DetectionFrame
from edge.sensors.stereo import StereoTriangulator
from hil.sensors import StereoRig


def _clean(profile):
    return replace(profile, sensors=replace(profile.sensors, false_positive_rate=0.0, detect_prob_near=1.0,
                                            detect_prob_far=1.0, colour_confusion=0.0, colour_unknown=0.0))


@pytest.mark.parametrize("frac", [0.3, 0.6, 0.9])
def test_covariance_matches_the_scatter_and_grows_with_range_squared(profile, frac):
    p = _clean(profile)
    rig, tri = StereoRig(p, np.random.default_rng(0)), StereoTriangulator(p)
    d = frac * p.sensors.max_range_m
    cone = np.array([[d, 0.1 * d]])
    errs, covs = [], []
    for _ in range(800):
        o = tri.observe(rig.capture(np.zeros(3), cone, np.zeros(1, np.int8), 0.0))
        errs.append(o.xy[0] - cone[0])
        covs.append(o.cov[0])
    errs, cov = np.array(errs), np.mean(covs, axis=0)
    np.testing.assert_allclose(errs.std(axis=0), np.sqrt(np.diag(cov)), rtol=0.15)
    assert np.abs(errs.mean(axis=0)).max() < 0.2 * np.sqrt(cov[0, 0]) + 1e-3
    # depth (x) error ~ range^2: compare with the prediction at a third of the range
    near = np.mean([tri.observe(rig.capture(np.zeros(3), cone / frac * 0.3, np.zeros(1, np.int8), 0.0)).cov[0][0, 0]
                    for _ in range(50)])
    assert cov[0, 0] / near == pytest.approx((frac / 0.3) ** 4, rel=0.35)


def test_bad_detections_are_dropped_and_counted(ads_dv):
    tri = StereoTriangulator(ads_dv)
    w, h = ads_dv.stereo.image_size
    f = DetectionFrame(seq=0, stamp_s=1.0, image_size=(w, h),
                       u_left=np.array([960.0, 900.0, np.nan, 1000.0, 961.0]),
                       v_left=np.array([600.0, 600.0, 600.0, 600.0, 545.0]),
                       u_right=np.array([930.0, 905.0, 900.0, 1000.0, 960.99]),
                       v_right=np.array([600.0, 600.0, 600.0, 600.0, 545.0]),
                       colour=np.zeros(5, np.int8), confidence=np.ones(5))
    o = tri.observe(f)
    assert len(o) == 1  # only the first: negative disparity, NaN, zero disparity, far too far
    assert o.index.tolist() == [0]  # the frame's row it came from
    s = tri.stats
    assert s.non_finite == 1 and s.bad_disparity == 2 and s.too_far == 1 and s.triangulated == 1
    assert np.all(np.linalg.eigvalsh(o.cov[0]) > 0)


def test_empty_frame(ads_dv):
    o = StereoTriangulator(ads_dv).observe(DetectionFrame(seq=0, stamp_s=0.0, image_size=(10, 10)))
    assert len(o) == 0 and o.xy.shape == (0, 2)
