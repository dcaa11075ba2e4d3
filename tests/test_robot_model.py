"""The robot model: the URDF matches DESIGN §5 and the issue's numbers."""

from __future__ import annotations

import json
import re
import runpy
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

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


def test_a_urdf_whose_numbers_are_not_a_robot_is_refused_naming_what(tmp_path: Path) -> None:
    """urdfdom skips an inertial it cannot parse (the link then weighs nothing) and takes a
    negative mass or an absurd one: each would walk with the wrong weight. Refused, named."""
    text = default_urdf_path().read_text()
    pelvis_mass, knee = '<mass value="0.35"/>', 'name="left_knee"'
    assert text.count(pelvis_mass) >= 1 and knee in text
    knee_limit = text[text.index("<limit", text.index(knee)) :].split("/>", 1)[0]
    lower = knee_limit.split('lower="', 1)[1].split('"', 1)[0]
    pelvis = text[text.index('<link name="pelvis"') :].split("</link>", 1)[0]
    joint = text[text.index('<joint name="left_knee"') :].split("</joint>", 1)[0]
    pelvis_origin = '<origin xyz="0 0 0" rpy="0 0 0"/>'  # its inertial's: the first in the link
    knee_origin, knee_axis = '<origin xyz="0 0 -0.115" rpy="0 0 0"/>', '<axis xyz="0 1 0"/>'
    assert pelvis_origin in pelvis and knee_origin in joint and knee_axis in joint

    def in_pelvis(old: str, new: str) -> str:
        return text.replace(pelvis, pelvis.replace(old, new, 1), 1)

    def in_knee(old: str, new: str) -> str:
        return text.replace(joint, joint.replace(old, new, 1), 1)

    cases = [
        (text.replace(pelvis_mass, '<mass value="heavy"/>', 1), "link 'pelvis' mass 'heavy' is not a number"),
        (
            text.replace(pelvis_mass, '<mass value="-1"/>', 1),
            "link 'pelvis' mass '-1' must be a finite number",
        ),
        (text.replace(pelvis_mass, '<mass value="nan"/>', 1), "mass 'nan' must be a finite number"),
        (text.replace(pelvis_mass, '<mass value="1e300"/>', 1), "the robot's mass is 1e+300 kg"),
        (text.replace('ixx="4.929167e-04"', 'ixx="-1"', 1), "link 'pelvis' inertia ixx '-1' must be"),
        (
            text.replace(knee_limit, knee_limit.replace('effort="', 'effort="x', 1), 1),
            "joint 'left_knee' limit effort",
        ),
        (
            text.replace(knee_limit, knee_limit.replace(f'lower="{lower}"', 'lower="3"', 1), 1),
            "joint 'left_knee' needs",
        ),
        # kinematics that are not numbers: urdfdom loads each, and the simulator or the
        # planner met them later (a NaN quaternion in hil, 1e298 m planning heights)
        (in_pelvis(pelvis_origin, '<origin xyz="nan 0 0" rpy="0 0 0"/>'), "link 'pelvis' origin xyz"),
        (in_knee(knee_origin, '<origin xyz="1e300 0 -0.1" rpy="0 0 0"/>'), "is beyond 10"),
        (in_knee(knee_origin, '<origin xyz="0 0 -0.115" rpy="0 inf 0"/>'), "origin rpy"),
        (in_knee(knee_origin, '<origin xyz="0 0" rpy="0 0 0"/>'), "must be three finite numbers"),
        (in_knee(knee_axis, '<axis xyz="0 0 0"/>'), "joint 'left_knee' axis '0 0 0' is zero"),
        (in_knee(knee_axis, '<axis xyz="0 y 0"/>'), "joint 'left_knee' axis '0 y 0' must be"),
        (in_knee('velocity="8"', 'velocity="0"'), "joint 'left_knee' limit velocity is 0: the joint could"),
        (in_knee('effort="6"', 'effort="0"'), "joint 'left_knee' limit effort is 0"),
    ]
    for k, (urdf, message) in enumerate(cases):
        path = tmp_path / f"bad{k}.urdf"
        path.write_text(urdf)
        with pytest.raises(ValueError, match=re.escape(message)):
            load_robot_model(path)
    # a fixed joint's zero axis (exporters write one; urdfdom ignores it): accepted
    torso = text[text.index('<joint name="torso_joint" type="fixed">') :].split("</joint>", 1)[0]
    path = tmp_path / "fixed_axis.urdf"
    path.write_text(
        text.replace(
            torso, torso.replace('<child link="torso"/>', '<child link="torso"/><axis xyz="0 0 0"/>', 1), 1
        )
    )
    assert '<axis xyz="0 0 0"/>' in path.read_text()
    assert load_robot_model(path).n_joints == load_robot_model().n_joints
    path = tmp_path / "massless.urdf"  # a massless link is a URDF's own (a frame): accepted
    path.write_text(text.replace(pelvis_mass, '<mass value="0"/>', 1))
    assert abs(load_robot_model(path).mass_kg - (load_robot_model().mass_kg - 0.35)) < 1e-9
