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
drop such payloads, a bad message is never fatal. Limits: at most `MAX_BYTES` bytes and
`MAX_CONES` cones, numbers finite and short (edge/sensors/payload.py), pixel coordinates within half an
image of it, confidence in 0..1.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from edge.sensors.payload import PayloadError, _short, exact_int, load, number  # noqa: F401 (PayloadError re-exported)

SCHEMA = "coneracer/detections"
VERSION = 1
COLOURS = ("blue", "yellow", "orange", "unknown")
COLOUR_CODE = {c: i for i, c in enumerate(COLOURS)}
FIELDS = ("u_left", "v_left", "u_right", "v_right", "confidence")
# limits checked before and while parsing (edge/sensors/payload.py): no message may take the core long
MAX_BYTES = 64 * 1024  # 256 cones at full precision fit in about 30 KiB
MAX_CONES = 256  # more than any camera frame of a cone track holds; SLAM takes max_observations of them
MAX_IMAGE_PX = 16384
MAX_STAMP_S = 1e9  # about 30 years of monotonic clock


@dataclass
class DetectionFrame:
    """One stereo frame of cone detections: pixel positions in both images, colours, confidences."""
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
        """The frame as its zenoh payload (schema coneracer/detections)."""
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
    """A detection payload, bounded before it is parsed and checked field by field; PayloadError naming what is wrong.
    """
    doc = load(payload, "detections", MAX_BYTES)
    if not isinstance(doc, dict):
        raise PayloadError("detections: payload must be a JSON object")
    if doc.get("schema") != SCHEMA:
        raise PayloadError(f"detections: schema {_short(doc.get('schema'))}, expected {SCHEMA!r}")
    if not exact_int(doc.get("version"), VERSION):
        raise PayloadError(f"detections: version {_short(doc.get('version'))} not supported (this build reads {VERSION})")
    seq = doc.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < 2**63:
        raise PayloadError(f"detections: seq must be a non-negative 64-bit integer, got {_short(seq)}")
    stamp = number(doc, "stamp_s", "detections", lo=-MAX_STAMP_S, hi=MAX_STAMP_S)
    size = doc.get("image_size")
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_IMAGE_PX for v in size)):
        raise PayloadError(f"detections: image_size must be [width, height] in pixels (1..{MAX_IMAGE_PX}), got {_short(size)}")
    cones = doc.get("cones")
    if not isinstance(cones, dict):
        raise PayloadError("detections: 'cones' must be an object of arrays")
    arrays = {}
    n = None
    w, h = size
    for k in (*FIELDS, "colour"):
        v = cones.get(k)
        if not isinstance(v, list):
            raise PayloadError(f"detections: cones.{k} must be an array")
        if n is None:
            n = len(v)
            if n > MAX_CONES:
                raise PayloadError(f"detections: {n} cones in one frame, over the limit of {MAX_CONES}")
        elif len(v) != n:
            raise PayloadError(f"detections: cones.{k} has {len(v)} entries, cones.u_left has {n}")
        if k == "colour":
            bad = [c for c in v if not isinstance(c, str) or c not in COLOUR_CODE]
            if bad:
                raise PayloadError(f"detections: unknown colour {_short(bad[0])} (expected one of {', '.join(COLOURS)})")
            arrays[k] = np.array([COLOUR_CODE[c] for c in v], np.int8)
            continue
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise PayloadError(f"detections: cones.{k} must hold numbers")
        a = np.array(v, float)
        # a cone's centre lies in the image (a detector's box may overhang it a little)
        lo, hi = ((0.0, 1.0) if k == "confidence" else (-0.5 * w, 1.5 * w) if k.startswith("u") else (-0.5 * h, 1.5 * h))
        if len(a) and not (np.all(a >= lo) and np.all(a <= hi)):
            i = int(np.flatnonzero(~((a >= lo) & (a <= hi)))[0])
            raise PayloadError(f"detections: cones.{k}[{i}] = {a[i]:g} outside [{lo:g}, {hi:g}] for a {w}x{h} image")
        arrays[k] = a
    return DetectionFrame(seq=seq, stamp_s=stamp, image_size=(w, h), **arrays)
