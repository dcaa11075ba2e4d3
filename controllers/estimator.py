"""State estimate from a measurement (DESIGN §2, first arrow): base pose, the robot's
actual COM p_G, dp_G and sole poses via Pinocchio FK of the measured configuration.

Two kinds of measurement:

* the kinematic simulation measures the whole configuration (base pose included);
* a real robot (or the PyBullet one behind CAN) measures joint encoders and the IMU's
  orientation. The base pose is then reconstructed: roll and pitch from the IMU, yaw and
  position from the sole(s) carrying the robot, which are taken to be flat on the ground
  where the plan put them (``SoleAnchor``). With two loaded soles each gives a base pose;
  they are blended with the plan's load weights, which move continuously, so the
  estimate does not jump when the support changes. The estimate lives in the plan's frame
  (where the IK puts the soles): slip is invisible to it, as to any proprioceptive
  estimator.

The COM velocity is the finite difference over the period, low-pass filtered (first
order, ``com_velocity_cutoff_hz``; ``None``: unfiltered) because encoder quantisation
(~0.4 mrad) differentiated at 250 Hz is ~0.1 m/s of noise at the COM.

The estimate is a plain function of (measurement, previous estimate, anchor); the
Pinocchio ``Data`` it uses is a per-run workspace.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from minihumanoid.controllers.com_zmp import ComState
from minihumanoid.controllers.frozen import quick_init
from minihumanoid.controllers.robot_model import RobotModel


@quick_init
@dataclass(frozen=True)
class Measurement:
    """What the robot reports in one cycle."""

    q: np.ndarray  # configuration, nq (base pose + joints; the base part unused with an IMU)
    dq_joints_rad_s: np.ndarray  # joint velocities
    tau_joints_nm: np.ndarray  # joint torques
    imu_orientation_xyzw: np.ndarray | None = None  # base (pelvis) orientation; None: q has the base
    # False: some bus of the robot has answered nothing for a while (a stall of the bus or
    # of the robot side): the servos are not following the commands, and the plan holds
    answered: bool = True


@dataclass(frozen=True)
class SoleAnchor:
    """Where the plan has the soles on the ground and how much each carries."""

    left_xy_yaw: tuple[float, float, float]
    right_xy_yaw: tuple[float, float, float]
    weights: tuple[float, float]  # (left, right), summing to 1


@quick_init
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

    def __init__(self, robot: RobotModel, com_velocity_cutoff_hz: float | None = None) -> None:
        self.robot = robot
        self.com_velocity_cutoff_hz = com_velocity_cutoff_hz
        self._data = robot.pin_model.createData()
        self._sole_ids = (robot.frame_ids["left_sole"], robot.frame_ids["right_sole"])

    def estimate(
        self,
        measurement: Measurement,
        previous: StateEstimate | None,
        dt_s: float,
        anchor: SoleAnchor | None = None,
    ) -> StateEstimate:
        """Base pose (from the IMU and ``anchor`` when the measurement has an IMU), actual
        COM with its filtered velocity, and sole poses."""
        model, data = self.robot.pin_model, self._data
        q = measurement.q
        with_imu = measurement.imu_orientation_xyzw is not None
        if with_imu:
            if anchor is None:
                raise ValueError("an IMU measurement needs the sole anchor to place the base")
            q = np.array(q, dtype=float)
            q[:7] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # one FK pass in the base frame, placed after
        com = np.array(pin.centerOfMass(model, data, q, False))
        pin.updateFramePlacements(model, data)
        base = pin.SE3.Identity()
        if with_imu:
            base = self._base_from_soles(measurement.imu_orientation_xyzw, anchor)
            com = base.act(com)
            q[:3] = base.translation
            q[3:7] = pin.Quaternion(base.rotation).coeffs()
        if previous is None:
            velocity = np.zeros(3)
        elif dt_s == 0.0:  # a held plan: its time did not move, so nor does the velocity
            velocity = previous.com.velocity_m_s.copy()
        else:
            velocity = (com - previous.com.position_m) / dt_s
        if previous is not None and self.com_velocity_cutoff_hz is not None:
            alpha = 1.0 - math.exp(-2.0 * math.pi * self.com_velocity_cutoff_hz * dt_s)
            velocity = previous.com.velocity_m_s + alpha * (velocity - previous.com.velocity_m_s)
        return StateEstimate(
            q=q,
            dq_joints_rad_s=measurement.dq_joints_rad_s,
            tau_joints_nm=measurement.tau_joints_nm,
            com=ComState(com, velocity),
            left_sole=pose6(base * data.oMf[self._sole_ids[0]]),
            right_sole=pose6(base * data.oMf[self._sole_ids[1]]),
        )

    def _base_from_soles(self, imu_xyzw: np.ndarray, anchor: SoleAnchor) -> pin.SE3:
        """The base placement: IMU roll/pitch, yaw and position such that the loaded soles
        sit where the plan has them (weighted). Reads the soles' placements in the base
        frame from the FK just done."""
        data = self._data
        rotation_imu = pin.Quaternion(np.asarray(imu_xyzw, dtype=float)).normalized().toRotationMatrix()
        yaw_sin = yaw_cos = 0.0
        sole_sum = np.zeros(3)  # sum of weight * where the plan has the sole
        in_base_sum = np.zeros(3)  # sum of weight * the sole's position in the base frame
        for frame_id, (x, y, yaw), weight in zip(
            self._sole_ids, (anchor.left_xy_yaw, anchor.right_xy_yaw), anchor.weights, strict=True
        ):
            if weight == 0.0:  # single support: the swing sole says nothing
                continue
            in_base = data.oMf[frame_id]
            heading = rotation_imu[:2] @ in_base.rotation[:, 0]  # the sole's x axis, levelled by the IMU
            correction = yaw - math.atan2(heading[1], heading[0])
            yaw_sin += weight * math.sin(correction)
            yaw_cos += weight * math.cos(correction)
            sole_sum[0] += weight * x
            sole_sum[1] += weight * y
            in_base_sum += weight * in_base.translation
        correction = math.atan2(yaw_sin, yaw_cos)
        c, s = math.cos(correction), math.sin(correction)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ rotation_imu
        # the weighted mean of the soles' base positions: sum w (sole - R t) = sum w sole - R sum w t
        return pin.SE3(rotation, sole_sum - rotation @ in_base_sum)
