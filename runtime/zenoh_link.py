"""Zenoh for the daemon, the recorder and ``minihumanoid cmd`` (DESIGN §11, §12).

Sessions are loopback-only by default: multicast scouting off, explicit ``tcp/127.0.0.1``
endpoints, shared memory off (its lazy start cost one ``put`` 3 ms). The daemon listens on
``telemetry.listen``; the recorder and ``cmd`` connect to it. Only processes that can reach
those endpoints can command the robot — see docs/daemon.md for Zenoh's access control and
TLS on a robot that is on a network.

Telemetry leaves the loop thread through ``TelemetryPublisher.offer`` — a non-blocking hand
off to a bounded queue; a publisher thread calls ``put`` with congestion control DROP
(BLOCK stalls a publisher for 5 s behind a frozen subscriber). Each sample carries an
attachment ``(sequence, log_time_ns)`` so a subscriber can count what the network dropped;
what the full queue dropped is counted here and published.
"""

from __future__ import annotations

import collections
import json
import logging
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import msgspec
import zenoh

log = logging.getLogger(__name__)

ATTACHMENT = struct.Struct("<qq")  # (sequence per topic, log time ns)
# a failure that repeats (a builder's bug fails every cycle) is said at most this often, with
# the count of the ones not said: 250 lines a second would bury the log it is meant for
FAILURE_LOG_INTERVAL_S = 10.0


class ZenohConfigError(ValueError):
    """A Zenoh configuration file that cannot be read or that Zenoh refuses (one line)."""


def load_zenoh_config(path: str | Path) -> zenoh.Config:
    """A Zenoh configuration file (Zenoh's own JSON5 format), parsed by Zenoh."""
    from minihumanoid.schema import DocumentError, not_a_regular_file, read_document

    problem = not_a_regular_file(path, "Zenoh configuration file")
    if problem:
        raise ZenohConfigError(problem)
    try:
        text = read_document(path, "Zenoh configuration file")
    except DocumentError as exc:
        raise ZenohConfigError(str(exc)) from None
    depth = _nesting_depth(text)
    if depth > ZENOH_CONFIG_MAX_DEPTH:  # Zenoh's parser recurses: ~50,000 levels overflow its stack
        raise ZenohConfigError(f"{path}: values nested {depth} deep (at most {ZENOH_CONFIG_MAX_DEPTH})")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises its own ZError with a multi-line message
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ZenohConfigError(f"{path}: Zenoh refuses it: {first}") from None


ZENOH_CONFIG_MAX_DEPTH = 256  # nested objects and arrays; a real configuration has ~6


def _nesting_depth(text: str) -> int:
    """The deepest nesting of ``{`` and ``[`` in JSON5 ``text``, strings and comments aside."""
    depth = deepest = 0
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c in "\"'":  # a string: to its closing quote, escapes skipped
            i += 1
            while i < n and text[i] != c:
                i += 2 if text[i] == "\\" else 1
        elif text.startswith("//", i):
            i = text.find("\n", i)
            i = n if i < 0 else i
        elif text.startswith("/*", i):
            i = text.find("*/", i + 2)
            i = n if i < 0 else i + 1
        elif c in "{[":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "}]":
            depth -= 1
        i += 1
    return deepest


def zenoh_config_problem(path: str | Path) -> str | None:
    """What is wrong with a Zenoh configuration file, one line, or None."""
    try:
        load_zenoh_config(path)
    except ZenohConfigError as exc:
        return str(exc)
    return None


def session_config(
    listen: Sequence[str] = (), connect: Sequence[str] = (), zenoh_config: str | Path | None = None
) -> zenoh.Config:
    """A peer configuration with scouting off and only the given endpoints, on top of
    ``zenoh_config`` (a Zenoh configuration file: its TLS, mTLS and access control hold;
    its mode, scouting and endpoints are replaced by these)."""
    config = load_zenoh_config(zenoh_config) if zenoh_config else zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # a recorder or cmd started before the daemon listens keeps trying, often: every 0.1 s
    # growing to 0.5 s (Zenoh's default backoff reaches seconds: a recorder started 1 s early
    # missed a whole 15 s run)
    config.insert_json5(
        "connect/retry", '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}'
    )
    config.insert_json5("transport/shared_memory/enabled", "false")
    return config


def open_session(
    listen: Sequence[str] = (), connect: Sequence[str] = (), zenoh_config: str | Path | None = None
) -> zenoh.Session:
    return zenoh.open(session_config(listen, connect, zenoh_config))


def close_session(session: zenoh.Session) -> None:
    """Close ``session``; a close that Zenoh gives up on (``close operation timed out``, seen
    at a daemon's exit on a loaded machine) is a warning, not a traceback: the process is
    ending either way, and its peers see its liveliness token go."""
    try:
        session.close()
    except zenoh.ZError as exc:
        log.warning("closing the Zenoh session: %s", exc)


def telemetry_key(prefix: str, robot: str, topic: str) -> str:
    return f"{prefix}/{robot}/telemetry/{topic}"


def command_key(prefix: str, robot: str, name: str) -> str:
    return f"{prefix}/{robot}/cmd/{name}"


def liveliness_key(prefix: str, robot: str) -> str:
    return f"{prefix}/{robot}/alive"


@dataclass
class PublisherCounters:
    offered: int = 0  # handed to the queue by the loop
    published: int = 0  # put by the publisher thread
    dropped: int = 0  # the queue was full: never published
    failed: int = 0  # not built or not encodable (a bug): never published, logged


class TelemetryPublisher:
    """A bounded queue and the thread that publishes it; ``offer`` never blocks.

    The loop offers a cycle's messages as structs (or, ``offer_built``, what builds them
    from the cycle's record), then ``flush`` hands them over as one
    batch: the publisher thread wakes once, after the loop's work (a wake-up per message had
    it take the GIL from the loop in the middle of the cycle, up to the switch interval each
    time), and encodes them (JSON, msgspec: ~2 µs a message, ~25 µs a cycle the loop no
    longer spends; a struct is never changed once offered). A message that cannot be built
    or encoded is counted (``counters.failed``) and logged, a repeat at most once each
    ``FAILURE_LOG_INTERVAL_S`` by ``clock``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str,
        robot: str,
        topics: Sequence[str],
        size: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._size = size  # messages queued at most (pending + handed over, not yet put)
        # offered since the last flush: (topic index, struct, log time), or offer_built's
        # (topic indices, (build, args), log time); and how many messages that is
        self._pending: list[tuple] = []
        self._pending_messages = 0
        self._batches: collections.deque[list[tuple] | None] = collections.deque()
        self._encoder = msgspec.json.Encoder()  # the publisher thread's
        self._wake = threading.Event()
        # depth = handed over - put; each counter has one writer thread (no lost updates)
        self._handed_over = 0
        self._put = 0
        self._publishers = [
            session.declare_publisher(
                telemetry_key(prefix, robot, topic),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            for topic in topics
        ]
        self._index = {topic: i for i, topic in enumerate(topics)}
        self._indices: dict[tuple[str, ...], tuple[int, ...]] = {}  # offer_built's, per set of topics
        self._sequence = [0] * len(topics)
        self.counters = PublisherCounters()
        # per failure (what failed, the exception's type): when it was last said, how many
        # since not said; the clock is the publisher thread's (a test's may be its own)
        self._failures: dict[tuple[str, str], tuple[float, int]] = {}
        self._clock = clock
        self._thread = threading.Thread(target=self._run, name="telemetry-publisher", daemon=True)
        self._thread.start()

    def offer(self, topic: str, message: msgspec.Struct, log_time_ns: int) -> bool:
        """Queue one message (``topic``'s struct, encoded by the publisher thread) for the
        next ``flush``; False (counted as dropped) if the queue is full."""
        self.counters.offered += 1
        if self.depth >= self._size:
            self.counters.dropped += 1
            return False
        self._pending.append((self._index[topic], message, log_time_ns))
        self._pending_messages += 1
        return True

    def offer_built(
        self,
        topics: tuple[str, ...],
        build: Callable[..., Sequence[msgspec.Struct]],
        args: tuple,
        log_time_ns: int,
    ) -> bool:
        """Queue the messages ``build(*args)`` makes, one per topic of ``topics`` in order,
        built by the publisher thread as well as encoded (a cycle's record to its structs:
        ~10 µs the loop no longer spends; ``args`` must not change once offered). All or
        none: False (each counted as dropped) if the queue has no room for them all."""
        count = len(topics)
        self.counters.offered += count
        if self.depth + count > self._size:
            self.counters.dropped += count
            return False
        indices = self._indices.get(topics)
        if indices is None:  # (once per set of topics: the loop offers the same tuple every cycle)
            indices = self._indices[topics] = tuple(self._index[topic] for topic in topics)
        self._pending.append((indices, (build, args), log_time_ns))
        self._pending_messages += count
        return True

    def flush(self) -> None:
        """Hand what was offered to the publisher thread (one wake-up)."""
        if self._pending:
            batch, self._pending = self._pending, []
            self._handed_over += self._pending_messages
            self._pending_messages = 0
            self._batches.append(batch)
            self._wake.set()

    @property
    def depth(self) -> int:
        """Messages offered and not yet put."""
        return self._handed_over + self._pending_messages - self._put

    def _run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()  # a batch appended after this sets it again
            while self._batches:
                batch = self._batches.popleft()
                if batch is None:
                    return
                for index, message, log_time_ns in batch:
                    if isinstance(index, tuple):  # offer_built's: build them first
                        self._publish_built(index, message, log_time_ns)
                    else:
                        self._publish(index, message, log_time_ns)

    def _publish_built(self, indices: tuple[int, ...], deferred: tuple, log_time_ns: int) -> None:
        build, args = deferred
        try:
            messages = build(*args)
            if len(messages) != len(indices):
                raise ValueError(f"{len(messages)} messages for {len(indices)} topics")
        except Exception as exc:  # noqa: BLE001 (a bug in the builder: said, the loop's telemetry goes on)
            name = getattr(build, "__name__", build)
            self._failed(f"telemetry messages of {name} not built", exc, len(indices))
            for index in indices:  # each lost message leaves its gap in its topic's sequence
                self._sequence[index] += 1
            self._put += len(indices)
            return
        for index, message in zip(indices, messages, strict=True):
            self._publish(index, message, log_time_ns)

    def _publish(self, index: int, message: msgspec.Struct, log_time_ns: int) -> None:
        self._sequence[index] += 1
        try:  # any exception: one escaping would end the thread, and all telemetry with it
            payload = self._encoder.encode(message)  # (a lone surrogate: UnicodeEncodeError)
            attachment = ATTACHMENT.pack(self._sequence[index], log_time_ns)
        except Exception as exc:  # noqa: BLE001 (a bug, not the network: said, and on)
            self._failed(f"telemetry message {type(message).__name__} not encodable", exc, 1)
            self._put += 1
            return
        try:
            self._publishers[index].put(payload, attachment=attachment)
            self.counters.published += 1
        except zenoh.ZError as exc:  # the session is closing
            log.debug("telemetry put failed: %s", exc)
        self._put += 1

    def _failed(self, what: str, exc: Exception, messages: int) -> None:
        """Count ``messages`` lost to a bug; say it the first time, then at most once each
        ``FAILURE_LOG_INTERVAL_S`` per failure (``what`` and the exception's type), with how
        many were not said since (the rest said at ``close``)."""
        self.counters.failed += messages
        key, now_s = (what, type(exc).__name__), self._clock()
        said_s, unsaid = self._failures.get(key, (None, 0))
        if said_s is not None and now_s - said_s < FAILURE_LOG_INTERVAL_S:
            self._failures[key] = (said_s, unsaid + 1)
            return
        self._failures[key] = (now_s, 0)
        more = (
            f" (and {unsaid} more times in the {now_s - said_s:.0f} s since it was last said)"
            if unsaid
            else ""
        )
        log.error("%s: %s: %s%s", what, type(exc).__name__, exc, more)

    def close(self, timeout_s: float = 2.0) -> None:
        """Publish what is queued (up to ``timeout_s``), then stop the thread."""
        self.flush()
        self._batches.append(None)
        self._wake.set()
        self._thread.join(timeout_s)
        if not self._thread.is_alive():  # the failures not said yet (the thread's dict, now still)
            for (what, kind), (_, unsaid) in self._failures.items():
                if unsaid:
                    log.error("%s: %s, %d more times before the publisher closed", what, kind, unsaid)
        for publisher in self._publishers:
            publisher.undeclare()
