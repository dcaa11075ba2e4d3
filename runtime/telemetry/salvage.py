"""Salvage an MCAP file that was never finished (its writer was killed): stream-read every
record up to the first damaged one and rewrite them into a complete, indexed file that
Foxglove's indexed reader opens (DESIGN §11)."""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import zstandard
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

MCAP_MAGIC = b"\x89MCAP0\r\n"


def is_finished(path: str | Path) -> bool:
    """A complete MCAP file ends with the magic bytes (after its footer)."""
    path = Path(path)
    size = path.stat().st_size
    if size < 2 * len(MCAP_MAGIC):
        return False
    with path.open("rb") as f:
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return f.read() == MCAP_MAGIC


@dataclass(frozen=True)
class SalvageResult:
    path: str
    messages: int
    last_log_time_ns: int | None
    stopped_at: str  # why the read stopped: "end of file" or the damage found


def salvage(path: str | Path, out: str | Path | None = None) -> SalvageResult:
    """Rewrite the readable part of ``path`` into ``out`` (default: ``path`` itself,
    replaced atomically once the copy is complete)."""
    path = Path(path)
    target = Path(out) if out is not None else path
    partial = target.with_name(target.name + ".salvage")
    messages, last_time, stopped = 0, None, "end of file"
    with path.open("rb") as source, partial.open("wb") as sink:
        writer = Writer(sink, chunk_size=128 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="", library="minihumanoid salvage")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            for record in StreamReader(source).records:
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = writer.register_channel(
                        record.topic,
                        record.message_encoding,
                        schemas.get(record.schema_id, 0),
                        record.metadata,
                    )
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(
                        channels[record.channel_id],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )
                    messages += 1
                    last_time = record.log_time if last_time is None else max(last_time, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time, record.log_time, record.name, record.media_type, record.data
                    )
        except (
            McapError,
            EOFError,
            ValueError,
            OSError,
            struct.error,
            zstandard.ZstdError,
        ) as exc:  # the damaged tail
            stopped = f"{type(exc).__name__}: {exc}"
        writer.add_metadata(
            "salvage", {"source": str(path), "messages": str(messages), "stopped_at": stopped}
        )
        writer.finish()
    os.replace(partial, target)
    return SalvageResult(str(target), messages, last_time, stopped)
