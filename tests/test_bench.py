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
