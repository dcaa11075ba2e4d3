"""Real-time hardware in the loop (``minihumanoid hil``) as its own process: the simulated
robot of ``sim/hil_robot.py`` (the PyBullet robot, its emulated servos and IMU, on the
configured CAN channels) kept in real time.

The physics runs in 1 ms steps paced to the wall clock (absolute deadlines); between steps
the servos answer and take every frame that has arrived; the IMU reports at the control
rate, on the wall clock too. The process runs SCHED_FIFO within a CPU budget (never
RT-throttled), off the loop's CPUs, and says where its time went when it stops.
"""

from __future__ import annotations

import gc
import logging
import time
from pathlib import Path

import numpy as np

from minihumanoid.controllers.robot_model import load_robot_model
from minihumanoid.drivers.can_robot import robot_actuator_table
from minihumanoid.runtime.config import DaemonConfig
from minihumanoid.runtime.loop_clock import LoopClock
from minihumanoid.runtime.realtime import (
    ThreadSchedStat,
    apply_realtime,
    host_steal_ms,
    keep_off_loop_cpus,
    raise_priority,
    tighten_timer_slack,
)
from minihumanoid.sim.faults import InjectedFault
from minihumanoid.sim.hil_robot import PHYSICS_STEP_S, STALL_S, HilRobot, HilStatus
from minihumanoid.sim.servo_emulator import STATE_DISABLED

__all__ = ["PHYSICS_STEP_S", "DutyBudget", "HardwareInTheLoop", "HilStatus", "run_hil"]

log = logging.getLogger("minihumanoid.hil")

# behind the wall clock, up to this many physics steps run back to back; beyond, the
# simulation slows down (counted as skipped) rather than take the CPU from the loop under test
CATCH_UP_STEPS = 5
GC_EVERY_STEPS = 1000  # young-generation collection, in a step's slack
# The kernel suspends real-time processes that use 95 % of a CPU over a second (RT
# throttling, ~50 ms: every servo silent at once). The simulator needs most of a core here,
# so it keeps its own CPU time to DUTY_LIMIT of the wall time, as a budget (a token bucket)
# that may run ahead by DUTY_BURST_S: a burst — the catch-up after a late step — runs at full
# speed, and over any second it uses at most 0.90 + 0.04 of a core, below the throttle's
# 0.95 (at 0.85 + 0.05 a slow machine's walk paused 316 times and lost 2.2 s of physics).
# Spent, it pauses until DUTY_REFILL_S of budget is back: sustained overload runs at the
# limit in ~1 ms pauses, never one long one. (A fixed 20 ms window at 85 % paused every
# burst too: beside a CPU-bound process, where contention for the core makes each step
# dearer, 48 pauses a walk and 249 ms of physics skipped before a fall.)
DUTY_LIMIT = 0.90
DUTY_BURST_S = 0.04
DUTY_REFILL_S = 0.001
# the cgroup's CPU throttling counters (v2, then v1): a starved simulator says so
CPU_STAT_FILES = (
    "/sys/fs/cgroup/cpu.stat",
    "/sys/fs/cgroup/cpu/cpu.stat",
    "/sys/fs/cgroup/cpu,cpuacct/cpu.stat",
)


class DutyBudget:
    """A process's CPU time held to ``limit`` of the wall time: a token bucket that earns
    ``limit`` ns of CPU per ns of wall time, may hold ``burst_s`` of it, and when overdrawn
    asks for the pause that brings ``refill_s`` back."""

    def __init__(
        self, limit: float = DUTY_LIMIT, burst_s: float = DUTY_BURST_S, refill_s: float = DUTY_REFILL_S
    ) -> None:
        self.limit, self.burst_ns, self.refill_ns = limit, burst_s * 1e9, refill_s * 1e9
        self.budget_ns = self.burst_ns

    def pause_after(self, wall_ns: float, cpu_ns: float) -> float:
        """The pause (ns, 0: none) after ``wall_ns`` of wall time in which ``cpu_ns`` of CPU
        was used; the pause itself is wall time of the next call."""
        self.budget_ns = min(self.budget_ns + self.limit * wall_ns - cpu_ns, self.burst_ns)
        if self.budget_ns >= 0.0:
            return 0.0
        return (self.refill_ns - self.budget_ns) / self.limit


def cgroup_throttled() -> int | None:
    """How often this machine's cgroup was throttled (``nr_throttled``), None if unknown."""
    for name in CPU_STAT_FILES:
        try:
            for line in Path(name).read_text().splitlines():
                key, _, value = line.partition(" ")
                if key == "nr_throttled":
                    return int(value)
        except (OSError, ValueError):
            continue
    return None


class HardwareInTheLoop(HilRobot):
    """The simulated robot (``sim/hil_robot.py``) kept in real time: 1 ms physics steps on
    the wall clock, within a CPU budget, its own stops reported."""

    def __init__(
        self,
        config: DaemonConfig,
        watchdog_s: float = 0.1,
        faults: tuple[InjectedFault, ...] = (),
        servo_level: bool = False,
    ) -> None:
        robot = load_robot_model(config["robot"]["urdf"] or None)
        super().__init__(
            robot,
            robot_actuator_table(robot, config["robot"]["actuators"] or None),
            config.buses,
            config.rate_hz,
            config.lifecycle.d_z_m,
            config["safety"]["fall_tilt_rad"],
            watchdog_s,
            faults,
            servo_level,
        )
        # the end of the last step, wall and CPU time: what the duty budget counts
        self._step_end_ns, self._step_end_cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        # the start of the last step: wall, CPU and run-queue wait (schedstat), and the host's
        # steal at the last stop, so a stop anywhere between two steps' starts says where its
        # time went
        self._sched = ThreadSchedStat()
        self._step_start = (self._step_end_ns, self._step_end_cpu_ns, self._sched.read()[1])
        self._paused_ns = 0  # the duty pauses since the last step started
        self._steal_ms = host_steal_ms()
        self._duty = DutyBudget()

    def run(self, duration_s: float | None = None, should_stop=lambda: False) -> HilStatus:
        """Real time until ``duration_s`` (None: until ``should_stop``)."""
        k = 0
        next_report = 5.0
        gc.collect()  # (tens of ms in a process holding PyBullet, Pinocchio and CasADi)
        gc.freeze()  # as in the daemon: no full collection in the middle of a physics step
        gc.disable()
        # the clock starts after that: the collection is neither steps late nor a stop
        clock = LoopClock(1.0 / PHYSICS_STEP_S, catch_up=CATCH_UP_STEPS)
        self._step_end_ns, self._step_end_cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        self._step_start = (self._step_end_ns, self._step_end_cpu_ns, self._sched.read()[1])
        cpu0, wall0, throttled0 = time.process_time(), time.monotonic(), cgroup_throttled()
        stepped_clock = self.imu_clock_ns
        self.use_imu_clock(time.monotonic_ns)
        try:
            while not should_stop() and (duration_s is None or self.status.sim_s < duration_s):
                self._real_time_step(clock, k)
                k += 1
                if k % GC_EVERY_STEPS == 0 and clock.remaining_ns() > clock.period_ns // 2:
                    gc.collect(1)
                if self.status.sim_s >= next_report:
                    self._account_cpu(cpu0, wall0, throttled0)
                    log.info(
                        "t=%.0f s: %d late steps, max lateness %.0f us, %d stalls; CPU %.0f%% of a core "
                        "(%.0f us a control period)",
                        self.status.sim_s,
                        self.status.late_steps,
                        self.status.max_lateness_us,
                        self.status.stalls,
                        self.status.cpu_share * 100,
                        self.status.cpu_us_per_cycle,
                    )
                    next_report += 5.0
        finally:
            gc.enable()
            self.use_imu_clock(stepped_clock)
            self._account_cpu(cpu0, wall0, throttled0)
        return self.status

    def _account_cpu(self, cpu0_s: float, wall0_s: float, throttled0: int | None) -> None:
        wall_s = max(time.monotonic() - wall0_s, 1e-9)
        self.status.wall_s = wall_s
        self.status.cpu_share = (time.process_time() - cpu0_s) / wall_s
        self.status.cpu_us_per_cycle = self.status.cpu_share * self.control_period_s * 1e6
        throttled = cgroup_throttled()
        self.status.throttled = None if throttled is None or throttled0 is None else throttled - throttled0

    def _real_time_step(self, clock: LoopClock, k: int) -> None:
        """Wait for the step's deadline, then take it."""
        # between steps the servos answer each frame as it comes, as real ones do
        lateness_ns = clock.wait(self.sim.robot.serve)
        if lateness_ns > 1_000_000:  # a whole step late: count it
            self.status.late_steps += 1
        # (the lateness of a step after one that overran is at most CATCH_UP_STEPS: the
        # clock skips the rest; the time between two steps' starts is how long it stopped)
        start = (time.monotonic_ns(), time.thread_time_ns(), self._sched.read()[1])
        if start[0] - self._step_start[0] >= STALL_S * 1e9:
            self._report_stop(*(now - then for now, then in zip(start, self._step_start, strict=True)))
        self._step_start, self._paused_ns = start, 0
        self.status.max_lateness_us = max(self.status.max_lateness_us, lateness_ns * 1e-3)
        self.step(k)
        self._keep_duty()
        self.status.skipped_ms = clock.skipped

    def _report_stop(self, since_ns: int, ran_ns: int, waited_ns: int) -> None:
        """STALL_S or more between two steps' starts, said for where the time went."""
        self.status.stalls += 1
        paused_ns = self._paused_ns
        rest_ns = max(since_ns - ran_ns - waited_ns - paused_ns, 0)
        steal_ms, self._steal_ms = self._steal_ms, host_steal_ms()
        host = (
            f"; the host took {self._steal_ms - steal_ms:.0f} ms of the machine's CPUs since the last stop"
            if steal_ms is not None and self._steal_ms is not None
            else ""
        )
        log.warning(
            "t=%.2f s: the simulator was stopped %.1f ms: it ran %.1f ms of it (a step, frames), paused "
            "%.1f ms for its duty limit, waited %.1f ms for its CPU (a higher-priority task or the kernel's "
            "RT throttle), and %.1f ms none of these (blocked, or its vCPU taken by the host)%s",
            self.status.sim_s,
            since_ns * 1e-6,
            ran_ns * 1e-6,
            paused_ns * 1e-6,
            waited_ns * 1e-6,
            rest_ns * 1e-6,
            host,
        )

    def _keep_duty(self) -> None:
        """Pause when the CPU budget (DutyBudget) is spent."""
        now_ns, cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        pause_ns = self._duty.pause_after(now_ns - self._step_end_ns, cpu_ns - self._step_end_cpu_ns)
        self._step_end_ns, self._step_end_cpu_ns = now_ns, cpu_ns
        self._paused_ns += int(pause_ns)
        if pause_ns > 0:
            time.sleep(pause_ns * 1e-9)
            self.status.duty_pauses += 1  # (the pause's wall time is earned at the next step)

    def close(self) -> None:
        self._sched.close()
        super().close()


HIL_NICE = -10  # where SCHED_FIFO is refused


def run_hil(
    config: DaemonConfig, duration_s: float | None, should_stop, faults: tuple[InjectedFault, ...] = ()
) -> HilStatus:
    rt = config["realtime"]
    cpus = keep_off_loop_cpus(rt["cpu_affinity"])
    # a robot's servos keep time whatever the host does: the simulation runs real-time too,
    # one step below the loop's priority, on the CPUs the loop does not use, within its duty
    # limit (DUTY_LIMIT: never RT-throttled); where SCHED_FIFO is refused, at nice -10
    nice = raise_priority(HIL_NICE, "hil")
    rt_status = apply_realtime(rt["sched_fifo"], max(1, rt["priority"] - 10), False, (), rt["cpu_latency_us"])
    tighten_timer_slack()  # its physics steps' sleeps end on time where SCHED_FIFO is refused too
    for warning in rt_status.warnings:
        log.warning("hil: %s", warning)
    log.info(
        "hil on CPUs %s (the loop's: %s), %s, nice %s",
        cpus,
        rt["cpu_affinity"] or "any",
        rt_status.describe(),
        nice,
    )
    try:
        hil = HardwareInTheLoop(config, faults=faults)
        try:
            started = time.monotonic()
            status = hil.run(duration_s, should_stop)
            status.disabled_servos = int(np.count_nonzero(hil.sim.robot.state == STATE_DISABLED))
            log.info("hil done: %.1f s simulated in %.1f s", status.sim_s, time.monotonic() - started)
            return status
        finally:
            hil.close()
    finally:
        rt_status.release()
