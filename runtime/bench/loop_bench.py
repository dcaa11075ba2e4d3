"""``minihumanoid bench loop``: the daemon's full cycle against the whole-body robot on
in-process python-can ``virtual`` buses, at a fixed rate, with and without SCHED_FIFO.

The daemon runs as it does on the robot (lifecycle, estimate, COM-ZMP, IK, safety, CAN
codec, telemetry encoded and handed to a real Zenoh publisher); the robot — the emulated
servos of ``hil`` on a test stand (``--robot servos``, the default: the loop is what is
measured), or the PyBullet whole body (``--robot pybullet``) — takes its 1 ms physics
steps in the same thread at the start of each period's wait, after the cycle (a second
thread would only fight the loop for the GIL), so its time is not counted in the cycle's
phases but does use the period (and the caches: ``realtime.prewarm_us``'s throwaway step
comes after it). Figures: per-phase execution time, full-cycle compute, wake-up lateness p50 / p99 /
max and overruns. 1 kHz runs on CAN FD, 8 Mbit/s data phase (classic CAN at 1 Mbit/s is over its load budget
at 1 kHz: the layout check refuses it).
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import json
import os
import socket
import statistics
import subprocess
import sys
import time
import tomllib
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from minihumanoid.runtime.config import parse_config
from minihumanoid.runtime.loop_clock import LoopClock, TimingStats
from minihumanoid.runtime.realtime import (
    RealtimeStatus,
    apply_realtime,
    scheduling_restored,
    tighten_timer_slack,
)

ROBOT_TOML = Path(__file__).resolve().parents[2] / "configs" / "robot.toml"
SCENARIO = """
name = "bench-walk"
duration_s = {duration}
[[timeline]]
t = 0.0
vx = 0.1
d_z = 0.26
"""


class SimulatedRobotClock(LoopClock):
    """The daemon's clock, with the in-process robot's physics run before each wait."""

    def __init__(self, rate_hz: float, hil) -> None:
        super().__init__(rate_hz)
        self.hil = hil
        self.steps_per_period = max(1, int(round(1.0 / (rate_hz * 1e-3))))
        self.sim_ns = 0
        self._k = 0

    def wait(self) -> int:
        started = time.perf_counter_ns()
        for _ in range(self.steps_per_period):
            self.hil.step(self._k)
            self._k += 1
        self.sim_ns += time.perf_counter_ns() - started
        return super().wait()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_config(
    rate_hz: float,
    fifo: bool,
    scenario_path: Path,
    spin_us: float = 0.0,
    cpu_latency_us: int | None = None,
    prewarm_us: float | None = None,
):
    """configs/robot.toml on virtual buses (CAN FD above 250 Hz), the bench's walk;
    ``spin_us``: the loop polls the last this long of each period, pinned to this process's
    last allowed CPU (the bench's in-process robot runs in the loop's own thread);
    ``cpu_latency_us``, ``prewarm_us``: realtime's (None: the shipped configuration's)."""
    data = tomllib.loads(ROBOT_TOML.read_text())
    if cpu_latency_us is not None:
        data["realtime"]["cpu_latency_us"] = cpu_latency_us
    if prewarm_us is not None:
        data["realtime"]["prewarm_us"] = prewarm_us
    elif data["realtime"].get("prewarm_us", 0.0) >= 0.5e6 / rate_hz:
        # the shipped lead is 250 Hz's: a shorter period has no room for the cycle and a
        # throwaway step, and the robot's configuration at that rate would set none
        data["realtime"]["prewarm_us"] = 0.0
    if spin_us > 0:
        data["realtime"].update(spin_us=spin_us, cpu_affinity=[max(os.sched_getaffinity(0))])
    run = uuid.uuid4().hex[:8]
    for name, bus in data["buses"].items():
        bus.clear()
        bus.update(interface="virtual", channel=f"bench-{run}-{name}", bitrate=1_000_000)
        if rate_hz > 250:
            bus.update(fd=True, data_bitrate=8_000_000)
    data["loop"]["rate_hz"] = rate_hz
    data["loop"]["reply_deadline_us"] = min(1500.0, 0.3e6 / rate_hz)
    data["realtime"]["sched_fifo"] = fifo
    data["loop"]["overrun_fault_cycles"] = 100_000  # measured here, not acted upon
    data["commands"].update(source="scenario", scenario=str(scenario_path))
    data["telemetry"]["listen"] = [f"tcp/127.0.0.1:{_free_port()}"]
    return parse_config(data, "<bench>")


@dataclass(frozen=True)
class LoopBenchResult:
    rate_hz: float
    robot: str
    fifo_requested: bool
    fifo_applied: bool
    cycles: int
    overruns: int
    timing: dict[str, dict[str, float]]
    sim_us_per_cycle: float
    reason: str
    flooded: bool = False  # a local process flooded the command keys meanwhile
    commands: dict | None = None  # rejected by reason, the drain's overruns; the flood's puts by key
    spin_us: float = 0.0  # the last this long of each period polled (realtime.spin_us)
    cpu_latency_us: int = -1  # the CPUs' wake-up latency held (realtime.cpu_latency_us; -1: none)
    prewarm_us: float = 0.0  # a shadow step this long before each deadline (realtime.prewarm_us)
    prewarm_cost_us: float = 0.0  # its time, the mean of a period's (CPU the loop spends on it)
    prewarms_skipped: int = 0  # wake-ups too late for it
    prewarms_late: int = 0  # ones that ended past their deadline
    prewarm_can_us: float = 0.0  # of its cost, the mean time inside python-can (its early take)
    prewarm_lead_us: float = 0.0  # its lead at the end (it follows its cost, at most prewarm_us)

    def as_dict(self) -> dict:
        return {
            "prewarm": {
                "us": self.prewarm_us,
                "cost_us": self.prewarm_cost_us,
                "skipped": self.prewarms_skipped,
                "late": self.prewarms_late,
                "python_can_us": self.prewarm_can_us,
                "lead_us": self.prewarm_lead_us,
            },
            "flooded": self.flooded,
            "commands": self.commands,
            "spin_us": self.spin_us,
            "cpu_latency_us": self.cpu_latency_us,
            "rate_hz": self.rate_hz,
            "robot": self.robot,
            "sched_fifo": {"requested": self.fifo_requested, "applied": self.fifo_applied},
            "cycles": self.cycles,
            "overruns": self.overruns,
            "timing_us": self.timing,
            "sim_us_per_cycle": self.sim_us_per_cycle,
            "reason": self.reason,
        }


def run_loop_bench(
    rate_hz: float,
    seconds: float,
    fifo: bool,
    workdir: Path,
    robot: str = "servos",
    flood: bool = False,
    spin_us: float = 0.0,
    cpu_latency_us: int | None = None,
    prewarm_us: float | None = None,
) -> LoopBenchResult:
    """One run: the daemon walking ``seconds`` at ``rate_hz`` against the in-process robot
    (``servos``: the emulated servos on a test stand; ``pybullet``: the whole body).
    ``flood``: meanwhile another process floods the command keys (``bench/flood.py``);
    ``spin_us``, ``cpu_latency_us``, ``prewarm_us``: realtime's (``bench_config``)."""
    from minihumanoid.runtime.daemon import Daemon
    from minihumanoid.runtime.hil import HardwareInTheLoop
    from minihumanoid.sim.scenarios import load_scenario

    scenario_path = workdir / f"bench-walk-{seconds:g}.toml"
    scenario_path.write_text(SCENARIO.format(duration=seconds))
    config = bench_config(rate_hz, fifo, scenario_path, spin_us, cpu_latency_us, prewarm_us)
    hil = HardwareInTheLoop(config, servo_level=robot == "servos")
    flooder = None
    if flood:  # from before the daemon listens (it connects when it can) to after it stops
        telemetry = config["telemetry"]
        flooder = subprocess.Popen(
            [sys.executable, "-m", "minihumanoid.runtime.bench.flood", telemetry["listen"][0],
             telemetry["key_prefix"], config.robot_name, str(seconds + 120.0)],
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
    try:
        with scheduling_restored():  # the daemon leaves this thread SCHED_FIFO
            daemon = Daemon(config)
            daemon.clock = clock = SimulatedRobotClock(rate_hz, hil)
            result = daemon.run(load_scenario(scenario_path))
    finally:
        hil.close()
        puts = _stop_flooder(flooder)
    commands = {
        "rejected": {str(k): v for k, v in daemon.rejections.totals.items()},
        "drain_overruns": result.drain_overruns,
        "drain_overruns_off_cpu": result.drain_overruns_off_cpu,
    }
    if puts is not None:
        commands["flood_puts"] = puts
    return LoopBenchResult(
        rate_hz,
        robot,
        fifo,
        daemon.realtime_status is not None and daemon.realtime_status.sched_fifo,
        result.cycles,
        result.overruns,
        result.timing,
        clock.sim_ns * 1e-3 / max(clock._k // clock.steps_per_period, 1),
        result.reason,
        flood,
        commands,
        spin_us if daemon.clock.spin_ns else 0.0,
        -1 if daemon.realtime_status is None else daemon.realtime_status.cpu_latency_us,
        clock.prewarm_ns * 1e-3,  # (what the daemon applied)
        clock.prewarm_spent_ns * 1e-3 / max(clock.prewarms, 1),
        clock.prewarms_skipped,
        clock.prewarms_late,
        daemon.prewarm_can_ns * 1e-3 / max(clock.prewarms, 1),
        clock.prewarm_lead_ns * 1e-3 if clock.prewarm_ns else 0.0,
    )


def _stop_flooder(flooder: subprocess.Popen | None) -> dict[str, int] | None:
    """End the flood; the puts it made, by key (None: no flood, or it printed nothing)."""
    if flooder is None:
        return None
    flooder.terminate()
    try:
        out, _ = flooder.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        flooder.kill()
        flooder.communicate()
        return None
    try:
        return json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return None


@dataclass(frozen=True)
class BaselineResult:
    """The machine's own timing floor: the loop's clock with an empty cycle."""

    rate_hz: float
    fifo_requested: bool
    fifo_applied: bool
    cycles: int
    overruns: int
    lateness_us: dict[str, float]
    stalls_over_1ms: int  # wake-ups at least 1 ms late
    spin_us: float = 0.0
    cpu_latency_us: int = -1

    def as_dict(self) -> dict:
        return {
            "cpu_latency_us": self.cpu_latency_us,
            "rate_hz": self.rate_hz,
            "sched_fifo": {"requested": self.fifo_requested, "applied": self.fifo_applied},
            "cycles": self.cycles,
            "overruns": self.overruns,
            "lateness_us": self.lateness_us,
            "stalls_over_1ms": self.stalls_over_1ms,
            "spin_us": self.spin_us,
        }


@contextlib.contextmanager
def scheduled_as_the_loop(
    rate_hz: float, fifo: bool, spin_us: float = 0.0, cpu_latency_us: int | None = None
) -> Iterator[tuple[LoopClock, RealtimeStatus]]:
    """This thread scheduled as the daemon's loop thread for a measurement, and its clock:
    SCHED_FIFO at the shipped priority when asked, memory locked as the shipped config
    asks (it stays locked), ``spin_us`` (pinned to one CPU), ``cpu_latency_us`` (None: the
    shipped configuration's), the timer slack tightened, the garbage collector off. All
    but the memory lock restored on leaving."""
    realtime = tomllib.loads(ROBOT_TOML.read_text())["realtime"]
    with scheduling_restored():
        cpus = (max(os.sched_getaffinity(0)),) if spin_us > 0 else ()
        latency = realtime.get("cpu_latency_us", 0) if cpu_latency_us is None else cpu_latency_us
        status = apply_realtime(fifo, realtime["priority"], realtime["lock_memory"], cpus, latency)
        gc_was_enabled = gc.isenabled()
        try:
            tighten_timer_slack()  # as the daemon's loop thread
            clock = LoopClock(rate_hz, spin_ns=int(spin_us * 1e3))
            gc.disable()
            yield clock, status
        finally:
            status.release()
            if gc_was_enabled:
                gc.enable()


def run_machine_baseline(
    rate_hz: float, seconds: float, fifo: bool, spin_us: float = 0.0, cpu_latency_us: int | None = None
) -> BaselineResult:
    """What cyclictest measures: ``LoopClock`` at ``rate_hz`` for ``seconds`` doing nothing
    (SCHED_FIFO at the shipped priority when asked; ``spin_us``: the last this long of each
    period polled, pinned to one CPU; ``cpu_latency_us``: the CPUs' wake-up latency held,
    None: the shipped configuration's). No cycle of the daemon can be more on time than this;
    overruns here are the machine's (a virtual machine's vCPU descheduled)."""
    n = max(1, int(round(seconds * rate_hz)))
    lateness_us = np.empty(n)
    with scheduled_as_the_loop(rate_hz, fifo, spin_us, cpu_latency_us) as (clock, status):
        for k in range(n):
            lateness_us[k] = clock.wait() * 1e-3
    summary = TimingStats.percentiles(lateness_us).as_dict()
    stalls = int(np.count_nonzero(lateness_us >= 1000.0))
    return BaselineResult(
        rate_hz, fifo, status.sched_fifo, n, clock.overruns, summary, stalls, spin_us, status.cpu_latency_us
    )


def _wake(cpu_latency_us: int) -> str:
    """The wake-up latency column: the request held, or the machine's own ('-')."""
    return "-" if cpu_latency_us < 0 else str(cpu_latency_us)


def format_baseline(results: list[BaselineResult]) -> str:
    """The machine's floor, one line per rate and scheduling."""
    lines = [
        "machine (empty cycle)  SCHED_FIFO  spin (us)  wake (us)   cycles  overruns  "
        "lateness p50/p99/max (us)  late >= 1 ms"
    ]
    for r in results:
        fifo = "on" if r.fifo_applied else ("refused" if r.fifo_requested else "off")
        late = r.lateness_us
        lines.append(
            f"{r.rate_hz:5.0f} Hz               {fifo:<10} {r.spin_us:9.0f} {_wake(r.cpu_latency_us):>10} "
            f"{r.cycles:8d}  {r.overruns:8d}  {late['p50']:6.0f} {late['p99']:6.0f} {late['max']:7.0f}      "
            f"{r.stalls_over_1ms:6d}"
        )
    return "\n".join(lines)


def _prewarm_cell(r: LoopBenchResult) -> str:
    """The prewarm's lead at the end (at most realtime.prewarm_us) and what it cost a
    period ("off" for none)."""
    return "off" if not r.prewarm_us else f"{r.prewarm_lead_us:.0f} / {r.prewarm_cost_us:.0f}"


def format_table(results: list[LoopBenchResult]) -> str:
    """One line per run: the whole cycle, the compute targets' measure (the cycle without
    the time inside python-can's send/recv), python-can's share, lateness, overruns, and
    every phase (they cover the whole cycle)."""
    lines = [
        "rate  robot     SCHED_FIFO  spin (us)  wake (us)  prewarm lead/cost   cycles  overruns  "
        "cycle p50/p99/max (us)   compute excl. python-can p50/p99 (us)  first cycle (us)  "
        "python-can p50 (us)  lateness p50/p99/max (us)  sim/cycle (us)  phases p50 (us)"
    ]
    for r in results:
        if r.flooded and r.commands is not None:
            puts = sum((r.commands.get("flood_puts") or {}).values())
            rejected = sum(r.commands["rejected"].values())
            lines.append(f"  (flooded: {puts} puts by another process, {rejected} rejected by the daemon)")
        total, late = r.timing["total_us"], r.timing["lateness_us"]
        compute, can = r.timing["compute_us"], r.timing["python_can_us"]
        fifo = "on" if r.fifo_applied else ("refused" if r.fifo_requested else "off")
        phases = " ".join(
            f"{name[:-3]} {r.timing[name]['p50']:.0f}"
            for name in r.timing
            if name
            not in ("lateness_us", "period_us", "total_us", "compute_us", "python_can_us", "first_cycle_us")
        )
        robot = f"{r.robot}+fl" if r.flooded else r.robot
        lines.append(
            f"{r.rate_hz:5.0f} {robot:<9} {fifo:<10} {r.spin_us:9.0f} {_wake(r.cpu_latency_us):>10} "
            f"{_prewarm_cell(r):>18} {r.cycles:8d}  {r.overruns:8d}  "
            f"{total['p50']:6.0f} {total['p99']:6.0f} {total['max']:7.0f}     "
            f"{compute['p50']:6.0f} {compute['p99']:6.0f}{'':7s}{r.timing['first_cycle_us']['compute']:10.0f}"
            f"{'':10s}{can['p50']:6.0f}{'':15s}"
            f"{late['p50']:6.0f} {late['p99']:6.0f} {late['max']:7.0f}      "
            f"{r.sim_us_per_cycle:8.0f}    {phases}"
        )
    return "\n".join(lines)


def format_flood(results: list[LoopBenchResult]) -> str:
    """Each flooded run against the quiet run before it: the ratios of the compute p50/p99;
    with several pairs of one setting, their median beside the quiet runs' own spread (the
    ratio of each quiet run's p99 to the quiet run before it: what no flood explains)."""
    lines = []
    by_setting: dict[tuple, list[tuple[LoopBenchResult, LoopBenchResult]]] = {}
    for quiet, flooded in zip(results[::2], results[1::2], strict=False):
        if quiet.flooded or not flooded.flooded:
            continue
        by_setting.setdefault((flooded.rate_hz, flooded.fifo_applied, flooded.spin_us), []).append(
            (quiet, flooded)
        )
        q, f = quiet.timing["compute_us"], flooded.timing["compute_us"]
        drain_q, drain_f = quiet.timing["commands_us"]["p99"], flooded.timing["commands_us"]["p99"]
        slack_q, slack_f = quiet.timing["slack_us"]["p99"], flooded.timing["slack_us"]["p99"]
        lines.append(
            f"flood at {flooded.rate_hz:g} Hz: compute excl. python-can "
            f"p50 {q['p50']:.0f} -> {f['p50']:.0f} us ({f['p50'] / q['p50']:.2f}x), "
            f"p99 {q['p99']:.0f} -> {f['p99']:.0f} us ({f['p99'] / q['p99']:.2f}x); "
            f"commands phase (mode, at the cycle's start) p99 {drain_q:.0f} -> {drain_f:.0f} us; "
            f"the other commands, in the slack, p99 {slack_q:.0f} -> {slack_f:.0f} us; "
            f"overruns {quiet.overruns} -> {flooded.overruns} "
            f"(of them past the deadline from the slack's drain: {flooded.commands['drain_overruns']}, "
            f"the loop thread mostly off its CPU in {flooded.commands['drain_overruns_off_cpu']})"
        )
    for (rate, fifo, spin), pairs in by_setting.items():
        if len(pairs) < 2:
            continue
        p99 = [(q.timing["compute_us"]["p99"], f.timing["compute_us"]["p99"]) for q, f in pairs]
        ratios = sorted(f / q for q, f in p99)
        quiet_spread = [b[0] / a[0] for a, b in itertools.pairwise(p99)]
        drain_overruns = sum(f.commands["drain_overruns"] for _, f in pairs)
        off_cpu = sum(f.commands["drain_overruns_off_cpu"] for _, f in pairs)
        lines.append(
            f"flood at {rate:g} Hz, SCHED_FIFO {'on' if fifo else 'off'}, spin {spin:g} us, "
            f"{len(pairs)} pairs: p99 ratio median {statistics.median(ratios):.2f}x "
            f"(each: {', '.join(f'{r:.2f}' for r in ratios)}); the quiet runs' own p99, each against "
            f"the one before: {min(quiet_spread):.2f}x to {max(quiet_spread):.2f}x; "
            f"flooded cycles past the deadline from the slack's drain: {drain_overruns} "
            f"(the loop thread mostly off its CPU in {off_cpu})"
        )
    return "\n".join(lines)
