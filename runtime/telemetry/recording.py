"""Read a telemetry recording back (mcap's reader): per topic, the decoded structs and
numeric columns, plus the metadata and attachments."""

from __future__ import annotations

import json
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


def read_recording(path: str | Path) -> Recording:
    """Decode every telemetry message of an MCAP file written by ``McapRecorder``."""
    decoders = {name: msgspec.json.Decoder(struct) for name, struct in TOPICS.items()}
    rec = Recording()
    with Path(path).open("rb") as stream:
        reader = make_reader(stream)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            kind, _, topic = channel.topic.rpartition("/")
            if not kind.endswith("/telemetry") or topic not in decoders:  # (the 3D scene: scene.py)
                continue
            rec.channels[topic] = channel.topic
            rec.messages.setdefault(topic, []).append(decoders[topic].decode(message.data))
            rec.log_times_ns.setdefault(topic, []).append(message.log_time)
            rec.raw.setdefault(topic, []).append(bytes(message.data))
        for item in reader.iter_metadata():
            rec.metadata[item.name] = dict(item.metadata)
        for item in reader.iter_attachments():
            rec.attachments[item.name] = bytes(item.data)
    return rec
