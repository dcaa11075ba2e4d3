"""One control cycle — the data path of DESIGN §2, in order, from one place::

    robot read  -> estimate_state -> pattern generator -> COM-ZMP model (7)-(14)
                -> prioritized IK -> safety filter -> robot write -> telemetry

``Controller`` holds the constant parts (robot model, parameters, the IK solver) and the
explicit per-run state (generator state, model state, last estimate, last command);
``run_cycle`` is the only place the steps are called, each a plain function of explicit
inputs. The same cycle runs in lockstep with a simulator and, later, in the daemon.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from minihumanoid.controllers.ankle_damping import (
    AnkleDampingParams,
    ankle_joint_indices,
    damping_step,
    desired_ankle_torques,
    desired_sole_cops,
)
from minihumanoid.controllers.com_zmp import ComState, ComZmpParams, ComZmpStep, com_zmp_step
from minihumanoid.controllers.estimator import Estimator, Measurement, SoleAnchor, StateEstimate
from minihumanoid.controllers.gait import (
    GaitCommand,
    GaitParams,
    GaitReference,
    GaitState,
    gait_advance,
    gait_reference,
    initial_state,
    sole_load_weights,
)
from minihumanoid.controllers.ik.solver import IkResult
from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.safety import SafetyResult, model_divergence, safety_filter
from minihumanoid.controllers.support import support_polygon
from minihumanoid.controllers.whole_body_ik import COM, WholeBodyIk, loop_ik_options
from minihumanoid.drivers.faults import Fault, FaultCode

# the IK weighs the COM's height less than its horizontal position: at the kinematic
# limit the height is what gives way, and the walk (the ZMP) keeps going
COM_AXIS_WEIGHTS = (1.0, 1.0, 0.1)


class RobotIO(Protocol):
    """The robot as the cycle sees it (CAN on the robot, a simulator in lockstep)."""

    def read(self) -> Measurement: ...

    def write(self, q_cmd_joints: np.ndarray, base_q: np.ndarray) -> None: ...


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float = 250.0
    coupling: str = "vlf"
    vlf_stiffness: tuple[float, float, float] = (300.0, 300.0, 300.0)
    vlf_damping: tuple[float, float, float] = (50.0, 50.0, 50.0)
    pole_factors: tuple[float, float] = (1.5, 1.5)
    vertical_bandwidth_rad_s: float = 10.0
    # what the IK may ask of a joint: servos accelerate no faster (DESIGN §8, servo model)
    joint_acceleration_limit_rad_s2: float | None = 200.0
    # low-pass of the estimated COM velocity (None: raw finite difference, for exact simulations)
    com_velocity_cutoff_hz: float | None = None
    # the robot's COM as the model sees it, predicted this far ahead (p + v tau): the time
    # between the measurement and the command taking effect, beyond one period (a real-time
    # loop's compute time and the bus); 0 in a lockstep whose plant waits for the controller
    latency_compensation_s: float = 0.0
    # ankle damping control of the loaded soles (None: stiff ankles, the IK's angles)
    ankle_damping: AnkleDampingParams | None = None
    gait: GaitParams = field(default_factory=GaitParams)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class ControllerState:
    gait: GaitState
    model: ComState  # ref p_G, ref dp_G
    estimate: StateEstimate | None
    q_cmd: np.ndarray  # last joint command sent
    # ankle damping offsets (left pitch, roll, right pitch, roll), added to the IK's angles
    ankle_offsets: np.ndarray = field(default_factory=lambda: np.zeros(4))


@dataclass(frozen=True)
class CycleRecord:
    """Everything one cycle knew: the source of its telemetry."""

    cycle: int
    t_s: float
    command: GaitCommand
    estimate: StateEstimate
    gait: GaitReference
    com: ComZmpStep
    ik: IkResult
    ik_errors: dict[str, float]
    q_ref: np.ndarray  # IK output (nq)
    safety: SafetyResult
    fault: Fault | None  # a fault ends the walk: the runtime goes to its safe state
    compute_us: float


def com_zmp_params(config: ControllerConfig, mass_kg: float) -> ComZmpParams:
    """The COM-ZMP model's parameters of a configuration (checked: ValueError)."""
    return ComZmpParams(
        mass_kg=mass_kg,
        pole_factors=config.pole_factors,
        vertical_bandwidth_rad_s=config.vertical_bandwidth_rad_s,
        vlf_stiffness=config.vlf_stiffness,
        vlf_damping=config.vlf_damping,
        coupling=config.coupling,
    )


class Controller:
    """Constant parts of the controller and its explicit state."""

    def __init__(self, robot: RobotModel, config: ControllerConfig, q0: np.ndarray) -> None:
        self.robot = robot
        if config.gait.planning_height_m == GaitParams().planning_height_m:  # not given: the robot's
            from minihumanoid.controllers.whole_body_ik import com_height_range_m

            config = replace(config, gait=replace(config.gait, planning_height_m=com_height_range_m(robot)))
        self.config = config  # resolved
        self.com_params = com_zmp_params(config, robot.mass_kg)
        self.estimator = Estimator(robot, config.com_velocity_cutoff_hz)
        # ankle damping's Jacobian workspace, when it is on
        self.ankle_data = robot.pin_model.createData() if config.ankle_damping is not None else None
        self.ankle_indices = ankle_joint_indices(robot)
        ik_options = loop_ik_options(config.dt_s, config.joint_acceleration_limit_rad_s2)
        self.ik = WholeBodyIk(robot, ik_options, walking=True)
        self.ik.data.set_weight(COM, COM_AXIS_WEIGHTS)
        self.ik.data.set_configuration(q0)
        first = self.estimator.estimate(
            Measurement(q0, np.zeros(robot.n_joints), np.zeros(robot.n_joints)), None, 1.0
        )
        at_rest = first.com.position_m
        gait = replace(
            initial_state(config.gait, float(at_rest[2])), com_m=at_rest.copy(), xi_m=at_rest[:2].copy()
        )
        self.state = ControllerState(
            gait=gait,
            model=ComState(first.com.position_m.copy(), np.zeros(3)),
            estimate=None,
            q_cmd=np.array(q0[7:]),
        )


def sole_anchor(gait: GaitState) -> SoleAnchor:
    """Where the plan has the soles and how much each carries (the estimator's anchor)."""
    left, right = gait.left, gait.right
    return SoleAnchor((left.x, left.y, left.yaw), (right.x, right.y, right.yaw), sole_load_weights(gait))


def estimate_state(ctrl: Controller, measurement: Measurement, dt_s: float) -> StateEstimate:
    anchor = sole_anchor(ctrl.state.gait) if measurement.imu_orientation_xyzw is not None else None
    return ctrl.estimator.estimate(measurement, ctrl.state.estimate, dt_s, anchor)


def plan_gait(ctrl: Controller, command: GaitCommand, dt_s: float) -> GaitReference:
    return gait_reference(ctrl.state.gait, command, ctrl.config.gait, dt_s)


def predicted_com(ctrl: Controller, estimate: StateEstimate) -> ComState:
    """The robot's COM when this cycle's command takes effect: p_G + tau dp_G (first order;
    tau = ``latency_compensation_s``). It is what (7)-(9) and (14) see as the actual COM."""
    tau = ctrl.config.latency_compensation_s
    com = estimate.com
    if tau == 0.0:
        return com
    return ComState(com.position_m + com.velocity_m_s * tau, com.velocity_m_s)


def step_com_model(ctrl: Controller, estimate: StateEstimate, gait: GaitReference, dt_s: float) -> ComZmpStep:
    polygon = support_polygon(
        gait.support,
        gait.left_sole_m[:2],
        gait.left_yaw_rad,
        gait.right_sole_m[:2],
        gait.right_yaw_rad,
        ctrl.robot.sole_size_m[:2],
    )
    actual = predicted_com(ctrl, estimate)
    return com_zmp_step(ctrl.com_params, ctrl.state.model, actual, gait.desired, polygon, dt_s)


def solve_ik(ctrl: Controller, gait: GaitReference, com_target_m: np.ndarray) -> tuple[IkResult, np.ndarray]:
    """Soles (level 0) where the generator wants them, the COM (level 1) at ref p_G."""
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
    result = ik.solve()
    return result, ik.q.copy()


def ankle_damping(
    ctrl: Controller, estimate: StateEstimate, gait: GaitReference, com: ComZmpStep, dt_s: float
) -> np.ndarray:
    """The new ankle offsets: the measured ankle torques toward those of the model's ZMP
    and vertical force shared by the plan's load weights (controllers/ankle_damping.py)."""
    params = ctrl.config.ankle_damping
    weights = sole_load_weights(ctrl.state.gait)
    cops = desired_sole_cops(
        (gait.left_sole_m[:2], gait.right_sole_m[:2]),
        (gait.left_yaw_rad, gait.right_yaw_rad),
        weights,
        com.zmp_ref_m if params.zmp_source == "model" else gait.desired.zmp_m,
        ctrl.robot.sole_size_m[:2],
        params.cop_margin,
    )
    forces = (weights[0] * com.fz_ref_n, weights[1] * com.fz_ref_n)
    tau_des = desired_ankle_torques(ctrl.robot, ctrl.ankle_data, estimate.q, cops, forces, ctrl.ankle_indices)
    tau_meas = np.asarray(estimate.tau_joints_nm)[ctrl.ankle_indices]
    return damping_step(params, ctrl.state.ankle_offsets, tau_des, tau_meas, weights, dt_s)


# run_cycle's steps, timed by ``marks``; "advance": the next state and the cycle's record
PHASES = ("read", "estimate", "control", "ik", "write", "advance")


def run_cycle(
    ctrl: Controller,
    io: RobotIO,
    command: GaitCommand,
    cycle: int,
    marks: np.ndarray | None = None,
    elapsed_s: float | None = None,
    t_s: float | None = None,
) -> CycleRecord:
    """One control period, DESIGN §2 in order; advances ``ctrl.state``. ``marks`` (int64,
    len(PHASES) + 1), when given, receives ``perf_counter_ns`` at the start and after each
    phase. ``elapsed_s``: the time since the last cycle when it was not one period (the
    daemon after a skipped deadline): the velocity estimate, the gait and the model then
    advance by the time that really passed. ``t_s``: the cycle's time (default: cycle
    number times the period, the lockstep's clock)."""
    clock = time.perf_counter_ns
    started = clock()
    if marks is not None:
        marks[0] = started
    dt = ctrl.config.dt_s if elapsed_s is None else elapsed_s
    measurement = io.read()  # CAN rx (servo replies, IMU)
    if marks is not None:
        marks[1] = clock()
    estimate = estimate_state(ctrl, measurement, dt)
    if marks is not None:
        marks[2] = clock()
    gait = plan_gait(ctrl, command, dt)
    com = step_com_model(ctrl, estimate, gait, dt)  # (7)-(9), (10)(11), (13)(14), integrate
    if marks is not None:
        marks[3] = clock()
    diverged = model_divergence(com.state.position_m, estimate.com.position_m)
    fault = None if diverged is None else Fault(FaultCode.MODEL_DIVERGED, diverged)
    # a runaway (or non-finite) model is not a target: the IK then holds the robot's COM
    com_target = com.state.position_m if fault is None else estimate.com.position_m
    ik_result, q_ref = solve_ik(ctrl, gait, com_target)
    ankle_offsets = ctrl.state.ankle_offsets
    if ctrl.config.ankle_damping is not None and fault is None:
        ankle_offsets = ankle_damping(ctrl, estimate, gait, com, dt)
        q_ref[7 + ctrl.ankle_indices] += ankle_offsets  # q_ref is solve_ik's own copy
    safe = safety_filter(ctrl.robot, q_ref[7:], ctrl.state.q_cmd, dt)
    base = q_ref[:7]
    if fault is not None:  # nothing new is sent on a fault: the last command holds
        safe = SafetyResult(ctrl.state.q_cmd.copy(), clamped=False, rejected=False)
        base = measurement.q[:7]
    if marks is not None:
        marks[4] = clock()
    io.write(safe.q_cmd, base)  # CAN tx (servo targets)
    if marks is not None:
        marks[5] = clock()
    ctrl.state = ControllerState(
        gait=gait_advance(ctrl.state.gait, gait, command, ctrl.config.gait, dt),
        model=com.state,
        estimate=estimate,
        q_cmd=safe.q_cmd,
        ankle_offsets=ankle_offsets,
    )
    record = CycleRecord(
        cycle=cycle,
        t_s=cycle * ctrl.config.dt_s if t_s is None else t_s,
        command=command,
        estimate=estimate,
        gait=gait,
        com=com,
        ik=ik_result,
        ik_errors=ctrl.ik.data.task_errors(),
        q_ref=q_ref,
        safety=safe,
        fault=fault,
        compute_us=(time.perf_counter_ns() - started) * 1e-3,
    )
    if marks is not None:
        marks[6] = clock()
    return record
