"""The edge daemon's configuration: a TOML file (`coneracer edge run --config FILE`), flags override.

    [can]        # python-can's own settings; leave interface out to use ~/.canrc / $CAN_INTERFACE
    interface = "socketcan"
    channel = "can0"
    bitrate = 500000
    [zenoh]
    car = "sim"                              # key prefix car/<car>/...
    connect = ["tcp/127.0.0.1:7447"]         # loopback only; multicast scouting is always off
    listen = []
    [vehicle]
    profile = "ads-dv"                       # a shipped profile name or a path to a profile TOML
    [policy]
    kind = "pure-pursuit"                    # or "onnx"
    model = ""                               # the ONNX file for kind = "onnx"
    envelope = "model"                       # the model's speed envelope, "off", or an aggressiveness (0, 1]
    [mission]
    laps = 2
    [slam]
    particles = 100
    seed = 0
    # any other SlamConfig setting (edge/fastslam.py; README, SLAM), e.g. odometry_trapezoid = true
    [log]
    dir = "logs"                             # "" disables the drive log
    segment_s = 60.0
    [loop]
    clock = "wall"                           # wall (the car) | vcu (lock-step with a HIL: one tick per VCU status)

Every key is optional; unknown sections or keys are an error naming them.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from edge.envelope import parse_setting
from edge.errors import ConeracerError


@dataclass(frozen=True)
class CanConfig:
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = 500000


@dataclass(frozen=True)
class ZenohConfig:
    car: str = "sim"
    connect: tuple = ()
    listen: tuple = ()


@dataclass(frozen=True)
class EdgeConfig:
    can: CanConfig = field(default_factory=CanConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    profile: str = "ads-dv"
    policy: str = "pure-pursuit"
    model: str | None = None
    envelope: str = "model"  # edge/envelope.py parse_setting: model | off | an aggressiveness such as "0.3"
    laps: int = 2
    particles: int = 100
    seed: int = 0
    log_dir: str | None = "logs"
    segment_s: float = 60.0
    clock: str = "wall"
    slam: dict = field(default_factory=dict)  # SlamConfig settings beyond particles and seed (CoreConfig.slam)

    def as_dict(self) -> dict:
        return {"can": dict(self.can.__dict__), "zenoh": {k: list(v) if isinstance(v, tuple) else v for k, v in self.zenoh.__dict__.items()},
                **{k: getattr(self, k) for k in ("profile", "policy", "model", "envelope", "laps", "particles", "seed", "log_dir", "segment_s", "clock")},
                "slam": dict(self.slam)}


_FLAT = {("vehicle", "profile"): "profile", ("policy", "kind"): "policy", ("policy", "model"): "model", ("policy", "envelope"): "envelope",
         ("mission", "laps"): "laps", ("slam", "particles"): "particles", ("slam", "seed"): "seed",
         ("log", "dir"): "log_dir", ("log", "segment_s"): "segment_s", ("loop", "clock"): "clock"}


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
    except tomllib.TOMLDecodeError as e:
        raise ConeracerError(f"{what} {p}: not valid TOML ({e})") from None


def load_config(path: str | Path | None) -> EdgeConfig:
    if path is None:
        return EdgeConfig()
    p = Path(path)
    raw = read_toml(p, "edge config")
    over: dict = {}
    for section, body in raw.items():
        if not isinstance(body, dict):
            raise ConeracerError(f"edge config {p}: {section!r} must be a [section]")
        if section in ("can", "zenoh"):
            cls = CanConfig if section == "can" else ZenohConfig
            names = {f.name for f in fields(cls)}
            bad = set(body) - names
            if bad:
                raise ConeracerError(f"edge config {p}: unknown key [{section}] {sorted(bad)[0]} (known: {', '.join(sorted(names))})")
            vals = {k: tuple(v) if isinstance(v, list) else v for k, v in body.items()}
            over[section] = cls(**vals)
            continue
        for k, v in body.items():
            if (section, k) in _FLAT:
                over[_FLAT[(section, k)]] = v
            elif section == "slam":
                from edge.fastslam import SlamConfig

                try:
                    over.setdefault("slam", {}).update(SlamConfig.parse_overrides({k: v}))
                except ConeracerError as e:
                    raise ConeracerError(f"edge config {p}: [slam] {e}") from None
            else:
                raise ConeracerError(f"edge config {p}: unknown key [{section}] {k}")
    cfg = replace(EdgeConfig(), **over)
    if cfg.clock not in ("wall", "vcu"):
        raise ConeracerError(f"edge config {p}: [loop] clock must be wall or vcu, not {cfg.clock!r}")
    try:
        parse_setting(cfg.envelope)
    except ConeracerError as e:
        raise ConeracerError(f"edge config {p}: [policy] envelope: {e}") from None
    cfg = replace(cfg, envelope=str(cfg.envelope))
    if cfg.log_dir == "":
        cfg = replace(cfg, log_dir=None)
    if cfg.model == "":
        cfg = replace(cfg, model=None)
    return cfg
