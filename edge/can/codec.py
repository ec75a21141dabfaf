"""The ADS-DV AI<->VCU CAN codec: cantools over the project's DBC, SI units at its edges.

`ads_dv.dbc` (beside this file) holds the twelve AI2VCU/VCU2AI messages of the FS-AI ADS-DV
interface with the reference DBC's bit layout (held to it signal by signal by the tests); the
steering signals carry the 2026 car's +-30 deg range (the 2021 DBC says +-21; see PROTOCOL.md).

Signal values cross this module in SI, named from the DBC signal with the unit as a suffix:
deg -> `_rad` (radians), km/h -> `_mps`, Nm -> `_nm`, rpm -> `_rpm`, % -> `_pct`; unit-less
signals keep their name, lower case (`STEER_REQUEST` -> `steer_request_rad`,
`HYD_PRESS_F_REQ_pct` -> `hyd_press_f_req_pct`, `HANDSHAKE` -> `handshake`).

Decoding never raises: unknown identifiers, extended frames, a wrong DLC, undecodable payloads and
values outside a signal's range are counted in `CodecStats` and the frame is dropped.
"""

from __future__ import annotations

import math
import operator
from math import isfinite
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import can
import cantools

DBC_PATH = Path(__file__).with_name("ads_dv.dbc")

AI2VCU = ("AI2VCU_Status", "AI2VCU_Drive_F", "AI2VCU_Drive_R", "AI2VCU_Steer", "AI2VCU_Brake")
VCU2AI = ("VCU2AI_Status", "VCU2AI_Drive_F", "VCU2AI_Drive_R", "VCU2AI_Steer", "VCU2AI_Brake",
          "VCU2AI_Speeds", "VCU2AI_Wheel_counts")

# identifiers the AI must never transmit (PROTOCOL.md)
RESERVED_IDS = ({0x000} | set(range(0x080, 0x085)) | set(range(0x120, 0x125)) | set(range(0x181, 0x185))
                | set(range(0x600, 0x641)) | set(range(0x700, 0x706)))

_UNITS = {"deg": ("_rad", math.pi / 180.0), "km/h": ("_mps", 1.0 / 3.6), "Nm": ("_nm", 1.0),
          "rpm": ("_rpm", 1.0), "%": ("_pct", 1.0)}


# can.Message(..., check=False) only stores its arguments (and copies data into a bytearray), but
# through a keyword-argument call that costs three times as much as setting its slots; the HIL
# builds some 2,400 messages per simulated second. The fast path is taken only while python-can's
# Message has exactly these slots, so a python-can that adds a field falls back to the constructor.
_MESSAGE_SLOTS = {"arbitration_id", "bitrate_switch", "channel", "data", "dlc", "error_state_indicator",
                  "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame", "is_rx", "timestamp"}
_FAST_MESSAGE = set(getattr(can.Message, "__slots__", ())) - {"__weakref__"} == _MESSAGE_SLOTS


_new = object.__new__
_PLAIN = (int, float, bool)  # what an integer signal's fast path takes (numpy scalars take the general one)


def make_message(arbitration_id: int, data, dlc: int, timestamp: float = 0.0, *, is_extended_id: bool = False,
                 is_remote_frame: bool = False, is_error_frame: bool = False, channel=None, is_fd: bool = False,
                 is_rx: bool = True, bitrate_switch: bool = False, error_state_indicator: bool = False) -> can.Message:
    """The can.Message that `can.Message(..., check=False)` builds from these arguments (data copied)."""
    if not _FAST_MESSAGE:  # pragma: no cover - a python-can whose Message has other fields
        return can.Message(timestamp=timestamp, arbitration_id=arbitration_id, is_extended_id=is_extended_id,
                           is_remote_frame=is_remote_frame, is_error_frame=is_error_frame, channel=channel, dlc=dlc,
                           data=data, is_fd=is_fd, is_rx=is_rx, bitrate_switch=bitrate_switch,
                           error_state_indicator=error_state_indicator, check=False)
    m = _new(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = arbitration_id
    m.is_extended_id = is_extended_id
    m.is_remote_frame = is_remote_frame
    m.is_error_frame = is_error_frame
    m.channel = channel
    m.is_fd = is_fd
    m.is_rx = is_rx
    m.bitrate_switch = bitrate_switch
    m.error_state_indicator = error_state_indicator
    m.data = bytearray() if data is None or is_remote_frame else bytearray(data)
    m.dlc = len(m.data) if dlc is None else dlc
    return m


def copy_message(msg: can.Message, timestamp: float, channel, is_rx: bool) -> can.Message:
    """A receiver's copy of `msg` (its own data), as python-can's virtual bus builds one."""
    return make_message(msg.arbitration_id, msg.data, msg.dlc, timestamp, is_extended_id=msg.is_extended_id,
                        is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, channel=channel,
                        is_fd=msg.is_fd, is_rx=is_rx, bitrate_switch=msg.bitrate_switch,
                        error_state_indicator=msg.error_state_indicator)


class CodecError(ValueError):
    """An outgoing value the protocol cannot carry (a caller's bug: clamp before encoding)."""


@dataclass
class CodecStats:
    """Counts of decoded and rejected frames, by why they were rejected."""
    decoded: int = 0
    unknown_id: int = 0
    bad_dlc: int = 0
    malformed: int = 0
    out_of_range: int = 0

    @property
    def rejected(self) -> int:
        """Frames rejected for any reason."""
        return self.unknown_id + self.bad_dlc + self.malformed + self.out_of_range

    def as_dict(self) -> dict:
        """The counts as a plain dict (health, logs)."""
        return {"decoded": self.decoded, "unknown_id": self.unknown_id, "bad_dlc": self.bad_dlc,
                "malformed": self.malformed, "out_of_range": self.out_of_range}


@dataclass(frozen=True)
class _Sig:
    dbc: str  # DBC signal name
    si: str  # SI name
    factor: float  # SI = DBC value * factor
    minimum: float | None
    maximum: float | None
    scale: float


@dataclass(slots=True)  # not frozen: a frozen dataclass's __init__ costs three times as much, per frame
class Frame:
    """A decoded frame: message name, SI values, receive timestamp (the bus's, seconds). Each
    decode returns a new Frame with its own values dict."""

    name: str
    values: dict
    timestamp: float = 0.0


def si_name(signal_name: str, unit: str | None) -> str:
    """A DBC signal's SI name: lower case with its SI unit's suffix (a km/h signal gets `_mps`, deg `_rad`)."""
    base = signal_name.lower()
    suffix, _ = _UNITS.get(unit or "", ("", 1.0))
    if suffix and base.endswith(suffix):
        return base
    return base + suffix


@lru_cache(maxsize=4)
def load_database(path: str | Path = DBC_PATH) -> cantools.database.can.Database:
    """The DBC at `path` as a cantools database."""
    return cantools.database.load_file(str(path))


class Codec:
    """Encode and decode ADS-DV frames by message name, SI values at its edges (cantools over the DBC)."""

    def __init__(self, dbc: str | Path = DBC_PATH):
        self.db = load_database(str(dbc))
        self.stats = CodecStats()
        # per identifier: (name, length, message, its decodings by payload)
        self._dec_spec = {m.frame_id: (m.name, m.length, m, {}) for m in self.db.messages}
        self._by_name = {m.name: m for m in self.db.messages}
        self._sigs: dict[str, list[_Sig]] = {}
        # frames repeat (status bits, limits, a car standing still): remember recent encodings and
        # decodings, keyed by the values / the payload, so cantools runs once per variant. Per
        # message: frame id, length, SI names in signal order, a getter of them, and the caches of
        # its encodings by SI values and by raw values, kept apart (1.0 rad and 1.0 deg are
        # different requests); a frame of integer signals has no raw cache (its SI values are its raw values)
        self._enc_spec: dict[str, tuple] = {}
        self._conv: dict[str, tuple[tuple, ...]] = {}  # per message: each signal's (dbc, si, factor, scale, min, max, integer)
        self._dbc_names: dict[str, tuple[str, ...]] = {}
        self._prev: dict[str, tuple[tuple, list]] = {}  # per message: the last SI values encoded and their raw values
        for m in self.db.messages:
            self._sigs[m.name] = [
                _Sig(s.name, si_name(s.name, s.unit), _UNITS.get(s.unit or "", ("", 1.0))[1],
                     s.minimum, s.maximum, s.scale)
                for s in m.signals
            ]
            conv = self._conv[m.name] = tuple(
                (s.dbc, s.si, s.factor, s.scale, s.minimum, s.maximum, type(s.scale) is int and s.scale == 1 and s.factor == 1.0)
                for s in self._sigs[m.name])
            names = tuple(c[1] for c in conv)
            getter = operator.itemgetter(*names) if len(names) > 1 else (lambda d, k=names[0]: (d[k],))
            integer = all(c[6] for c in conv)
            self._enc_spec[m.name] = (m.frame_id, m.length, names, getter, {}, None if integer else {})
            self._dbc_names[m.name] = tuple(c[0] for c in conv)

    def choice(self, name: str, si: str, value: int) -> str:
        """The DBC's name for an enumerated signal's value (`choice("VCU2AI_Status", "shutdown_cause",
        1)` -> "AI_COMPUTER_REQUEST"), or the number as text where the DBC names none."""
        dbc = next((s.dbc for s in self._sigs[name] if s.si == si), None)
        choices = self._by_name[name].get_signal_by_name(dbc).choices if dbc else None
        return str(choices[value]) if choices and value in choices else str(value)

    def frame_id(self, name: str) -> int:
        """The CAN identifier of message `name`."""
        return self._by_name[name].frame_id

    def signal_names(self, name: str) -> list[str]:
        """The SI names of message `name`'s signals."""
        return [s.si for s in self._sigs[name]]

    def encode(self, name: str, values: dict, timestamp: float = 0.0) -> can.Message:
        """SI values -> can.Message. Missing signals are 0; a value out of range raises CodecError."""
        frame_id, length, names, getter, si_cache, _ = self._enc_spec[name]
        try:
            key = getter(values)  # every signal given: the values in signal order
        except KeyError:
            key = tuple(map(values.get, names))  # None for a missing signal (encoded as 0)
        data = si_cache.get(key)
        if data is None:
            data = self._encode_miss(name, key)
        return make_message(frame_id, data, length, timestamp)

    def _encode_miss(self, name: str, values: tuple) -> bytes:
        conv = self._conv[name]
        _, _, _, _, si_cache, raw_cache = self._enc_spec[name]
        # a frame's signals mostly repeat from its previous encoding (one value changed): a signal
        # whose value equals the last one's takes the last one's raw value (a function of the value)
        prev_values, prev_raw = self._prev.get(name, (values, (None,) * len(conv)))
        xs = []
        for c, v, pv, px in zip(conv, values, prev_values, prev_raw):
            if px is not None and v == pv:
                xs.append(px)
                continue
            dbc, si, factor, scale, lo, hi, integer = c
            if v is None:
                v = 0
            if integer and type(v) in _PLAIN:  # scale 1, SI unit = DBC unit: counts, rpm, states
                try:
                    x = round(v)  # round(v / 1) * 1
                except (OverflowError, ValueError):
                    raise CodecError(f"{name}.{si} = {v!r} is not finite") from None
            else:
                x = v / factor if factor != 1.0 else v
                if not isfinite(x):
                    raise CodecError(f"{name}.{si} = {v!r} is not finite")
                # quantise to the signal's resolution first, so a value a hair past a limit is clamped
                x = round(x / scale) * scale
            if lo is not None:
                if not (lo - 1e-9 <= x <= hi + 1e-9):
                    raise CodecError(f"{name}.{si} = {v!r} outside [{lo}, {hi}] (DBC units)")
                x = lo if x < lo else (hi if x > hi else x)
            xs.append(x)
        self._prev[name] = (values, xs)
        # SI values that quantise alike share one cantools encoding (for a frame of integer signals
        # the SI values are the raw values, and the SI cache above has already missed)
        raw_key = tuple(xs)
        data = None if raw_cache is None else raw_cache.get(raw_key)
        if data is None:
            raw = dict(zip(self._dbc_names[name], xs))
            # ranges are checked above; cantools still refuses what the bits cannot hold
            try:
                data = self._by_name[name].encode(raw, scaling=True, strict=False)
            except Exception as e:  # noqa: BLE001 - cantools raises several types
                raise CodecError(f"{name}: cannot encode ({e})") from None
            if raw_cache is not None:
                if len(raw_cache) > 4096:
                    raw_cache.clear()
                raw_cache[raw_key] = data
        if len(si_cache) > 4096:
            si_cache.clear()
        si_cache[values] = data
        return data

    def decode(self, m: can.Message) -> Frame | None:
        """can.Message -> Frame with SI values, or None (counted) for anything not a valid ADS-DV frame."""
        spec = self._dec_spec.get(m.arbitration_id) if not m.is_extended_id else None
        if spec is None or m.is_remote_frame or m.is_error_frame:
            self.stats.unknown_id += 1
            return None
        name, length, msg, cache = spec
        data = bytes(m.data)
        if len(data) != length or m.dlc != length:
            self.stats.bad_dlc += 1
            return None
        hit = cache.get(data)
        if hit is not None:
            self.stats.decoded += 1
            return Frame(name, dict(hit), m.timestamp)
        try:
            raw = msg.decode(data, decode_choices=False, scaling=True)
        except Exception:  # cantools raises several types on corrupt payloads  # noqa: BLE001
            self.stats.malformed += 1
            return None
        out = {}
        for dbc, si, factor, _, lo, hi, _ in self._conv[name]:
            x = raw[dbc]
            if lo is not None and not (lo - 1e-9 <= x <= hi + 1e-9):
                self.stats.out_of_range += 1
                return None
            out[si] = x * factor if factor != 1.0 else x
        self.stats.decoded += 1
        if len(cache) > 4096:
            cache.clear()
        cache[data] = out
        return Frame(name, dict(out), m.timestamp)
