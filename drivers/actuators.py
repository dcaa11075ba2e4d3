"""The actuator table (DESIGN §5, §9): which bus and CAN id drive each joint, how the
servo's angle maps to the joint's, the servo model's MIT-mode ranges and the gains.

The table is a TOML file beside the URDF (``controllers/description/actuators.toml``).
It knows joint *names* only; ``resolve`` checks it against the robot's joints and limits,
which the caller passes in as plain arrays (drivers know nothing about controllers).
Errors name the key (``joints.left_knee.id: ...``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from minihumanoid.drivers.servo_models import SERVO_MODELS, ServoRanges
from minihumanoid.schema import DocumentError, parse_toml, read_document

_DEFAULT_KEYS = {"model", "master_id_offset", "kp", "kd", "armature_kg_m2"}
_JOINT_KEYS = {
    "bus",
    "id",
    "master_id",
    "direction",
    "offset_rad",
    "model",
    "kp",
    "kd",
    "lower_rad",
    "upper_rad",
    "torque_limit_nm",
    "armature_kg_m2",
}
_IMU_KEYS = {"bus", "base_id", "link"}
MAX_STANDARD_ID = 0x7FF


class ActuatorTableError(ValueError):
    """An actuator table that cannot drive the robot; the message names the key."""


@dataclass(frozen=True)
class Actuator:
    """One joint's servo. Servo angle = direction * joint angle + offset_rad."""

    joint: str
    bus: str
    servo_id: int
    master_id: int
    direction: int
    offset_rad: float
    model: str
    ranges: ServoRanges
    kp: float  # Nm/rad, the walk's stiffness
    kd: float  # Nm s/rad
    lower_rad: float  # joint limits (joint frame)
    upper_rad: float
    torque_limit_nm: float
    armature_kg_m2: float  # reflected rotor inertia (used by the simulation)


@dataclass(frozen=True)
class ImuMount:
    bus: str
    base_id: int  # the three IMU frames use base_id, base_id + 1, base_id + 2
    link: str


@dataclass(frozen=True)
class ActuatorTable:
    """Actuators in the robot's joint order (after ``resolve``) and the IMU."""

    actuators: tuple[Actuator, ...]
    imu: ImuMount | None
    source: str

    @property
    def bus_names(self) -> tuple[str, ...]:
        """Bus names in first-use order (the IMU's bus included)."""
        names = dict.fromkeys(a.bus for a in self.actuators)
        if self.imu is not None:
            names.setdefault(self.imu.bus)
        return tuple(names)

    def on_bus(self, bus: str) -> tuple[Actuator, ...]:
        return tuple(a for a in self.actuators if a.bus == bus)

    def joint_indices(self, bus: str) -> np.ndarray:
        """Indices into the joint vector of the joints on ``bus``, in table order."""
        return np.array([i for i, a in enumerate(self.actuators) if a.bus == bus], dtype=np.intp)

    def resolve(
        self,
        joint_names: Sequence[str],
        lower_rad: Sequence[float],
        upper_rad: Sequence[float],
        effort_nm: Sequence[float],
    ) -> ActuatorTable:
        """The table in the robot's joint order, limits and torque limits filled in from the
        URDF; every joint must have exactly one row and no row may name an unknown joint."""
        rows = {a.joint: a for a in self.actuators}
        unknown = sorted(set(rows) - set(joint_names))
        if unknown:
            raise ActuatorTableError(f"joints.{unknown[0]}: not a joint of the robot")
        missing = [name for name in joint_names if name not in rows]
        if missing:
            raise ActuatorTableError(f"joints.{missing[0]}: the joint has no actuator (no bus)")
        ordered = []
        for i, name in enumerate(joint_names):
            row = rows[name]
            lower = max(float(lower_rad[i]), row.lower_rad)
            upper = min(float(upper_rad[i]), row.upper_rad)
            if lower >= upper:
                raise ActuatorTableError(f"joints.{name}: lower_rad/upper_rad leave no range")
            limit = min(float(effort_nm[i]), row.ranges.t_max_nm, row.torque_limit_nm)
            ordered.append(replace(row, lower_rad=lower, upper_rad=upper, torque_limit_nm=limit))
        _check_servo_ranges(ordered)
        return replace(self, actuators=tuple(ordered))


def default_actuator_table_path() -> Path:
    ref = resources.files("minihumanoid.controllers") / "description" / "actuators.toml"
    return Path(str(ref)).resolve()


def load_actuator_table(path: str | Path | None = None) -> ActuatorTable:
    """Parse and check an actuator table (default: the packaged one)."""
    path = Path(path) if path is not None else default_actuator_table_path()
    try:  # a regular UTF-8 file, read without blocking (a FIFO or /dev/zero is refused)
        data = parse_toml(read_document(path, "TOML actuator table"), str(path))
    except DocumentError as exc:
        raise ActuatorTableError(str(exc)) from None
    return parse_actuator_table(data, str(path))


def parse_actuator_table(data: dict[str, Any], source: str = "<table>") -> ActuatorTable:
    """Build the table from parsed TOML; every key and value is checked."""
    _no_unknown(data, {"defaults", "imu", "joints"}, "")
    defaults = data.get("defaults", {})
    _no_unknown(defaults, _DEFAULT_KEYS, "defaults.")
    joints = data.get("joints")
    if not isinstance(joints, dict) or not joints:
        raise ActuatorTableError("joints: missing or empty (one row per joint)")
    actuators = tuple(_actuator(name, row, defaults) for name, row in joints.items())
    imu = _imu(data["imu"]) if "imu" in data else None
    seen: dict[tuple[str, int], str] = {}
    for a in actuators:
        for can_id, what in ((a.servo_id, "id"), (a.master_id, "master_id")):
            other = seen.get((a.bus, can_id))
            if other is not None:
                raise ActuatorTableError(
                    f"joints.{a.joint}.{what}: CAN id 0x{can_id:03X} on bus {a.bus!r} is already {other}"
                )
            seen[(a.bus, can_id)] = f"{what} of {a.joint}"
    if imu is not None:
        for k in range(3):
            other = seen.get((imu.bus, imu.base_id + k))
            if other is not None:
                raise ActuatorTableError(
                    f"imu.base_id: CAN id 0x{imu.base_id + k:03X} on bus {imu.bus!r} is already {other}"
                )
    return ActuatorTable(actuators, imu, source)


def _actuator(name: str, row: Any, defaults: dict[str, Any]) -> Actuator:
    key = f"joints.{name}"
    if not isinstance(row, dict):
        raise ActuatorTableError(f"{key}: expected a table like {{ bus = 'left_leg', id = 1 }}")
    _no_unknown(row, _JOINT_KEYS, key + ".")
    merged = {**defaults, **row}
    bus = _string(merged, "bus", key)
    servo_id = _integer(merged, "id", key, 1, MAX_STANDARD_ID)
    offset = _integer(defaults, "master_id_offset", "defaults", 0, MAX_STANDARD_ID, default=0x10)
    master_id = _integer(merged, "master_id", key, 0, MAX_STANDARD_ID, default=servo_id + offset)
    if master_id == servo_id:
        raise ActuatorTableError(f"{key}.master_id: equals the servo id (replies must be told from commands)")
    direction = _integer(merged, "direction", key, -1, 1, default=1)
    if direction == 0:
        raise ActuatorTableError(f"{key}.direction: must be +1 or -1")
    model = _string(merged, "model", key)
    if model not in SERVO_MODELS:
        raise ActuatorTableError(
            f"{key}.model: unknown servo model {model!r}; known: {', '.join(SERVO_MODELS)}"
        )
    ranges = SERVO_MODELS[model]
    return Actuator(
        joint=name,
        bus=bus,
        servo_id=servo_id,
        master_id=master_id,
        direction=direction,
        offset_rad=_number(merged, "offset_rad", key, -math.pi, math.pi, default=0.0),
        model=model,
        ranges=ranges,
        kp=_number(merged, "kp", key, 0.0, ranges.kp_max),
        kd=_number(merged, "kd", key, 0.0, ranges.kd_max),
        lower_rad=_number(merged, "lower_rad", key, -math.inf, math.inf, default=-math.inf),
        upper_rad=_number(merged, "upper_rad", key, -math.inf, math.inf, default=math.inf),
        torque_limit_nm=_number(merged, "torque_limit_nm", key, 0.0, math.inf, default=math.inf),
        armature_kg_m2=_number(merged, "armature_kg_m2", key, 0.0, 1.0, default=0.0),
    )


def _imu(row: Any) -> ImuMount:
    if not isinstance(row, dict):
        raise ActuatorTableError("imu: expected a table")
    _no_unknown(row, _IMU_KEYS, "imu.")
    return ImuMount(
        bus=_string(row, "bus", "imu"),
        base_id=_integer(row, "base_id", "imu", 0, MAX_STANDARD_ID - 2),
        link=_string(row, "link", "imu", default="pelvis"),
    )


def _check_servo_ranges(actuators: Sequence[Actuator]) -> None:
    """Every reachable joint angle must be representable in the servo's position range."""
    for a in actuators:
        ends = [a.direction * q + a.offset_rad for q in (a.lower_rad, a.upper_rad)]
        if max(abs(e) for e in ends) > a.ranges.p_max_rad:
            raise ActuatorTableError(
                f"joints.{a.joint}: the joint range maps outside the servo's ±{a.ranges.p_max_rad} rad"
            )


def _no_unknown(table: dict[str, Any], allowed: set[str], prefix: str) -> None:
    for key in table:
        if key not in allowed:
            raise ActuatorTableError(f"{prefix}{key}: unknown key (allowed: {', '.join(sorted(allowed))})")


_MISSING = object()


def _value(table: dict[str, Any], name: str, where: str, default: Any) -> Any:
    if name in table:
        return table[name]
    if default is _MISSING:
        raise ActuatorTableError(f"{where}.{name}: missing")
    return default


def _string(table: dict[str, Any], name: str, where: str, default: Any = _MISSING) -> str:
    value = _value(table, name, where, default)
    if not isinstance(value, str) or not value:
        raise ActuatorTableError(f"{where}.{name}: expected a non-empty string, got {value!r}")
    return value


def _integer(
    table: dict[str, Any], name: str, where: str, low: int, high: int, default: Any = _MISSING
) -> int:
    value = _value(table, name, where, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ActuatorTableError(f"{where}.{name}: expected an integer, got {value!r}")
    if not low <= value <= high:
        raise ActuatorTableError(f"{where}.{name}: {value} is outside [{low}, {high}]")
    return value


def _number(
    table: dict[str, Any], name: str, where: str, low: float, high: float, default: Any = _MISSING
) -> float:
    value = _value(table, name, where, default)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ActuatorTableError(f"{where}.{name}: expected a number, got {value!r}")
    value = float(value)
    if math.isnan(value) or not low <= value <= high:
        raise ActuatorTableError(f"{where}.{name}: {value} is outside [{low}, {high}]")
    return value
