"""Track files, geometry and validation: every real layout loads, bad tracks are named."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.generate import hard_track
from hil.track import Track, TrackError
from hil.trackio import load_track, read_eufs_csv, write_eufs_csv
from hil.validate import FsRules, check_fs_rules, validate_track

from conftest import OPEN_LAYOUTS, closed_track_files, needs_shared, shared_track_files


@needs_shared
@pytest.mark.parametrize("path", shared_track_files(), ids=lambda p: p.name)
def test_every_shared_track_loads(path):
    t = load_track(path)
    assert len(t.blue) > 0 and len(t.yellow) > 0
    assert np.all(np.isfinite(t.blue)) and np.all(np.isfinite(t.yellow))


@needs_shared
@pytest.mark.parametrize("path", closed_track_files(), ids=lambda p: p.name)
def test_closed_layouts_validate_with_sane_geometry(path, ads_dv):
    t = load_track(path)
    assert validate_track(t, ads_dv.track.min_width_m) == []
    g = t.geometry()
    # FS circuits: a few hundred metres, 2.5-8 m wide, the start pose on the track
    assert 40.0 < g.length_m < 1500.0
    assert 2.5 <= g.width.min() and g.width.max() < 8.0
    import shapely

    assert shapely.contains_xy(g.area, g.start_pose[0], g.start_pose[1])
    # blue on the left of the driving direction everywhere (sampled)
    for k in range(0, len(g.centreline), 25):
        h = g.heading[k]
        left = np.array([-np.sin(h), np.cos(h)])
        nb = t.blue[np.argmin(np.linalg.norm(t.blue - g.centreline[k], axis=1))]
        ny = t.yellow[np.argmin(np.linalg.norm(t.yellow - g.centreline[k], axis=1))]
        assert (nb - g.centreline[k]) @ left > 0 > (ny - g.centreline[k]) @ left


@needs_shared
@pytest.mark.parametrize("name", sorted(OPEN_LAYOUTS))
def test_open_layouts_are_rejected_as_not_circuits(name):
    from conftest import SHARED_TRACKS

    errors = validate_track(load_track(SHARED_TRACKS / name))
    assert len(errors) == 1
    assert ("unclosed loop" in errors[0]) or ("self-intersecting" in errors[0])
    assert "cone" in errors[0]


@needs_shared
def test_geometry_does_not_depend_on_cone_order():
    from conftest import SHARED_TRACKS

    t = load_track(SHARED_TRACKS / "FSG.yaml")
    rng = np.random.default_rng(1)
    shuffled = replace(t, blue=t.blue[rng.permutation(len(t.blue))], yellow=t.yellow[rng.permutation(len(t.yellow))])
    assert shuffled.geometry().length_m == pytest.approx(t.geometry().length_m, rel=1e-3)


def test_eufs_csv_round_trip(tmp_path):
    t = hard_track(4)
    path = tmp_path / "t.csv"
    write_eufs_csv(t, path)
    back = load_track(path)
    np.testing.assert_array_equal(back.blue, t.blue)
    np.testing.assert_array_equal(back.yellow, t.yellow)
    np.testing.assert_array_equal(back.orange, t.orange)
    np.testing.assert_array_equal(back.start_pose, t.start_pose)
    assert back.geometry().length_m == pytest.approx(t.geometry().length_m)


def test_scaling_maps_geometry(rc):
    t = hard_track(2)
    s = t.scaled(rc.track.scale)
    assert s.geometry().length_m == pytest.approx(t.geometry().length_m * rc.track.scale, rel=1e-3)
    assert s.geometry().width.min() == pytest.approx(t.geometry().width.min() * rc.track.scale, rel=2e-2)
    # the scaled track is wide enough for the small car, as the full one is for the full car
    assert validate_track(s, rc.track.min_width_m) == []


# -- bad tracks: each rejected with an error naming the problem and where ----------------------


@pytest.fixture(scope="module")
def good() -> Track:
    return hard_track(7)


def _err(track, **kw) -> str:
    errors = validate_track(track, **kw)
    assert len(errors) == 1, errors
    return errors[0]


def test_nan_cone_is_named(good):
    blue = good.blue.copy()
    blue[5, 1] = np.nan
    e = _err(replace(good, blue=blue))
    assert "blue cone 5" in e and "non-finite" in e


def test_missing_colour_is_named(good):
    e = _err(replace(good, yellow=np.zeros((0, 2))))
    assert "missing colour" in e and "yellow" in e


def test_too_few_cones(good):
    e = _err(replace(good, blue=good.blue[:3]))
    assert "too few blue cones: 3" in e


def test_unclosed_loop_names_the_gap(good):
    g = good.geometry()
    keep_b = g.blue_order[: int(0.7 * len(g.blue_order))]
    keep_y = g.yellow_order[: int(0.7 * len(g.yellow_order))]
    e = _err(replace(good, blue=good.blue[keep_b], yellow=good.yellow[keep_y]))
    assert "unclosed loop" in e and "gap between" in e and "cones" in e


def test_crossing_boundaries_are_named(good):
    g = good.geometry()
    blue = good.blue.copy()
    k = g.blue_order[10]
    # push one blue cone far across the track, through the yellow boundary
    c = g.centreline[np.argmin(np.linalg.norm(g.centreline - blue[k], axis=1))]
    blue[k] = c + 4.0 * (c - blue[k])
    e = _err(replace(good, blue=blue))
    assert "self-intersecting" in e and "near (" in e


def test_narrow_track_is_named(good):
    g = good.geometry()
    # squeeze the yellow boundary towards the centreline: 1.2 m wide
    idx = np.argmin(np.linalg.norm(good.yellow[:, None] - g.centreline[None], axis=-1), axis=1)
    c = g.centreline[idx]
    d = good.yellow - c
    yellow = c + d / np.linalg.norm(d, axis=1)[:, None] * 0.6
    blue_idx = np.argmin(np.linalg.norm(good.blue[:, None] - g.centreline[None], axis=-1), axis=1)
    cb = g.centreline[blue_idx]
    db = good.blue - cb
    blue = cb + db / np.linalg.norm(db, axis=1)[:, None] * 0.6
    e = _err(replace(good, blue=blue, yellow=yellow), min_width_m=2.5)
    assert "too narrow" in e and "< minimum 2.50 m" in e and "cone" in e


def test_reversed_start_pose_is_named(good):
    sp = good.start_pose.copy()
    sp[2] += np.pi
    e = _err(replace(good, start_pose=sp))
    assert "faces against the driving direction" in e


def test_fs_rules_catch_sparse_cones(good):
    g = good.geometry()
    e = check_fs_rules(replace(good, yellow=good.yellow[g.yellow_order[::2]]), FsRules(min_width_m=2.0))
    assert any("cone spacing" in x and "> 5.00 m" in x for x in e)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("", "header must be"),
        ("tag,x,y\nblue,1,2\n", "header must be"),
        ("tag,x,y,direction,x_variance,y_variance,xy_covariance\nblue,1,oops,0,0,0,0\n", "line 2"),
        ("tag,x,y,direction,x_variance,y_variance,xy_covariance\npurple,1,2,0,0,0,0\n", "unknown tag 'purple'"),
        ("tag,x,y,direction,x_variance,y_variance,xy_covariance\nblue,1,2,0\n", "expected 7 columns"),
    ],
)
def test_corrupt_csv_gives_one_line_error(text, needle):
    with pytest.raises(TrackError) as e:
        read_eufs_csv(text, "bad")
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_corrupt_files(tmp_path):
    binary = tmp_path / "x.csv"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(TrackError, match="not a text file"):
        load_track(binary)
    yml = tmp_path / "x.yaml"
    yml.write_text("cones_left: [[1, 2], [3\n")
    with pytest.raises(TrackError, match="not valid YAML"):
        load_track(yml)
    yml.write_text("cones_left: 7\ncones_right: [[1, 2]]\n")
    with pytest.raises(TrackError, match="cones_left"):
        load_track(yml)
    with pytest.raises(TrackError, match="cannot read"):
        load_track(tmp_path / "missing.csv")
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(TrackError, match="unknown track format"):
        load_track(tmp_path / "x.json")
