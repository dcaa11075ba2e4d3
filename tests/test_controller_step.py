"""The controller's step is pure (DESIGN §2, issue 14): its command and record are a
function of the controller, the measurement, the gait command, the time and the period —
no robot, no clock, no I/O. The loop (``runtime/cycle.py``) reads, steps and writes."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from minihumanoid.controllers.controller import Controller, ControllerConfig, step, warm_up
from minihumanoid.controllers.estimator import Measurement
from minihumanoid.controllers.gait import GaitCommand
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
            assert not hold_record.safety.clamped and hold_record.fault is None
            assert held.state.gait is state.gait  # the generator did not move: not a cycle on
            np.testing.assert_array_equal(held.state.model.position_m, state.model.position_m)
            np.testing.assert_array_equal(held.state.model.velocity_m_s, state.model.velocity_m_s)
            np.testing.assert_array_equal(
                held.state.estimate.com.velocity_m_s, state.estimate.com.velocity_m_s
            )
    assert np.abs(sent[-1] - sent[0]).max() > 0.05  # it walked: the commands are not a standstill
