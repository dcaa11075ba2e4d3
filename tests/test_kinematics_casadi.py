"""CasADi kinematics against Pinocchio at 500+ random configurations (<= 1e-9)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from minihumanoid.controllers.kinematics_casadi import build_symbolic_kinematics, kinematics_function
from minihumanoid.controllers.robot_model import RobotModel

N_CONFIGURATIONS = 500
TOLERANCE = 1e-9


def _random_configuration(robot: RobotModel, rng: np.random.Generator) -> np.ndarray:
    q = np.empty(robot.nq)
    q[0:3] = rng.uniform(-1.0, 1.0, 3)
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    q[7:] = rng.uniform(robot.q_lower_rad, robot.q_upper_rad)
    return q


@pytest.fixture(scope="module")
def frames(robot: RobotModel) -> tuple[str, ...]:
    # the task frames plus every body frame, so the whole chain is checked
    bodies = tuple(f.name for f in robot.pin_model.frames if f.type == pin.FrameType.BODY)
    return tuple(dict.fromkeys(("left_sole", "right_sole", "torso", *bodies)))


def test_poses_com_and_jacobians_match_pinocchio(robot: RobotModel, frames: tuple[str, ...]) -> None:
    fn = kinematics_function(build_symbolic_kinematics(robot), frames)
    model = robot.pin_model
    data = model.createData()
    rng = np.random.default_rng(20261213)
    worst = {"position": 0.0, "rotation": 0.0, "jacobian": 0.0, "com": 0.0, "com_jacobian": 0.0}
    for _ in range(N_CONFIGURATIONS):
        q = _random_configuration(robot, rng)
        out = [np.array(x) for x in fn(q)]
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        for i, name in enumerate(frames):
            fid = model.getFrameId(name)
            position, rotation, jacobian = out[3 * i], out[3 * i + 1], out[3 * i + 2]
            worst["position"] = max(
                worst["position"], np.abs(position.ravel() - data.oMf[fid].translation).max()
            )
            worst["rotation"] = max(worst["rotation"], np.abs(rotation - data.oMf[fid].rotation).max())
            expected = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            worst["jacobian"] = max(worst["jacobian"], np.abs(jacobian - expected).max())
        com = pin.centerOfMass(model, data, q)
        worst["com"] = max(worst["com"], np.abs(out[-2].ravel() - com).max())
        worst["com_jacobian"] = max(
            worst["com_jacobian"], np.abs(out[-1] - pin.jacobianCenterOfMass(model, data, q)).max()
        )
    assert all(v <= TOLERANCE for v in worst.values()), worst


def test_jacobian_is_the_derivative_along_pinocchio_integrate(robot: RobotModel) -> None:
    """The tangent convention: d/dt FK(integrate(q, t v)) = J v (checked by differences)."""
    fn = kinematics_function(build_symbolic_kinematics(robot), ("left_sole",))
    model = robot.pin_model
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = _random_configuration(robot, rng)
        q[7:] = np.clip(q[7:], robot.q_lower_rad + 0.01, robot.q_upper_rad - 0.01)
        v = rng.normal(size=robot.nv)
        h = 1e-6
        plus = [np.array(x) for x in fn(pin.integrate(model, q, h * v))]
        minus = [np.array(x) for x in fn(pin.integrate(model, q, -h * v))]
        here = [np.array(x) for x in fn(q)]
        velocity = (plus[0] - minus[0]).ravel() / (2 * h)
        np.testing.assert_allclose(here[2][:3] @ v, velocity, atol=1e-6)
        com_velocity = (plus[3] - minus[3]).ravel() / (2 * h)
        np.testing.assert_allclose(here[4] @ v, com_velocity, atol=1e-6)
