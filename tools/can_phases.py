"""Where the loop's CAN read and write go, function by function.

    .venv/bin/python tools/can_phases.py [--seconds S]

Runs ``minihumanoid bench loop --rate 250 --fifo off --no-baseline`` in this process with
the driver's functions wrapped in timers (each wrapper costs ~0.5 us a call, so the
per-frame ones read a little high), then prints each one's time per cycle and calls per
cycle. Nested functions are inside their callers' figures: ``CanRobot.read`` holds
``RobotDriver.collect``, which holds ``ServoBus.take_more``, which holds ``ServoBus._take``
(python-can's ``recv`` and ``ServoBus._classify`` per frame; the drain before a send too);
``RobotDriver.take_early`` (the prewarm's, before the deadline) holds ``take_more`` too.
python-can's own share is the bench's ``python-can`` column.
"""

from __future__ import annotations

import argparse
import collections
import functools
import time

from minihumanoid.drivers import can_robot, robot_driver, servo_bus
from minihumanoid.runtime.cli import main as cli_main

TIMED = (
    (can_robot.CanRobot, ("read", "write")),
    (robot_driver.RobotDriver, ("collect", "take_early", "send_targets", "joint_state")),
    (
        servo_bus.ServoBus,
        (
            "take_more",
            "account",
            "send_frames",
            "_take",
            "_send_all",
            "_classify",
        ),
    ),
    (servo_bus.ServoArrays, ("begin_replies", "decode_fresh", "account", "note_sent")),
    (robot_driver, ("encode_command_rows",)),  # a module function, as robot_driver calls it
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    total_ns: collections.Counter[str] = collections.Counter()
    calls: collections.Counter[str] = collections.Counter()

    def timed(function, label: str):  # noqa: ANN001, ANN202
        @functools.wraps(function)
        def wrapper(*a, **k):  # noqa: ANN002, ANN003, ANN202
            started = time.perf_counter_ns()
            try:
                return function(*a, **k)
            finally:
                total_ns[label] += time.perf_counter_ns() - started
                calls[label] += 1

        return wrapper

    for owner, names in TIMED:
        for name in names:
            label = f"{getattr(owner, '__name__', owner).rsplit('.', 1)[-1]}.{name}"
            setattr(owner, name, timed(getattr(owner, name), label))
    argv = [
        "bench",
        "loop",
        "--rate",
        "250",
        "--seconds",
        str(args.seconds),
        "--fifo",
        "off",
        "--no-baseline",
    ]
    if cli_main(argv) != 0:
        return 1
    cycles = max(calls["CanRobot.read"], 1)
    for label, ns in total_ns.most_common():
        print(f"{label:36s} {ns / cycles * 1e-3:8.1f} us a cycle  ({calls[label] / cycles:.1f} calls)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
