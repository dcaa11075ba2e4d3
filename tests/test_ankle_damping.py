import numpy as np
import pinocchio as pin

from minihumanoid.controllers.ankle_damping import (
    AnkleDampingParams,
    ankle_joint_indices,
    damping_step,
    desired_ankle_torques,
    desired_sole_cops,
)
from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.controllers.whole_body_ik import stance_configuration


def test_damping_step_yields_toward_the_desired_torque_bounded_and_recovers():
    params = AnkleDampingParams(damping_nm_s_rad=5.0, recovery_s=0.5, limit_rad=0.1)
    zero = np.zeros(4)
    # measured above desired on the loaded left ankle: its target is lowered; the swing right one is not moved
    step = damping_step(params, zero, np.zeros(4), np.array([1.0, -1.0, 1.0, 1.0]), (1.0, 0.0), 0.004)
    np.testing.assert_allclose(step, [-0.0008, 0.0008, 0.0, 0.0])
    # bounded, and an offset with no error decays
    big = damping_step(params, zero, np.full(4, 100.0), zero, (0.5, 0.5), 1.0)
    np.testing.assert_allclose(big, np.full(4, 0.1))
    decayed = damping_step(params, np.full(4, 0.05), zero, zero, (0.5, 0.5), 0.004)
    assert np.all(decayed < 0.05) and np.all(decayed > 0.0)


def test_sole_cops_share_the_zmp_and_stay_on_the_soles():
    soles = (np.array([0.0, 0.04]), np.array([0.0, -0.04]))
    cops = desired_sole_cops(soles, (0.0, 0.0), (0.5, 0.5), np.array([0.01, 0.005]), (0.1, 0.05), 0.9)
    np.testing.assert_allclose(0.5 * cops[0] + 0.5 * cops[1], [0.01, 0.005])
    far = desired_sole_cops(soles, (0.0, 0.0), (1.0, 0.0), np.array([0.2, 0.2]), (0.1, 0.05), 0.9)
    np.testing.assert_allclose(far[0], [0.045, 0.04 + 0.0225])


def test_ankle_torques_are_the_sole_wrench_through_the_sole_jacobian():
    """tau_des = -(J_sole^T W) at the ankles, W a vertical force at each sole's CoP: checked
    against the sole frames' own Jacobians on random configurations, then what it means
    standing: a CoP ahead of the ankle needs a torque of the other sign than one behind."""
    robot = default_robot_model()
    model, data = robot.pin_model, robot.pin_model.createData()
    reference_data = model.createData()
    ankles = ankle_joint_indices(robot)
    rng = np.random.default_rng(7)
    for _ in range(25):
        q = stance_configuration(robot, 0.26).copy()
        q[7:] += rng.normal(0.0, 0.2, model.nq - 7)
        q[3:7] = pin.Quaternion(pin.exp3(rng.normal(0.0, 0.3, 3))).coeffs()
        cops = [rng.normal(0.0, 0.05, 2) + [0.0, 0.04], rng.normal(0.0, 0.05, 2) - [0.0, 0.04]]
        forces = (float(rng.uniform(0.0, 40.0)), float(rng.uniform(-5.0, 40.0)))
        expected = np.zeros(4)
        pin.computeJointJacobians(model, reference_data, q)
        pin.updateFramePlacements(model, reference_data)
        for side, (frame, cop, fz) in enumerate(zip(("left_sole", "right_sole"), cops, forces, strict=True)):
            if fz <= 0.0:
                continue
            fid = robot.frame_ids[frame]
            arm = np.array([cop[0], cop[1], 0.0]) - reference_data.oMf[fid].translation
            wrench = np.concatenate([[0.0, 0.0, fz], np.cross(arm, [0.0, 0.0, fz])])
            generalised = pin.getFrameJacobian(model, reference_data, fid, pin.LOCAL_WORLD_ALIGNED).T @ wrench
            expected[2 * side : 2 * side + 2] = -generalised[6 + ankles[2 * side : 2 * side + 2]]
        np.testing.assert_allclose(
            desired_ankle_torques(robot, data, q, cops, forces, ankles), expected, atol=1e-12
        )
    q = stance_configuration(robot, 0.26)
    left = robot_sole_xy(robot, q, "left_sole")
    ahead = desired_ankle_torques(robot, data, q, [left + [0.03, 0.0], left], (19.0, 0.0), ankles)
    behind = desired_ankle_torques(robot, data, q, [left - [0.03, 0.0], left], (19.0, 0.0), ankles)
    assert abs(ahead[0]) > 0.5 and np.sign(ahead[0]) == -np.sign(behind[0])  # pitch: 19 N x 3 cm
    assert abs(ahead[1]) < 1e-9 and ahead[2] == ahead[3] == 0.0  # no roll torque; the right sole unloaded


def robot_sole_xy(robot, q: np.ndarray, frame: str) -> np.ndarray:
    data = robot.pin_model.createData()
    pin.framesForwardKinematics(robot.pin_model, data, q)
    return np.array(data.oMf[robot.frame_ids[frame]].translation[:2])
