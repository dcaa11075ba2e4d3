"""The PyBullet whole-body robot (paper IV.B, DESIGN §8): the URDF with its distributed
mass on a flat ground with sole friction (slip allowed), driven by joint torques.

Physics only: the servos that turn CAN commands into torques are ``servo_emulator``.
Each robot owns its own PyBullet client (``DIRECT``), so several can live in one process.
The URDF is loaded as it is: PyBullet's ``URDF_MERGE_FIXED_LINKS`` would be faster but
misplaces the merged base's centre of mass (measured: 2.5 cm instead of 7.5 cm above the
pelvis). The base pose reported here is the pelvis frame (PyBullet's own base pose is the
base's inertial frame, converted back). Each joint gets the servo's reflected rotor inertia (armature)
added about its axis: PyBullet has no armature, and without it the small distal links
make an explicit PD law at 1 kHz unstable (measured: elbows oscillating at ~8 rad/s).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from minihumanoid import native
from minihumanoid.sim import SOLE_FRICTION

SOLE_LINKS = ("left_foot", "right_foot")
SOLE_FRAMES = ("left_sole", "right_sole")  # the URDF's sole frames (centre of the sole's face)


@dataclass(frozen=True)
class PhysicsParams:
    time_step_s: float = 1e-3
    sole_friction: float = SOLE_FRICTION
    # the plant unlike the model the controller has of it (beyond the paper's conditions):
    mass_scale: float = 1.0  # every link's mass and inertia times this
    floor_slope_rad: float = 0.0  # the floor pitched about y: rising toward +x when > 0
    floor_step_m: float = 0.0  # a step up in the floor this high, from floor_step_x_m on
    floor_step_x_m: float = 0.45  # (fig8/fig10 reach it at ~4.5 s, walking at the limit)
    solver_iterations: int = 50
    gravity_m_s2: float = 9.81


@dataclass(frozen=True)
class SoleContacts:
    """The (left, right) soles on the ground, as PyBullet's contact points say."""

    points: tuple[int, int]  # contact points (4: flat)
    force_n: np.ndarray  # (2,) normal force (N)
    cop_m: np.ndarray  # (2, 2) each sole's centre of pressure [x, y] on the ground; NaN off it

    @property
    def cop_xy(self) -> np.ndarray | None:
        """The robot's centre of pressure, both soles together; None in the air."""
        total = float(self.force_n.sum())
        if total <= 0.0:
            return None
        on = self.force_n > 0.0
        return self.force_n[on] @ self.cop_m[on] / total


class PyBulletRobot:
    """One robot on a plane in its own PyBullet client."""

    def __init__(
        self,
        urdf_path: str,
        joint_names: Sequence[str],
        q0: np.ndarray,
        armature_kg_m2: Sequence[float],
        params: PhysicsParams | None = None,
    ) -> None:
        self.params = params or PhysicsParams()
        self.client = pb.connect(pb.DIRECT)
        c = self.client
        pb.setGravity(0, 0, -self.params.gravity_m_s2, physicsClientId=c)
        pb.setTimeStep(self.params.time_step_s, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=self.params.solver_iterations, physicsClientId=c)
        self.plane = pb.createMultiBody(
            0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c), physicsClientId=c
        )
        pb.changeDynamics(self.plane, -1, lateralFriction=1.0, physicsClientId=c)
        if self.params.floor_slope_rad:
            pitched = pb.getQuaternionFromEuler([0.0, -self.params.floor_slope_rad, 0.0])
            pb.resetBasePositionAndOrientation(self.plane, [0, 0, 0], pitched, physicsClientId=c)
        self.ground = [self.plane]  # what the soles stand on: the floor, and a step on it
        if self.params.floor_step_m > 0.0:
            half = [5.0, 5.0, self.params.floor_step_m / 2]
            step = pb.createMultiBody(
                0,
                pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c),
                basePosition=[self.params.floor_step_x_m + half[0], 0.0, half[2]],
                physicsClientId=c,
            )
            pb.changeDynamics(step, -1, lateralFriction=1.0, physicsClientId=c)
            self.ground.append(step)
        self._pushes: list[tuple[float, float, np.ndarray]] = []  # (from, until, force N) on the pelvis
        with native.silenced(1):  # PyBullet's URDF importer prints every merged link to C stdout
            self.body = pb.loadURDF(
                urdf_path,
                flags=pb.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=c,
            )
        by_name = {}
        link_by_name = {}
        for j in range(pb.getNumJoints(self.body, physicsClientId=c)):
            info = pb.getJointInfo(self.body, j, physicsClientId=c)
            by_name[info[1].decode()] = j
            link_by_name[info[12].decode()] = j
        missing = [n for n in joint_names if n not in by_name]
        if missing:
            raise ValueError(f"{urdf_path}: PyBullet finds no joint {missing[0]!r}")
        self.joint_ids = [by_name[n] for n in joint_names]
        self.sole_link_ids = [link_by_name[n] for n in SOLE_LINKS]
        self.sole_frame_ids = [link_by_name[n] for n in SOLE_FRAMES]
        for link in range(-1, pb.getNumJoints(self.body, physicsClientId=c)):
            pb.changeDynamics(
                self.body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0, physicsClientId=c
            )
        for link in self.sole_link_ids:
            pb.changeDynamics(self.body, link, lateralFriction=self.params.sole_friction, physicsClientId=c)
        if self.params.mass_scale != 1.0:  # the robot heavier or lighter than its URDF says
            for link in range(-1, pb.getNumJoints(self.body, physicsClientId=c)):
                info = pb.getDynamicsInfo(self.body, link, physicsClientId=c)
                pb.changeDynamics(
                    self.body,
                    link,
                    mass=info[0] * self.params.mass_scale,
                    localInertiaDiagonal=[i * self.params.mass_scale for i in info[2]],
                    physicsClientId=c,
                )
        for j, armature in zip(self.joint_ids, armature_kg_m2, strict=True):
            axis = np.abs(np.array(pb.getJointInfo(self.body, j, physicsClientId=c)[13]))
            inertia = np.array(pb.getDynamicsInfo(self.body, j, physicsClientId=c)[2])
            pb.changeDynamics(
                self.body, j, localInertiaDiagonal=list(inertia + armature * axis), physicsClientId=c
            )
        # the servos, not PyBullet's default velocity motors, drive the joints
        pb.setJointMotorControlArray(
            self.body,
            self.joint_ids,
            pb.VELOCITY_CONTROL,
            forces=[0.0] * len(self.joint_ids),
            physicsClientId=c,
        )
        info = pb.getDynamicsInfo(self.body, -1, physicsClientId=c)
        self._base_inertial = (info[3], info[4])  # merged inertial frame in the pelvis frame
        self._masses = np.array(
            [pb.getDynamicsInfo(self.body, i, physicsClientId=c)[0] for i in range(-1, len(by_name))]
        )
        self.mass_kg = float(self._masses.sum())
        self._gantry: int | None = None
        self.t_s = 0.0
        self.reset(q0)

    # ---- state --------------------------------------------------------------------------
    def reset(self, q: np.ndarray) -> None:
        """Put the robot at configuration ``q`` (Pinocchio layout), at rest."""
        c = self.client
        pos, orn = pb.multiplyTransforms(q[:3], q[3:7], *self._base_inertial, physicsClientId=c)
        pb.resetBasePositionAndOrientation(self.body, pos, orn, physicsClientId=c)
        pb.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for j, angle in zip(self.joint_ids, q[7:], strict=True):
            pb.resetJointState(self.body, j, float(angle), 0.0, physicsClientId=c)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint angles (rad) and rates (rad/s), in the order of ``joint_names``."""
        states = pb.getJointStates(self.body, self.joint_ids, physicsClientId=self.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Pelvis position (m) and orientation quaternion (x, y, z, w) in the world."""
        c = self.client
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
        inv_pos, inv_orn = pb.invertTransform(*self._base_inertial, physicsClientId=c)
        pos, orn = pb.multiplyTransforms(pos, orn, inv_pos, inv_orn, physicsClientId=c)
        return np.array(pos), np.array(orn)

    def rotation_matrix(self, quaternion_xyzw: np.ndarray) -> np.ndarray:
        """3x3 rotation of a quaternion (x, y, z, w)."""
        flat = pb.getMatrixFromQuaternion(quaternion_xyzw, physicsClientId=self.client)
        return np.array(flat).reshape(3, 3)

    def base_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """Linear velocity of the base's centre of mass and angular velocity, world frame."""
        linear, angular = pb.getBaseVelocity(self.body, physicsClientId=self.client)
        return np.array(linear), np.array(angular)

    def com(self) -> np.ndarray:
        """The whole robot's centre of mass in the world (ground truth)."""
        c = self.client
        positions = [pb.getBasePositionAndOrientation(self.body, physicsClientId=c)[0]]
        n = len(self._masses) - 1
        positions += [s[0] for s in pb.getLinkStates(self.body, list(range(n)), physicsClientId=c)]
        return self._masses @ np.array(positions) / self.mass_kg

    def sole_contacts(self) -> SoleContacts:
        """Each sole's contact with the ground, from PyBullet's contact points: how many,
        the normal force and where it acts (the centre of pressure)."""
        c = self.client
        points, forces, cops = [], [], []
        for link in self.sole_link_ids:
            contact = [
                p
                for ground in self.ground
                for p in pb.getContactPoints(self.body, ground, link, -1, physicsClientId=c)
            ]
            # (positionOnB: the point on the ground; normalForce, N)
            f = np.array([p[9] for p in contact])
            where = np.array([p[6][:2] for p in contact]).reshape(-1, 2)
            total = float(f.sum())
            points.append(len(contact))
            forces.append(total)
            cops.append(f @ where / total if total > 0.0 else np.full(2, np.nan))
        return SoleContacts(tuple(points), np.array(forces), np.array(cops))

    def sole_poses(self) -> np.ndarray:
        """[x, y, z, yaw] of the (left, right) sole frames in the world: where the soles
        really are (slip included), beside where the controller's estimate has them."""
        c = self.client
        poses = np.empty((2, 4))
        states = pb.getLinkStates(self.body, self.sole_frame_ids, physicsClientId=c)
        for row, state in zip(poses, states, strict=True):
            row[:3] = state[4]
            row[3] = pb.getEulerFromQuaternion(state[5], physicsClientId=c)[2]
        return poses

    # ---- stepping -------------------------------------------------------------------------
    def step(self, torque_nm: np.ndarray) -> None:
        """Apply joint torques for one physics step."""
        pb.setJointMotorControlArray(  # a list: pybullet reads a numpy array item by item
            self.body,
            self.joint_ids,
            pb.TORQUE_CONTROL,
            forces=torque_nm.tolist(),
            physicsClientId=self.client,
        )
        for start_s, end_s, force_n in self._pushes:
            if start_s <= self.t_s < end_s:  # (external forces last one step in PyBullet)
                position, _ = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
                pb.applyExternalForce(
                    self.body, -1, force_n.tolist(), position, pb.WORLD_FRAME, physicsClientId=self.client
                )
        pb.stepSimulation(physicsClientId=self.client)
        self.t_s += self.params.time_step_s

    def push(self, at_s: float, impulse_ns: Sequence[float], duration_s: float) -> None:
        """A horizontal push on the pelvis: ``impulse_ns`` [x, y] (N s, the world frame) spread
        over ``duration_s`` from the physics time ``at_s`` on."""
        force = np.array([impulse_ns[0], impulse_ns[1], 0.0]) / duration_s
        self._pushes.append((at_s, at_s + duration_s, force))

    def hold_base(self, held: bool) -> None:
        """Hold the pelvis where it is (a gantry, while the servos ramp in) or let it go."""
        c = self.client
        if held and self._gantry is None:
            pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
            self._gantry = pb.createConstraint(
                self.body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos, [0, 0, 0, 1], orn,
                physicsClientId=c,
            )  # fmt: skip
        elif not held and self._gantry is not None:
            pb.removeConstraint(self._gantry, physicsClientId=c)
            self._gantry = None

    def close(self) -> None:
        with contextlib.suppress(pb.error):
            pb.disconnect(self.client)
