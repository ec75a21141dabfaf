"""Shared fixtures: the real layouts in ../shared/tracks and the shipped profiles."""

from __future__ import annotations

from pathlib import Path

import pytest

from edge.profile import load_profile

REPO = Path(__file__).resolve().parents[1]
SHARED_TRACKS = REPO.parent / "shared" / "tracks"
# Real layouts that are closed circuits (skidpad and acceleration are FS static events, not loops)
OPEN_LAYOUTS = {"skidpad.yaml", "acceleration.yaml"}


def shared_track_files() -> list[Path]:
    if not SHARED_TRACKS.is_dir():
        return []
    return sorted(p for p in SHARED_TRACKS.iterdir() if p.suffix in (".csv", ".yaml"))


def closed_track_files() -> list[Path]:
    return [p for p in shared_track_files() if p.name not in OPEN_LAYOUTS]


needs_shared = pytest.mark.skipif(not SHARED_TRACKS.is_dir(), reason=f"real layouts not found at {SHARED_TRACKS}")


@pytest.fixture(scope="session")
def ads_dv():
    return load_profile("ads-dv")


@pytest.fixture(scope="session")
def rc():
    return load_profile("rc-1-10")


@pytest.fixture(scope="session", params=["ads-dv", "rc-1-10"])
def profile(request):
    return load_profile(request.param)
