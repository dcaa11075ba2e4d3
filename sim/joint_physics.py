"""A servo-level robot: every joint a rotor-plus-load inertia under its servo's torque, the
pelvis held upright in place (a robot on a test stand). Behind the emulated servos it
stands in for PyBullet where the robot's physics is not what is measured — the loop
benchmark — at a few microseconds per step instead of a few hundred.

It has the physics interface ``EmulatedRobot`` uses (``joint_state``, ``step``,
``base_pose``, ``base_velocity``, ``rotation_matrix``, ``t_s``, ``params``) and
``hold_base`` / ``close`` as ``WholeBodySim`` callers expect.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from minihumanoid.sim.pybullet_robot import PhysicsParams

LOAD_INERTIA_KG_M2 = 0.01  # a limb segment seen from its joint, order of magnitude


class JointInertiaPhysics:
    """Semi-implicit Euler per joint: I dω/dt = τ, no gravity, no coupling."""

    def __init__(
        self, q0: np.ndarray, armature_kg_m2: Sequence[float], params: PhysicsParams | None = None
    ) -> None:
        self.params = params or PhysicsParams()
        self.q = np.array(q0[7:], dtype=float)
        self.omega = np.zeros_like(self.q)
        self.inverse_inertia = 1.0 / (np.asarray(armature_kg_m2, dtype=float) + LOAD_INERTIA_KG_M2)
        self.t_s = 0.0
        self._position = np.array(q0[:3], dtype=float)
        self._orientation = np.array([0.0, 0.0, 0.0, 1.0])

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.q.copy(), self.omega.copy()

    def step(self, torque_nm: np.ndarray) -> None:
        dt = self.params.time_step_s
        self.omega += torque_nm * self.inverse_inertia * dt
        self.q += self.omega * dt
        self.t_s += dt

    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._position.copy(), self._orientation.copy()

    def base_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(3), np.zeros(3)

    def rotation_matrix(self, quaternion_xyzw: np.ndarray) -> np.ndarray:
        return pin.Quaternion(np.asarray(quaternion_xyzw, dtype=float)).toRotationMatrix()

    def hold_base(self, held: bool) -> None:
        """The pelvis is always held: nothing to do."""

    def close(self) -> None:
        """No resources."""
