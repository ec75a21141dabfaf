"""Track files in the formats the field already uses.

- EUFS CSV (eufs_sim): header `tag,x,y,direction,x_variance,y_variance,xy_covariance`; tags `blue`,
  `yellow`, `orange`, `big_orange`, `car_start` (direction = yaw in rad). Read and written.
- AMZ fssim YAML: `cones_left` (blue), `cones_right` (yellow), `cones_orange`, `cones_orange_big`,
  `starting_pose_front_wing` [x, y, yaw]; other keys (`tk_device`) are ignored. Read.

A file that cannot be read raises `TrackError` with one line naming the file, the row and the fix.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from hil.track import Track, TrackError

EUFS_HEADER = ["tag", "x", "y", "direction", "x_variance", "y_variance", "xy_covariance"]
EUFS_TAGS = {"blue", "yellow", "orange", "big_orange", "car_start"}


def read_eufs_csv(text: str, name: str = "track") -> Track:
    """A Track from EUFS CSV text (header checked, every row parsed), or TrackError naming the line."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or [c.strip() for c in rows[0]] != EUFS_HEADER:
        got = ",".join(rows[0]) if rows else "an empty file"
        raise TrackError(f"{name}: not an EUFS track CSV: header must be {','.join(EUFS_HEADER)}, got {got!r}")
    cones: dict[str, list] = {t: [] for t in EUFS_TAGS}
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(EUFS_HEADER):
            raise TrackError(f"{name}: line {lineno}: expected {len(EUFS_HEADER)} columns, got {len(row)}")
        tag = row[0].strip()
        if tag not in EUFS_TAGS:
            raise TrackError(f"{name}: line {lineno}: unknown tag {tag!r} (expected one of {', '.join(sorted(EUFS_TAGS))})")
        try:
            x, y, direction = float(row[1]), float(row[2]), float(row[3])
        except ValueError:
            raise TrackError(f"{name}: line {lineno}: x, y and direction must be numbers, got {row[1:4]}") from None
        cones[tag].append((x, y, direction))
    if len(cones["car_start"]) > 1:
        raise TrackError(f"{name}: more than one car_start row")
    start = np.array(cones["car_start"][0], float) if cones["car_start"] else None

    def arr(tag):
        return np.array([c[:2] for c in cones[tag]], float).reshape(-1, 2)

    return Track(name=name, blue=arr("blue"), yellow=arr("yellow"),
                 orange=np.vstack([arr("big_orange"), arr("orange")]), start_pose=start)


def read_fssim_yaml(text: str, name: str = "track") -> Track:
    """A Track from fssim YAML text, or TrackError naming what is wrong."""
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise TrackError(f"{name}: not valid YAML{where}: {getattr(e, 'problem', e)}") from None
    if not isinstance(doc, dict) or not ({"cones_left", "cones_right"} & set(doc)):
        raise TrackError(f"{name}: not an fssim track YAML: expected keys cones_left and cones_right")

    def arr(key):
        raw = doc.get(key) or []
        try:
            a = np.array(raw, float)
        except (TypeError, ValueError):
            raise TrackError(f"{name}: {key} must be a list of [x, y] pairs") from None
        if a.size == 0:
            return np.zeros((0, 2))
        if a.ndim != 2 or a.shape[1] < 2:
            raise TrackError(f"{name}: {key} must be a list of [x, y] pairs, got shape {a.shape}")
        return a[:, :2]

    start = None
    if "starting_pose_front_wing" in doc:
        try:
            start = np.array(doc["starting_pose_front_wing"], float).reshape(3)
        except (TypeError, ValueError):
            raise TrackError(f"{name}: starting_pose_front_wing must be [x, y, yaw]") from None
    return Track(name=name, blue=arr("cones_left"), yellow=arr("cones_right"),
                 orange=np.vstack([arr("cones_orange_big"), arr("cones_orange")]), start_pose=start)


def load_track(path: str | Path) -> Track:
    """Read a track file by extension (.csv EUFS, .yaml/.yml fssim)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise TrackError(f"{path}: cannot read track file ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise TrackError(f"{path}: not a text file (undecodable byte at offset {e.start})") from None
    name = path.stem
    suffix = path.suffix.lower()
    if suffix == ".csv":
        track = read_eufs_csv(text, name)
    elif suffix in (".yaml", ".yml"):
        track = read_fssim_yaml(text, name)
    else:
        raise TrackError(f"{path}: unknown track format {suffix!r}: use EUFS .csv or fssim .yaml")
    return track


def write_eufs_csv(track: Track, path: str | Path | None = None) -> str:
    """Write a track as EUFS CSV (and return the text). Orange cones are written as big_orange."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(EUFS_HEADER)
    if track.start_pose is not None:
        x, y, yaw = (float(v) for v in track.start_pose)
        w.writerow(["car_start", repr(x), repr(y), repr(yaw), 0.0, 0.0, 0.0])
    for tag, pts in (("blue", track.blue), ("yellow", track.yellow), ("big_orange", track.orange)):
        for x, y in pts:
            w.writerow([tag, repr(float(x)), repr(float(y)), 0.0, 0.01, 0.01, 0.0])
    text = out.getvalue()
    if path is not None:
        Path(path).write_text(text)
    return text


def track_files(folder: str | Path) -> list[Path]:
    """Every track file (.csv, .yaml, .yml) in a folder, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".csv", ".yaml", ".yml"))


__all__ = ["load_track", "read_eufs_csv", "read_fssim_yaml", "write_eufs_csv", "track_files"]
