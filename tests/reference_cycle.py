"""The numpy twin of the compiled cycle math (controllers/cycle_math.py), for the tests:
the same inputs through ``Estimator``, ``com_zmp_step``, the ankle damping functions and
``safety_filter``, and a check that compares both on every cycle of a real walk."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import pytest

from minihumanoid.controllers import controller
from minihumanoid.controllers.ankle_damping import damping_step, desired_ankle_torques, desired_sole_cops
from minihumanoid.controllers.com_zmp import ComState, com_zmp_step
from minihumanoid.controllers.estimator import Estimator, Measurement, SoleAnchor
from minihumanoid.controllers.gait import sole_load_weights
from minihumanoid.controllers.safety import safety_filter

# the compiled and the numpy code differ in the order of floating-point operations only
RTOL = ATOL = 1e-9


def reference_estimate_and_model(ctrl: controller.Controller, measurement: Measurement, gait, dt_s: float):  # noqa: ANN001, ANN201
    """What ``controller.estimate_and_model`` computes, in numpy: (estimate, step, gap, offsets)."""
    state, config, robot = ctrl.state, ctrl.config, ctrl.robot
    weights = sole_load_weights(state.gait)
    anchor = None
    if measurement.imu_orientation_xyzw is not None:
        left, right = state.gait.left, state.gait.right
        anchor = SoleAnchor((left.x, left.y, left.yaw), (right.x, right.y, right.yaw), weights)
    estimator = Estimator(robot, config.com_velocity_cutoff_hz)
    estimate = estimator.estimate(measurement, state.estimate, dt_s, anchor)
    tau = config.latency_compensation_s
    com = estimate.com
    actual = com if tau == 0.0 else ComState(com.position_m + com.velocity_m_s * tau, com.velocity_m_s)
    step = com_zmp_step(
        ctrl.com_params, state.model, actual, gait.desired, controller.support_region(ctrl, gait), dt_s
    )
    gap = math.dist(step.state.position_m.tolist(), estimate.com.position_m.tolist())
    offsets = None
    params = config.ankle_damping
    if params is not None:
        cops = desired_sole_cops(
            (gait.left_sole_m[:2], gait.right_sole_m[:2]),
            (gait.left_yaw_rad, gait.right_yaw_rad),
            weights,
            step.zmp_ref_m if params.zmp_source == "model" else gait.desired.zmp_m,
            robot.sole_size_m[:2],
            params.cop_margin,
        )
        forces = (weights[0] * step.fz_ref_n, weights[1] * step.fz_ref_n)
        data = robot.pin_model.createData()
        tau_des = desired_ankle_torques(robot, data, estimate.q, cops, forces, ctrl.ankle_indices)
        tau_meas = np.asarray(measurement.tau_joints_nm)[ctrl.ankle_indices]
        offsets = damping_step(params, state.ankle_offsets.copy(), tau_des, tau_meas, weights, dt_s)
    return estimate, step, gap, offsets


def reference_command(ctrl: controller.Controller, q_ik: np.ndarray, ankle_offsets, dt_s: float):  # noqa: ANN001, ANN201
    """What ``controller.command_targets`` computes, in numpy: (q_ref, SafetyResult)."""
    q_ref = np.array(q_ik, dtype=float)
    if ankle_offsets is not None:
        q_ref[7 + ctrl.ankle_indices] += ankle_offsets
    return q_ref, safety_filter(ctrl.robot, q_ref[7:], ctrl.state.q_cmd, dt_s)


def assert_close(name: str, compiled: object, reference: object) -> None:
    np.testing.assert_allclose(
        np.asarray(compiled, dtype=float),
        np.asarray(reference, dtype=float),
        rtol=RTOL,
        atol=ATOL,
        err_msg=name,
    )


@dataclass
class Comparison:
    """How many cycles (and commands) were compared, the largest difference seen."""

    cycles: int = 0
    commands: int = 0
    max_abs: float = 0.0
    imu_cycles: int = 0
    damped_cycles: int = 0

    def note(self, name: str, compiled: object, reference: object) -> None:
        a, b = np.asarray(compiled, dtype=float), np.asarray(reference, dtype=float)
        if a.size and np.isfinite(b).all():
            self.max_abs = max(self.max_abs, float(np.max(np.abs(a - b))))
        assert_close(name, a, b)


@contextmanager
def compared_every_cycle(monkeypatch: pytest.MonkeyPatch) -> Iterator[Comparison]:
    """Inside: every cycle's compiled calls also run through the numpy twin on the same
    inputs, and must agree (the compiled results drive the walk)."""
    seen = Comparison()
    compiled_estimate, compiled_command = controller.estimate_and_model, controller.command_targets

    def estimate_and_model(ctrl, measurement, gait, dt_s):  # noqa: ANN001, ANN202
        expected = reference_estimate_and_model(ctrl, measurement, gait, dt_s)
        got = compiled_estimate(ctrl, measurement, gait, dt_s)
        estimate, step, gap, offsets = got
        ref_estimate, ref_step, ref_gap, ref_offsets = expected
        seen.note("q", estimate.q, ref_estimate.q)
        seen.note("com", estimate.com.position_m, ref_estimate.com.position_m)
        seen.note("com velocity", estimate.com.velocity_m_s, ref_estimate.com.velocity_m_s)
        seen.note("left sole", estimate.left_sole, ref_estimate.left_sole)
        seen.note("right sole", estimate.right_sole, ref_estimate.right_sole)
        seen.note("ref p_G", step.state.position_m, ref_step.state.position_m)
        seen.note("ref dp_G", step.state.velocity_m_s, ref_step.state.velocity_m_s)
        seen.note("p~_Z", step.zmp_cmd_m, ref_step.zmp_cmd_m)
        seen.note("ref p_Z", step.zmp_ref_m, ref_step.zmp_ref_m)
        seen.note("f~_z", step.fz_cmd_n, ref_step.fz_cmd_n)
        seen.note("ref f_z", step.fz_ref_n, ref_step.fz_ref_n)
        seen.note("u_t", step.vlf_accel_m_s2, ref_step.vlf_accel_m_s2)
        seen.note("ref ddp_G", step.acceleration_m_s2, ref_step.acceleration_m_s2)
        seen.note("gap", gap, ref_gap)
        if ref_offsets is not None:
            seen.note("ankle offsets", offsets, ref_offsets)
            seen.damped_cycles += 1
        seen.cycles += 1
        seen.imu_cycles += measurement.imu_orientation_xyzw is not None
        return got

    def command_targets(ctrl, q_ik, ankle_offsets, dt_s):  # noqa: ANN001, ANN202
        ref_q, ref_safe = reference_command(ctrl, q_ik, ankle_offsets, dt_s)
        q_ref, safe = compiled_command(ctrl, q_ik, ankle_offsets, dt_s)
        assert (safe.rejected, safe.clamped) == (ref_safe.rejected, ref_safe.clamped)
        seen.note("q_cmd", safe.q_cmd, ref_safe.q_cmd)
        if not ref_safe.rejected:
            seen.note("q_ref", q_ref, ref_q)
        seen.commands += 1
        return q_ref, safe

    with monkeypatch.context() as patch:
        patch.setattr(controller, "estimate_and_model", estimate_and_model)
        patch.setattr(controller, "command_targets", command_targets)
        yield seen
