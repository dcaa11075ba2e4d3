"""The simulated robot of hardware in the loop (``minihumanoid hil``): the PyBullet robot
of the CAN issue, its emulated servos and IMU, on the configured CAN channels, stepped one
1 ms physics step at a time by whoever keeps its time (the real-time process,
``runtime/hil.py``; the loop bench, with the loop's clock).

The robot starts in the initial stance hanging on a gantry, as a robot is brought up; it is
released once every servo is enabled with its full gains (the daemon's enable ramp), and
from then on it stands or falls on its own. Faults (``--inject``) count from the release;
when every servo's watchdog has tripped (the daemon stopped commanding), the status says
how long after the last command. The IMU reports every control period of the clock it is
given (``imu_clock_ns``): the physics' own by default, the wall clock in real time.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.safety import FallPolicy
from minihumanoid.controllers.whole_body_ik import stance_configuration
from minihumanoid.drivers.actuators import ActuatorTable
from minihumanoid.sim.faults import InjectedFault
from minihumanoid.sim.servo_emulator import STATE_ENABLED, ServoEmulation
from minihumanoid.sim.whole_body import WholeBodySim

log = logging.getLogger("minihumanoid.hil")

PHYSICS_STEP_S = 1e-3
RELEASE_AFTER_S = 0.2  # full gains this long before the gantry lets go
STALL_S = 0.01  # this long between two physics steps' starts: the simulator was stopped (or slow)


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
    wall_s: float = 0.0  # wall-clock time the real-time loop ran (its preparation not counted)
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


class HilRobot:
    """The simulated robot on real (or virtual, or multicast) CAN channels, one physics step
    at a time (``step``)."""

    def __init__(
        self,
        robot: RobotModel,
        table: ActuatorTable,
        buses: Mapping[str, dict],
        rate_hz: float,
        d_z_m: float,
        fall_tilt_rad: float,
        watchdog_s: float = 0.1,
        faults: tuple[InjectedFault, ...] = (),
        servo_level: bool = False,
    ) -> None:
        """``buses``: python-can settings by bus name (the daemon's); ``rate_hz``: the
        control rate (the IMU's); ``d_z_m``: the initial stance; ``fall_tilt_rad``: the
        daemon's fall rule, judged on the ground truth."""
        self.table = table
        q0 = stance_configuration(robot, d_z_m)
        self.sim = WholeBodySim(
            str(robot.urdf_path),
            self.table,
            q0,
            buses,
            emulation=ServoEmulation(watchdog_s=watchdog_s),
            servo_level=servo_level,
        )
        self.sim.physics.hold_base(True)
        self.steps_per_period = max(1, int(round(1.0 / (rate_hz * PHYSICS_STEP_S))))
        self.control_period_s = 1.0 / rate_hz
        # the IMU reports on the clock it is given, as the servos answer (a real IMU keeps its
        # rate whatever the host does): a simulator behind real time, its steps slow, still
        # sends a sample a control period (of the physics it has); tied to the steps, a run of
        # slow ones left the IMU silent while its bus answered, which is the IMU's fault
        # (stepped by another clock, as the loop bench does, it keeps the physics' time)
        self._imu_period_ns = int(self.control_period_s * 1e9)
        self._imu_due_ns = 0
        self.imu_clock_ns: Callable[[], int] = self.physics_clock_ns
        self.full_kp = np.array([a.kp for a in self.table.actuators]) * 0.95
        # the daemon's rule, the tilt, on the ground truth (not the pelvis height: the safe
        # stop's damping lets a standing robot sink, which is no fall)
        self.fall_policy = FallPolicy(tilt_rad=fall_tilt_rad)
        self.status = HilStatus()
        self._enabled_since_s: float | None = None
        self._faults = faults  # injected once released (times from the release)

    def physics_clock_ns(self) -> int:
        """The physics' time, ns."""
        return round(self.sim.physics.t_s * 1e9)

    def use_imu_clock(self, clock_ns: Callable[[], int]) -> None:
        """The IMU's samples every control period of ``clock_ns`` from now."""
        self.imu_clock_ns, self._imu_due_ns = clock_ns, 0

    def step(self, k: int) -> None:
        """One physics step with the servos in the loop (and the IMU when one is due)."""
        servos = self.sim.robot
        servos.receive()
        servos.step(PHYSICS_STEP_S)
        self._send_imu_when_due(self.imu_clock_ns())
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

    def close(self) -> None:
        self.sim.close()
        self.sim.physics.close()
