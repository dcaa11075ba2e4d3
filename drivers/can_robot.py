"""The robot behind its CAN buses as the control cycle sees it (``RobotIO``): ``read``
collects the servo replies and the IMU against a deadline, ``write`` sends one MIT-mode
command per joint. Also the servo lifecycle around a walk: enable with the gains ramped
in, and the safe stop — gains ramped out to pure damping, then disable.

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
from minihumanoid.drivers.mit_protocol import DISABLE, ENABLE
from minihumanoid.drivers.robot_driver import RobotDriver

IDENTITY_XYZW = np.array([0.0, 0.0, 0.0, 1.0])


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

    def read(self, t_s: float, period_s: float) -> Measurement:
        """The cycle's replies (until the reply deadline) as the robot's measurement."""
        return self.measure()

    def measure(self) -> Measurement:
        """The replies until the reply deadline (outside a cycle too: the lifecycle's ramps)."""
        deadline = None
        if self.reply_deadline_s is not None:
            start_s = time.monotonic() if self.cycle_start_ns is None else self.cycle_start_ns() * 1e-9
            deadline = start_s + self.reply_deadline_s
        self.driver.collect(deadline)
        q_joints, dq, tau = self.driver.joint_state()
        self._q[7:] = q_joints
        imu = self.driver.imu
        # before the first IMU sample the IMU-silent fault is on its way; upright meanwhile
        orientation = imu.orientation_xyzw if imu is not None else IDENTITY_XYZW
        return Measurement(self._q.copy(), dq, tau, orientation)

    def write(self, t_s: float, period_s: float, command: JointCommand) -> None:
        """The step's joint targets, with their rate over ``period_s`` as velocity target
        (the base is the robot's own)."""
        self._send(command.q_joints_rad, period_s)

    def _send(self, q_cmd_joints: np.ndarray, period_s: float) -> None:
        driver = self.driver
        q, dq, kp, kd, tau_ff = driver.command_rows  # filled in place: nothing allocated
        np.copyto(q, q_cmd_joints)
        if self.last_q_cmd is None:
            dq.fill(0.0)
        else:
            np.subtract(q, self.last_q_cmd, out=dq)
            dq /= period_s
        np.multiply(driver.kp, self.kp_scale, out=kp)
        np.multiply(driver.kd, self.kd_scale, out=kd)
        tau_ff.fill(0.0)
        driver.send_rows()
        self.sent_kp_scale = self.kp_scale
        if self.last_q_cmd is None:
            self.last_q_cmd = q.copy()
        else:
            np.copyto(self.last_q_cmd, q)

    def hold(self, q_cmd_joints: np.ndarray) -> None:
        """Command a standing target with no velocity (lifecycle ramps)."""
        self.last_q_cmd = np.array(q_cmd_joints)
        self._send(q_cmd_joints, self.dt_s)


def enable_servos(io: CanRobot, q_hold: np.ndarray, ramp_cycles: int, between: Callable[[], None]) -> None:
    """ENABLE every servo, then ramp the gains in over ``ramp_cycles`` while holding
    ``q_hold``. ``between`` runs after each transmission (the simulation's step, or the
    wait for the next period)."""
    io.driver.send_special(ENABLE)
    between()
    io.measure()
    io.driver.expect_enabled(True)
    for k in range(1, ramp_cycles + 1):
        io.kp_scale = io.kd_scale = k / ramp_cycles
        io.hold(q_hold)
        between()
        io.measure()


def damp_and_disable(
    io: CanRobot, ramp_cycles: int, between: Callable[[], None], confirm_cycles: int = 25
) -> int:
    """The safe stop: stiffness ramped out to pure damping at the last target, then DISABLE,
    sent again each cycle (up to ``confirm_cycles``) to the servos that have not yet
    confirmed it: a reply delayed past one deadline is still a confirmation. Returns how
    many servos confirmed."""
    q_hold = io.last_q_cmd if io.last_q_cmd is not None else io.driver.joint_state()[0]
    # from the stiffness the servos really hold: the last one sent (a fault may be a scale
    # that could not be sent, e.g. not finite, and must not stop the safe stop itself)
    start = io.sent_kp_scale
    io.driver.expect_enabled(False)
    for k in range(1, ramp_cycles + 1):
        io.kp_scale = start * (1.0 - k / ramp_cycles)
        io.kd_scale = 1.0
        io.hold(q_hold)
        between()
        io.measure()
    confirmed = np.zeros(io.driver.n_joints, dtype=bool)
    for _ in range(confirm_cycles + 1):
        io.driver.send_special(DISABLE)  # idempotent: a servo that confirmed stays disabled
        between()
        io.measure()
        confirmed |= io.driver.confirmed_disabled()
        if confirmed.all():
            break
    return int(np.count_nonzero(confirmed))
