"""The least a control cycle orchestrated in Python costs on this machine: ``bench loop``'s
compute floor, as the empty cycle is its lateness floor.

The floor's cycle moves the daemon's frames over the same python-can ``virtual`` buses
(the packaged actuator table: a reply per servo, the IMU's three frames) and does the
least any Python loop around a compiled cycle must: each received frame sorted into the
replies' buffer by one dict lookup, one call into C (a ``memmove`` standing for the whole
compiled cycle), each servo's command frame sliced from one array and sent, one record
handed off. Its robot side answers every command in the same thread before each wait
(as ``bench loop``'s in-process robot does), untimed. Timed as the daemon's compute is:
from the wake-up to the hand-off, less the time inside python-can's ``send``/``recv``. What
the daemon's compute costs above it is what its own Python and compiled code cost; the
floor itself is the machine and the stack (the interpreter, python-can, the caches a
sleep leaves cold).
"""

from __future__ import annotations

import collections
import ctypes
import itertools
import time
import uuid
from dataclasses import dataclass

import can
import numpy as np

from minihumanoid.drivers.actuators import load_actuator_table
from minihumanoid.drivers.imu_frame import IMU_FRAME_COUNT
from minihumanoid.drivers.mit_protocol import FRAME_BYTES
from minihumanoid.runtime.bench.loop_bench import scheduled_as_the_loop
from minihumanoid.runtime.loop_clock import TimingStats


@dataclass(frozen=True)
class FloorResult:
    """The floor's figures: its compute excluding python-can (µs), python-can's share, and
    the frames it moved a cycle (received: every reply and IMU frame; sent: a command per
    servo)."""

    rate_hz: float
    fifo_requested: bool
    fifo_applied: bool
    cycles: int
    received_per_cycle: float  # median over the cycles after the first
    sent_per_cycle: int
    compute_us: dict[str, float]
    python_can_us: dict[str, float]
    spin_us: float = 0.0
    cpu_latency_us: int = -1

    def as_dict(self) -> dict:
        return {
            "rate_hz": self.rate_hz,
            "sched_fifo": {"requested": self.fifo_requested, "applied": self.fifo_applied},
            "cycles": self.cycles,
            "received_per_cycle": self.received_per_cycle,
            "sent_per_cycle": self.sent_per_cycle,
            "compute_us": self.compute_us,
            "python_can_us": self.python_can_us,
            "spin_us": self.spin_us,
            "cpu_latency_us": self.cpu_latency_us,
        }


class _Buses:
    """Each bus of the actuator table twice on one ``virtual`` channel: the loop's end and
    the robot side's, with the ids that route a command to its servo and a reply back."""

    def __init__(self) -> None:
        table = load_actuator_table(None)
        run = uuid.uuid4().hex[:8]
        self.names = table.bus_names
        self.loop = [can.Bus(interface="virtual", channel=f"floor-{run}-{n}") for n in self.names]
        self.robot = [can.Bus(interface="virtual", channel=f"floor-{run}-{n}") for n in self.names]
        servos = [table.on_bus(n) for n in self.names]
        rows = [0, *itertools.accumulate(len(s) for s in servos)]  # each bus's first row
        # the loop's side: a reply's id to its servo's row in the replies' buffer
        self.row_of_reply = [
            {a.master_id: row + k for k, a in enumerate(s)} for s, row in zip(servos, rows[:-1], strict=True)
        ]
        self.commands = [
            [can.Message(arbitration_id=a.servo_id, is_extended_id=False, data=bytes(FRAME_BYTES)) for a in s]
            for s in servos
        ]
        self.n_servos = sum(len(s) for s in servos)
        # the robot side: a command's id to its reply's; the IMU's frames on its bus
        self.reply_of = [{a.servo_id: a.master_id for a in s} for s in servos]
        imu = table.imu
        imu_ids = [] if imu is None else list(range(imu.base_id, imu.base_id + IMU_FRAME_COUNT))
        self.imu_ids = [imu_ids if imu is not None and imu.bus == n else [] for n in self.names]

    def answer(self) -> None:
        """The robot side: a reply to every command received, then the IMU's frames."""
        for bus, reply_of, imu_ids in zip(self.robot, self.reply_of, self.imu_ids, strict=True):
            while (command := bus.recv(0.0)) is not None:
                reply = reply_of.get(command.arbitration_id)
                if reply is not None:
                    bus.send(can.Message(arbitration_id=reply, is_extended_id=False, data=bytes(FRAME_BYTES)))
            for frame_id in imu_ids:
                bus.send(can.Message(arbitration_id=frame_id, is_extended_id=False, data=bytes(FRAME_BYTES)))

    def shutdown(self) -> None:
        for bus in (*self.loop, *self.robot):
            bus.shutdown()


def run_orchestration_floor(
    rate_hz: float, seconds: float, fifo: bool, spin_us: float = 0.0, cpu_latency_us: int | None = None
) -> FloorResult:
    """The floor's cycle at ``rate_hz`` for ``seconds``, scheduled as the empty cycle of
    ``run_machine_baseline`` is (SCHED_FIFO when asked, ``spin_us``, ``cpu_latency_us``)."""
    n = max(2, int(round(seconds * rate_hz)))
    compute_ns = np.zeros(n, dtype=np.int64)
    can_ns = np.zeros(n, dtype=np.int64)
    received = np.zeros(n, dtype=np.int64)
    buses = _Buses()
    replies = bytearray(FRAME_BYTES * buses.n_servos)
    decoded = np.zeros(buses.n_servos, dtype=np.float64)  # what the compiled cycle reads
    commands = np.zeros(buses.n_servos, dtype=np.float64)  # and what it writes
    replies_address = ctypes.addressof(ctypes.c_char.from_buffer(replies))
    decoded_address = decoded.ctypes.data
    handed_off: collections.deque = collections.deque(maxlen=64)
    clock_ns = time.perf_counter_ns
    try:
        with scheduled_as_the_loop(rate_hz, fifo, spin_us, cpu_latency_us) as (clock, status):
            for k in range(n):
                buses.answer()  # the robot side, before the wait (not timed)
                clock.wait()
                started, inside, frames = clock_ns(), 0, 0
                for bus, row_of in zip(buses.loop, buses.row_of_reply, strict=True):
                    while True:
                        before = clock_ns()
                        message = bus.recv(0.0)
                        inside += clock_ns() - before
                        if message is None:
                            break
                        frames += 1
                        row = row_of.get(message.arbitration_id)
                        if row is not None:
                            replies[FRAME_BYTES * row : FRAME_BYTES * (row + 1)] = message.data
                ctypes.memmove(decoded_address, replies_address, decoded.nbytes)  # the compiled cycle
                data = commands.tobytes()
                row = 0
                for bus, messages in zip(buses.loop, buses.commands, strict=True):
                    for message in messages:
                        message.data = data[FRAME_BYTES * row : FRAME_BYTES * (row + 1)]
                        row += 1
                        before = clock_ns()
                        bus.send(message, timeout=0.0)
                        inside += clock_ns() - before
                handed_off.append((started, decoded))  # the record, to the telemetry
                compute_ns[k], can_ns[k], received[k] = clock_ns() - started - inside, inside, frames
    finally:
        buses.shutdown()
    # the first cycle received nothing yet (its commands were the first sent)
    compute, inside = compute_ns[1:] * 1e-3, can_ns[1:] * 1e-3
    return FloorResult(
        rate_hz,
        fifo,
        status.sched_fifo,
        n,
        float(np.median(received[1:])),
        buses.n_servos,
        TimingStats.percentiles(compute).as_dict(),
        TimingStats.percentiles(inside).as_dict(),
        spin_us,
        status.cpu_latency_us,
    )


def format_floor(floors: list[FloorResult], runs: list) -> str:
    """The floor, one line per rate and scheduling, with the daemon's compute against it
    (the quiet run of ``bench loop`` with the same rate, scheduling, spin and wake-up
    latency: p50 / p50 and p99 / p99)."""
    lines = [
        "least Python cycle     SCHED_FIFO  spin (us)  wake (us)   cycles  frames in/out  "
        "compute excl. python-can p50/p99 (us)  python-can p50 (us)  the daemon's compute against it"
    ]
    for f in floors:
        fifo = "on" if f.fifo_applied else ("refused" if f.fifo_requested else "off")
        wake = "-" if f.cpu_latency_us < 0 else str(f.cpu_latency_us)
        compute = f.compute_us
        against = ""
        for run in runs:
            same = (run.rate_hz, run.fifo_requested, run.spin_us, run.cpu_latency_us)
            if not run.flooded and same == (f.rate_hz, f.fifo_requested, f.spin_us, f.cpu_latency_us):
                theirs = run.timing["compute_us"]
                p50, p99 = theirs["p50"] / compute["p50"], theirs["p99"] / compute["p99"]
                against = f"p50 {p50:.1f}x, p99 {p99:.1f}x"
                break
        lines.append(
            f"{f.rate_hz:5.0f} Hz               {fifo:<10} {f.spin_us:9.0f} {wake:>10} {f.cycles:8d}  "
            f"{f.received_per_cycle:6.0f} / {f.sent_per_cycle:<3d}    "
            f"{compute['p50']:6.0f} {compute['p99']:6.0f}"
            f"{'':30s}{f.python_can_us['p50']:6.0f}{'':15s}{against}"
        )
    return "\n".join(lines)
