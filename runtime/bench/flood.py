"""A local process flooding the daemon's command keys as fast as Zenoh takes them, for
``bench loop --flood`` (issue 13: a flood costs the loop at most its drain budget).

    python -m minihumanoid.runtime.bench.flood ENDPOINT PREFIX ROBOT SECONDS

Puts, in turn: payloads that are not JSON, deeply nested, numbers beyond float range, NaN,
wrong types, unknown keys and modes, 1 MB blobs (one put in 50), and valid commands; on
every command key, ``mode`` too (which the daemon always parses). Prints one JSON line: the
puts made, by key.
"""

from __future__ import annotations

import collections
import json
import signal
import sys
import time

FLOOD: tuple[tuple[str, bytes], ...] = (
    ("velocity", b"not json"),
    ("velocity", b"[" * 400 + b"]" * 400),
    ("velocity", b'{"vx": 9' + b"9" * 400 + b"}"),
    ("height", b'{"d_z": NaN}'),
    ("height", b'{"d_z": "high"}'),
    ("velocity", b'{"vx": 0.1, "spin": 1}'),
    ("mode", b'{"mode": "dance"}'),
    ("mode", b"{" * 300),
    ("bogus", b"{}"),
    ("velocity", b'{"vx": 0.1, "vy": 0.0, "yaw_rate": 0.0}'),
    ("height", b'{"d_z": 0.27}'),
    ("mode", b'{"mode": "walk"}'),
)
BLOB = ("velocity", b"x" * 1_000_000)


def flood(endpoint: str, prefix: str, robot: str, seconds: float) -> dict[str, int]:
    from minihumanoid.runtime.zenoh_link import command_key, open_session

    session = open_session((), [endpoint])
    keys = {key for key, _ in FLOOD}
    publishers = {key: session.declare_publisher(command_key(prefix, robot, key)) for key in keys}
    puts: collections.Counter[str] = collections.Counter()
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))  # ends the flood, counts printed
    try:
        until = time.monotonic() + seconds
        k = 0
        while not stop and time.monotonic() < until:
            key, payload = BLOB if k % 50 == 49 else FLOOD[k % len(FLOOD)]
            publishers[key].put(payload)
            puts[key] += 1
            k += 1
    finally:
        session.close()
    return dict(puts)


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.stderr.write("usage: python -m minihumanoid.runtime.bench.flood ENDPOINT PREFIX ROBOT SECONDS\n")
        sys.exit(2)
    print(json.dumps(flood(sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4]))))
