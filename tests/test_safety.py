"""Safety filter and faults: NaN never reaches a servo; a runaway model sends nothing new."""

from __future__ import annotations

import numpy as np

import minihumanoid.controllers.controller as controller
from minihumanoid.controllers.controller import Controller, ControllerConfig, JointCommand
from minihumanoid.controllers.gait import GaitCommand
from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.safety import MODEL_DIVERGENCE_LIMIT_M, model_divergence, safety_filter
from minihumanoid.drivers.faults import FaultCode
from minihumanoid.runtime.cycle import PHASES, run_cycle
from minihumanoid.runtime.telemetry.frames import EventDetector
from minihumanoid.sim.kinematic import KinematicRobot


def test_safety_filter_limits_rates_and_rejects_nan(robot: RobotModel, nominal_q: np.ndarray) -> None:
    previous = nominal_q[7:].copy()
    dt = 0.004
    nan = previous.copy()
    nan[3] = np.nan
    rejected = safety_filter(robot, nan, previous, dt)
    assert (
        rejected.rejected is True and rejected.clamped is False and np.array_equal(rejected.q_cmd, previous)
    )
    jump = previous + 1.0  # far beyond v_max dt and, for some joints, beyond the limits
    limited = safety_filter(robot, jump, previous, dt)
    assert limited.clamped is True and limited.rejected is False
    assert np.all(np.abs(limited.q_cmd - previous) <= robot.velocity_limit_rad_s * dt + 1e-12)
    assert np.all(limited.q_cmd >= robot.q_lower_rad) and np.all(limited.q_cmd <= robot.q_upper_rad)
    fine = safety_filter(robot, previous + 1e-4, previous, dt)
    assert not fine.clamped and np.allclose(fine.q_cmd, previous + 1e-4)


def test_model_divergence_fault() -> None:
    here = np.array([0.0, 0.0, 0.26])
    assert model_divergence(here, 0.01) is None
    assert model_divergence(here, MODEL_DIVERGENCE_LIMIT_M + 0.01) == (
        "COM-ZMP model diverged: |ref p_G - p_G| = 0.260 m > 0.25 m"
    )
    # exactly at the limit is not yet a divergence (0.25 is exact in binary)
    assert model_divergence(here, MODEL_DIVERGENCE_LIMIT_M) is None
    assert model_divergence(np.array([np.nan, 0.0, 0.26]), 0.0) == "COM-ZMP model state is not finite"
    assert model_divergence(np.array([0.0, np.inf, 0.26]), 0.0) == "COM-ZMP model state is not finite"


class _RecordingRobot(KinematicRobot):
    """The kinematic robot, remembering every joint command it was sent."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().__init__(*args, **kwargs)
        self.sent: list[np.ndarray] = []

    def write(self, t_s: float, period_s: float, command: JointCommand) -> None:
        self.sent.append(np.array(command.q_joints_rad))
        super().write(t_s, period_s, command)


def _cycle(ctrl: Controller, sim: _RecordingRobot, command: GaitCommand, k: int):  # noqa: ANN202
    """One cycle of the loop (read, step, write) at cycle ``k``: its record."""
    dt = ctrl.config.dt_s
    return run_cycle(ctrl, sim, command, k * dt, dt, np.zeros(len(PHASES) + 1, dtype=np.int64))


def test_a_nan_reference_never_reaches_the_robot(
    robot: RobotModel, nominal_q: np.ndarray, monkeypatch
) -> None:  # noqa: ANN001
    config = ControllerConfig()
    ctrl = Controller(robot, config, nominal_q)
    sim = _RecordingRobot(robot, nominal_q)
    detector = EventDetector()
    command = GaitCommand(vx_m_s=0.1)
    for k in range(20):
        detector.events(_cycle(ctrl, sim, command, k))
    real_solve = controller.solve_ik

    def poisoned(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        result, q_ref = real_solve(*args, **kwargs)
        q_ref = q_ref.copy()
        q_ref[7 + robot.joint_index("left_knee")] = np.nan
        return result, q_ref

    monkeypatch.setattr(controller, "solve_ik", poisoned)
    before = sim.sent[-1].copy()
    record = _cycle(ctrl, sim, command, 20)
    events = detector.events(record)
    assert record.safety.rejected
    assert np.isfinite(sim.sent[-1]).all() and np.array_equal(sim.sent[-1], before)  # held
    # and the documented fault: the run stops there, safely
    assert record.fault is not None and record.fault.code == FaultCode.IK_NON_FINITE
    assert str(record.fault) == "the IK's joint reference is not finite (left_knee)"
    assert any(e.kind == "safety" and e.level == "error" for e in events)


def test_a_fault_sends_nothing_new(robot: RobotModel, nominal_q: np.ndarray) -> None:
    config = ControllerConfig()
    ctrl = Controller(robot, config, nominal_q)
    sim = _RecordingRobot(robot, nominal_q)
    for k in range(10):
        _cycle(ctrl, sim, GaitCommand(vx_m_s=0.1), k)
    # the model runs away (as with coupling none at the limit): move it 0.5 m off
    state = ctrl.state
    ctrl.state = type(state)(
        gait=state.gait,
        model=type(state.model)(state.model.position_m + [0.0, 0.0, 0.5], state.model.velocity_m_s),
        estimate=state.estimate,
        q_cmd=state.q_cmd,
    )
    before = sim.sent[-1].copy()
    record = _cycle(ctrl, sim, GaitCommand(vx_m_s=0.1), 10)
    assert record.fault is not None and record.fault.code is FaultCode.MODEL_DIVERGED, repr(record.fault)
    assert np.array_equal(sim.sent[-1], before)  # the last command holds
