"""Closed loops without CAN: pure pursuit drives every real circuit with both profiles.

These are the slow end-to-end tests (a few minutes in all): `pytest -m "not slow"` skips them
locally; CI runs them.
"""

from __future__ import annotations

import pytest

from hil.generate import hard_track
from hil.sim import run_sim
from hil.trackio import load_track

from conftest import closed_track_files, needs_shared


@pytest.mark.slow
@needs_shared
@pytest.mark.parametrize("path", closed_track_files(), ids=lambda p: p.name)
def test_two_laps_on_every_real_circuit_without_leaving_it(path, profile):
    track = load_track(path).scaled(profile.track.scale)
    res = run_sim(track, profile, laps=2, stereo=False, record=False).result
    assert res["finished"] and res["laps_completed"] == 2, res
    assert res["off_track"] == 0, res
    assert all(t > 0 for t in res["lap_times_s"])


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_two_laps_on_generated_hard_tracks(seed, profile):
    track = hard_track(seed).scaled(profile.track.scale)
    res = run_sim(track, profile, laps=2, stereo=False, record=False).result
    assert res["finished"] and res["off_track"] == 0, res


def test_one_lap_with_every_sensor_on(rc):
    """The full world (stereo rig included) in the loop, quick enough for every run."""
    track = hard_track(0).scaled(rc.track.scale)
    run = run_sim(track, rc, laps=1, stereo=True)
    res = run.result
    assert res["finished"] and res["off_track"] == 0
    # the camera delivered frames at its rate for the whole lap
    assert res["detection_frames"] == pytest.approx(res["sim_time_s"] * rc.sensors.camera_rate_hz, rel=0.05)
    # the recorded path follows the track: every point within the track's outer bound
    import shapely

    g = run.world.geometry
    inside = shapely.contains_xy(g.area.buffer(0.05), run.path[:, 1], run.path[:, 2])
    assert inside.all()


def test_kinematic_model_drives_too(ads_dv):
    res = run_sim(hard_track(1), ads_dv, laps=1, model="kinematic", stereo=False).result
    assert res["finished"] and res["off_track"] == 0
