"""Scenarios: the paper's experiments (DESIGN §13) and user TOML files.

A scenario is a duration, the simulation settings (dynamics, coupling, VLF gains K and C,
control rate) and a timeline of commands; each timeline point holds from its time until
the next (step changes, as in the paper's d_z schedule). A TOML scenario::

    name = "slow-walk"
    duration_s = 6.0
    coupling = "vlf"          # vlf | reset | none
    K = [300, 300, 300]       # VLF stiffness, s^-2
    C = [50, 50, 50]          # VLF damping, s^-1
    rate_hz = 250
    # dynamics = "pybullet"   # the whole body (default "kinematic")
    # friction = 0.8          # whole body: the soles' Coulomb friction coefficient

    [controller]              # optional: the controller's parameter tree (controllers/params.py)
    preset = "paper"          # under these keys (default: the dynamics': paper | whole_body)
    gait = { double_support_s = 0.2 }

    [[timeline]]
    t = 0.0
    vx = 0.05                 # m/s
    d_z = 0.26                # COM height, m

    [[timeline]]
    t = 3.0
    d_z = 0.30                # fields not given carry over from the previous point

    # [[pushes]]              # whole body: a push on the pelvis, t s into the walk
    # t = 4.0
    # impulse_ns = [0.0, 1.5]
    # [[stalls]]              # whole body: stalls of the loop or of the robot side
    # t = 5.0
    # side = "robot"          # loop: no cycle runs, the robot holds the last command;
    # length_ms = 40          # robot: the robot and its buses stop, the loop goes on
    # count = 6               # repeated this often
    # every_ms = 65

``mode`` (``walk`` or ``stand``), when a point does not give it, is ``walk`` if the point
sets a non-zero velocity and otherwise carries over (``stand`` at the first point).

Every field is validated against the typed schema (``ScenarioFile``; JSON Schema by
``minihumanoid check-config --schema scenario``); an error names the field
(``timeline[1].d_z: 0.9 is outside [0.15, 0.4]``).
"""

from __future__ import annotations

import bisect
import functools
import typing
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Literal

import msgspec
from msgspec import UNSET, Meta, UnsetType

from minihumanoid.controllers.com_zmp import vlf_instability
from minihumanoid.controllers.gait import GaitCommand
from minihumanoid.controllers.params import (
    COUPLING_MODES,
    ControllerConfig,
    PresetName,
    given_data,
    given_type,
)
from minihumanoid.schema import DocumentError, SchemaError, convert, parse_toml, read_document, shown_path
from minihumanoid.sim import SOLE_FRICTION


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the field."""


@dataclass(frozen=True)
class CommandPoint:
    t: float
    vx: float = 0.0
    vy: float = 0.0
    yaw_rate: float = 0.0
    d_z: float = 0.26
    mode: str = "walk"

    def command(self) -> GaitCommand:
        """The point's command: one object for as long as the point is in force, so a loop
        playing it builds and validates none a cycle, and the generator's memo of its last
        plan finds the same command (identity) rather than an equal one."""
        command = self.__dict__.get("_command")
        if command is None:
            command = GaitCommand(self.vx, self.vy, self.yaw_rate, self.d_z, self.mode)
            object.__setattr__(self, "_command", command)  # (a cache, not a field)
        return command


@dataclass(frozen=True)
class Push:
    """A horizontal push on the pelvis: ``impulse_ns`` [x, y] (N s, the world frame) spread
    over ``duration_s``, ``t`` seconds into the walk."""

    t: float
    impulse_ns: tuple[float, float]
    duration_s: float = 0.1


class StallSide(StrEnum):
    LOOP = "loop"  # no cycle runs: the robot goes on, its servos holding the last command
    ROBOT = "robot"  # the robot, its buses and its simulation stop; the loop goes on, unanswered


@dataclass(frozen=True)
class Stall:
    """``count`` stalls of ``length_s``, one every ``every_s`` from ``t`` seconds into the
    walk, of the control loop or of the robot side (``StallSide``): what a host that takes
    the CPU from one process or the other does to a walk (docs/realtime.md, "Stalls")."""

    t: float
    side: StallSide
    length_s: float
    count: int = 1
    every_s: float = 0.0

    def starts_s(self) -> tuple[float, ...]:
        return tuple(self.t + k * self.every_s for k in range(self.count))


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    timeline: tuple[CommandPoint, ...]
    description: str = ""
    dynamics: str = "kinematic"
    coupling: str = "vlf"
    K: tuple[float, float, float] = (300.0, 300.0, 300.0)
    C: tuple[float, float, float] = (50.0, 50.0, 50.0)
    rate_hz: float = 250.0
    friction: float = SOLE_FRICTION  # whole body: the soles' Coulomb coefficient on the ground
    # whole body, beyond the paper's conditions: the plant unlike the controller's model
    mass_scale: float = 1.0  # every link's mass and inertia times this
    floor_slope_rad: float = 0.0  # the floor pitched about y, rising toward +x when > 0
    floor_step_m: float = 0.0  # a step up this high in the floor, 0.45 m ahead of the start
    pushes: tuple[Push, ...] = ()  # horizontal pushes on the pelvis during the walk
    stalls: tuple[Stall, ...] = ()  # stalls of the loop or of the robot side during the walk
    # the controller's parameters beyond the preset of the dynamics (paper: kinematic,
    # whole_body: pybullet) and the scenario's own rate, coupling, K and C: plain data as in
    # the file's [controller] table (controllers/params.py)
    controller: dict = field(default_factory=dict)
    source: str = field(default="built-in", compare=False)

    def command_at(self, t_s: float) -> CommandPoint:
        """The timeline point in force at time ``t_s`` (a binary search: a long timeline
        costs a cycle what a short one does)."""
        k = bisect.bisect_right(self._times_s, t_s + 1e-12) - 1
        return self.timeline[max(k, 0)]

    @functools.cached_property
    def _times_s(self) -> tuple[float, ...]:
        return tuple(point.t for point in self.timeline)  # increasing (validated)

    def to_dict(self) -> dict:
        data = asdict(self)
        data["timeline"] = [asdict(p) for p in self.timeline]
        data["pushes"] = [asdict(p) | {"impulse_ns": list(p.impulse_ns)} for p in self.pushes]
        data["stalls"] = [
            {"t": s.t, "side": str(s.side), "length_ms": s.length_s * 1e3, "count": s.count}
            | ({"every_ms": s.every_s * 1e3} if s.count > 1 else {})
            for s in self.stalls
        ]
        return data

    def with_overrides(self, **overrides: object) -> Scenario:
        """A copy with command-line overrides (None values are ignored), validated as a
        file would be."""
        changes = {k: v for k, v in overrides.items() if v is not None}
        for key in ("K", "C"):
            if key in changes:
                changes[key] = list(changes[key])  # type: ignore[call-overload]
        data = self.to_dict() | changes
        data.pop("source")
        data["K"], data["C"] = list(data["K"]), list(data["C"])
        if isinstance(data["duration_s"], int | float):  # a shorter run: the points it reaches
            data["timeline"] = [
                p for i, p in enumerate(data["timeline"]) if not i or p["t"] <= data["duration_s"]
            ]
            for key in ("pushes", "stalls"):  # those of the scenario that a shorter run reaches
                if key not in changes:
                    data[key] = [p for p in data[key] if p["t"] <= data["duration_s"]]
        return parse_scenario(data, self.name, self.source)


def _point(
    t: float, vx: float = 0.0, vy: float = 0.0, yaw_rate: float = 0.0, d_z: float = 0.26
) -> CommandPoint:
    return CommandPoint(t, vx, vy, yaw_rate, d_z, "walk")


def _fig7(name: str, description: str, controller: dict | None = None, **velocity: float) -> Scenario:
    return Scenario(
        name=name,
        description=description,
        duration_s=8.0,
        timeline=(_point(0.0, d_z=0.26, **velocity), _point(2.0, d_z=0.30, **velocity)),
        controller=controller or {},
    )


_FIG6_TIMELINE = (
    _point(0.0, vx=0.1, d_z=0.26),
    _point(2.0, vx=0.1, d_z=0.30),
    _point(6.0, vx=0.1, d_z=0.20),
    _point(8.0, vx=0.1, d_z=0.26),
)

_FIG8_TIMELINE = (
    _point(0.0, vx=0.1, d_z=0.26),
    _point(2.0, vx=0.1, d_z=0.30),
    _point(13.0, vx=0.1, d_z=0.26),
)


def _whole_body(name: str, description: str, stiffness: float, damping: float) -> Scenario:
    return Scenario(
        name=name,
        description=f"{description}, K = {stiffness:g}, C = {damping:g}",
        duration_s=16.0,
        timeline=_FIG8_TIMELINE,
        dynamics="pybullet",
        K=(stiffness,) * 3,
        C=(damping,) * 3,
    )


def _whole_body_direction(
    name: str,
    description: str,
    stiffness: tuple[float, float],
    damping: tuple[float, float],
    controller: dict | None = None,
    **velocity: float,
) -> Scenario:
    """fig7's timeline (d_z to 0.30 at 2 s) in the whole body for 16 s, with per-axis VLF
    gains (xy, z) where ``minihumanoid study`` found that direction walks at the limit
    (docs/walking.md, "Every direction at the limit"), and ``controller``: the parameter
    tree's keys the direction needs beyond the whole-body preset."""
    (k_xy, k_z), (c_xy, c_z) = stiffness, damping
    return Scenario(
        name=name,
        description=f"{description}, K = ({k_xy:g}, {k_xy:g}, {k_z:g}), C = ({c_xy:g}, {c_xy:g}, {c_z:g})",
        duration_s=16.0,
        timeline=(_point(0.0, d_z=0.26, **velocity), _point(2.0, d_z=0.30, **velocity)),
        dynamics="pybullet",
        K=(k_xy, k_xy, k_z),
        C=(c_xy, c_xy, c_z),
        controller=controller or {},
    )


BUILTIN: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            name="fig6",
            description="paper Fig. 6: forward 0.1 m/s, d_z 0.26 -> 0.30 (2 s) -> 0.20 (6 s) -> 0.26 (8 s)",
            duration_s=10.0,
            timeline=_FIG6_TIMELINE,
        ),
        _fig7(
            "fig7-backward",
            "paper Fig. 7: backward 0.1 m/s, d_z 0.26 -> 0.30 (above reach) at 2 s, swing knee bend 0.3 rad",
            # walking backward the leg about to swing is the front one, still loaded while the
            # generator asks it to bend (gait.swing_knee_bend_rad): at 0.6 rad the COM dips after
            # the height step and the model lags the plan 2.5 cm, the ZMP it asks outside the
            # soles in 53 % of the cycles; at 0.3 rad as clean as forward (docs/walking.md)
            controller={"gait": {"swing_knee_bend_rad": 0.3}},
            vx=-0.1,
        ),
        _fig7("fig7-sideward", "paper Fig. 7: sideward 0.05 m/s to the left, d_z -> 0.30 at 2 s", vy=0.05),
        _fig7(
            "fig7-turning",
            "paper Fig. 7: turning 0.2 rad/s at 0.05 m/s, d_z -> 0.30 at 2 s",
            vx=0.05,
            yaw_rate=0.2,
        ),
        _whole_body(
            "fig8",
            "paper Fig. 8 (whole body): forward 0.1 m/s, d_z 0.26 -> 0.30 (2 s) -> 0.26 (13 s)",
            300,
            40,
        ),
        _whole_body("fig10", "paper Fig. 9-10 (whole body): the fig8 schedule", 10, 4),
        _whole_body_direction(
            "wb-backward", "whole body: backward 0.1 m/s, d_z -> 0.30 at 2 s", (300, 10), (40, 4), vx=-0.1
        ),
        _whole_body_direction(
            "wb-sideward",
            "whole body: sideward 0.05 m/s to the left, d_z -> 0.30 at 2 s, steps of 0.65 s",
            (100, 100),
            (19, 19),
            # sideways the leading sole's step carries the frame two steps' worth, 2 vy T: at
            # the whole-body preset's T = 0.7 s that is 0.07 m, beyond the generator's 0.06 m
            # limit, and the walk would be clamped to 86 % of the command; 0.25 s of double
            # support (T = 0.65 s) and a 0.065 m lateral limit make the step the command's
            # (docs/walking.md, "Every direction at the limit")
            controller={"gait": {"double_support_s": 0.25, "max_step_m": [0.08, 0.065]}},
            vy=0.05,
        ),
        _whole_body_direction(
            "wb-turning",
            "whole body: turning 0.2 rad/s at 0.05 m/s, d_z -> 0.30 at 2 s",
            (100, 100),
            (19, 19),
            vx=0.05,
            yaw_rate=0.2,
        ),
        Scenario(
            name="nocouple",
            description="fig6 with coupling none: the open model winds up at the limit (why VLF exists)",
            duration_s=10.0,
            timeline=_FIG6_TIMELINE,
            coupling="none",
        ),
    )
}


# the scenario's own keys of the controller's tree (with their flags: --rate, --coupling, --K, --C)
SCENARIO_KEYS = ("rate_hz", "coupling", "K", "C")
VERTICAL_BANDWIDTH_RAD_S = 10.0  # w_z of the stability check, as ComZmpParams
MAX_DURATION_S = 3600.0

# -- the file's schema (minihumanoid.schema decodes into it; its errors name the field) --
Time = Annotated[float, Meta(ge=0.0, le=MAX_DURATION_S, description="s from the start", extra={"unit": "s"})]
Gain = Annotated[float, Meta(ge=0.0, le=1e5)]
Gains = Annotated[list[Gain], Meta(min_length=3, max_length=3, description="diagonal")]
Vx = Annotated[float, Meta(ge=-0.3, le=0.3, description="forward velocity, m/s", extra={"unit": "m/s"})]
Vy = Annotated[float, Meta(ge=-0.2, le=0.2, description="leftward velocity, m/s", extra={"unit": "m/s"})]
YawRate = Annotated[float, Meta(ge=-1.0, le=1.0, description="yaw rate, rad/s", extra={"unit": "rad/s"})]
# around the reachable 0.23-0.29 m: beyond reach, within reason
Height = Annotated[
    float, Meta(ge=0.15, le=0.40, description="the commanded COM height d_z, m", extra={"unit": "m"})
]
Text = Annotated[str, Meta(max_length=1000)]


class PointFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One ``[[timeline]]`` point as written: a field not given carries over."""

    t: Time
    vx: Vx | UnsetType = UNSET
    vy: Vy | UnsetType = UNSET
    yaw_rate: YawRate | UnsetType = UNSET
    d_z: Height | UnsetType = UNSET
    mode: Literal["walk", "stand"] | UnsetType = UNSET


class PushFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One ``[[pushes]]`` entry: a horizontal push on the pelvis during the walk."""

    t: Time
    impulse_ns: Annotated[
        list[Annotated[float, Meta(ge=-50.0, le=50.0)]],
        Meta(min_length=2, max_length=2, description="[x, y] N s, the world frame"),
    ]
    duration_s: Annotated[float, Meta(ge=0.001, le=2.0, description="s")] = 0.1


class StallFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One ``[[stalls]]`` entry: stalls of the loop or of the robot side during the walk."""

    t: Time
    side: Literal["loop", "robot"]
    length_ms: Annotated[float, Meta(ge=1.0, le=1000.0, description="ms, rounded to whole periods")]
    count: Annotated[int, Meta(ge=1, le=1000, description="stalls")] = 1
    every_ms: Annotated[
        float, Meta(ge=1.0, le=60_000.0, description="ms from one stall's start to the next")
    ] = 1000.0


ScenarioController = msgspec.defstruct(
    "ScenarioController",
    [("preset", PresetName | None, None)],  # None: the dynamics' (paper: kinematic, whole_body: pybullet)
    bases=(given_type(ControllerConfig, SCENARIO_KEYS),),
    kw_only=True,
    forbid_unknown_fields=True,
    frozen=True,
    module=__name__,
)
ScenarioController.__doc__ = (
    "[controller] the controller's parameter tree (controllers/params.py) beyond the preset: each key "
    "left out takes the preset's value (by default the dynamics': paper kinematic, whole_body pybullet)"
)


class ScenarioFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A TOML scenario as written (the module docstring)."""

    duration_s: Annotated[float, Meta(ge=0.01, le=MAX_DURATION_S, description="s", extra={"unit": "s"})]
    timeline: Annotated[list[PointFile], Meta(min_length=1)]
    name: Text | UnsetType = UNSET
    description: Text = ""
    dynamics: Literal["kinematic", "pybullet"] = "kinematic"
    coupling: Literal["vlf", "reset", "none"] = "vlf"
    K: Gains = msgspec.field(default_factory=lambda: [300.0] * 3)
    C: Gains = msgspec.field(default_factory=lambda: [50.0] * 3)
    rate_hz: Annotated[float, Meta(ge=50.0, le=2000.0, description="control rate", extra={"unit": "Hz"})] = (
        250.0
    )
    friction: Annotated[
        float, Meta(ge=0.05, le=3.0, description="whole body: the soles' Coulomb friction coefficient")
    ] = SOLE_FRICTION
    mass_scale: Annotated[
        float, Meta(ge=0.5, le=2.0, description="whole body: the robot's masses and inertias times this")
    ] = 1.0
    floor_slope_rad: Annotated[
        float, Meta(ge=-0.2, le=0.2, description="whole body: the floor's pitch, rising toward +x when > 0")
    ] = 0.0
    floor_step_m: Annotated[
        float, Meta(ge=0.0, le=0.05, description="whole body: a step up this high, 0.45 m ahead of the start")
    ] = 0.0
    pushes: Annotated[list[PushFile], Meta(max_length=100)] = msgspec.field(default_factory=list)
    stalls: Annotated[list[StallFile], Meta(max_length=100)] = msgspec.field(default_factory=list)
    # [controller]: the controller's parameter tree (controllers/params.py) beyond the preset
    # of the dynamics; rate_hz, coupling, K and C are the scenario's own keys above
    controller: ScenarioController | UnsetType = UNSET


DYNAMICS = typing.get_args(typing.get_type_hints(ScenarioFile, include_extras=True)["dynamics"])
assert set(typing.get_args(typing.get_type_hints(ScenarioFile)["coupling"])) == set(COUPLING_MODES)


def _check_stability(K: list[float], C: list[float], rate: float) -> None:
    problem = vlf_instability(tuple(K), tuple(C), VERTICAL_BANDWIDTH_RAD_S, rate)
    if problem:
        raise ScenarioError(problem)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario; ``ScenarioError`` names the offending field (a
    file that is not a regular UTF-8 file of sane size is refused without blocking)."""
    try:
        raw = parse_toml(read_document(path, "scenario file"), shown_path(path))
    except DocumentError as exc:
        raise ScenarioError(str(exc)) from None
    return parse_scenario(raw, Path(path).stem, str(path))


def parse_scenario(raw: object, name: str = "scenario", source: str = "") -> Scenario:
    """Validate a parsed TOML scenario (``name``: when it names none); whatever ``raw``
    holds, the only exception is ``ScenarioError``, naming the offending field."""
    try:
        file = convert(raw, ScenarioFile)
    except SchemaError as exc:
        raise ScenarioError(str(exc)) from None
    points: list[CommandPoint] = []
    previous = CommandPoint(0.0)
    for i, item in enumerate(file.timeline):
        where = f"timeline[{i}]"
        if i == 0 and item.t != 0.0:
            raise ScenarioError(f"{where}.t: the first point must be at t = 0, got {item.t!r}")
        if points and item.t <= points[-1].t:
            raise ScenarioError(f"{where}.t: times must increase, got {item.t} after {points[-1].t}")
        if item.t > file.duration_s:
            raise ScenarioError(
                f"{where}.t: {item.t} s is after the end of the scenario (duration_s = {file.duration_s})"
            )
        given = {
            k: getattr(item, k) for k in ("vx", "vy", "yaw_rate", "d_z") if getattr(item, k) is not UNSET
        }
        # mode, when not given: walk if this point asks for a velocity; otherwise carried
        # over (the first point: stand)
        asks_to_move = any(given.get(k, 0.0) != 0.0 for k in ("vx", "vy", "yaw_rate"))
        default_mode = "walk" if asks_to_move else (previous.mode if i else "stand")
        mode = default_mode if item.mode is UNSET else item.mode
        previous = replace(previous, t=item.t, mode=mode, **given)
        points.append(previous)
    _check_stability(file.K, file.C, file.rate_hz)
    if file.dynamics == "kinematic":  # the plant's options: the whole body's alone
        plant = {"friction": SOLE_FRICTION, "mass_scale": 1.0, "floor_slope_rad": 0.0, "floor_step_m": 0.0}
        for key, default in plant.items():
            if getattr(file, key) != default:
                raise ScenarioError(f'{key}: only a whole-body scenario (dynamics = "pybullet") has a plant')
        if file.pushes:
            raise ScenarioError('pushes: only a whole-body scenario (dynamics = "pybullet") can be pushed')
        if file.stalls:  # the kinematic robot follows every command at once: nothing to hold
            raise ScenarioError('stalls: only a whole-body scenario (dynamics = "pybullet") can stall')
    for i, push in enumerate(file.pushes):
        if push.t > file.duration_s:
            raise ScenarioError(
                f"pushes[{i}].t: {push.t} s is after the end (duration_s = {file.duration_s})"
            )
    for i, stall in enumerate(file.stalls):
        if stall.t > file.duration_s:
            raise ScenarioError(
                f"stalls[{i}].t: {stall.t} s is after the end (duration_s = {file.duration_s})"
            )
        if stall.count > 1 and stall.every_ms <= stall.length_ms:
            raise ScenarioError(
                f"stalls[{i}].every_ms: {stall.every_ms:g} ms must exceed length_ms ({stall.length_ms:g}): "
                "one stall ends before the next begins"
            )
    return Scenario(
        name=name if file.name is UNSET else file.name,
        description=file.description,
        duration_s=file.duration_s,
        timeline=tuple(points),
        dynamics=file.dynamics,
        coupling=file.coupling,
        K=tuple(file.K),
        C=tuple(file.C),
        rate_hz=file.rate_hz,
        friction=file.friction,
        mass_scale=file.mass_scale,
        floor_slope_rad=file.floor_slope_rad,
        floor_step_m=file.floor_step_m,
        pushes=tuple(Push(p.t, (p.impulse_ns[0], p.impulse_ns[1]), p.duration_s) for p in file.pushes),
        stalls=tuple(
            Stall(
                s.t, StallSide(s.side), s.length_ms * 1e-3, s.count, s.every_ms * 1e-3 if s.count > 1 else 0.0
            )
            for s in file.stalls
        ),
        controller={} if file.controller is UNSET else given_data(file.controller),
        source=source,
    )


def resolve_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a TOML file by path."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]
    path = Path(name_or_path)
    try:
        exists = path.exists()
    except OSError as exc:  # e.g. a name longer than a path may be (ENAMETOOLONG)
        raise ScenarioError(f"{shown_path(name_or_path)}: {exc.strerror or exc}") from None
    if path.suffix == ".toml" or exists:
        return load_scenario(path)
    builtins = ", ".join(BUILTIN)
    raise ScenarioError(
        f"unknown scenario {shown_path(name_or_path)!r}: not a built-in ({builtins}) nor a .toml file"
    )
