"""The per-cycle math around the IK, compiled (DESIGN §2, §6): one call before the IK,
one after it, through preallocated buffers.

Before the IK, ``estimate_and_model`` computes, from the measurement and the plan:

* the state estimate — forward kinematics of the measured joints in the base frame
  (COM and sole placements), the base placed by the IMU's roll and pitch and by the
  loaded soles where the plan has them (``controllers/estimator.py`` explains the
  method), the COM velocity as a low-passed finite difference;
* the COM-ZMP model's step: the feedback (7)-(9) on the robot's actual COM (predicted by
  the latency compensation), the ZMP projected onto the support region (10), the
  vertical force kept non-negative (11), the model's dynamics (1)-(4) with the VLF
  coupling (13)(14) (or the reset of the previous work), integrated semi-implicitly;
* the model's distance from the robot (the divergence check's input);
* the ankle damping law's next offsets (``controllers/ankle_damping.py``).

After the IK, ``command`` adds the ankle offsets to the IK's joints and applies the
safety filter (limits, rate limits; a non-finite reference holds the last command).

Each is one CasADi function of one flat input vector to one flat output vector, generated
to C, compiled once and cached (``controllers/ik/codegen.py``); ``Layout`` names the
slices. The robot's constants (the kinematic chain, mass, sole size, joint limits) are
baked in; everything a run may change (gains, couplings, the period) is an input. The
numpy implementations the tests compare this against, cycle by cycle on real walks, are
``Estimator``, ``com_zmp_step``, ``ankle_damping``'s functions and ``safety_filter``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from minihumanoid.controllers.ankle_damping import AnkleDampingParams, ankle_joint_indices
from minihumanoid.controllers.com_zmp import GRAVITY_M_S2
from minihumanoid.controllers.ik.codegen import FunctionBuffers, function_factories, load_library
from minihumanoid.controllers.kinematics_casadi import (
    build_symbolic_kinematics,
    joint_axis,
    quat_xyzw_to_rotation,
)
from minihumanoid.controllers.robot_model import SOLE_FRAMES, RobotModel

POLYGON_VERTICES = 8  # the support region's vertices, padded (a hull of two rectangles has <= 8)
CONTAINS_TOLERANCE = 1e-9  # support.contains's
MIN_MODEL_HEIGHT_M = 1e-3  # the model never reaches the ground (com_zmp.model_acceleration)


class Layout:
    """Named slices of one flat vector."""

    def __init__(self, fields: list[tuple[str, int]]) -> None:
        self.slices: dict[str, slice] = {}
        start = 0
        for name, size in fields:
            self.slices[name] = slice(start, start + size)
            start += size
        self.size = start

    def split(self, vector: ca.SX) -> dict[str, ca.SX]:
        return {name: vector[s] for name, s in self.slices.items()}

    def join(self, parts: dict[str, ca.SX]) -> ca.SX:
        missing = set(self.slices) ^ set(parts)
        if missing:
            raise KeyError(f"layout and parts differ in {sorted(missing)}")
        return ca.vertcat(*(ca.reshape(parts[name], -1, 1) for name in self.slices))


def estimate_inputs(robot: RobotModel) -> Layout:
    n = robot.n_joints
    return Layout(
        [
            ("q", robot.nq),  # measured configuration (its base is used without an IMU)
            ("imu_xyzw", 4),
            # the cycle's numbers from Python floats, side by side (CYCLE_SCALARS: one write)
            ("use_imu", 1),
            ("anchor_left", 3),  # (x, y, yaw) where the plan has the soles
            ("anchor_right", 3),
            ("weights", 2),  # the plan's load weights (left, right)
            ("has_prev", 1),
            ("alpha", 1),  # the COM velocity's smoothing factor this period
            ("dt", 1),  # how far the plan advances: the period, or 0 (it holds)
            ("zeta", 1),  # the plan's pendulum
            ("ankle_soles", 6),  # the plan's soles this cycle: lx, ly, lyaw, rx, ry, ryaw
            ("prev_com", 3),
            ("prev_com_velocity", 3),
            ("filter", 1),  # low-pass the COM velocity
            ("model_p", 3),  # ref p_G, ref dp_G
            ("model_v", 3),
            ("desired_p", 3),  # d p_G, d dp_G, (d_x, d_y)
            ("desired_v", 3),
            ("desired_zmp", 2),
            ("polygon", 2 * POLYGON_VERTICES),  # S, counter-clockwise, x0 y0 x1 y1 ... padded
            ("poles", 2),
            ("w_z", 1),
            ("stiffness", 3),  # K
            ("damping", 3),  # C
            ("vlf_z_above", 1),  # the vertical u_t's factor while the model is above the robot
            ("latency", 1),  # tau of the latency compensation
            ("vlf", 1),  # coupling: vlf (1) or not
            ("reset", 1),  # coupling: reset (1) or not
            ("zmp_from_plan", 1),  # ankle damping's ZMP: the plan's (1) or the model's (0)
            ("ankle_gains", 6),  # D, T_recover, limit, cop margin, pitch scale, roll scale
            ("ankle_offsets", 4),
            ("tau", n),  # measured joint torques
        ]
    )


# the estimate's inputs a cycle writes from Python floats: side by side in the layout, so
# that one assignment of a tuple writes them (a dozen small numpy writes cost ~3 us)
CYCLE_SCALARS = (
    "use_imu", "anchor_left", "anchor_right", "weights", "has_prev", "alpha", "dt", "zeta", "ankle_soles",
)  # fmt: skip


def contiguous(layout: Layout, names: tuple[str, ...]) -> slice:
    """The one slice the fields ``names`` take, in that order, side by side."""
    slices = [layout.slices[name] for name in names]
    for before, after in zip(slices[:-1], slices[1:], strict=True):
        if before.stop != after.start:
            raise ValueError(f"layout: {names} are not side by side in that order")
    return slice(slices[0].start, slices[-1].stop)


def estimate_outputs(robot: RobotModel) -> Layout:
    return Layout(
        [
            ("q", robot.nq),
            ("com", 3),
            ("com_velocity", 3),
            ("left_sole", 6),
            ("right_sole", 6),
            ("model_p", 3),
            ("model_v", 3),
            ("zmp_cmd", 2),
            ("zmp_ref", 2),
            ("fz_cmd", 1),
            ("fz_ref", 1),
            ("vlf_accel", 3),
            ("acceleration", 3),
            ("gap", 1),  # |ref p_G - p_G| after the step
            ("ankle_offsets", 4),
        ]
    )


def command_inputs(robot: RobotModel) -> Layout:
    """The IK's configuration (its base, then its joints: one write of the whole), the
    ankle offsets, the last command, the period."""
    n = robot.n_joints
    return Layout([("base", robot.nq - n), ("q_ref", n), ("ankle_offsets", 4), ("q_prev", n), ("dt", 1)])


def command_outputs(robot: RobotModel) -> Layout:
    """The reference (the IK's base, passed through, then the joints with the offsets: the
    record's ``q_ref`` in one copy), the safety filter's command and its two flags."""
    n = robot.n_joints
    return Layout([("base", robot.nq - n), ("q_ref", n), ("q_cmd", n), ("clamped", 1), ("rejected", 1)])


COMMAND_IK = ("base", "q_ref")  # side by side: the IK's whole configuration in, the reference out


def ankle_gain_inputs(params: AnkleDampingParams) -> tuple[float, ...]:
    """The ``ankle_gains`` input of a damping law's parameters, in the layout's order."""
    return (
        params.damping_nm_s_rad,
        params.recovery_s,
        params.limit_rad,
        params.cop_margin,
        params.gain_scale_pitch,
        params.gain_scale_roll,
    )


# ---- the expressions ------------------------------------------------------------------


def rotation_to_rpy(r: ca.SX) -> ca.SX:
    """[roll, pitch, yaw] of a rotation matrix, as ``pinocchio.rpy.matrixToRpy`` away from
    gimbal lock; within 1 mrad of pitch +-90 deg (where roll and yaw are not unique) the
    roll is taken as 0 and the yaw carries the rest."""
    m = ca.sqrt(r[2, 1] * r[2, 1] + r[2, 2] * r[2, 2])
    pitch = ca.atan2(-r[2, 0], m)
    singular = ca.fabs(ca.fabs(pitch) - math.pi / 2) < 1e-3
    roll = ca.if_else(singular, 0.0, ca.atan2(r[2, 1], r[2, 2]))
    yaw = ca.if_else(singular, -ca.atan2(r[0, 1], r[1, 1]), ca.atan2(r[1, 0], r[0, 0]))
    return ca.vertcat(roll, pitch, yaw)


def rotation_to_quat_xyzw(m: ca.SX) -> ca.SX:
    """The unit quaternion (x, y, z, w) of a rotation matrix, as Eigen's (and so
    ``pinocchio.Quaternion(R).coeffs()``): Shepperd's method, the branch by the trace or
    the largest diagonal entry."""

    def major(i: int) -> list[ca.SX]:
        j, k = (i + 1) % 3, (i + 2) % 3
        t = ca.sqrt(ca.fmax(m[i, i] - m[j, j] - m[k, k] + 1.0, 0.0))
        q = [None, None, None]
        q[i] = 0.5 * t
        s = 0.5 / t
        q[j] = (m[j, i] + m[i, j]) * s
        q[k] = (m[k, i] + m[i, k]) * s
        return [*q, (m[k, j] - m[j, k]) * s]

    trace = m[0, 0] + m[1, 1] + m[2, 2]
    t = ca.sqrt(ca.fmax(trace + 1.0, 0.0))
    s = 0.5 / t
    by_trace = [(m[2, 1] - m[1, 2]) * s, (m[0, 2] - m[2, 0]) * s, (m[1, 0] - m[0, 1]) * s, 0.5 * t]
    i_is_1 = m[1, 1] > m[0, 0]
    i_is_2 = m[2, 2] > ca.if_else(i_is_1, m[1, 1], m[0, 0])
    out = []
    for c in range(4):
        by_diagonal = ca.if_else(i_is_2, major(2)[c], ca.if_else(i_is_1, major(1)[c], major(0)[c]))
        out.append(ca.if_else(trace > 0.0, by_trace[c], by_diagonal))
    return ca.vertcat(*out)


def yaw_rotation(angle: ca.SX) -> ca.SX:
    c, s = ca.cos(angle), ca.sin(angle)
    return ca.vertcat(ca.horzcat(c, -s, 0.0), ca.horzcat(s, c, 0.0), ca.horzcat(0.0, 0.0, 1.0))


def nearest_point(polygon: ca.SX, px: ca.SX, py: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Eq. (10): the point of the convex counter-clockwise polygon (x0 y0 x1 y1 ..., padded
    by repeating its first vertex) nearest to (px, py): itself when inside, else the nearest
    of the edges' nearest points, the first one on a tie (as ``support.nearest_point``)."""
    n = POLYGON_VERTICES
    edges = [
        (polygon[2 * i], polygon[2 * i + 1], polygon[2 * ((i + 1) % n)], polygon[2 * ((i + 1) % n) + 1])
        for i in range(n)
    ]
    inside = 1
    for ax, ay, bx, by in edges:
        inside = ca.logic_and(inside, (bx - ax) * (py - ay) - (by - ay) * (px - ax) >= -CONTAINS_TOLERANCE)
    best_x, best_y, best_d2 = px, py, ca.inf
    for ax, ay, bx, by in edges:
        abx, aby = bx - ax, by - ay
        t = ((px - ax) * abx + (py - ay) * aby) / ca.fmax(abx * abx + aby * aby, 1e-300)
        t = ca.fmin(ca.fmax(t, 0.0), 1.0)
        cx, cy = ax + t * abx, ay + t * aby
        d2 = (px - cx) * (px - cx) + (py - cy) * (py - cy)
        closer = d2 < best_d2
        best_x, best_y = ca.if_else(closer, cx, best_x), ca.if_else(closer, cy, best_y)
        best_d2 = ca.if_else(closer, d2, best_d2)
    return ca.if_else(inside, px, best_x), ca.if_else(inside, py, best_y)


@dataclass(frozen=True)
class _BaseFrameKinematics:
    """COM, sole placements and ankle axes/positions as functions of the joints alone, the
    base at the origin."""

    q_joints: ca.SX
    com: ca.SX
    soles: tuple[tuple[ca.SX, ca.SX], tuple[ca.SX, ca.SX]]
    ankle_axes: tuple[tuple[ca.SX, ca.SX], ...]  # (position, axis) of each ankle joint


def _base_frame_kinematics(robot: RobotModel) -> _BaseFrameKinematics:
    sk = build_symbolic_kinematics(robot)
    model = robot.pin_model
    q_joints = ca.SX.sym("q_joints", robot.n_joints)
    q_base = ca.vertcat(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, q_joints)

    def at(expr: ca.SX) -> ca.SX:
        expr = ca.substitute(expr, sk.dv, ca.SX.zeros(sk.dv.shape))
        return ca.substitute(expr, sk.q, q_base)

    soles = tuple((at(p), at(r)) for p, r in (sk.frame_pose(name) for name in SOLE_FRAMES))
    axes = []
    for index in ankle_joint_indices(robot):
        joint_id = model.getJointId(robot.joint_names[int(index)])
        p, r = sk.joint_poses[joint_id]
        axes.append((at(p), at(r) @ ca.DM(joint_axis(model.joints[joint_id]))))
    return _BaseFrameKinematics(q_joints, at(sk.com()), soles, tuple(axes))  # type: ignore[arg-type]


def _estimate(kin: _BaseFrameKinematics, u: dict[str, ca.SX]) -> dict[str, ca.SX]:
    """The state estimate (controllers/estimator.py, in the same order of operations)."""
    q_joints = u["q"][7:]
    subs = lambda expr: ca.substitute(expr, kin.q_joints, q_joints)  # noqa: E731
    com_b = subs(kin.com)
    soles_b = [(subs(p), subs(r)) for p, r in kin.soles]
    # with the IMU: roll and pitch from it, yaw and position from the loaded soles
    imu = u["imu_xyzw"] / ca.norm_2(u["imu_xyzw"])
    r_imu = quat_xyzw_to_rotation(imu)
    yaw_sin = yaw_cos = 0.0
    sole_sum = ca.SX.zeros(2)
    in_base_sum = ca.SX.zeros(3)
    for (p_b, r_b), anchor, weight in zip(
        soles_b, (u["anchor_left"], u["anchor_right"]), (u["weights"][0], u["weights"][1]), strict=True
    ):
        heading = r_imu[:2, :] @ r_b[:, 0]  # the sole's x axis, levelled by the IMU
        correction = anchor[2] - ca.atan2(heading[1], heading[0])
        yaw_sin += weight * ca.sin(correction)
        yaw_cos += weight * ca.cos(correction)
        sole_sum += weight * anchor[:2]
        in_base_sum += weight * p_b
    r_soles = yaw_rotation(ca.atan2(yaw_sin, yaw_cos)) @ r_imu
    t_soles = ca.vertcat(sole_sum, 0.0) - r_soles @ in_base_sum
    # without it: the measured base
    use_imu = u["use_imu"] > 0.5
    r_measured = quat_xyzw_to_rotation(u["q"][3:7])
    rotation = ca.if_else(use_imu, r_soles, r_measured)
    translation = ca.if_else(use_imu, t_soles, u["q"][:3])
    q_base = ca.if_else(use_imu, ca.vertcat(t_soles, rotation_to_quat_xyzw(r_soles)), u["q"][:7])
    com = translation + rotation @ com_b
    # a held plan (dt 0) learns no new velocity: its time did not move
    moved = ca.if_else(u["dt"] > 0.0, (com - u["prev_com"]) / ca.fmax(u["dt"], 1e-9), u["prev_com_velocity"])
    raw = ca.if_else(u["has_prev"] > 0.5, moved, ca.SX.zeros(3))
    filtered = u["prev_com_velocity"] + u["alpha"] * (raw - u["prev_com_velocity"])
    velocity = ca.if_else(ca.logic_and(u["has_prev"] > 0.5, u["filter"] > 0.5), filtered, raw)
    poses = []
    for p_b, r_b in soles_b:
        poses.append(ca.vertcat(translation + rotation @ p_b, rotation_to_rpy(rotation @ r_b)))
    return {
        "q": ca.vertcat(q_base, q_joints),
        "com": com,
        "com_velocity": velocity,
        "left_sole": poses[0],
        "right_sole": poses[1],
        "rotation": rotation,
        "translation": translation,
    }


def _model_step(robot: RobotModel, u: dict[str, ca.SX], com: ca.SX, velocity: ca.SX) -> dict[str, ca.SX]:
    """(7)-(14), as ``com_zmp.com_zmp_step``; the actual COM predicted by the latency."""
    m = robot.mass_kg
    actual_p = com + velocity * u["latency"]
    actual_v = velocity
    reset = u["reset"] > 0.5
    model_p = ca.if_else(reset, actual_p, u["model_p"])
    model_v = ca.if_else(reset, actual_v, u["model_v"])
    # (7)(8), with the gains by pole placement (com_zmp.horizontal_gains), and (9)
    q1, q2 = u["poles"][0], u["poles"][1]
    k, c = -(1.0 + q1 * q2), -(q1 + q2) / u["zeta"]
    pos_err = u["desired_p"] - actual_p
    vel_err = u["desired_v"] - actual_v
    zmp_cmd = u["desired_zmp"] + k * pos_err[:2] + c * vel_err[:2]
    w = u["w_z"]
    fz_cmd = m * GRAVITY_M_S2 + m * w * w * pos_err[2] + m * 2.0 * w * vel_err[2]
    # (10)(11)
    zx, zy = nearest_point(u["polygon"], zmp_cmd[0], zmp_cmd[1])
    zmp_ref = ca.vertcat(zx, zy)
    fz_ref = ca.fmax(fz_cmd, 0.0)
    # (1)-(4) on the model's state, zeta^2 = ref f_z / (m ref z_G)
    height = ca.fmax(model_p[2], MIN_MODEL_HEIGHT_M)
    zeta2 = fz_ref / (m * height)
    horizontal = zeta2 * (model_p[:2] - zmp_ref)
    acceleration = ca.vertcat(horizontal, fz_ref / m - GRAVITY_M_S2)
    # (14) u_t = K (ref p_G - p_G) + C (ref dp_G - dp_G), subtracted in (13)
    u_t = u["stiffness"] * (model_p - actual_p) + u["damping"] * (model_v - actual_v)
    above = ca.if_else(model_p[2] > actual_p[2], u["vlf_z_above"], 1.0)  # asymmetric VLF
    u_t = ca.vertcat(u_t[0], u_t[1], above * u_t[2])
    vlf = u["vlf"] > 0.5
    acceleration = ca.if_else(vlf, acceleration - u_t, acceleration)
    u_t = ca.if_else(vlf, u_t, ca.SX.zeros(3))
    new_v = model_v + acceleration * u["dt"]
    new_p = model_p + new_v * u["dt"]
    return {
        "model_p": new_p,
        "model_v": new_v,
        "zmp_cmd": zmp_cmd,
        "zmp_ref": zmp_ref,
        "fz_cmd": fz_cmd,
        "fz_ref": fz_ref,
        "vlf_accel": u_t,
        "acceleration": acceleration,
        "gap": ca.norm_2(new_p - com),
    }


def _ankle_damping(
    robot: RobotModel,
    kin: _BaseFrameKinematics,
    u: dict[str, ca.SX],
    estimate: dict[str, ca.SX],
    zmp_ref: ca.SX,
    fz_ref: ca.SX,
) -> ca.SX:
    """The damping law's next offsets (controllers/ankle_damping.py: desired_sole_cops,
    desired_ankle_torques, damping_step)."""
    d, t_recover, limit, margin, scale_pitch, scale_roll = (u["ankle_gains"][i] for i in range(6))
    w_left, w_right = u["weights"][0], u["weights"][1]
    soles = u["ankle_soles"]
    lx, ly, rx, ry = soles[0], soles[1], soles[3], soles[4]
    zmp = ca.if_else(u["zmp_from_plan"] > 0.5, u["desired_zmp"], zmp_ref)
    shift_x = zmp[0] - (w_left * lx + w_right * rx)
    shift_y = zmp[1] - (w_left * ly + w_right * ry)
    half_x, half_y = 0.5 * margin * robot.sole_size_m[0], 0.5 * margin * robot.sole_size_m[1]
    cops = []
    for x, y, yaw in ((lx, ly, soles[2]), (rx, ry, soles[5])):
        c, s = ca.cos(yaw), ca.sin(yaw)
        local_x = ca.fmin(ca.fmax(c * shift_x + s * shift_y, -half_x), half_x)
        local_y = ca.fmin(ca.fmax(-s * shift_x + c * shift_y, -half_y), half_y)
        cops.append((x + c * local_x - s * local_y, y + s * local_x + c * local_y))
    # each ankle joint's world Jacobian column at the origin: w = axis, v = p x w
    rotation, translation = estimate["rotation"], estimate["translation"]
    q_joints = u["q"][7:]
    tau_des = []
    for k, (p_b, axis_b) in enumerate(kin.ankle_axes):
        p = translation + rotation @ ca.substitute(p_b, kin.q_joints, q_joints)
        w = rotation @ ca.substitute(axis_b, kin.q_joints, q_joints)
        v_z = p[0] * w[1] - p[1] * w[0]
        side = k // 2
        fz = (w_left, w_right)[side] * fz_ref
        cx, cy = cops[side]
        tau_des.append(ca.if_else(fz > 0.0, -fz * (v_z + w[0] * cy - w[1] * cx), 0.0))
    tau_meas = ca.vertcat(*(u["tau"][int(i)] for i in ankle_joint_indices(robot)))
    weights = ca.vertcat(w_left, w_left, w_right, w_right)
    scale = ca.vertcat(scale_pitch, scale_roll, scale_pitch, scale_roll)
    offsets = u["ankle_offsets"]
    rate = weights * scale * (ca.vertcat(*tau_des) - tau_meas) / d - offsets / t_recover
    offsets = offsets + rate * u["dt"]
    return ca.fmax(ca.fmin(offsets, limit), -limit)


def _command(robot: RobotModel, u: dict[str, ca.SX]) -> dict[str, ca.SX]:
    """The ankle offsets added to the IK's joints, then the safety filter
    (controllers/safety.py): a non-finite reference holds the last command, else the rate
    window, then the joint limits."""
    q_ref = u["q_ref"]
    indices = [int(i) for i in ankle_joint_indices(robot)]
    offsets = ca.SX.zeros(robot.n_joints)
    for k, i in enumerate(indices):
        offsets[i] = u["ankle_offsets"][k]
    q_ref = q_ref + offsets
    finite = 1
    for i in range(robot.n_joints):  # |x| < inf is false for NaN and +-inf
        finite = ca.logic_and(finite, ca.fabs(q_ref[i]) < ca.inf)
    step = ca.DM(robot.velocity_limit_rad_s) * u["dt"]
    q_prev = u["q_prev"]
    q_cmd = ca.fmin(ca.fmax(q_ref, q_prev - step), q_prev + step)
    q_cmd = ca.fmin(ca.fmax(q_cmd, ca.DM(robot.q_lower_rad)), ca.DM(robot.q_upper_rad))
    clamped = 0
    for i in range(robot.n_joints):
        clamped = ca.logic_or(clamped, q_cmd[i] != q_ref[i])
    return {
        "base": u["base"],
        "q_ref": q_ref,
        "q_cmd": ca.if_else(finite, q_cmd, q_prev),
        "clamped": ca.if_else(finite, clamped, 0.0),
        "rejected": 1 - finite,
    }


@functools.cache
def cycle_functions(robot: RobotModel) -> tuple[ca.Function, ca.Function]:
    """The two CasADi functions of a robot (built once per model)."""
    kin = _base_frame_kinematics(robot)
    layout_in, layout_out = estimate_inputs(robot), estimate_outputs(robot)
    x = ca.SX.sym("x", layout_in.size)
    u = layout_in.split(x)
    estimate = _estimate(kin, u)
    model = _model_step(robot, u, estimate["com"], estimate["com_velocity"])
    offsets = _ankle_damping(robot, kin, u, estimate, model["zmp_ref"], model["fz_ref"])
    parts = {name: estimate[name] for name in ("q", "com", "com_velocity", "left_sole", "right_sole")}
    y = layout_out.join({**parts, **model, "ankle_offsets": offsets})
    estimate_fn = ca.Function("mh_estimate_and_model", [x], [y], ["u"], ["y"])
    layout_in, layout_out = command_inputs(robot), command_outputs(robot)
    x = ca.SX.sym("x", layout_in.size)
    y = layout_out.join(_command(robot, layout_in.split(x)))
    return estimate_fn, ca.Function("mh_command", [x], [y], ["u"], ["y"])


@functools.cache
def _factories(robot: RobotModel) -> tuple:
    functions = list(cycle_functions(robot))
    return tuple(function_factories(functions, load_library(functions, label="cycle math", prefix="cycle")))


class CycleMath:
    """The compiled functions of one robot with their buffers (one per run): write the
    inputs by name, call, read the outputs by name."""

    def __init__(self, robot: RobotModel) -> None:
        estimate_factory, command_factory = _factories(robot)
        self.estimate_fn: FunctionBuffers = estimate_factory()
        self.command_fn: FunctionBuffers = command_factory()
        inputs = estimate_inputs(robot)
        self.estimate_in = _views(self.estimate_fn.inputs[0], inputs)
        self.cycle_scalars = self.estimate_fn.inputs[0][contiguous(inputs, CYCLE_SCALARS)]
        self._estimate_layout = estimate_outputs(robot)
        self.estimate_out = _views(self.estimate_fn.outputs[0], self._estimate_layout)
        self.command_in = _views(self.command_fn.inputs[0], command_inputs(robot))
        self.command_ik = self.command_fn.inputs[0][contiguous(command_inputs(robot), COMMAND_IK)]
        layout = command_outputs(robot)
        flags = contiguous(layout, ("clamped", "rejected"))
        self._command_slices = (contiguous(layout, COMMAND_IK), layout.slices["q_cmd"], flags)

    def estimate_result(self) -> dict[str, np.ndarray]:
        """The estimate call's outputs by name: views of one copy (records keep them)."""
        out = self.estimate_fn.outputs[0].copy()
        return {name: out[s] for name, s in self._estimate_layout.slices.items()}

    def command_result(self) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        """The command call's outputs: the reference (nq) and the command, views of one copy
        (records keep them), and the flags clamped, rejected."""
        out = self.command_fn.outputs[0].copy()
        reference, command, flags = self._command_slices
        clamped, rejected = out[flags].tolist()
        return out[reference], out[command], clamped != 0.0, rejected != 0.0

    @property
    def compiled(self) -> bool:
        return self.estimate_fn.compiled and self.command_fn.compiled


def _views(buffer: np.ndarray, layout: Layout) -> dict[str, np.ndarray]:
    return {name: buffer[s] for name, s in layout.slices.items()}
