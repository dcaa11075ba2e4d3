"""The floor of a cycle's CAN handling in Python on this machine: how long the least Python
that can send a cycle's commands and take its replies through python-can costs, beside the
time inside python-can itself.

    .venv/bin/python tools/can_floor.py [--cycles N]

One ``virtual`` bus pair (python-can's own) with the robot's frame counts: 18 commands out,
18 replies and 3 IMU frames in per cycle. The "least Python" per frame is what any
implementation must do around python-can's calls: set a message's data from the cycle's
encoded bytes and send it; receive a frame, look its id up, store its 8 bytes, mark it
fresh. Each call into python-can is timed (as the daemon times them), the rest is the
floor. Prints p50 per cycle of both: compare the floor with ``bench loop``'s read and write
phases less its python-can share.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time

import can
import numpy as np

N_SERVOS, N_IMU_FRAMES = 18, 3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=3000)
    args = parser.parse_args()
    with (
        can.Bus(interface="virtual", channel="floor", receive_own_messages=False) as master,
        can.Bus(interface="virtual", channel="floor", receive_own_messages=False) as robot,
    ):
        messages = [
            can.Message(arbitration_id=1 + i, is_extended_id=False, data=bytes(8)) for i in range(N_SERVOS)
        ]
        replies = [
            can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes(8))
            for i in range(N_SERVOS + N_IMU_FRAMES)
        ]
        index_of = {0x100 + i: i for i in range(N_SERVOS + N_IMU_FRAMES)}
        raw = memoryview(bytearray(8 * (N_SERVOS + N_IMU_FRAMES)))
        fresh = np.zeros(N_SERVOS + N_IMU_FRAMES, dtype=bool)
        frames = bytes(range(8)) * N_SERVOS
        can_us, floor_us = [], []
        clock = time.perf_counter_ns
        gc.disable()
        for _ in range(args.cycles):
            inside = 0
            started = clock()
            for k, message in enumerate(messages):  # send: the cycle's encoded bytes, frame by frame
                message.data = frames[8 * k : 8 * k + 8]
                t0 = clock()
                master.send(message, timeout=0.0)
                inside += clock() - t0
            sent = clock()
            for reply in replies:  # (the servos answer: not timed)
                robot.send(reply)
            stopped = clock()
            while True:  # receive: id, bytes, fresh
                t0 = clock()
                message = master.recv(0.0)
                inside += clock() - t0
                if message is None:
                    break
                index = index_of.get(message.arbitration_id)
                if index is not None:
                    raw[8 * index : 8 * index + 8] = message.data
                    fresh[index] = True
            total = (sent - started) + (clock() - stopped)
            while robot.recv(0.0) is not None:  # the commands the robot side got
                pass
            can_us.append(inside * 1e-3)
            floor_us.append((total - inside) * 1e-3)
        gc.enable()
    print(f"python-can's own send/recv, p50 per cycle: {statistics.median(can_us):.0f} us")
    print(f"the least Python around it (floor), p50 per cycle: {statistics.median(floor_us):.0f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
