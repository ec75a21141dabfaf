"""Bounded parsing of the JSON payloads the car receives (detections, IMU, e-stop).

Every payload is held to limits *before* the JSON parser sees it, so that no message, however
built, can take the core more than a bounded time or raise anything but `PayloadError`:

- its size in bytes (`max_bytes`, per schema);
- its number of containers (`[` and `{` anywhere in the text: an upper bound on the nesting
  depth that Python's recursive decoder would otherwise turn into a RecursionError);
- every number: at most 24 characters for an integer (Python refuses to parse over 4,300
  digits with a ValueError, and a 10^400 integer overflows a float), at most 32 for a float,
  finite (10^400 parses to inf), and no NaN / Infinity constants.

`load(payload, what, max_bytes)` returns the parsed document or raises `PayloadError` naming
`what` and the limit it broke.
"""

from __future__ import annotations

import json
import math

from edge.errors import ConeracerError

MAX_CONTAINERS = 32  # a detection message has 9; an IMU or e-stop message 1
MAX_INT_CHARS = 24
MAX_FLOAT_CHARS = 32


class PayloadError(ConeracerError):
    """A message that does not follow its schema; the text names what is wrong."""


def _parse_int(s: str) -> int:
    if len(s) > MAX_INT_CHARS:
        raise PayloadError(f"an integer of {len(s)} characters (at most {MAX_INT_CHARS})")
    return int(s)


def _parse_float(s: str) -> float:
    if len(s) > MAX_FLOAT_CHARS:
        raise PayloadError(f"a number of {len(s)} characters (at most {MAX_FLOAT_CHARS})")
    v = float(s)
    if not math.isfinite(v):
        raise PayloadError(f"a number out of range ({s})")
    return v


def _parse_constant(s: str):
    raise PayloadError(f"{s} is not a number this schema takes")


_DECODER = json.JSONDecoder(parse_int=_parse_int, parse_float=_parse_float, parse_constant=_parse_constant)


def load(payload, what: str, max_bytes: int):
    """The JSON document in `payload` (bytes or str), held to the limits above."""
    if isinstance(payload, (bytearray, memoryview)):
        payload = bytes(payload)
    if isinstance(payload, bytes):
        if len(payload) > max_bytes:
            raise PayloadError(f"{what}: {len(payload)} bytes, over the limit of {max_bytes}")
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError as e:
            raise PayloadError(f"{what}: not JSON (not UTF-8: {e.reason} at byte {e.start})") from None
    elif isinstance(payload, str):
        if len(payload) > max_bytes:
            raise PayloadError(f"{what}: {len(payload)} characters, over the limit of {max_bytes}")
        text = payload
    else:
        raise PayloadError(f"{what}: payload must be bytes, got {type(payload).__name__}")
    containers = text.count("[") + text.count("{")
    if containers > MAX_CONTAINERS:
        raise PayloadError(f"{what}: {containers} arrays/objects, over the limit of {MAX_CONTAINERS} (nested too deep?)")
    try:
        return _DECODER.decode(text)
    except PayloadError as e:
        raise PayloadError(f"{what}: {e}") from None
    except (json.JSONDecodeError, ValueError, RecursionError, OverflowError) as e:
        raise PayloadError(f"{what}: not JSON ({type(e).__name__}: {str(e)[:80]})") from None


def number(doc: dict, key: str, what: str, *, lo: float = -math.inf, hi: float = math.inf, default=None) -> float:
    """A finite number (not a bool) in [lo, hi] under `key`, as a float."""
    v = doc.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise PayloadError(f"{what}: {key} must be a finite number (got {_short(v)})")
    if not lo <= v <= hi:
        raise PayloadError(f"{what}: {key} = {v!r} outside [{lo:g}, {hi:g}]")
    return float(v)


def exact_int(v, want: int) -> bool:
    """`v` is the integer `want` (a JSON true is not 1)."""
    return isinstance(v, int) and not isinstance(v, bool) and v == want


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."
