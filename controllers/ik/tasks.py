"""IK task definitions: what a task measures, how many residual rows and target numbers.

A task is a frozen description (frame, level, weight); it turns into CasADi residual
expressions once, when the IK problem is built. Targets are plain numbers fed in every
tick through the solver's target buffer, in the layout ``target_size`` gives.

Residuals (zero when the task is met):

* position: ``p_frame - p_target`` (m, world frame);
* orientation: ``vee(R_e - R_e^T) / 2`` with ``R_e = R_frame R_target^T`` — the world-frame
  rotation axis times ``sin(angle)``; smooth everywhere and equal to the angle for small
  errors (it also vanishes at exactly 180 degrees, which feet and torso never reach);
* COM: ``p_G - p_G_target`` (m);
* posture: ``q_j - q_j_target`` (rad) for the listed joints (or only its negative or
  positive part: a one-sided posture).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from minihumanoid.controllers.kinematics_casadi import SymbolicKinematics, vee


@dataclass(frozen=True)
class Task:
    """Base class. ``level`` 0 is met exactly when feasible; ``weight`` scales the rows."""

    name: str
    level: int = 0
    weight: float = 1.0

    def __post_init__(self) -> None:
        if self.level < 0:
            raise ValueError(f"task {self.name!r}: level must be >= 0, got {self.level}")
        if not self.weight > 0.0:
            raise ValueError(f"task {self.name!r}: weight must be > 0, got {self.weight}")

    @property
    def dim(self) -> int:
        raise NotImplementedError

    @property
    def target_size(self) -> int:
        raise NotImplementedError

    def residual(self, sk: SymbolicKinematics, target: ca.SX) -> ca.SX:
        raise NotImplementedError


def _orientation_residual(rotation: ca.SX, target: ca.SX) -> ca.SX:
    r_target = ca.reshape(target, 3, 3)
    r_err = rotation @ r_target.T
    return vee(r_err)  # vee takes the antisymmetric part: (R_e - R_e^T) / 2


@dataclass(frozen=True)
class FramePositionTask(Task):
    """Position of a frame origin; target: [x, y, z] in the world frame."""

    frame: str = ""

    dim = 3  # type: ignore[assignment]
    target_size = 3  # type: ignore[assignment]

    def residual(self, sk: SymbolicKinematics, target: ca.SX) -> ca.SX:
        position, _ = sk.frame_pose(self.frame)
        return position - target


@dataclass(frozen=True)
class FrameOrientationTask(Task):
    """Orientation of a frame; target: its 3x3 rotation matrix, column-major (9 numbers)."""

    frame: str = ""

    dim = 3  # type: ignore[assignment]
    target_size = 9  # type: ignore[assignment]

    def residual(self, sk: SymbolicKinematics, target: ca.SX) -> ca.SX:
        _, rotation = sk.frame_pose(self.frame)
        return _orientation_residual(rotation, target)


@dataclass(frozen=True)
class FramePoseTask(Task):
    """Position and orientation of a frame; target: [x, y, z] then the rotation (12 numbers).

    ``orientation_weight`` scales the three orientation rows relative to the position
    rows (m versus rad).
    """

    frame: str = ""
    orientation_weight: float = 1.0

    dim = 6  # type: ignore[assignment]
    target_size = 12  # type: ignore[assignment]

    def residual(self, sk: SymbolicKinematics, target: ca.SX) -> ca.SX:
        position, rotation = sk.frame_pose(self.frame)
        return ca.vertcat(position - target[0:3], _orientation_residual(rotation, target[3:12]))


@dataclass(frozen=True)
class ComTask(Task):
    """Centre of mass position; target: [x, y, z] in the world frame."""

    dim = 3  # type: ignore[assignment]
    target_size = 3  # type: ignore[assignment]

    def residual(self, sk: SymbolicKinematics, target: ca.SX) -> ca.SX:
        return sk.com() - target


POSTURE_SIDES = ("both", "below", "above")


@dataclass(frozen=True)
class PostureTask(Task):
    """Joint angles of ``joints`` (all actuated joints when empty); target: their angles.

    ``side``: ``both`` asks for the angles; ``below`` only penalises angles below the
    target (residual ``min(q - target, 0)``: "at least this much"), ``above`` only angles
    above it. A one-sided posture is a soft joint bound: it gives way to higher levels.
    """

    joints: tuple[str, ...] = ()
    side: str = "both"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.side not in POSTURE_SIDES:
            raise ValueError(
                f"task {self.name!r}: side must be one of {', '.join(POSTURE_SIDES)}, got {self.side!r}"
            )

    @property
    def dim(self) -> int:  # type: ignore[override]
        return len(self.joints)

    @property
    def target_size(self) -> int:  # type: ignore[override]
        return len(self.joints)

    def residual(self, sk: SymbolicKinematics, target: ca.SX) -> ca.SX:
        index = [7 + sk.robot.joint_index(j) for j in self.joints]
        joint_rows = [sk.q[i] + sk.dv[i - 1] for i in index]
        error = ca.vertcat(*joint_rows) - target
        if self.side == "below":
            return ca.fmin(error, 0.0)
        if self.side == "above":
            return ca.fmax(error, 0.0)
        return error


def row_weights(task: Task) -> list[float]:
    """Relative weight of each residual row of a task (before level scaling)."""
    if isinstance(task, FramePoseTask):
        return [task.weight] * 3 + [task.weight * task.orientation_weight] * 3
    return [task.weight] * task.dim
