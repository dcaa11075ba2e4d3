"""Safety filter between the IK and the servos (DESIGN §2): nothing non-finite, nothing
outside the joint limits, nothing faster than the joint velocity limits; and the checks
that end a walk: the model running away, the robot fallen (``FallPolicy``, one rule for
the daemon, the lockstep and the simulated robot)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from minihumanoid.controllers.frozen import quick_init
from minihumanoid.controllers.robot_model import RobotModel


@quick_init
@dataclass(frozen=True)
class SafetyResult:
    q_cmd: np.ndarray  # joint targets to send (rad)
    clamped: bool  # a limit or rate limit changed the reference
    rejected: bool  # the reference was not finite: the previous command is held


def safety_filter(
    robot: RobotModel, q_ref_joints: np.ndarray, q_prev_cmd: np.ndarray, dt_s: float
) -> SafetyResult:
    """Joint targets from the IK's joints: limits, rate limits, NaN never passes."""
    if not np.isfinite(q_ref_joints).all():
        return SafetyResult(q_prev_cmd.copy(), clamped=False, rejected=True)
    step = robot.velocity_limit_rad_s * dt_s
    # clip to the rate window, then to the limits (np.minimum/maximum: np.clip costs 3x as much)
    q_cmd = np.maximum(q_ref_joints, q_prev_cmd - step)
    np.minimum(q_cmd, q_prev_cmd + step, out=q_cmd)
    np.maximum(q_cmd, robot.q_lower_rad, out=q_cmd)
    np.minimum(q_cmd, robot.q_upper_rad, out=q_cmd)
    return SafetyResult(q_cmd, clamped=bool((q_cmd != q_ref_joints).any()), rejected=False)


# The model may lead the robot by a few centimetres (VLF: ~2 mm per 6 mm of shortfall);
# beyond this the model has run away from the robot and the walk is no longer controlled.
MODEL_DIVERGENCE_LIMIT_M = 0.25


def model_divergence(model_position_m: np.ndarray, gap_m: float) -> str | None:
    """A fault message when the COM-ZMP model has run away from the robot, else None.
    ``gap_m``: |ref p_G - p_G|, the model's distance from the robot's COM (the compiled
    cycle computes it with the step)."""
    if not all(map(math.isfinite, model_position_m.tolist())):
        return "COM-ZMP model state is not finite"
    if gap_m > MODEL_DIVERGENCE_LIMIT_M:
        return f"COM-ZMP model diverged: |ref p_G - p_G| = {gap_m:.3f} m > {MODEL_DIVERGENCE_LIMIT_M} m"
    return None


def tilt_rad(quat_xyzw: np.ndarray) -> float:
    """Angle between a body's z axis and the vertical, from its orientation (x, y, z, w):
    what a fall check compares with its limit."""
    x, y = float(quat_xyzw[0]), float(quat_xyzw[1])
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))


FALL_TILT_RAD = 0.5  # torso tilt beyond which the robot has fallen (safety.fall_tilt_rad)
FALL_PELVIS_MIN_M = 0.2  # pelvis below this has fallen (known where the ground truth is: a simulation)


@dataclass(frozen=True)
class FallPolicy:
    """When the robot has fallen: its torso tilted past ``tilt_rad`` (what the daemon sees
    through the IMU), or, where the pelvis height is known (a simulation's ground truth),
    the pelvis below ``pelvis_min_m`` (a robot that sinks upright)."""

    tilt_rad: float = FALL_TILT_RAD
    pelvis_min_m: float = FALL_PELVIS_MIN_M

    def fallen(self, orientation_xyzw: np.ndarray, pelvis_z_m: float | None = None) -> str | None:
        """The fault message when fallen, else None."""
        tilt = tilt_rad(orientation_xyzw)
        if pelvis_z_m is None:
            return f"fall: torso tilt {tilt:.2f} rad" if tilt > self.tilt_rad else None
        if tilt > self.tilt_rad or pelvis_z_m < self.pelvis_min_m:
            return f"fall: torso tilt {tilt:.2f} rad, pelvis {pelvis_z_m:.3f} m high"
        return None
