"""The daemon's telemetry publisher on real Zenoh sessions (loopback): the loop offers
structs (or what builds them from a cycle's record), the publisher thread builds, encodes
and puts them, one batch a flush; a struct that cannot be encoded or built is logged and
skipped, and the thread goes on."""

from __future__ import annotations

import logging
import threading
import time

import msgspec

from minihumanoid.runtime import zenoh_link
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
        assert publisher.counters.failed == 1
        assert publisher.depth == 0  # the bad one was accounted for too
        assert any("not encodable" in r.getMessage() and "Event" in r.getMessage() for r in caplog.records)
    finally:
        subscriber.undeclare()
        if sender is not None:
            close_session(sender)
        close_session(listener)


def test_structs_built_by_the_thread_arrive_as_offered_ones_and_all_or_none_fit(caplog) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    listener, sender = open_session([endpoint], ()), None
    arrived: list[tuple[str, bytes, tuple[int, int]]] = []
    got = {3: threading.Event(), 5: threading.Event()}
    built_on: list[str] = []

    def take(sample) -> None:  # noqa: ANN001
        attachment = ATTACHMENT.unpack(sample.attachment.to_bytes())
        arrived.append((str(sample.key_expr).rpartition("/")[2], sample.payload.to_bytes(), attachment))
        if len(arrived) in got:
            got[len(arrived)].set()

    def build(k: int) -> list:
        built_on.append(threading.current_thread().name)
        event = Event(t=k * 0.004, level="info", kind="test", message=f"cycle {k}")
        return [Timing(t=k * 0.004, cycle=k, compute_us=float(k)), event]

    def broken(k: int) -> list:
        raise RuntimeError(f"no messages for cycle {k}")

    subscriber = listener.declare_subscriber(telemetry_key("minihumanoid", "robot", "**"), take)
    try:
        sender = open_session((), [endpoint])
        publisher = TelemetryPublisher(sender, "minihumanoid", "robot", list(TOPICS), size=5)
        time.sleep(0.5)  # the two sessions connected and the subscription known
        with caplog.at_level(logging.ERROR, logger="minihumanoid"):
            assert publisher.offer_built(("timing", "events"), build, (1,), 1_000)
            assert publisher.offer_built(("timing", "events"), broken, (2,), 2_000)  # logged, skipped
            assert publisher.offer("timing", Timing(t=0.5, cycle=9, compute_us=9.0), 2_500)
            assert publisher.depth == 5
            assert not publisher.offer_built(("timing", "events"), build, (3,), 3_000)  # 5 + 2 > 5: none
            publisher.flush()
            assert got[3].wait(10.0), arrived
            deadline = time.monotonic() + 10.0
            while publisher.depth and time.monotonic() < deadline:  # the broken one accounted for
                time.sleep(0.01)
            assert publisher.depth == 0
            assert publisher.offer_built(("events",), build, (4,), 4_000)  # two built for one topic
            assert publisher.offer_built(("timing", "events"), build, (5,), 5_000)
            publisher.flush()
            assert got[5].wait(10.0), arrived
            publisher.close()
        assert [topic for topic, _, _ in arrived] == ["timing", "events", "timing", "timing", "events"]
        assert msgspec.json.decode(arrived[0][1], type=Timing) == Timing(t=0.004, cycle=1, compute_us=1.0)
        assert msgspec.json.decode(arrived[4][1], type=Event).message == "cycle 5"
        # the messages not built leave their gaps in the sequences (timing 2, events 2 and 3)
        assert [a for _, _, a in arrived] == [(1, 1_000), (1, 1_000), (3, 2_500), (4, 5_000), (4, 5_000)]
        assert publisher.counters.offered == 10 and publisher.counters.dropped == 2
        assert publisher.counters.published == 5 and publisher.depth == 0
        assert publisher.counters.failed == 3  # cycle 2's two, cycle 4's one (a topic for two)
        assert set(built_on) == {"telemetry-publisher"}  # never the offering thread
        messages = [r.getMessage() for r in caplog.records]
        assert any("not built" in m and "no messages for cycle 2" in m for m in messages), messages
        assert any("not built" in m and "2 messages for 1 topics" in m for m in messages), messages
    finally:
        subscriber.undeclare()
        if sender is not None:
            close_session(sender)
        close_session(listener)


def test_a_failure_that_repeats_is_counted_each_time_and_said_once_an_interval(caplog) -> None:
    """A builder's bug fails every cycle: 250 log lines a second would bury the log, so the
    repeats are counted and said with the next line an interval later (by the publisher's
    clock, here the test's), the rest at close; a failure of another kind is said on its
    own; a message msgspec refuses with another exception does not end the thread."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    sender = open_session([endpoint], ())
    now_s = [100.0]

    def broken(k: int) -> list:
        if k == 20:
            raise KeyError("another bug")
        raise RuntimeError(f"no messages for cycle {k}")

    def drained(publisher: TelemetryPublisher) -> None:
        publisher.flush()
        deadline = time.monotonic() + 10.0
        while publisher.depth and time.monotonic() < deadline:
            time.sleep(0.002)
        assert publisher.depth == 0

    def said(text: str) -> list[str]:
        return [r.getMessage() for r in caplog.records if text in r.getMessage()]

    try:
        publisher = TelemetryPublisher(
            sender, "minihumanoid", "robot", list(TOPICS), 64, clock=lambda: now_s[0]
        )
        with caplog.at_level(logging.ERROR, logger="minihumanoid"):
            for k in range(40):  # k = 20 a KeyError: said on its own
                assert publisher.offer_built(("timing", "events"), broken, (k,), k)
                drained(publisher)
                now_s[0] += 0.004
            surrogate = Event(t=0.0, level="info", kind="test", message="bad \udcff")  # UnicodeEncodeError
            for _ in range(3):
                assert publisher.offer("events", surrogate, 1)
            drained(publisher)
            assert said("not built") == [
                "telemetry messages of broken not built: RuntimeError: no messages for cycle 0",
                "telemetry messages of broken not built: KeyError: 'another bug'",
            ]
            encodable = said("not encodable")
            assert len(encodable) == 1, encodable
            assert encodable[0].startswith("telemetry message Event not encodable: UnicodeEncodeError: ")
            now_s[0] += zenoh_link.FAILURE_LOG_INTERVAL_S  # the interval over: said, with the count between
            assert publisher.offer_built(("timing",), broken, (40,), 40)
            assert publisher.offer("timing", Timing(t=0.5, cycle=9, compute_us=9.0), 2)  # the thread lives
            drained(publisher)
            assert said("no messages for cycle 40") == [
                "telemetry messages of broken not built: RuntimeError: no messages for cycle 40 "
                "(and 38 more times in the 10 s since it was last said)"
            ]
            assert publisher.counters.published == 1
            publisher.close()
        assert said("before the publisher closed") == [
            "telemetry message Event not encodable: UnicodeEncodeError, 2 more times"
            " before the publisher closed"
        ]
        assert publisher.counters.failed == 40 * 2 + 1 + 3 and publisher.depth == 0
    finally:
        close_session(sender)
