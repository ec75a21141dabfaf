"""Export a drive log for the field's tools: CAN frames through python-can's writers (candump
`.log`, Vector `.asc`, `.blf`, `.csv`: whatever `can.Logger` knows by the file's extension; readable
by can-utils and SavvyCAN), and detections and poses to CSV."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import can

from edge.errors import ConeracerError
from edge.log.channels import CAN_RX, CAN_TX, DETECTIONS, POSE, doc_message
from edge.log.replay import read_log


def export_can(log: str | Path, out: str | Path, channel: str = "can0") -> int:
    """Every CAN frame of the drive (rx and tx, in log order) to `out`; returns the count."""
    out = Path(out)
    rr = read_log(log)
    try:
        writer = can.Logger(str(out))
    except ValueError as e:
        raise ConeracerError(f"cannot write CAN frames to {out}: {e} (use .log, .asc, .blf or .csv)") from None
    n = 0
    try:
        for rec in rr.records:
            if rec.channel in (CAN_RX, CAN_TX):
                writer.on_message_received(doc_message(rec.doc, is_rx=rec.channel == CAN_RX, channel=channel))
                n += 1
    finally:
        writer.stop()
    return n


def export_csv(log: str | Path, out_dir: str | Path) -> dict:
    """`detections.csv` (t, stamp_s, seq, u/v left/right, colour per cone) and `pose.csv`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rr = read_log(log)
    nd = npose = 0
    with open(out / "detections.csv", "w", newline="") as fd, open(out / "pose.csv", "w", newline="") as fp:
        wd, wp = csv.writer(fd), csv.writer(fp)
        wd.writerow(["t", "stamp_s", "seq", "u_left", "v_left", "u_right", "v_right", "colour", "confidence"])
        wp.writerow(["t", "x", "y", "yaw", "speed_mps"])
        for rec in rr.records:
            if rec.channel == DETECTIONS:
                try:
                    p = json.loads(rec.doc["payload"])
                    c = p["cones"]
                    for k in range(len(c["u_left"])):
                        wd.writerow([rec.doc["t"], p["stamp_s"], p["seq"], c["u_left"][k], c["v_left"][k], c["u_right"][k],
                                     c["v_right"][k], c["colour"][k], c["confidence"][k]])
                        nd += 1
                except (ValueError, KeyError, TypeError, IndexError):
                    continue  # a malformed payload the car counted and dropped
            elif rec.channel == POSE:
                d = rec.doc
                wp.writerow([d["t"], d["x"], d["y"], d["yaw"], d["speed_mps"]])
                npose += 1
    return {"detections": nd, "poses": npose, "dir": str(out)}
