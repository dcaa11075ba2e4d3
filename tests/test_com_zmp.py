"""The COM-ZMP model, feedback, constraints and VLF (paper eqs. 1-14)."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from minihumanoid.controllers.com_zmp import (
    GRAVITY_M_S2,
    ComDesired,
    ComState,
    ComZmpParams,
    com_zmp_params,
    com_zmp_step,
    constrain,
    horizontal_gains,
    model_acceleration,
    pendulum_zeta,
    vlf_acceleration,
    zmp_feedback,
)
from minihumanoid.controllers.params import ControllerConfig, resolve
from minihumanoid.controllers.support import (
    contains,
    convex_hull,
    nearest_point,
    sole_corners,
    support_polygon,
)

MASS = 3.94
DT = 0.001
BIG_SUPPORT = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def _params(mass_kg: float = MASS, **tree: object) -> ComZmpParams:
    """The model's parameters of a tree with ``tree`` changed (the paper's defaults else)."""
    return com_zmp_params(ControllerConfig(**tree), mass_kg)


def _desired(z: float = 0.26, x: float = 0.0) -> ComDesired:
    return ComDesired(np.array([x, 0.0, z]), np.zeros(3), np.array([x, 0.0]), pendulum_zeta(z))


def test_pole_placement_gives_the_designed_closed_loop() -> None:
    """Robot = model (perfect tracking): the x error decays with poles -q1 zeta, -q2 zeta."""
    q1, q2 = 1.0, 2.0
    params = _params(pole_factors=(q1, q2), coupling="none")
    k, c = horizontal_gains(params, pendulum_zeta(0.26))
    assert 1 + k < 0 and c < 0  # the stability condition of the paper's sign convention
    zeta = pendulum_zeta(0.26)
    state = ComState(np.array([0.01, 0.0, 0.26]), np.zeros(3))
    for _ in range(round(0.5 / DT)):
        state = com_zmp_step(params, state, state, _desired(), BIG_SUPPORT, DT).state
    # e(t) for e(0) = 0.01, de(0) = 0: a combination of exp(-q1 zeta t) and exp(-q2 zeta t)
    a, b = q1 * zeta, q2 * zeta
    t = 0.5
    expected = 0.01 * (b * math.exp(-a * t) - a * math.exp(-b * t)) / (b - a)
    assert state.position_m[0] == pytest.approx(expected, rel=0.02)


@pytest.mark.parametrize("coupling", ["none", "vlf"])
def test_vertical_feedback_9_is_critically_damped_at_its_bandwidth(coupling: str) -> None:
    """Eq. (9) alone, robot = model: z'' = w^2 (d_z - z) + 2 w (d_vz - vz), so the height
    error follows e(t) = e0 (1 + w t) exp(-w t) (critically damped, no overshoot) — with
    either sign of its damping or stiffness flipped it overshoots or runs away. Under VLF
    with robot = model, u_t = 0 and nothing changes."""
    w, e0, dt = 10.0, 0.01, 1e-4
    params = _params(vertical_bandwidth_rad_s=w, coupling=coupling)
    state = ComState(np.array([0.0, 0.0, 0.26 + e0]), np.zeros(3))
    worst = 0.0
    for k in range(1, round(1.0 / dt) + 1):
        state = com_zmp_step(params, state, state, _desired(), BIG_SUPPORT, dt).state
        t = k * dt
        expected = e0 * (1 + w * t) * math.exp(-w * t)
        worst = max(worst, abs(state.position_m[2] - 0.26 - expected))
        assert state.position_m[2] - 0.26 >= -1e-6  # never below the target: no overshoot
    assert worst < 2e-3 * e0  # the semi-implicit Euler step's error at dt = 0.1 ms


def test_vlf_14_alone_is_a_spring_damper_between_model_and_robot() -> None:
    """Eq. (14) against its closed form: the robot held still at the desired COM (so (7)-(9)
    ask nothing) and the model displaced by g0, the gap obeys g'' = -K g - C g' (the model's
    own pendulum term aside, zeroed here by a ZMP under the model): with K = C^2 / 4
    critically damped, g(t) = g0 (1 + C t / 2) exp(-C t / 2)."""
    C = 40.0
    K = C * C / 4
    params = _params(K=(K, K, K), C=(C, C, C), coupling="vlf")
    robot = ComState(np.array([0.0, 0.0, 0.26]), np.zeros(3))
    g0, dt = 0.004, 1e-4
    model = ComState(np.array([0.0, 0.0, 0.26 + g0]), np.zeros(3))
    worst = 0.0
    for k in range(1, round(0.5 / dt) + 1):
        # the vertical force of (9) is m g here (robot at the target): the model's own
        # acceleration is zero, so only u_t moves it
        model = com_zmp_step(params, model, robot, _desired(), BIG_SUPPORT, dt).state
        t = k * dt
        expected = g0 * (1 + C * t / 2) * math.exp(-C * t / 2)
        worst = max(worst, abs(model.position_m[2] - 0.26 - expected))
    assert worst < 5e-3 * g0


@pytest.mark.parametrize("scale", [1.0, 0.4, 0.0])
def test_the_asymmetric_vlf_scales_the_vertical_force_only_while_the_model_is_above(scale: float) -> None:
    """vlf_z_above_scale: the vertical u_t of (14) times the factor while ref z_G > z_G,
    whole below; the horizontal components whole either way."""
    params = _params(K=(100.0, 100.0, 300.0), C=(10.0, 10.0, 40.0), vlf_z_above_scale=scale)
    robot = ComState(np.array([0.0, 0.0, 0.28]), np.array([0.0, 0.0, 0.1]))
    for dz, factor in ((0.01, scale), (-0.01, 1.0)):
        model = ComState(np.array([0.02, -0.01, 0.28 + dz]), np.array([0.05, 0.0, -0.2]))
        u_t = vlf_acceleration(params, model, robot)
        symmetric = vlf_acceleration(replace(params, vlf_z_above_scale=1.0), model, robot)
        assert u_t[:2] == pytest.approx(symmetric[:2], abs=0.0)
        assert u_t[2] == pytest.approx(factor * (300.0 * dz + 40.0 * -0.3), abs=1e-12)


def test_feedback_pushes_the_zmp_beyond_a_com_that_runs_ahead() -> None:
    """The paper's convention: for ddx = zeta^2 (x - x_Z) to pull the COM back, a COM ahead
    of its desired value (or faster) must move the ZMP further ahead than the COM."""
    params = _params()
    desired = _desired()
    for offset, velocity in ((0.01, 0.0), (0.0, 0.05), (-0.01, 0.0), (0.0, -0.05)):
        actual = ComState(np.array([offset, 0.0, 0.26]), np.array([velocity, 0.0, 0.0]))
        zmp, _ = zmp_feedback(params, desired, actual)
        ahead = zmp[0] - actual.position_m[0]
        assert np.sign(ahead) == np.sign(offset + velocity) and abs(ahead) > 0.5 * abs(
            offset + 0.1 * velocity
        )
        # so the pendulum accelerates the COM back towards the desired one
        accel = model_acceleration(params, actual, zmp, MASS * GRAVITY_M_S2)
        assert np.sign(accel[0]) == -np.sign(offset + velocity)


@pytest.mark.parametrize("coupling", ["vlf", "none", "reset"])
def test_a_robot_stuck_below_the_target_height(coupling: str) -> None:
    """The kinematic limit as a saturation: the robot's COM stops at 0.294 m, 6 mm short."""
    params = _params(coupling=coupling)
    stuck = ComState(np.array([0.0, 0.0, 0.294]), np.zeros(3))
    model = stuck
    for _ in range(round(3.0 / DT)):
        model = com_zmp_step(params, model, stuck, _desired(0.30), BIG_SUPPORT, DT).state
    gap = model.position_m[2] - stuck.position_m[2]
    if coupling == "vlf":  # u_t balances the feedback: (k_z/m) 6 mm = K gap -> 2 mm
        assert gap == pytest.approx(100.0 * 0.006 / 300.0, rel=0.02)
    elif coupling == "none":  # winds up: f~_z stays above mg, the model accelerates away
        assert gap > 1.0
    else:  # re-initialised from the robot every cycle: one step's worth at most
        assert abs(gap) < 1e-3


def test_constraints_10_and_11() -> None:
    polygon = sole_corners(np.array([0.0, 0.04]), 0.0, (0.10, 0.06))
    zmp, fz = constrain(np.array([0.2, 0.04]), -3.0, polygon)
    np.testing.assert_allclose(zmp, [0.05, 0.04])
    assert fz == 0.0
    zmp, fz = constrain(np.array([0.01, 0.05]), 30.0, polygon)
    np.testing.assert_allclose(zmp, [0.01, 0.05])
    assert fz == 30.0


def test_model_acceleration_is_eqs_1_to_4() -> None:
    params = _params(2.0)
    state = ComState(np.array([0.02, -0.01, 0.25]), np.zeros(3))
    accel = model_acceleration(params, state, np.array([0.0, 0.0]), 25.0)
    zeta2 = 25.0 / (2.0 * 0.25)
    np.testing.assert_allclose(accel, [zeta2 * 0.02, zeta2 * -0.01, 25.0 / 2.0 - GRAVITY_M_S2])


def test_vlf_force_is_subtracted_and_reported() -> None:
    params = _params(K=(10, 20, 30), C=(1, 2, 3))
    model = ComState(np.array([0.01, 0.02, 0.27]), np.array([0.1, 0.0, 0.0]))
    actual = ComState(np.array([0.0, 0.0, 0.26]), np.zeros(3))
    step = com_zmp_step(params, model, actual, _desired(), BIG_SUPPORT, DT)
    np.testing.assert_allclose(step.vlf_accel_m_s2, [10 * 0.01 + 0.1, 20 * 0.02, 30 * 0.01])
    free = model_acceleration(params, model, step.zmp_ref_m, step.fz_ref_n)
    np.testing.assert_allclose(step.acceleration_m_s2, free - step.vlf_accel_m_s2)


def test_nearest_point_is_the_closest_point_of_the_region() -> None:
    rng = np.random.default_rng(1)
    left = sole_corners(np.array([0.03, 0.04]), 0.2, (0.10, 0.06))
    right = sole_corners(np.array([-0.02, -0.05]), -0.1, (0.10, 0.06))
    hull = convex_hull(np.vstack([left, right]))
    assert len(hull) >= 4 and np.all([contains(hull, p) for p in np.vstack([left, right])])
    boundary = np.vstack(
        [
            a + (b - a) * s
            for a, b in zip(hull, np.roll(hull, -1, 0), strict=True)
            for s in np.linspace(0, 1, 400)
        ]
    )
    for _ in range(200):
        p = rng.uniform(-0.2, 0.2, 2)
        q = nearest_point(hull, p)
        assert contains(hull, q, 1e-9)
        if contains(hull, p):
            np.testing.assert_array_equal(q, p)
        else:
            brute = np.linalg.norm(boundary - p, axis=1).min()
            assert np.linalg.norm(q - p) <= brute + 1e-6


def test_support_polygon_per_phase() -> None:
    left, right = np.array([0.0, 0.04]), np.array([0.05, -0.04])
    single = support_polygon("left", left, 0.0, right, 0.0, (0.1, 0.06))
    assert contains(single, left) and not contains(single, right)
    double = support_polygon("double", left, 0.0, right, 0.0, (0.1, 0.06))
    assert contains(double, left) and contains(double, right) and contains(double, (left + right) / 2)
    with pytest.raises(ValueError, match="support"):
        support_polygon("both", left, 0.0, right, 0.0, (0.1, 0.06))


@pytest.mark.parametrize("coupling", ["none", "reset"])
def test_without_vlf_there_is_no_virtual_force_and_the_step_reports_its_commands(coupling: str) -> None:
    params = _params(coupling=coupling)
    model = ComState(np.array([0.01, 0.02, 0.27]), np.array([0.1, 0.0, 0.0]))
    actual = ComState(np.array([0.0, 0.005, 0.26]), np.array([0.02, 0.0, -0.01]))
    polygon = sole_corners(np.array([0.0, 0.0]), 0.0, (0.10, 0.06))  # the command lies outside it
    desired = ComDesired(np.array([0.08, 0.0, 0.30]), np.array([0.1, 0.0, 0.0]), np.array([0.09, 0.0]), 6.0)
    step = com_zmp_step(params, model, actual, desired, polygon, DT)
    assert step.vlf_accel_m_s2.shape == (3,) and not step.vlf_accel_m_s2.any()
    # the commands before the constraints (10)(11) are the feedback (7)-(9) itself
    zmp_cmd, fz_cmd = zmp_feedback(params, desired, actual)
    np.testing.assert_array_equal(step.zmp_cmd_m, zmp_cmd)
    assert step.fz_cmd_n == fz_cmd and step.fz_ref_n == fz_cmd  # positive: (11) changes nothing
    assert not contains(polygon, step.zmp_cmd_m) and contains(polygon, step.zmp_ref_m)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"pole_factors": (1.5, 0.0)}, "pole_factors[1]: 0.0 is outside [0.1, 10]"),
        ({"pole_factors": (-1.0, 1.5)}, "pole_factors[0]: -1.0 is outside [0.1, 10]"),
        ({"vertical_bandwidth_rad_s": 0.0}, "vertical_bandwidth_rad_s: 0.0 is outside [0.1, 100]"),
        ({"vertical_bandwidth_rad_s": -1.0}, "vertical_bandwidth_rad_s: -1.0 is outside [0.1, 100]"),
        ({"K": (300.0, -1.0, 300.0)}, "K[1]: -1.0 is outside [0, 100000]"),
        ({"C": (50.0, 50.0, -0.5)}, "C[2]: -0.5 is outside [0, 10000]"),
        ({"coupling": "spring"}, "coupling: 'spring' is not one of none, reset, vlf"),
        ({"vlf_z_above_scale": 1.5}, "vlf_z_above_scale: 1.5 is outside [0, 1]"),
        ({"vlf_z_above_scale": -0.1}, "vlf_z_above_scale: -0.1 is outside [0, 1]"),
    ],
)
def test_parameters_that_cannot_work_are_refused_naming_the_key(changes: dict, message: str) -> None:
    """Through the parameter tree (controllers/params.py), as every file and flag is read."""
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        resolve("paper", changes)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"pole_factors": (1.5, 0.0)}, "pole factors and vertical bandwidth must be > 0"),
        ({"vertical_bandwidth_rad_s": 0.0}, "pole factors and vertical bandwidth must be > 0"),
        ({"K": (300.0, -1.0, 300.0)}, "VLF stiffness K and damping C must be >= 0"),
        ({"C": (50.0, 50.0, -0.5)}, "VLF stiffness K and damping C must be >= 0"),
        ({"coupling": "spring"}, "coupling must be one of vlf, reset, none, got 'spring'"),
        ({"vlf_z_above_scale": 1.5}, "vlf_z_above_scale must be within [0, 1], got 1.5"),
    ],
)
def test_a_tree_built_in_code_is_checked_too(changes: dict, message: str) -> None:
    """A tree built by hand (no schema on the way) still refuses what cannot work."""
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        ControllerConfig(**changes)


@pytest.mark.parametrize("mass_kg", [0.0, -1.0])
def test_a_robot_without_mass_is_refused(mass_kg: float) -> None:
    with pytest.raises(ValueError, match="^mass must be > 0"):
        _params(mass_kg)


def test_the_smallest_parameters_that_work_are_accepted() -> None:
    # each bound alone: below 1 is fine, and K = C = 0 (no coupling force) is a valid VLF
    params = _params(0.5, pole_factors=(0.5, 0.5), vertical_bandwidth_rad_s=0.5, K=(0.0,) * 3, C=(0.0,) * 3)
    assert params.mass_kg == 0.5
