"""State estimate from a measurement (DESIGN §2, first arrow): the robot's actual COM
p_G, dp_G and sole poses via Pinocchio FK of the measured configuration.

In the kinematic simulation the measurement is the full configuration (base pose
included). The estimate is a plain function of (measurement, previous estimate); the
Pinocchio ``Data`` it uses is a per-run workspace.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from minihumanoid.controllers.com_zmp import ComState
from minihumanoid.controllers.robot_model import RobotModel


@dataclass(frozen=True)
class Measurement:
    """What the robot reports in one cycle."""

    q: np.ndarray  # configuration, nq (base pose + joints)
    dq_joints_rad_s: np.ndarray  # joint velocities
    tau_joints_nm: np.ndarray  # joint torques


@dataclass(frozen=True)
class StateEstimate:
    q: np.ndarray
    dq_joints_rad_s: np.ndarray
    tau_joints_nm: np.ndarray
    com: ComState  # the robot's actual COM
    left_sole: np.ndarray  # [x, y, z, roll, pitch, yaw]
    right_sole: np.ndarray


def pose6(placement: pin.SE3) -> np.ndarray:
    """[x, y, z, roll, pitch, yaw] of a placement."""
    return np.concatenate([placement.translation, pin.rpy.matrixToRpy(placement.rotation)])


class Estimator:
    """FK workspace for the estimate (one per run)."""

    def __init__(self, robot: RobotModel) -> None:
        self.robot = robot
        self._data = robot.pin_model.createData()

    def estimate(
        self, measurement: Measurement, previous: StateEstimate | None, dt_s: float
    ) -> StateEstimate:
        """Actual COM (velocity by finite difference over the period) and sole poses."""
        model, data = self.robot.pin_model, self._data
        com = np.array(pin.centerOfMass(model, data, measurement.q, False))
        pin.updateFramePlacements(model, data)
        velocity = np.zeros(3) if previous is None else (com - previous.com.position_m) / dt_s
        return StateEstimate(
            q=measurement.q,
            dq_joints_rad_s=measurement.dq_joints_rad_s,
            tau_joints_nm=measurement.tau_joints_nm,
            com=ComState(com, velocity),
            left_sole=pose6(data.oMf[self.robot.frame_ids["left_sole"]]),
            right_sole=pose6(data.oMf[self.robot.frame_ids["right_sole"]]),
        )
