"""``minihumanoid bridge``: a running robot live in Foxglove (or PlotJuggler's Foxglove
bridge plugin), and Foxglove's Teleop panel as a velocity command.

A Foxglove WebSocket server (the Foxglove SDK's, loopback by default) fed by the daemon's
Zenoh telemetry: the same channels as a recording — every telemetry topic as JSON with its
JSON Schema, the robot description and the 3D scene in Foxglove's schemas
(runtime/telemetry/scene.py) — each sample checked against its topic's schema first, as the
recorder checks it.

A client may publish (capability ``clientPublish``) a velocity on ``/cmd_vel`` (the Teleop
panel's default topic) or ``/minihumanoid/<robot>/cmd/velocity``: a ``geometry_msgs/Twist``
in JSON (``linear.x`` → vx, ``linear.y`` → vy, ``angular.z`` → yaw rate) or the daemon's
own ``{"vx", "vy", "yaw_rate"}``. It is validated as the daemon validates commands (the
limits of the configuration's ``[commands]``) and put on ``<prefix>/<robot>/cmd/velocity``;
the daemon validates it again. Not forwarded, counted and logged (rate-limited): anything
else a client publishes. A deadman: when the last velocity forwarded was not zero and no
new one comes for ``TELEOP_TIMEOUT_S``, a zero velocity is sent (a released joystick or a
client gone does not leave the robot walking).
"""

from __future__ import annotations

import json
import logging
import math
import queue
import time
from dataclasses import dataclass, field

import foxglove
import msgspec
import zenoh
from foxglove.websocket import Capability, ServerListener

from minihumanoid.controllers.robot_model import load_robot_model
from minihumanoid.runtime.commands import (
    MAX_PAYLOAD_BYTES,
    CommandLimits,
    CommandRejected,
    RejectionTally,
    RejectReason,
    parse_command,
)
from minihumanoid.runtime.telemetry.scene import Scene, SceneError
from minihumanoid.runtime.telemetry.types import (
    DEFAULT_ROBOT_NAME,
    DEFAULT_SCENE_RATE_HZ,
    KEY_PREFIX,
    TOPICS,
    TelemetryDecoder,
    TelemetryRejected,
    channel_topic,
    schema_of,
)
from minihumanoid.runtime.zenoh_link import (
    ATTACHMENT,
    close_session,
    command_key,
    open_session,
    telemetry_key,
)

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765
TELEOP_TIMEOUT_S = 0.5  # no new velocity for this long after a moving one: a zero is sent
DESCRIPTION_INTERVAL_S = 1.0  # the robot description again, for clients that join later
IDLE_SLEEP_S = 0.001
CHANNEL_CAPACITY = 16384


class _Vector(msgspec.Struct, forbid_unknown_fields=True):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


class _Twist(msgspec.Struct, forbid_unknown_fields=True):
    """geometry_msgs/Twist, as Foxglove's Teleop panel publishes it in JSON."""

    linear: _Vector = msgspec.field(default_factory=_Vector)
    angular: _Vector = msgspec.field(default_factory=_Vector)


_TWIST = msgspec.json.Decoder(_Twist)


def velocity_payload(data: bytes) -> bytes:
    """The daemon's velocity payload for what a client published: a Twist becomes
    ``{"vx", "vy", "yaw_rate"}``; anything else is passed on as it is, for ``parse_command``
    to judge (the daemon's own format, or a rejection with its reason)."""
    if len(data) > MAX_PAYLOAD_BYTES or b'"linear"' not in data and b'"angular"' not in data:
        return data
    try:
        twist = _TWIST.decode(data)
    except (msgspec.DecodeError, RecursionError):
        return data
    return json.dumps({"vx": twist.linear.x, "vy": twist.linear.y, "yaw_rate": twist.angular.z}).encode()


@dataclass
class BridgeOptions:
    robot: str = DEFAULT_ROBOT_NAME
    key_prefix: str = KEY_PREFIX
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_config: str = ""
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    urdf_path: str = ""
    scene_rate_hz: float = DEFAULT_SCENE_RATE_HZ
    limits: CommandLimits = field(default_factory=CommandLimits)


@dataclass
class BridgeCounters:
    forwarded: int = 0  # telemetry samples served to the clients (to a channel one subscribed to)
    rejected: dict[str, int] = field(default_factory=dict)  # "topic: reason" -> samples not served
    teleop_sent: int = 0  # velocity commands put on Zenoh (deadman zeros included)
    teleop_rejected: int = 0


class _Listener(ServerListener):
    """The SDK calls this on its own thread: it only queues what it is given."""

    def __init__(self, inbox: queue.SimpleQueue) -> None:
        self.inbox = inbox
        self.topics: dict[tuple[int, int], str] = {}  # (client, client channel) -> topic

    def on_client_advertise(self, client, channel) -> None:  # noqa: ANN001
        self.topics[(client.id, channel.id)] = channel.topic

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:  # noqa: ANN001
        self.topics.pop((client.id, client_channel_id), None)

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:  # noqa: ANN001
        self.inbox.put((self.topics.get((client.id, client_channel_id), ""), bytes(data)))


class Bridge:
    """Zenoh telemetry in, Foxglove WebSocket out; Teleop velocities back to Zenoh."""

    def __init__(self, options: BridgeOptions) -> None:
        self.options = options
        self.counters = BridgeCounters()
        self.teleop_topics = ("/cmd_vel", f"/minihumanoid/{options.robot}/cmd/velocity")
        self._decoder = TelemetryDecoder()
        self._encoder = msgspec.json.Encoder()
        self._context = foxglove.Context()  # the server's own: nothing else logs to it
        self._channels = {
            topic: foxglove.Channel(
                channel_topic(options.robot, topic),
                message_encoding="json",
                schema=foxglove.Schema(
                    name=f"minihumanoid.{struct.__name__}",
                    encoding="jsonschema",
                    data=json.dumps(schema_of(topic)).encode(),
                ),
                context=self._context,
            )
            for topic, struct in TOPICS.items()
        }
        robot = load_robot_model(options.urdf_path or None)
        self._scene = (
            Scene(robot, options.robot, options.scene_rate_hz) if options.scene_rate_hz > 0 else None
        )
        self._scene_channels = {}
        if self._scene is not None:
            for c in self._scene.channels():
                schema = foxglove.Schema(name=c.schema_name, encoding=c.schema_encoding, data=c.schema_data)
                self._scene_channels[c.topic] = foxglove.Channel(
                    c.topic, message_encoding=c.message_encoding, schema=schema, context=self._context
                )
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._listener = _Listener(self._inbox)
        self._tally = RejectionTally()
        self._root = telemetry_key(options.key_prefix, options.robot, "")
        self._moving = False
        self._last_teleop = -math.inf
        self._last_description = -math.inf
        self.server = None
        self.port = 0

    def start(self) -> int:
        """Open the WebSocket server; its port (``options.port`` 0: one the system chose)."""
        self.server = foxglove.start_server(
            name=f"minihumanoid bridge ({self.options.robot})",
            host=self.options.host,
            port=self.options.port,
            capabilities=[Capability.ClientPublish],
            supported_encodings=["json"],
            server_listener=self._listener,
            context=self._context,
        )
        self.port = self.server.port
        return self.port

    # ---- telemetry ---------------------------------------------------------------------
    def serve(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        """One Zenoh sample to the clients, if it is the telemetry its key says it is."""
        topic = key[len(self._root) :] if key.startswith(self._root) else key
        try:
            message = self._decoder.decode(topic, payload)
        except TelemetryRejected as exc:
            name = f"{topic if topic in TOPICS else '(unknown topics)'}: {exc}"
            self.counters.rejected[name] = self.counters.rejected.get(name, 0) + 1
            return
        if attachment is not None and len(attachment) == ATTACHMENT.size:
            log_time_ns = ATTACHMENT.unpack(attachment)[1]
        else:
            log_time_ns = time.time_ns()
        channel = self._channels[topic]
        if channel.has_sinks():  # (a channel nobody subscribed to costs no encode)
            # re-encoded from the decoded message: exactly the schema's fields, as recorded
            channel.log(self._encoder.encode(message), log_time=log_time_ns)
            self.counters.forwarded += 1
        if self._scene is None or not any(c.has_sinks() for c in self._scene_channels.values()):
            return  # nobody watches the 3D view: it is not drawn
        try:
            derived = self._scene.observe(message, log_time_ns)
        except SceneError:
            return
        for scene_topic, data in derived:
            self._scene_channels[scene_topic].log(data, log_time=log_time_ns)

    def describe(self, now_s: float) -> None:
        """The robot description, once a second: a client that joins later gets it too."""
        if self._scene is None or now_s - self._last_description < DESCRIPTION_INTERVAL_S:
            return
        self._last_description = now_s
        topic, data = self._scene.description()
        self._scene_channels[topic].log(data, log_time=time.time_ns())

    # ---- teleoperation -----------------------------------------------------------------
    def teleop(self, session: zenoh.Session, topic: str, data: bytes, now_s: float) -> None:
        """A message a client published: a velocity forwarded, or rejected and counted."""
        try:
            if topic not in self.teleop_topics:
                raise CommandRejected(
                    f"client topic {topic[:80]!r} is not a command (publish a Twist on "
                    f"{' or '.join(self.teleop_topics)})",
                    RejectReason.UNKNOWN_COMMAND,
                )
            update = parse_command("velocity", velocity_payload(data), self.options.limits)
        except CommandRejected as exc:
            self.counters.teleop_rejected += 1
            if self._tally.add(exc.reason, str(exc), now_s):
                log.warning("teleop rejected: %s", exc)
            return
        self._send(session, update.values, now_s)

    def deadman(self, session: zenoh.Session, now_s: float) -> None:
        """A zero velocity when a moving one has not been renewed within TELEOP_TIMEOUT_S."""
        if self._moving and now_s - self._last_teleop > TELEOP_TIMEOUT_S:
            log.info("teleop: no velocity for %.1f s: sending zero", TELEOP_TIMEOUT_S)
            self._send(session, {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}, now_s)
        summary = self._tally.summary(now_s)
        if summary is not None:
            log.warning("teleop: %s", summary)

    def _send(self, session: zenoh.Session, values: dict[str, float], now_s: float) -> None:
        key = command_key(self.options.key_prefix, self.options.robot, "velocity")
        session.put(key, json.dumps(values).encode())
        self.counters.teleop_sent += 1
        self._moving = any(v != 0.0 for v in values.values())
        self._last_teleop = now_s

    # ---- the loop ----------------------------------------------------------------------
    def run(self, should_stop, duration_s: float | None = None) -> BridgeCounters:  # noqa: ANN001
        """Serve until ``should_stop()`` (or ``duration_s``); the counters."""
        o = self.options
        if self.server is None:
            self.start()
        session = open_session((), o.connect, o.zenoh_config or None)
        subscriber = session.declare_subscriber(
            telemetry_key(o.key_prefix, o.robot, "**"), zenoh.handlers.FifoChannel(CHANNEL_CAPACITY)
        )
        started = time.monotonic()
        try:
            while not should_stop() and (duration_s is None or time.monotonic() - started < duration_s):
                now = time.monotonic()
                self.describe(now)
                busy = False
                while (sample := subscriber.try_recv()) is not None:
                    attachment = sample.attachment
                    self.serve(
                        str(sample.key_expr),
                        sample.payload.to_bytes(),
                        None if attachment is None else attachment.to_bytes(),
                    )
                    busy = True
                while True:
                    try:
                        topic, data = self._inbox.get_nowait()
                    except queue.Empty:
                        break
                    self.teleop(session, topic, data, now)
                    busy = True
                self.deadman(session, now)
                if not busy:
                    time.sleep(IDLE_SLEEP_S)
        finally:
            if self._moving:  # the bridge going away is a released joystick too
                self._send(session, {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}, time.monotonic())
            subscriber.undeclare()
            close_session(session)
            self.server.stop()
        return self.counters
