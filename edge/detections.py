"""The stereo cone detection message: what perception publishes and the car consumes.

Schema `coneracer/detections`, version 1, carried as UTF-8 JSON (zenoh key
`car/<name>/perception/cones`). Arrays are struct-of-arrays, one entry per detected cone:

    {
      "schema": "coneracer/detections", "version": 1,
      "seq": 17,                      # frame counter, increments by one per frame
      "stamp_s": 12.345,              # capture time on the car's clock, seconds
      "image_size": [1920, 1080],     # width, height of both images, pixels
      "cones": {
        "u_left": [...], "v_left": [...],     # cone centre in the left image, pixels
        "u_right": [...], "v_right": [...],   # the same cone in the right image, pixels
        "colour": ["blue", "yellow", "orange", "unknown", ...],
        "confidence": [...]                   # detector confidence, 0..1
      }
    }

`decode` checks everything and raises `PayloadError` naming the first problem; callers count and
drop such payloads, a bad message is never fatal.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from edge.errors import ConeracerError

SCHEMA = "coneracer/detections"
VERSION = 1
COLOURS = ("blue", "yellow", "orange", "unknown")
COLOUR_CODE = {c: i for i, c in enumerate(COLOURS)}
FIELDS = ("u_left", "v_left", "u_right", "v_right", "confidence")


class PayloadError(ConeracerError):
    """A message that does not follow its schema; the text names what is wrong."""


@dataclass
class DetectionFrame:
    seq: int
    stamp_s: float
    image_size: tuple[int, int]
    u_left: np.ndarray = field(default_factory=lambda: np.zeros(0))
    v_left: np.ndarray = field(default_factory=lambda: np.zeros(0))
    u_right: np.ndarray = field(default_factory=lambda: np.zeros(0))
    v_right: np.ndarray = field(default_factory=lambda: np.zeros(0))
    colour: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # codes into COLOURS
    confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return len(self.u_left)

    def encode(self) -> bytes:
        return json.dumps(
            {
                "schema": SCHEMA,
                "version": VERSION,
                "seq": int(self.seq),
                "stamp_s": float(self.stamp_s),
                "image_size": [int(self.image_size[0]), int(self.image_size[1])],
                "cones": {
                    **{k: [round(float(v), 3) for v in getattr(self, k)] for k in FIELDS},
                    "colour": [COLOURS[int(c)] for c in self.colour],
                },
            },
            separators=(",", ":"),
        ).encode()


def decode(payload: bytes | str) -> DetectionFrame:
    try:
        doc = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PayloadError(f"detections: not JSON ({e})") from None
    if not isinstance(doc, dict):
        raise PayloadError("detections: payload must be a JSON object")
    if doc.get("schema") != SCHEMA:
        raise PayloadError(f"detections: schema {doc.get('schema')!r}, expected {SCHEMA!r}")
    if doc.get("version") != VERSION:
        raise PayloadError(f"detections: version {doc.get('version')!r} not supported (this build reads {VERSION})")
    seq, stamp = doc.get("seq"), doc.get("stamp_s")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise PayloadError(f"detections: seq must be a non-negative integer, got {seq!r}")
    if not isinstance(stamp, (int, float)) or isinstance(stamp, bool) or not math.isfinite(stamp):
        raise PayloadError(f"detections: stamp_s must be a finite number, got {stamp!r}")
    size = doc.get("image_size")
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise PayloadError(f"detections: image_size must be [width, height] in pixels, got {size!r}")
    cones = doc.get("cones")
    if not isinstance(cones, dict):
        raise PayloadError("detections: 'cones' must be an object of arrays")
    arrays = {}
    n = None
    for k in (*FIELDS, "colour"):
        v = cones.get(k)
        if not isinstance(v, list):
            raise PayloadError(f"detections: cones.{k} must be an array")
        if n is None:
            n = len(v)
        elif len(v) != n:
            raise PayloadError(f"detections: cones.{k} has {len(v)} entries, cones.u_left has {n}")
        if k == "colour":
            bad = [c for c in v if c not in COLOUR_CODE]
            if bad:
                raise PayloadError(f"detections: unknown colour {bad[0]!r} (expected one of {', '.join(COLOURS)})")
            arrays[k] = np.array([COLOUR_CODE[c] for c in v], np.int8)
        else:
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise PayloadError(f"detections: cones.{k} must hold numbers")
            arrays[k] = np.array(v, float)
    return DetectionFrame(seq=seq, stamp_s=float(stamp), image_size=(size[0], size[1]), **arrays)
