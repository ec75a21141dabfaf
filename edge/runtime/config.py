"""The edge daemon's configuration: a TOML file (`coneracer edge run --config FILE`), flags override.

    [can]        # python-can's own settings; leave interface out to use ~/.canrc / $CAN_INTERFACE
    interface = "socketcan"
    channel = "can0"
    bitrate = 500000
    [zenoh]
    car = "sim"                              # key prefix car/<car>/...
    connect = ["tcp/127.0.0.1:7447"]         # loopback only; multicast scouting is always off
    listen = []
    [ground]     # optional: a ground station off the car, TLS and user/password only (docs/ground-station.md)
    listen = "tls/192.168.1.10:7448"         # an IP literal of the car's own interface
    certificate = "/etc/coneracer/tls/car.pem"
    private_key = "/etc/coneracer/tls/car.key"
    users = "/etc/coneracer/ground-users.txt"  # zenoh's user:password dictionary
    [vehicle]
    profile = "ads-dv"                       # a shipped profile name or a path to a profile TOML
    [policy]
    kind = "pure-pursuit"                    # or "onnx"
    model = ""                               # the ONNX file for kind = "onnx"
    sha256 = ""                              # pin: the only model file (its SHA-256) the car may run
    budget_ms = 5.0                          # the model's inference p99 at warm-up must fit this
    envelope = "model"                       # the model's speed envelope, "off", or an aggressiveness (0, 1]
    [mission]
    laps = 2
    [slam]
    particles = 100
    seed = 0
    # any other SlamConfig setting (edge/slam/fastslam.py; docs/slam.md), e.g. odometry_trapezoid = true
    [log]
    dir = "logs"                             # "" disables the drive log
    segment_s = 60.0
    [loop]
    clock = "wall"                           # wall (the car) | vcu (lock-step with a HIL: one tick per VCU status)
    prefault_mb = 64                         # heap touched before the loop (edge/runtime/memory.py); default: sized from [slam], 0: off

Every key is optional. `SCHEMA` below is the one place each key is typed and ranged: a file is
checked against it when it loads, and flags (`coneracer edge run --particles ...`) are checked
against the same entries (`check`), so a wrong type, a value out of range, an unknown section or
key is one `ConeracerError` naming the key (or flag) and what it takes.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

from edge.errors import ConeracerError
from edge.planning.envelope import parse_setting


@dataclass(frozen=True)
class CanConfig:
    """`[can]`: the bus the car's CAN is on."""
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = 500000


@dataclass(frozen=True)
class ZenohConfig:
    """`[zenoh]`: the car's name (key prefix) and its loopback endpoints."""
    car: str = "sim"
    connect: tuple = ()
    listen: tuple = ()


@dataclass(frozen=True)
class GroundConfig:
    """The ground station's own zenoh session (edge/runtime/ground.py): off unless `listen` is set."""
    listen: str | None = None  # tls/IP:PORT on the car
    certificate: str | None = None  # the car's TLS certificate chain (PEM)
    private_key: str | None = None  # its private key (PEM)
    users: str | None = None  # zenoh's usrpwd dictionary file: one user:password per line


@dataclass(frozen=True)
class EdgeConfig:
    """The edge daemon's config: every section and key of the TOML, typed and ranged at load."""
    can: CanConfig = field(default_factory=CanConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    profile: str = "ads-dv"
    policy: str = "pure-pursuit"
    model: str | None = None
    model_sha256: str | None = None  # pin: the only model file the car may run
    budget_ms: float = 5.0  # the model's inference p99 at warm-up must fit this (edge/policy/runner.py)
    envelope: str = "model"  # edge/planning/envelope.py parse_setting: model | off | an aggressiveness such as "0.3"
    laps: int = 2
    particles: int = 100
    seed: int = 0
    log_dir: str | None = "logs"
    segment_s: float = 60.0
    clock: str = "wall"
    prefault_mb: int | None = None  # heap touched before the loop (edge/runtime/memory.py); None: sized from SLAM, 0: off
    slam: dict = field(default_factory=dict)  # SlamConfig settings beyond particles and seed (CoreConfig.slam)

    def as_dict(self) -> dict:
        """The config as plain data (the drive log's meta)."""
        return {"can": dict(self.can.__dict__), "zenoh": {k: list(v) if isinstance(v, tuple) else v for k, v in self.zenoh.__dict__.items()},
                "ground": dict(self.ground.__dict__),
                **{k: getattr(self, k) for k in ("profile", "policy", "model", "model_sha256", "budget_ms", "envelope", "laps",
                                                 "particles", "seed", "log_dir", "segment_s", "clock", "prefault_mb")},
                "slam": dict(self.slam)}


@dataclass(frozen=True)
class Key:
    """One configuration key: where it lives in the file, the field it sets, its flag, what it takes."""
    section: str
    name: str
    attr: str  # EdgeConfig field, or "SUB.X" for a field of a sub-config (SUBS)
    kind: type  # str, int, float, list (of str), or object (checked by its own parser in check())
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()
    empty_is_none: bool = False  # "" means "not set"
    flag: str | None = None

    def where(self) -> str:
        """`[section] name`, as an error names it."""
        return f"[{self.section}] {self.name}"


CAR_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
SHA256 = re.compile(r"^[0-9a-fA-F]{64}$")
SCHEMA = (
    Key("can", "interface", "can.interface", str, empty_is_none=True),
    Key("can", "channel", "can.channel", str, empty_is_none=True),
    Key("can", "bitrate", "can.bitrate", int, 10_000, 1_000_000),
    Key("zenoh", "car", "zenoh.car", str, flag="--car"),
    Key("zenoh", "connect", "zenoh.connect", list, flag="--zenoh-connect"),
    Key("zenoh", "listen", "zenoh.listen", list, flag="--zenoh-listen"),
    Key("ground", "listen", "ground.listen", str, empty_is_none=True),
    Key("ground", "certificate", "ground.certificate", str, empty_is_none=True),
    Key("ground", "private_key", "ground.private_key", str, empty_is_none=True),
    Key("ground", "users", "ground.users", str, empty_is_none=True),
    Key("vehicle", "profile", "profile", str, flag="--profile"),
    Key("policy", "kind", "policy", str, choices=("pure-pursuit", "onnx"), flag="--policy"),
    Key("policy", "model", "model", str, empty_is_none=True, flag="--model"),
    Key("policy", "sha256", "model_sha256", str, empty_is_none=True),
    Key("policy", "budget_ms", "budget_ms", float, 0.05, 100.0),
    Key("policy", "envelope", "envelope", object, flag="--envelope"),  # edge/planning/envelope.py parse_setting checks it
    Key("mission", "laps", "laps", int, 1, 1000, flag="--laps"),
    Key("slam", "particles", "particles", int, 1, 5000, flag="--particles"),
    Key("slam", "seed", "seed", int, 0, 2**32 - 1, flag="--seed"),
    Key("log", "dir", "log_dir", str, empty_is_none=True, flag="--log-dir"),
    Key("log", "segment_s", "segment_s", float, 1.0, 3600.0),
    Key("loop", "clock", "clock", str, choices=("wall", "vcu"), flag="--clock"),
    Key("loop", "prefault_mb", "prefault_mb", int, 0, 8192),
)
SUBS = ("can", "zenoh", "ground")  # EdgeConfig's sub-configs, keyed "SUB.field" in SCHEMA
BY_PLACE = {(k.section, k.name): k for k in SCHEMA}
BY_ATTR = {k.attr: k for k in SCHEMA}


def _typed(key: Key, v, where: str):
    """`v` as the key's type, or a ConeracerError naming `where` and what the key takes."""
    def bad(want: str):
        return ConeracerError(f"{where}: want {want}, got {v!r}")

    if key.kind is object:
        return v
    if key.kind is str:
        if not isinstance(v, str):
            raise bad("a string")
        if key.empty_is_none and v == "":
            return None
        if key.choices and v not in key.choices:
            raise bad(" or ".join(key.choices))
        return v
    if key.kind is list:
        if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
            raise bad('a list of strings, e.g. ["tcp/127.0.0.1:7447"]')
        return tuple(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise bad("a whole number" if key.kind is int else "a number")
    if key.kind is int:
        if isinstance(v, float) and not v.is_integer():
            raise bad("a whole number")
        v = int(v)
    else:
        v = float(v)
        if not math.isfinite(v):
            raise bad("a finite number")
    if (key.lo is not None and v < key.lo) or (key.hi is not None and v > key.hi):
        lo, hi = (int(key.lo), int(key.hi)) if key.kind is int else (key.lo, key.hi)
        raise ConeracerError(f"{where}: {v!r} is outside {lo}..{hi}")
    return v


def check(cfg: EdgeConfig, where=None) -> EdgeConfig:
    """Every field of `cfg` typed and ranged by SCHEMA (and the checks that need more than a range:
    the car's name, endpoints, the envelope, the pin, the log folder). `where(key)` names a field for
    the message (a file's `[section] key`, a flag); returns the config with its values normalised."""
    where = where or (lambda k: k.where())
    over: dict = {}
    subs: dict = {s: {} for s in SUBS}
    for key in SCHEMA:
        sub, _, name = key.attr.rpartition(".")
        v = getattr(getattr(cfg, sub) if sub else cfg, name)
        if v is None and (key.empty_is_none or key.attr in ("can.bitrate", "prefault_mb")):
            continue
        v = _typed(key, v, where(key))
        (subs[sub] if sub else over)[name] = v
    zen = subs["zenoh"]
    if not CAR_NAME.match(zen["car"]):
        raise ConeracerError(f"{where(BY_ATTR['zenoh.car'])}: {zen['car']!r} is not a car name "
                             "(letters, digits, - and _, up to 64: it becomes the key prefix car/<name>/)")
    from edge.runtime.zenoh_io import check_endpoint

    for attr in ("zenoh.connect", "zenoh.listen"):
        for ep in zen[attr.split(".")[1]]:
            try:
                check_endpoint(ep)
            except ConeracerError as e:
                raise ConeracerError(f"{where(BY_ATTR[attr])}: {e}") from None
    try:
        parse_setting(cfg.envelope)
    except ConeracerError as e:
        raise ConeracerError(f"{where(BY_ATTR['envelope'])}: {e}") from None
    if cfg.model_sha256 is not None and not SHA256.match(cfg.model_sha256):
        raise ConeracerError(f"{where(BY_ATTR['model_sha256'])}: want the model's SHA-256 as 64 hex digits "
                             f"(sha256sum MODEL.onnx), got {cfg.model_sha256!r}")
    if cfg.log_dir is not None:
        check_log_dir(cfg.log_dir, where(BY_ATTR["log_dir"]))
    from edge.runtime.ground import check_ground

    check_ground(replace(cfg.ground, **subs["ground"]), lambda name: where(BY_ATTR[f"ground.{name}"]))
    return replace(cfg, **{s: replace(getattr(cfg, s), **subs[s]) for s in SUBS}, **over)


def check_log_dir(path: str, where: str) -> None:
    """A folder the drive log can be written to (made if missing), or a ConeracerError naming it."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConeracerError(f"{where}: {p} exists and is not a folder")
    probe = p if p.exists() else next((q for q in p.parents if q.exists()), Path("."))
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConeracerError(f"{where}: {probe} is not writable (the drive log goes under {p})")


def parse_assignment(item: str, what: str, example: str) -> tuple[str, object]:
    """`KEY=VALUE` with VALUE in TOML syntax (a bare word is taken as a string): `--set`, `--slam`."""
    key, eq, raw = str(item).partition("=")
    key, raw = key.strip(), raw.strip()
    if not eq or not key:
        raise ConeracerError(f"{what} {item!r}: use KEY=VALUE, e.g. {example}")
    try:
        return key, tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return key, raw


def read_toml(path: str | Path, what: str) -> dict:
    """A TOML file as a dict, or one ConeracerError naming `what`, the file and the problem."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConeracerError(f"{what} {p}: no such file") from None
    except IsADirectoryError:
        raise ConeracerError(f"{what} {p}: is a folder, give the TOML file in it") from None
    except PermissionError:
        raise ConeracerError(f"{what} {p}: not readable (permission denied)") from None
    except UnicodeDecodeError:
        raise ConeracerError(f"{what} {p}: not a text file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConeracerError(f"{what} {p}: not valid TOML ({e})") from None


def load_config(path: str | Path | None) -> EdgeConfig:
    """The config at `path` (None: the defaults), checked; a bad key is one error naming it."""
    if path is None:
        return EdgeConfig()
    p = Path(path)
    raw = read_toml(p, "edge config")
    over: dict = {}
    subs: dict = {s: {} for s in SUBS}
    for section, body in raw.items():
        if not isinstance(body, dict):
            raise ConeracerError(f"edge config {p}: {section!r} must be a [section]")
        for k, v in body.items():
            key = BY_PLACE.get((section, k))
            if key is not None:
                v = _typed(key, v, f"edge config {p}: {key.where()}")
                sub, _, name = key.attr.rpartition(".")
                (subs[sub] if sub else over)[name] = v
            elif section == "slam":
                from edge.slam.fastslam import SlamConfig

                try:
                    over.setdefault("slam", {}).update(SlamConfig.parse_overrides({k: v}))
                except ConeracerError as e:
                    raise ConeracerError(f"edge config {p}: [slam] {e}") from None
            else:
                known = sorted(n for s_, n in BY_PLACE if s_ == section)
                hint = f" (known: {', '.join(known)})" if known else (
                    f" (sections: {', '.join(sorted({s_ for s_, _ in BY_PLACE}))})")
                raise ConeracerError(f"edge config {p}: unknown key [{section}] {k}{hint}")
    base = EdgeConfig()
    cfg = replace(base, **{s: replace(getattr(base, s), **subs[s]) for s in SUBS}, **over)
    cfg = check(cfg, lambda key: f"edge config {p}: {key.where()}")
    return replace(cfg, envelope=str(cfg.envelope))
