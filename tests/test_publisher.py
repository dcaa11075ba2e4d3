"""The daemon's telemetry publisher on real Zenoh sessions (loopback): the loop offers
structs, the publisher thread encodes and puts them, one batch a flush; a struct that cannot
be encoded is logged and skipped, and the thread goes on."""

from __future__ import annotations

import logging
import threading
import time

import msgspec

from minihumanoid.runtime.bench.loop_bench import _free_port
from minihumanoid.runtime.telemetry.types import TOPICS, Event, Timing
from minihumanoid.runtime.zenoh_link import (
    ATTACHMENT,
    TelemetryPublisher,
    close_session,
    open_session,
    telemetry_key,
)


def test_offered_structs_arrive_encoded_in_order_and_a_bad_one_is_skipped(caplog) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    listener, sender = open_session([endpoint], ()), None
    arrived: list[tuple[str, bytes, tuple[int, int]]] = []
    got_all = threading.Event()

    def take(sample) -> None:  # noqa: ANN001
        key = str(sample.key_expr)
        arrived.append((key, sample.payload.to_bytes(), ATTACHMENT.unpack(sample.attachment.to_bytes())))
        if len(arrived) == 4:
            got_all.set()

    subscriber = listener.declare_subscriber(telemetry_key("minihumanoid", "robot", "**"), take)
    try:
        sender = open_session((), [endpoint])
        publisher = TelemetryPublisher(sender, "minihumanoid", "robot", list(TOPICS), size=64)
        time.sleep(0.5)  # the two sessions connected and the subscription known
        good = [Timing(t=k * 0.004, cycle=k, compute_us=100.0 + k) for k in range(3)]
        bad = Event(t=0.0, level="info", kind="test", message=object())  # not encodable
        with caplog.at_level(logging.ERROR, logger="minihumanoid"):
            assert publisher.offer("timing", good[0], 1_000)
            assert publisher.offer("events", bad, 2_000)
            assert publisher.offer("timing", good[1], 3_000)
            publisher.flush()
            assert publisher.offer("timing", good[2], 4_000)
            assert publisher.offer("events", Event(t=0.1, level="info", kind="test", message="ok"), 5_000)
            publisher.flush()
            assert got_all.wait(10.0), arrived
            publisher.close()
        assert [key.rpartition("/")[2] for key, _, _ in arrived] == ["timing", "timing", "timing", "events"]
        decoded = [msgspec.json.decode(data, type=Timing) for _, data, _ in arrived[:3]]
        assert decoded == good  # the thread's encoding, as the loop's was
        assert [a for _, _, a in arrived] == [(1, 1_000), (2, 3_000), (3, 4_000), (2, 5_000)]
        assert publisher.counters.offered == 5 and publisher.counters.published == 4
        assert publisher.depth == 0  # the bad one was accounted for too
        assert any("not encodable" in r.getMessage() and "Event" in r.getMessage() for r in caplog.records)
    finally:
        subscriber.undeclare()
        if sender is not None:
            close_session(sender)
        close_session(listener)
