"""The controller — the data path of DESIGN §2 between a robot's read and its write, as
one pure step::

    measurement -> pattern generator -> [state estimate -> COM-ZMP model (7)-(14)
                -> ankle damping] -> prioritized IK -> [ankle offsets -> safety filter]
                -> joint command

The bracketed steps are the two compiled calls of ``controllers/cycle_math.py`` (the
gait's plan does not depend on the estimate, so it comes first). ``Controller`` holds
the constant parts (robot model, parameters, the IK solver, the compiled functions and
their buffers: Pinocchio's Model and Data together) and the explicit per-run state
(generator state, model state, last estimate, last command). ``step`` is the only place
the steps are called, each a plain function of explicit inputs: no I/O, no clock — the
time and the period are given, as ros2_control gives ``update(time, period)``. The loops
that read the robot, step and write (the daemon's, the lockstep's) are in ``runtime/``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import msgspec
import numpy as np

from minihumanoid.controllers.ankle_damping import ankle_joint_indices
from minihumanoid.controllers.com_zmp import ComState, ComZmpParams, ComZmpStep, com_zmp_params
from minihumanoid.controllers.cycle_math import CycleMath, ankle_gain_inputs
from minihumanoid.controllers.estimator import Measurement, StateEstimate
from minihumanoid.controllers.frozen import quick_init
from minihumanoid.controllers.gait import (
    GaitCommand,
    GaitReference,
    GaitState,
    gait_advance,
    gait_reference,
    initial_state,
    sole_load_weights,
)
from minihumanoid.controllers.gait_compiled import gait_evaluator
from minihumanoid.controllers.ik.solver import IkResult, IkStatus, TaskResidual
from minihumanoid.controllers.params import AnkleDampingParams, ControllerConfig, GaitParams
from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.safety import SafetyResult, model_divergence
from minihumanoid.controllers.support import support_polygon
from minihumanoid.controllers.whole_body_ik import COM, WholeBodyIk, loop_ik_options
from minihumanoid.drivers.faults import Fault, FaultCode

# the IK weighs the COM's height less than its horizontal position: at the kinematic
# limit the height is what gives way, and the walk (the ZMP) keeps going
COM_AXIS_WEIGHTS = (1.0, 1.0, 0.1)


@quick_init
@dataclass(frozen=True)
class ControllerState:
    gait: GaitState
    model: ComState  # ref p_G, ref dp_G
    estimate: StateEstimate | None
    q_cmd: np.ndarray  # last joint command sent
    # ankle damping offsets (left pitch, roll, right pitch, roll), added to the IK's angles
    ankle_offsets: np.ndarray = field(default_factory=lambda: np.zeros(4))


@quick_init
@dataclass(frozen=True)
class CycleRecord:
    """Everything one cycle knew: the source of its telemetry."""

    t_s: float
    command: GaitCommand
    estimate: StateEstimate
    gait: GaitReference
    com: ComZmpStep
    ik: IkResult
    ik_residual: TaskResidual  # the IK's residual at q_ref: its tasks' errors (``norms()``)
    q_ref: np.ndarray  # IK output (nq)
    safety: SafetyResult
    fault: Fault | None  # a fault ends the walk: the runtime goes to its safe state


class Controller:
    """Constant parts of the controller and its explicit state."""

    def __init__(self, robot: RobotModel, config: ControllerConfig, q0: np.ndarray) -> None:
        self.robot = robot
        if config.gait.planning_height_m == GaitParams().planning_height_m:  # not given: the robot's
            from minihumanoid.controllers.whole_body_ik import com_height_range_m

            heights = tuple(float(h) for h in com_height_range_m(robot))
            gait = msgspec.structs.replace(config.gait, planning_height_m=heights)
            config = msgspec.structs.replace(config, gait=gait)
        self.config = config  # resolved
        self.com_params = com_zmp_params(config, robot.mass_kg)
        self.math = CycleMath(robot)  # the compiled estimate, model step, ankle damping, safety
        # the generator's per-cycle evaluation compiled (None: gait.py's, without a compiler)
        self.gait_evaluator = gait_evaluator(config.gait)
        self.polygon_written: np.ndarray | None = None  # the support region in its input buffer
        self.last_ik: IkResult | None = None  # the last solve's result (a held cycle's record says it)
        set_constant_inputs(self.math, self.com_params, config)
        self.ankle_indices = ankle_joint_indices(robot)
        ik_options = loop_ik_options(config.dt_s, config.joint_acceleration_limit_rad_s2)
        self.ik = WholeBodyIk(robot, ik_options, walking=True)
        self.ik.data.set_weight(COM, COM_AXIS_WEIGHTS)
        self.ik.data.set_configuration(q0)
        at_rest = first_estimate(self.math, q0)
        gait = replace(
            initial_state(config.gait, float(at_rest[2])), com_m=at_rest.copy(), xi_m=at_rest[:2].copy()
        )
        self.state = ControllerState(
            gait=gait,
            model=ComState(at_rest.copy(), np.zeros(3)),
            estimate=None,
            q_cmd=np.array(q0[7:]),
        )


def set_constant_inputs(math_: CycleMath, params: ComZmpParams, config: ControllerConfig) -> None:
    """The compiled cycle's inputs a run does not change: gains, coupling, filters."""
    u = math_.estimate_in
    u["poles"][:] = params.pole_factors
    u["w_z"][0] = params.vertical_bandwidth_rad_s
    u["stiffness"][:] = params.K
    u["damping"][:] = params.C
    u["vlf_z_above"][0] = params.vlf_z_above_scale
    u["latency"][0] = config.latency_compensation_s
    u["vlf"][0] = params.coupling == "vlf"
    u["reset"][0] = params.coupling == "reset"
    u["filter"][0] = config.com_velocity_cutoff_hz is not None
    damping = config.ankle_damping or AnkleDampingParams()  # (unused when off: offsets not applied)
    u["zmp_from_plan"][0] = damping.zmp_source == "plan"
    u["ankle_gains"][:] = ankle_gain_inputs(damping)
    u["imu_xyzw"][:] = (0.0, 0.0, 0.0, 1.0)
    u["dt"][0] = config.dt_s  # (the model step of the first estimate must be finite)
    u["zeta"][0] = 1.0
    u["polygon"][:] = 0.0


def first_estimate(math_: CycleMath, q: np.ndarray) -> np.ndarray:
    """The robot's COM at ``q`` (base included), before any walk: the model's start."""
    u = math_.estimate_in
    u["q"][:] = q
    u["use_imu"][0] = 0.0
    u["has_prev"][0] = 0.0
    math_.estimate_fn()
    return math_.estimate_out["com"].copy()


def plan_gait(ctrl: Controller, command: GaitCommand, dt_s: float) -> GaitReference:
    """The pattern generator's references this cycle: compiled (``gait_compiled.py``) or,
    without a compiler, ``gait.gait_reference`` — the same numbers."""
    if ctrl.gait_evaluator is not None:
        return ctrl.gait_evaluator.reference(ctrl.state.gait, command, dt_s)
    return gait_reference(ctrl.state.gait, command, ctrl.config.gait, dt_s)


def advance_gait(ctrl: Controller, gait: GaitReference, command: GaitCommand, dt_s: float) -> GaitState:
    """The generator's next state from this cycle's reference (its pendulum already
    integrated by the compiled evaluation when it made the reference)."""
    state, evaluator = ctrl.state.gait, ctrl.gait_evaluator
    pendulum = None if evaluator is None else evaluator.pendulum(state, gait, dt_s)
    return gait_advance(state, gait, command, ctrl.config.gait, dt_s, pendulum)


def support_region(ctrl: Controller, gait: GaitReference) -> np.ndarray:
    """S of (5): the support sole's rectangle or both soles' hull (counter-clockwise)."""
    return support_polygon(
        gait.support,
        gait.left_sole_m[:2],
        gait.left_yaw_rad,
        gait.right_sole_m[:2],
        gait.right_yaw_rad,
        ctrl.robot.sole_size_m[:2],
    )


def estimate_and_model(
    ctrl: Controller, measurement: Measurement, gait: GaitReference, dt_s: float
) -> tuple[StateEstimate, ComZmpStep, float, np.ndarray]:
    """The compiled call before the IK (controllers/cycle_math.py): the state estimate,
    the COM-ZMP model's step (7)-(14) on the robot's COM predicted by the latency
    compensation (p_G + tau dp_G), the model's distance from the robot's COM and the ankle
    damping's next offsets. Inputs written in place, outputs read from one copy."""
    state = ctrl.state
    u = ctrl.math.estimate_in
    u["q"][:] = measurement.q
    with_imu = measurement.imu_orientation_xyzw is not None
    if with_imu:
        u["imu_xyzw"][:] = measurement.imu_orientation_xyzw
    previous = state.estimate
    if previous is not None:
        u["prev_com"][:] = previous.com.position_m
        u["prev_com_velocity"][:] = previous.com.velocity_m_s
    cutoff = ctrl.config.com_velocity_cutoff_hz
    # (without the filter, or the IMU, the function does not read alpha, or the anchors)
    alpha = 0.0 if cutoff is None else 1.0 - math.exp(-2.0 * math.pi * cutoff * dt_s)
    left, right = state.gait.left, state.gait.right
    left_sole, right_sole = gait.left_sole_m.tolist(), gait.right_sole_m.tolist()
    ctrl.math.cycle_scalars[:] = (  # cycle_math.CYCLE_SCALARS, in their order
        with_imu, left.x, left.y, left.yaw, right.x, right.y, right.yaw, *sole_load_weights(state.gait),
        previous is not None, alpha, dt_s, gait.desired.zeta_rad_s,
        left_sole[0], left_sole[1], gait.left_yaw_rad, right_sole[0], right_sole[1], gait.right_yaw_rad,
    )  # fmt: skip
    u["model_p"][:] = state.model.position_m
    u["model_v"][:] = state.model.velocity_m_s
    desired = gait.desired
    u["desired_p"][:] = desired.position_m
    u["desired_v"][:] = desired.velocity_m_s
    u["desired_zmp"][:] = desired.zmp_m
    vertices = support_region(ctrl, gait)
    if vertices is not ctrl.polygon_written:  # the same (memoised) S as last cycle: in place
        polygon, flat = u["polygon"], vertices.ravel()
        polygon[: flat.size] = flat
        for k in range(flat.size, polygon.size, 2):  # padded with the first vertex
            polygon[k : k + 2] = flat[:2]
        ctrl.polygon_written = vertices
    u["ankle_offsets"][:] = state.ankle_offsets
    u["tau"][:] = measurement.tau_joints_nm
    ctrl.math.estimate_fn()
    y = ctrl.math.estimate_result()
    estimate = StateEstimate(
        q=y["q"],
        dq_joints_rad_s=measurement.dq_joints_rad_s,
        tau_joints_nm=measurement.tau_joints_nm,
        com=ComState(y["com"], y["com_velocity"]),
        left_sole=y["left_sole"],
        right_sole=y["right_sole"],
    )
    step = ComZmpStep(
        state=ComState(y["model_p"], y["model_v"]),
        zmp_cmd_m=y["zmp_cmd"],
        zmp_ref_m=y["zmp_ref"],
        fz_cmd_n=float(y["fz_cmd"][0]),
        fz_ref_n=float(y["fz_ref"][0]),
        vlf_accel_m_s2=y["vlf_accel"],
        acceleration_m_s2=y["acceleration"],
    )
    return estimate, step, float(y["gap"][0]), y["ankle_offsets"]


def solve_ik(ctrl: Controller, gait: GaitReference, com_target_m: np.ndarray) -> tuple[IkResult, np.ndarray]:
    """Soles (level 0) where the generator wants them, the COM (level 1) at ref p_G.
    Returns the result and the IK's configuration (its own buffer: read, not kept)."""
    ik = ctrl.ik
    ik.set_walk_targets(
        gait.left_sole_m,
        gait.left_yaw_rad,
        gait.right_sole_m,
        gait.right_yaw_rad,
        gait.torso_yaw_rad,
        gait.knee_bend,
        ctrl.config.gait.swing_knee_bend_rad,
        com_target_m,
    )
    return ik.solve(), ik.q


def command_targets(
    ctrl: Controller, q_ik: np.ndarray, ankle_offsets: np.ndarray | None, dt_s: float
) -> tuple[np.ndarray, SafetyResult]:
    """The compiled call after the IK: the ankle offsets (None: none) added to the IK's
    joints, then the safety filter. Returns the reference (nq, the IK's base) and the
    filter's result."""
    math_ = ctrl.math
    u = math_.command_in
    math_.command_ik[:] = q_ik  # the base passes through: the reference is whole in one copy
    if ankle_offsets is None:
        u["ankle_offsets"][:] = 0.0
    else:
        u["ankle_offsets"][:] = ankle_offsets
    u["q_prev"][:] = ctrl.state.q_cmd
    u["dt"][0] = dt_s
    math_.command_fn()
    q_ref, q_cmd, clamped, rejected = math_.command_result()
    return q_ref, SafetyResult(q_cmd, clamped=clamped, rejected=rejected)


@quick_init
@dataclass(frozen=True)
class JointCommand:
    """What a step asks of the robot: joint targets (the safety filter's output, joint
    order) and the base pose the IK assumed (a kinematic robot takes it; a real one ignores it)."""

    q_joints_rad: np.ndarray
    base_q: np.ndarray


def step(
    ctrl: Controller, measurement: Measurement, command: GaitCommand, t_s: float, dt_s: float
) -> tuple[JointCommand, CycleRecord]:
    """One control period, DESIGN §2 in order: the joint command for the robot and the
    record of everything the cycle knew; advances ``ctrl.state``. ``dt_s``: the period,
    how far the plan (the gait, the model, the estimate's velocity) advances — one period
    a cycle, also after the loop stalled: the servos held the last command meanwhile, so
    the plan held too (docs/realtime.md, "Stalls"). A measurement that says the robot is
    not answering (``answered`` False: a bus silent) holds the plan and the last command:
    the servos are not following, and a plan that went on without them would be where the
    robot is not when they answer again. ``t_s`` labels the record. On a fault (a model
    that diverged, a non-finite IK result) the last command holds and the record says why."""
    held = not measurement.answered
    advance_s = 0.0 if held else dt_s
    gait = plan_gait(ctrl, command, dt_s)  # the pattern generator: soles, d p_G, the ZMP
    # compiled: the estimate, the model (7)-(9), (10)(11), (13)(14), the ankle damping
    estimate, com, gap_m, new_offsets = estimate_and_model(ctrl, measurement, gait, advance_s)
    diverged = model_divergence(com.state.position_m, gap_m)
    fault = None if diverged is None else Fault(FaultCode.MODEL_DIVERGED, diverged)
    # a runaway (or non-finite) model is not a target: the IK then holds the robot's COM
    com_target = com.state.position_m if fault is None else estimate.com.position_m
    if held and ctrl.last_ik is not None:  # the IK kept as it was: its solution, its last step
        ik_result = replace(ctrl.last_ik, status=IkStatus.HELD, iterations=0, solve_us=0.0, relaxed=0)
        q_ik = ctrl.ik.q
    else:
        ik_result, q_ik = solve_ik(ctrl, gait, com_target)
        ctrl.last_ik = ik_result
    ankle_offsets = ctrl.state.ankle_offsets
    damping = ctrl.config.ankle_damping is not None and fault is None
    if damping:
        ankle_offsets = new_offsets
    # compiled; held: a window of zero width, the last command (which is not a clamp)
    q_ref, safe = command_targets(ctrl, q_ik, ankle_offsets if damping else None, advance_s)
    if held and not safe.rejected:
        safe = SafetyResult(safe.q_cmd, clamped=False, rejected=False)
    if safe.rejected and fault is None:  # the filter held the last command; the walk ends here
        joints = [ctrl.robot.joint_names[i] for i in np.flatnonzero(~np.isfinite(q_ref[7:]))]
        shown = ", ".join(joints[:3]) + (f" and {len(joints) - 3} more" if len(joints) > 3 else "")
        fault = Fault(
            FaultCode.IK_NON_FINITE, f"the IK's joint reference is not finite ({shown or 'its base'})"
        )
    base = q_ref[:7]
    if fault is not None:  # nothing new is sent on a fault: the last command holds
        if not safe.rejected:  # (a rejected reference: the filter already held it)
            safe = SafetyResult(ctrl.state.q_cmd.copy(), clamped=False, rejected=False)
        base = measurement.q[:7]
    gait_state = ctrl.state.gait
    ctrl.state = ControllerState(
        gait=gait_state if held else advance_gait(ctrl, gait, command, dt_s),
        model=com.state,
        estimate=estimate,
        q_cmd=safe.q_cmd,
        ankle_offsets=ankle_offsets,
    )
    record = CycleRecord(
        t_s=t_s,
        command=command,
        estimate=estimate,
        gait=gait,
        com=com,
        ik=ik_result,
        ik_residual=ctrl.ik.data.task_residual(),
        q_ref=q_ref,
        safety=safe,
        fault=fault,
    )
    return JointCommand(safe.q_cmd, base), record


WARM_UP_CYCLES = 40  # Python 3.11 specialises an instruction after it has run a few times


def at_rest(robot: RobotModel, q: np.ndarray) -> Measurement:
    """A measurement of the robot still at configuration ``q`` (nq), its IMU level."""
    zeros = np.zeros(robot.n_joints)
    return Measurement(np.array(q), zeros, zeros.copy(), np.array([0.0, 0.0, 0.0, 1.0]))


def warm_up(
    robot: RobotModel, config: ControllerConfig, q0: np.ndarray, height_m: float, cycles: int = WARM_UP_CYCLES
) -> Controller:
    """Pay the step's first-use costs before a loop's first period (issue 12 item 3): a
    throwaway controller like the loop's, stepped ``cycles`` times on a robot held at ``q0``
    (its IMU level), standing then walking at ``height_m``. What it warms is shared with the
    loop's controller: the interpreter's specialised bytecode, the compiled functions' code
    pages, the generator's memoised plans (pure functions: nothing the loop's controller
    computes changes). Measured in ``bench loop`` before it: the first two operating steps
    424 and 349 µs against a p50 of 164. The throwaway costs ~110 ms to build; it is
    returned (``shadow_step``'s shadow)."""
    ctrl = Controller(robot, config, q0)
    measurement = at_rest(robot, q0)
    stand, walk = GaitCommand(height_m=height_m, mode="stand"), GaitCommand(height_m=height_m, vx_m_s=0.05)
    for k in range(cycles):
        step(ctrl, measurement, stand if k < cycles // 4 else walk, k * config.dt_s, config.dt_s)
    return ctrl


def shadow_step(shadow: Controller, ctrl: Controller, command: GaitCommand) -> CycleRecord | None:
    """A throwaway step of ``shadow`` (a controller of the same robot and configuration:
    ``warm_up``'s) from ``ctrl``'s state, on the configuration ``ctrl`` last estimated: its
    record (None where the step raised), for nothing but warming what reads one. Run
    shortly before a period's deadline (``realtime.prewarm_us``) it brings the step's code
    and the data every step shares back into the caches, which the work of other processes
    evicts within a period on a shared machine (docs/realtime.md, "Prewarming the caches").
    ``ctrl`` is only read: its state is immutable, and every buffer a step writes is the
    shadow's own. Before ``ctrl``'s first step (no estimate yet) the shadow steps from its
    initial state, at rest at the joints it starts from: the first step's path, so that the
    first operating cycle is warm too."""
    estimate = ctrl.state.estimate
    shadow.state = ctrl.state
    # (its IK goes on from its own last solution, which follows the real one's within
    # ~1e-4 rad: seeding it with the real configuration alone, without the last step the
    # acceleration limit reads, sent it 6e-3 rad off)
    if estimate is None:
        q = shadow.robot.neutral_q()
        q[7:] = ctrl.state.q_cmd
        measurement = at_rest(shadow.robot, q)
    else:
        measurement = Measurement(
            estimate.q, estimate.dq_joints_rad_s, estimate.tau_joints_nm, estimate.q[3:7]
        )
    try:
        return step(shadow, measurement, command, 0.0, ctrl.config.dt_s)[1]
    except ValueError:  # a non-finite target: the real step meets it and says so
        return None
