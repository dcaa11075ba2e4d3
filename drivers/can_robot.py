"""The robot behind its CAN buses as the control cycle sees it (``RobotIO``): ``read``
collects the servo replies and the IMU against a deadline, ``write`` sends one MIT-mode
command per joint. Also the servo lifecycle around a walk, in the shape of ros2_control's
hardware interface, written once for the daemon and the simulated robots: ``configure``
(every servo answers), ``activate`` (enable with the gains ramped in) and ``deactivate``
(the safe stop: gains ramped out to pure damping, then disable), timed by
``LifecycleParams`` (the daemon's ``[lifecycle]``).

The same class serves the lockstep simulation (deadline ``None``: take what has arrived)
and the daemon (a deadline after the cycle start).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from minihumanoid.controllers.controller import JointCommand
from minihumanoid.controllers.estimator import Measurement
from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.drivers.actuators import ActuatorTable, load_actuator_table
from minihumanoid.drivers.faults import Fault, FaultCode
from minihumanoid.drivers.lifecycle_params import LifecycleParams
from minihumanoid.drivers.mit_protocol import DISABLE, ENABLE
from minihumanoid.drivers.robot_driver import RobotDriver

IDENTITY_XYZW = np.array([0.0, 0.0, 0.0, 1.0])
# a bus that answered nothing this many cycles running is stalled (it, or the robot side,
# stopped): the measurement says so, and the plan holds until it answers. One is enough: a
# robot that did not answer a whole cycle has most likely not moved either, and a plan
# that waits one period for a lost batch of replies costs less than one that runs on
# without its robot (docs/realtime.md, "Stalls")
QUIET_CYCLES_HOLD = 1


class LifecycleFault(Exception):
    """A fault of the lifecycle's own steps (configure); ``fault``: its message and code."""

    def __init__(self, fault: Fault) -> None:
        super().__init__(fault)
        self.fault = fault


def robot_actuator_table(robot: RobotModel, path: str | Path | None = None) -> ActuatorTable:
    """An actuator table (default: the packaged one) resolved against the robot's joints
    and limits."""
    return load_actuator_table(path).resolve(
        robot.joint_names, robot.q_lower_rad, robot.q_upper_rad, robot.effort_limit_nm
    )


class CanRobot:
    """``RobotIO`` over a ``RobotDriver``; gains scaled by ``kp_scale``/``kd_scale``."""

    def __init__(
        self,
        driver: RobotDriver,
        robot: RobotModel,
        dt_s: float,
        reply_deadline_s: float | None = None,
        cycle_start_ns: Callable[[], int] | None = None,
    ) -> None:
        """``reply_deadline_s``: replies are taken until this long after the cycle's start
        (None: only what has arrived); ``cycle_start_ns``: the monotonic time the cycle was
        due (the loop clock's deadline; default: now). A cycle that starts late then waits
        no longer for its replies than a punctual one: a reply that misses the deadline is
        late, and a late reply still answers (it is taken before the next send)."""
        self.driver = driver
        self.robot = robot
        self.dt_s = dt_s
        self.reply_deadline_s = reply_deadline_s
        self.cycle_start_ns = cycle_start_ns
        self.kp_scale = 1.0
        self.sent_kp_scale = 0.0  # the scale of the last command the servos were really sent
        self.kd_scale = 1.0
        self.last_q_cmd: np.ndarray | None = None
        self._q = robot.neutral_q()
        self.quiet_cycles = 0  # consecutive cycles in which some bus answered nothing

    def read(self, t_s: float, period_s: float) -> Measurement:
        """The cycle's replies (until the reply deadline) as the robot's measurement."""
        return self.measure()

    def measure(self) -> Measurement:
        """The replies until the reply deadline (outside a cycle too: the lifecycle's ramps)."""
        deadline = None
        if self.reply_deadline_s is not None:
            start_s = time.monotonic() if self.cycle_start_ns is None else self.cycle_start_ns() * 1e-9
            deadline = start_s + self.reply_deadline_s
        driver = self.driver
        driver.collect(deadline)
        self.quiet_cycles = 0 if driver.every_bus_heard() else self.quiet_cycles + 1
        q_joints, dq, tau = driver.joint_state()
        self._q[7:] = q_joints
        imu = driver.imu
        # before the first IMU sample the IMU-silent fault is on its way; upright meanwhile
        orientation = imu.orientation_xyzw if imu is not None else IDENTITY_XYZW
        return Measurement(self._q.copy(), dq, tau, orientation, not self.holding)

    @property
    def holding(self) -> bool:
        """Whether some bus has been quiet ``QUIET_CYCLES_HOLD`` cycles running: the robot is
        not answering, and the plan (and what is written) holds."""
        return self.quiet_cycles >= QUIET_CYCLES_HOLD

    def write(self, t_s: float, period_s: float, command: JointCommand) -> None:
        """The step's joint targets, with their rate over ``period_s`` as velocity target
        (the base is the robot's own). While the robot is not answering (the measurement
        said so, and the plan holds) the velocity targets stay those last sent: the servos,
        hearing again, find the command they were holding, not a brake."""
        self._send(command.q_joints_rad, period_s, keep_velocity=self.holding)

    def _send(self, q_cmd_joints: np.ndarray, period_s: float, keep_velocity: bool = False) -> None:
        driver = self.driver
        driver.fill_command_rows(
            q_cmd_joints, self.last_q_cmd, period_s, self.kp_scale, self.kd_scale, keep_velocity
        )
        driver.send_rows()
        self.sent_kp_scale = self.kp_scale
        if self.last_q_cmd is None:
            self.last_q_cmd = driver.command_rows[0].copy()
        else:
            np.copyto(self.last_q_cmd, driver.command_rows[0])

    def hold(self, q_cmd_joints: np.ndarray) -> None:
        """Command a standing target with no velocity (lifecycle ramps)."""
        self.last_q_cmd = np.array(q_cmd_joints)
        self._send(q_cmd_joints, self.dt_s)

    # -- the lifecycle (ros2_control's hardware interface: configure, activate, deactivate);
    # ``between`` runs after each transmission: the wait for the next period in the daemon,
    # the physics step in a simulation

    def cycles(self, duration_s: float) -> int:
        """A lifecycle duration in periods (at least one)."""
        return max(1, int(round(duration_s / self.dt_s)))

    def configure(
        self, params: LifecycleParams, between: Callable[[], None], stop_reason: Callable[[], str | None]
    ) -> None:
        """Until every servo answers: a DISABLE each period (safe whatever state they are
        in), counted by a throwaway driver so the loop's starts from fresh replies.
        ``LifecycleFault`` when ``params.answer_timeout_s`` passes first (naming the silent
        servos) or ``stop_reason()`` says why to stop."""
        driver = self.driver
        probe = RobotDriver(driver.table, {bus.name: bus.bus for bus in driver.buses})
        started = time.monotonic()
        while not probe.all_replied():
            if reason := stop_reason():
                message = f"{reason} while waiting for the servos"
                raise LifecycleFault(Fault(FaultCode.STOPPED_BEFORE_ENABLE, message))
            if time.monotonic() - started > params.answer_timeout_s:
                silent = [
                    f"{a.joint} (bus {a.bus}, id {a.servo_id})"
                    for bus in probe.buses
                    for a, ok in zip(bus.actuators, bus.ever_replied, strict=True)
                    if not ok
                ]
                message = (
                    f"configure: no answer within {params.answer_timeout_s:g} s from {', '.join(silent)}"
                )
                raise LifecycleFault(Fault(FaultCode.CONFIGURE_TIMEOUT, message))
            probe.send_special(DISABLE)
            between()
            probe.collect(None if self.reply_deadline_s is None else time.monotonic() + self.reply_deadline_s)
        driver.send_special(DISABLE)
        between()
        self.measure()

    def activate(self, q_hold: np.ndarray, ramp_cycles: int, between: Callable[[], None]) -> None:
        """ENABLE every servo, then ramp the gains in over ``ramp_cycles`` while holding
        ``q_hold``."""
        self.driver.send_special(ENABLE)
        between()
        self.measure()
        self.driver.expect_enabled(True)
        for k in range(1, ramp_cycles + 1):
            self.kp_scale = self.kd_scale = k / ramp_cycles
            self.hold(q_hold)
            between()
            self.measure()

    def deactivate(self, ramp_cycles: int, between: Callable[[], None], confirm_cycles: int = 25) -> int:
        """The safe stop: stiffness ramped out to pure damping at the last target, then
        DISABLE, sent again each cycle (up to ``confirm_cycles``) to the servos that have not
        yet confirmed it: a reply delayed past one deadline is still a confirmation. Returns
        how many servos confirmed."""
        q_hold = self.last_q_cmd if self.last_q_cmd is not None else self.driver.joint_state()[0]
        # from the stiffness the servos really hold: the last one sent (a fault may be a scale
        # that could not be sent, e.g. not finite, and must not stop the safe stop itself)
        start = self.sent_kp_scale
        self.driver.expect_enabled(False)
        for k in range(1, ramp_cycles + 1):
            self.kp_scale = start * (1.0 - k / ramp_cycles)
            self.kd_scale = 1.0
            self.hold(q_hold)
            between()
            self.measure()
        confirmed = np.zeros(self.driver.n_joints, dtype=bool)
        for _ in range(confirm_cycles + 1):
            self.driver.send_special(DISABLE)  # idempotent: a servo that confirmed stays disabled
            between()
            self.measure()
            confirmed |= self.driver.confirmed_disabled()
            if confirmed.all():
                break
        return int(np.count_nonzero(confirmed))
