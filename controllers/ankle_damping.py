"""Ankle damping control of the loaded soles (Kajita et al., ZMP-based damping control).

A position-controlled robot walks on stiff ankles: when the contact cannot give the
centre of pressure (CoP) the model asks for, the sole rocks about an edge. Damping control
makes the stance ankles compliant to the *torque* the model's ZMP implies: each ankle's
pitch/roll command is offset by ``delta``, integrated as

    d delta / dt = w (tau_des - tau_meas) / D - delta / T_recover,  |delta| <= limit

with ``tau_meas`` the servo's reported joint torque, ``tau_des`` the torque that holds
the sole against the ground force the model implies (vertical force ``w f_z`` at the
sole's share of the model ZMP, ``w`` the plan's load weight) and ``tau_des - tau_meas``
reduced by lowering the position target (tau = kp (p - theta) + ...). A swing sole
(w = 0) only recovers.

``tau_des = -(J_sole^T W)_ankle``: the ground wrench W on the sole mapped to the ankle
joints through the estimated configuration's Jacobian (the foot's own weight neglected).
The force is vertical at the sole's CoP, so only the ankle joints' own world Jacobian
columns are needed, not the sole's frame Jacobian (``desired_ankle_torques``). Pure given
the Pinocchio ``Data`` workspace.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from minihumanoid.controllers.params import AnkleDampingParams
from minihumanoid.controllers.robot_model import RobotModel

ANKLE_JOINTS = ("left_ankle_pitch", "left_ankle_roll", "right_ankle_pitch", "right_ankle_roll")


def ankle_joint_indices(robot: RobotModel) -> np.ndarray:
    """Indices of ``ANKLE_JOINTS`` in the robot's joint vector."""
    return np.array([robot.joint_index(name) for name in ANKLE_JOINTS])


def desired_sole_cops(
    soles_xy: tuple[np.ndarray, np.ndarray],
    yaws: tuple[float, float],
    weights: tuple[float, float],
    zmp_xy: np.ndarray,
    sole_size: tuple[float, float],
    margin: float,
) -> list[np.ndarray]:
    """Each sole's CoP: its centre shifted by the ZMP's offset from the load-weighted centre
    (so the weighted CoPs sum to the ZMP), kept inside the sole."""
    # in Python floats: numpy's per-call cost on 2-vectors is many times the arithmetic
    w_left, w_right = float(weights[0]), float(weights[1])
    (lx, ly), (rx, ry) = (float(v) for v in soles_xy[0][:2]), (float(v) for v in soles_xy[1][:2])
    shift_x = float(zmp_xy[0]) - (w_left * lx + w_right * rx)
    shift_y = float(zmp_xy[1]) - (w_left * ly + w_right * ry)
    half_x, half_y = 0.5 * margin * float(sole_size[0]), 0.5 * margin * float(sole_size[1])
    out = []
    for (x, y), yaw in zip(((lx, ly), (rx, ry)), yaws, strict=True):
        c, s = math.cos(yaw), math.sin(yaw)
        local_x = min(max(c * shift_x + s * shift_y, -half_x), half_x)
        local_y = min(max(-s * shift_x + c * shift_y, -half_y), half_y)
        out.append(np.array([x + c * local_x - s * local_y, y + s * local_x + c * local_y]))
    return out


def desired_ankle_torques(
    robot: RobotModel,
    data: pin.Data,
    q: np.ndarray,
    cops: list[np.ndarray],
    forces_n: tuple[float, float],
    ankle_indices: np.ndarray,
) -> np.ndarray:
    """tau_des of the four ankle joints (left pitch, roll, right pitch, roll);
    ``ankle_indices``: theirs in the joint vector (``ankle_joint_indices``).

    The ground's force on a sole is vertical, f_z at the sole's CoP c. A joint's
    generalised force from it is its world Jacobian column (linear part v, angular part
    w, at the world origin) against that wrench: v_z f_z + w . (c x f) =
    f_z (v_z + w_x c_y - w_y c_x) — the same as -(J_sole^T W) of the module docstring,
    without forming the sole's Jacobian."""
    pin.computeJointJacobians(robot.pin_model, data, q)
    jacobian = data.J
    tau = np.zeros(4)
    for side, (cop, fz) in enumerate(zip(cops, forces_n, strict=True)):
        if fz <= 0.0:
            continue
        cx, cy = float(cop[0]), float(cop[1])
        for k in (2 * side, 2 * side + 1):
            v_z, w_x, w_y = jacobian[2:5, 6 + ankle_indices[k]]
            tau[k] = -fz * (v_z + w_x * cy - w_y * cx)
    return tau


def damping_step(
    params: AnkleDampingParams,
    offsets: np.ndarray,
    tau_des: np.ndarray,
    tau_meas: np.ndarray,
    weights: tuple[float, float],
    dt_s: float,
) -> np.ndarray:
    """One step of the damping law, bounded."""
    w = np.array([weights[0], weights[0], weights[1], weights[1]])
    scale = np.array([params.gain_scale_pitch, params.gain_scale_roll] * 2)
    rate = w * scale * (tau_des - tau_meas) / params.damping_nm_s_rad - offsets / params.recovery_s
    offsets = offsets + rate * dt_s
    np.minimum(offsets, params.limit_rad, out=offsets)  # (np.clip costs several times as much)
    return np.maximum(offsets, -params.limit_rad, out=offsets)
