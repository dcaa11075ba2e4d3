"""The loop's clock and timing statistics, and the loop benchmark end to end (its figures
are printed, not asserted: this machine is shared)."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import numpy as np
import pytest

from minihumanoid.drivers.actuators import load_actuator_table
from minihumanoid.drivers.imu_frame import IMU_FRAME_COUNT
from minihumanoid.runtime.cli import main
from minihumanoid.runtime.loop_clock import PREWARM_MARGIN_NS, LoopClock, TimingStats


class FakeTime:
    """A monotonic clock that moves only when the loop sleeps or a cycle 'works': the
    clock's logic is tested exactly, whatever this machine's scheduler does."""

    def __init__(self, oversleep_ns: int = 0) -> None:
        self.t_ns = 1_000_000_000
        self.oversleep_ns = oversleep_ns  # how late a sleep wakes (a descheduled VM)
        self.sleeps_s: list[float] = []

    def now_ns(self) -> int:
        return self.t_ns

    def sleep_s(self, seconds: float) -> None:
        self.sleeps_s.append(seconds)
        self.t_ns += round(seconds * 1e9) + self.oversleep_ns

    def work(self, ns: int) -> None:
        self.t_ns += ns


def fake_clock(rate_hz: float, catch_up: int = 0, oversleep_ns: int = 0) -> tuple[LoopClock, FakeTime]:
    t = FakeTime(oversleep_ns)
    return LoopClock(rate_hz, catch_up=catch_up, now_ns=t.now_ns, sleep_s=t.sleep_s), t


def test_an_on_time_loop_sleeps_to_absolute_deadlines_without_drift() -> None:
    clock, t = fake_clock(1000.0)
    start_ns = t.t_ns
    for k in range(1, 101):
        t.work(300_000)  # each cycle computes 0.3 ms of its 1 ms
        assert clock.wait() == 0
        assert t.t_ns == start_ns + k * 1_000_000  # deadlines start + k period: no drift
    assert t.sleeps_s == [0.0007] * 100
    assert clock.overruns == clock.skipped == clock.consecutive_overruns == 0
    assert clock.remaining_ns() == 1_000_000


def test_a_late_wake_up_is_reported_and_not_carried_into_the_next_deadline() -> None:
    clock, t = fake_clock(1000.0, oversleep_ns=250_000)
    start_ns = t.t_ns
    assert clock.wait() == 250_000  # lateness of this wake-up
    t.work(100_000)
    assert clock.wait() == 250_000  # the next deadline is still start + 2 periods
    assert t.t_ns == start_ns + 2 * 1_000_000 + 250_000 and clock.overruns == 0


def test_missed_deadlines_are_counted_and_skipped_not_run_back_to_back() -> None:
    clock, t = fake_clock(1000.0)
    t.work(10_500_000)  # the first cycle took 10.5 periods
    assert clock.wait() == 500_000  # started at the first deadline still ahead, 0.5 ms late
    assert clock.overruns == 1 and clock.consecutive_overruns == 1 and clock.skipped == 9
    assert t.sleeps_s == []  # an overrun never sleeps
    assert clock.remaining_ns() == 500_000
    t.work(1_200_000)  # past the next deadline (11 ms) but not the one after: run at once
    assert clock.wait() == 700_000
    assert clock.overruns == 2 and clock.consecutive_overruns == 2 and clock.skipped == 9
    t.work(100_000)
    clock.wait()  # on time: the consecutive count resets, the total does not
    assert clock.consecutive_overruns == 0 and clock.overruns == 2


def test_a_simulation_clock_catches_up_a_bounded_number_of_steps() -> None:
    clock, t = fake_clock(1000.0, catch_up=5)
    t.work(20_000_000)  # 20 periods behind
    assert clock.wait() == 5_000_000  # 14 skipped, 5 left to run back to back
    assert clock.skipped == 14
    late = [clock.wait() for _ in range(5)]  # no sleeping while catching up
    assert late == [4_000_000, 3_000_000, 2_000_000, 1_000_000, 0] and t.sleeps_s == []
    clock.wait()  # caught up: sleeps a whole period
    assert t.sleeps_s == [0.001]


def test_idle_work_fills_the_wait_until_the_deadline() -> None:
    clock, t = fake_clock(500.0)
    timeouts_s: list[float] = []

    def idle(timeout_s: float) -> None:  # e.g. a select() that serves a frame in 0.6 ms
        timeouts_s.append(timeout_s)
        t.work(min(600_000, round(timeout_s * 1e9)))

    t.work(100_000)
    assert clock.wait(idle) == 0
    assert timeouts_s == pytest.approx([0.0019, 0.0013, 0.0007, 0.0001], abs=1e-12) and t.sleeps_s == []


def test_a_spinning_clock_sleeps_to_the_spin_then_polls_to_the_deadline() -> None:
    t = FakeTime()
    reads_ns: list[int] = []
    tick_ns = 0  # what a read of the clock costs, once the loop runs

    def now_ns() -> int:
        reads_ns.append(t.t_ns)
        t.work(tick_ns)
        return t.t_ns

    clock = LoopClock(1000.0, now_ns=now_ns, sleep_s=t.sleep_s, spin_ns=200_000)
    deadline_ns = t.t_ns + 1_000_000
    tick_ns = 10_000
    t.work(300_000)  # a cycle of 0.3 ms: then asleep until 0.2 ms before the deadline, then polling
    reads_ns.clear()
    lateness_ns = clock.wait()
    assert t.sleeps_s == pytest.approx([0.00049], abs=1e-12)  # (the first read took 10 us)
    polled = [r for r in reads_ns if r >= deadline_ns - 200_000]
    assert len(polled) >= 19  # the last 0.2 ms spent reading the clock, 10 us a read
    assert 0 <= lateness_ns <= 2 * tick_ns and clock.overruns == 0  # awake at the deadline


def test_a_spin_of_a_whole_period_or_more_is_refused() -> None:
    with pytest.raises(ValueError, match=r"spin 1000 us must be within \[0, 1000\) us"):
        LoopClock(1000.0, spin_ns=1_000_000)


def test_the_prewarm_runs_its_lead_before_each_deadline_then_the_wait_goes_on() -> None:
    t = FakeTime()
    clock = LoopClock(1000.0, now_ns=t.now_ns, sleep_s=t.sleep_s, prewarm_ns=300_000)
    called_at: list[int] = []

    def prewarm() -> None:
        called_at.append(t.t_ns)
        t.work(120_000)  # the throwaway step: 0.12 ms

    clock.prewarm = prewarm
    start_ns = t.t_ns
    assert clock.prewarm_lead_ns == 300_000  # at first all of it
    sleeps_s = []
    for k in range(1, 4):
        lead_ns = clock.prewarm_lead_ns
        t.work(200_000)  # the cycle
        assert clock.wait() == 0  # on time: the prewarm ends well before the deadline
        assert called_at[-1] == start_ns + k * 1_000_000 - lead_ns
        sleeps_s += [(800_000 - lead_ns) * 1e-9, (lead_ns - 120_000) * 1e-9]
    assert t.sleeps_s == pytest.approx(sleeps_s, abs=1e-12)
    assert clock.prewarms == 3 and clock.prewarm_spent_ns == 360_000 and clock.prewarms_skipped == 0
    assert clock.prewarm_lead_ns == 300_000 - 3 * 1_000  # cheaper than its lead: it shrinks, slowly
    t.work(900_000)  # a long cycle: 0.1 ms left, less than half the lead: no prewarm
    assert clock.wait() == 0 and clock.prewarms == 3 and clock.prewarms_skipped == 1
    t.work(1_200_000)  # past the deadline: an overrun, no prewarm either
    clock.wait()
    assert clock.overruns == 1 and clock.prewarms == 3
    clock.prewarm = None  # (the lifecycle's waits): nothing runs
    clock.wait()
    assert clock.prewarms == 3


def test_the_prewarm_s_lead_follows_its_cost_so_that_it_ends_shortly_before_the_deadline() -> None:
    # (the machine's other work evicts the caches again in the time left after it: the
    # lead is its cost's running 98th percentile and a margin, at most the configured one)
    t = FakeTime()
    clock = LoopClock(250.0, now_ns=t.now_ns, sleep_s=t.sleep_s, prewarm_ns=1_500_000)
    rng = np.random.default_rng(3)
    costs_ns = iter(rng.uniform(200_000, 300_000, 4000).astype(int))
    clock.prewarm = lambda: t.work(int(next(costs_ns)))
    leads = []
    for _ in range(3000):
        t.work(300_000)  # the cycle
        assert clock.wait() >= 0
        leads.append(clock.prewarm_lead_ns)
    assert leads[0] > 1_400_000  # from all of it, down
    # settled at the cost's 98th percentile (298,000 ns) and the margin, within about a step
    settled = np.array(leads[-1000:]) - (298_000 + PREWARM_MARGIN_NS)
    assert settled.min() > -30_000 and settled.max() < 55_000, (settled.min(), settled.max())
    assert clock.prewarms_late == 0 and clock.prewarms_skipped == 0
    costs_ns = iter([600_000] * 200)  # the cost doubles: the lead follows within a few periods
    for _ in range(60):
        t.work(300_000)
        clock.wait()
    assert clock.prewarm_lead_ns >= 600_000 + PREWARM_MARGIN_NS - 50_000
    assert clock.prewarms_late <= 10
    costs_ns = iter([5_000_000] * 200)  # costlier than a period: never more lead than configured
    for _ in range(100):
        t.work(100_000)
        clock.wait()
    assert clock.prewarm_lead_ns == 1_500_000
    costs_ns = iter([200_000] * 400)  # cheap again: the lead comes down from there, not from beyond
    for _ in range(300):
        t.work(300_000)
        clock.wait()
    assert clock.prewarm_lead_ns == 1_500_000 - 300 * 1_000


def test_a_prewarm_that_raises_stops_the_prewarm_not_the_loop() -> None:
    t = FakeTime()
    clock = LoopClock(1000.0, now_ns=t.now_ns, sleep_s=t.sleep_s, prewarm_ns=300_000)
    calls = []

    def prewarm() -> None:
        calls.append(t.t_ns)
        raise RuntimeError("a bug in the throwaway step")

    clock.prewarm = prewarm
    start_ns = t.t_ns
    for k in range(1, 4):
        assert clock.wait() == 0 and t.t_ns == start_ns + k * 1_000_000  # every deadline kept
    assert len(calls) == 1 and clock.prewarm is None  # once: then no more
    assert isinstance(clock.prewarm_error, RuntimeError) and clock.overruns == 0


def test_a_prewarm_after_a_late_wake_up_is_skipped_and_one_past_the_deadline_counted() -> None:
    t = FakeTime(oversleep_ns=200_000)  # every sleep wakes 0.2 ms late
    clock = LoopClock(1000.0, now_ns=t.now_ns, sleep_s=t.sleep_s, prewarm_ns=300_000)
    clock.prewarm = lambda: t.work(50_000)
    clock.wait()  # woken 0.1 ms before the deadline, less than half the lead: skipped
    assert clock.prewarms == 0 and clock.prewarms_skipped == 1
    t.oversleep_ns = 0
    clock.prewarm = lambda: t.work(400_000)  # a throwaway step longer than its lead
    lateness_ns = clock.wait()
    assert clock.prewarms == 1 and clock.prewarms_late == 1 and lateness_ns == 100_000
    assert clock.overruns == 0  # (the cycle was on time; its wake-up is late, and says so)


def test_a_prewarm_of_a_whole_period_or_more_is_refused() -> None:
    with pytest.raises(ValueError, match=r"prewarm 1000 us must be within \[0, 1000\) us"):
        LoopClock(1000.0, prewarm_ns=1_000_000)


def test_a_restart_takes_deadlines_from_now() -> None:
    clock, t = fake_clock(1000.0)
    t.work(7_000_000)  # set-up work that was not part of the loop
    clock.consecutive_overruns = 3
    clock.restart()
    assert clock.consecutive_overruns == 0 and clock.remaining_ns() == 1_000_000
    assert clock.wait() == 0 and clock.overruns == 0


def test_a_rate_that_is_not_positive_is_refused() -> None:
    for rate_hz in (0.0, -250.0, float("nan")):
        with pytest.raises(ValueError, match="loop rate must be positive"):
            LoopClock(rate_hz)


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
    assert summary["first_cycle_us"] == {"total": 0.0, "compute": 0.0}  # wrapped: no longer known
    fresh = TimingStats(("read",), capacity=10)
    fresh.add(start_ns=0, lateness_ns=0, phase_ns=np.array([900_000]), can_ns=300_000)
    fresh.add(start_ns=4_000_000, lateness_ns=0, phase_ns=np.array([100_000]), can_ns=0)
    assert fresh.summary()["first_cycle_us"] == {"total": 900.0, "compute": 600.0}


def test_bench_loop_runs_the_daemon_against_the_in_process_robot(capsys) -> None:
    policy = os.sched_getscheduler(0)
    assert main(["bench", "loop", "--rate", "250", "--seconds", "1", "--fifo", "both", "--json"]) == 0
    # each run starts as asked: the daemon's SCHED_FIFO does not outlive its run
    assert os.sched_getscheduler(0) == policy
    report = json.loads(capsys.readouterr().out)
    off, on = report["runs"]
    assert off["sched_fifo"] == {"requested": False, "applied": False} and on["sched_fifo"]["requested"]
    for machine in report["machine"]:  # the empty cycle on the same clock: the machine's floor
        assert machine["cycles"] == 250 and machine["lateness_us"]["p50"] > 0
    table = load_actuator_table(None)
    # the least Python cycle on the same buses, scheduled as each empty cycle: the compute floor
    assert len(report["floor"]) == len(report["machine"]) == 2
    for floor, machine in zip(report["floor"], report["machine"], strict=True):
        assert floor["cycles"] == 250 and floor["sched_fifo"] == machine["sched_fifo"]
        # every servo's reply and the IMU's three frames each cycle, a command to each servo
        assert floor["received_per_cycle"] == len(table.actuators) + IMU_FRAME_COUNT
        assert floor["sent_per_cycle"] == len(table.actuators)
        assert 0 < floor["compute_us"]["p50"] <= floor["compute_us"]["p99"]
        assert floor["python_can_us"]["p50"] > 0
    run = off
    assert run["rate_hz"] == 250.0 and run["robot"] == "servos"
    assert run["reason"] == "scenario finished"
    assert run["cycles"] >= 200  # 1 s walked + the stop, at 250 Hz (skipped cycles excluded)
    timing = run["timing_us"]
    for phase in ("read", "step", "write", "publish", "total", "lateness"):
        assert timing[f"{phase}_us"]["p50"] > 0, phase  # every phase is measured
    # python-can's own share is reported beside the compute, and is part of read and write
    assert 0 < timing["python_can_us"]["p50"] < timing["read_us"]["p50"] + timing["write_us"]["p50"]
    assert timing["compute_us"]["p50"] < timing["total_us"]["p50"]
    assert timing["first_cycle_us"]["compute"] > 0  # the first operating cycle, reported


def test_bench_loop_pairs_runs_with_and_without_the_spin(capsys) -> None:
    args = ["bench", "loop", "--rate", "250", "--seconds", "1", "--fifo", "off", "--json"]
    cpus = os.sched_getaffinity(0)
    assert main([*args, "--spin-us", "0", "--spin-us", "300"]) == 0
    assert os.sched_getaffinity(0) == cpus  # pinned for the spin's runs only
    report = json.loads(capsys.readouterr().out)
    # the daemon took realtime.spin_us: the bench pins it to one CPU, so the spin applies
    assert [run["spin_us"] for run in report["runs"]] == [0.0, 300.0]
    assert [machine["spin_us"] for machine in report["machine"]] == [0.0, 300.0]
    assert all(run["reason"] == "scenario finished" for run in report["runs"])


def test_bench_loop_pairs_runs_with_and_without_the_prewarm(capsys) -> None:
    args = ["bench", "loop", "--rate", "250", "--seconds", "1", "--fifo", "off", "--no-baseline", "--json"]
    assert main([*args, "--prewarm-us", "0", "--prewarm-us", "800"]) == 0
    off, on = json.loads(capsys.readouterr().out)["runs"]
    assert off["prewarm"] == {
        "us": 0.0,
        "cost_us": 0.0,
        "skipped": 0,
        "late": 0,
        "python_can_us": 0.0,
        "lead_us": 0.0,
    }
    # the daemon applied realtime.prewarm_us (its clock's lead); how many ran before their
    # deadline, and their cost, depend on the machine (an overrun's wait runs none)
    prewarm = on["prewarm"]
    assert prewarm["us"] == 800.0 and prewarm["cost_us"] >= 0
    # each one took the replies already in (python-can's recv called): within its cost
    assert 0 <= prewarm["python_can_us"] <= prewarm["cost_us"]
    assert prewarm["python_can_us"] > 0 or prewarm["cost_us"] == 0
    assert 0 < prewarm["lead_us"] <= 800.0  # (it follows the cost: the machine's)
    assert off["reason"] == on["reason"] == "scenario finished"


def test_a_spin_beyond_the_period_is_refused_by_the_bench(capsys) -> None:
    assert main(["bench", "loop", "--rate", "250", "--seconds", "1", "--spin-us", "5000"]) == 2
    err = capsys.readouterr().err
    assert err == "minihumanoid bench loop: error: --spin-us 5000: not within a period\n", err
    assert main(["bench", "loop", "--rate", "250", "--seconds", "1", "--prewarm-us", "-1"]) == 2
    err = capsys.readouterr().err
    assert err == "minihumanoid bench loop: error: --prewarm-us -1: not within a period\n", err


@pytest.mark.parametrize(
    ("seconds", "says"), [("0.005", "at least 0.1"), ("3601", "at most 3600"), ("1e9", "at most")]
)
def test_a_walk_a_scenario_would_refuse_is_refused_before_anything_runs(capsys, seconds, says) -> None:
    # (the scenario refused it only once the daemon started: a traceback; 1e9 s sized rings of 1.8 TiB)
    with pytest.raises(SystemExit) as exit_:
        main(["bench", "loop", "--seconds", seconds])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and f"--seconds: must be {says}" in err, err


def _flood_run(flooded: bool, p99_us: float, drain_overruns: int = 0):
    from minihumanoid.runtime.bench.loop_bench import LoopBenchResult

    def stats(p99: float) -> dict[str, float]:
        return {"p50": p99 / 2, "p99": p99, "max": p99}

    return LoopBenchResult(
        rate_hz=250.0,
        robot="servos",
        fifo_requested=True,
        fifo_applied=True,
        cycles=2500,
        overruns=0,
        timing={"compute_us": stats(p99_us), "commands_us": stats(50.0), "slack_us": stats(200.0)},
        sim_us_per_cycle=800.0,
        reason="scenario finished",
        flooded=flooded,
        commands={"drain_overruns": drain_overruns, "drain_overruns_off_cpu": drain_overruns // 2}
        if flooded
        else None,
    )


def test_flood_pairs_are_summed_up_by_their_median_beside_the_quiet_runs_spread() -> None:
    from minihumanoid.runtime.bench.loop_bench import format_flood

    # quiet p99 1000, 1200, 900; flooded 1100 (1.10x), 1200 (1.00x), 1170 (1.30x)
    runs = [
        _flood_run(False, 1000.0),
        _flood_run(True, 1100.0),
        _flood_run(False, 1200.0),
        _flood_run(True, 1200.0, drain_overruns=2),
        _flood_run(False, 900.0),
        _flood_run(True, 1170.0),
    ]
    lines = format_flood(runs).splitlines()
    assert len(lines) == 4  # a line per pair, then the setting's summary
    assert "(1.10x)" in lines[0] and "(1.00x)" in lines[1] and "(1.30x)" in lines[2]
    summary = lines[3]
    assert "SCHED_FIFO on" in summary and "3 pairs" in summary
    assert "p99 ratio median 1.10x (each: 1.00, 1.10, 1.30)" in summary
    # quiet against the quiet before it: 1200/1000 = 1.20, 900/1200 = 0.75
    assert "0.75x to 1.20x" in summary
    assert summary.endswith("from the slack's drain: 2 (the loop thread mostly off its CPU in 1)")


def test_the_floor_s_line_sets_the_daemon_s_compute_against_its_own_scheduling() -> None:
    from minihumanoid.runtime.bench.floor import FloorResult, format_floor

    def floor(fifo: bool, p50: float, p99: float) -> FloorResult:
        compute = {"p50": p50, "p99": p99, "max": p99}
        return FloorResult(250.0, fifo, fifo, 2500, 21.0, 18, compute, {"p50": 100.0})

    quiet_off = replace(_flood_run(False, 800.0), fifo_requested=False, fifo_applied=False)
    runs = [quiet_off, _flood_run(True, 900.0), _flood_run(False, 600.0)]  # (the flood first)
    lines = format_floor([floor(False, 40.0, 80.0), floor(True, 50.0, 100.0)], runs)
    assert len(lines.splitlines()) == 3
    off, on = lines.splitlines()[1:]
    # the daemon's p50 400 against 40 and p99 800 against 80; FIFO on: the quiet run, not the flooded
    assert " off " in off and off.endswith("p50 10.0x, p99 10.0x"), off
    assert " on " in on and on.endswith("p50 6.0x, p99 6.0x"), on
    assert "21 / 18" in off


@pytest.mark.parametrize(
    ("rate", "says"),
    [
        ("5000", "loop.rate_hz: 5000.0 is outside [1, 2000]"),
        ("0.5", "loop.rate_hz: 0.5 is outside [1, 2000]"),
        ("2000", "loop.rate_hz: bus left_leg: 6 servos"),  # classic CAN over its load budget
    ],
)
def test_a_rate_the_daemon_would_refuse_is_refused_by_the_bench_before_it_runs(capsys, rate, says) -> None:
    assert main(["bench", "loop", "--rate", "250", "--rate", rate, "--seconds", "1"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, err  # one line, nothing run (not the 250 Hz either)
    assert err.startswith(f"minihumanoid bench loop: error: --rate {float(rate):g}: {says}"), err


def test_pairs_without_a_flood_are_refused(capsys) -> None:
    assert main(["bench", "loop", "--rate", "250", "--seconds", "1", "--pairs", "3"]) == 2
    assert capsys.readouterr().err == "minihumanoid bench loop: error: --pairs needs --flood\n"
