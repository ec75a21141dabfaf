"""Process replay of a drive log: the logged inputs through a fresh edge core, every output compared.

`replay(log)` rebuilds the core from the log's `/meta/drive` (profile, policy, model, core config,
seed), feeds it the input channels in the order the daemon consumed them, and compares what it
produces with what was logged right after each input:

- `/can/tx` frames: exact (identifier and bytes);
- `/control/action`, `/state/pose`, `/state/lap`, `/state/as`: integers, booleans and strings
  exact, floats within `tolerance` (absolute, 1e-9 by default: the core is deterministic, so a
  replay on the same build matches bit for bit);
- other outputs (health, map snapshots, bad-payload notes) are produced but not compared.

The first divergence is reported with its time, channel, field and both values. A log whose last
segment was cut (a killed daemon) replays up to its last complete record and says where it ends;
a file that is not MCAP at all is an error naming the file and the offset.

`--model` / `--config` (`overrides`): the same inputs through another model or core parameters;
then the report summarises how the decisions differ instead of failing on the first one.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from edge.errors import ConeracerError
from edge.log.channels import CAN_TX, COMPARED, INPUTS, META, NOT_DIGESTED, PAYLOAD_INPUTS, can_doc, dispatch, input_of
from edge.planning.envelope import parse_setting
from edge.policy.runner import load_policy
from edge.profile import load_profile
from edge.runtime.core import CoreConfig, EdgeCore


@dataclass
class LogRecord:
    """One logged message: its channel and its JSON document."""
    channel: str
    doc: dict


@dataclass
class ReadResult:
    """A drive log's records in log order, how many segments held them, and where a cut one ended."""
    records: list
    segments: int
    truncated: str | None = None  # where a cut segment ends


def read_log(path: str | Path) -> ReadResult:
    """All records of a drive (a folder of segments, or one .mcap file), in file order."""
    from mcap.stream_reader import StreamReader

    path = Path(path)
    segs = sorted(path.glob("seg-*.mcap")) if path.is_dir() else [path]
    if not segs or not all(p.is_file() for p in segs):
        raise ConeracerError(f"drive log {path}: no seg-*.mcap segments (give a drive folder or an .mcap file)")
    records: list[LogRecord] = []
    truncated = None
    for seg in segs:
        channels: dict[int, str] = {}
        with open(seg, "rb") as f:
            head = f.read(8)
            if not head.startswith(b"\x89MCAP"):
                raise ConeracerError(f"drive log {seg}: not an MCAP file (bad magic at offset 0)")
            f.seek(0)
            reader = StreamReader(f, skip_magic=False)
            try:
                for rec in reader.records:
                    kind = type(rec).__name__
                    if kind == "Channel":
                        channels[rec.id] = rec.topic
                    elif kind == "Message":
                        records.append(LogRecord(channels[rec.channel_id], json.loads(rec.data)))
            except Exception as e:  # noqa: BLE001 - any way a cut tail (a half record, a half zstd chunk) fails to parse
                truncated = f"{seg.name} ends at byte {f.tell()} ({type(e).__name__}): replayed up to its last complete record"
    return ReadResult(records, len(segs), truncated)


@dataclass
class Mismatch:
    """The first output a replay computed differently from the log."""
    t: float
    channel: str
    field: str
    logged: object
    replayed: object

    def as_dict(self) -> dict:
        """As a plain dict (JSON)."""
        return dict(self.__dict__)


@dataclass
class ReplayReport:
    """What a replay fed, compared and found different."""
    inputs: int = 0
    outputs_compared: int = 0
    mismatches: int = 0
    first_mismatch: dict | None = None
    segments: int = 0
    truncated: str | None = None
    log_duration_s: float = 0.0
    wall_s: float = 0.0
    x_realtime: float = 0.0
    differences: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """As a plain dict (JSON)."""
        return dict(self.__dict__)


def _core_from_meta(meta: dict, overrides: dict | None):
    cfg = meta.get("config", {})
    profile = load_profile(cfg.get("profile", meta.get("profile")))
    over = overrides or {}
    model = over.get("model", meta.get("model"))
    kind = "onnx" if over.get("model") else meta.get("policy", "pure-pursuit")
    policy = load_policy(kind, profile, model, parse_setting(over.get("envelope", cfg.get("envelope", "model"))))
    if over.get("model") is None and meta.get("model_sha256") and getattr(policy, "model_sha256", None) != meta["model_sha256"]:
        raise ConeracerError(f"the log was driven by model {meta.get('model')} with SHA-256 {meta['model_sha256'][:12]}..., "
                             f"the file there now differs: give it with --model to replay against it anyway")
    core_cfg = dict(meta.get("core", {}))
    core_cfg.update(over.get("core", {}))
    known = {f for f in CoreConfig.__dataclass_fields__}
    bad = set(core_cfg) - known
    if bad:
        raise ConeracerError(f"core config key {sorted(bad)[0]!r} unknown (known: {', '.join(sorted(known))})")
    return EdgeCore(profile, policy, replace(CoreConfig(), **core_cfg))


def _compare(logged: dict, got: dict, tol: float):
    for k, v in logged.items():
        w = got.get(k)
        if isinstance(v, float) or isinstance(w, float):
            if v is None or w is None or not (math.isclose(float(v), float(w), rel_tol=0.0, abs_tol=tol)
                                              or (math.isnan(float(v)) and math.isnan(float(w)))):
                return k, v, w
        elif isinstance(v, list) and isinstance(w, list) and len(v) == len(w):
            for a, b in zip(v, w):
                if (isinstance(a, float) or isinstance(b, float)) and not math.isclose(float(a), float(b), abs_tol=tol):
                    return k, v, w
                if not isinstance(a, float) and not isinstance(b, float) and a != b:
                    return k, v, w
        elif v != w:
            return k, v, w
    return None


def replay(path: str | Path, tolerance: float = 1e-9, overrides: dict | None = None) -> ReplayReport:
    """Run the car's core on a drive log's inputs and compare what it produces with what was logged
    (`overrides`: a `model`, an `envelope` or `core` settings to try instead: an A/B replay, which
    does not stop at the first mismatch)."""
    rr = read_log(path)
    recs = rr.records
    if not recs or recs[0].channel != META:
        raise ConeracerError(f"drive log {path}: does not start with {META} (not a coneracer drive log?)")
    core = _core_from_meta(recs[0].doc, overrides)
    ab = overrides is not None
    report = ReplayReport(segments=rr.segments, truncated=rr.truncated)
    produced: list[tuple[str, dict]] = []  # outputs of the last input, in order, waiting for the logged ones
    t_first = t_last = None
    diff_counts: dict[str, int] = {}
    wall0 = time.perf_counter()

    def consume(channel: str, doc: dict) -> None:
        nonlocal produced
        if channel not in COMPARED:
            return
        # the next replayed output on the same channel
        for i, (ch, got) in enumerate(produced):
            if ch == channel:
                del produced[i]
                break
        else:
            got = None
        report.outputs_compared += 1
        bad = ("(missing)", doc, None) if got is None else _compare(doc, got, tolerance)
        if bad is not None:
            report.mismatches += 1
            diff_counts[f"{channel}:{bad[0]}"] = diff_counts.get(f"{channel}:{bad[0]}", 0) + 1
            if report.first_mismatch is None:
                report.first_mismatch = Mismatch(doc.get("t", float("nan")), channel, bad[0], bad[1], bad[2]).as_dict()

    for rec in recs[1:]:
        ch, d = rec.channel, rec.doc
        if ch == META:
            continue  # the start of the next segment
        t = d.get("t")
        if ch in INPUTS:
            report.inputs += 1
            t_first = t if t_first is None else t_first
            t_last = t
            if ch in PAYLOAD_INPUTS:
                core.wait_due()  # a back-end solve this frame applies: replay waits for it, the core does not
            out = dispatch(core, ch, t, input_of(ch, d))
            produced = [(CAN_TX, can_doc(t, m)) for m in out.frames] + [("/" + c, doc) for c, doc in out.records]
        else:
            consume(ch, d)
        if report.mismatches and not ab:
            break
    report.wall_s = round(time.perf_counter() - wall0, 3)
    report.log_duration_s = round((t_last or 0.0) - (t_first or 0.0), 3)
    report.x_realtime = round(report.log_duration_s / max(report.wall_s, 1e-9), 1)
    report.differences = dict(sorted(diff_counts.items(), key=lambda kv: -kv[1])[:20])
    return report


def digest(path: str | Path) -> str:
    """SHA-256 over every record of a drive log in order (channel and JSON), except the adapter's own
    timing (`/loop/latency`) and the per-run header (`/meta/drive`: its log folder and start time):
    two logs of the same drive have the same digest, at any machine load."""
    import hashlib

    h = hashlib.sha256()
    for rec in read_log(path).records:
        if rec.channel in NOT_DIGESTED:
            continue
        h.update(rec.channel.encode())
        h.update(json.dumps(rec.doc, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()
