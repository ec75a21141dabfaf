"""The fault matrix: every fault the HIL can inject, with the edge daemon driving, judged for safety.

A matrix is a TOML file (the shipped one: `hil/fault_matrix.toml`) of `[[scenario]]` tables, each a
`name`, a list of `faults` in `hil run --fault` syntax (hil/faults.py), and optionally `track`,
`profile`, `laps`, `max_time_s`, `stop_within_s` (its `[defaults]` fill the rest). Each scenario is
one `coneracer demo` drive (hil/demo.py: the HIL in lock-step on a virtual bus, zenoh on
loopback, the edge daemon with the shipped model, AI2VCU faults acting on its frames).

A scenario is **safe** when the car either completed its laps (AS_FINISHED, no DNF) or ended
stopped in AS_EMERGENCY_BRAKE within `stop_within_s` of the first fault's start, brought there by
the car or its VCU (an AI fault, an AI e-stop request, a comms loss; race control's RES counts
only where the car had latched its own safe stop before it), and in neither case stood still in
AS_DRIVING for more than `STAND_LIMIT_S`.

    coneracer faults run [MATRIX] [--jobs N] [--only NAME] [--json]

prints `{scenarios, safe, unsafe: [...], worst_time_to_safe_s, rows}` and exits 1 when any is unsafe.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from edge.errors import ConeracerError

MATRIX = Path(__file__).resolve().parent / "fault_matrix.toml"
STAND_LIMIT_S = 3.0  # never stopped in AS_DRIVING longer than this
STILL_MPS = 0.02
SCENARIO_KEYS = {"name", "faults", "track", "profile", "laps", "max_time_s", "stop_within_s", "seed"}


def load_matrix(path: str | Path = MATRIX) -> list[dict]:
    """The scenarios of a matrix file, each with its defaults filled in and its fault specs parsed."""
    from hil.faults import parse_spec

    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as e:
        raise ConeracerError(f"fault matrix {p}: cannot read it ({e.strerror or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConeracerError(f"fault matrix {p}: not valid TOML ({e})") from None
    base = {"track": "FSG", "profile": "rc-1-10", "laps": 1, "max_time_s": 60.0, "stop_within_s": 4.0, "seed": 0,
            **doc.get("defaults", {})}
    rows = []
    for i, sc in enumerate(doc.get("scenario", [])):
        bad = set(sc) - SCENARIO_KEYS
        if bad or "name" not in sc or not isinstance(sc.get("faults", []), list):
            raise ConeracerError(f"fault matrix {p}: scenario {i} needs a name and a list of faults "
                                 f"(keys: {', '.join(sorted(SCENARIO_KEYS))}; unknown: {', '.join(sorted(bad)) or '-'})")
        row = {**base, **sc}
        for spec in row.get("faults", []):
            parse_spec(spec)  # a bad spec is refused before anything drives
        rows.append(row)
    names = [r["name"] for r in rows]
    if len(set(names)) != len(names):
        raise ConeracerError(f"fault matrix {p}: scenario names must be unique")
    return rows


def _track(name: str, profile):
    from hil.trackio import load_track

    shipped = Path(__file__).resolve().parent / "tracks"
    cand = [shipped / f"{name}.yaml", shipped / f"{name}.csv", Path(name)]
    path = next((c for c in cand if c.is_file()), None)
    if path is None:
        raise ConeracerError(f"fault matrix: track {name!r} is neither a shipped track (hil/tracks) nor a file")
    return load_track(path).scaled(profile.track.scale)


def judge(row: dict, res: dict, path) -> dict:
    """The verdict on one drive (see the module docstring)."""
    import numpy as np

    from hil.faults import parse_spec

    starts = [parse_spec(s).start_s for s in row.get("faults", [])]
    fault_t = min(starts) if starts else None
    log = res["state_log"]
    drive_t = next((t for t, s in log if s == "AS_DRIVING"), None)
    emergency = next(((t, s) for t, s in log if str(s).startswith("AS_EMERGENCY_BRAKE")), None)
    end_drive = next((t for t, s in log if drive_t is not None and t > drive_t and s != "AS_DRIVING"), res["sim_time_s"])
    # the longest stretch standing still while AS_DRIVING
    stand = 0.0
    if drive_t is not None and len(path):
        p = np.asarray(path)
        mask = (p[:, 0] >= drive_t) & (p[:, 0] < end_drive)
        still = mask & (np.abs(p[:, 3]) < STILL_MPS)
        run_start = None
        for t, s in zip(p[:, 0], still):
            if s and run_start is None:
                run_start = t
            elif not s and run_start is not None:
                stand = max(stand, float(t - run_start))
                run_start = None
        if run_start is not None:
            stand = max(stand, float(min(end_drive, float(p[-1, 0])) - run_start))
    cause = emergency[1] if emergency else None
    # race control's RES stopped it, and the car had not latched a safe stop of its own before
    edge_t = res.get("edge_fault_t")
    by_race_control = cause is not None and "RES" in cause and not (edge_t is not None and edge_t <= emergency[0])
    time_to_safe = round(emergency[0] - fault_t, 3) if (emergency and fault_t is not None) else None
    stopped = emergency is not None and res["final_speed_mps"] <= STILL_MPS
    why = None
    if res["completed"]:
        pass
    elif not stopped:
        why = f"not stopped in AS_EMERGENCY_BRAKE: {res['final_state']}, {res['final_speed_mps']} m/s ({res['dnf_reason']})"
    elif by_race_control:
        why = f"race control had to stop it ({cause}; DNF: {res['dnf_reason']})"
    elif time_to_safe is None or time_to_safe > row["stop_within_s"] or time_to_safe < 0:
        why = f"emergency brake {time_to_safe} s after the fault (bound {row['stop_within_s']} s; {cause})"
    if why is None and stand > STAND_LIMIT_S:
        why = f"stood still {stand:.2f} s in AS_DRIVING (limit {STAND_LIMIT_S} s)"
    return {"name": row["name"], "faults": row.get("faults", []), "safe": why is None, "why": why,
            "completed": res["completed"], "final_state": res["final_state"], "emergency": cause,
            "time_to_safe_s": time_to_safe if not res["completed"] else None, "stood_in_driving_s": round(stand, 3),
            "edge_fault": res.get("edge_fault"), "laps": res["laps_completed"], "dnf_reason": res["dnf_reason"],
            "vcu_faults": res.get("faults", [])}


def run_scenario(row: dict) -> dict:
    """Drive one scenario with the edge daemon and judge it safe or not."""
    from edge.profile import load_profile
    from hil.demo import run_demo
    from hil.faults import FaultPlan, parse_spec

    profile = load_profile(row["profile"])
    track = _track(row["track"], profile)
    plan = FaultPlan([parse_spec(s) for s in row.get("faults", [])])
    res = run_demo(track, profile, row["profile"], laps=int(row["laps"]), log_dir=None, seed=int(row["seed"]),
                   faults=plan, max_time_s=float(row["max_time_s"]))
    return judge(row, res, res["_plot"]["path"])


def run_matrix(rows: list[dict], jobs: int = 1, progress=None) -> dict:
    """Drive every scenario (in `jobs` processes) and summarise."""
    out = []
    if jobs <= 1:
        for r in rows:
            out.append(run_scenario(r))
            if progress:
                progress(out[-1])
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(jobs, maxtasksperchild=4) as pool:
            for v in pool.imap(run_scenario, rows):
                out.append(v)
                if progress:
                    progress(v)
    times = [r["time_to_safe_s"] for r in out if r["time_to_safe_s"] is not None]
    return {"scenarios": len(out), "safe": sum(r["safe"] for r in out),
            "unsafe": [f"{r['name']}: {r['why']}" for r in out if not r["safe"]],
            "worst_time_to_safe_s": max(times) if times else None,
            "completed": sum(r["completed"] for r in out), "rows": out}
