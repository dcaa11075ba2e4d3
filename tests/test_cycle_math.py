"""The compiled cycle math (controllers/cycle_math.py) against its numpy twin
(tests/reference_cycle.py): on random inputs that reach every branch, then on every cycle
of real walks — fig6 (kinematic), fig10 (whole body: IMU, CAN, ankle damping) and the
daemon on its virtual buses — where the compiled results drive the walk."""

from __future__ import annotations

import math
from dataclasses import replace

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from minihumanoid.controllers.ankle_damping import (
    AnkleDampingParams,
    ankle_joint_indices,
    damping_step,
    desired_ankle_torques,
    desired_sole_cops,
)
from minihumanoid.controllers.com_zmp import ComDesired, ComState, com_zmp_params, com_zmp_step
from minihumanoid.controllers.controller import WARM_UP_CYCLES
from minihumanoid.controllers.cycle_math import (
    POLYGON_VERTICES,
    CycleMath,
    ankle_gain_inputs,
    cycle_functions,
    rotation_to_quat_xyzw,
    rotation_to_rpy,
)
from minihumanoid.controllers.estimator import Estimator, Measurement, SoleAnchor, StateEstimate
from minihumanoid.controllers.ik.codegen import function_factories
from minihumanoid.controllers.params import ControllerConfig
from minihumanoid.controllers.safety import safety_filter
from minihumanoid.controllers.support import support_polygon
from minihumanoid.runtime.lockstep import run_scenario
from minihumanoid.runtime.telemetry.recording import read_recording
from minihumanoid.sim.scenarios import BUILTIN
from tests.reference_cycle import assert_close, compared_every_cycle
from tests.test_fault_paths import run_daemon

DT_S = 0.004


@pytest.fixture(scope="module")
def math_(robot) -> CycleMath:
    return CycleMath(robot)


def test_the_cycle_math_is_compiled(math_) -> None:
    assert math_.compiled  # gcc is on every machine this runs on (README); the VM is the fallback


def test_without_a_compiler_casadi_evaluates_the_same_functions(robot, math_) -> None:
    evaluated = [make() for make in function_factories(list(cycle_functions(robot)), None)]
    assert not any(fn.compiled for fn in evaluated)
    _random_case(robot, math_, np.random.default_rng(7), 2)
    for fn, compiled in zip(evaluated, (math_.estimate_fn, math_.command_fn), strict=True):
        compiled()
        fn.inputs[0][:] = compiled.inputs[0]
        fn()
        assert_close(compiled.function.name(), fn.outputs[0], compiled.outputs[0])


def _symbolic(fn, rotation: np.ndarray) -> np.ndarray:
    r = ca.SX.sym("r", 3, 3)
    return np.asarray(ca.Function("f", [r], [fn(r)])(rotation)).ravel()


@pytest.mark.parametrize("seed", range(40))
def test_rotation_conversions_are_pinocchio_s(seed: int) -> None:
    rng = np.random.default_rng(seed)
    angles = rng.uniform(-math.pi, math.pi, 3)
    angles[1] *= (math.pi / 2 - 0.01) / math.pi  # away from gimbal lock (next test)
    if seed % 4 == 1:
        angles[2] = math.pi - 1e-3  # yaw about 180 deg: the quaternion's diagonal branches
    rotation = pin.rpy.rpyToMatrix(*angles)
    assert_close("rpy", _symbolic(rotation_to_rpy, rotation), pin.rpy.matrixToRpy(rotation))
    assert_close("quaternion", _symbolic(rotation_to_quat_xyzw, rotation), pin.Quaternion(rotation).coeffs())


@pytest.mark.parametrize("pitch", [math.pi / 2 - 2e-4, -math.pi / 2 + 5e-4, math.pi / 2])
def test_rpy_at_gimbal_lock_still_describes_the_rotation(pitch: float) -> None:
    """Within 1 mrad of pitch +-90 deg roll and yaw are not unique (Pinocchio and we may
    split them differently; a sole is never there): the angles still give the rotation."""
    rotation = pin.rpy.rpyToMatrix(0.4, pitch, -1.1)
    rpy = _symbolic(rotation_to_rpy, rotation)
    assert rpy[0] == 0.0  # the roll is folded into the yaw
    np.testing.assert_allclose(pin.rpy.rpyToMatrix(*rpy), rotation, atol=2e-3)


def _random_case(robot, math_, rng, trial):  # noqa: ANN001, ANN202
    """Random inputs for both (every coupling, support, weight and ZMP source, with and
    without the IMU and the previous estimate), written to the compiled buffers."""
    q = robot.neutral_q()
    q[7:] += rng.normal(0.0, 0.3, robot.n_joints)
    q[:3] = rng.normal(0.0, 0.5, 3)
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    imu = rng.normal(size=4) * [0.1, 0.1, 1.0, 1.0] if trial % 2 == 0 else None
    w_left = [0.0, 0.5, 1.0, float(rng.uniform())][trial % 4]
    weights = (w_left, 1.0 - w_left)
    anchor = SoleAnchor(tuple(rng.normal(0, 1, 3)), tuple(rng.normal(0, 1, 3)), weights)
    previous = None
    if trial % 3:
        previous = StateEstimate(
            q, None, None, ComState(rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3)), None, None
        )
    tau = rng.normal(0.0, 1.0, robot.n_joints)
    measurement = Measurement(q, np.zeros(robot.n_joints), tau, imu)
    cutoff = None if trial % 5 == 0 else 5.0
    tree = ControllerConfig(
        K=tuple(rng.uniform(0, 300, 3)),
        C=tuple(rng.uniform(0, 50, 3)),
        coupling=("vlf", "reset", "none")[trial % 3],
        vlf_z_above_scale=(1.0, 0.0, 0.4, 1.0, 0.7)[trial % 5],  # symmetric, one-sided, asymmetric
    )
    params = com_zmp_params(tree, robot.mass_kg)
    ankle = AnkleDampingParams(zmp_source=("model", "plan")[trial % 2], gain_scale_roll=0.5)
    u = math_.estimate_in
    u["q"][:] = q
    u["use_imu"][0] = imu is not None
    if imu is not None:
        u["imu_xyzw"][:] = imu
    u["anchor_left"][:], u["anchor_right"][:], u["weights"][:] = (
        anchor.left_xy_yaw,
        anchor.right_xy_yaw,
        weights,
    )
    u["has_prev"][0] = previous is not None
    if previous is not None:
        u["prev_com"][:], u["prev_com_velocity"][:] = previous.com.position_m, previous.com.velocity_m_s
    u["filter"][0] = cutoff is not None
    u["alpha"][0] = 1.0 - math.exp(-2.0 * math.pi * 5.0 * DT_S)
    u["dt"][0] = DT_S
    reference = Estimator(robot, cutoff).estimate(
        measurement, previous, DT_S, anchor if imu is not None else None
    )
    com = reference.com.position_m
    model = ComState(com + rng.normal(0, 0.03, 3), rng.normal(0, 0.1, 3))
    left_xy = com[:2] + rng.normal(0, 0.05, 2)
    right_xy = left_xy + [0.0, -0.1] + rng.normal(0, 0.02, 2)
    yaws = rng.normal(0, 0.3, 2)
    support = ("left", "right", "double", "double")[trial % 4]
    polygon = support_polygon(support, left_xy, yaws[0], right_xy, yaws[1], robot.sole_size_m[:2])
    # every other case close to the plan (the ZMP stays in S), the others far (projected)
    spread = (0.03, 0.0005)[trial % 2]
    zmp = {"left": left_xy, "right": right_xy, "double": (left_xy + right_xy) / 2}[support]
    desired = ComDesired(
        com + rng.normal(0, spread, 3),
        reference.com.velocity_m_s + rng.normal(0, spread, 3),
        zmp + rng.normal(0, spread * 2, 2),
        6.0,
    )
    padded = np.vstack([polygon] + [polygon[:1]] * (POLYGON_VERTICES - len(polygon)))
    u["model_p"][:], u["model_v"][:] = model.position_m, model.velocity_m_s
    u["desired_p"][:], u["desired_v"][:] = desired.position_m, desired.velocity_m_s
    u["desired_zmp"][:], u["zeta"][0] = desired.zmp_m, desired.zeta_rad_s
    u["polygon"][:] = padded.ravel()
    u["poles"][:], u["w_z"][0] = params.pole_factors, params.vertical_bandwidth_rad_s
    u["stiffness"][:], u["damping"][:], u["latency"][0] = params.K, params.C, 0.0
    u["vlf"][0], u["reset"][0] = params.coupling == "vlf", params.coupling == "reset"
    u["vlf_z_above"][0] = params.vlf_z_above_scale
    u["ankle_soles"][:] = (*left_xy, yaws[0], *right_xy, yaws[1])
    u["zmp_from_plan"][0] = ankle.zmp_source == "plan"
    u["ankle_gains"][:] = ankle_gain_inputs(ankle)
    offsets = rng.normal(0.0, 0.05, 4)
    u["ankle_offsets"][:], u["tau"][:] = offsets, tau
    step = com_zmp_step(params, model, reference.com, desired, polygon, DT_S)
    cops = desired_sole_cops(
        (left_xy, right_xy),
        tuple(yaws),
        weights,
        step.zmp_ref_m if ankle.zmp_source == "model" else desired.zmp_m,
        robot.sole_size_m[:2],
        ankle.cop_margin,
    )
    indices = ankle_joint_indices(robot)
    forces = (weights[0] * step.fz_ref_n, weights[1] * step.fz_ref_n)
    tau_des = desired_ankle_torques(robot, robot.pin_model.createData(), reference.q, cops, forces, indices)
    new_offsets = damping_step(ankle, offsets.copy(), tau_des, tau[indices], weights, DT_S)
    return reference, step, new_offsets


@pytest.mark.parametrize("block", range(6))
def test_the_estimate_and_model_call_is_the_numpy_code_on_random_inputs(robot, math_, block: int) -> None:
    rng = np.random.default_rng(block)
    inside = outside = 0
    for trial in range(60):
        reference, step, offsets = _random_case(robot, math_, rng, trial)
        math_.estimate_fn()
        y = math_.estimate_result()
        assert_close("q", y["q"], reference.q)
        assert_close("com", y["com"], reference.com.position_m)
        assert_close("com velocity", y["com_velocity"], reference.com.velocity_m_s)
        assert_close("left sole", y["left_sole"], reference.left_sole)
        assert_close("right sole", y["right_sole"], reference.right_sole)
        assert_close("ref p_G", y["model_p"], step.state.position_m)
        assert_close("ref dp_G", y["model_v"], step.state.velocity_m_s)
        assert_close("p~_Z", y["zmp_cmd"], step.zmp_cmd_m)
        assert_close("ref p_Z", y["zmp_ref"], step.zmp_ref_m)
        assert_close("f~_z, ref f_z", [*y["fz_cmd"], *y["fz_ref"]], [step.fz_cmd_n, step.fz_ref_n])
        assert_close("u_t", y["vlf_accel"], step.vlf_accel_m_s2)
        assert_close("ref ddp_G", y["acceleration"], step.acceleration_m_s2)
        assert_close("gap", y["gap"], [math.dist(step.state.position_m, reference.com.position_m)])
        assert_close("ankle offsets", y["ankle_offsets"], offsets)
        projected = bool(np.any(step.zmp_ref_m != step.zmp_cmd_m))
        inside, outside = inside + (not projected), outside + projected
    assert inside and outside  # (10) both ways: the ZMP kept and projected onto S


@pytest.mark.parametrize("block", range(3))
def test_the_command_call_is_the_safety_filter(robot, math_, block: int) -> None:
    rng = np.random.default_rng(100 + block)
    indices = ankle_joint_indices(robot)
    outcomes = set()
    for trial in range(100):
        q_ik = robot.neutral_q()
        q_ik[7:] += rng.normal(0.0, (0.003, 0.5)[trial % 2], robot.n_joints)
        if trial % 7 == 0:
            q_ik[7 + trial % robot.n_joints] = (np.nan, np.inf, -np.inf)[trial % 3]
        q_prev = robot.neutral_q()[7:] + rng.normal(0.0, 0.01, robot.n_joints)
        offsets = rng.normal(0.0, 0.02, 4)
        u = math_.command_in
        u["q_ref"][:], u["ankle_offsets"][:], u["q_prev"][:], u["dt"][0] = q_ik[7:], offsets, q_prev, DT_S
        math_.command_fn()
        _, q_cmd, clamped, rejected = math_.command_result()  # (what command_targets reads)
        q_ref = q_ik[7:].copy()
        q_ref[indices] += offsets
        expected = safety_filter(robot, q_ref, q_prev, DT_S)
        assert (rejected, clamped) == (expected.rejected, expected.clamped)
        np.testing.assert_array_equal(q_cmd, expected.q_cmd)  # min/max: exact
        assert np.isfinite(q_cmd).all()
        outcomes.add((expected.rejected, expected.clamped))
    assert outcomes == {(True, False), (False, True), (False, False)}


def test_fig6_every_cycle_compiled_equals_numpy(tmp_path, monkeypatch) -> None:
    with compared_every_cycle(monkeypatch) as seen:
        summary = run_scenario(BUILTIN["fig6"], tmp_path / "fig6.mcap")
    assert summary.fault is None and seen.cycles == summary.cycles == 2501
    assert seen.commands == seen.cycles and seen.imu_cycles == 0
    x = read_recording(tmp_path / "fig6.mcap").column("com", "actual")[:, 0]
    assert x[-1] - x[0] > 0.8  # and the walk is fig6's (docs: +0.93 m)


def test_fig10_every_cycle_compiled_equals_numpy(tmp_path, monkeypatch) -> None:
    with compared_every_cycle(monkeypatch) as seen:
        summary = run_scenario(replace(BUILTIN["fig10"], duration_s=3.0), tmp_path / "fig10.mcap")
    assert summary.fault is None and seen.cycles == summary.cycles == 751
    assert seen.imu_cycles == seen.cycles and seen.damped_cycles == seen.cycles


def test_the_daemon_every_cycle_compiled_equals_numpy(tmp_path, monkeypatch) -> None:
    with compared_every_cycle(monkeypatch) as seen:
        result, daemon, _ = run_daemon(tmp_path, lambda *_: None)
    assert result.exit_code == 0, result.reason
    # every cycle of the 3 s walk (750 periods) compared; comparing doubles a cycle's compute,
    # and where that overruns (a slow machine ran 495; one 5x slower would run ~200) the loop
    # skips deadlines, as it should; the steps of the warm-up before the loop, and the
    # throwaway steps of realtime.prewarm_us (robot.toml's) between its cycles, are compared too
    # (how many ran depends on the machine: one after an overrun, or woken late, is skipped;
    # each that ran stepped, the first wait's too: from the controller's initial state; and
    # one more before the loop, whose record warms the publish phase's code)
    prewarms = daemon.clock.prewarms
    shadow_steps = seen.cycles - result.cycles - WARM_UP_CYCLES
    assert result.cycles >= 100 and shadow_steps == prewarms + 1
    assert prewarms + daemon.clock.prewarms_skipped >= 1  # (armed: of ~1000 waits, one had its lead)
    assert seen.imu_cycles == seen.cycles
