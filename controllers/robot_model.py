"""The robot model: the URDF loaded once into Pinocchio, plus the names and limits the
controllers need (DESIGN §5).

``RobotModel`` is constant after construction (like ``pinocchio.Model``); per-cycle
workspaces live elsewhere. Configuration vectors follow Pinocchio's free-flyer layout:
``q = [x, y, z, qx, qy, qz, qw, joints...]`` (nq = 7 + nj) and tangent vectors
``v = [v_lin (base frame), omega (base frame), joint rates...]`` (nv = 6 + nj).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

LEG_JOINTS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")
ARM_JOINTS = ("shoulder_pitch", "shoulder_roll", "elbow")
SOLE_FRAMES = ("left_sole", "right_sole")
TORSO_FRAME = "torso"


def default_urdf_path() -> Path:
    """Absolute path of the URDF shipped inside the package."""
    ref = resources.files("minihumanoid.controllers") / "description" / "minihumanoid.urdf"
    return Path(str(ref)).resolve()


@dataclass(frozen=True, eq=False)
class RobotModel:
    """Constant description of the robot, built once from the URDF."""

    urdf_path: Path
    urdf_text: str
    pin_model: pin.Model
    joint_names: tuple[str, ...]
    q_lower_rad: np.ndarray
    q_upper_rad: np.ndarray
    velocity_limit_rad_s: np.ndarray
    effort_limit_nm: np.ndarray
    mass_kg: float
    standing_pelvis_height_m: float
    nominal_stance_width_m: float
    sole_size_m: tuple[float, float, float]
    frame_ids: dict[str, int] = field(default_factory=dict)

    @property
    def nq(self) -> int:
        return self.pin_model.nq

    @property
    def nv(self) -> int:
        return self.pin_model.nv

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def digest(self) -> str:
        """Stable hash of the URDF text: the key of everything derived from the model."""
        return hashlib.sha256(self.urdf_text.encode()).hexdigest()[:16]

    def joint_index(self, name: str) -> int:
        """Index of a joint in the joint part of q (q[7 + i]) and v (v[6 + i])."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"unknown joint {name!r}; joints are {', '.join(self.joint_names)}") from None

    def neutral_q(self) -> np.ndarray:
        """Upright standing configuration: straight legs, arms down, soles on z = 0."""
        q = pin.neutral(self.pin_model)
        q[2] = self.standing_pelvis_height_m
        return q


def load_robot_model(urdf_path: str | Path | None = None) -> RobotModel:
    """Load the URDF (default: the packaged one) with a free-flyer root."""
    path = Path(urdf_path).resolve() if urdf_path is not None else default_urdf_path()
    if not path.is_file():
        raise FileNotFoundError(f"URDF not found: {path}")
    text = path.read_text()
    numbers_problem = urdf_numbers_problem(text)  # urdfdom drops (or keeps) these silently
    if numbers_problem is not None:
        raise ValueError(f"{path}: {numbers_problem}")
    model = pin.buildModelFromXML(text, pin.JointModelFreeFlyer())
    if model.joints[1].shortname() != "JointModelFreeFlyer":
        raise ValueError(f"{path}: the root joint must be a free flyer")
    names = tuple(model.names[2:])
    for joint_id in range(2, model.njoints):
        if model.joints[joint_id].nq != 1:
            raise ValueError(f"{path}: joint {model.names[joint_id]!r} is not a 1-DOF joint")
    frame_ids = {}
    for name in (*SOLE_FRAMES, TORSO_FRAME):
        if not model.existFrame(name):
            raise ValueError(f"{path}: frame {name!r} is missing")
        frame_ids[name] = model.getFrameId(name)

    lower, upper = model.lowerPositionLimit[7:], model.upperPositionLimit[7:]
    for k, name in enumerate(names):  # a joint the controller can neither clamp nor command
        if not (np.isfinite(lower[k]) and np.isfinite(upper[k]) and lower[k] < upper[k]):
            limits = f"{lower[k]}, {upper[k]}"
            raise ValueError(f"{path}: joint {name!r} needs finite limits, lower < upper, got {limits}")
    total_kg = float(pin.computeTotalMass(model))
    if not 0.0 < total_kg <= MAX_MASS_KG:
        bound = f"(0, {MAX_MASS_KG:g}]"
        raise ValueError(
            f"{path}: the robot's mass is {total_kg:g} kg; a robot this runtime walks weighs {bound}"
        )
    data = model.createData()
    q0 = pin.neutral(model)
    pin.framesForwardKinematics(model, data, q0)
    left = data.oMf[frame_ids["left_sole"]].translation
    right = data.oMf[frame_ids["right_sole"]].translation
    sole_size = sole_box_size(text)
    return RobotModel(
        urdf_path=path,
        urdf_text=text,
        pin_model=model,
        joint_names=names,
        q_lower_rad=np.array(model.lowerPositionLimit[7:]),
        q_upper_rad=np.array(model.upperPositionLimit[7:]),
        velocity_limit_rad_s=np.array(model.velocityLimit[6:]),
        effort_limit_nm=np.array(model.effortLimit[6:]),
        mass_kg=total_kg,
        standing_pelvis_height_m=float(-left[2]),
        nominal_stance_width_m=float(left[1] - right[1]),
        sole_size_m=sole_size,
        frame_ids=frame_ids,
    )


# a generous bound on what this runtime walks (the robot of DESIGN §1 weighs ~4 kg): past it a
# URDF's mass is a typo or a unit error (grams), not a robot
MAX_MASS_KG = 1000.0
# no link of a robot this runtime drives sits 10 m from its parent, and no origin's angle is
# more than a few turns (100 rad: 16): numbers beyond are a typo (1e300 m loaded as written,
# then the plan's heights)
MAX_OFFSET_M = 10.0
MAX_ANGLE_RAD = 100.0
_INERTIA_ATTRIBUTES = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
_LIMIT_ATTRIBUTES = ("lower", "upper", "effort", "velocity")


def urdf_numbers_problem(urdf_text: str) -> str | None:
    """What is wrong with the URDF's masses, inertias, joint limits, origins and axes as
    numbers, or None: each must be a finite number, a mass, the inertia's diagonal, an
    effort and a velocity not negative (nor zero for a joint that moves), an origin's
    offset within ``MAX_OFFSET_M``, a joint's axis not zero. urdfdom itself skips an
    inertial it cannot parse (the link then weighs nothing) and takes a negative mass, a
    NaN or a 1e300 m offset and a zero axis: a robot the controller would walk with the
    wrong weight, or one whose kinematics are not numbers at all. (XML that does not parse
    is left to urdfdom's own error.)"""
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError:
        return None

    def number(owner: str, attribute: str, text: str | None, not_negative: bool) -> str | None:
        try:
            value = float(text or "")
        except ValueError:
            return f"{owner} {attribute} {text!r} is not a number"
        if not np.isfinite(value) or (not_negative and value < 0.0):
            need = "a finite number, not negative" if not_negative else "a finite number"
            return f"{owner} {attribute} {text!r} must be {need}"
        return None

    for link in root.iter("link"):
        owner = f"link {link.get('name')!r}"
        for mass in link.iterfind("inertial/mass"):
            if problem := number(owner, "mass", mass.get("value"), True):
                return problem
        for inertia in link.iterfind("inertial/inertia"):
            for attribute in _INERTIA_ATTRIBUTES:
                if attribute in inertia.attrib:
                    diagonal = attribute in ("ixx", "iyy", "izz")
                    if problem := number(owner, f"inertia {attribute}", inertia.get(attribute), diagonal):
                        return problem

    def triple(owner: str, attribute: str, text: str | None, bound: float) -> str | None:
        """Three finite numbers within ``bound`` (an origin's xyz or rpy, an axis)."""
        parts = (text or "").split()
        try:
            values = [float(part) for part in parts]
        except ValueError:
            values = []
        if len(values) != 3 or not all(np.isfinite(values)):
            return f"{owner} {attribute} {text!r} must be three finite numbers"
        if max(abs(v) for v in values) > bound:
            return f"{owner} {attribute} {text!r} is beyond {bound:g}"
        return None

    for element in root.iter():
        if element.tag not in ("link", "joint"):
            continue
        owner = f"{element.tag} {element.get('name')!r}"
        for origin in element.iter("origin"):  # the joint's own, its link's inertial, visual, collision
            for attribute, bound in (("xyz", MAX_OFFSET_M), ("rpy", MAX_ANGLE_RAD)):
                text = origin.get(attribute)
                if text is not None and (problem := triple(owner, f"origin {attribute}", text, bound)):
                    return problem
    for joint in root.iter("joint"):
        owner = f"joint {joint.get('name')!r}"
        moves = joint.get("type") in ("revolute", "prismatic", "continuous")
        for axis in joint.iterfind("axis") if moves else ():  # (urdfdom ignores a fixed joint's)
            if problem := triple(owner, "axis", axis.get("xyz"), math.inf):
                return problem
            if not any(float(v) for v in axis.get("xyz", "").split()):
                return f"{owner} axis {axis.get('xyz')!r} is zero: it turns about nothing"
        for limit in joint.iterfind("limit"):
            for attribute in _LIMIT_ATTRIBUTES:
                if attribute in limit.attrib:
                    speed = attribute in ("effort", "velocity")
                    if problem := number(owner, f"limit {attribute}", limit.get(attribute), speed):
                        return problem
                    if speed and moves and float(limit.get(attribute)) == 0.0:
                        # the safety filter's rate window or the servo's torque: a joint that never moves
                        return f"{owner} limit {attribute} is 0: the joint could never move"
    return None


@cache
def default_robot_model() -> RobotModel:
    """The packaged robot, loaded once per process."""
    return load_robot_model()


def sole_box_size(urdf_text: str) -> tuple[float, float, float]:
    """Size of the collision box of the left foot (the sole)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(urdf_text)
    for link in root.iter("link"):
        if link.get("name") == "left_foot":
            box = link.find("collision/geometry/box")
            if box is not None:
                sx, sy, sz = (float(x) for x in box.get("size", "").split())
                return (sx, sy, sz)
    raise ValueError("URDF: link 'left_foot' has no collision box (the sole)")


def standing_height_m(robot: RobotModel) -> float:
    """Height of the highest visual geometry above the soles in the neutral stance."""
    import xml.etree.ElementTree as ET

    model = robot.pin_model
    data = model.createData()
    pin.framesForwardKinematics(model, data, robot.neutral_q())
    top = -np.inf
    for link in ET.fromstring(robot.urdf_text).iter("link"):
        for visual in link.findall("visual"):
            box = visual.find("geometry/box")
            if box is None:
                continue
            size = np.array([float(x) for x in box.get("size", "").split()])
            origin = visual.find("origin")
            xyz = (
                np.array([float(x) for x in origin.get("xyz", "0 0 0").split()]) if origin is not None else 0
            )
            placement = data.oMf[model.getFrameId(link.get("name"))]
            for corner in np.array(np.meshgrid(*[(-0.5, 0.5)] * 3)).T.reshape(-1, 3):
                top = max(top, float((placement.act(xyz + corner * size))[2]))
    return top
