"""``minihumanoid bridge`` across processes: a real Zenoh publisher playing a recorded walk's
telemetry, the bridge (the Foxglove SDK's WebSocket server) in its own process, and a real
WebSocket client speaking Foxglove's protocol: the channels advertised, the messages served
(the scene decoded with the official protobuf decoder), Teleop velocities validated and
forwarded, hostile ones dropped, the deadman's zero."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import re
import signal
import struct
import subprocess
import threading
import time

import msgspec
import pytest

from minihumanoid.runtime.bench.loop_bench import _free_port
from minihumanoid.runtime.telemetry.types import TOPICS
from tests.helpers import cli, run_cli

websockets = pytest.importorskip("websockets")

PREFIX, ROBOT = "minihumanoid", "robot"
SUBPROTOCOL = "foxglove.sdk.v1"


def play(rec, endpoint: str, stop: threading.Event, velocities: list) -> None:  # noqa: ANN001
    """A stand-in daemon: the recorded cycles' telemetry on Zenoh at ~250 Hz, with the
    daemon's attachment; hostile samples among them; the velocity commands it is sent."""
    from minihumanoid.runtime.zenoh_link import ATTACHMENT, command_key, open_session, telemetry_key

    session = open_session([endpoint], ())
    received = session.declare_subscriber(
        command_key(PREFIX, ROBOT, "velocity"), lambda s: velocities.append(json.loads(s.payload.to_bytes()))
    )
    encoder = msgspec.json.Encoder()
    sequence = 0
    try:
        while not stop.is_set():
            for cycle in range(len(rec.messages["feet"])):
                if stop.is_set():
                    break
                for topic in ("com", "joints", "feet", "timing"):
                    sequence += 1
                    session.put(
                        telemetry_key(PREFIX, ROBOT, topic),
                        encoder.encode(rec.messages[topic][cycle]),
                        attachment=ATTACHMENT.pack(sequence, time.time_ns()),
                    )
                if cycle % 50 == 0:  # what a hostile publisher may put on the same keys
                    session.put(telemetry_key(PREFIX, ROBOT, "com"), b'{"t": "not a number"}')
                    session.put(telemetry_key(PREFIX, ROBOT, "joints"), b"\xff" * 64)
                time.sleep(0.004)
    finally:
        received.undeclare()
        session.close()


async def foxglove_client(port: int) -> dict:
    """Subscribe to com, tf and the robot description; publish Teleop velocities."""
    out: dict = {"messages": {}}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
        channels: dict[str, dict] = {}
        while not {"/robot_description", f"/{PREFIX}/{ROBOT}/scene/tf"} <= set(channels):
            message = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if message.get("op") == "serverInfo":
                out["capabilities"] = message["capabilities"]
            if message.get("op") == "advertise":
                channels.update({c["topic"]: c for c in message["channels"]})
        out["channels"] = channels
        wanted = ["/robot_description", f"/{PREFIX}/{ROBOT}/scene/tf", f"/{PREFIX}/{ROBOT}/telemetry/com"]
        subscriptions = [{"id": i, "channelId": channels[topic]["id"]} for i, topic in enumerate(wanted)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
        deadline = time.monotonic() + 15
        enough = dict(zip(wanted, (1, 5, 5), strict=True))  # the description comes once a second
        while time.monotonic() < deadline and not all(
            len(out["messages"].get(t, [])) >= n for t, n in enough.items()
        ):
            data = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(data, bytes) and data[0] == 0x01:  # message data: subscription, time, payload
                subscription, log_time_ns = struct.unpack_from("<IQ", data, 1)
                out["messages"].setdefault(wanted[subscription], []).append((log_time_ns, data[13:]))
        # Teleop: a Twist on /cmd_vel, then what must not get through, then silence
        await ws.send(
            json.dumps(
                {
                    "op": "advertise",
                    "channels": [
                        {
                            "id": 7,
                            "topic": "/cmd_vel",
                            "encoding": "json",
                            "schemaName": "geometry_msgs/Twist",
                        },
                        {
                            "id": 8,
                            "topic": "/elsewhere",
                            "encoding": "json",
                            "schemaName": "geometry_msgs/Twist",
                        },
                    ],
                }
            )
        )
        await asyncio.sleep(0.3)

        def publish(channel: int, payload: bytes) -> bytes:
            return b"\x01" + struct.pack("<I", channel) + payload

        twist = {"linear": {"x": 0.1, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.2}}
        await ws.send(publish(7, json.dumps(twist).encode()))
        for hostile in (
            b'{"linear": {"x": NaN}}',
            b'{"linear": {"x": 1e400}}',
            json.dumps({"linear": {"x": 5.0}}).encode(),  # beyond commands.vx_max_m_s
            b"\x00garbage",
            b"[" * 100_000,
            json.dumps({"vx": 0.1, "launch": True}).encode(),
        ):
            await ws.send(publish(7, hostile))
        await ws.send(publish(8, json.dumps(twist).encode()))  # a topic that is no command
        await asyncio.sleep(1.5)  # past the deadman's 0.5 s
    return out


def test_the_bridge_serves_the_robot_live_and_forwards_only_valid_teleop(run_recorded) -> None:
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory

    rec, _, _ = run_recorded("fig6")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    stop, velocities = threading.Event(), []
    player = threading.Thread(target=play, args=(rec, endpoint, stop, velocities), daemon=True)
    player.start()
    bridge = subprocess.Popen(
        [*cli(), "bridge", "--connect", endpoint, "--port", "0", "--duration", "60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        first = bridge.stdout.readline()
        assert first.startswith("bridge: ws://127.0.0.1:"), first + bridge.stderr.read()
        port = int(first.split("ws://127.0.0.1:")[1].split()[0])
        seen = asyncio.run(asyncio.wait_for(foxglove_client(port), 60))
    finally:
        bridge.send_signal(signal.SIGTERM)
        stdout, stderr = bridge.communicate(timeout=30)
        stop.set()
        player.join(timeout=10)
    assert bridge.returncode == 0, stderr[-2000:]

    # the same channels as a recording: every telemetry topic and the scene
    channels = seen["channels"]
    for topic in TOPICS:
        entry = channels[f"/{PREFIX}/{ROBOT}/telemetry/{topic}"]
        assert (entry["encoding"], entry["schemaName"]) == ("json", f"minihumanoid.{TOPICS[topic].__name__}")
    for name, schema in (("tf", "foxglove.FrameTransforms"), ("markers", "foxglove.SceneUpdate")):
        entry = channels[f"/{PREFIX}/{ROBOT}/scene/{name}"]
        assert (entry["encoding"], entry["schemaName"]) == ("protobuf", schema)
    assert "clientPublish" in seen["capabilities"]

    # served: the telemetry as its schema, the scene decodable, the robot's URDF
    messages = seen["messages"]
    coms = [
        msgspec.json.decode(payload, type=TOPICS["com"])
        for _, payload in messages[f"/{PREFIX}/{ROBOT}/telemetry/com"]
    ]
    assert len(coms) >= 5 and all(len(c.ref) == 3 for c in coms)
    tf_channel = channels[f"/{PREFIX}/{ROBOT}/scene/tf"]
    schema = Schema(
        id=1, name=tf_channel["schemaName"], encoding="protobuf", data=base64.b64decode(tf_channel["schema"])
    )
    decode = DecoderFactory().decoder_for("protobuf", schema)
    for log_time_ns, payload in messages[f"/{PREFIX}/{ROBOT}/scene/tf"]:
        transforms = decode(payload).transforms
        assert transforms[0].child_frame_id == "pelvis" and len(transforms) == 23  # one per link
        assert abs(log_time_ns * 1e-9 - time.time()) < 120  # the daemon's wall clock
    from minihumanoid.controllers.robot_model import default_robot_model

    description = messages.get("/robot_description") or []
    assert description and json.loads(description[0][1])["data"] == default_robot_model().urdf_text

    # Teleop: the Twist forwarded as the daemon's velocity, nothing hostile, then the deadman's zero
    assert velocities == [{"vx": 0.1, "vy": 0.0, "yaw_rate": 0.2}, {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}], (
        velocities
    )
    assert "teleop rejected" in stderr and "elsewhere" in stderr
    last = stdout.strip().splitlines()[-1]
    counts = re.search(r"(\d+) velocity commands sent, (\d+) rejected", last)
    sent, rejected = int(counts.group(1)), int(counts.group(2))
    assert (sent, rejected) == (2, 7), last
    not_telemetry = int(last.split("(")[1].split()[0])
    assert not_telemetry >= 2, last  # the hostile samples counted, not served
    assert math.isfinite(coms[0].fz_ref)


def test_the_bridge_refuses_an_address_beyond_loopback_and_a_bad_port() -> None:
    for args, expected in (
        (["--host", "0.0.0.0"], "is not loopback"),
        (["--port", "70000"], "must be within [0, 65535]"),
        (["--port", "eighty"], "not a port number"),
    ):
        done = run_cli("bridge", *args, timeout=60)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert expected in done.stderr and "Traceback" not in done.stderr
