"""The robot model: the URDF matches DESIGN §5 and the issue's numbers."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import numpy as np
import pinocchio as pin

from minihumanoid.controllers.robot_model import (
    ARM_JOINTS,
    LEG_JOINTS,
    RobotModel,
    default_urdf_path,
    load_robot_model,
    standing_height_m,
)
from minihumanoid.controllers.whole_body_ik import com_position_m
from tests.helpers import run_cli

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_urdf_is_the_generators_output() -> None:
    make_urdf = runpy.run_path(str(ROOT / "tools" / "make_urdf.py"))["make_urdf"]
    assert default_urdf_path().read_text() == make_urdf()


def test_joints_and_frames(robot: RobotModel) -> None:
    expected = {f"{s}_{j}" for s in ("left", "right") for j in LEG_JOINTS + ARM_JOINTS}
    assert set(robot.joint_names) == expected
    assert robot.nq == 7 + 18 and robot.nv == 6 + 18
    for frame in ("left_sole", "right_sole", "torso"):
        assert robot.pin_model.existFrame(frame)


def test_knee_zero_is_straight_and_positive_flexes(robot: RobotModel) -> None:
    model = robot.pin_model
    data = model.createData()
    for side in ("left", "right"):
        knee = robot.joint_index(f"{side}_knee")
        assert robot.q_lower_rad[knee] == 0.0
        assert robot.q_upper_rad[knee] > 1.0
        q = robot.neutral_q()
        pin.framesForwardKinematics(model, data, q)
        straight = data.oMf[model.getFrameId(f"{side}_sole")].translation.copy()
        q[7 + knee] = 0.5
        pin.framesForwardKinematics(model, data, q)
        flexed = data.oMf[model.getFrameId(f"{side}_sole")].translation
        assert flexed[0] < straight[0] - 0.02  # the foot swings backward
        assert flexed[2] > straight[2] + 0.01  # and up: the leg is shorter


def test_sole_frames_are_the_sole_centres_z_up(robot: RobotModel) -> None:
    model = robot.pin_model
    data = model.createData()
    pin.framesForwardKinematics(model, data, robot.neutral_q())
    for side, sign in (("left", 1), ("right", -1)):
        placement = data.oMf[model.getFrameId(f"{side}_sole")]
        np.testing.assert_allclose(placement.rotation, np.eye(3), atol=1e-12)
        assert abs(placement.translation[2]) < 1e-12  # on the ground when standing
        assert sign * placement.translation[1] > 0
    assert robot.sole_size_m[0] > robot.sole_size_m[1] > 0.03  # a real, box-shaped sole
    text = robot.urdf_text
    assert text.count("<collision>") >= 2


def test_standing_height_mass_and_inertias(robot: RobotModel) -> None:
    assert abs(standing_height_m(robot) - 0.58) <= 0.005
    assert 2.0 < robot.mass_kg < 6.0  # a few kilograms
    for inertia in robot.pin_model.inertias[1:]:
        assert inertia.mass > 0.0
        eig = np.linalg.eigvalsh(inertia.inertia)
        assert eig.min() > 0.0
        assert eig.max() <= eig.sum() - eig.max() + 1e-12  # triangle inequality: physical


def test_upright_com_height(robot: RobotModel) -> None:
    com = com_position_m(robot, robot.neutral_q())
    assert abs(com[2] - 0.2941) <= 0.002
    assert abs(com[0]) < 0.01 and abs(com[1]) < 1e-9


def test_reachable_com_height_range(com_range: tuple[float, float]) -> None:
    lowest, highest = com_range
    assert 0.290 <= highest <= 0.297
    assert 0.21 <= lowest <= 0.24


def test_load_errors_name_the_problem(tmp_path: Path) -> None:
    missing = tmp_path / "nope.urdf"
    try:
        load_robot_model(missing)
    except FileNotFoundError as exc:
        assert "nope.urdf" in str(exc)
    else:
        raise AssertionError("a missing URDF must raise")
    broken = tmp_path / "no_sole.urdf"
    broken.write_text(default_urdf_path().read_text().replace('"left_sole"', '"left_toe"'))
    try:
        load_robot_model(broken)
    except ValueError as exc:
        assert "left_sole" in str(exc)
    else:
        raise AssertionError("a URDF without left_sole must be refused")


def test_cli_model_urdf_prints_the_installed_path() -> None:
    proc = run_cli("model", "--urdf")
    assert proc.returncode == 0, proc.stderr
    path = Path(proc.stdout.strip())
    assert path.is_absolute() and path.is_file()
    assert path == default_urdf_path()


def test_cli_model_summary(robot: RobotModel, com_range: tuple[float, float]) -> None:
    proc = run_cli("model", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["dof"] == 18
    assert abs(summary["mass_kg"] - robot.mass_kg) < 1e-12
    np.testing.assert_allclose(summary["com_height_range_m"], com_range, atol=1e-6)
    assert summary["joints"]["left_knee"]["lower_rad"] == 0.0
    text = run_cli("model")
    assert text.returncode == 0
    for word in ("mass", "DOF", "COM height range", "left_knee"):
        assert word in text.stdout
