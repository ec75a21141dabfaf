"""A segment left open by a killed drive, rewritten as a complete MCAP (`coneracer log recover`).

A killed drive leaves its last segment with no summary or footer, perhaps a half-written chunk at
its end. `recover` streams every schema, channel and message up to the last complete chunk into a
new file that `mcap.reader.make_reader` (and Foxglove) read; the original is left as it is.
"""

from __future__ import annotations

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
