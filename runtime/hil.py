"""Real-time hardware in the loop (``minihumanoid hil``): the PyBullet robot of the CAN
issue, its emulated servos and IMU, on the configured CAN channels, as its own process.

The physics runs in 1 ms steps paced to the wall clock (absolute deadlines); between steps
the servos answer and take every frame that has arrived; the IMU reports at the control
rate, on the wall clock too. The robot starts in the initial stance hanging on a gantry,
as a robot is brought up; it is released once every servo is enabled with its full gains
(the daemon's enable ramp), and from then on it stands or falls on its own. Faults
(``--inject``) count from the release; when every servo's watchdog has tripped (the
daemon stopped commanding), the status says how long after the last command.
"""

from __future__ import annotations

import gc
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from minihumanoid.controllers.robot_model import load_robot_model
from minihumanoid.controllers.safety import FallPolicy
from minihumanoid.controllers.whole_body_ik import stance_configuration
from minihumanoid.drivers.can_robot import robot_actuator_table
from minihumanoid.runtime.config import DaemonConfig
from minihumanoid.runtime.loop_clock import LoopClock
from minihumanoid.runtime.realtime import (
    ThreadSchedStat,
    apply_realtime,
    host_steal_ms,
    keep_off_loop_cpus,
    raise_priority,
)
from minihumanoid.sim.faults import InjectedFault
from minihumanoid.sim.servo_emulator import STATE_DISABLED, STATE_ENABLED, ServoEmulation
from minihumanoid.sim.whole_body import WholeBodySim

log = logging.getLogger("minihumanoid.hil")

PHYSICS_STEP_S = 1e-3
RELEASE_AFTER_S = 0.2  # full gains this long before the gantry lets go
# behind the wall clock, up to this many physics steps run back to back; beyond, the
# simulation slows down (counted as skipped) rather than take the CPU from the loop under test
CATCH_UP_STEPS = 5
GC_EVERY_STEPS = 1000  # young-generation collection, in a step's slack
STALL_S = 0.01  # this long between two physics steps' starts: the simulator was stopped (or slow)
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


@dataclass
class HilStatus:
    sim_s: float = 0.0
    released_at_s: float | None = None
    fell_at_s: float | None = None
    late_steps: int = 0  # physics steps that started a whole step after their deadline
    skipped_ms: int = 0  # wall-clock milliseconds the simulation fell behind (not simulated)
    max_lateness_us: float = 0.0
    watchdog_after_s: float | None = None  # every servo at zero gains, this long after the last command
    disabled_servos: int = 0  # at the end
    cpu_share: float = 0.0  # CPU time of this process over the wall-clock time it ran
    cpu_us_per_cycle: float = 0.0  # the same per control period
    stalls: int = 0  # STALL_S or more between two physics steps' starts: the simulator was stopped
    duty_pauses: int = 0  # the CPU budget ran out (DUTY_LIMIT): paused until some was back
    throttled: int | None = None  # the cgroup's CPU throttling while it ran (None: unknown)

    def describe(self) -> str:
        released = (
            "never released" if self.released_at_s is None else f"released at {self.released_at_s:.2f} s"
        )
        fell = "no fall" if self.fell_at_s is None else f"fell at {self.fell_at_s:.2f} s"
        watchdog = (
            "watchdog not tripped"
            if self.watchdog_after_s is None
            else f"watchdog: every servo at zero gains {self.watchdog_after_s * 1e3:.0f} ms after the last "
            "command"
        )
        throttled = "unknown" if self.throttled is None else str(self.throttled)
        return (
            f"hil: {self.sim_s:.1f} s simulated, {released}, {fell}; {self.late_steps} late steps, "
            f"max lateness {self.max_lateness_us:.0f} us, {self.skipped_ms} ms skipped; {watchdog}; "
            f"{self.disabled_servos} servos disabled; CPU {self.cpu_share:.0%} of a core "
            f"({self.cpu_us_per_cycle:.0f} us a control period), {self.duty_pauses} duty pauses, "
            f"{self.stalls} stalls of its own (>= {STALL_S * 1e3:.0f} ms), cgroup throttled {throttled} times"
        )


class HardwareInTheLoop:
    """The simulated robot on real (or virtual, or multicast) CAN channels."""

    def __init__(
        self,
        config: DaemonConfig,
        watchdog_s: float = 0.1,
        faults: tuple[InjectedFault, ...] = (),
        servo_level: bool = False,
    ) -> None:
        robot = load_robot_model(config["robot"]["urdf"] or None)
        self.table = robot_actuator_table(robot, config["robot"]["actuators"] or None)
        q0 = stance_configuration(robot, config.lifecycle.d_z_m)
        self.sim = WholeBodySim(
            str(robot.urdf_path),
            self.table,
            q0,
            config.buses,
            emulation=ServoEmulation(watchdog_s=watchdog_s),
            servo_level=servo_level,
        )
        self.sim.physics.hold_base(True)
        self.steps_per_period = max(1, int(round(1.0 / (config.rate_hz * PHYSICS_STEP_S))))
        self.control_period_s = 1.0 / config.rate_hz
        # the IMU reports on the wall clock, as the servos answer (a real IMU keeps its rate
        # whatever the host does): a simulator behind real time, its steps slow, still sends a
        # sample a control period (of the physics it has); tied to the steps, a run of slow
        # ones left the IMU silent while its bus answered, which is the IMU's fault
        # (stepped by another clock, as the loop bench does, it keeps the physics' time)
        self._imu_period_ns = int(self.control_period_s * 1e9)
        self._imu_due_ns = 0
        self._imu_clock_ns: Callable[[], int] = lambda: round(self.sim.physics.t_s * 1e9)
        self.full_kp = np.array([a.kp for a in self.table.actuators]) * 0.95
        # the daemon's rule, the tilt, on the ground truth (not the pelvis height: the safe
        # stop's damping lets a standing robot sink, which is no fall)
        self.fall_policy = FallPolicy(tilt_rad=config["safety"]["fall_tilt_rad"])
        self.status = HilStatus()
        self._enabled_since_s: float | None = None
        self._faults = faults  # injected once released (times from the release)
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

    def step(self, k: int) -> None:
        """One physics step with the servos in the loop (and the IMU when one is due)."""
        servos = self.sim.robot
        servos.receive()
        servos.step(PHYSICS_STEP_S)
        self._send_imu_when_due(self._imu_clock_ns())
        now = self.sim.physics.t_s
        self.status.sim_s = now
        if k % self.steps_per_period:
            return  # the robot's status below: once a control period is enough (each check is numpy)
        if self.status.released_at_s is None:
            held = bool(np.all(servos.state == STATE_ENABLED) and np.all(servos.kp >= self.full_kp))
            if not held:
                self._enabled_since_s = None
            elif self._enabled_since_s is None:
                self._enabled_since_s = now
            elif now - self._enabled_since_s >= RELEASE_AFTER_S:
                self.sim.physics.hold_base(False)
                self.status.released_at_s = now
                log.info("t=%.2f s: every servo enabled with full gains; released from the gantry", now)
                for fault in self._faults:
                    servos.inject(InjectedFault(fault.kind, now + fault.t_s, fault.target, fault.code))
        released = self.status.released_at_s is not None
        if released and self.status.watchdog_after_s is None and servos.watchdog_tripped.all():
            self.status.watchdog_after_s = now - float(servos.last_command_s.max())
            log.warning("t=%.2f s: servo watchdog: every servo at zero gains", now)
        walking = self.status.released_at_s is not None and bool(np.any(servos.state == STATE_ENABLED))
        # (a robot whose servos are all disabled sinks: not a fall)
        if walking and self.status.fell_at_s is None:
            _, orientation = self.sim.physics.base_pose()
            fallen = self.fall_policy.fallen(orientation)
            if fallen is not None:
                self.status.fell_at_s = now
                log.warning("t=%.2f s: the robot fell (%s)", now, fallen)

    def _send_imu_when_due(self, now_ns: int) -> None:
        if now_ns < self._imu_due_ns:
            return
        self.sim.robot.send_imu()
        self._imu_due_ns += self._imu_period_ns
        if self._imu_due_ns <= now_ns:  # after a stop: one sample now, not the missed ones
            self._imu_due_ns = now_ns + self._imu_period_ns

    def run(self, duration_s: float | None = None, should_stop=lambda: False) -> HilStatus:
        """Real time until ``duration_s`` (None: until ``should_stop``)."""
        clock = LoopClock(1.0 / PHYSICS_STEP_S, catch_up=CATCH_UP_STEPS)
        k = 0
        next_report = 5.0
        gc.collect()
        gc.freeze()  # as in the daemon: no full collection in the middle of a physics step
        gc.disable()
        cpu0, wall0, throttled0 = time.process_time(), time.monotonic(), cgroup_throttled()
        stepped_clock, self._imu_clock_ns, self._imu_due_ns = self._imu_clock_ns, time.monotonic_ns, 0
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
            self._imu_clock_ns, self._imu_due_ns = stepped_clock, 0
            self._account_cpu(cpu0, wall0, throttled0)
        return self.status

    def _account_cpu(self, cpu0_s: float, wall0_s: float, throttled0: int | None) -> None:
        wall_s = max(time.monotonic() - wall0_s, 1e-9)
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
        self.sim.close()
        self.sim.physics.close()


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
    status = apply_realtime(rt["sched_fifo"], max(1, rt["priority"] - 10), False, ())
    for warning in status.warnings:
        log.warning("hil: %s", warning)
    log.info(
        "hil on CPUs %s (the loop's: %s), %s, nice %s",
        cpus,
        rt["cpu_affinity"] or "any",
        status.describe(),
        nice,
    )
    hil = HardwareInTheLoop(config, faults=faults)
    try:
        started = time.monotonic()
        status = hil.run(duration_s, should_stop)
        status.disabled_servos = int(np.count_nonzero(hil.sim.robot.state == STATE_DISABLED))
        log.info("hil done: %.1f s simulated in %.1f s", status.sim_s, time.monotonic() - started)
        return status
    finally:
        hil.close()
