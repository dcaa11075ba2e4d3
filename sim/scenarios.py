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

    [[timeline]]
    t = 0.0
    vx = 0.05                 # m/s
    d_z = 0.26                # COM height, m

    [[timeline]]
    t = 3.0
    d_z = 0.30                # fields not given carry over from the previous point

``mode`` (``walk`` or ``stand``), when a point does not give it, is ``walk`` if the point
sets a non-zero velocity and otherwise carries over (``stand`` at the first point).

Every field is validated; an error names the field (``timeline[1].d_z: ...``).
"""

from __future__ import annotations

import bisect
import functools
import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from minihumanoid.controllers.com_zmp import COUPLING_MODES
from minihumanoid.controllers.gait import MODES, GaitCommand

DYNAMICS = ("kinematic", "pybullet")
_TOP_KEYS = {"name", "description", "duration_s", "dynamics", "coupling", "K", "C", "rate_hz", "timeline"}
_POINT_KEYS = {"t", "vx", "vy", "yaw_rate", "d_z", "mode"}
_LIMITS = {  # field: (low, high, unit)
    "vx": (-0.3, 0.3, "m/s"),
    "vy": (-0.2, 0.2, "m/s"),
    "yaw_rate": (-1.0, 1.0, "rad/s"),
    "d_z": (0.15, 0.40, "m"),  # around the reachable 0.23-0.29 m: beyond reach, within reason
}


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
        return GaitCommand(self.vx, self.vy, self.yaw_rate, self.d_z, self.mode)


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
        return data

    def with_overrides(self, **overrides: object) -> Scenario:
        """A copy with command-line overrides (None values are ignored), validated."""
        changes = {k: v for k, v in overrides.items() if v is not None}
        for key in ("K", "C"):
            if key in changes:
                changes[key] = tuple(float(x) for x in changes[key])  # type: ignore[union-attr]
        scenario = replace(self, **changes)
        _validate_settings(scenario.to_dict())
        return scenario


def _point(
    t: float, vx: float = 0.0, vy: float = 0.0, yaw_rate: float = 0.0, d_z: float = 0.26
) -> CommandPoint:
    return CommandPoint(t, vx, vy, yaw_rate, d_z, "walk")


def _fig7(name: str, description: str, **velocity: float) -> Scenario:
    return Scenario(
        name=name,
        description=description,
        duration_s=8.0,
        timeline=(_point(0.0, d_z=0.26, **velocity), _point(2.0, d_z=0.30, **velocity)),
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
            "fig7-backward", "paper Fig. 7: backward 0.1 m/s, d_z 0.26 -> 0.30 (above reach) at 2 s", vx=-0.1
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
        Scenario(
            name="nocouple",
            description="fig6 with coupling none: the open model winds up at the limit (why VLF exists)",
            duration_s=10.0,
            timeline=_FIG6_TIMELINE,
            coupling="none",
        ),
    )
}


def _number(
    where: str, value: object, low: float | None = None, high: float | None = None, unit: str = ""
) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{where}: must be a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:  # an integer of hundreds of digits
        digits = len(str(value))
        raise ScenarioError(f"{where}: an integer of {digits} digits is beyond float range") from None
    if not math.isfinite(x):
        raise ScenarioError(f"{where}: must be finite, got {value!r}")
    if (low is not None and x < low) or (high is not None and x > high):
        span = f"[{low}, {high}]" + (f" {unit}" if unit else "")
        raise ScenarioError(f"{where}: must be within {span}, got {value!r}")
    return x


# The model's vertical loop — the feedback (9), k_z/m = w_z^2 and c_z/m = 2 w_z, plus the
# VLF spring-damper (13)(14) — is integrated by semi-implicit Euler, stable for
# K dt^2 + 2 C dt < 4 with K, C the loop's total stiffness and damping; this keeps a
# factor 2 of margin.
VLF_STABILITY_MARGIN = 2.0
VERTICAL_BANDWIDTH_RAD_S = 10.0  # w_z, as ComZmpParams


def _validate_settings(data: dict) -> None:
    _number("duration_s", data["duration_s"], 0.01, 3600.0, "s")
    rate = _number("rate_hz", data["rate_hz"], 50.0, 2000.0, "Hz")
    if data["dynamics"] not in DYNAMICS:
        raise ScenarioError(f"dynamics: must be one of {', '.join(DYNAMICS)}, got {data['dynamics']!r}")
    if data["coupling"] not in COUPLING_MODES:
        raise ScenarioError(f"coupling: must be one of {', '.join(COUPLING_MODES)}, got {data['coupling']!r}")
    for key in ("K", "C"):
        values = data[key]
        if not isinstance(values, list | tuple) or len(values) != 3:
            raise ScenarioError(f"{key}: must be 3 numbers (diagonal), got {values!r}")
        for i, v in enumerate(values):
            _number(f"{key}[{i}]", v, 0.0, 1e5)
    dt = 1.0 / rate
    w = VERTICAL_BANDWIDTH_RAD_S
    for i, (k, c) in enumerate(zip(data["K"], data["C"], strict=True)):
        stiffness, damping = float(k) + w * w, float(c) + 2.0 * w
        index = stiffness * dt * dt + 2.0 * damping * dt
        if index >= VLF_STABILITY_MARGIN:
            culprit = "K" if stiffness * dt * dt > 2.0 * damping * dt else "C"
            raise ScenarioError(
                f"{culprit}[{i}]: VLF gains K = {k:g}, C = {c:g} are unstable at rate_hz = {rate:g} "
                f"(with the feedback, K dt^2 + 2 C dt = {index:.3f} must be below {VLF_STABILITY_MARGIN:g}); "
                "lower them or raise rate_hz"
            )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario; ``ScenarioError`` names the offending field."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ScenarioError(f"{path}: is a directory, not a scenario file") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a text (UTF-8) file") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return parse_scenario(raw, path.stem, str(path))


def parse_scenario(raw: dict, name: str = "scenario", source: str = "") -> Scenario:
    """Validate a parsed TOML scenario (``name``: when it names none); whatever ``raw``
    holds, the only exception is ``ScenarioError``, naming the offending field."""
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise ScenarioError(f"unknown key {sorted(unknown)[0]!r} (known: {', '.join(sorted(_TOP_KEYS))})")
    if "duration_s" not in raw:
        raise ScenarioError("duration_s: missing")
    timeline_raw = raw.get("timeline")
    if not isinstance(timeline_raw, list) or not timeline_raw:
        raise ScenarioError("timeline: needs at least one [[timeline]] point")
    points: list[CommandPoint] = []
    previous = CommandPoint(0.0)
    for i, item in enumerate(timeline_raw):
        where = f"timeline[{i}]"
        if not isinstance(item, dict):
            raise ScenarioError(f"{where}: must be a table")
        unknown = set(item) - _POINT_KEYS
        if unknown:
            raise ScenarioError(
                f"{where}.{sorted(unknown)[0]}: unknown field (known: {', '.join(sorted(_POINT_KEYS))})"
            )
        if "t" not in item:
            raise ScenarioError(f"{where}.t: missing")
        t = _number(f"{where}.t", item["t"], 0.0, None, "s")
        if i == 0 and t != 0.0:
            raise ScenarioError(f"{where}.t: the first point must be at t = 0, got {item['t']!r}")
        if points and t <= points[-1].t:
            raise ScenarioError(f"{where}.t: times must increase, got {t} after {points[-1].t}")
        values = {}
        for key, (low, high, unit) in _LIMITS.items():
            values[key] = (
                _number(f"{where}.{key}", item[key], low, high, unit)
                if key in item
                else getattr(previous, key)
            )
        # mode, when not given: walk if this point (or, at t = 0, its defaults) asks for a
        # velocity; otherwise carried over (the first point: stand)
        asks_to_move = any(item.get(k, 0.0) != 0.0 for k in ("vx", "vy", "yaw_rate"))
        default_mode = "walk" if asks_to_move else (previous.mode if i else "stand")
        mode = item.get("mode", default_mode)
        if mode not in MODES:
            raise ScenarioError(f"{where}.mode: must be 'walk' or 'stand', got {mode!r}")
        previous = CommandPoint(t, mode=mode, **values)
        points.append(previous)
    settings = {
        "duration_s": raw["duration_s"],
        "rate_hz": raw.get("rate_hz", 250.0),
        "dynamics": raw.get("dynamics", "kinematic"),
        "coupling": raw.get("coupling", "vlf"),
        "K": raw.get("K", [300.0] * 3),
        "C": raw.get("C", [50.0] * 3),
    }
    _validate_settings(settings)
    duration = float(settings["duration_s"])
    for i, point in enumerate(points):
        if point.t > duration:
            raise ScenarioError(
                f"timeline[{i}].t: {point.t} s is after the end of the scenario (duration_s = {duration})"
            )
    for key in ("name", "description"):
        if key in raw and not isinstance(raw[key], str):
            raise ScenarioError(f"{key}: must be a string, got {raw[key]!r}")
    return Scenario(
        name=raw.get("name", name),
        description=raw.get("description", ""),
        duration_s=float(settings["duration_s"]),
        timeline=tuple(points),
        dynamics=settings["dynamics"],
        coupling=settings["coupling"],
        K=tuple(float(x) for x in settings["K"]),
        C=tuple(float(x) for x in settings["C"]),
        rate_hz=float(settings["rate_hz"]),
        source=source,
    )


def resolve_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a TOML file by path."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return load_scenario(path)
    raise ScenarioError(
        f"unknown scenario {name_or_path!r}: not a built-in ({', '.join(BUILTIN)}) nor a .toml file"
    )
