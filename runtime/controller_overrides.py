"""``minihumanoid sim --set KEY=VALUE``: a controller parameter changed for one run.

KEY names a key of the controller's parameter tree (``controllers/params.py``), as the
TOML's ``[controller]`` tables name it: ``pole_factors``, ``vertical_bandwidth_rad_s``, ...,
``gait.double_support_s``, ``ankle_damping.damping_nm_s_rad`` (``ankle_damping=on`` turns
it on — with its preset's values, or as it is when on already — and ``off`` turns it off).
VALUE is JSON (``0.3``, ``[0.3, 0.3]``, ``null``, ``true``) or a bare word, decoded with the
rest of the tree by the one validator (``minihumanoid.schema``); the scenario's own keys
(rate, coupling, K, C) keep their flags.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from minihumanoid.schema import shown_path

if TYPE_CHECKING:  # the CLI parses --set before it imports the controller
    from minihumanoid.controllers.params import ControllerConfig

# the scenario's own keys, with their flags (the paper's K and C among them)
SCENARIO_FLAGS = {"rate_hz": "--rate", "coupling": "--coupling", "K": "--K", "C": "--C"}
NODES = ("gait", "ankle_damping")  # the tree's tables: set one of their keys


class OverrideError(ValueError):
    """A ``--set`` that names no option or gives it a value of the wrong kind."""


def parse_assignment(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` -> (key, value), the value decoded as JSON when it is JSON."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # bytes no UTF-8 decoding made (a shell's $'\xff')
        raise OverrideError(f"{shown_path(text)}: not UTF-8 text") from None
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise OverrideError(f"{text!r}: expected KEY=VALUE")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    except RecursionError:  # (json recurses: thousands of nested brackets)
        raise OverrideError(f"{shown_path(key)}: the value is nested too deep") from None
    return key.strip(), value


def _finite(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    return all(_finite(v) for v in value) if isinstance(value, tuple | list) else True


def _given(key: str, value: object) -> dict[str, object]:
    """One assignment as the part of the tree it sets (``gait.shift_s`` -> {"gait": {...}})."""
    head, _, rest = key.partition(".")
    if head in SCENARIO_FLAGS:
        raise OverrideError(f"{key}: set by the scenario; use {SCENARIO_FLAGS[head]}")
    if head == "ankle_damping" and not rest:
        if value not in ("on", "off"):
            raise OverrideError(f"{key}: expected on or off, got {value!r}")
        return {head: value == "on"}
    if head in NODES and not rest:
        raise OverrideError(f"{key}: give one of its options, {head}.KEY=VALUE")
    if isinstance(value, dict):
        raise OverrideError(f"{key}: expected a value, got a table")
    if not _finite(value):
        raise OverrideError(f"{key}: expected finite numbers, got {value!r}")  # NaN, inf: never
    return {head: {rest: value}} if rest else {head: value}


def apply_overrides(config: ControllerConfig, assignments: Sequence[tuple[str, object]]) -> ControllerConfig:
    """``config`` with each (key, value) applied in order; OverrideError names a bad one."""
    from minihumanoid.controllers.params import ControllerConfig, as_data, merged
    from minihumanoid.schema import SchemaError, convert

    for key, value in assignments:
        try:
            config = convert(merged(as_data(config), _given(key, value)), ControllerConfig)
        except SchemaError as exc:
            raise OverrideError(str(exc)) from None
    return config
