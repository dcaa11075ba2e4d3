"""The recording's 3D scene, as Foxglove's 3D, joint and log panels read it.

Derived from the telemetry while it is written (the lockstep's recorder and the recorder
process alike), never in the control loop: the loop publishes what it knows (the joints,
the estimated base pose, the COM-ZMP model, the soles), and this module turns it into
Foxglove's own schemas, encoded by the Foxglove SDK (protobuf):

- ``/robot_description``: the URDF text (``std_msgs/String``, JSON), once per file;
- ``.../scene/tf`` (``foxglove.FrameTransforms``): world -> pelvis (the estimated base
  pose) and parent link -> child link for every URDF joint, from Pinocchio's forward
  kinematics of the recorded joints; in whole-body runs also world -> ``true_pelvis``
  (PyBullet's ground truth);
- ``.../scene/joint_states`` (``foxglove.JointStates``): position, velocity and effort by
  name;
- ``.../scene/markers`` (``foxglove.SceneUpdate``): the model's COM, the robot's COM, the
  commanded ZMP (after (10)), the support polygon, the sole references and the planned
  footstep; in whole-body runs PyBullet's COM;
- ``.../scene/log`` (``foxglove.Log``): every event (the lifecycle, commands, faults).

The transforms, joint states and markers come at ``rate_hz`` (default 50 Hz: every 5th
cycle at 250 Hz; a 3D view needs no more, and the file stays small); the log entries all.
"""

from __future__ import annotations

import functools
import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import foxglove.messages as fm
import numpy as np
import pinocchio as pin

from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.support import sole_corners, support_polygon
from minihumanoid.runtime.telemetry.types import DEFAULT_SCENE_RATE_HZ, Com, Event, Feet, Joints, Sim

WORLD_FRAME = "world"
TRUE_BASE_FRAME = "true_pelvis"
ROBOT_DESCRIPTION_TOPIC = "/robot_description"
# ROS's std_msgs/String, which Foxglove's 3D panel reads a URDF from, written as JSON
_STRING_SCHEMA = {"type": "object", "properties": {"data": {"type": "string"}}, "required": ["data"]}

_LEVELS = {"info": fm.LogLevel.Info, "warning": fm.LogLevel.Warning, "error": fm.LogLevel.Error}
_SCENE_SCHEMAS = {
    "tf": fm.FrameTransforms,
    "joint_states": fm.JointStates,
    "markers": fm.SceneUpdate,
    "log": fm.Log,
}
# marker colours: the model blue, the robot green, the ZMP red, the support orange, the sole
# references grey, the planned footstep yellow, ground truth dark grey (built once: the
# SDK's objects are copied into the messages that hold them)
_MODEL, _ROBOT, _ZMP, _SUPPORT, _REF, _STEP, _TRUTH = (
    fm.Color(r=r, g=g, b=b, a=1.0)
    for r, g, b in (
        (0.2, 0.4, 1.0),
        (0.1, 0.8, 0.2),
        (1.0, 0.2, 0.2),
        (1.0, 0.6, 0.0),
        (0.6, 0.6, 0.6),
        (0.9, 0.9, 0.1),
        (0.4, 0.4, 0.4),
    )
)
_IDENTITY = fm.Pose(position=fm.Vector3(), orientation=fm.Quaternion(w=1.0))
_GRID_TOLERANCE_S = 1e-6  # a cycle's time against the scene's grid (rounding, not jitter)
_COM_SPHERE_M = 0.025
_ZMP_SPHERE_M = 0.015


class SceneError(ValueError):
    """A telemetry message the scene cannot draw (the telemetry itself is still recorded)."""


@dataclass(frozen=True)
class SceneChannel:
    """One MCAP channel of the scene: its topic and the schema the SDK gives it."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


def scene_topic(robot: str, name: str) -> str:
    """MCAP channel topic of a scene topic (``tf``, ``joint_states``, ``markers``, ``log``)."""
    return f"/minihumanoid/{robot}/scene/{name}"


@dataclass(frozen=True)
class UrdfJoint:
    """A URDF joint as the scene needs it: its links, type and axis (in the child frame)."""

    name: str
    parent: str
    child: str
    kind: str  # fixed | revolute | continuous
    axis: tuple[float, float, float]


def urdf_joints(urdf_text: str) -> tuple[str, list[UrdfJoint]]:
    """The root link and every joint of the URDF (parent link, child link, axis)."""
    root = ET.fromstring(urdf_text)
    joints = []
    for j in root.iter("joint"):
        kind = j.get("type")
        if kind not in ("fixed", "revolute", "continuous"):
            raise ValueError(f"URDF joint {j.get('name')!r}: type {kind!r} is not drawn (fixed or revolute)")
        axis = j.find("axis")
        xyz = np.array([float(v) for v in (axis.get("xyz") if axis is not None else "1 0 0").split()])
        xyz /= np.linalg.norm(xyz)
        joints.append(
            UrdfJoint(
                j.get("name"), j.find("parent").get("link"), j.find("child").get("link"), kind, tuple(xyz)
            )
        )
    children = {j.child for j in joints}
    roots = [link.get("name") for link in root.iter("link") if link.get("name") not in children]
    if len(roots) != 1:
        raise ValueError(f"URDF: expected one root link, found {roots}")
    return roots[0], joints


def _timestamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _at(p: list[float]) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=p[0], y=p[1], z=p[2]), orientation=fm.Quaternion(w=1.0))


def _sphere(p: list[float], diameter_m: float, color: fm.Color) -> fm.SpherePrimitive:
    return fm.SpherePrimitive(
        pose=_at(p),
        size=fm.Vector3(x=diameter_m, y=diameter_m, z=diameter_m),
        color=color,
    )


def _loop(points: np.ndarray, color: fm.Color, z: float = 0.0) -> fm.LinePrimitive:
    return fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineLoop,
        pose=_IDENTITY,
        thickness=0.004,
        points=[fm.Point3(x=x, y=y, z=z) for x, y in points.tolist()],
        color=color,
    )


def _plumb(p: list[float], color: fm.Color) -> fm.LinePrimitive:
    """A line from ``p`` straight down to the ground: a COM's ground projection, the point
    the COM-ZMP picture compares with the ZMP and the support polygon (and the part of a COM
    marker a 3D view shows when the body's links hide the sphere)."""
    return fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineList,
        pose=_IDENTITY,
        thickness=0.003,
        points=[fm.Point3(x=p[0], y=p[1], z=p[2]), fm.Point3(x=p[0], y=p[1], z=0.0)],
        color=color,
    )


@functools.lru_cache(maxsize=64)
def _sole_loop(x: float, y: float, yaw: float, size: tuple[float, float], kind: str) -> fm.LinePrimitive:
    """A sole's outline (kept while the sole stays where it is: a planted sole, a planned step)."""
    return _loop(sole_corners(np.array([x, y]), yaw, size), _REF if kind == "reference" else _STEP)


class Scene:
    """Turns telemetry structs into the scene's messages (``observe``), for one robot."""

    def __init__(self, robot: RobotModel, robot_name: str, rate_hz: float = DEFAULT_SCENE_RATE_HZ) -> None:
        if not rate_hz > 0.0:
            raise ValueError(f"scene rate_hz must be > 0, got {rate_hz!r}")
        self.robot = robot
        self.robot_name = robot_name
        self.period_s = 1.0 / rate_hz
        self.root_link, joints = urdf_joints(robot.urdf_text)
        # parent link -> child link of a URDF joint is its origin (constant, from Pinocchio's
        # kinematics at q = 0) turned by the joint's angle about its axis: one vectorised
        # product a scene, not Pinocchio's per-frame Python calls (~20 us each here)
        model = robot.pin_model
        data = model.createData()
        pin.framesForwardKinematics(model, data, pin.neutral(model))
        origins = []
        for j in joints:
            parent = data.oMf[model.getFrameId(j.parent, pin.BODY)]
            origins.append(parent.actInv(data.oMf[model.getFrameId(j.child, pin.BODY)]))
        names = {name: i for i, name in enumerate(robot.joint_names)}
        # per joint: its links, its (constant) translation as the SDK's object, built once,
        # and its rotation: the object itself for a fixed joint, else what turns it —
        # (index of its angle, axis, origin quaternion x y z w) in Python floats, as the
        # product of a few dozen numbers is cheaper so than through numpy
        self._urdf_joints = []
        for j, o in zip(joints, origins, strict=True):
            t = [float(v) for v in o.translation]
            origin = tuple(float(v) for v in pin.Quaternion(o.rotation).coeffs())
            if j.kind == "fixed":
                turn = fm.Quaternion(x=origin[0], y=origin[1], z=origin[2], w=origin[3])
            else:
                turn = (names[j.name], j.axis, origin)
            self._urdf_joints.append((j.parent, j.child, fm.Vector3(x=t[0], y=t[1], z=t[2]), turn))
        self._neutral_base = [float(v) for v in robot.neutral_q()[:7]]
        self._sole_xy = (float(robot.sole_size_m[0]), float(robot.sole_size_m[1]))
        self._topics = {name: scene_topic(robot_name, name) for name in _SCENE_SCHEMAS}
        self._next_t = -np.inf
        self._joints: Joints | None = None
        self._com: Com | None = None
        self._scene_t: float | None = None  # the cycle whose scene was written last

    def channels(self) -> list[SceneChannel]:
        """The channels to register, the robot description's first."""
        string_schema = json.dumps(_STRING_SCHEMA).encode()
        out = [SceneChannel(ROBOT_DESCRIPTION_TOPIC, "std_msgs/String", "jsonschema", string_schema, "json")]
        for name, message_type in _SCENE_SCHEMAS.items():
            s = message_type.get_schema()
            out.append(SceneChannel(self._topics[name], s.name, s.encoding, s.data, "protobuf"))
        return out

    def description(self) -> tuple[str, bytes]:
        """The robot description message (topic, JSON)."""
        return ROBOT_DESCRIPTION_TOPIC, json.dumps({"data": self.robot.urdf_text}).encode()

    def observe(self, message: object, log_time_ns: int) -> list[tuple[str, bytes]]:
        """The scene's messages that ``message`` (a telemetry struct) completes, as (topic,
        encoded bytes). A cycle's scene is written when its ``feet`` arrives, the cycle's
        ``com`` and ``joints`` before it (the order of the cycle's telemetry). A message that
        decodes as its topic but cannot be drawn (another robot's joints, vectors of the
        wrong length, a time before 1970: what a hostile publisher may send the recorder)
        raises ``SceneError`` and leaves the scene as it was."""
        try:
            return self._observe(message, log_time_ns)
        except (ValueError, IndexError, TypeError, OverflowError) as exc:
            raise SceneError(f"{type(message).__name__}: {exc}") from None

    def _observe(self, message: object, log_time_ns: int) -> list[tuple[str, bytes]]:
        if log_time_ns < 0:
            raise ValueError("a log time before 1970")
        if isinstance(message, Event):
            log = fm.Log(
                timestamp=_timestamp(log_time_ns),
                level=_LEVELS.get(message.level, fm.LogLevel.Unknown),
                message=message.message if message.code is None else f"{message.message} [{message.code}]",
                name=f"{self.robot_name}/{message.kind}",
            )
            return [(self._topics["log"], log.encode())]
        if isinstance(message, Joints):
            if tuple(message.name) != self.robot.joint_names or len(message.q) != len(message.name):
                raise ValueError("not this robot's joints")
            if message.base is not None and len(message.base) != 7:
                raise ValueError("a base pose of 7 numbers expected")
            self._joints = message
        elif isinstance(message, Com):
            self._com = message
        elif isinstance(message, Sim):  # after the cycle's own telemetry: its scene has been written
            if message.t != self._scene_t:
                return []
            stamp = _timestamp(log_time_ns)
            tf = fm.FrameTransforms(transforms=[self.true_base(message, stamp)])
            markers = fm.SceneUpdate(entities=[self.true_com(message, stamp)])
            return [(self._topics["tf"], tf.encode()), (self._topics["markers"], markers.encode())]
        elif isinstance(message, Feet):
            joints = self._joints
            if joints is None or joints.t != message.t or message.t < self._next_t - _GRID_TOLERANCE_S:
                return []
            # on a fixed grid, so a daemon's jittery cycle times keep the rate; after a gap
            # (a stall, a new file) the grid starts again here
            self._next_t += self.period_s
            if self._next_t <= message.t:
                self._next_t = message.t + self.period_s
            self._scene_t = message.t
            stamp = _timestamp(log_time_ns)
            return [
                (self._topics["tf"], self.transforms(joints, stamp).encode()),
                (self._topics["joint_states"], self.joint_states(joints, stamp).encode()),
                (self._topics["markers"], self.markers(message, stamp).encode()),
            ]
        return []

    def transforms(self, joints: Joints, stamp: fm.Timestamp) -> fm.FrameTransforms:
        """world -> pelvis (the estimate) and parent -> child of every URDF joint, at the
        recorded joint angles (equal to Pinocchio's forward kinematics: tests/test_scene.py):
        the joint's origin turned by its angle about its axis (a Hamilton product)."""
        x, y, z, qx, qy, qz, qw = joints.base if joints.base is not None else self._neutral_base
        out = [
            fm.FrameTransform(
                timestamp=stamp,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=self.root_link,
                translation=fm.Vector3(x=x, y=y, z=z),
                rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw),
            )
        ]
        angles = joints.q
        for parent, child, translation, turn in self._urdf_joints:
            if not isinstance(turn, fm.Quaternion):
                index, (ux, uy, uz), (ax, ay, az, aw) = turn
                half = 0.5 * angles[index]
                s, c = math.sin(half), math.cos(half)
                bx, by, bz = ux * s, uy * s, uz * s
                turn = fm.Quaternion(
                    x=aw * bx + ax * c + ay * bz - az * by,
                    y=aw * by - ax * bz + ay * c + az * bx,
                    z=aw * bz + ax * by - ay * bx + az * c,
                    w=aw * c - ax * bx - ay * by - az * bz,
                )
            out.append(
                fm.FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=parent,
                    child_frame_id=child,
                    translation=translation,
                    rotation=turn,
                )
            )
        return fm.FrameTransforms(transforms=out)

    @staticmethod
    def true_base(truth: Sim, stamp: fm.Timestamp) -> fm.FrameTransform:
        """world -> ``true_pelvis``: where PyBullet has the pelvis."""
        (x, y, z), (qx, qy, qz, qw) = truth.base_pos, truth.base_quat_xyzw
        return fm.FrameTransform(
            timestamp=stamp,
            parent_frame_id=WORLD_FRAME,
            child_frame_id=TRUE_BASE_FRAME,
            translation=fm.Vector3(x=x, y=y, z=z),
            rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw),
        )

    @staticmethod
    def true_com(truth: Sim, stamp: fm.Timestamp) -> fm.SceneEntity:
        """PyBullet's COM of the robot, beside the estimate's."""
        sphere = _sphere(truth.com, _COM_SPHERE_M, _TRUTH)
        return fm.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="true_com", spheres=[sphere])

    @staticmethod
    def joint_states(joints: Joints, stamp: fm.Timestamp) -> fm.JointStates:
        return fm.JointStates(
            timestamp=stamp,
            joints=[
                fm.JointState(name=n, position=q, velocity=dq, effort=tau)
                for n, q, dq, tau in zip(joints.name, joints.q, joints.dq, joints.tau, strict=True)
            ],
        )

    def markers(self, feet: Feet, stamp: fm.Timestamp) -> fm.SceneUpdate:
        """The COM-ZMP picture: COMs, the commanded ZMP, the support polygon, the soles."""
        entities = []

        def entity(entity_id: str, **primitives: list) -> None:
            entities.append(fm.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id=entity_id, **primitives))

        com = self._com
        if com is not None and com.t == feet.t:
            entity(
                "model_com",
                spheres=[_sphere(com.ref, _COM_SPHERE_M, _MODEL)],
                lines=[_plumb(com.ref, _MODEL)],
            )
            entity(
                "robot_com",
                spheres=[_sphere(com.actual, _COM_SPHERE_M, _ROBOT)],
                lines=[_plumb(com.actual, _ROBOT)],
            )
            entity("zmp", spheres=[_sphere([*com.zmp_ref[:2], 0.0], _ZMP_SPHERE_M, _ZMP)])
        left, right = feet.left_ref, feet.right_ref
        polygon = support_polygon(
            feet.support, np.array(left[:2]), left[5], np.array(right[:2]), right[5], self._sole_xy
        )
        entity("support_polygon", lines=[_loop(polygon, _SUPPORT, z=0.001)])
        size = self._sole_xy
        soles = [_sole_loop(s[0], s[1], s[5], size, "reference") for s in (left, right)]
        entity("sole_references", lines=soles)
        step = feet.next_step
        planned = [] if step is None else [_sole_loop(step[0], step[1], step[2], size, "planned")]
        entity("planned_footstep", lines=planned)
        return fm.SceneUpdate(entities=entities)
