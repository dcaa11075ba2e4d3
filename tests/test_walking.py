"""Walking at the limits (issue 3, item 7): assertions on recorded runs of the kinematic
simulation — the paper's Fig. 6 and 7 experiments and the coupling comparison."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import Delaunay

from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.drivers.faults import FaultCode


def _phase(t: np.ndarray, start: float, end: float) -> np.ndarray:
    return (t >= start - 1e-9) & (t < end - 1e-9)


def _knees(rec) -> np.ndarray:  # noqa: ANN001
    names = rec.messages["joints"][0].name
    q = rec.column("joints", "q")
    return q[:, [names.index("left_knee"), names.index("right_knee")]]


def _sole_box(pose: np.ndarray, size: tuple[float, float, float]) -> np.ndarray:
    c, s = math.cos(pose[5]), math.sin(pose[5])
    hx, hy = size[0] / 2, size[1] / 2
    corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return corners @ np.array([[c, s], [-s, c]]) + pose[:2]


def test_fig6_saturates_at_both_height_limits_and_keeps_walking(
    run_recorded, robot: RobotModel, com_range: tuple[float, float]
) -> None:
    rec, summary, _ = run_recorded("fig6")
    assert summary.fault is None and summary.sim_s >= 10.0
    t = rec.column("com", "t")
    actual, ref = rec.column("com", "actual"), rec.column("com", "ref")
    knees = _knees(rec)
    lowest, highest = com_range

    upper = _phase(t, 2.0, 6.0)
    assert abs(actual[upper, 2].max() - highest) < 0.003, (actual[upper, 2].max(), highest)
    assert knees[upper].min() <= 0.02  # stretched knees

    lower = _phase(t, 6.0, 8.0)
    bottom = actual[lower, 2].min()
    assert bottom >= 0.20 + 0.005  # saturates above the commanded 0.20...
    assert abs(bottom - lowest) < 0.01  # ...at the model's lowest reachable height

    # walking continues throughout: the COM goes forward at (nearly) the commanded speed
    assert actual[-1, 0] - actual[0, 0] >= 0.85 * 0.1 * t[-1]
    # the model stays with the robot: VLF keeps the gap bounded
    gap = np.linalg.norm(ref - actual, axis=1)
    assert gap.max() < 0.03, gap.max()
    # back at d_z = 0.26 (t = 8 s): the model recovers within a second
    recovered = _phase(t, 9.0, 10.0 + 1e-6)
    assert np.abs(ref[recovered, 2] - 0.26).max() < 0.005


def test_fig6_zmp_always_inside_the_support_region(run_recorded, robot: RobotModel) -> None:
    rec, _, _ = run_recorded("fig6")
    zmp = rec.column("com", "zmp_ref")
    supports = rec.strings("feet", "support")
    left, right = rec.column("feet", "left_ref"), rec.column("feet", "right_ref")
    assert set(supports) == {"left", "right", "double"}
    for i, support in enumerate(supports):
        boxes = {
            "left": [_sole_box(left[i], robot.sole_size_m)],
            "right": [_sole_box(right[i], robot.sole_size_m)],
        }
        points = np.vstack(boxes.get(support, boxes["left"] + boxes["right"]))
        region = Delaunay(points)  # the convex hull of the sole corners (independent of the controller)
        inside = region.find_simplex(zmp[i], tol=1e-9) >= 0
        assert inside, (i, support, zmp[i])


def _applied_sole_error(rec) -> float:  # noqa: ANN001
    """Worst distance between the generator's sole targets of a cycle and the soles of the
    joints the robot then had (FK of the measurement one cycle later)."""
    worst = 0.0
    for side in ("left", "right"):
        ref, actual = rec.column("feet", f"{side}_ref"), rec.column("feet", side)
        worst = max(worst, float(np.abs(actual[1:, :3] - ref[:-1, :3]).max()))
        worst = max(worst, float(np.abs(actual[1:, 3:] - ref[:-1, 3:]).max()))
    return worst


def _joint_accelerations(rec) -> np.ndarray:  # noqa: ANN001
    """Per cycle, the largest joint acceleration (rad/s^2) of the measured joints."""
    t, q = rec.column("joints", "t"), rec.column("joints", "q")
    return np.abs(np.diff(q, 2, axis=0)).max(axis=1) / (t[1] - t[0]) ** 2


def test_fig6_has_no_nan_and_holds_the_soles(run_recorded) -> None:
    rec, _, _ = run_recorded("fig6")
    for topic, struct_fields in (
        (
            "com",
            (
                "desired",
                "ref",
                "ref_vel",
                "actual",
                "actual_vel",
                "zmp_cmd",
                "zmp_ref",
                "vlf_force",
                "fz_ref",
            ),
        ),
        ("joints", ("q_ref", "q", "dq", "tau")),
        ("feet", ("left_ref", "left", "right_ref", "right")),
    ):
        for name in struct_fields:
            assert np.isfinite(rec.column(topic, name)).all(), (topic, name)
    statuses = set(rec.strings("ik", "status"))
    assert "infeasible" not in statuses and "limited" in statuses
    worst = max(max(m.errors["left_sole"], m.errors["right_sole"]) for m in rec.messages["ik"])
    assert worst < 1e-6  # the soles are level 0: held at every cycle, limits or not
    assert _applied_sole_error(rec) < 1e-5  # and the robot's soles really are there


@pytest.mark.parametrize("name", ["fig6", "fig7-backward", "fig7-sideward", "fig7-turning"])
def test_joints_stay_within_the_acceleration_limit(run_recorded, name: str) -> None:
    """The IK asks no more of a joint than the servos can do (200 rad/s^2), except on the
    rare cycles where holding the soles needs more (the limit gives way to level 0, by
    steps)."""
    from minihumanoid.controllers.controller import ControllerConfig

    rec, _, _ = run_recorded(name)
    limit = ControllerConfig().joint_acceleration_limit_rad_s2
    accelerations = _joint_accelerations(rec)
    assert np.percentile(accelerations, 98) <= 1.005 * limit, np.percentile(accelerations, 98)
    # where it gave way (the soles first), it gave way by steps: rarely beyond twice the limit
    assert (accelerations > 2.0 * limit).mean() <= 0.01, np.sort(accelerations)[-10:]


@pytest.mark.parametrize(
    ("name", "axis", "commanded"),
    [("fig7-backward", 0, -0.1 * 8.0), ("fig7-sideward", 1, 0.05 * 8.0), ("fig7-turning", "yaw", 0.2 * 8.0)],
)
def test_fig7_walks_are_stable_in_the_commanded_direction(
    run_recorded, com_range: tuple[float, float], name: str, axis: int | str, commanded: float
) -> None:
    rec, summary, _ = run_recorded(name)
    assert summary.fault is None
    assert "infeasible" not in rec.strings("ik", "status")  # the soles held at every cycle
    assert _applied_sole_error(rec) < 1e-5
    actual, ref = rec.column("com", "actual"), rec.column("com", "ref")
    assert np.linalg.norm(ref - actual, axis=1).max() < 0.03
    if axis == "yaw":
        left, right = rec.column("feet", "left"), rec.column("feet", "right")
        moved = 0.5 * (left[-1, 5] + right[-1, 5]) - 0.5 * (left[0, 5] + right[0, 5])
    else:
        moved = actual[-1, axis] - actual[0, axis]
    assert moved / commanded >= 0.85, (moved, commanded)
    t = rec.column("com", "t")
    assert abs(actual[_phase(t, 2.0, 8.0), 2].max() - com_range[1]) < 0.003  # d_z above reach: at the limit


def test_coupling_none_runs_away_at_the_limit(run_recorded) -> None:
    rec, summary, _ = run_recorded("fig6", expect_fault=FaultCode.MODEL_DIVERGED, coupling="none")
    t = rec.column("com", "t")
    gap = np.linalg.norm(rec.column("com", "ref") - rec.column("com", "actual"), axis=1)
    assert gap[t < 2.0].max() < 0.01  # fine while the target is reachable
    assert gap[t >= 2.0].max() > 0.05  # the open model winds up once the limit is hit
    # the runaway is caught: a fault event, and the run stops (the simulation's safe state)
    assert summary.fault.startswith("COM-ZMP model diverged: |ref p_G - p_G| = ")
    assert summary.sim_s < 10.0
    faults = [e for e in rec.messages["events"] if e.kind == "fault"]
    assert len(faults) == 1 and faults[0].level == "error" and faults[0].code == "model_diverged"


def test_coupling_reset_runs(run_recorded) -> None:
    rec, summary, _ = run_recorded("fig6", coupling="reset")
    assert summary.fault is None and summary.sim_s >= 10.0
    assert set(rec.strings("com", "coupling")) == {"reset"}
    assert np.all(rec.column("com", "vlf_force") == 0.0)  # no virtual force in this mode
    # the integrator restarts from the robot every cycle: the model is one Euler step from
    # the robot's measured COM, ref = p + (dp + ddp dt) dt
    t = rec.column("com", "t")
    dt = t[1] - t[0]
    actual, actual_vel = rec.column("com", "actual"), rec.column("com", "actual_vel")
    ref, ref_vel = rec.column("com", "ref"), rec.column("com", "ref_vel")
    np.testing.assert_allclose(ref, actual + ref_vel * dt, atol=1e-12)
    assert np.abs(ref_vel - actual_vel).max() < 1.0  # one cycle of acceleration at most
    assert actual[-1, 0] - actual[0, 0] > 0.5


@pytest.mark.parametrize("name", ["fig6", "fig7-backward"])
def test_backward_at_the_limit_is_as_clean_as_forward(run_recorded, name: str) -> None:
    """At the height limit (from 3 s on) the model stays on the pattern generator's plan
    along the walk and the ZMP the feedback asks lies within the soles nearly always, walking
    backward as forward (with the swing knee asked to bend 0.6 rad instead of 0.3, backward
    lagged 2.5 cm with the ZMP outside the soles in 53 % of the cycles)."""
    rec, summary, _ = run_recorded(name)
    assert summary.fault is None
    t = rec.column("com", "t")
    desired, ref = rec.column("com", "desired"), rec.column("com", "ref")
    commanded, ideal = rec.column("com", "zmp_cmd"), rec.column("com", "zmp_ref")
    limit = (t > 3.0) & (t < 6.0)  # fig6 leaves the limit at 6 s
    along = np.sign(np.median(np.diff(desired[limit, 0])))
    lag = (desired[limit, 0] - ref[limit, 0]) * along
    assert abs(lag.mean()) < 0.005 and lag.max() < 0.025, (lag.mean(), lag.max())
    outside = np.linalg.norm(commanded[limit] - ideal[limit], axis=1) > 1e-6
    assert outside.mean() < 0.2, outside.mean()
