"""`coneracer select`: pick the run's best policy snapshot on validation tracks, and export it.

DQN's greedy policy changes a lot from one checkpoint to the next (the `default` run's snapshots
from 300,000 steps on completed 23 to 28 of the 30 validation tracks, in no order of step, and its
last one 23), so the last network of a run is a draw, not its best. Training keeps the policy at every checkpoint (`snapshots/` in the run
folder); this command exports each to ONNX (with export's parity check), drives it through the
car's own runner with SLAM in the loop (as `coneracer eval` does) on validation tracks, and keeps
the one that completes most, ties broken by fewer off-track excursions and then by the shorter mean lap.

Validation tracks are generated ones from their own seed range (`generated:KIND:N@FIRST`, seeds
FIRST..FIRST+N-1; by default from VALIDATION_SEED_BASE): training never draws them and `coneracer
eval`'s `generated:KIND:N` (seeds 0..N-1) never reaches them, so the figures reported for the
chosen model are on tracks the selection did not see. Real layouts are deliberately not a default
here: they are what the model is judged on.

Several runs (seeds, settings) can be given: their snapshots are ranked together. `--ensemble K`
exports the mean-Q ensemble of the K best instead (training.dqn.QEnsemble), after driving it on the
same validation tracks too. A snapshot already driven on the same tracks and seed (its file's
SHA-256 in an earlier report at the same `--out`) is not driven again, so re-ranking or another K
costs only the new drives. Writes the chosen model to `--out` and, beside it, `NAME.select.json`:
every snapshot's figures and the choice.
"""

from __future__ import annotations

import hashlib
import json
import re
import tempfile
from pathlib import Path

from edge.errors import ConeracerError

VALIDATION_SEED_BASE = 50_000
DEFAULT_TRACKS = [f"generated:hard:20@{VALIDATION_SEED_BASE}", f"generated:tight:10@{VALIDATION_SEED_BASE}"]
_SNAP = re.compile(r"step-(\d+)\.pt$")


def snapshots(run: str | Path, from_step: int = 0, every: int = 1) -> list[tuple[int, Path]]:
    """(step, path) of the run's policy snapshots from `from_step` on, every `every`-th of them
    (the last one always included), in step order."""
    d = Path(run) / "snapshots"
    if not d.is_dir():
        raise ConeracerError(f"run {run}: no snapshots/ folder (runs trained before snapshots existed have only "
                             "checkpoint.pt: export that, or train again)")
    found = sorted((int(m.group(1)), p) for p in d.iterdir() if (m := _SNAP.search(p.name)))
    found = [(s, p) for s, p in found if s >= from_step]
    if not found:
        raise ConeracerError(f"run {run}: no snapshot at or after step {from_step} in {d}")
    if every < 1:
        raise ConeracerError(f"--every {every}: use 1 or more")
    picked = found[::-1][::every][::-1]  # counted back from the last, which is always in
    return picked


def rank_key(row: dict) -> tuple:
    """Sort key, best first: most tracks completed, fewest off-track excursions, shortest mean lap."""
    lap = row["mean_lap_time_s"]
    return (-row["completed"], row["off_track"], lap if lap is not None else float("inf"), -row["step"])


def report_path(out: str | Path) -> Path:
    """Where select writes its table: MODEL.select.json beside the model."""
    out = Path(out)
    return out.with_name(out.name.removesuffix(".onnx") + ".select.json")


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _drive(model: Path, specs, profile, seed, jobs) -> dict:
    from training.evaluate import evaluate

    res = evaluate(str(model), specs, profile, seed=seed, jobs=jobs, baseline=False)
    return {"completed": res["completed"], "tracks": res["tracks"], "completion_rate": res["completion_rate"],
            "mean_lap_time_s": res["mean_lap_time_s"], "off_track": res["off_track"], "cones_hit": res["cones_hit"],
            "groups": {g: v["model"]["completed"] for g, v in res["groups"].items()}, "failed": res["failed"]}


def select(runs, out: str | Path, specs: list[str] | None = None, *, profile: str | None = None,
           from_step: int = 0, every: int = 1, jobs: int = 1, seed: int = 0, ensemble: int = 1, progress=None) -> dict:
    """Rank the runs' snapshots on validation tracks and export the best (or the best K's ensemble) to `out`."""
    from training.export import export

    runs = [Path(r) for r in ([runs] if isinstance(runs, (str, Path)) else runs)]
    specs = specs or DEFAULT_TRACKS
    if ensemble < 1:
        raise ConeracerError(f"--ensemble {ensemble}: use 1 (the best snapshot alone) or more")
    snaps = [(run, step, path) for run in runs for step, path in snapshots(run, from_step, every)]
    if ensemble > len(snaps):
        raise ConeracerError(f"--ensemble {ensemble}: only {len(snaps)} snapshots to choose from")
    known = {}
    rp = report_path(out)
    if rp.is_file():
        try:
            old = json.loads(rp.read_text())
            if old.get("tracks") == specs and old.get("seed") == seed:
                known = {r["sha256"]: r for r in old.get("snapshots", []) if "sha256" in r}
        except (ValueError, KeyError, TypeError):
            known = {}  # an unreadable earlier report: drive everything again
    rows = []
    with tempfile.TemporaryDirectory(prefix="coneracer-select-") as tmp:
        for i, (run, step, path) in enumerate(snaps):
            sha = _sha(path)
            if sha in known:
                row = {**known[sha], "run": str(run), "step": step, "snapshot": str(path), "reused": True}
            else:
                model = Path(tmp) / f"{i}-step-{step}.onnx"
                exp = export(path, model, parity_n=200)
                row = {"run": str(run), "step": step, "snapshot": str(path), "sha256": sha,
                       **_drive(model, specs, profile or exp["metadata"]["profile"], seed, jobs)}
            rows.append(row)
            if progress:
                progress(row)
        ranked = sorted(rows, key=rank_key)
        best = ranked[0]
        chosen = [r["snapshot"] for r in ranked[:ensemble]]
        ens_row = None
        if ensemble > 1:
            model = Path(tmp) / "ensemble.onnx"
            exp = export(chosen, model, parity_n=200)
            ens_row = {"members": chosen, **_drive(model, specs, profile or exp["metadata"]["profile"], seed, jobs)}
            if progress:
                progress({**ens_row, "run": "ensemble", "step": len(chosen)})
    fig = ens_row or best
    selection = {"tracks": specs, "seed": seed, "snapshots": len(rows), "runs": [str(r) for r in runs],
                 "steps": [r["step"] for r in ranked[:ensemble]], "completed": fig["completed"], "of": fig["tracks"],
                 "mean_lap_time_s": fig["mean_lap_time_s"]}
    # the full parity check on the one that ships
    final = export(chosen if ensemble > 1 else best["snapshot"], out, extra={"selection": json.dumps(selection)})
    result = {"runs": [str(r) for r in runs], "tracks": specs, "seed": seed, "chosen": best["snapshot"],
              "chosen_step": best["step"], "ensemble": ens_row, "model": final["model"],
              "max_abs_diff": final["max_abs_diff"], "snapshots": rows}
    rp.write_text(json.dumps(result, indent=1) + "\n")
    return result
