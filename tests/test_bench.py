"""The benchmark scripts run and print what their docstrings promise (figures are not asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO


def bench(*args):
    p = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_world_bench_json():
    rows = bench("bench/world.py", "--repeats", "1", "--json")
    assert [r["cars"] for r in rows] == [1, 64, 1024]
    assert all(r["car_steps_per_s"] > 0 and r["numpy_car_steps_per_s"] > 0 for r in rows)
    assert all(r["race_updates_per_s"] > 0 and r["numpy_race_updates_per_s"] > 0 for r in rows)


@pytest.mark.slow
def test_hil_bench_json():
    out = bench("bench/hil.py", "--repeats", "1", "--profile", "rc-1-10", "--json")
    assert out["x_realtime"] > 0 and out["sim_s"] > 5.0
    assert out["baseline_x_realtime"] > 0 and out["ratio"] == pytest.approx(out["x_realtime"] / out["baseline_x_realtime"], rel=0.01)


@pytest.mark.slow
def test_soak_bench_json():
    """A short soak: the daemon drives, memory is sampled in its thread, both tick windows fill."""
    p = subprocess.run([sys.executable, "bench/soak.py", "--sim-hours", "0.02", "--sample-s", "10", "--policy", "pure-pursuit",
                        "--json"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode in (0, 1), p.stderr  # 1: growth past 5 %, which a minute's drive (buffers filling) may show
    out = json.loads(p.stdout)
    assert (p.returncode == 0) == (out["rss_growth_pct_after_10min"] < 5.0 and out["heap_peak_growth_pct_second_half"] < 5.0)
    assert out["sim_s"] >= 60.0 and out["laps"] >= 2 and out["policy"] == "pure-pursuit"
    assert out["slam"] == {"map_freeze_laps": 1}, "the soak maps, then localises, unless told otherwise"
    assert out["ticks_first10"] > 1000 and out["ticks_last10"] > 1000
    assert out["tick_p99_ms_first10"] > 0 and out["tick_p99_ms_last10"] > 0
    assert len(out["samples"]) >= 6 and out["rss_growth_pct_after_10min"] is not None
    assert out["heap_mb_first_lap"] > 0 and out["log_mb"] > 0
