"""The loop's clock and timing statistics, and the loop benchmark end to end (its figures
are printed, not asserted: this machine is shared)."""

from __future__ import annotations

import json
import os
import time

import numpy as np

from minihumanoid.runtime.cli import main
from minihumanoid.runtime.loop_clock import LoopClock, TimingStats


def test_missed_deadlines_are_counted_and_skipped_not_run_back_to_back() -> None:
    clock = LoopClock(1000.0)
    clock.deadline_ns = time.monotonic_ns() - 10 * clock.period_ns  # the last cycle took 10 periods
    clock.wait()
    assert clock.overruns == 1 and clock.consecutive_overruns == 1
    assert clock.skipped in (9, 10)  # the next deadline is the first one still ahead
    assert clock.remaining_ns() > 0
    clock.wait()  # on time now
    assert clock.consecutive_overruns == 0 and clock.overruns == 1


def test_a_simulation_clock_catches_up_a_bounded_number_of_steps() -> None:
    clock = LoopClock(1000.0, catch_up=5)
    clock.deadline_ns = time.monotonic_ns() - 20 * clock.period_ns
    clock.wait()
    assert 14 <= clock.skipped <= 15  # 5 of the missed steps are left to run back to back
    late = [clock.wait() for _ in range(4)]
    assert min(late) > 0  # still behind: no sleeping while catching up


def test_timing_statistics_from_preallocated_buffers() -> None:
    stats = TimingStats(("read", "ik"), capacity=100)
    for k in range(150):  # wraps: the last 100 cycles count
        stats.add(start_ns=k * 4_000_000 + (500_000 if k == 120 else 0), lateness_ns=1000 * k,
                  phase_ns=np.array([100_000, 50_000 + k]))  # fmt: skip
    summary = stats.summary()
    assert summary["read_us"] == {"p50": 100.0, "p99": 100.0, "max": 100.0}
    assert summary["lateness_us"]["max"] == 149.0 and summary["lateness_us"]["p50"] >= 50.0
    assert summary["period_us"]["max"] == 4500.0  # the late start shows in the period
    assert summary["total_us"]["max"] == 150.149


def test_bench_loop_runs_the_daemon_against_the_in_process_robot(capsys) -> None:
    policy = os.sched_getscheduler(0)
    assert main(["bench", "loop", "--rate", "250", "--seconds", "1", "--fifo", "both", "--json"]) == 0
    # each run starts as asked: the daemon's SCHED_FIFO does not outlive its run
    assert os.sched_getscheduler(0) == policy
    report = json.loads(capsys.readouterr().out)
    off, on = report["runs"]
    assert off["sched_fifo"] == {"requested": False, "applied": False} and on["sched_fifo"]["requested"]
    for machine in report["machine"]:  # the empty cycle on the same clock: the machine's floor
        assert machine["cycles"] == 250 and machine["overruns"] <= machine["cycles"]
        late = machine["lateness_us"]
        assert 0 < late["p50"] <= late["p99"] <= late["max"]
    run = off
    assert run["rate_hz"] == 250.0 and run["robot"] == "servos"
    assert run["reason"] == "scenario finished"
    assert run["cycles"] >= 200  # 1 s walked + the stop, at 250 Hz (skipped cycles excluded)
    for phase in ("read", "estimate", "control", "ik", "write", "publish", "total", "lateness"):
        figures = run["timing_us"][f"{phase}_us"]
        assert 0 < figures["p50"] <= figures["p99"] <= figures["max"], phase
