"""Commands to the daemon (DESIGN §10, §11): parsed, validated and rate-limited before
they change anything.

Keys under ``<prefix>/<robot>/cmd/``, payloads JSON objects:

==========  ==========================================  ===================================
key         payload                                     effect
==========  ==========================================  ===================================
velocity    ``{"vx": m/s, "vy": m/s, "yaw_rate": rad/s}``  walking velocity (omitted: 0)
height      ``{"d_z": m}``                              commanded COM height
mode        ``{"mode": "walk" | "stand" | "stop"}``     stop: stand, damp, disable, exit
==========  ==========================================  ===================================

A command is rejected — logged, published as an ``events`` message, nothing changed — when
its key is unknown, its payload is not a JSON object of the expected fields, a value is not
a finite number of the allowed range, a mode is unknown, the payload is larger than
``MAX_PAYLOAD_BYTES`` (checked before it is parsed: a valid command is a few dozen bytes),
or it comes faster than ``max_rate_hz`` per key. Nothing a payload holds makes the parser
raise anything but ``CommandRejected``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any

from minihumanoid.controllers.gait import GaitCommand

COMMAND_KEYS = ("velocity", "height", "mode")
MAX_PAYLOAD_BYTES = 4096
DAEMON_MODES = ("walk", "stand", "stop")
_GAIT_FIELDS = {
    "vx": "vx_m_s",
    "vy": "vy_m_s",
    "yaw_rate": "yaw_rate_rad_s",
    "d_z": "height_m",
    "mode": "mode",
}


@dataclass(frozen=True)
class CommandLimits:
    vx_max_m_s: float = 0.3
    vy_max_m_s: float = 0.2
    yaw_rate_max_rad_s: float = 1.0
    d_z_range_m: tuple[float, float] = (0.15, 0.40)
    max_rate_hz: float = 50.0

    @classmethod
    def from_config(cls, section: dict[str, Any]) -> CommandLimits:
        return cls(
            section["vx_max_m_s"],
            section["vy_max_m_s"],
            section["yaw_rate_max_rad_s"],
            tuple(section["d_z_range_m"]),
            section["max_rate_hz"],
        )


class RejectReason(StrEnum):
    """Why a command changed nothing, as a category (the message says it in full)."""

    UNKNOWN_COMMAND = "unknown_command"
    TOO_LARGE = "too_large"
    NOT_JSON = "not_json"
    NOT_AN_OBJECT = "not_an_object"
    UNKNOWN_FIELD = "unknown_field"
    MISSING_FIELD = "missing_field"
    NOT_A_NUMBER = "not_a_number"
    OUT_OF_RANGE = "out_of_range"  # not finite, beyond float range, or outside the limits
    BAD_MODE = "bad_mode"
    TOO_FAST = "too_fast"  # over commands.max_rate_hz for its key
    SCENARIO_PLAYS = "scenario_plays"  # commands.source = scenario: only a stop is taken
    STOPPING = "stopping"  # after a stop: nothing but a stop is taken


class CommandRejected(ValueError):
    """Why a command changed nothing: the message, and its ``reason`` category."""

    def __init__(self, message: str, reason: RejectReason) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class CommandUpdate:
    """A validated command: the fields it sets (the others keep their value)."""

    key: str
    values: dict[str, Any]

    def apply(self, command: GaitCommand) -> GaitCommand:
        """The gait command after this update (``stop`` is handled by the lifecycle)."""
        values = {_GAIT_FIELDS[name]: value for name, value in self.values.items()}
        if values.get("mode") == "stop":
            values["mode"] = "stand"
        return replace(command, **values)

    @property
    def stops(self) -> bool:
        return self.values.get("mode") == "stop"

    @property
    def safer(self) -> bool:
        """A command that only makes the robot safer (stop, stand): never rate-limited."""
        return self.values.get("mode") in ("stop", "stand")


def _number(payload: dict[str, Any], name: str, limit: tuple[float, float], unit: str) -> float:
    value = payload[name]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CommandRejected(f"{name}: expected a number, got {_shown(value)}", RejectReason.NOT_A_NUMBER)
    try:
        value = float(value)  # an integer of hundreds of digits is beyond float range
    except OverflowError:
        raise CommandRejected(
            f"{name}: {_shown(value)} is beyond the range of a float", RejectReason.OUT_OF_RANGE
        ) from None
    if not math.isfinite(value):
        raise CommandRejected(f"{name}: must be finite, got {value!r}", RejectReason.OUT_OF_RANGE)
    low, high = limit
    if not low <= value <= high:
        raise CommandRejected(
            f"{name}: {value:g} {unit} is outside [{low:g}, {high:g}]", RejectReason.OUT_OF_RANGE
        )
    return value


def _shown(value: object, limit: int = 40) -> str:
    """A value as a log line can show it (a repr cut short: payloads may be hostile)."""
    if isinstance(value, int) and value.bit_length() > 128:
        return f"an integer of {len(str(value)) if value.bit_length() < 10_000 else 'thousands of'} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# built once (json.loads with a keyword builds a decoder a call); NaN and Infinity become
# floats so that the range check names them, rather than "not JSON"
_JSON = json.JSONDecoder(parse_constant=float)


def oversize_message(key: str, size: int) -> str:
    """Why a payload of ``size`` bytes is refused unparsed."""
    name = key if key in COMMAND_KEYS else _shown(key)
    return f"{name}: payload of {size} bytes is over the {MAX_PAYLOAD_BYTES}-byte cap"


def parse_command(key: str, payload: bytes, limits: CommandLimits) -> CommandUpdate:
    """Validate one command; raises CommandRejected with the reason."""
    if key not in COMMAND_KEYS:
        raise CommandRejected(
            f"unknown command {_shown(key)} (commands: {', '.join(COMMAND_KEYS)})",
            RejectReason.UNKNOWN_COMMAND,
        )
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise CommandRejected(oversize_message(key, len(payload)), RejectReason.TOO_LARGE)
    if payload.count(b"{") + payload.count(b"[") > 1:  # (C scans: no parse of a nested flood)
        raise CommandRejected(
            f"{key}: a command is one flat JSON object (nested or with a list: not parsed)",
            RejectReason.NOT_AN_OBJECT,
        )
    try:
        data = _JSON.decode(payload.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise CommandRejected(f"{key}: payload is not JSON ({exc})", RejectReason.NOT_JSON) from None
    except RecursionError:
        raise CommandRejected(f"{key}: payload is nested too deeply", RejectReason.NOT_JSON) from None
    if not isinstance(data, dict):
        raise CommandRejected(
            f"{key}: expected a JSON object, got {type(data).__name__}", RejectReason.NOT_AN_OBJECT
        )
    allowed = {"velocity": ("vx", "vy", "yaw_rate"), "height": ("d_z",), "mode": ("mode",)}[key]
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise CommandRejected(
            f"{key}: unknown field {_shown(unknown[0])} (fields: {', '.join(allowed)})",
            RejectReason.UNKNOWN_FIELD,
        )
    if key == "velocity":
        limit = {
            "vx": (-limits.vx_max_m_s, limits.vx_max_m_s),
            "vy": (-limits.vy_max_m_s, limits.vy_max_m_s),
            "yaw_rate": (-limits.yaw_rate_max_rad_s, limits.yaw_rate_max_rad_s),
        }
        units = {"vx": "m/s", "vy": "m/s", "yaw_rate": "rad/s"}
        values = {
            name: _number(data, name, limit[name], units[name]) if name in data else 0.0 for name in allowed
        }
        return CommandUpdate(key, values)
    if allowed[0] not in data:
        raise CommandRejected(f"{key}: missing field {allowed[0]!r}", RejectReason.MISSING_FIELD)
    if key == "height":
        return CommandUpdate(key, {"d_z": _number(data, "d_z", limits.d_z_range_m, "m")})
    mode = data["mode"]
    if not isinstance(mode, str) or mode not in DAEMON_MODES:
        raise CommandRejected(
            f"mode: {_shown(mode)} is not one of {', '.join(DAEMON_MODES)}", RejectReason.BAD_MODE
        )
    return CommandUpdate(key, {"mode": mode})


class RateLimiter:
    """At most ``max_rate_hz`` accepted commands per key (a minimum spacing)."""

    def __init__(self, max_rate_hz: float) -> None:
        self.min_spacing_s = 1.0 / max_rate_hz
        self._last: dict[str, float] = {}

    def allow(self, key: str, now_s: float) -> bool:
        last = self._last.get(key)
        if last is not None and now_s - last < self.min_spacing_s:
            return False
        self._last[key] = now_s
        return True


class RejectionTally:
    """Rejected commands, logged at most ``burst`` a window of ``interval_s`` in full, the
    rest summed up per reason in one line when the window ends: an operator's mistakes are
    each seen, a flood of bad commands costs a few log lines a second, not one per command."""

    def __init__(self, interval_s: float = 1.0, burst: int = 10) -> None:
        self.interval_s = interval_s
        self.burst = burst
        self.counts: dict[RejectReason, int] = {}  # this window's, beyond the burst
        self.total = 0  # every rejection, since the start
        self.totals: dict[RejectReason, int] = {}  # per reason, since the start
        self._window_start_s = -math.inf
        self._in_window = 0
        self._last_message = ""

    def add(self, reason: RejectReason, message: str, now_s: float) -> bool:
        """Count one rejection; True when it is to be logged in full now."""
        self.total += 1
        self.totals[reason] = self.totals.get(reason, 0) + 1
        if not self.counts and now_s - self._window_start_s >= self.interval_s:
            self._window_start_s, self._in_window = now_s, 0  # a new window
        self._in_window += 1
        if self._in_window <= self.burst:
            return True
        self.counts[reason] = self.counts.get(reason, 0) + 1
        self._last_message = message
        return False

    def summary(self, now_s: float) -> str | None:
        """Once a window with rejections not logged is over: their counts per reason."""
        if not self.counts or now_s - self._window_start_s < self.interval_s:
            return None
        n = sum(self.counts.values())
        ranked = sorted(self.counts.items(), key=lambda item: -item[1])
        by_reason = ", ".join(f"{count} {reason}" for reason, count in ranked)
        text = (
            f"{n} more command(s) rejected in {now_s - self._window_start_s:.1f} s: {by_reason} "
            f"(the last: {self._last_message})"
        )
        self.counts = {}
        self._window_start_s, self._in_window = now_s, 0
        return text
