"""The IK problem: a task list turned, once, into the CasADi functions a solver step needs.

Three functions are built (and later generated to C, see ``codegen``):

``ik_step(q, targets, weights, lam, settings) -> (H, g, e, J0, stats)``
    Everything one damped Gauss-Newton step of the multiplier method needs (Sugihara's
    robust prioritized IK, DESIGN §6). With residuals ``e`` (rows sorted by level),
    Jacobian ``J = de/dv`` (tangent), row weights ``w`` and level-0 multipliers ``lam``:

    * ``E = 1/2 e^T W e`` — the weighted error (level-0 rows with their task weights,
      without the penalty factor);
    * ``H = J^T W J + (E + w_bar) I`` — Levenberg-Marquardt with error-scaled damping
      (Sugihara 2011): the step shrinks as the error grows, so it stays well posed at
      singular and unreachable targets;
    * ``g = J^T W e + J0^T lam`` — the gradient of the augmented Lagrangian
      ``1/2 sum_{k>=1} |e_k|_W^2 + lam^T e0 + 1/2 |e0|_W0^2`` (Hestenes-Powell, as in
      Sugihara 2014): level 0 is a constraint, the lower levels the objective;
    * ``J0`` — the level-0 rows of ``J``, for the multiplier update;
    * ``stats = [E, max |e0|, max |e_lower|]``.

``ik_errors(q, targets) -> (e, stats)``
    The residuals alone (cheaper), for reporting at the final configuration;
    ``stats = [0, max |e0|, max |e_lower|]``.

``ik_advance(q, dv, q_lower, q_upper, e0, J0, w0, lam, settings) -> (q_next, lam_next)``
    Apply a step. ``q (+) dv``: base position ``p + R v_lin``, orientation
    ``R exp(omega)`` as a unit quaternion, joints ``q + qdot`` clamped to the bounds.
    Multipliers: ``lam + W0 (e0 + J0 dv)``, clipped to ``+-multiplier_max`` — the
    first-order update, driven by the level-0 residual the step *predicts*, i.e. by the
    conflict with the lower levels; the linearisation error (which the next
    Gauss-Newton step removes anyway) does not disturb the multipliers.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from minihumanoid.controllers.ik.tasks import PostureTask, Task, row_weights
from minihumanoid.controllers.kinematics_casadi import SymbolicKinematics, build_symbolic_kinematics
from minihumanoid.controllers.robot_model import RobotModel

# Level-0 rows are penalised with this factor times their weight, on top of the
# multipliers: a large penalty makes the multiplier iteration converge in a few steps.
LEVEL0_PENALTY = 1.0e4
# Each level below 1 is weighted this much less than the one above it.
LOWER_LEVEL_SCALE = 1.0e-3
SETTINGS = ("damping_bias", "multiplier_max")


@dataclass(frozen=True)
class TaskSlot:
    """Where a task's residual rows and target numbers sit in the flat vectors."""

    task: Task
    rows: slice
    targets: slice


@dataclass(frozen=True, eq=False)
class IkProblem:
    """Constant part of an IK: the tasks, their layout and the CasADi functions."""

    robot: RobotModel
    slots: tuple[TaskSlot, ...]
    n_rows: int
    n_level0_rows: int
    n_targets: int
    default_weights: np.ndarray  # effective weight of every residual row
    step: ca.Function
    errors: ca.Function
    advance: ca.Function

    def slot(self, task_name: str) -> TaskSlot:
        for slot in self.slots:
            if slot.task.name == task_name:
                return slot
        names = ", ".join(s.task.name for s in self.slots)
        raise KeyError(f"unknown IK task {task_name!r}; tasks are {names}")

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(s.task.name for s in self.slots)


def level_factor(level: int) -> float:
    """Weight factor of a priority level (level 0: the penalty of the multiplier method)."""
    return LEVEL0_PENALTY if level == 0 else LOWER_LEVEL_SCALE ** (level - 1)


def _resolve(robot: RobotModel, tasks: list[Task]) -> list[Task]:
    names = [t.name for t in tasks]
    duplicates = {n for n in names if names.count(n) > 1}
    if duplicates:
        raise ValueError(f"IK task names must be unique; repeated: {', '.join(sorted(duplicates))}")
    resolved = []
    for task in tasks:
        if isinstance(task, PostureTask) and not task.joints:
            task = replace(task, joints=robot.joint_names)
        resolved.append(task)
    # stable sort: level-0 rows come first, as the step function expects
    return sorted(resolved, key=lambda t: t.level)


def build_ik_problem(robot: RobotModel, tasks: list[Task]) -> IkProblem:
    """Build the IK functions for ``tasks`` on ``robot`` (once; seconds, not per cycle)."""
    if not tasks:
        raise ValueError("an IK needs at least one task")
    tasks = _resolve(robot, tasks)
    sk: SymbolicKinematics = build_symbolic_kinematics(robot)
    n_targets = sum(t.target_size for t in tasks)
    targets = ca.SX.sym("targets", n_targets)
    slots, residuals, weights = [], [], []
    row, col = 0, 0
    for task in tasks:
        if task.dim < 1:  # IkData.task_errors sums consecutive row blocks (reduceat)
            raise ValueError(f"IK task {task.name!r} has no residual rows")
        expr = task.residual(sk, targets[col : col + task.target_size])
        slots.append(TaskSlot(task, slice(row, row + task.dim), slice(col, col + task.target_size)))
        residuals.append(expr)
        weights += [w * level_factor(task.level) for w in row_weights(task)]
        row += task.dim
        col += task.target_size
    n_rows = row
    n0 = sum(t.dim for t in tasks if t.level == 0)
    residual = ca.vertcat(*residuals)
    e = sk.at_zero(residual)
    jac = sk.jacobian(residual)

    w = ca.SX.sym("weights", n_rows)
    lam = ca.SX.sym("lam", n0)
    settings = ca.SX.sym("settings", len(SETTINGS))
    damping_bias = settings[SETTINGS.index("damping_bias")]
    e0, j0 = e[:n0], jac[:n0, :]
    we = w * e
    # The damping measures level 0 with its task weights, not the penalty: a foot off by
    # a millimetre must not freeze the COM (the penalised Hessian dwarfs it anyway).
    err = 0.5 * (ca.dot(e[n0:], we[n0:]) + ca.dot(e0, we[:n0]) / LEVEL0_PENALTY)
    jtwj = jac.T @ (ca.diag(w) @ jac)
    hess = ca.triu(jtwj) + ca.triu(jtwj, False).T  # mirror: the lower triangle reuses nodes
    hess = hess + (err + damping_bias) * ca.SX.eye(robot.nv)
    grad = jac.T @ we + (j0.T @ lam if n0 else 0)
    e0_max = ca.mmax(ca.fabs(e0)) if n0 else ca.SX(0)
    e_low_max = ca.mmax(ca.fabs(e[n0:])) if n_rows > n0 else ca.SX(0)
    step = ca.Function(
        "ik_step",
        [sk.q, targets, w, lam, settings],
        [
            ca.densify(hess),
            ca.densify(grad),
            ca.densify(e),
            ca.densify(j0),
            ca.vertcat(err, e0_max, e_low_max),
        ],
        ["q", "targets", "weights", "lam", "settings"],
        ["H", "g", "e", "J0", "stats"],
    )
    errors = ca.Function(
        "ik_errors",
        [sk.q, targets],
        [ca.densify(e), ca.vertcat(0, e0_max, e_low_max)],
        ["q", "targets"],
        ["e", "stats"],
    )
    advance = _advance_function(robot, n0)
    return IkProblem(
        robot=robot,
        slots=tuple(slots),
        n_rows=n_rows,
        n_level0_rows=n0,
        n_targets=n_targets,
        default_weights=np.array(weights),
        step=step,
        errors=errors,
        advance=advance,
    )


def _quat_mul(a: ca.SX, b: ca.SX) -> ca.SX:
    """Hamilton product of quaternions stored (x, y, z, w)."""
    ax, ay, az, aw = a[0], a[1], a[2], a[3]
    bx, by, bz, bw = b[0], b[1], b[2], b[3]
    return ca.vertcat(
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _advance_function(robot: RobotModel, n0: int) -> ca.Function:
    from minihumanoid.controllers.kinematics_casadi import quat_xyzw_to_rotation

    q = ca.SX.sym("q", robot.nq)
    dv = ca.SX.sym("dv", robot.nv)
    lower = ca.SX.sym("q_lower", robot.n_joints)
    upper = ca.SX.sym("q_upper", robot.n_joints)
    e0 = ca.SX.sym("e0", n0)
    j0 = ca.SX.sym("J0", n0, robot.nv)
    w0 = ca.SX.sym("w0", n0)
    lam = ca.SX.sym("lam", n0)
    settings = ca.SX.sym("settings", len(SETTINGS))
    lam_max = settings[SETTINGS.index("multiplier_max")]
    rot = quat_xyzw_to_rotation(q[3:7])
    pos = q[0:3] + rot @ dv[0:3]
    omega = dv[3:6]
    angle = ca.norm_2(omega)
    # sin(angle/2)/angle, with its limit 1/2 where the angle vanishes
    half_sinc = ca.if_else(angle > 1e-9, ca.sin(0.5 * angle) / ca.fmax(angle, 1e-9), 0.5)
    dquat = ca.vertcat(half_sinc * omega, ca.cos(0.5 * angle))
    quat = _quat_mul(q[3:7], dquat)
    quat = quat / ca.norm_2(quat)
    joints = ca.fmin(ca.fmax(q[7:] + dv[6:], lower), upper)
    lam_next = ca.fmin(ca.fmax(lam + w0 * (e0 + j0 @ dv), -lam_max), lam_max) if n0 else lam
    return ca.Function(
        "ik_advance",
        [q, dv, lower, upper, e0, j0, w0, lam, settings],
        [ca.vertcat(pos, quat, joints), ca.densify(lam_next)],
        ["q", "dv", "q_lower", "q_upper", "e0", "J0", "w0", "lam", "settings"],
        ["q_next", "lam_next"],
    )
