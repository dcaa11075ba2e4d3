"""The robust prioritized IK: assertions on real solver output (issue 2, item 6)."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from minihumanoid.controllers.ik.solver import IkOptions, IkStatus
from minihumanoid.controllers.ik.tasks import FrameOrientationTask, FramePoseTask, PostureTask
from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.whole_body_ik import (
    COM,
    LEFT_SOLE,
    RIGHT_SOLE,
    StanceTargets,
    WholeBodyIk,
    com_position_m,
    loop_ik_options,
)
from minihumanoid.runtime.bench.ik_cases import sway_targets


def _sole_errors(robot: RobotModel, q: np.ndarray, targets: dict[str, np.ndarray]) -> tuple[float, float]:
    """Worst sole position error (m) and orientation error (rad, angle) of q; soles flat."""
    model = robot.pin_model
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    position, angle = 0.0, 0.0
    for name, target in targets.items():
        placement = data.oMf[model.getFrameId(name)]
        position = max(position, float(np.linalg.norm(placement.translation - target)))
        angle = max(angle, float(np.linalg.norm(pin.log3(placement.rotation))))
    return position, angle


def _within_limits(robot: RobotModel, q: np.ndarray) -> bool:
    return bool(np.all(q[7:] >= robot.q_lower_rad) and np.all(q[7:] <= robot.q_upper_rad))


def _knees(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    return np.array([q[7 + robot.joint_index(f"{s}_knee")] for s in ("left", "right")])


def test_feasible_targets_converge_within_5_iterations(robot: RobotModel, nominal_q: np.ndarray) -> None:
    ik = WholeBodyIk(robot, IkOptions(max_iterations=50))
    for dx, dy, dz in itertools.product((-0.01, 0.0, 0.01), repeat=3):
        ik.data.set_configuration(nominal_q)
        ik.data.reset_multipliers()
        target = np.array([dx, dy, 0.26 + dz])
        ik.set_com(target)
        result = ik.solve()
        errors = ik.data.task_errors()
        assert result.status is IkStatus.CONVERGED, (target, result)
        assert result.iterations <= 5, (target, result)
        assert max(errors.values()) < 1e-6, (target, errors)
        # the errors the solver reports are the real ones
        assert np.linalg.norm(com_position_m(robot, ik.q) - target) < 1e-6


def test_warm_start_at_a_solution_takes_no_step(robot: RobotModel, nominal_q: np.ndarray) -> None:
    ik = WholeBodyIk(robot)
    ik.data.set_configuration(nominal_q)
    ik.set_com(np.array([0.0, 0.0, 0.26]))
    result = ik.solve()
    assert result.status is IkStatus.CONVERGED and result.iterations == 0


def test_com_above_the_straight_knee_limit(
    robot: RobotModel, loop_ik: WholeBodyIk, com_range: tuple[float, float]
) -> None:
    """COM 0.30: feet exact at every tick, knees stretched, no chatter (2000 ticks)."""
    soles = {"left_sole": loop_ik.data.targets[0:3].copy(), "right_sole": loop_ik.data.targets[12:15].copy()}
    loop_ik.set_com(np.array([0.0, 0.0, 0.30]))
    previous = loop_ik.q.copy()
    moves = []
    for _ in range(2000):
        result = loop_ik.solve()
        q = loop_ik.q
        assert np.isfinite(q).all() and _within_limits(robot, q)
        position, angle = _sole_errors(robot, q, soles)
        assert position < 1e-6 and angle < 1e-5, (position, angle)
        assert result.status is not IkStatus.INFEASIBLE
        moves.append(float(np.abs(q - previous).max()))
        previous = q.copy()
    assert result.status is IkStatus.LIMITED  # the COM cannot be met: a lower level gives way
    knees = _knees(robot, loop_ik.q)
    assert np.all((knees >= 0.0) & (knees <= 0.02)), knees
    height = com_position_m(robot, loop_ik.q)[2]
    assert abs(height - com_range[1]) < 0.002, (height, com_range)
    settle = next(i for i in range(len(moves)) if max(moves[i:]) < 1e-6)
    assert settle < 1000, f"still moving after tick {settle}"


def test_com_below_the_lower_limit(
    robot: RobotModel, loop_ik: WholeBodyIk, com_range: tuple[float, float]
) -> None:
    soles = {"left_sole": loop_ik.data.targets[0:3].copy(), "right_sole": loop_ik.data.targets[12:15].copy()}
    loop_ik.set_com(np.array([0.0, 0.0, 0.18]))
    for _ in range(1000):
        result = loop_ik.solve()
        position, angle = _sole_errors(robot, loop_ik.q, soles)
        assert position < 1e-6 and angle < 1e-5
        assert _within_limits(robot, loop_ik.q)
    assert result.status is IkStatus.LIMITED
    height = com_position_m(robot, loop_ik.q)[2]
    assert abs(height - com_range[0]) < 0.002, (height, com_range)


def test_unreachable_soles_are_infeasible_not_an_exception(robot: RobotModel, loop_ik: WholeBodyIk) -> None:
    loop_ik.stand(StanceTargets.standing(0.6))
    statuses = set()
    for _ in range(300):
        result = loop_ik.solve()
        statuses.add(result.status)
        assert np.isfinite(loop_ik.q).all() and _within_limits(robot, loop_ik.q)
    assert statuses == {IkStatus.INFEASIBLE}
    assert math.isfinite(result.level0_error) and result.level0_error > 0.1
    # and it recovers when the soles come back within reach
    loop_ik.stand(StanceTargets.standing(robot.nominal_stance_width_m))
    for _ in range(2000):
        result = loop_ik.solve()
    assert result.status is IkStatus.CONVERGED


def test_walking_like_sequence_tracks_soles_and_com(robot: RobotModel, loop_ik: WholeBodyIk) -> None:
    """10 s: the COM sways +-3 cm at 1 Hz while the left sole lifts 2 cm and comes back."""
    worst_sole, worst_com, lifted = 0.0, 0.0, 0.0
    for tick in range(10_000):
        targets = sway_targets(robot, tick * 0.001)
        loop_ik.set_sole_pose(LEFT_SOLE, targets.left_sole_m, np.eye(3))
        loop_ik.set_sole_pose(RIGHT_SOLE, targets.right_sole_m, np.eye(3))
        loop_ik.set_com(targets.com_m)
        loop_ik.solve()
        errors = loop_ik.data.task_errors()
        worst_sole = max(worst_sole, errors[LEFT_SOLE], errors[RIGHT_SOLE])
        worst_com = max(worst_com, errors[COM])
        lifted = max(lifted, targets.left_sole_m[2])
    assert lifted == pytest.approx(0.02, abs=1e-4)
    assert worst_sole < 1e-5 and worst_com < 1e-5, (worst_sole, worst_com)
    # the reported errors are real: check the last tick with Pinocchio
    position, _ = _sole_errors(
        robot, loop_ik.q, {"left_sole": targets.left_sole_m, "right_sole": targets.right_sole_m}
    )
    assert position < 1e-5
    assert np.linalg.norm(com_position_m(robot, loop_ik.q) - targets.com_m) < 1e-5


def test_step_bound_limits_every_joint_per_solve(robot: RobotModel, loop_ik: WholeBodyIk) -> None:
    loop_ik.set_com(np.array([0.0, 0.0, 0.22]))
    bound = robot.velocity_limit_rad_s * 0.001
    for _ in range(50):
        before = loop_ik.q[7:].copy()
        loop_ik.solve()
        assert np.all(np.abs(loop_ik.q[7:] - before) <= bound + 1e-12)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_targets_are_refused_before_solving(loop_ik: WholeBodyIk, bad: float) -> None:
    targets_before = loop_ik.data.targets.copy()
    q_before = loop_ik.q.copy()
    with pytest.raises(ValueError, match="'com'.*NaN or inf"):
        loop_ik.set_com(np.array([0.0, bad, 0.26]))
    with pytest.raises(ValueError, match="'left_sole'.*NaN or inf"):
        loop_ik.set_sole_pose(LEFT_SOLE, np.array([bad, 0.04, 0.0]), np.eye(3))
    with pytest.raises(ValueError, match="'torso'"):
        loop_ik.data.set_rotation("torso", np.full((3, 3), bad))
    np.testing.assert_array_equal(loop_ik.data.targets, targets_before)
    np.testing.assert_array_equal(loop_ik.q, q_before)


def test_bad_configurations_are_refused(loop_ik: WholeBodyIk, nominal_q: np.ndarray) -> None:
    zero = nominal_q.copy()
    zero[3:7] = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        loop_ik.data.set_configuration(zero)
    with pytest.raises(ValueError, match="NaN or inf"):
        loop_ik.data.set_configuration(np.full_like(nominal_q, np.nan))
    with pytest.raises(ValueError, match="entries"):
        loop_ik.data.set_configuration(nominal_q[:-1])


def test_bad_targets_name_what_is_wrong(loop_ik: WholeBodyIk) -> None:
    with pytest.raises(ValueError, match="not a rotation"):
        loop_ik.data.set_rotation("torso", np.diag([1.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match="3 numbers"):
        loop_ik.set_com(np.zeros(2))
    with pytest.raises(KeyError, match="unknown IK task 'foot'"):
        loop_ik.data.set_position("foot", np.zeros(3))
    with pytest.raises(TypeError, match="COM|ComTask"):
        loop_ik.data.set_rotation(COM, np.eye(3))


def test_level0_is_met_within_its_tolerance_and_reported_as_it_is(
    robot: RobotModel, nominal_q: np.ndarray
) -> None:
    """Against Pinocchio's own FK (not the solver's CasADi twin): at every COM target, the
    soles are where they were asked to within the feasibility tolerance, and the solver's
    ``level0_error`` is at least the soles' true position error (it covers their rotation
    rows too) and no more than the tolerance when it says CONVERGED."""
    options = IkOptions(max_iterations=50)
    ik = WholeBodyIk(robot, options)
    stance = StanceTargets.standing(robot.nominal_stance_width_m)
    soles = {"left_sole": stance.left_m, "right_sole": stance.right_m}
    for target in ([0.0, 0.0, 0.25], [0.01, 0.02, 0.27], [0.0, 0.0, 0.33]):  # the last beyond reach
        ik.data.set_configuration(nominal_q)
        ik.data.reset_multipliers()
        ik.stand(stance, np.array(target))
        result = ik.solve()
        position, angle = _sole_errors(robot, ik.q, soles)
        assert position <= options.feasibility_tolerance * math.sqrt(3), (target, position)
        assert angle <= 10 * options.feasibility_tolerance, (target, angle)
        assert result.level0_error <= options.feasibility_tolerance, (target, result)
        assert result.level0_error >= position / math.sqrt(3) - 1e-12, (target, result, position)
        assert _within_limits(robot, ik.q)
        if target[2] < 0.3:
            assert result.status is IkStatus.CONVERGED, (target, result)


def _true_level0_error(robot: RobotModel, ik: WholeBodyIk) -> float:
    """Level 0's residual at ``ik.q`` from Pinocchio's forward kinematics and the targets the
    solver holds, by the task definitions (controllers/ik/tasks.py), not the solver's
    CasADi: sole positions, ``vee(R R_target^T)`` of soles and torso, arm postures."""
    model = robot.pin_model
    data = model.createData()
    q = ik.q
    pin.framesForwardKinematics(model, data, q)
    worst = 0.0
    for slot in ik.solver.problem.slots:
        task = slot.task
        if task.level != 0:
            continue
        target = ik.data.targets[slot.targets]
        if isinstance(task, FramePoseTask | FrameOrientationTask):
            placement = data.oMf[model.getFrameId(task.frame)]
            rotation_target = target[-9:].reshape(3, 3, order="F")
            error = placement.rotation @ rotation_target.T
            rows = [
                0.5
                * np.array([error[2, 1] - error[1, 2], error[0, 2] - error[2, 0], error[1, 0] - error[0, 1]])
            ]
            if isinstance(task, FramePoseTask):
                rows.append(placement.translation - target[:3])
        else:
            assert isinstance(task, PostureTask) and task.side == "both", task
            rows = [np.array([q[7 + robot.joint_index(j)] for j in task.joints]) - target]
        worst = max(worst, *(float(np.abs(r).max()) for r in rows))
    return worst


walk_ticks = st.lists(
    st.tuples(
        st.tuples(
            st.floats(-0.06, 0.06), st.floats(-0.06, 0.06), st.floats(0.16, 0.36)
        ),  # COM, some beyond reach
        st.tuples(st.floats(-0.08, 0.08), st.floats(0.0, 0.06), st.floats(-0.01, 0.08)),  # swing sole offset
        st.floats(-0.6, 0.6),  # yaw of the soles and torso
        st.booleans(),  # which sole swings
    ),
    min_size=3,
    max_size=8,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ticks=walk_ticks)
def test_any_targets_the_ik_returns_joints_within_limits_and_level0s_true_error(
    robot: RobotModel, nominal_q: np.ndarray, ticks: list
) -> None:
    """Property (hypothesis): for any sequence of walking targets, reachable or not, the
    walking IK as the 250 Hz loop runs it never leaves the joint limits, reports level 0's
    true error at the configuration it returns, and its status agrees with that error."""
    options = loop_ik_options(0.004, 200.0)
    ik = WalkingIk.get(robot, options)
    ik.data.set_configuration(nominal_q)
    ik.data.reset_multipliers()
    stance = StanceTargets.standing(robot.nominal_stance_width_m)
    for com, swing, yaw, left_swings in ticks:
        left, right = stance.left_m.copy(), stance.right_m.copy()
        (left if left_swings else right)[:] += swing
        ik.set_walk_targets(left, yaw, right, yaw, yaw, (1.0, 0.0), 0.3, np.array(com))
        result = ik.solve()
        assert _within_limits(robot, ik.q), ik.q
        assert np.isfinite(ik.q).all()
        true_error = _true_level0_error(robot, ik)
        assert result.level0_error == pytest.approx(true_error, rel=1e-6, abs=1e-9), (result, true_error)
        if result.status is not IkStatus.INFEASIBLE:
            assert true_error <= options.feasibility_tolerance, (result, true_error)
            # CONVERGED: the lower levels met too; LIMITED: they were not
            assert (result.lower_error <= options.task_tolerance) is (result.status is IkStatus.CONVERGED)
        else:
            assert true_error > options.feasibility_tolerance or not math.isfinite(result.lower_error)


class WalkingIk:
    """One walking IK for every example (its build and compile are paid once)."""

    _cache: dict = {}

    @classmethod
    def get(cls, robot: RobotModel, options: IkOptions) -> WholeBodyIk:
        key = (id(robot), options)
        if key not in cls._cache:
            cls._cache[key] = WholeBodyIk(robot, options, walking=True)
        return cls._cache[key]


def test_walk_targets_at_once_are_the_setters_one_by_one_and_a_non_finite_one_changes_nothing(
    robot: RobotModel, nominal_q: np.ndarray
) -> None:
    options = loop_ik_options(0.004, 200.0)
    ik = WalkingIk.get(robot, options)
    left, right = np.array([0.01, 0.05, 0.02]), np.array([-0.02, -0.06, 0.0])
    com = np.array([0.01, 0.0, 0.25])
    args = (left, 0.1, right, -0.2, 0.05, (0.3, 0.7), 0.4, com)
    ik.set_walk_targets(*args)
    at_once = ik.data.targets.copy()
    ik.set_walk_targets(left + 1.0, 0.0, right + 1.0, 0.0, 0.0, (0.0, 0.0), 0.0, com + 1.0)  # all moved
    assert not np.isin(at_once, ik.data.targets).all()
    ik.set_soles(left, 0.1, right, -0.2)
    ik.set_torso_yaw(0.05)
    ik.set_knee_bends(0.3, 0.7, 0.4)
    ik.set_com(com)
    np.testing.assert_array_equal(ik.data.targets, at_once)
    bad_cases = {  # argument index (and, for a vector, its entry) -> the task it belongs to
        (0, 1): "left_sole", (1, None): "left_sole", (2, 2): "right_sole", (3, None): "right_sole",
        (4, None): "torso", (6, None): "knees", (7, 0): "com",
    }  # fmt: skip
    for bad in (math.nan, math.inf):
        for (index, entry), task in bad_cases.items():
            changed = list(args)
            if entry is None:
                changed[index] = bad
            else:
                changed[index] = args[index].copy()
                changed[index][entry] = bad
            with pytest.raises(ValueError, match=f"'{task}'.*NaN or inf; no target changed"):
                ik.set_walk_targets(*changed)
            np.testing.assert_array_equal(ik.data.targets, at_once)
        with pytest.raises(ValueError, match="'knees'"):
            ik.set_walk_targets(*args[:5], (0.0, bad), *args[6:])
    with pytest.raises(ValueError, match=r"3 numbers each, got shapes \(2,\), \(4,\), \(3,\)"):
        ik.set_walk_targets(left[:2], 0.1, np.zeros(4), *args[3:])  # 38 numbers all the same
    np.testing.assert_array_equal(ik.data.targets, at_once)
    # huge but finite values whose sum overflows are targets still (the sum is only a shortcut)
    ik.set_walk_targets(np.array([1e308, 1e308, 0.0]), *args[1:])
    assert ik.data.targets[0] == 1e308
    ik.set_walk_targets(*args)


# --- the options and the status logic, each bound and branch ----------------------------------


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"max_iterations": 0}, "max_iterations must be >= 1"),
        *(({name: 0.0}, f"{name} must be > 0") for name in ("step_tolerance", "feasibility_tolerance")),
        *(({name: -1e-6}, f"{name} must be > 0") for name in ("task_tolerance", "damping_bias")),
        *(
            (
                {name: bad, **({"step_bound_dt_s": 0.004} if name != "step_bound_dt_s" else {})},
                f"{name} must be > 0 or None",
            )
            for name in ("step_bound_dt_s", "carry_over_step", "acceleration_limit_rad_s2")
            for bad in (0.0, -1.0)
        ),
        (
            {"acceleration_limit_rad_s2": 200.0},
            r"acceleration_limit_rad_s2 needs step_bound_dt_s \(the period it applies over\)",
        ),
    ],
)
def test_options_that_cannot_work_are_refused(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=f"^{message}$"):
        IkOptions(**changes)


def test_the_least_options_that_work_are_accepted() -> None:
    options = IkOptions(max_iterations=1, step_bound_dt_s=0.004, acceleration_limit_rad_s2=200.0)
    assert options.acceleration_step_rad == pytest.approx(200.0 * 0.004**2)
    assert IkOptions().acceleration_step_rad == 0.0


def _spy_resets(ik: WholeBodyIk) -> list[float]:
    """Each reset of the multipliers, with how wound up they were when it came."""
    calls: list[float] = []
    reset = ik.data.reset_multipliers

    def spy() -> None:
        calls.append(float(np.abs(ik.data.lam).max()))
        reset()

    ik.data.reset_multipliers = spy
    return calls


@pytest.mark.parametrize(
    ("last", "wound_up", "resets"),
    [
        (IkStatus.INFEASIBLE, 1.0, True),  # wound up against an infeasible level 0: start afresh
        (IkStatus.INFEASIBLE, 0.5, False),  # infeasible, not wound up: the multipliers are kept
        (IkStatus.CONVERGED, 1.0, False),  # wound up but feasible: kept
        (IkStatus.LIMITED, 1.0, False),
    ],
)
def test_multipliers_restart_only_after_an_infeasible_solve_wound_them_up(
    robot: RobotModel, nominal_q: np.ndarray, last: IkStatus, wound_up: float, resets: bool
) -> None:
    ik = WholeBodyIk(robot, IkOptions(max_iterations=1))
    ik.data.set_configuration(nominal_q)
    bound = ik.solver.options.multiplier_max
    ik.data.lam[:] = 0.0
    ik.data.lam[0] = -wound_up * bound  # at the bound exactly: that is wound up
    ik.data.last_status = last
    calls = _spy_resets(ik)
    result = ik.solve()
    assert (calls[:1] == [bound]) is resets, calls
    assert ik.data.last_status is result.status  # what the next solve decides on


def test_the_status_follows_the_errors_at_and_beyond_each_tolerance(
    robot: RobotModel, nominal_q: np.ndarray, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The Python solve with its errors injected: a tolerance met exactly counts as met,
    and a non-finite error at either level is INFEASIBLE (and restarts the multipliers)."""
    options = IkOptions()
    ik = WholeBodyIk(robot, options)
    ik.data.set_configuration(nominal_q)
    ik.data.use_compiled_loop = False
    feasible, task = options.feasibility_tolerance, options.task_tolerance
    for level0, lower, status in [
        (feasible, task, IkStatus.CONVERGED),
        (feasible, 2 * task, IkStatus.LIMITED),
        (2 * feasible, 0.0, IkStatus.INFEASIBLE),
        (0.0, math.nan, IkStatus.INFEASIBLE),
        (math.inf, 0.0, IkStatus.INFEASIBLE),
    ]:
        stats = np.array([0.0, level0, lower])
        monkeypatch.setattr(ik.solver, "_solve_python", lambda data, s=stats: (3, False, s, 0))
        ik.data.last_status = IkStatus.CONVERGED
        calls = _spy_resets(ik)
        started = time.perf_counter_ns()
        result = ik.solve()
        wall_us = (time.perf_counter_ns() - started) * 1e-3
        assert result.status is status, (level0, lower, result)
        assert (result.level0_error, result.iterations) == (level0, 3)
        assert result.lower_error == lower or (math.isnan(lower) and math.isnan(result.lower_error))
        assert (len(calls) == 1) is (not (math.isfinite(level0) and math.isfinite(lower)))
        assert 0.0 < result.solve_us <= wall_us
