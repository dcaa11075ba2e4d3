"""Salvage an MCAP file that was never finished (its writer was killed) or is damaged: walk
its records one by one, keep every intact one — every chunk whose compression and CRC
check out, also those after a damaged one — and write them into a new, complete, indexed
file beside it (``NAME.recovered.mcap``) that Foxglove's indexed reader opens. The original
is never modified (DESIGN §11; what rosbag2's and the mcap CLI's recovery do)."""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

MCAP_MAGIC = b"\x89MCAP0\r\n"
RECOVERED_SUFFIX = ".recovered.mcap"
_HEADER = struct.Struct("<BQ")  # a record's opcode and body length
_KNOWN = frozenset(int(op) for op in Opcode)
_READ_ERRORS = (McapError, EOFError, ValueError, OSError, struct.error, zstandard.ZstdError, zlib.error)


class NotMcapError(ValueError):
    """The file is not MCAP at all (no magic): nothing to salvage, nothing written."""


def is_finished(path: str | Path) -> bool:
    """A complete MCAP file ends with the magic bytes (after its footer)."""
    path = Path(path)
    size = path.stat().st_size
    if size < 2 * len(MCAP_MAGIC):
        return False
    with path.open("rb") as f:
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return f.read() == MCAP_MAGIC


def recovered_path(path: str | Path) -> Path:
    """Where the salvage of ``path`` goes: ``NAME.recovered.mcap`` beside it."""
    path = Path(path)
    stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.name
    return path.with_name(stem + RECOVERED_SUFFIX)


@dataclass(frozen=True)
class SalvageResult:
    path: str  # the recovered file
    messages: int
    last_log_time_ns: int | None
    stopped_at: str  # "end of file", "footer", or the damage that ended the walk
    damaged_chunks: int = 0  # chunks skipped (bad compression or CRC), the walk going on after them


def _chunk_records(body: memoryview) -> list:
    """The records of one chunk, or an exception if it is damaged (CRC checked)."""
    chunk = Chunk.read(ReadDataStream(BytesIO(bytes(body))))
    return breakup_chunk(chunk, validate_crc=True)


def _next_chunk(data: memoryview, start: int) -> int | None:
    """After damage: the next offset where an intact chunk record begins, or None."""
    raw = data.obj if isinstance(data.obj, bytes) else bytes(data)
    offset = start
    while True:
        offset = raw.find(bytes([Opcode.CHUNK]), offset)
        if offset < 0 or offset + _HEADER.size > len(raw):
            return None
        _, length = _HEADER.unpack_from(raw, offset)
        end = offset + _HEADER.size + length
        if end <= len(raw):
            try:
                _chunk_records(data[offset + _HEADER.size : end])
                return offset
            except _READ_ERRORS:
                pass
        offset += 1


def salvage(path: str | Path, out: str | Path | None = None) -> SalvageResult:
    """Write the readable records of ``path`` into ``out`` (default ``recovered_path``),
    atomically; ``path`` is left as it was. ``NotMcapError`` when it is not MCAP."""
    path = Path(path)
    target = Path(out) if out is not None else recovered_path(path)
    if target.resolve() == path.resolve():
        raise ValueError(f"{path}: salvage writes a new file, never over the one it reads")
    data = memoryview(path.read_bytes())
    if bytes(data[: len(MCAP_MAGIC)]) != MCAP_MAGIC:
        raise NotMcapError(f"{path}: not an MCAP file (no MCAP magic at its start); left as it is")
    partial = target.with_name(target.name + ".partial")
    messages, damaged, last_time, stopped = 0, 0, None, "end of file"
    with partial.open("wb") as sink:
        writer = Writer(sink, chunk_size=128 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="", library="minihumanoid salvage")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}

        def take(record: object) -> None:
            nonlocal messages, last_time
            if isinstance(record, Schema):
                schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and record.id not in channels:
                schema = schemas.get(record.schema_id, 0)
                channels[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schema, record.metadata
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

        offset = len(MCAP_MAGIC)
        while offset < len(data):
            if offset + _HEADER.size > len(data):
                stopped = f"a record cut off at byte {offset} (the writer was stopped)"
                break
            opcode, length = _HEADER.unpack_from(data, offset)
            body_start, end = offset + _HEADER.size, offset + _HEADER.size + length
            if opcode not in _KNOWN or end > len(data):
                resume = _next_chunk(data, offset + 1)
                if resume is None:
                    stopped = f"damaged or cut off at byte {offset}, no intact chunk after it"
                    break
                damaged += 1
                offset = resume
                continue
            if opcode == Opcode.FOOTER:
                stopped = "footer"
                break
            body = data[body_start:end]
            try:
                if opcode == Opcode.CHUNK:
                    records = _chunk_records(body)
                else:
                    stream = ReadDataStream(BytesIO(bytes(body)))
                    reader = {
                        Opcode.SCHEMA: Schema.read,
                        Opcode.CHANNEL: Channel.read,
                        Opcode.METADATA: Metadata.read,
                        Opcode.ATTACHMENT: Attachment.read,
                    }.get(Opcode(opcode))
                    if opcode == Opcode.MESSAGE:
                        records = [Message.read(stream, length)]
                    else:
                        records = [] if reader is None else [reader(stream)]  # indexes: rebuilt
            except _READ_ERRORS:
                damaged += opcode == Opcode.CHUNK
                offset = end  # its length was sound: the next record starts after it
                continue
            for record in records:
                take(record)
            offset = end
        writer.add_metadata(
            "salvage",
            {
                "source": str(path),
                "messages": str(messages),
                "stopped_at": stopped,
                "damaged_chunks": str(damaged),
            },
        )
        writer.finish()
    os.replace(partial, target)  # all or nothing
    return SalvageResult(str(target), messages, last_time, stopped, damaged)
