"""The on-robot daemon (``minihumanoid run``): one process that owns the CAN buses and runs
the control cycle at a fixed rate (DESIGN §10).

Lifecycle, each transition published as an ``events`` message (kind ``lifecycle``)::

    configure (buses open, every servo answers) -> enable (gains ramped in at the measured
    pose) -> stand up (measured pose -> initial stance) -> walk <-> stand -> stop -> disable

Any fault — a servo silent or in error, the IMU silent, a fall seen by the IMU, too many
consecutive overruns, a non-finite target — ends the walk the same way a stop does, at
once: gains ramped out to damping, then disable, the reason logged and published (exit
code 1). SIGTERM and SIGINT stop gracefully (exit code 0). SIGKILL leaves the servos to
their own watchdog.

Per cycle the loop thread only computes, encodes and hands telemetry to a bounded queue;
Zenoh I/O happens on the publisher thread. The garbage collector is off; a young-generation
collection runs every ``loop.gc_every_cycles`` cycles, only when the cycle has the time.
"""

from __future__ import annotations

import gc
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass
from types import FrameType

import msgspec
import numpy as np
import zenoh

from minihumanoid import __version__
from minihumanoid.controllers.controller import Controller, shadow_step, warm_up
from minihumanoid.controllers.gait import GaitCommand
from minihumanoid.controllers.ik.solver import IkStatus
from minihumanoid.controllers.robot_model import RobotModel, load_robot_model
from minihumanoid.controllers.safety import FallPolicy
from minihumanoid.controllers.whole_body_ik import stance_configuration
from minihumanoid.drivers.bus_load import bus_loads
from minihumanoid.drivers.bus_lock import BusLock, BusOwnedError
from minihumanoid.drivers.can_robot import CanRobot, LifecycleFault, robot_actuator_table
from minihumanoid.drivers.faults import Fault, FaultCode
from minihumanoid.drivers.mit_protocol import STATE_NAMES
from minihumanoid.drivers.robot_driver import BusOpenError, RobotDriver, open_bus
from minihumanoid.drivers.servo_bus import BusPolicy
from minihumanoid.runtime.commands import (
    MAX_PAYLOAD_BYTES,
    CommandLimits,
    CommandRejected,
    RateLimiter,
    RejectionTally,
    RejectReason,
    oversize_message,
    parse_command,
)
from minihumanoid.runtime.config import DaemonConfig
from minihumanoid.runtime.cycle import PHASES, compute_us, run_cycle
from minihumanoid.runtime.lifecycle import Lifecycle, LifecycleState
from minihumanoid.runtime.loop_clock import LoopClock, TimingStats
from minihumanoid.runtime.realtime import apply_realtime, host_steal_ms, tighten_timer_slack
from minihumanoid.runtime.sd_notify import Notifier
from minihumanoid.runtime.telemetry.frames import (
    CYCLE_TOPICS,
    EventDetector,
    can_bus_messages,
    cycle_messages,
)
from minihumanoid.runtime.telemetry.types import (
    TOPIC_OF,
    TOPICS,
    CommandReply,
    Event,
    Publisher,
    Servos,
    Timing,
)
from minihumanoid.runtime.zenoh_link import (
    TelemetryPublisher,
    close_session,
    command_key,
    liveliness_key,
    open_session,
)

log = logging.getLogger("minihumanoid.daemon")

# every part of a cycle, from the wake-up to the end of its telemetry: "commands" (the
# command drain and the scenario), run_cycle's phases, "publish" (fault checks, telemetry)
DAEMON_PHASES = ("commands", *PHASES, "publish")
GIL_SWITCH_INTERVAL_S = 2e-4
# a gap this long between two cycles is reported as a stall of the loop, with how much of it
# its thread ran (five periods at 250 Hz; the servos' watchdog is 100 ms)
LOOP_STALL_NS = 20_000_000
SERVOS_RATE_HZ = 10.0  # the servos topic: states and temperatures change slowly
STOP_SETTLE_S = 1.0  # after a stop command: standing this long (a step ends) before damping
COMMAND_CHANNEL_CAPACITY = 64  # commands waiting for the loop, at most (more wait in Zenoh)
MODE_CHANNEL_CAPACITY = 4  # mode commands waiting: every one taken each cycle


def warm_up_numerics() -> None:
    """The first BLAS/LAPACK call of a process maps OpenBLAS's buffers (32 MiB: 8192 page
    faults at once under ``mlockall(MCL_FUTURE)``, 15-23 ms measured in the first operating
    cycle): made here, before the memory is locked."""
    a = np.eye(3) + 0.1
    b = a @ a
    np.linalg.solve(a, b)
    np.linalg.cholesky(a @ a.T)
    np.linalg.lstsq(np.ones((6, 3)), np.ones(6), rcond=None)
    np.linalg.svd(a)


class DaemonFault(Exception):
    """A fault: the walk ends in the safe state. ``fault``: its message and code."""

    def __init__(self, fault: Fault) -> None:
        super().__init__(fault)
        self.fault = fault


@dataclass
class DaemonResult:
    exit_code: int
    reason: str
    cycles: int
    overruns: int
    timing: dict[str, dict[str, float]]
    fault: Fault | None = None  # what ended the run, when a fault did (``.code``)
    drain_overruns: int = 0  # cycles whose slack drain of commands ended past the deadline
    # of them, drains the loop thread spent mostly off its CPU (preempted, blocked, its vCPU
    # taken by the host): the deadline was lost to the machine, not to the drain's work
    drain_overruns_off_cpu: int = 0
    held_cycles: int = 0  # cycles the plan held, the robot not answering (some bus quiet)


def _may_be_safer(sample: zenoh.Sample) -> bool:
    """Whether a mode command may ask to stop or stand (then it is parsed at once): its
    payload names one, or is too large to look at (then refused at once, as it would be)."""
    payload = sample.payload
    if len(payload) > MAX_PAYLOAD_BYTES:
        return True
    data = payload.to_bytes()
    return b"stop" in data or b"stand" in data or b"\\u" in data  # (an escape may spell either)


class Daemon:
    """One run of the daemon; ``run`` returns when the robot is disabled."""

    def __init__(self, config: DaemonConfig, robot: RobotModel | None = None) -> None:
        self.config = config
        self.robot = robot or load_robot_model(config["robot"]["urdf"] or None)
        self.table = robot_actuator_table(self.robot, config["robot"]["actuators"] or None)
        self.dt_s = 1.0 / config.rate_hz
        self.loads = bus_loads(self.table, config.rate_hz, config.buses)
        # the driver's servo order (bus by bus), and the servos topic's rate: 10 Hz
        self._servo_joints = [a.joint for bus in self.table.bus_names for a in self.table.on_bus(bus)]
        self._servos_every = max(1, int(round(config.rate_hz / SERVOS_RATE_HZ)))
        self.limits = CommandLimits.from_config(config["commands"])
        self.rate_limiter = RateLimiter(self.limits.max_rate_hz)
        self._scenario_plays = config["commands"]["source"] == "scenario"  # only a stop is taken
        self._clamps_reported, self._clamp_warned_s = 0, -math.inf  # the driver's last gate
        self.rejections = RejectionTally(1.0)
        self._command_budget = config["commands"]["max_per_cycle"]  # read once: the drain runs every cycle
        self._drain_budget_ns = int(config["commands"]["drain_budget_us"] * 1e3)
        self._last_rejection = ""
        self.stop_reason: str | None = None  # set by a signal or a stop command
        self.lifecycle = Lifecycle()
        self.fall_policy = FallPolicy(tilt_rad=config["safety"]["fall_tilt_rad"])  # the IMU's tilt
        self.cycle = 0
        self.t0_ns = time.monotonic_ns()
        self.command = GaitCommand(height_m=config.lifecycle.d_z_m, mode="stand")
        self.clock = LoopClock(config.rate_hz)
        self._shadow: Controller | None = None  # realtime.prewarm_us's (built with the controller)
        self.prewarm_can_ns = 0  # the prewarm's time inside python-can (its early take), in all
        # percentiles over the last 10 minutes at 250 Hz (2 at 1 kHz): ~7 MB, allocated once
        self.stats = TimingStats(DAEMON_PHASES, capacity=int(min(config.rate_hz * 600, 150_000)))
        self._marks = [0] * (len(PHASES) + 1)  # run_cycle's (a list: Python ints, no numpy per mark)
        self._slack_ns = 0  # the last cycle's work in its slack (the commands drained there)
        self.drain_overruns = 0
        self.drain_overruns_off_cpu = 0
        self.held_cycles = 0  # cycles the plan held, the robot not answering (a bus quiet)
        self._hold_run = 0  # the current hold's cycles so far
        self._holds_unsaid, self._held_unsaid, self._hold_warned_s = 0, 0, -math.inf
        self._mode_taken: list[zenoh.Sample] = []  # received at a cycle's start, parsed in its slack
        self._phase_ns = [0] * len(DAEMON_PHASES)
        self._buses: dict = {}
        self._bus_locks: list[BusLock] = []
        self._notify = Notifier.from_env()  # systemd's Type=notify (nothing outside systemd)
        self.session = None
        self.publisher: TelemetryPublisher | None = None
        self._token = None
        self._subscriber = self._mode_subscriber = None
        self.realtime_status = None

    # ---- plumbing -----------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        """The servos have gains (ACTIVE, or a fault while ACTIVE: the safe stop is due)."""
        return self.lifecycle.enabled

    def _enter(self, state: LifecycleState) -> None:
        log.debug("lifecycle: %s -> %s", self.lifecycle.state, state)
        self.lifecycle.to(state)

    def t_s(self) -> float:
        return (time.monotonic_ns() - self.t0_ns) * 1e-9

    def event(self, level: str, kind: str, message: str, code: FaultCode | None = None) -> None:
        getattr(log, level)("%s: %s", kind, message)  # level: info, warning or error
        self.publish(Event(self.t_s(), level, kind, str(message), code))
        if self.publisher is not None:
            self.publisher.flush()  # events are rare; outside the walk nothing else flushes

    def publish(self, message: msgspec.Struct) -> None:
        if self.publisher is not None:
            self.publisher.offer(TOPIC_OF[type(message)], message, time.time_ns())

    def _drain_commands(self) -> None:
        """The commands that arrived since the last cycle (never waits), bounded: every
        ``mode`` command queued, then the others (``_drain_others``). In the lifecycle's
        phases; the walking loop takes the two apart (``_operate``)."""
        self._drain_mode()
        self._drain_others(time.perf_counter_ns() + self._drain_budget_ns)

    def _drain_mode(self) -> None:
        """Every ``mode`` command queued (its own channel, at most MODE_CHANNEL_CAPACITY), at a
        cycle's start: a stop (or a stand) is honoured on the cycle it arrives whatever floods
        the other keys. Only when one of them may be one (its bytes name it) are they parsed
        here; otherwise (a walk, or a flood's garbage) they wait, in order, for the cycle's
        slack (``_drain_others``), so a flood on ``mode`` costs the cycle its receive only."""
        if self._mode_subscriber is None:
            return
        taken = self._mode_taken
        if len(taken) >= MODE_CHANNEL_CAPACITY:  # the slacks had no time for them: now, bounded
            self._take_mode()
        for _ in range(MODE_CHANNEL_CAPACITY - len(taken)):
            sample = self._mode_subscriber.try_recv()
            if sample is None:
                break
            taken.append(sample)
        if taken and any(_may_be_safer(sample) for sample in taken):
            self._take_mode()

    def _take_mode(self) -> None:
        replied = False
        for sample in self._mode_taken:
            replied |= self._take(sample, "mode")
        self._mode_taken.clear()
        self._after_drain(replied)

    def _drain_others(self, deadline_ns: int, at_least: int = 0) -> None:
        """At most ``commands.max_per_cycle`` of the other commands, until ``deadline_ns``
        (perf_counter). What is left waits in Zenoh's channel for the next cycles
        (COMMAND_CHANNEL_CAPACITY; beyond it Zenoh holds the sender back), so a flood costs
        the loop at most its budget; ``at_least`` are taken whatever the time. The walking
        loop calls this in a cycle's slack, after its work: a velocity or height command
        then acts from the next cycle, as it would taken at that cycle's start."""
        if self._mode_taken:
            self._take_mode()  # the mode commands set aside at the cycle's start, first
        if self._subscriber is None:
            return
        replied = False
        for k in range(self._command_budget):
            if k >= at_least and time.perf_counter_ns() > deadline_ns:
                break
            sample = self._subscriber.try_recv()
            if sample is None:
                break
            key = str(sample.key_expr).rsplit("/", 1)[-1]
            if key != "mode":  # (mode commands are taken from their own channel)
                replied |= self._take(sample, key)
        self._after_drain(replied)

    def _after_drain(self, replied: bool) -> None:
        if replied and self.publisher is not None:
            self.publisher.flush()  # answered now, in the lifecycle too (rare: a person typing)
        summary = self.rejections.summary(self.t_s()) if self.rejections.counts else None
        if summary is not None:
            self.event("warning", "command_rejected", summary)

    def _take(self, sample: zenoh.Sample, key: str) -> bool:
        """Apply one received command and answer it when it asks; whether it was answered."""
        payload = sample.payload
        size = len(payload)
        if size > MAX_PAYLOAD_BYTES:  # refused before its bytes are even copied out of Zenoh
            accepted = False
            self._rejected(RejectReason.TOO_LARGE, f"{oversize_message(key, size)}; nothing changed")
        else:
            accepted = self.apply_command(key, payload.to_bytes())
        request = sample.attachment
        if request is None:
            return False
        request_id = request.to_bytes()[:64].decode("utf-8", "replace")  # minihumanoid cmd asks
        reason = "" if accepted else self._last_rejection
        self.publish(CommandReply(self.t_s(), key[:32], request_id, accepted, reason))
        return True

    def _rejected(self, reason: RejectReason, message: str) -> None:
        """Counted always; logged and published at most once a second (then summed up)."""
        self._last_rejection = message
        if self.rejections.add(reason, message, self.t_s()):
            self.event("warning", "command_rejected", message)

    def apply_command(self, key: str, payload: bytes) -> bool:
        """Validate and apply one command; a rejected one changes nothing and is counted,
        logged and published (at most once a second, then summed up per reason)."""
        try:
            update = parse_command(key, payload, self.limits)
            if self._scenario_plays and not update.stops:
                message = f"{key}: the daemon plays a scenario (commands.source); only mode stop is taken"
                raise CommandRejected(message, RejectReason.SCENARIO_PLAYS)
            if self.stop_reason and not update.stops:
                message = f"{key}: the daemon is stopping ({self.stop_reason}); only mode stop is taken"
                raise CommandRejected(message, RejectReason.STOPPING)
            if not update.safer and not self.rate_limiter.allow(key, self.t_s()):
                message = f"{key}: faster than {self.limits.max_rate_hz:g} per second"
                raise CommandRejected(message, RejectReason.TOO_FAST)
        except CommandRejected as exc:
            shown = payload[:80].decode("utf-8", "replace")
            self._rejected(exc.reason, f"{exc} (payload {shown!r}); nothing changed")
            return False
        if update.stops:
            self.stop_reason = self.stop_reason or "stop command"
        self.command = update.apply(self.command)
        return True

    def _cycle_due_ns(self) -> int:
        """When the current cycle was due (the clock's deadline it woke for)."""
        return self.clock.deadline_ns

    def request_stop(self, signum: int, frame: FrameType | None = None) -> None:
        self.stop_reason = self.stop_reason or signal.Signals(signum).name

    def _wait(self) -> int:
        """One period of the fixed-rate clock (every phase's wait, the loop's too); the
        service manager's watchdog fed from here (``WATCHDOG=1`` at half its interval):
        a daemon that stops cycling is one systemd kills."""
        lateness_ns = self.clock.wait()
        self._notify.feed_watchdog()
        return lateness_ns

    def _wait_period(self) -> None:
        self._wait()
        self._drain_commands()

    def _check_faults(self) -> None:
        for bus in self.driver.buses:  # (the driver's first fault, without listing them all)
            if bus.faults:
                raise DaemonFault(bus.faults[0])
        imu = self.driver.imu
        if imu is not None and (fallen := self.fall_policy.fallen(imu.orientation_xyzw)) is not None:
            raise DaemonFault(Fault(FaultCode.FALL, fallen))
        limit = self.config["loop"]["overrun_fault_cycles"]
        if self.clock.consecutive_overruns >= limit:
            message = f"{self.clock.consecutive_overruns} consecutive overruns (limit {limit})"
            raise DaemonFault(Fault(FaultCode.OVERRUN, message))

    # ---- lifecycle ------------------------------------------------------------------------
    def open(self) -> None:
        """Zenoh (telemetry, commands, liveliness), real-time options, buses."""
        config = self.config
        telemetry = config["telemetry"]
        prefix, name = telemetry["key_prefix"], config.robot_name
        rt = config["realtime"]
        # CPUs and locked memory first: the threads started below (telemetry, Zenoh's) inherit
        # the affinity, so the GIL the loop waits for is never held by a thread another CPU's
        # real-time process keeps off its CPU; SCHED_FIFO last, for the loop thread alone
        pinned = apply_realtime(False, rt["priority"], rt["lock_memory"], rt["cpu_affinity"])
        self.session = open_session(
            telemetry["listen"], telemetry["connect"], telemetry["zenoh_config"] or None
        )
        self.publisher = TelemetryPublisher(self.session, prefix, name, list(TOPICS), telemetry["queue_size"])
        self._token = self.session.liveliness().declare_token(liveliness_key(prefix, name))
        # commands wait in Zenoh's channel until the loop takes them: no Python callback on
        # Zenoh's threads (one holding the GIL's turn at undeclare deadlocks: zenoh-python#434).
        # Playing a scenario the daemon still listens: a stop is honoured, the rest refused
        commands = command_key(prefix, name, "*")
        channel = zenoh.handlers.FifoChannel(COMMAND_CHANNEL_CAPACITY)
        self._subscriber = self.session.declare_subscriber(commands, channel)
        # mode on a channel of its own: a stop never waits behind a flood of the other keys
        mode = zenoh.handlers.FifoChannel(MODE_CHANNEL_CAPACITY)
        self._mode_subscriber = self.session.declare_subscriber(command_key(prefix, name, "mode"), mode)
        status = apply_realtime(rt["sched_fifo"], rt["priority"], False, (), rt["cpu_latency_us"])
        self.realtime_status = status  # (close releases what it holds, whatever fails next)
        tighten_timer_slack()  # the loop thread's sleeps end on time without SCHED_FIFO too
        status.memory_locked, status.cpus = pinned.memory_locked, pinned.cpus
        status.warnings[:0] = pinned.warnings
        spin_us = rt["spin_us"]
        if spin_us > 0 and status.cpus:  # polling the clock is only free on a CPU of the loop's own
            self.clock.spin_ns = int(spin_us * 1e3)
        elif spin_us > 0:
            status.warnings.append(
                f"realtime.spin_us = {spin_us:g} ignored: the loop is not pinned to a CPU of its own "
                "(realtime.cpu_affinity), and polling would take a CPU others need"
            )
        for warning in status.warnings:
            self.event("warning", "realtime", warning)
        self.event("info", "lifecycle", f"minihumanoid {__version__} daemon up: {status.describe()}")
        # each bus locked while this daemon runs: a bring-up tool (minihumanoid servo) or a
        # second daemon on it is refused, naming this one
        for bus in self.table.bus_names:
            lock = BusLock.of(bus, config.buses[bus])
            try:
                lock.acquire("a minihumanoid daemon")
            except BusOwnedError as exc:
                raise DaemonFault(Fault(FaultCode.BUS_UNAVAILABLE, str(exc))) from None
            self._bus_locks.append(lock)
        for bus in self.table.bus_names:  # one at a time: those open are closed on a failure
            try:
                self._buses[bus] = open_bus(bus, config.buses[bus])
            except BusOpenError as exc:
                raise DaemonFault(Fault(FaultCode.BUS_UNAVAILABLE, str(exc))) from None
        safety = config["safety"]
        policy = BusPolicy(
            silent_fault_commands=safety["silent_fault_commands"],
            silent_fault_s=safety["silent_fault_ms"] * 1e-3,
            stall_fault_s=safety["stall_fault_ms"] * 1e-3,
            imu_silent_fault_cycles=safety["imu_silent_fault_cycles"],
            imu_silent_fault_s=safety["imu_silent_fault_ms"] * 1e-3,
        )
        self.driver = RobotDriver(self.table, self._buses, policy)
        deadline_s = config["loop"]["reply_deadline_us"] * 1e-6
        self.io = CanRobot(
            self.driver, self.robot, self.dt_s, reply_deadline_s=deadline_s, cycle_start_ns=self._cycle_due_ns
        )

    def configure(self) -> None:
        """Every servo answers (``CanRobot.configure``: a DISABLE each period)."""
        self.clock.restart()
        self.io.configure(self.config.lifecycle, self._wait, lambda: self.stop_reason)
        n = self.driver.n_joints
        loads = ", ".join(f"{b} {load.load:.0%}" for b, load in self.loads.items())
        self._enter(LifecycleState.INACTIVE)
        self.event("info", "lifecycle", f"configured: {n} of {n} servos answer; bus load {loads}")
        self._notify.ready(f"configured: {n} servos answer; enabling")

    def enable(self) -> np.ndarray:
        """ENABLE, gains ramped in at the measured pose (``CanRobot.activate``); returns
        that pose."""
        q_measured, _, _ = self.driver.joint_state()
        ramp = self.io.cycles(self.config.lifecycle.ramp_s)
        self._enter(LifecycleState.ACTIVE)  # before the first ENABLE: a fault from here stops them
        self.io.activate(q_measured, ramp, self._wait_period)
        self._check_faults()
        self.event("info", "lifecycle", f"enabled: gains ramped in over {ramp} cycles")
        return q_measured

    def stand_up(self, q_from: np.ndarray, q_stance: np.ndarray) -> None:
        """Interpolate from the measured pose to the initial stance (smoothstep)."""
        cycles = self.io.cycles(self.config.lifecycle.stand_up_s)
        for k in range(1, cycles + 1):
            s = k / cycles
            blend = s * s * (3.0 - 2.0 * s)
            self.io.hold(q_from + (q_stance - q_from) * blend)
            self._wait_period()
            self.io.measure()
            self._check_faults()
            if self.stop_reason:
                return
        self.event("info", "lifecycle", f"stood up: initial stance reached in {cycles * self.dt_s:.2f} s")

    def operate(self, controller: Controller, scenario=None) -> None:
        """Walk <-> stand at the fixed rate until a stop (signal, command, scenario end);
        with ``realtime.prewarm_us``, each period's wait wakes at most that long before the
        deadline (the clock's lead follows the prewarm's cost) to take what has arrived and
        run a throwaway step (``_prewarm``)."""
        prewarm_us = self.config["realtime"]["prewarm_us"]
        if prewarm_us > 0 and self._shadow is not None:
            shadow, clock = self._shadow, self.clock
            clock.prewarm_ns = int(prewarm_us * 1e3)
            clock.prewarm = lambda: self._prewarm(shadow, controller)
        self._warm_publish(controller, scenario)
        try:
            self._operate(controller, scenario)
        finally:
            self.clock.prewarm = None  # the lifecycle's waits after the walk run nothing

    def _warm_publish(self, controller: Controller, scenario=None) -> None:
        """The first operating cycle pays no first-use cost of the work around its step
        (issue 12 item 3; the lifecycle's cycles run none of it): the messages the publish
        phase builds each cycle built once and dropped — the events from a throwaway step's
        record, with the prewarm's shadow —, and the scenario's first command looked up.
        Measured before it: the first cycle's publish phase 106–173 µs against ~40."""
        t = self.t_s()
        if scenario is not None:
            scenario.command_at(0.0).command()
        can_bus_messages(self.driver.buses, self.loads, t)
        self._servos_message(t)
        phase_us = dict.fromkeys(DAEMON_PHASES, 0.0)
        timing = Timing(t, 0, 0.0, 0.0, 0.0, 0, phase_us, 0.0)
        if self.publisher is not None:
            self._publisher_message(t)
        if self._shadow is not None and (record := shadow_step(self._shadow, controller, self.command)):
            EventDetector(gait=controller.config.gait).events(record)
            cycle_messages(record, list(self.robot.joint_names), controller.config.coupling, timing)

    def _prewarm(self, shadow: Controller, controller: Controller) -> None:
        """``realtime.prewarm_us``'s wake-up: what has arrived taken (``_take_ahead``), then
        a throwaway step of the shadow controller (``controller.shadow_step``) with the
        command that leaves: both bring the cycle's code back into the caches the machine's
        other work evicted since the last cycle."""
        self._take_ahead()
        shadow_step(shadow, controller, self.command)

    def _take_ahead(self) -> None:
        """The ``mode`` commands queued, taken as the cycle's start takes them (a stop is
        honoured from here; the cycle's start then finds what came since), and the servo
        replies and IMU frames that have arrived (``RobotDriver.take_early``: the read at
        the deadline then only waits for the rest, decodes and accounts). Their time inside
        python-can is the prewarm's (``prewarm_can_ns``), not the cycle's."""
        self._drain_mode()
        self.driver.take_early()
        self.prewarm_can_ns += self.driver.take_can_ns()

    def _operate(self, controller: Controller, scenario=None) -> None:
        joint_names = list(self.robot.joint_names)
        coupling = controller.config.coupling
        detector = EventDetector(gait=controller.config.gait)
        gc_every = self.config["loop"]["gc_every_cycles"]
        warn_interval_s = self.config["loop"]["warn_interval_s"]
        last_warning_s, warned_overruns = -math.inf, 0
        stop_at_s: float | None = None
        last_start_ns: int | None = None
        last_wake_perf_ns, last_cpu_ns = None, 0
        steal_at_start_ms = host_steal_ms()
        walk_t0 = self.t_s()
        self.event("info", "lifecycle", f"operating: commands from {self.config['commands']['source']}")
        self._notify.status(f"walking: commands from {self.config['commands']['source']}")
        phase = self._phase_ns
        marks = self._marks
        self.driver.take_can_ns()  # the lifecycle's is not the loop's
        while True:
            lateness_ns = self._wait()
            wake_ns = time.perf_counter_ns()
            cpu_ns = time.thread_time_ns()  # the loop thread's own CPU time: what a stall was
            if last_wake_perf_ns is not None and wake_ns - last_wake_perf_ns >= LOOP_STALL_NS:
                self._report_loop_stall(
                    wake_ns - last_wake_perf_ns, cpu_ns - last_cpu_ns, lateness_ns, steal_at_start_ms
                )
            last_wake_perf_ns, last_cpu_ns = wake_ns, cpu_ns
            self._drain_mode()
            t = self.t_s()
            if scenario is not None:
                walk_t = t - walk_t0
                if walk_t > scenario.duration_s:
                    self.stop_reason = self.stop_reason or "scenario finished"
                else:
                    point = scenario.command_at(walk_t)
                    self.command = point.command()
            if self.stop_reason and stop_at_s is None:
                stop_at_s = t + STOP_SETTLE_S
                if self.command.mode != "stand":
                    self.command = GaitCommand(height_m=self.command.height_m, mode="stand")
                self.event("info", "lifecycle", f"stopping ({self.stop_reason}): standing, then disable")
                self._notify.stopping(f"stopping ({self.stop_reason})")
            if stop_at_s is not None and t >= stop_at_s:
                return
            # one period a cycle, after a stall too: the servos held the last command
            # meanwhile, and the plan holds with them (controllers/controller.py step)
            try:
                record = run_cycle(controller, self.io, self.command, t, self.dt_s, marks)
            except ValueError as exc:  # a non-finite target: nothing was sent
                raise DaemonFault(Fault(FaultCode.NON_FINITE_TARGET, str(exc))) from None
            publish_start = time.perf_counter_ns()
            phase[0] = marks[0] - wake_ns
            for k in range(1, len(marks)):  # (a numpy subtract over slices cost ~2x this, cold)
                phase[k] = marks[k] - marks[k - 1]
            can_ns = self.driver.take_can_ns()  # inside python-can: read's and write's share
            if record.fault is not None:
                raise DaemonFault(record.fault)
            if self.clock.prewarm_error is not None:  # (the prewarm failed: it stops, the walk not)
                error, self.clock.prewarm_error = self.clock.prewarm_error, None
                self.event("warning", "realtime", f"prewarm stopped: it raised {error!r}")
            if record.ik.status is IkStatus.HELD or self._hold_run:
                self._account_hold(record.ik.status is IkStatus.HELD, t, warn_interval_s)
            self._check_faults()
            if self.driver.clamped != self._clamps_reported and t - self._clamp_warned_s >= warn_interval_s:
                self._report_clamps(t)
            for stall in self.driver.stalls_over():  # rare: every servo of a bus silent at once
                self.event(
                    "warning",
                    "stall",
                    f"bus {stall.bus}: no servo answered for {stall.length_s * 1e3:.0f} ms, then all "
                    "answered again (a stall of the bus or of the robot side, not a servo fault)",
                )
            for message in detector.events(record):
                self.publish(message)
            timing = Timing(
                t=t,
                cycle=self.cycle,
                compute_us=compute_us(marks),
                period_us=None if last_start_ns is None else (marks[0] - last_start_ns) * 1e-3,
                lateness_us=lateness_ns * 1e-3,
                overruns=self.clock.overruns,
                # publish: the previous cycle's (this one's is being measured)
                phase_us={name: ns * 1e-3 for name, ns in zip(DAEMON_PHASES, phase, strict=True)},
                can_us=can_ns * 1e-3,
            )
            if self.publisher is not None:  # the record's structs built off the loop, with their encoding
                args = (record, joint_names, coupling, timing)
                self.publisher.offer_built(CYCLE_TOPICS, cycle_messages, args, time.time_ns())
            for message in can_bus_messages(self.driver.buses, self.loads, t):
                self.publish(message)
            if self.cycle % self._servos_every == 0:
                self.publish(self._servos_message(t))
            pub = self.publisher
            if pub is not None:
                self.publish(self._publisher_message(t))
            phase[-1] = time.perf_counter_ns() - publish_start
            self.stats.add(marks[0], lateness_ns, phase, can_ns, self._slack_ns)
            last_start_ns = marks[0]
            self.cycle += 1
            if self.clock.overruns > warned_overruns and t - last_warning_s >= warn_interval_s:
                self.event(
                    "warning",
                    "overrun",
                    f"{self.clock.overruns - warned_overruns} overrun(s) since the last warning "
                    f"({self.clock.overruns} in {self.cycle} cycles); the last cycle took "
                    f"{sum(phase) * 1e-3:.0f} us of {self.dt_s * 1e6:.0f}",
                )
                last_warning_s, warned_overruns = t, self.clock.overruns
            if self.cycle % gc_every == 0 and self.clock.remaining_ns() > self.clock.period_ns // 2:
                gc.collect(1)  # young generations only, in this cycle's slack
            # the commands other than mode, in the slack: within the budget and never into
            # the period's second half (the cycle's work is done; none of it waits; one
            # command's parse under a flood can take a millisecond: the margin is for it)
            slack_start_ns, slack_cpu_ns = time.perf_counter_ns(), time.thread_time_ns()
            left_ns = self.clock.remaining_ns() - self.clock.period_ns // 2
            if left_ns > 0:
                self._drain_others(slack_start_ns + min(self._drain_budget_ns, left_ns))
            elif left_ns > -self.clock.period_ns // 4:
                self._drain_others(slack_start_ns, at_least=1)  # a long cycle: one, never none
            self._slack_ns = time.perf_counter_ns() - slack_start_ns
            if left_ns > -self.clock.period_ns // 4 and self.clock.remaining_ns() < 0:
                self.drain_overruns += 1  # (a single command's parse outlasting the margin)
                if time.thread_time_ns() - slack_cpu_ns < self._slack_ns // 2:
                    self.drain_overruns_off_cpu += 1
            if pub is not None:
                # the cycle's messages to the publisher thread, in one wake-up, as the loop
                # goes to sleep: woken earlier, that thread took the GIL from the loop's
                # telemetry and command drain (a switch interval at a time, ~30 us a cycle)
                pub.flush()

    def _report_loop_stall(
        self, period_ns: int, ran_ns: int, lateness_ns: int, steal_start_ms: float | None
    ) -> None:
        """A gap of LOOP_STALL_NS or more between two cycles' wake-ups, said for what it was:
        how much of it the loop thread itself ran (little: it was stopped, kept off its CPU or
        blocked — a signal, a higher-priority task, a call that waited; most: it computed, or
        the machine's host took the CPU from under it, which the steal time tells)."""
        period_ms, ran_ms, late_ms = period_ns * 1e-6, ran_ns * 1e-6, lateness_ns * 1e-6
        if ran_ns < period_ns // 2:
            what = "the thread was stopped, kept off its CPU or blocked, not computing"
        else:
            what = "the thread was on its CPU for most of it: computing, or its CPU taken by the host"
        steal_ms = host_steal_ms()
        steal = (
            f"; the host took {steal_ms - steal_start_ms:.0f} ms of the machine's CPUs since the loop started"
            if steal_ms is not None and steal_start_ms is not None
            else ""
        )
        self.event(
            "warning",
            "stall",
            f"the loop: {period_ms:.0f} ms between two cycles (woke {late_ms:.0f} ms late); its thread "
            f"ran {ran_ms:.1f} ms of it: {what}{steal}",
        )

    def _publisher_message(self, t: float) -> Publisher:
        """The telemetry publisher's own counters (``publisher`` topic); with a publisher."""
        pub = self.publisher
        assert pub is not None
        c = pub.counters
        return Publisher(t, c.offered, c.published, c.dropped, pub.depth, c.failed)

    def _servos_message(self, t: float) -> Servos:
        """The servos' states and temperatures (``servos`` topic), as their replies said."""
        servos = self.driver.servos
        states = [STATE_NAMES.get(int(code), "unknown") for code in servos.state.tolist()]
        return Servos(t, self._servo_joints, states, servos.temperature_c.tolist())

    def _account_hold(self, held: bool, t: float, warn_interval_s: float) -> None:
        """Count the cycles the plan held (the robot not answering: some bus quiet, the
        step's ``held``) and, as each hold ends, say it — at most once a warn interval,
        with the holds not said since."""
        if held:
            self._hold_run += 1
            self.held_cycles += 1
            return
        run = self._end_hold()
        if t - self._hold_warned_s >= warn_interval_s:
            self._say_holds(t, run)

    def _end_hold(self) -> int:
        """The current hold's cycles, now ended and counted among the holds not yet said."""
        run, self._hold_run = self._hold_run, 0
        self._holds_unsaid += 1
        self._held_unsaid += run
        return run

    def _say_holds(self, t: float, run: int) -> None:
        """The ``stall`` warning of the hold that ended last (``run`` cycles) and of the
        holds not said since the last warning."""
        also = self._holds_unsaid - 1
        self.event(
            "warning",
            "stall",
            f"the robot did not answer for {run} cycle(s) ({run * self.dt_s * 1e3:.0f} ms; some bus quiet): "
            "the plan and the last command held"
            + (
                f" ({also} more hold(s), {self._held_unsaid - run} cycles, since the last warning)"
                if also
                else ""
            ),
        )
        self._holds_unsaid = self._held_unsaid = 0
        self._hold_warned_s = t

    def _say_unsaid(self) -> None:
        """At the end of operating: the holds and clamps the rate limit kept back (and a hold
        still going on), said now rather than lost with the run."""
        t = self.t_s()
        if self._hold_run:
            self._say_holds(t, self._end_hold())
        elif self._holds_unsaid:
            self.event(
                "warning",
                "stall",
                f"{self._holds_unsaid} more hold(s) of the plan, {self._held_unsaid} cycles, since "
                "the last warning (the robot not answering: some bus quiet)",
            )
            self._holds_unsaid = self._held_unsaid = 0
        driver = getattr(self, "driver", None)  # (none before configure)
        if driver is not None and driver.clamped != self._clamps_reported:
            self._report_clamps(t)

    def _report_clamps(self, t: float) -> None:
        """The q targets the driver's last gate clamped to a joint limit since the last report
        (rare: the safety filter keeps the walk within the limits), at most once a warn interval."""
        joint, target = self.driver.last_clamped or ("?", math.nan)
        count = self.driver.clamped - self._clamps_reported
        self.event(
            "warning",
            "command_clamped",
            f"{count} joint target(s) beyond a URDF limit clamped to it before sending "
            f"({self.driver.clamped} in all; the last: {joint} {target:.3f} rad)",
        )
        self._clamps_reported, self._clamp_warned_s = self.driver.clamped, t

    def safe_stop(self, reason: str) -> str:
        """Gains ramped out to damping, then DISABLE (``CanRobot.deactivate``); says how many
        servos confirm."""
        ramp = self.io.cycles(self.config.lifecycle.ramp_s)
        confirmed = self.io.deactivate(ramp, self._wait)
        self._enter(LifecycleState.INACTIVE)
        return (
            f"{reason}: gains ramped out to damping over {ramp} cycles, servos disabled "
            f"({confirmed} of {self.driver.n_joints} confirm disabled)"
        )

    def run(self, scenario=None) -> DaemonResult:
        """The whole lifecycle; never leaves the servos enabled."""
        reason, code, fault = "stopped", 0, None
        # a thread waiting for the GIL waits up to the switch interval (5 ms by default): the
        # loop waking from its sleep must not wait behind the publisher thread that long
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        try:
            # built before the memory is locked and the servos enabled: every first-use cost
            # (BLAS buffers, compiled functions, allocations) paid before the first period
            warm_up_numerics()
            d_z = self.config.lifecycle.d_z_m
            q_stance = stance_configuration(self.robot, d_z)
            controller = Controller(self.robot, self.config.controller, q_stance)
            # the step's first-use costs paid; its throwaway controller kept as the shadow
            # of realtime.prewarm_us
            shadow = warm_up(self.robot, self.config.controller, q_stance, d_z)
            self._shadow = shadow if self.config["realtime"]["prewarm_us"] > 0 else None
            del shadow  # (kept as self._shadow only with the prewarm; else freed before the freeze)
            gc.collect()
            gc.freeze()  # everything built so far is never scanned again
            gc.disable()
            self.open()
            self.configure()
            if self.stop_reason:
                raise DaemonFault(Fault(FaultCode.STOPPED_BEFORE_ENABLE, f"{self.stop_reason} before enable"))
            q_measured = self.enable()
            self.stand_up(q_measured, q_stance[7:])
            if not self.stop_reason:
                self.operate(controller, scenario)
            reason = self.stop_reason or "stopped"
        except (DaemonFault, LifecycleFault) as exc:
            fault = exc.fault
            reason, code = f"fault: {fault}", 1
            self._enter(LifecycleState.ERROR)
            self.event("error", "fault", fault, fault.code)
        except Exception as exc:  # a bug must still end in the safe state
            fault = Fault(FaultCode.INTERNAL_ERROR, f"{type(exc).__name__}: {exc}")
            reason, code = f"fault: {fault}", 1
            self._enter(LifecycleState.ERROR)
            log.exception("unexpected error")
            self.event("error", "fault", reason, fault.code)
        finally:
            self._say_unsaid()  # (before the safe stop: its events go out with the session open)
            self._notify.stopping(reason)  # (systemctl status shows why, a fault too)
            if self.lifecycle.enabled:
                self.event("info", "lifecycle", self.safe_stop(reason))
            elif self._buses:
                self.event("info", "lifecycle", f"{reason}: servos were not enabled")
            gc.enable()
            self.close()
            self._enter(LifecycleState.FINALIZED)
        summary = self.stats.summary()
        return DaemonResult(
            code,
            reason,
            self.cycle,
            self.clock.overruns,
            summary,
            fault,
            self.drain_overruns,
            self.drain_overruns_off_cpu,
            self.held_cycles,
        )

    def close(self) -> None:
        if self.realtime_status is not None:
            self.realtime_status.release()
        for bus in self._buses.values():
            bus.shutdown()
        self._buses = {}
        for lock in self._bus_locks:
            lock.release()
        self._bus_locks = []
        self._notify.close()
        if self.publisher is not None:
            self.publisher.close()
            self.publisher = None
        for subscriber in (self._subscriber, self._mode_subscriber):
            if subscriber is not None:
                subscriber.undeclare()
        self._subscriber = self._mode_subscriber = None
        if self._token is not None:
            self._token.undeclare()
        if self.session is not None:
            close_session(self.session)
            self.session = None
