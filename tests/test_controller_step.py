"""The controller's step is pure (DESIGN §2, issue 14): its command and record are a
function of the controller, the measurement, the gait command, the time and the period —
no robot, no clock, no I/O. The loop (``runtime/cycle.py``) reads, steps and writes."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from minihumanoid.controllers.controller import Controller, ControllerConfig, shadow_step, step, warm_up
from minihumanoid.controllers.estimator import Measurement
from minihumanoid.controllers.gait import GaitCommand, GaitPhase
from minihumanoid.controllers.ik.solver import IkStatus
from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.runtime.cycle import PHASES, run_cycle
from minihumanoid.sim.kinematic import KinematicRobot

CYCLES = 150


class _ReadLog(KinematicRobot):
    """The kinematic robot, keeping every measurement it handed the loop."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().__init__(*args, **kwargs)
        self.measured: list[Measurement] = []

    def read(self, t_s: float, period_s: float) -> Measurement:
        measurement = super().read(t_s, period_s)
        self.measured.append(measurement)
        return measurement


def test_the_step_alone_reproduces_the_loop_from_its_measurements(
    robot: RobotModel, nominal_q: np.ndarray
) -> None:
    """A walk run by the loop against the kinematic robot, then the same measurements fed
    to ``step`` of a second controller with no robot, slowly and with an uneven period
    where the loop had one: the same commands, to the bit, and the record's time is the
    one given."""
    config = ControllerConfig()
    dt = config.dt_s
    command = GaitCommand(vx_m_s=0.1)
    periods = [dt * (3 if k == 60 else 1) for k in range(CYCLES)]  # one skipped deadline
    looped, robot_io = Controller(robot, config, nominal_q), _ReadLog(robot, nominal_q)
    marks = np.zeros(len(PHASES) + 1, dtype=np.int64)
    sent = []
    for k, period_s in enumerate(periods):
        record = run_cycle(looped, robot_io, command, k * dt, period_s, marks)
        assert record.fault is None, record.fault
        sent.append(record.safety.q_cmd.copy())
    assert np.all(np.diff(marks) >= 0)  # the loop timed read, step and write
    stepped = Controller(robot, config, nominal_q)
    for k, (measurement, period_s) in enumerate(zip(robot_io.measured, periods, strict=True)):
        if k % 50 == 0:
            time.sleep(0.02)  # the wall clock moves on: the step does not see it
        joint_command, record = step(stepped, measurement, command, k * dt, period_s)
        np.testing.assert_array_equal(joint_command.q_joints_rad, sent[k], err_msg=f"cycle {k}")
        assert record.t_s == k * dt
    # and the walk moved the robot: the commands are not a standstill
    assert np.abs(sent[-1] - sent[0]).max() > 0.05
    np.testing.assert_array_equal(stepped.state.q_cmd, looped.state.q_cmd)


def test_a_warm_up_before_the_loop_changes_nothing_the_loop_computes(
    robot: RobotModel, nominal_q: np.ndarray
) -> None:
    """``warm_up`` (the step's first-use costs paid before the first period) steps a
    throwaway controller; what it leaves behind — the generator's memoised plans, the
    interpreter's warm code — must not change a single bit of the loop's walk."""
    from minihumanoid.controllers import gait

    config = ControllerConfig()
    height_m = GaitCommand().height_m
    # as the warm-up steps (stand, then walk): the plans it memoised are the ones looked up
    stand, walking = GaitCommand(height_m=height_m, mode="stand"), GaitCommand(height_m=height_m, vx_m_s=0.05)

    def walk(warm: bool = False) -> list[np.ndarray]:
        ctrl, robot_io = Controller(robot, config, nominal_q), KinematicRobot(robot, nominal_q)
        if warm:  # as the daemon: the loop's controller built, then the warm-up
            warm_up(robot, config, nominal_q, height_m)
            assert gait._preview.cache_info().currsize > 0  # it planned, and the plans are kept
            nonlocal misses
            misses = gait._preview.cache_info().misses
        marks = np.zeros(len(PHASES) + 1, dtype=np.int64)
        out = []
        for k in range(CYCLES):
            command = stand if k < 10 else walking
            record = run_cycle(ctrl, robot_io, command, k * config.dt_s, config.dt_s, marks)
            out.append(np.concatenate((record.safety.q_cmd, record.com.state.position_m, record.q_ref)))
        return out

    misses = 0
    for memo in (gait._preview, gait._preview_dcm):
        memo.cache_clear()
    cold = walk()
    cold_misses = gait._preview.cache_info().misses
    for memo in (gait._preview, gait._preview_dcm):
        memo.cache_clear()
    warm = walk(warm=True)
    # the walk found what the warm-up planned: fewer plans of its own
    assert gait._preview.cache_info().misses - misses < cold_misses
    for k, (a, b) in enumerate(zip(cold, warm, strict=True)):
        np.testing.assert_array_equal(a, b, err_msg=f"cycle {k}")


def test_a_measurement_that_says_the_robot_is_not_answering_holds_the_plan(
    robot: RobotModel, nominal_q: np.ndarray
) -> None:
    """Cycles whose measurement says the robot is not answering (a bus silent: a stall of
    the bus or of the robot side) hold the plan: the last command goes out again, the
    record says ``held``, and the walk then goes on as if those cycles had never run —
    every later command the same, to the bit, as a walk without them. The servos did not
    follow meanwhile, so a plan that moved on would be where the robot is not."""
    config = ControllerConfig()
    dt = config.dt_s
    command = GaitCommand(vx_m_s=0.1)
    plain, plain_io = Controller(robot, config, nominal_q), KinematicRobot(robot, nominal_q)
    held, held_io = Controller(robot, config, nominal_q), KinematicRobot(robot, nominal_q)
    holds = {40: 3, 61: 1, 62: 6, 100: 12}  # after these cycles, this many held ones
    sent = []
    for k in range(CYCLES):
        measured = plain_io.read(k * dt, dt)
        joint_command, record = step(plain, measured, command, k * dt, dt)
        plain_io.write(k * dt, dt, joint_command)
        measured = held_io.read(k * dt, dt)
        held_command, held_record = step(held, measured, command, k * dt, dt)
        held_io.write(k * dt, dt, held_command)
        np.testing.assert_array_equal(
            held_command.q_joints_rad, joint_command.q_joints_rad, err_msg=f"cycle {k}"
        )
        np.testing.assert_array_equal(held_record.com.state.position_m, record.com.state.position_m)
        assert held_record.ik.status != IkStatus.HELD
        sent.append(joint_command.q_joints_rad.copy())
        last, state = held_command.q_joints_rad.copy(), held.state
        for _ in range(holds.get(k, 0)):
            stale = replace(measured, answered=False)  # no reply: the driver's values stay the last
            hold_command, hold_record = step(held, stale, command, k * dt, dt)
            held_io.write(k * dt, dt, hold_command)
            np.testing.assert_array_equal(hold_command.q_joints_rad, last)
            assert hold_record.ik.status == IkStatus.HELD and hold_record.ik.iterations == 0
            assert hold_record.ik.solve_us == 0.0 and hold_record.ik.relaxed == 0  # nothing solved
            assert hold_record.safety.clamped is False and hold_record.safety.rejected is False
            assert hold_record.fault is None
            assert held.state.gait is state.gait  # the generator did not move: not a cycle on
            np.testing.assert_array_equal(held.state.model.position_m, state.model.position_m)
            np.testing.assert_array_equal(held.state.model.velocity_m_s, state.model.velocity_m_s)
            np.testing.assert_array_equal(
                held.state.estimate.com.velocity_m_s, state.estimate.com.velocity_m_s
            )
    assert np.abs(sent[-1] - sent[0]).max() > 0.05  # it walked: the commands are not a standstill


def test_the_ankle_damping_s_offsets_go_out_on_the_ik_s_ankles_and_hold_on_a_fault(
    robot: RobotModel, nominal_q: np.ndarray
) -> None:
    """With the whole body's settings (ankle damping on): each cycle's reference is the IK's
    joints with the damping's new offsets added on the ankles (and nowhere else), and they
    are the offsets the state carries on. A cycle that faults (the model run away) keeps the
    offsets as they were, sends the last command again and the measured base with it, and
    its record says the filter neither clamped nor rejected anything."""
    from minihumanoid.controllers.params import resolve
    from minihumanoid.drivers.faults import FaultCode

    config = resolve("whole_body")
    assert config.ankle_damping is not None
    ctrl, robot_io = Controller(robot, config, nominal_q), KinematicRobot(robot, nominal_q)
    command, dt = GaitCommand(vx_m_s=0.1), config.dt_s
    ankles = 7 + ctrl.ankle_indices
    others = np.setdiff1d(np.arange(7, robot.nq), ankles)
    largest = 0.0
    for k in range(60):
        measurement = robot_io.read(k * dt, dt)
        joint_command, record = step(ctrl, measurement, command, k * dt, dt)
        robot_io.write(k * dt, dt, joint_command)
        q_ik, offsets = ctrl.ik.q.copy(), ctrl.state.ankle_offsets
        np.testing.assert_allclose(record.q_ref[ankles], q_ik[ankles] + offsets, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(record.q_ref[others], q_ik[others])
        largest = max(largest, float(np.abs(offsets).max()))
    # the kinematic robot measures no torque: the law moves the offsets (the test is not vacuous)
    assert largest > 1e-4, largest
    # the model runs away: the cycle faults
    state = ctrl.state
    away = replace(state.model, position_m=state.model.position_m + [0.0, 0.0, 0.5])
    ctrl.state = replace(state, model=away)
    measurement = robot_io.read(60 * dt, dt)
    joint_command, record = step(ctrl, measurement, command, 60 * dt, dt)
    assert record.fault is not None and record.fault.code is FaultCode.MODEL_DIVERGED, repr(record.fault)
    np.testing.assert_array_equal(ctrl.state.ankle_offsets, state.ankle_offsets)
    np.testing.assert_array_equal(joint_command.q_joints_rad, state.q_cmd)
    np.testing.assert_array_equal(joint_command.base_q, measurement.q[:7])
    assert record.safety.clamped is False and record.safety.rejected is False


def test_a_reference_the_safety_filter_clamps_is_sent_clamped_and_the_record_says_so(
    robot: RobotModel, nominal_q: np.ndarray, monkeypatch
) -> None:
    """An IK reference that jumps (a knee 0.5 rad in one period) goes out at the filter's
    rate, and the cycle's record says it was clamped; the cycles before it were not."""
    from minihumanoid.controllers import controller

    config = ControllerConfig()
    ctrl, robot_io = Controller(robot, config, nominal_q), KinematicRobot(robot, nominal_q)
    command, dt = GaitCommand(vx_m_s=0.1), config.dt_s
    knee = 7 + robot.joint_index("left_knee")
    real_solve = controller.solve_ik
    jump_at = 30

    def jumping(ctrl_: Controller, *args):  # noqa: ANN002, ANN202
        result, q_ik = real_solve(ctrl_, *args)
        if k == jump_at:
            q_ik = q_ik.copy()
            q_ik[knee] += 0.5
        return result, q_ik

    monkeypatch.setattr(controller, "solve_ik", jumping)
    for k in range(jump_at + 3):
        before = ctrl.state.q_cmd.copy()
        measurement = robot_io.read(k * dt, dt)
        joint_command, record = step(ctrl, measurement, command, k * dt, dt)
        robot_io.write(k * dt, dt, joint_command)
        assert record.fault is None and not record.safety.rejected
        if k == jump_at:
            assert record.safety.clamped is True
            # on its way, held back to the filter's rate: far short of the jump
            assert before[knee - 7] < joint_command.q_joints_rad[knee - 7] < record.q_ref[knee] - 0.4
        elif k in (jump_at - 1, jump_at - 2):
            assert record.safety.clamped is False


def test_a_shadow_step_before_each_cycle_leaves_the_walk_to_the_bit(
    robot: RobotModel, nominal_q: np.ndarray
) -> None:
    """``realtime.prewarm_us``'s throwaway step (``shadow_step``, on ``warm_up``'s
    controller) between the cycles of a walk: every command and record the same to the bit
    as without it — the shadow reads the real controller and writes only its own — and the
    shadow did step, from the real controller's state, in its phase."""
    config = ControllerConfig()
    dt = config.dt_s
    command = GaitCommand(vx_m_s=0.1)
    marks = np.zeros(len(PHASES) + 1, dtype=np.int64)

    def walk(shadow: Controller | None) -> list[np.ndarray]:
        ctrl, robot_io = Controller(robot, config, nominal_q), KinematicRobot(robot, nominal_q)
        out, apart_rad = [], []
        for k in range(2 * CYCLES):
            if shadow is not None:
                shadow_step(shadow, ctrl, command)
            record = run_cycle(ctrl, robot_io, command, k * dt, dt, marks)
            out.append(np.concatenate((record.safety.q_cmd, record.com.state.position_m, record.q_ref)))
            if shadow is not None:  # it stepped what the real step then did, nearly (the first too)
                assert shadow.state.gait.cycles_in_phase == ctrl.state.gait.cycles_in_phase
                apart_rad.append(np.abs(shadow.state.q_cmd - record.safety.q_cmd).max())
        assert ctrl.state.gait.phase is not GaitPhase.STAND  # (the walk got going)
        if shadow is not None:
            assert 0.0 < max(apart_rad) < 1e-3  # its own measurement, the estimated one
        return out

    plain = walk(None)
    shadow = warm_up(robot, config, nominal_q, 0.26, cycles=2)
    shadowed = walk(shadow)
    assert all(np.array_equal(a, b) for a, b in zip(plain, shadowed, strict=True))
