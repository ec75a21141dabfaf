"""`coneracer report LOG --out DIR`: figures and an index page for a logged drive.

From the drive log alone (edge/log/drivelog.py), no simulation truth needed:
- `trajectory.png`: the car's path (the SLAM pose) coloured by speed, over the last SLAM map;
- `timeseries.png`: speed, steering, torque and brake over time, with the AS state transitions
  and the faults marked;
- `laps.png`: the lap times;
- `latency.png`: the core's compute time per tick and per detection frame (`/loop/latency`);
- `report.json`: the figures' numbers (duration, laps, lap times, states, faults, the VCU's last
  SHUTDOWN_CAUSE, latency percentiles); `index.html` shows all of it.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from edge.errors import ConeracerError
from edge.log.channels import ACTION, AS_STATE, HEALTH, LAP, LATENCY, MAP, META, POSE
from edge.log.replay import read_log

COLOUR = {0: "#1f4fff", 1: "#f0c800", 2: "#ff8000", 3: "#888888"}


def _by_channel(records) -> dict[str, list[dict]]:
    """One pass over the drive: each channel's documents, in order."""
    by: dict[str, list[dict]] = {}
    for r in records:
        by.setdefault(r.channel, []).append(r.doc)
    return by


def _series(by, channel, *keys):
    rows = by.get(channel, [])
    return {k: np.array([d.get(k) if d.get(k) is not None else np.nan for d in rows], float) for k in keys}


def _latency(by) -> dict[str, np.ndarray]:
    out: dict[str, list[float]] = {}
    for d in by.get(LATENCY, []):
        out.setdefault(d.get("what"), []).append(d["ms"])
    return {k: np.array(v, float) for k, v in out.items()}


def summarise(records, by: dict | None = None) -> dict:
    """A drive log's summary: laps, states, faults, latency, from the records alone."""
    by = _by_channel(records) if by is None else by
    meta = (by.get(META) or [{}])[0]
    ts = [r.doc["t"] for r in records if isinstance(r.doc, dict) and isinstance(r.doc.get("t"), (int, float))]
    laps = by.get(LAP, [])
    states = [[round(d["t"], 3), d["as_state"]] for d in by.get(AS_STATE, [])]
    faults = [{"t": round(r.doc.get("t", float("nan")), 3), "channel": r.channel, **{k: v for k, v in r.doc.items() if k != "t"}}
              for r in records if r.channel.startswith("/health/")]
    health = by.get(HEALTH, [])
    latched = sorted({f for h in health for f in (h.get("faults") or [])} | ({health[-1]["fault"]} if health and health[-1].get("fault") else set()))
    lat = {}
    for what, ms in _latency(by).items():
        if what in ("tick", "detections") and len(ms):
            lat[what] = {"n": int(len(ms)), "p50_ms": round(float(np.percentile(ms, 50)), 3),
                         "p99_ms": round(float(np.percentile(ms, 99)), 3), "max_ms": round(float(ms.max()), 3)}
    return {"profile": meta.get("profile"), "policy": meta.get("policy"), "model_sha256": meta.get("model_sha256"),
            "duration_s": round(max(ts) - min(ts), 3) if ts else 0.0, "records": len(records),
            "laps": len(laps), "lap_times_s": [round(d["lap_time_s"], 3) for d in laps], "as_states": states,
            "final_state": states[-1][1] if states else None, "faults": faults[:50], "supervisor_faults": latched,
            # why the VCU last said it shut down (SHUTDOWN_CAUSE; None in logs from before the car kept it)
            "vcu_shutdown_cause": next((h["vcu_shutdown_cause"] for h in reversed(health) if "vcu_shutdown_cause" in h), None),
            "latency": lat}


def _markers(ax, summary):
    for t, s in summary["as_states"]:
        ax.axvline(t, color="0.6", lw=0.8, ls="--")
    for f in summary["faults"]:
        ax.axvline(f["t"], color="red", lw=1.0)


def report(log: str | Path, out: str | Path) -> dict:
    """Figures, report.json and index.html for a drive log under `out`; returns the summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rr = read_log(log)
    recs = rr.records
    if not recs:
        raise ConeracerError(f"drive log {log}: no records")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    by = _by_channel(recs)
    s = summarise(recs, by)
    s["log"], s["truncated"] = str(log), rr.truncated
    pose = _series(by, POSE, "t", "x", "y", "yaw", "speed_mps")
    act = _series(by, ACTION, "t", "steer_rad", "accel_mps2", "torque_front_nm", "torque_rear_nm", "brake_pct")
    maps = by.get(MAP, [])
    latency = _latency(by)
    figs = []

    fig, ax = plt.subplots(figsize=(8, 7))
    if maps:
        m = maps[-1]
        cols = [COLOUR.get(int(c), "#888888") for c in m["colour"]]
        ax.scatter(m["x"], m["y"], c=cols, s=14, marker="^", label=f"SLAM map ({len(m['x'])} landmarks)", zorder=2)
    if len(pose["t"]):
        sc = ax.scatter(pose["x"], pose["y"], c=pose["speed_mps"], s=3, cmap="viridis", zorder=3)
        fig.colorbar(sc, ax=ax, label="speed m/s")
    ax.set_aspect("equal")
    ax.set_xlabel("x m (map)")
    ax.set_ylabel("y m (map)")
    ax.set_title(f"{s['profile']}, {s['policy']}: {s['laps']} laps, {s['final_state']}")
    if maps:
        ax.legend(loc="best", fontsize=8)
    figs.append(("trajectory.png", "Trajectory (SLAM pose, coloured by speed) over the last SLAM map", fig))

    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    axs[0].plot(pose["t"], pose["speed_mps"], lw=1)
    axs[0].set_ylabel("speed m/s")
    axs[1].plot(act["t"], act["steer_rad"], lw=1)
    axs[1].set_ylabel("steer rad")
    axs[2].plot(act["t"], np.nan_to_num(act["torque_front_nm"]) + np.nan_to_num(act["torque_rear_nm"]), lw=1, label="torque Nm (protocol)")
    axs[2].plot(act["t"], act["brake_pct"], lw=1, label="brake %")
    axs[2].legend(loc="upper right", fontsize=8)
    axs[2].set_xlabel("t s (dashed: AS state changes, red: faults)")
    for a in axs:
        _markers(a, s)
    figs.append(("timeseries.png", "Speed, steering, torque and brake", fig))

    fig, ax = plt.subplots(figsize=(6, 3.5))
    if s["lap_times_s"]:
        ax.bar(range(1, len(s["lap_times_s"]) + 1), s["lap_times_s"])
        for i, v in enumerate(s["lap_times_s"], 1):
            ax.text(i, v, f"{v:.2f}", ha="center", va="bottom", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no lap completed", ha="center", transform=ax.transAxes)
    ax.set_xlabel("lap")
    ax.set_ylabel("lap time s")
    figs.append(("laps.png", "Lap times", fig))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for what in ("tick", "detections"):
        ms = latency.get(what)
        if ms is not None and len(ms):
            st = s["latency"][what]
            ax.hist(ms, bins=60, alpha=0.6, label=f"{what}: p50 {st['p50_ms']} ms, p99 {st['p99_ms']} ms")
    if s["latency"]:
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no /loop/latency records in this log", ha="center", transform=ax.transAxes)
    ax.set_xlabel("core compute time per event, ms")
    figs.append(("latency.png", "Loop latency", fig))

    for name, _, f in figs:
        f.tight_layout()
        f.savefig(out / name, dpi=110)
        plt.close(f)
    s["figures"] = [n for n, _, _ in figs]
    (out / "report.json").write_text(json.dumps(s, indent=1, default=str) + "\n")
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(s[k]))}</td></tr>" for k in (
        "profile", "policy", "model_sha256", "duration_s", "laps", "lap_times_s", "final_state", "supervisor_faults",
        "vcu_shutdown_cause", "latency", "truncated", "log"))
    imgs = "".join(f"<h2>{html.escape(title)}</h2><img src='{name}' style='max-width:100%'>" for name, title, _ in figs)
    states = "".join(f"<li>{t} s: {html.escape(st)}</li>" for t, st in s["as_states"])
    faults = "".join(f"<li>{f['t']} s: {html.escape(json.dumps(f, default=str))}</li>" for f in s["faults"]) or "<li>none</li>"
    (out / "index.html").write_text(
        f"<!doctype html><meta charset='utf-8'><title>coneracer drive report</title>"
        f"<h1>Drive report</h1><table>{rows}</table><h2>AS states</h2><ul>{states}</ul>"
        f"<h2>Faults</h2><ul>{faults}</ul>{imgs}\n")
    return s
