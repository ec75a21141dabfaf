"""`coneracer log`: tools for drive logs (edge/log/drivelog.py) on the car or off it.

- `coneracer log recover SEG [--out FILE]`: a segment left open by a killed drive (no MCAP summary
  or footer, perhaps a half-written chunk at its end) rewritten as a complete MCAP file that
  `mcap.reader.make_reader` (and Foxglove) read: every schema, channel and message up to the last
  complete chunk, in order. The original is left as it is. Default output: `SEG.recovered.mcap`.
- `coneracer log digest DRIVE`: the drive's SHA-256 over every record but the adapter's own
  timing (edge/log/replay.py `digest`): two logs of the same drive give the same digest.
"""

from __future__ import annotations

import json
from pathlib import Path

from edge.errors import ConeracerError


def recover(seg: str | Path, out: str | Path | None = None) -> dict:
    """Rewrite the readable part of segment `seg` as a complete MCAP at `out`; returns counts and
    where the original was cut."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    seg = Path(seg)
    if not seg.is_file():
        raise ConeracerError(f"log recover: {seg} is not a file (give one seg-NNNN.mcap)")
    out = Path(out) if out else seg.with_suffix(".recovered.mcap")
    if out.resolve() == seg.resolve():
        raise ConeracerError(f"log recover: --out {out} is the segment itself; write the recovered copy elsewhere")
    with open(seg, "rb") as f:
        if not f.read(8).startswith(b"\x89MCAP"):
            raise ConeracerError(f"log recover: {seg} is not an MCAP file (bad magic at offset 0)")
    schemas, channels, n, cut = {}, {}, 0, None
    with open(seg, "rb") as f, open(out, "wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile="coneracer", library="coneracer-edge log recover")
        sid_map, cid_map = {}, {}
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                kind = type(rec).__name__
                if kind == "Schema":
                    sid_map[rec.id] = w.register_schema(name=rec.name, encoding=rec.encoding, data=rec.data)
                    schemas[rec.id] = rec.name
                elif kind == "Channel":
                    cid_map[rec.id] = w.register_channel(topic=rec.topic, message_encoding=rec.message_encoding,
                                                         schema_id=sid_map.get(rec.schema_id, 0), metadata=dict(rec.metadata))
                    channels[rec.id] = rec.topic
                elif kind == "Message" and rec.channel_id in cid_map:
                    w.add_message(cid_map[rec.channel_id], log_time=rec.log_time, publish_time=rec.publish_time,
                                  data=rec.data, sequence=rec.sequence)
                    n += 1
        except Exception as e:  # noqa: BLE001 - the cut tail: a half record or a half chunk, however it fails
            cut = f"byte {f.tell()} ({type(e).__name__})"
        w.finish()
    with open(out, "rb") as g:  # the promise: the standard reader reads it whole
        read = sum(1 for _ in make_reader(g).iter_messages())
    if read != n:
        raise ConeracerError(f"log recover: wrote {n} messages to {out} but make_reader reads {read}")
    return {"segment": str(seg), "out": str(out), "messages": n, "channels": len(channels), "schemas": len(schemas),
            "cut_at": cut}


def register_log(sub) -> None:
    p = sub.add_parser("log", help="drive log tools: recover a killed drive's open segment, digest a drive",
                       description="Drive log tools (see docs/replay.md).")
    lsub = p.add_subparsers(dest="log_command", metavar="SUBCOMMAND", required=True)
    rec = lsub.add_parser("recover", help="rewrite a killed drive's open segment as a complete MCAP")
    rec.add_argument("segment", metavar="SEG", help="the seg-NNNN.mcap a killed drive left open")
    rec.add_argument("--out", metavar="FILE", help="default: SEG with .recovered.mcap")
    rec.add_argument("--json", action="store_true")
    rec.set_defaults(func=cmd_recover)
    dig = lsub.add_parser("digest", help="SHA-256 of a drive's records (the adapter's timing left out)")
    dig.add_argument("drive", metavar="DRIVE", help="a drive folder or one .mcap segment")
    dig.set_defaults(func=cmd_digest)


def cmd_recover(args) -> int:
    res = recover(args.segment, args.out)
    if args.json:
        print(json.dumps(res))
    else:
        cut = f", cut at {res['cut_at']}" if res["cut_at"] else ", it was whole"
        print(f"{res['out']}: {res['messages']} messages on {res['channels']} channels{cut}")
    return 0


def cmd_digest(args) -> int:
    from edge.log.replay import digest

    print(digest(args.drive))
    return 0
