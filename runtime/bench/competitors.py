"""Benchmark adapters for the third-party IK libraries ``bench ik`` compares us with.

One adapter per library -- pink (PyPI ``pin-pink``), placo and mink (MuJoCo-based) -- all
behind the same small interface (``IkLibraryAdapter``), so that the benchmark drives them
exactly like our own IK: ``reset(q0)``, then per control tick ``set_targets(...)`` and
``tick(dt)`` (one differential-IK solve plus the integration of the configuration by dt,
the way each library is used in a control loop), and ``configuration()`` to read back q in
our Pinocchio layout ``[x, y, z, qx, qy, qz, qw, joints in robot.joint_names order]``.

The task set is the same for the three and as strong as each library allows:

* both soles (``left_sole``, ``right_sole``): hard equality constraints (6-D poses);
* torso orientation: a soft task with a high cost (``TORSO_ORIENTATION_COST``);
* the six arm joints: a soft posture task with a high cost (``ARM_POSTURE_COST``);
* the centre of mass: a soft task of cost 1 (``COM_COST``);
* joint position limits (each library's own mechanism), and joint velocity limits where
  the library enables them in its typical use (see each adapter);
* a small Tikhonov damping on the step where the library's solve takes one.

Costs are in pink's and mink's unit ([cost] per [m] or [rad]: the objective is
``sum ||cost * residual||^2``); placo's soft-task weights multiply the *squared* residual,
so placo gets ``cost**2`` for the same objective. Task gains are the libraries' defaults
(1: dead-beat). Every QP that lets us choose its solver uses ``daqp``.

Nothing here is tuned per library: the costs and damping are the same for pink and mink,
and mirror those libraries' humanoid examples (see ``DAMPING``); placo keeps its own
built-in regularisation unless ``damping`` is given.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import pinocchio as pin

from minihumanoid.controllers.robot_model import ARM_JOINTS, SOLE_FRAMES, TORSO_FRAME, RobotModel

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping

QP_SOLVER = "daqp"
COM_COST = 1.0  # [cost] / [m]
TORSO_ORIENTATION_COST = 10.0  # [cost] / [rad]
ARM_POSTURE_COST = 10.0  # [cost] / [rad]
# Tikhonov damping of the step, [cost]^2 / [tangent unit]. pink's and mink's humanoid examples
# damp 0.01 (pink, G1) and 0.1 (mink, G1) against a COM cost of 200, i.e. 2.5e-7 and 2.5e-6
# of the COM cost squared; with our COM cost of 1 that is ~1e-6. (Their ``solve_ik`` default
# is 1e-12.) Near the straight-knee singularity the behaviour depends on this value: with
# 1e-6 pink's and mink's knees chatter against the limit when the COM is asked too high,
# with 1e-12 they stay still; pass ``damping=`` to compare.
DAMPING = 1e-6

Pose = tuple[np.ndarray, np.ndarray]  # (position (3,), rotation (3, 3)) in the world frame


class IkLibraryAdapter(Protocol):
    """What the benchmark needs from an IK library."""

    name: str

    def reset(self, q0: np.ndarray) -> None:
        """Set the configuration to ``q0`` (Pinocchio layout, nq = 25) and hold it: the
        targets become the soles, COM, torso rotation and arm angles of ``q0``."""
        ...

    def set_targets(
        self,
        left_sole: Pose,
        right_sole: Pose,
        com: np.ndarray,
        torso_rotation: np.ndarray,
        arm_posture: Mapping[str, float],
    ) -> None:
        """Targets of the next ticks, all in the world frame; ``arm_posture`` maps arm joint
        names to angles (rad)."""
        ...

    def tick(self, dt: float) -> None:
        """One differential-IK solve and the integration of the configuration by ``dt``."""
        ...

    def configuration(self) -> np.ndarray:
        """The current configuration, in the Pinocchio layout."""
        ...


def arm_joint_names() -> tuple[str, ...]:
    """The arm joints the posture task holds, left arm first."""
    return tuple(f"{side}_{joint}" for side in ("left", "right") for joint in ARM_JOINTS)


class _Targets:
    """The current targets of one adapter; ``reset`` sets them to hold a configuration."""

    def __init__(self, robot: RobotModel, q: np.ndarray) -> None:
        model = robot.pin_model
        data = model.createData()
        pin.framesForwardKinematics(model, data, q)
        left, right = (data.oMf[robot.frame_ids[name]] for name in SOLE_FRAMES)
        self.left_sole: Pose = (left.translation.copy(), left.rotation.copy())
        self.right_sole: Pose = (right.translation.copy(), right.rotation.copy())
        self.com: np.ndarray = pin.centerOfMass(model, data, q, False).copy()
        self.torso_rotation: np.ndarray = data.oMf[robot.frame_ids[TORSO_FRAME]].rotation.copy()
        self.arm_posture: dict[str, float] = {
            name: float(q[7 + robot.joint_index(name)]) for name in arm_joint_names()
        }

    def update(
        self,
        left_sole: Pose,
        right_sole: Pose,
        com: np.ndarray,
        torso_rotation: np.ndarray,
        arm_posture: Mapping[str, float],
    ) -> None:
        """New targets; arm joints missing from ``arm_posture`` keep their previous target."""
        for name in arm_posture:
            if name not in self.arm_posture:
                raise KeyError(f"{name!r} is not an arm joint; arm joints are {', '.join(self.arm_posture)}")
        self.left_sole = _pose(left_sole)
        self.right_sole = _pose(right_sole)
        self.com = np.asarray(com, dtype=float).reshape(3).copy()
        self.torso_rotation = np.asarray(torso_rotation, dtype=float).reshape(3, 3).copy()
        self.arm_posture.update({name: float(value) for name, value in arm_posture.items()})


def _pose(pose: Pose) -> Pose:
    position = np.asarray(pose[0], dtype=float).reshape(3).copy()
    rotation = np.asarray(pose[1], dtype=float).reshape(3, 3).copy()
    return position, rotation


def homogeneous(pose: Pose) -> np.ndarray:
    """A (position, rotation) pose as a 4x4 transform."""
    transform = np.eye(4)
    transform[:3, :3] = pose[1]
    transform[:3, 3] = pose[0]
    return transform


def _check_q(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float).reshape(-1)
    if q.shape[0] != robot.nq:
        raise ValueError(f"q has {q.shape[0]} coordinates; the robot has nq = {robot.nq}")
    return q


class _TargetsAdapter:
    """What the three adapters share: targets kept in ``_Targets``, pushed by ``_apply``."""

    _targets: _Targets

    def set_targets(
        self,
        left_sole: Pose,
        right_sole: Pose,
        com: np.ndarray,
        torso_rotation: np.ndarray,
        arm_posture: Mapping[str, float],
    ) -> None:
        """New targets (world frame); arm joints not in ``arm_posture`` keep theirs."""
        self._targets.update(left_sole, right_sole, com, torso_rotation, arm_posture)
        self._apply(self._targets)

    def _apply(self, targets: _Targets) -> None:
        raise NotImplementedError


class PinkAdapter(_TargetsAdapter):
    """pink (``pin-pink``): Pinocchio-based differential IK, one QP per tick.

    Tasks: the soles are ``FrameTask``s passed as ``constraints=`` to ``pink.solve_ik`` (pink
    4.x enforces them as hard equality constraints ``J dq = -e`` in the QP; their costs are
    unused);
    the torso is a ``FrameTask`` with orientation cost ``TORSO_ORIENTATION_COST`` and no
    position cost; the arms a ``PostureTask`` whose cost vector is ``ARM_POSTURE_COST`` on the
    six arm joints and 0 on the legs; the COM a ``ComTask`` of cost ``COM_COST``. Limits:
    pink's defaults, the ``ConfigurationLimit`` (gain 0.5) and the ``VelocityLimit`` from the
    URDF (8 rad/s, i.e. |dq| <= 8 mrad per 1 ms tick); ``velocity_limits=False`` keeps only
    the former. Damping ``DAMPING``; QP solver daqp. ``safety_break=False`` as in pink's
    humanoid examples (a straight knee sits on its limit, where round-off would otherwise stop
    the loop). Each tick is ``solve_ik`` then ``Configuration.integrate_inplace`` (which
    also runs the forward kinematics of the next tick).
    """

    name = "pink"

    def __init__(
        self,
        robot: RobotModel,
        damping: float = DAMPING,
        velocity_limits: bool = True,
        solver: str = QP_SOLVER,
    ) -> None:
        import pink
        from pink.limits import ConfigurationLimit, VelocityLimit
        from pink.tasks import ComTask, FrameTask, PostureTask

        self._pink = pink
        self._robot = robot
        # pink caches its limits and tangent space as attributes of the model: give it its own
        self._model = robot.pin_model.copy()
        self._damping = float(damping)
        self._solver = solver
        q0 = robot.neutral_q()
        self._configuration = pink.Configuration(self._model, self._model.createData(), q0)
        self._left = FrameTask(SOLE_FRAMES[0], position_cost=1.0, orientation_cost=1.0)
        self._right = FrameTask(SOLE_FRAMES[1], position_cost=1.0, orientation_cost=1.0)
        self._torso = FrameTask(TORSO_FRAME, position_cost=0.0, orientation_cost=TORSO_ORIENTATION_COST)
        self._com = ComTask(cost=COM_COST)
        arm_cost = np.zeros(robot.n_joints)
        self._arm_index = {name: robot.joint_index(name) for name in arm_joint_names()}
        arm_cost[list(self._arm_index.values())] = ARM_POSTURE_COST
        self._arms = PostureTask(cost=arm_cost)
        self._tasks = [self._torso, self._com, self._arms]
        self._constraints = [self._left, self._right]
        self._limits: list[Any] = [ConfigurationLimit(self._model)]
        if velocity_limits:
            self._limits.append(VelocityLimit(self._model))
        self._posture_q = q0.copy()
        self.reset(q0)

    def reset(self, q0: np.ndarray) -> None:
        """Set the configuration to ``q0`` and the targets to hold it."""
        q0 = _check_q(self._robot, q0)
        self._configuration.update(q0.copy())
        self._targets = _Targets(self._robot, q0)
        self._apply(self._targets)

    def _apply(self, targets: _Targets) -> None:
        self._left.set_target(pin.SE3(targets.left_sole[1], targets.left_sole[0]))
        self._right.set_target(pin.SE3(targets.right_sole[1], targets.right_sole[0]))
        self._torso.set_target(pin.SE3(targets.torso_rotation, np.zeros(3)))
        self._com.set_target(targets.com)
        for name, i in self._arm_index.items():
            self._posture_q[7 + i] = targets.arm_posture[name]
        self._arms.set_target(self._posture_q)

    def tick(self, dt: float) -> None:
        """One solve and the integration of the configuration by ``dt``."""
        velocity = self._pink.solve_ik(
            self._configuration,
            self._tasks,
            dt,
            solver=self._solver,
            damping=self._damping,
            limits=self._limits,
            constraints=self._constraints,
            safety_break=False,
        )
        self._configuration.integrate_inplace(velocity, dt)

    def configuration(self) -> np.ndarray:
        """The current configuration, in the Pinocchio layout."""
        return np.array(self._configuration.q, dtype=float)


class PlacoAdapter(_TargetsAdapter):
    """placo: C++ whole-body IK (``KinematicsSolver``), one QP per tick.

    Tasks: the soles are frame tasks configured ``"hard"`` (equality constraints, which
    placo eliminates by a QR decomposition before its QP); the torso an orientation task,
    the arms a joints task and the COM a COM task, all ``"soft"`` with weights
    ``TORSO_ORIENTATION_COST**2``, ``ARM_POSTURE_COST**2`` and ``COM_COST**2`` (placo weighs
    squared residuals). Limits: ``enable_joint_limits(True)`` (placo's default) and
    ``enable_velocity_limits(True)`` with ``solver.dt = dt`` (the URDF's 8 rad/s), as placo's
    humanoid example does; ``velocity_limits=False`` disables the latter. Regularisation:
    placo's built-in L2 term on the step (``problem.regularization``, 1e-8), which its docs
    describe as the default; ``damping`` adds a ``RegularizationTask`` of that weight on top
    (pass ``DAMPING`` to match pink and mink). The QP solver is placo's own (eiquadprog):
    placo offers no choice of solver. Each tick is ``robot.update_kinematics()`` then
    ``solver.solve(True)`` (solve and integrate), as in placo's examples.
    """

    name = "placo"

    def __init__(
        self,
        robot: RobotModel,
        damping: float | None = None,
        velocity_limits: bool = True,
    ) -> None:
        from minihumanoid.runtime.bench.placo_ik import PlacoIk

        self._robot = robot
        settings = placo_settings(damping, velocity_limits)
        self._ik = PlacoIk(str(robot.urdf_path), list(robot.joint_names), **settings)
        self.reset(robot.neutral_q())

    def reset(self, q0: np.ndarray) -> None:
        """Set the configuration to ``q0`` and the targets to hold it."""
        q0 = _check_q(self._robot, q0)
        self._ik.set_configuration(q0)
        self._targets = _Targets(self._robot, q0)
        self._apply(self._targets)

    def _apply(self, targets: _Targets) -> None:
        self._ik.apply(
            homogeneous(targets.left_sole),
            homogeneous(targets.right_sole),
            targets.torso_rotation,
            targets.com,
            targets.arm_posture,
        )

    def tick(self, dt: float) -> None:
        """One solve and the integration of the configuration by ``dt``."""
        self._ik.tick(dt)

    def configuration(self) -> np.ndarray:
        """The current configuration, in the Pinocchio layout."""
        return self._ik.configuration()


def placo_settings(damping: float | None = None, velocity_limits: bool = True) -> dict[str, Any]:
    """``PlacoIk``'s settings for the benchmark's tasks (placo weighs squared residuals)."""
    return {
        "frames": {"left_sole": SOLE_FRAMES[0], "right_sole": SOLE_FRAMES[1], "torso": TORSO_FRAME},
        "weights": {"torso": TORSO_ORIENTATION_COST**2, "arms": ARM_POSTURE_COST**2, "com": COM_COST**2},
        "arm_joints": list(arm_joint_names()),
        "damping": damping,
        "velocity_limits": velocity_limits,
    }


def hold_targets(robot: RobotModel, q: np.ndarray) -> _Targets:
    """The targets that hold ``q`` (what ``reset`` sets)."""
    return _Targets(robot, _check_q(robot, q))


def mujoco_model_from_urdf(robot: RobotModel) -> Any:
    """Compile the robot's URDF with MuJoCo, with a free joint on the root link.

    MuJoCo's URDF import fuses bodies attached by fixed joints unless told otherwise: the
    ``<mujoco><compiler fusestatic="false"/></mujoco>`` element we add keeps ``torso``,
    ``left_sole`` and ``right_sole`` as bodies (frame type ``"body"`` in mink). The free
    joint is added to the root body through ``MjSpec``.
    """
    import mujoco

    urdf = ET.fromstring(robot.urdf_text)
    children = {child.get("link") for child in urdf.iter("child")}
    roots = [link.get("name") for link in urdf.iter("link") if link.get("name") not in children]
    extension = ET.Element("mujoco")
    ET.SubElement(extension, "compiler", {"fusestatic": "false", "discardvisual": "true"})
    urdf.insert(0, extension)
    spec = mujoco.MjSpec.from_string(ET.tostring(urdf, encoding="unicode"))
    base = spec.worldbody.first_body()
    if base is None or [base.name] != roots:
        found = getattr(base, "name", None)
        raise ValueError(f"MuJoCo's root body is {found!r}; the URDF's root links are {roots}")
    base.add_freejoint()
    return spec.compile()


class MinkAdapter(_TargetsAdapter):
    """mink: MuJoCo-based differential IK, one QP per tick.

    The MuJoCo model is compiled from the same URDF (``mujoco_model_from_urdf``). Tasks: the
    soles are ``FrameTask``s passed as ``constraints=`` to ``mink.solve_ik`` (hard equality
    constraints ``J dq = -e``, unweighted); the torso a ``FrameTask`` with orientation cost
    ``TORSO_ORIENTATION_COST`` and no position cost; the arms a ``PostureTask`` whose cost
    vector is ``ARM_POSTURE_COST`` on the six arm dofs and 0 elsewhere; the COM a ``ComTask``
    of cost ``COM_COST`` (on ``subtree_com`` of the root body). Limits: mink's default, the
    ``ConfigurationLimit`` (gain 0.95). mink does not limit velocities by default and its
    humanoid examples do not; ``velocity_limits=True`` adds a ``VelocityLimit`` with the URDF's
    velocity limits. Damping ``DAMPING``; QP solver daqp. Each tick is ``solve_ik`` then
    ``Configuration.integrate_inplace`` (which also runs ``mj_kinematics``/``mj_comPos`` for
    the next tick).

    Conversions: MuJoCo's free joint is ``[x, y, z, qw, qx, qy, qz]`` of the root body
    (Pinocchio's is ``[x, y, z, qx, qy, qz, qw]`` of the same frame) and MuJoCo orders the
    joints its own way (depth first, arms before legs here): joints are mapped by name.
    """

    name = "mink"

    def __init__(
        self,
        robot: RobotModel,
        damping: float = DAMPING,
        velocity_limits: bool = False,
        solver: str = QP_SOLVER,
    ) -> None:
        import mink
        import mujoco

        self._mink = mink
        self._robot = robot
        self._damping = float(damping)
        self._solver = solver
        model = mujoco_model_from_urdf(robot)
        if model.nq != robot.nq or model.nv != robot.nv:
            sizes = f"{model.nq}, {model.nv}"
            raise ValueError(f"MuJoCo's model has nq, nv = {sizes}, not {robot.nq}, {robot.nv}")
        self._mj_model = model
        free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        if len(free) != 1:
            raise ValueError(f"expected one free joint in the MuJoCo model, found {len(free)}")
        self._base_qpos = int(model.jnt_qposadr[free[0]])
        self._joint_qpos = np.array([model.joint(name).qposadr[0] for name in robot.joint_names])
        self._joint_dof = np.array([model.joint(name).dofadr[0] for name in robot.joint_names])
        self._configuration = mink.Configuration(model)
        self._left = mink.FrameTask(SOLE_FRAMES[0], "body", position_cost=1.0, orientation_cost=1.0)
        self._right = mink.FrameTask(SOLE_FRAMES[1], "body", position_cost=1.0, orientation_cost=1.0)
        self._torso = mink.FrameTask(
            TORSO_FRAME, "body", position_cost=0.0, orientation_cost=TORSO_ORIENTATION_COST
        )
        self._com = mink.ComTask(cost=COM_COST)
        self._arm_index = {name: robot.joint_index(name) for name in arm_joint_names()}
        arm_cost = np.zeros(model.nv)
        arm_cost[self._joint_dof[list(self._arm_index.values())]] = ARM_POSTURE_COST
        self._arms = mink.PostureTask(model, cost=arm_cost)
        self._tasks = [self._torso, self._com, self._arms]
        self._constraints = [self._left, self._right]
        self._limits: list[Any] = [mink.ConfigurationLimit(model)]
        if velocity_limits:
            self._limits.append(
                mink.VelocityLimit(
                    model, {name: robot.velocity_limit_rad_s[i] for i, name in enumerate(robot.joint_names)}
                )
            )
        q0 = robot.neutral_q()
        self._posture_q = self.to_mujoco(q0)
        self.reset(q0)

    def to_mujoco(self, q: np.ndarray) -> np.ndarray:
        """A Pinocchio-layout configuration as MuJoCo's qpos."""
        q = _check_q(self._robot, q)
        qpos = np.empty(self._mj_model.nq)
        b = self._base_qpos
        qpos[b : b + 3] = q[0:3]
        qpos[b + 3] = q[6]
        qpos[b + 4 : b + 7] = q[3:6]
        qpos[self._joint_qpos] = q[7:]
        return qpos

    def from_mujoco(self, qpos: np.ndarray) -> np.ndarray:
        """MuJoCo's qpos as a Pinocchio-layout configuration."""
        q = np.empty(self._robot.nq)
        b = self._base_qpos
        q[0:3] = qpos[b : b + 3]
        q[3:6] = qpos[b + 4 : b + 7]
        q[6] = qpos[b + 3]
        q[7:] = qpos[self._joint_qpos]
        return q

    def reset(self, q0: np.ndarray) -> None:
        """Set the configuration to ``q0`` and the targets to hold it."""
        q0 = _check_q(self._robot, q0)
        self._configuration.update(self.to_mujoco(q0))
        self._targets = _Targets(self._robot, q0)
        self._apply(self._targets)

    def _apply(self, targets: _Targets) -> None:
        se3 = self._mink.SE3.from_matrix
        self._left.set_target(se3(homogeneous(targets.left_sole)))
        self._right.set_target(se3(homogeneous(targets.right_sole)))
        self._torso.set_target(se3(homogeneous((np.zeros(3), targets.torso_rotation))))
        self._com.set_target(targets.com)
        for name, i in self._arm_index.items():
            self._posture_q[self._joint_qpos[i]] = targets.arm_posture[name]
        self._arms.set_target(self._posture_q)

    def tick(self, dt: float) -> None:
        """One solve and the integration of the configuration by ``dt``."""
        velocity = self._mink.solve_ik(
            self._configuration,
            self._tasks,
            dt,
            self._solver,
            damping=self._damping,
            limits=self._limits,
            constraints=self._constraints,
        )
        self._configuration.integrate_inplace(velocity, dt)

    def configuration(self) -> np.ndarray:
        """The current configuration, in the Pinocchio layout."""
        return self.from_mujoco(self._configuration.q)

    def sole_pose(self, frame: str) -> Pose:
        """mink's own forward kinematics of a sole (or any body), in the world frame."""
        transform = self._configuration.get_transform_frame_to_world(frame, "body").as_matrix()
        return transform[:3, 3].copy(), transform[:3, :3].copy()


ADAPTERS: dict[str, Callable[[RobotModel], IkLibraryAdapter]] = {
    PinkAdapter.name: PinkAdapter,
    PlacoAdapter.name: PlacoAdapter,
    MinkAdapter.name: MinkAdapter,
}


def available_adapters(robot: RobotModel) -> tuple[list[IkLibraryAdapter], dict[str, str]]:
    """Build every adapter whose library imports and accepts our robot.

    Returns the adapters, and for each library that could not be used, the reason
    (``"not installed: ..."`` when the import fails, ``"failed to build: ..."`` otherwise).
    """
    adapters: list[IkLibraryAdapter] = []
    skipped: dict[str, str] = {}
    for name, factory in ADAPTERS.items():
        try:
            adapters.append(factory(robot))
        except ImportError as exc:
            skipped[name] = f"not installed: {exc}"
        except Exception as exc:  # noqa: BLE001 -- any failure of a third-party library to build
            skipped[name] = f"failed to build: {type(exc).__name__}: {exc}"
    return adapters, skipped
