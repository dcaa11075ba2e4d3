"""Read a telemetry recording back (mcap's reader): per topic, the decoded structs and
numeric columns, plus the metadata and attachments."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
from mcap.reader import make_reader

from minihumanoid.runtime.telemetry.types import TOPICS


@dataclass
class Recording:
    messages: dict[str, list] = field(default_factory=dict)  # topic -> structs, in log order
    log_times_ns: dict[str, list[int]] = field(default_factory=dict)
    raw: dict[str, list[bytes]] = field(default_factory=dict)  # topic -> encoded payloads
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    channels: dict[str, str] = field(default_factory=dict)  # topic -> channel topic

    def column(self, topic: str, name: str) -> np.ndarray:
        """One field of a topic over time as an array (vectors become 2-D)."""
        return np.array([getattr(m, name) for m in self.messages.get(topic, [])], dtype=float)

    def strings(self, topic: str, name: str) -> list[str]:
        return [getattr(m, name) for m in self.messages.get(topic, [])]

    def scenario(self) -> dict:
        return json.loads(self.metadata["scenario"]["json"])

    def config(self) -> dict:
        return json.loads(self.metadata["config"]["json"])


def _null_as_nan(value: object, kind: msgspec.inspect.Type) -> object:
    """``value`` (generic JSON) with each null where ``kind`` has a float made NaN."""
    if value is None:
        return math.nan if isinstance(kind, msgspec.inspect.FloatType) else None
    if isinstance(kind, msgspec.inspect.UnionType):  # X | None: its value's own X
        others = [t for t in kind.types if not isinstance(t, msgspec.inspect.NoneType)]
        return _null_as_nan(value, others[0]) if len(others) == 1 else value
    if isinstance(kind, msgspec.inspect.ListType | msgspec.inspect.VarTupleType) and isinstance(value, list):
        return [_null_as_nan(v, kind.item_type) for v in value]
    if isinstance(kind, msgspec.inspect.DictType) and isinstance(value, dict):
        return {k: _null_as_nan(v, kind.value_type) for k, v in value.items()}
    return value


def decode_non_finite(struct: type[msgspec.Struct], data: bytes) -> msgspec.Struct:
    """A message whose strict decode failed, read with each null in a float's place as NaN:
    JSON has no NaN or infinity, and msgspec writes them as null (a faulted cycle's
    ``joints.q_ref``, say), which no float field takes back. Raises ``msgspec.ValidationError``
    if it still does not fit."""
    fields = {f.encode_name: f.type for f in msgspec.inspect.type_info(struct).fields}
    raw = msgspec.json.decode(data)
    if isinstance(raw, dict):
        raw = {k: _null_as_nan(v, fields[k]) if k in fields else v for k, v in raw.items()}
    return msgspec.convert(raw, struct)


def read_recording(path: str | Path) -> Recording:
    """Decode every telemetry message of an MCAP file written by ``McapRecorder`` (a
    non-finite number, written as null, comes back as NaN)."""
    decoders = {name: msgspec.json.Decoder(struct) for name, struct in TOPICS.items()}
    rec = Recording()
    with Path(path).open("rb") as stream:
        reader = make_reader(stream)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            kind, _, topic = channel.topic.rpartition("/")
            if not kind.endswith("/telemetry") or topic not in decoders:  # (the 3D scene: scene.py)
                continue
            rec.channels[topic] = channel.topic
            try:
                decoded = decoders[topic].decode(message.data)
            except msgspec.ValidationError:
                decoded = decode_non_finite(TOPICS[topic], message.data)
            rec.messages.setdefault(topic, []).append(decoded)
            rec.log_times_ns.setdefault(topic, []).append(message.log_time)
            rec.raw.setdefault(topic, []).append(bytes(message.data))
        for item in reader.iter_metadata():
            rec.metadata[item.name] = dict(item.metadata)
        for item in reader.iter_attachments():
            rec.attachments[item.name] = bytes(item.data)
    return rec
