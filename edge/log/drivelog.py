"""The drive log: every input and output of the edge core, with its receive time, to MCAP.

Files: `<log_dir>/<drive>/seg-0000.mcap`, `seg-0001.mcap`, ... A segment is closed (MCAP summary
written) every `segment_s` of log time, ~60 s by default; the open segment is flushed (its chunk
finished, zstd-compressed, and written) every `flush_s`, ~1 s, so a kill -9 loses at most that
and leaves every closed segment whole. Every segment starts with `/meta/drive` (config, profile,
policy, model hash, seeds), so each one replays on its own from the state it names.

Channels (message encoding `json`, schema encoding `jsonschema`; `t` is the core's clock):

| channel | direction | fields |
|---|---|---|
| `/meta/drive` | - | `config`, `profile`, `policy`, `model_sha256`, `seed`, `version`, `segment` |
| `/can/rx` | input | `t`, `id`, `data` (hex), `dlc` |
| `/perception/cones` | input | `t`, `payload` (the coneracer/detections JSON as received) |
| `/sensors/imu` | input | `t`, `payload` (coneracer/imu) |
| `/control/estop` | input | `t`, `payload` (coneracer/estop) |
| `/loop/overrun` | input | `t`, `seconds` |
| `/slam/ready` | input | `t`, `job`: the adapter saw SLAM's back-end solve `job` finish (wall clock; it is applied at the next detection frame) |
| `/loop/tick` | input | `t` |
| `/can/tx` | output | `t`, `id`, `data`, `dlc` |
| `/control/action` | output | `t`, `steer_rad`, `accel_mps2`, `action`, `torque_front_nm`, `torque_rear_nm`, `brake_pct`, `estop`, `safe_stop`, `mission_done` |
| `/state/pose` | output | `t`, `x`, `y`, `yaw`, `speed_mps`, `cov_xy` |
| `/state/map` | output | `t`, `x`, `y`, `colour`, `seen` (1 Hz) |
| `/state/health` | output | `t`, `ok`, `fault`, `as_state`, `laps`, counters (10 Hz) |
| `/state/lap`, `/state/as`, `/health/*` | output | events |
| `/loop/latency` | adapter | `t`, `what` (`tick`, `detections`, `imu`, `can`), `ms`: the core's compute time for that event |
| `/foxglove/tf`, `/foxglove/pose`, `/foxglove/cones` | derived | Foxglove's FrameTransform, PoseInFrame, SceneUpdate (edge/log/foxglove.py) |

Inputs are written before the core sees them, outputs right after, so the file's order is the
order the core consumed and produced them: replay feeds the inputs back in that order.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from edge.log import foxglove
from edge.log.channels import MAP, META, POSE

LOG_VERSION = 1


class DriveLog:
    """A drive log: MCAP segments of JSON messages, one channel per topic, rotated every segment_s."""

    def __init__(self, log_dir: str | Path, meta: dict, segment_s: float = 60.0, flush_s: float = 1.0,
                 name: str | None = None, cone_size_m: tuple[float, float] | None = (0.228, 0.325)):
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.dir = Path(log_dir) / (name or f"drive-{stamp}")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.meta = dict(meta, version=LOG_VERSION)
        self.segment_s, self.flush_s = segment_s, flush_s
        self.segment = -1
        self.writer: Writer | None = None
        self.file = None
        self.seg_start_t: float | None = None
        self.last_flush_t: float | None = None
        self.records = 0
        self.paths: list[Path] = []
        self.closed = False  # the first segment opens with the first record (its time starts the clock)
        self.cone_size = cone_size_m  # (diameter, height) for the Foxglove scene; None: no Foxglove channels

    def _open(self, t: float) -> None:
        self._close()
        self.segment += 1
        path = self.dir / f"seg-{self.segment:04d}.mcap"
        self.paths.append(path)
        self.file = open(path, "wb")
        self.writer = Writer(self.file, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        self.writer.start(profile="coneracer", library="coneracer-edge")
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.seg_start_t = t
        self.last_flush_t = t
        self._write(META, dict(self.meta, segment=self.segment), t)

    def _channel(self, name: str) -> int:
        cid = self.channels.get(name)
        if cid is None:
            fox = foxglove.CHANNELS.get(name)
            if fox is not None:
                sid = self.writer.register_schema(name=fox, encoding="jsonschema", data=foxglove.schema_bytes(fox))
            else:
                sid = self.writer.register_schema(name=f"coneracer{name}", encoding="jsonschema",
                                                  data=json.dumps({"type": "object", "title": f"coneracer{name}"}).encode())
            cid = self.writer.register_channel(topic=name, message_encoding="json", schema_id=sid)
            self.channels[name] = cid
        return cid

    def _write(self, channel: str, doc: dict, t: float) -> None:
        ns = int(max(t, 0.0) * 1e9)
        self.writer.add_message(self._channel(channel), log_time=ns, publish_time=ns,
                                data=json.dumps(doc, separators=(",", ":")).encode())
        self.records += 1

    def write(self, channel: str, doc: dict, t: float) -> None:
        """Log `doc` on `channel` at drive time `t` (a closed log drops it)."""
        if self.closed:
            return
        if self.writer is None or t - self.seg_start_t >= self.segment_s:
            self._open(t)
        self._write(channel, doc, t)
        if self.cone_size is not None and channel in (POSE, MAP):
            derived = foxglove.from_pose(doc) if channel == POSE else foxglove.from_map(doc, *self.cone_size)
            for ch, m in derived.items():
                self._write(ch, m, t)
        if t - self.last_flush_t >= self.flush_s:
            self.writer.flush()
            self.last_flush_t = t

    def _close(self) -> None:
        if self.writer is not None:
            self.writer.finish()
            self.file.close()
            self.writer = None

    def close(self) -> None:
        """Finish the open segment; later writes are dropped."""
        self._close()
        self.closed = True

