"""Kinematic simulation (paper IV.A, DESIGN §8): no physics. The robot *is* the joint
command clamped to the joint limits; its base is where the IK put it (the IK and the robot
together are the saturation of the paper's Fig. 1 and eq. 12). Deterministic and much
faster than real time."""

from __future__ import annotations

import numpy as np

from minihumanoid.controllers.controller import JointCommand
from minihumanoid.controllers.estimator import Measurement
from minihumanoid.controllers.robot_model import RobotModel


class KinematicRobot:
    """A robot that takes every joint command exactly (within limits): nothing to enable,
    to advance or to stop, and it never faults or falls."""

    def __init__(self, robot: RobotModel, q0: np.ndarray) -> None:
        self.robot = robot
        self._q = np.array(q0, dtype=float)
        self._dq = np.zeros(robot.n_joints)

    def read(self, t_s: float, period_s: float) -> Measurement:
        return Measurement(
            q=self._q.copy(), dq_joints_rad_s=self._dq.copy(), tau_joints_nm=np.zeros(self.robot.n_joints)
        )

    def write(self, t_s: float, period_s: float, command: JointCommand) -> None:
        """Apply joint targets; the base pose (7) is the IK's (nothing else moves it here)."""
        # minimum(maximum()) is np.clip's result (NaN stays NaN) at a third of its call cost
        joints = np.minimum(np.maximum(command.q_joints_rad, self.robot.q_lower_rad), self.robot.q_upper_rad)
        self._dq = (joints - self._q[7:]) / period_s
        self._q[:7] = command.base_q
        self._q[7:] = joints

    def activate(self) -> None:
        """Nothing to enable (says nothing)."""

    def advance(self) -> None:
        """Nothing moves between a write and the next read."""

    def fault(self) -> None:
        """A kinematic robot does not fault."""

    def deactivate(self) -> None:
        """Nothing to stop (says nothing)."""

    def close(self) -> None:
        """Nothing to release."""
