"""Re-record the committed drive (tests/data/drive-rc-fsg/): the demo's first seconds of driving.

    python tests/data/record_drive.py

The HIL and the edge daemon over the virtual bus and zenoh, rc-1-10 on FSG, pure pursuit, until
16 s of simulated time (about 11 s of driving). `recorded_on.json` names the build it was recorded
on (numpy, numba, the CPU features numpy dispatches on): replay is exact on the same build, and the
test says so and skips where the build differs. Re-record after a deliberate change in the core's
behaviour; tests/test_replay.py fails until you do.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE / "drive-rc-fsg"


def build_id() -> dict:
    import numba
    import numpy
    from numpy._core._multiarray_umath import __cpu_features__

    return {"numpy": numpy.__version__, "numba": numba.__version__,
            "cpu_features": sorted(k for k, v in __cpu_features__.items() if v)}


def main() -> None:
    from edge.profile import load_profile
    from hil.demo import run_demo
    from hil.trackio import load_track
    from hil.tracks import DEFAULT_TRACK

    prof = load_profile("rc-1-10")
    track = load_track(DEFAULT_TRACK).scaled(prof.track.scale)
    tmp = HERE / "_rec"
    shutil.rmtree(tmp, ignore_errors=True)
    res = run_demo(track, prof, "rc-1-10", laps=1, policy="pure-pursuit", log_dir=str(tmp), max_time_s=16.0)
    if not res["reached_driving"]:
        raise SystemExit("the demo never reached AS_DRIVING; nothing recorded")
    shutil.rmtree(OUT, ignore_errors=True)
    shutil.move(res["log"], OUT)
    shutil.rmtree(tmp, ignore_errors=True)
    (HERE / "recorded_on.json").write_text(json.dumps(build_id(), indent=1) + "\n")
    size = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"{OUT}: {size} bytes, {res['sim_time_s']} s simulated")


if __name__ == "__main__":
    main()
