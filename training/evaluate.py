"""`coneracer eval`: a model driven through the car's own runner, SLAM in the loop, on many tracks.

Each track is driven twice in the deterministic HIL loop (hil/edge_loop.py: the edge core with
its FastSLAM, encoder, supervisor and AI half, against the simulated VCU and world with stereo
detections): once by the ONNX model, once by the car's pure pursuit as the baseline. Nothing
here imports torch: a team can evaluate a model on the car's own install plus the HIL.

Tracks: files or folders of them (EUFS .csv, fssim .yaml; open layouts are skipped and listed),
or `generated:KIND:N`, the generator's seeds 0..N-1, which training never draws (training seeds
start at training.env.TRAIN_SEED_BASE); `generated:KIND:N@FIRST` takes seeds FIRST..FIRST+N-1
(`coneracer select` validates on seeds from training.select.VALIDATION_SEED_BASE). Every track is scaled to the profile.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from edge.errors import ConeracerError
from edge.profile import load_profile

TRAIN_SEED_BASE = 100_000  # training draws generated tracks from here up (training/env.py imports it)


def resolve_tracks(specs: list[str], profile) -> tuple[list, list[str], list[str]]:
    """(tracks, the spec each came from, skipped) for the specs, scaled to the profile."""
    from hil.generate import generate
    from hil.trackio import load_track, track_files
    from hil.validate import validate_track

    out, groups, skipped = [], [], []
    for spec in specs:
        if spec.startswith("generated:"):
            parts = spec.split(":")
            count, at, first = parts[-1].partition("@") if len(parts) == 3 else ("", "", "")
            if not count.isdigit() or (at and not first.isdigit()):
                raise ConeracerError(f"track spec {spec!r}: use generated:KIND:N (seeds 0..N-1) or generated:KIND:N@FIRST "
                                     "(seeds FIRST..FIRST+N-1), e.g. generated:hard:50")
            kind, n, first = parts[1], int(count), int(first or 0)
            if first + n > TRAIN_SEED_BASE:
                raise ConeracerError(f"{spec}: seeds from {TRAIN_SEED_BASE} up are training's; ask for fewer or start lower")
            for s in range(first, first + n):
                out.append(generate(kind, s).scaled(profile.track.scale))
                groups.append(spec)
            continue
        p = Path(spec)
        paths = track_files(p) if p.is_dir() else [p]
        if not paths:
            raise ConeracerError(f"track folder {p}: no .csv or .yaml track files in it")
        for path in paths:
            if not path.is_file():
                raise ConeracerError(f"track file {path}: no such file")
            t = load_track(path).scaled(profile.track.scale)
            errors = validate_track(t, profile.track.min_width_m)
            if errors:
                skipped.append(f"{path.name}: {errors[0][:80]}")
                continue
            out.append(t)
            groups.append(spec)
    if not out:
        raise ConeracerError(f"no drivable closed track in {specs} (skipped: {skipped})")
    return out, groups, skipped


def _drive(job) -> dict:
    track, profile_name, kind, model, laps, seed, envelope, slam = job
    from edge.policy.runner import load_policy
    from edge.runtime.core import CoreConfig
    from hil.edge_loop import run_edge_direct

    profile = load_profile(profile_name)
    policy = load_policy(kind, profile, model, envelope)
    t0 = time.perf_counter()
    r = run_edge_direct(track, profile, policy, laps=laps, seed=seed,
                        core_cfg=CoreConfig(laps=laps, seed=seed, slam=slam)).result
    return {"track": track.name, "policy": kind, "laps_completed": r["laps_completed"], "lap_times_s": r["lap_times_s"],
            "off_track": r["off_track"], "cones_hit": r["cones_hit"], "dnf_reason": r["dnf_reason"],
            "final_state": r["final_state"], "edge_fault": r["edge_fault"], "slam_pose_rmse_m": r["slam_pose_rmse_m"],
            "slam_pose_max_m": r["slam_pose_max_m"], "wall_s": round(time.perf_counter() - t0, 1)}


def summarise(rows: list[dict], laps: int) -> dict:
    """Completion, lap times, off-track and SLAM figures over drive rows."""
    done = [r for r in rows if r["laps_completed"] >= laps]
    times = [t for r in rows for t in r["lap_times_s"]]
    slam = [r["slam_pose_rmse_m"] for r in rows if r.get("slam_pose_rmse_m") is not None]
    slam_max = [r["slam_pose_max_m"] for r in rows if r.get("slam_pose_max_m") is not None]
    return {"tracks": len(rows), "completed": len(done), "completion_rate": round(len(done) / max(len(rows), 1), 4),
            "mean_lap_time_s": round(float(np.mean(times)), 3) if times else None,
            "off_track": int(sum(r["off_track"] for r in rows)), "cones_hit": int(sum(r["cones_hit"] for r in rows)),
            # SLAM in the closed loop: the pose each drive ran on against the truth (hil.edge_loop)
            "median_slam_pose_rmse_m": round(float(np.median(slam)), 4) if slam else None,
            "worst_slam_pose_max_m": round(float(max(slam_max)), 4) if slam_max else None,
            "failed": [f"{r['track']}: {r['dnf_reason'] or r['edge_fault'] or r['final_state']}" for r in rows if r not in done]}


def parse_envelope(text: str):
    """`model` (the model's own), `off`, or an aggressiveness (a number in (0, 1]); argparse's type."""
    import argparse

    from edge.planning.envelope import parse_setting

    try:
        return parse_setting(text)
    except ConeracerError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def evaluate(model: str, specs: list[str], profile_name: str, *, laps: int = 1, seed: int = 0, jobs: int = 1,
             baseline: bool = True, progress=None, envelope="model", slam: dict | None = None) -> dict:
    """slam: SlamConfig overrides for the car's SLAM in every drive (CoreConfig.slam)."""
    from edge.policy.runner import OnnxPolicy
    from edge.slam.fastslam import SlamConfig

    slam = SlamConfig.parse_overrides(slam or {})

    profile = load_profile(profile_name)
    pol = OnnxPolicy(model, profile, envelope)  # refuses a model that does not fit the car before any drive
    tracks, groups, skipped = resolve_tracks(specs, profile)
    todo = [(t, profile_name, "onnx", model, laps, seed, envelope, slam) for t in tracks]
    if baseline:
        todo += [(t, profile_name, "pure-pursuit", None, laps, seed, None, slam) for t in tracks]
    group_of = groups + (groups if baseline else [])
    t0 = time.perf_counter()
    if jobs > 1:
        with ProcessPoolExecutor(jobs, mp_context=get_context("fork")) as ex:
            rows = []
            for r in ex.map(_drive, todo):
                rows.append(r)
                if progress:
                    progress(r)
    else:
        rows = []
        for j in todo:
            rows.append(_drive(j))
            if progress:
                progress(rows[-1])
    for r, g in zip(rows, group_of):
        r["group"] = g  # the --tracks spec the track came from
    mine = [r for r in rows if r["policy"] == "onnx"]
    res = {"model": str(model), "model_sha256": pol.model_sha256, "encoder": pol.encoder.name, "profile": profile_name,
           "speed_envelope": pol.envelope.spec.to_json() if pol.envelope else None, "planner": pol.planner_id,
           "laps": laps, "seed": seed, **({"slam": slam} if slam else {}), **summarise(mine, laps), "skipped": skipped,
           "wall_s": round(time.perf_counter() - t0, 1)}
    if baseline:
        base = summarise([r for r in rows if r["policy"] == "pure-pursuit"], laps)
        res["baseline"] = {"policy": "pure-pursuit", **base}
        if res["mean_lap_time_s"] and base["mean_lap_time_s"]:
            res["lap_time_ratio"] = round(res["mean_lap_time_s"] / base["mean_lap_time_s"], 4)
    # the same figures per --tracks spec (the table in docs/results/training.md: hard, real layouts, tight)
    res["groups"] = {}
    for g in dict.fromkeys(groups):
        entry = {"model": summarise([r for r in mine if r["group"] == g], laps)}
        if baseline:
            entry["baseline"] = summarise([r for r in rows if r["policy"] == "pure-pursuit" and r["group"] == g], laps)
        res["groups"][g] = entry
    res["per_track"] = rows
    return res
