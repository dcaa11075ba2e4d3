"""Robust prioritized IK solver (paper §II.B; Sugihara 2011 and 2014; DESIGN §6).

``IkSolver`` is the constant part (problem, options, compiled functions); ``IkData`` the
per-run workspace (configuration, targets, weights, multipliers, active bounds, buffers),
as Pinocchio separates Model and Data. One ``solve`` runs damped Gauss-Newton steps of
the augmented Lagrangian (see ``problem``), each a box-constrained QP (joint limits and
the optional per-tick step bound), until the tasks are met, the step vanishes or the
iteration budget is spent. It never raises on numerical trouble: it returns a status
and leaves a finite configuration within the joint limits.

Status:

* ``converged`` — every residual row below ``task_tolerance`` (level 0 below
  ``feasibility_tolerance``);
* ``limited`` — level 0 met, a lower level could not be (e.g. a COM target beyond reach);
* ``infeasible`` — level 0 could not be met (e.g. soles further apart than the legs reach).
"""

from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass
from enum import StrEnum
from importlib import resources
from pathlib import Path

import numpy as np

from minihumanoid import native
from minihumanoid.controllers.frozen import quick_init
from minihumanoid.controllers.ik import boxqp
from minihumanoid.controllers.ik.codegen import function_factories, load_library
from minihumanoid.controllers.ik.problem import SETTINGS, IkProblem
from minihumanoid.controllers.ik.tasks import (
    ComTask,
    FrameOrientationTask,
    FramePoseTask,
    FramePositionTask,
    PostureTask,
)


def c_source() -> Path:
    """The compiled twin of ``IkSolver._solve_python``, built into the IK's library."""
    return Path(str(resources.files("minihumanoid.controllers.ik") / "solve.c"))


# Acceleration limits tried in turn while the soles cannot be held within them (0: none);
# the same list as mh_relax in solve.c.
ACCELERATION_RELAXATION = (1.0, 2.0, 4.0, 8.0, 0.0)


def _braking_step(distance: np.ndarray, h: float) -> np.ndarray:
    """The largest step towards a bound ``distance`` away that can still stop in time when
    the step may change by at most h per solve: s + (s - h) + ... <= d."""
    d = np.maximum(distance, 0.0)
    return np.where(d > 0.0, h * (np.sqrt(0.25 + 2.0 * d / h) - 0.5), 0.0)


class _Call(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in ("fn", "arg", "res", "iw", "w")]


class _CSolver(ctypes.Structure):
    """Mirror of ``mh_ik_solver`` in solve.c (same field order and types; checked against
    the C layout when the library loads, ``native.check_layout``)."""

    _fields_ = (
        [(name, _Call) for name in ("step", "errors", "advance")]
        + [
            (name, ctypes.c_int)
            for name in (
                "nq", "nv", "n_joints", "n_level0", "max_iterations", "max_passes", "use_step_bound", "pad",
            )
        ]
        + [(name, ctypes.c_double) for name in ("step_tol2", "feas_tol", "task_tol", "carry2", "accel_dt2")]
        + [
            (name, ctypes.c_void_p)
            for name in (
                "q", "q_next", "lam", "lam_next", "hessian", "gradient", "step_lo", "step_hi", "dv",
                "stats", "error_stats", "joint_lo", "joint_hi", "q_lower", "q_upper", "step_bound",
                "active", "qp_work", "qp_iwork", "q_start", "last_motion",
            )
        ]
    )  # fmt: skip


class IkStatus(StrEnum):
    CONVERGED = "converged"
    LIMITED = "limited"
    INFEASIBLE = "infeasible"
    HELD = "held"  # not solved: the plan held (the robot not answering), the last solution kept


@dataclass(frozen=True)
class IkOptions:
    """Solver settings (constant over a run)."""

    max_iterations: int = 10  # steps per solve (per tick in the loop)
    step_tolerance: float = 1e-6  # |dv| (rad, m) below which the step has vanished
    feasibility_tolerance: float = 5e-7  # level-0 residual (max abs, m or rad) that counts as met
    task_tolerance: float = 5e-7  # lower-level residual (max abs, m or rad) that counts as met
    damping_bias: float = 1e-5  # w_bar of the LM damping (E + w_bar) I
    multiplier_max: float = 1e3  # bound on each level-0 multiplier
    step_bound_dt_s: float | None = None  # per-solve step bound |dq| <= v_max dt (None: off)
    # In a loop: once level 0 is met, a step shorter than this is applied as the last one
    # of the solve, and the lower levels finish converging over the next ticks (warm
    # start). None: iterate until the step vanishes (single solves).
    carry_over_step: float | None = None
    # With the step bound: |dq_k - dq_{k-1}| <= a dt^2 per solve, and braking before each
    # bound, so joints never stop dead or reverse at full speed. None: off. The bounds win
    # where both cannot hold; the soles too: the limit is relaxed (x2, x4, x8, then off)
    # while level 0 cannot be met within it.
    acceleration_limit_rad_s2: float | None = None

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be >= 1")
        for name in ("step_tolerance", "feasibility_tolerance", "task_tolerance", "damping_bias"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        for name in ("step_bound_dt_s", "carry_over_step", "acceleration_limit_rad_s2"):
            value = getattr(self, name)
            if value is not None and not value > 0.0:
                raise ValueError(f"{name} must be > 0 or None")
        if self.acceleration_limit_rad_s2 is not None and self.step_bound_dt_s is None:
            raise ValueError("acceleration_limit_rad_s2 needs step_bound_dt_s (the period it applies over)")

    @property
    def acceleration_step_rad(self) -> float:
        """a dt^2: the most a joint's per-solve step may change from one solve to the next."""
        if self.acceleration_limit_rad_s2 is None or self.step_bound_dt_s is None:
            return 0.0
        return self.acceleration_limit_rad_s2 * self.step_bound_dt_s**2


@dataclass(slots=True)
class IkResult:
    """Outcome of one solve; the configuration itself stays in ``IkData.q``."""

    status: IkStatus
    iterations: int
    solve_us: float
    level0_error: float  # max |e| over level-0 rows at the returned q
    lower_error: float  # max |e| over lower-level rows at the returned q
    relaxed: int = 0  # times the acceleration limit gave way to the soles in this solve


class IkData:
    """Per-run workspace: configuration (warm start), targets, weights, multipliers."""

    def __init__(self, solver: IkSolver) -> None:
        problem = solver.problem
        robot = problem.robot
        self.problem = problem
        self._step, self._errors, self._advance = (make() for make in solver.factories)
        step, errors, advance = self._step, self._errors, self._advance
        n0, nv = problem.n_level0_rows, robot.nv
        # The kernels share buffers, so nothing is copied between them.
        self.q = step.inputs[0]
        self.targets = step.inputs[1]
        self.weights = step.inputs[2]
        self.lam = step.inputs[3]
        self.settings = step.inputs[4]
        self.hessian = step.outputs[0].reshape(nv, nv)  # symmetric: memory order is moot
        self.gradient = step.outputs[1]
        self.residual = step.outputs[2]
        self.stats = step.outputs[4]  # [E, max |e0|, max |e_lower|]
        errors.bind_input(0, self.q)
        errors.bind_input(1, self.targets)
        self.error_stats = errors.outputs[1]  # [0, max |e0|, max |e_lower|]
        self.residual_at_q = self.residual  # whichever residual buffer describes q now
        # task_errors' constants: each task's first row (its rows are consecutive, in slot
        # order: build_ik_problem) and its name
        self._task_starts = np.array([slot.rows.start for slot in problem.slots], dtype=np.intp)
        self._task_names = tuple(slot.task.name for slot in problem.slots)
        inf = np.full(6, np.inf)  # the base is unbounded
        self.step_lo = np.concatenate([-inf, np.zeros(robot.n_joints)])
        self.step_hi = np.concatenate([inf, np.zeros(robot.n_joints)])
        self.qp = boxqp.BoxQp(self.hessian, self.gradient, self.step_lo, self.step_hi, solver.lib)
        self.dv = self.qp.x  # the QP's solution is the step advance() applies
        for index, buffer in enumerate(
            (
                self.q,
                self.dv,
                None,
                None,
                self.residual[:n0],
                step.outputs[3],
                self.weights[:n0],
                self.lam,
                self.settings,
            )
        ):
            if buffer is not None:
                advance.bind_input(index, buffer)
        # the solver's own joint bounds (within the robot's limits; see set_joint_bounds)
        self.q_lower_rad = robot.q_lower_rad.copy()
        self.q_upper_rad = robot.q_upper_rad.copy()
        self.q_next, self.lam_next = advance.outputs
        # this solve's box on the joints (bounds and step bound); advance() clamps into it
        self.joint_lo = advance.inputs[2]
        self.joint_hi = advance.inputs[3]
        self.joint_lo[:] = robot.q_lower_rad
        self.joint_hi[:] = robot.q_upper_rad
        self.step_bound = robot.velocity_limit_rad_s * (solver.options.step_bound_dt_s or 0.0)
        self.q_start = np.zeros(robot.n_joints)  # joints when the solve started
        self.last_motion = np.zeros(robot.n_joints)  # joint motion of the previous solve
        self._step_bound_off = solver.options.step_bound_dt_s is None
        self.weights[:] = problem.default_weights
        self.settings[SETTINGS.index("damping_bias")] = solver.options.damping_bias
        self.settings[SETTINGS.index("multiplier_max")] = solver.options.multiplier_max
        self.set_configuration(robot.neutral_q())
        self.last_status = IkStatus.CONVERGED
        self.use_compiled_loop = solver.lib is not None  # False: the Python twin (tests)
        self._c_solve = self._c_solver = None
        self._c_out = (ctypes.c_int * 4)()
        if solver.lib is not None:
            self._c_solver, fun = self._compiled_loop(solver)
            # (bound to the solver and its out: no ctypes conversions per tick)
            self._c_solve = native.bind(
                fun, native.CallKind.INT_PP, ctypes.addressof(self._c_solver), ctypes.addressof(self._c_out)
            )

    def _compiled_loop(self, solver: IkSolver) -> tuple[_CSolver, object]:
        opts, problem = solver.options, solver.problem
        c = _CSolver()
        for name, kernel in (("step", self._step), ("errors", self._errors), ("advance", self._advance)):
            setattr(c, name, _Call(*kernel.call_block()))
        c.nq, c.nv, c.n_joints = problem.robot.nq, problem.robot.nv, problem.robot.n_joints
        c.n_level0, c.max_iterations, c.max_passes = (
            problem.n_level0_rows,
            opts.max_iterations,
            boxqp.MAX_PASSES,
        )
        c.use_step_bound = int(opts.step_bound_dt_s is not None)
        c.step_tol2 = opts.step_tolerance**2
        c.feas_tol, c.task_tol = opts.feasibility_tolerance, opts.task_tolerance
        c.carry2 = -1.0 if opts.carry_over_step is None else opts.carry_over_step**2
        c.accel_dt2 = opts.acceleration_step_rad
        buffers = {
            "q": self.q, "q_next": self.q_next, "lam": self.lam, "lam_next": self.lam_next,
            "hessian": self.hessian, "gradient": self.gradient, "step_lo": self.step_lo,
            "step_hi": self.step_hi, "dv": self.dv, "stats": self.stats, "error_stats": self.error_stats,
            "joint_lo": self.joint_lo, "joint_hi": self.joint_hi, "q_lower": self.q_lower_rad,
            "q_upper": self.q_upper_rad, "step_bound": self.step_bound, "active": self.qp.active,
            "qp_work": self.qp.work, "qp_iwork": self.qp.iwork, "q_start": self.q_start,
            "last_motion": self.last_motion,
        }  # fmt: skip
        for name, array in buffers.items():
            if not array.flags.c_contiguous:
                raise ValueError(f"IK buffer {name} must be contiguous")
            setattr(c, name, array.ctypes.data)
        self._c_buffers = tuple(buffers.values())  # C holds their addresses: keep them alive
        fun = solver.lib.mh_ik_solve
        fun.restype = ctypes.c_int
        fun.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        return c, fun

    # -- the compiled kernels, on the buffers above -----------------------------------
    def step(self) -> None:
        """Residuals, H, g and multipliers at q (``ik_step``)."""
        self._step()
        self.residual_at_q = self.residual

    def evaluate_errors(self) -> None:
        """Residuals at q only (``ik_errors``)."""
        self._errors()
        self.residual_at_q = self._errors.outputs[0]

    def advance(self) -> None:
        """Apply the step dv to q and to the multipliers (``ik_advance``)."""
        self._advance()
        np.copyto(self.q, self.q_next)
        np.copyto(self.lam, self.lam_next)

    # -- configuration and targets -------------------------------------------------
    def set_configuration(self, q: np.ndarray) -> None:
        """Warm start from ``q`` (nq); joints are clamped into their limits."""
        q = np.asarray(q, dtype=float)
        robot = self.problem.robot
        if q.shape != (robot.nq,):
            raise ValueError(f"configuration must have {robot.nq} entries, got shape {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError("configuration contains NaN or inf")
        norm = float(np.linalg.norm(q[3:7]))
        if norm < 1e-9:
            raise ValueError("configuration's base quaternion q[3:7] is zero")
        self.q[:] = q
        self.q[3:7] /= norm
        np.clip(self.q[7:], self.q_lower_rad, self.q_upper_rad, out=self.q[7:])
        self.last_motion[:] = 0.0  # a new start: at rest
        self.evaluate_errors()

    def set_joint_bound(self, joint_index: int, lower_rad: float, upper_rad: float) -> None:
        """Change one joint's bounds between solves (the loop's fast path; within limits).

        A joint outside its new bounds moves into them at the step bound's speed."""
        robot = self.problem.robot
        lower = max(lower_rad, robot.q_lower_rad[joint_index])
        upper = min(upper_rad, robot.q_upper_rad[joint_index])
        self.q_lower_rad[joint_index] = min(lower, upper)
        self.q_upper_rad[joint_index] = upper
        if self._step_bound_off:
            self.joint_lo[joint_index] = self.q_lower_rad[joint_index]
            self.joint_hi[joint_index] = upper

    def set_joint_bounds(self, lower_rad: np.ndarray, upper_rad: np.ndarray) -> None:
        """Bounds the solver keeps the joints in; they must lie within the robot's limits."""
        robot = self.problem.robot
        lower_rad, upper_rad = np.asarray(lower_rad, dtype=float), np.asarray(upper_rad, dtype=float)
        if lower_rad.shape != (robot.n_joints,) or upper_rad.shape != (robot.n_joints,):
            raise ValueError(f"joint bounds need {robot.n_joints} entries each")
        bad = (lower_rad < robot.q_lower_rad) | (upper_rad > robot.q_upper_rad) | (lower_rad > upper_rad)
        if bad.any():
            names = [robot.joint_names[i] for i in np.flatnonzero(bad)]
            raise ValueError(f"joint bounds outside the robot's limits (or empty) for {', '.join(names)}")
        self.q_lower_rad[:] = lower_rad
        self.q_upper_rad[:] = upper_rad
        self.joint_lo[:] = lower_rad
        self.joint_hi[:] = upper_rad
        np.clip(self.q[7:], lower_rad, upper_rad, out=self.q[7:])
        self.evaluate_errors()

    def reset_multipliers(self) -> None:
        self.lam[:] = 0.0
        self.qp.reset()

    def _write(self, task_name: str, kinds: tuple[type, ...], value: np.ndarray, offset: int = 0) -> None:
        slot = self.problem.slot(task_name)
        if not isinstance(slot.task, kinds):
            raise TypeError(f"task {task_name!r} is a {type(slot.task).__name__}; this target does not apply")
        value = np.asarray(value, dtype=float).ravel(order="F")
        if not np.isfinite(value).all():
            raise ValueError(f"target of IK task {task_name!r} contains NaN or inf: {value.tolist()}")
        start = slot.targets.start + offset
        if start + value.size > slot.targets.stop:
            raise ValueError(f"target of IK task {task_name!r} has too many numbers ({value.size})")
        self.targets[start : start + value.size] = value

    def set_position(self, task_name: str, position_m: np.ndarray) -> None:
        """Target position [x, y, z] of a frame position/pose task or the COM task."""
        position_m = np.asarray(position_m, dtype=float)
        if position_m.shape != (3,):
            raise ValueError(f"target position of {task_name!r} must have 3 numbers, got {position_m.shape}")
        self._write(task_name, (FramePositionTask, FramePoseTask, ComTask), position_m)

    def set_rotation(self, task_name: str, rotation: np.ndarray) -> None:
        """Target 3x3 rotation of a frame orientation/pose task."""
        rotation = np.asarray(rotation, dtype=float)
        if rotation.shape != (3, 3):
            raise ValueError(f"target rotation of {task_name!r} must be 3x3, got {rotation.shape}")
        if np.isfinite(rotation).all() and (
            np.abs(rotation.T @ rotation - np.eye(3)).max() > 1e-6 or np.linalg.det(rotation) < 0
        ):
            raise ValueError(f"target rotation of IK task {task_name!r} is not a rotation matrix")
        slot = self.problem.slot(task_name)
        offset = 3 if isinstance(slot.task, FramePoseTask) else 0
        self._write(task_name, (FrameOrientationTask, FramePoseTask), rotation, offset)

    def set_yaw(self, task_name: str, yaw_rad: float) -> None:
        """Target orientation of a frame orientation/pose task: level, turned by ``yaw_rad``
        (the loop's fast path: a rotation built here needs no orthonormality check)."""
        if not math.isfinite(yaw_rad):
            raise ValueError(f"target yaw of IK task {task_name!r} is not finite: {yaw_rad}")
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        slot = self.problem.slot(task_name)
        if not isinstance(slot.task, FrameOrientationTask | FramePoseTask):
            raise TypeError(f"task {task_name!r} is a {type(slot.task).__name__}; this target does not apply")
        start = slot.targets.start + (3 if isinstance(slot.task, FramePoseTask) else 0)
        self.targets[start : start + 9] = (c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0)  # column-major

    def set_pose(self, task_name: str, position_m: np.ndarray, rotation: np.ndarray) -> None:
        """Target of a frame pose task."""
        self.set_position(task_name, position_m)
        self.set_rotation(task_name, rotation)

    def set_posture(self, task_name: str, angles_rad: np.ndarray) -> None:
        """Target joint angles of a posture task, in the task's joint order."""
        slot = self.problem.slot(task_name)
        angles_rad = np.asarray(angles_rad, dtype=float)
        if angles_rad.shape != (slot.task.target_size,):
            raise ValueError(f"posture target of {task_name!r} needs {slot.task.target_size} angles")
        self._write(task_name, (PostureTask,), angles_rad)

    def set_weight(self, task_name: str, weight: float | np.ndarray) -> None:
        """Change a task's weight for the following solves: one number, or one per
        residual row (e.g. per COM axis). Level scaling applies as for the default."""
        slot = self.problem.slot(task_name)
        weight = np.broadcast_to(np.asarray(weight, dtype=float), (slot.task.dim,))
        if not (np.isfinite(weight).all() and (weight > 0.0).all()):
            raise ValueError(f"weight of IK task {task_name!r} must be finite and > 0, got {weight.tolist()}")
        self.weights[slot.rows] = self.problem.default_weights[slot.rows] * (weight / slot.task.weight)

    # -- reporting ------------------------------------------------------------------
    def task_errors(self) -> dict[str, float]:
        """Residual norm of every task at the current configuration (targets of the last solve)."""
        return self.task_residual().norms()

    def task_residual(self) -> TaskResidual:
        """The residual at the current configuration, kept (a copy) with what names its
        tasks' rows: their norms are computed when asked (``TaskResidual.norms``)."""
        return TaskResidual(self.residual_at_q.copy(), self._task_starts, self._task_names)


@quick_init
@dataclass(frozen=True)
class TaskResidual:
    """A solve's residual rows and the tasks they belong to. A cycle keeps this, not the
    norms: the copy costs the loop ~0.5 us, the norms ~3 us, paid by whoever reads them
    (the telemetry's thread, off the loop)."""

    residual: np.ndarray
    starts: np.ndarray  # each task's first row (its rows are consecutive, in slot order)
    names: tuple[str, ...]

    def norms(self) -> dict[str, float]:
        """Each task's residual norm, by name."""
        # every task's sum of squares in one numpy call (a norm per task costs ~2 us each)
        r = self.residual
        squares = np.add.reduceat(r * r, self.starts)
        return dict(zip(self.names, map(math.sqrt, squares.tolist()), strict=True))


class IkSolver:
    """Constant part of the IK: the problem, options and compiled functions."""

    def __init__(self, problem: IkProblem, options: IkOptions | None = None) -> None:
        self.problem = problem
        self.options = options or IkOptions()
        functions = [problem.step, problem.errors, problem.advance]
        self.lib = load_library(functions, [boxqp.c_source(), c_source()])
        if self.lib is not None:  # a field moved on one side only fails here, loudly
            native.check_layout(self.lib, "mh_call", _Call)
            native.check_layout(self.lib, "mh_ik_solver", _CSolver)
        self.factories = function_factories(functions, self.lib)

    @property
    def compiled(self) -> bool:
        """True when the generated C code runs; False on CasADi's evaluator (fallback)."""
        return self.lib is not None

    def create_data(self) -> IkData:
        return IkData(self)

    def solve(self, data: IkData) -> IkResult:
        """Solve from ``data.q`` for ``data.targets``; ``data.q`` holds the result."""
        started = time.perf_counter_ns()
        opts = self.options
        if data.last_status is IkStatus.INFEASIBLE and np.abs(data.lam).max() >= opts.multiplier_max:
            data.reset_multipliers()  # wound up against an infeasible level 0: start afresh
        if data.use_compiled_loop:
            data._c_solve()
            iterations, trouble, errors_at_q, relaxed = data._c_out[:]
            trouble = bool(trouble)
            if errors_at_q:
                data.residual_at_q, stats = data._errors.outputs[0], data.error_stats
            else:
                data.residual_at_q, stats = data.residual, data.stats
        else:
            iterations, trouble, stats, relaxed = self._solve_python(data)
        level0, lower = float(stats[1]), float(stats[2])
        if trouble or not (math.isfinite(level0) and math.isfinite(lower)):
            data.reset_multipliers()
            status = IkStatus.INFEASIBLE
        elif level0 > opts.feasibility_tolerance:
            status = IkStatus.INFEASIBLE
        elif lower > opts.task_tolerance:
            status = IkStatus.LIMITED
        else:
            status = IkStatus.CONVERGED
        data.last_status = status
        solve_us = (time.perf_counter_ns() - started) * 1e-3
        return IkResult(status, iterations, solve_us, level0, lower, relaxed)

    def _solve_python(self, data: IkData) -> tuple[int, bool, np.ndarray, int]:
        """The solve in Python (no compiler, or to check solve.c, its twin)."""
        opts = self.options
        np.copyto(data.q_start, data.q[7:])
        accel = opts.acceleration_step_rad
        relaxations = ACCELERATION_RELAXATION if accel > 0.0 else (0.0,)
        iterations, relaxed = 0, 0
        for index, factor in enumerate(relaxations):
            if opts.step_bound_dt_s is not None:
                self._joint_box(data, factor * accel)
            more, trouble, stats = self._iterate_python(data, opts.max_iterations)
            iterations += more
            if trouble or stats[1] < opts.feasibility_tolerance:
                break
            if index + 1 < len(relaxations):
                relaxed += 1  # the soles cannot be held within it: the limit gives way, gradually
        np.subtract(data.q[7:], data.q_start, out=data.last_motion)
        return iterations, trouble, stats, relaxed

    def _joint_box(self, data: IkData, accel_step: float) -> None:
        """The per-solve box: limits, the step bound |q_end - q_start| <= v_max dt and, with
        an acceleration step h = a dt^2 > 0, braking before bounds and |step - last| <= h."""
        joints, bound = data.q_start, data.step_bound
        lower, upper = data.q_lower_rad, data.q_upper_rad
        lo = np.maximum(joints - bound, lower)
        hi = np.minimum(joints + bound, upper)
        if accel_step > 0.0:
            lo = np.maximum(lo, joints - _braking_step(joints - lower, accel_step))
            hi = np.minimum(hi, joints + _braking_step(upper - joints, accel_step))
            alo = np.maximum(lo, joints + data.last_motion - accel_step)
            ahi = np.minimum(hi, joints + data.last_motion + accel_step)
            room = alo <= ahi  # where both cannot hold, the bounds win
            lo, hi = np.where(room, alo, lo), np.where(room, ahi, hi)
        # a bound moved past the joint: go there at full speed
        np.minimum(lo, joints + bound, out=data.joint_lo)
        np.maximum(hi, joints - bound, out=data.joint_hi)

    def _iterate_python(self, data: IkData, budget: int) -> tuple[int, bool, np.ndarray]:
        """Up to ``budget`` damped Gauss-Newton steps within the joint box."""
        opts = self.options
        joints = data.q[7:]
        lo, hi = data.step_lo[6:], data.step_hi[6:]
        step_tol2 = opts.step_tolerance * opts.step_tolerance
        carry2 = -1.0 if opts.carry_over_step is None else opts.carry_over_step * opts.carry_over_step
        feas_tol, task_tol = opts.feasibility_tolerance, opts.task_tolerance
        iterations = 0
        stats = data.stats  # [E, max |e0|, max |e_lower|] at q, from the last evaluation
        for _ in range(budget):
            data.step()
            stats = data.stats
            if stats[1] < feas_tol and stats[2] < task_tol:
                break  # everything met at q
            np.subtract(data.joint_lo, joints, out=lo)
            np.subtract(data.joint_hi, joints, out=hi)
            passes = data.qp.solve()
            step2 = float(data.dv @ data.dv)
            if passes == boxqp.NUMERICAL_TROUBLE or not math.isfinite(step2):
                return iterations, True, stats
            if step2 < step_tol2:
                break  # the step has vanished: q is the best this problem allows
            data.advance()
            iterations += 1
            if step2 < carry2 and stats[1] < feas_tol:
                data.evaluate_errors()  # level 0 held and the step was short: done this tick
                return iterations, False, data.error_stats
        else:
            data.evaluate_errors()  # the last step moved q: measure the errors there
            stats = data.error_stats
        return iterations, False, stats
