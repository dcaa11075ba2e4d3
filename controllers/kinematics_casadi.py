"""Forward kinematics, centre of mass and their Jacobians as CasADi expressions.

The PyPI ``pin`` wheel ships no ``pinocchio.casadi`` (DESIGN §6), so the joint chain is
rebuilt here from the Pinocchio model's joint placements, axes and inertias, then
differentiated by CasADi. Jacobians are taken with respect to the free-flyer *tangent*
``v = [v_lin, omega, qdot]`` (base twist in the base frame, as Pinocchio's
``integrate``), evaluated at the current configuration: a configuration is perturbed as
``p_base + R_base v_lin``, ``R_base (I + [omega]x)``, ``q_j + qdot_j``, which agrees with
``pinocchio.integrate`` to first order. Translational rows are world-frame velocities of
the point and angular rows world-frame angular velocities, i.e. Pinocchio's
``LOCAL_WORLD_ALIGNED`` frame Jacobian and ``jacobianCenterOfMass``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from minihumanoid.controllers.robot_model import RobotModel

Pose = tuple[ca.SX, ca.SX]  # (position 3x1, rotation 3x3)


def skew(w: ca.SX) -> ca.SX:
    """Skew-symmetric matrix [w]x with [w]x v = w x v."""
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]),
        ca.horzcat(w[2], 0, -w[0]),
        ca.horzcat(-w[1], w[0], 0),
    )


def vee(m: ca.SX) -> ca.SX:
    """Inverse of skew for the antisymmetric part of m."""
    return 0.5 * ca.vertcat(m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1])


def quat_xyzw_to_rotation(quat: ca.SX) -> ca.SX:
    """Rotation matrix of a unit quaternion stored (x, y, z, w), Pinocchio's order."""
    x, y, z, w = quat[0], quat[1], quat[2], quat[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def _axis_rotation(axis: np.ndarray, angle: ca.SX) -> ca.SX:
    """Rodrigues' formula for a constant unit axis and a symbolic angle."""
    a = ca.DM(axis)
    c, s = ca.cos(angle), ca.sin(angle)
    return c * ca.DM.eye(3) + s * skew(a) + (1 - c) * (a @ a.T)


def joint_axis(joint: pin.JointModel) -> np.ndarray:
    kind = joint.shortname()
    if kind in ("JointModelRX", "JointModelRY", "JointModelRZ"):
        return np.eye(3)["XYZ".index(kind[-1])]
    if kind == "JointModelRevoluteUnaligned":
        return np.asarray(joint.axis, dtype=float).reshape(3)
    raise NotImplementedError(f"joint type {kind} is not supported by the CasADi kinematics")


def _compose(parent: Pose, placement: pin.SE3) -> Pose:
    p, r = parent
    return p + r @ ca.DM(placement.translation), r @ ca.DM(placement.rotation)


@dataclass(frozen=True)
class SymbolicKinematics:
    """Kinematics of one robot as CasADi SX expressions of ``q`` perturbed by ``dv``.

    ``q`` (nq) is the configuration, ``dv`` (nv) a tangent perturbation. Expressions are
    functions of both; ``jacobian`` differentiates with respect to ``dv`` at ``dv = 0``.
    """

    robot: RobotModel
    q: ca.SX
    dv: ca.SX
    joint_poses: tuple[Pose, ...]  # indexed by Pinocchio joint id (0 = universe)

    def frame_pose(self, name: str) -> Pose:
        model = self.robot.pin_model
        if not model.existFrame(name):
            raise KeyError(f"unknown frame {name!r}")
        frame = model.frames[model.getFrameId(name)]
        return _compose(self.joint_poses[frame.parentJoint], frame.placement)

    def com(self) -> ca.SX:
        model = self.robot.pin_model
        total = ca.SX.zeros(3)
        for joint_id in range(1, model.njoints):
            inertia = model.inertias[joint_id]
            if inertia.mass == 0.0:
                continue
            p, r = self.joint_poses[joint_id]
            total += inertia.mass * (p + r @ ca.DM(inertia.lever))
        return total / self.robot.mass_kg

    def at_zero(self, expr: ca.SX) -> ca.SX:
        """Substitute ``dv = 0``: the expression at the configuration ``q`` itself."""
        return ca.substitute(expr, self.dv, ca.SX.zeros(self.dv.shape))

    def jacobian(self, expr: ca.SX) -> ca.SX:
        """d expr / d dv at dv = 0."""
        return self.at_zero(ca.jacobian(expr, self.dv))

    def angular_jacobian(self, rotation: ca.SX) -> ca.SX:
        """World angular-velocity Jacobian of a rotation matrix: [w_i]x = dR/d dv_i R^T."""
        rot0 = self.at_zero(rotation)
        columns = []
        for i in range(self.dv.shape[0]):
            d_rot = self.at_zero(ca.jacobian(rotation, self.dv[i]))
            columns.append(vee(ca.reshape(d_rot, 3, 3) @ rot0.T))
        return ca.horzcat(*columns)


def build_symbolic_kinematics(robot: RobotModel) -> SymbolicKinematics:
    """Rebuild the joint chain of ``robot`` in CasADi (called once per model)."""
    model = robot.pin_model
    q = ca.SX.sym("q", model.nq)
    dv = ca.SX.sym("dv", model.nv)
    base_rot = quat_xyzw_to_rotation(q[3:7])
    base_pos = q[0:3] + base_rot @ dv[0:3]
    base_rot = base_rot @ (ca.DM.eye(3) + skew(dv[3:6]))
    poses: list[Pose] = [(ca.SX.zeros(3), ca.SX.eye(3))]
    for joint_id in range(1, model.njoints):
        placement = model.jointPlacements[joint_id]
        if joint_id == 1:
            parent_pose: Pose = (base_pos, base_rot)
            poses.append(_compose(parent_pose, placement))
            continue
        joint = model.joints[joint_id]
        angle = q[joint.idx_q] + dv[joint.idx_v]
        p, r = _compose(poses[model.parents[joint_id]], placement)
        poses.append((p, r @ _axis_rotation(joint_axis(joint), angle)))
    return SymbolicKinematics(robot=robot, q=q, dv=dv, joint_poses=tuple(poses))


def kinematics_function(sk: SymbolicKinematics, frames: tuple[str, ...]) -> ca.Function:
    """CasADi function q -> (for each frame: position, rotation, 6xnv Jacobian), COM, COM Jacobian.

    Used to check this module against Pinocchio; the IK builds its own fused function.
    """
    outputs, names = [], []
    for name in frames:
        p, r = sk.frame_pose(name)
        outputs += [sk.at_zero(p), sk.at_zero(r), ca.vertcat(sk.jacobian(p), sk.angular_jacobian(r))]
        names += [f"{name}_pos", f"{name}_rot", f"{name}_jac"]
    com = sk.com()
    outputs += [sk.at_zero(com), sk.jacobian(com)]
    names += ["com", "com_jac"]
    return ca.Function("kinematics", [sk.q], outputs, ["q"], names)
