"""Write telemetry to MCAP (JSON messages, JSON Schema schemas), as Foxglove reads it.

One channel per topic, ``/minihumanoid/<robot>/telemetry/<topic>``; message encoding
``json``, schema encoding ``jsonschema``; log and publish time as the writer gives them (a
simulation: controller time from its epoch, runtime/lockstep.py; the recorder process: the
daemon's wall clock).
Metadata records (name -> string map) carry the scenario and the resolved configuration;
attachments carry the URDF. zstd chunks of ``chunk_size`` bytes (default 128 KiB). With a
``Scene`` (runtime/telemetry/scene.py) the file also carries the robot description and the
3D scene derived from the telemetry as it is written (Foxglove's schemas, protobuf).
"""

from __future__ import annotations

import fcntl
import json
from pathlib import Path

import msgspec
from mcap.writer import CompressionType, Writer

from minihumanoid import __version__
from minihumanoid.runtime.telemetry.scene import Scene, SceneError
from minihumanoid.runtime.telemetry.types import TOPICS, channel_topic, schema_of

DEFAULT_CHUNK_BYTES = 128 * 1024


class McapRecorder:
    """An open MCAP file receiving telemetry structs; use as a context manager."""

    def __init__(
        self,
        path: str | Path,
        robot: str,
        chunk_size: int = DEFAULT_CHUNK_BYTES,
        exclusive: bool = False,
        scene: Scene | None = None,
        start_ns: int = 0,
    ) -> None:
        """``exclusive``: a new file only (FileExistsError otherwise), locked (``flock``) while
        open, so no other recorder salvages or overwrites it (the recorder process's files).
        ``scene``: derive the 3D scene from what is written. ``start_ns``: the log time of
        what belongs to the whole file (the robot description, attachments), the time its
        messages start from (a viewer's timeline starts at the earliest)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("xb" if exclusive else "wb")
        if exclusive:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # a new file: free
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"minihumanoid/{__version__}")
        self.start_ns = start_ns
        self._encoder = msgspec.json.Encoder()
        self._channels: dict[type, int] = {}
        self._channel_of_topic: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        for topic, struct in TOPICS.items():
            schema_id = self._writer.register_schema(
                name=f"minihumanoid.{struct.__name__}",
                encoding="jsonschema",
                data=json.dumps(schema_of(topic)).encode(),
            )
            channel = self._writer.register_channel(
                topic=channel_topic(robot, topic), message_encoding="json", schema_id=schema_id
            )
            self._channels[struct] = channel
            self._channel_of_topic[topic] = channel
            self._sequence[channel] = 0
        self.message_count = 0
        self._scene = scene
        self.scene_rejected: dict[str, int] = {}  # message type -> messages the scene could not draw
        self._scene_channels: dict[str, int] = {}
        if scene is not None:
            for c in scene.channels():
                schema_id = self._writer.register_schema(
                    name=c.schema_name, encoding=c.schema_encoding, data=c.schema_data
                )
                channel = self._writer.register_channel(
                    topic=c.topic, message_encoding=c.message_encoding, schema_id=schema_id
                )
                self._scene_channels[c.topic] = channel
                self._sequence[channel] = 0
            self._write_scene([scene.description()], start_ns)

    def write(self, message: msgspec.Struct, log_time_ns: int) -> None:
        """Record one telemetry struct at controller time ``log_time_ns``."""
        channel = self._channels.get(type(message))
        if channel is None:
            raise TypeError(f"{type(message).__name__} is not a telemetry struct")
        self._add(channel, self._encoder.encode(message), log_time_ns, None, message)

    def write_encoded(
        self,
        topic: str,
        data: bytes,
        log_time_ns: int,
        sequence: int | None = None,
        message: msgspec.Struct | None = None,
    ) -> None:
        """Record one message already encoded as JSON (the recorder process: as received;
        a lockstep run's recording process: as encoded by ``write``'s encoder);
        ``sequence``: the publisher's (default: the channel's next); ``message``, its decoded
        struct, feeds the scene."""
        channel = self._channel_of_topic.get(topic)
        if channel is None:
            raise KeyError(f"{topic!r} is not a telemetry topic")
        self._add(channel, data, log_time_ns, sequence, message)

    def _add(
        self,
        channel: int,
        data: bytes,
        log_time_ns: int,
        sequence: int | None,
        message: msgspec.Struct | None,
    ) -> None:
        if sequence is None:
            sequence = self._sequence[channel] = self._sequence[channel] + 1
        self._writer.add_message(
            channel_id=channel, log_time=log_time_ns, data=data, publish_time=log_time_ns, sequence=sequence
        )
        self.message_count += 1
        if self._scene is not None and message is not None:
            self._observe(message, log_time_ns)

    def _observe(self, message: msgspec.Struct, log_time_ns: int) -> None:
        """The scene's messages that ``message`` completes, written; one it cannot draw is
        counted by its type in ``scene_rejected`` (the telemetry message itself is kept)."""
        try:
            scene_messages = self._scene.observe(message, log_time_ns)
        except SceneError:
            name = type(message).__name__
            self.scene_rejected[name] = self.scene_rejected.get(name, 0) + 1
            return
        self._write_scene(scene_messages, log_time_ns)

    def _write_scene(self, messages: list[tuple[str, bytes]], log_time_ns: int) -> None:
        for topic, data in messages:
            channel = self._scene_channels[topic]
            self._sequence[channel] += 1
            self._writer.add_message(
                channel_id=channel,
                log_time=log_time_ns,
                data=data,
                publish_time=log_time_ns,
                sequence=self._sequence[channel],
            )
            self.message_count += 1

    def flush(self) -> None:
        """Write the open chunk and everything buffered to the file (a SIGKILL keeps it)."""
        self._writer.flush()

    @property
    def bytes_written(self) -> int:
        return self._file.tell()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int | None = None) -> None:
        """An attached file, logged at ``log_time_ns`` (default: the file's start)."""
        if log_time_ns is None:
            log_time_ns = self.start_ns
        self._writer.add_attachment(
            create_time=log_time_ns, log_time=log_time_ns, name=name, media_type=media_type, data=data
        )

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
