"""``minihumanoid sim --set KEY=VALUE``: a controller option changed for one run.

KEY names a field of ``ControllerConfig`` (``pole_factors``, ``vertical_bandwidth_rad_s``,
...), of its pattern generator (``gait.double_support_s``, ``gait.height_rate_m_s``, ...)
or of its ankle damping (``ankle_damping.damping_nm_s_rad``, ...; ``ankle_damping=on``
turns it on — with the whole-body settings' gains, or as it is when on already — and
``off`` turns it off). VALUE is JSON (``0.3``,
``[0.3, 0.3]``, ``null``, ``true``) or a bare word, decoded as the field's annotated type
by the one validator (``minihumanoid.schema``); the scenario's own options (rate, coupling,
K, C) keep their flags.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI parses --set before it imports the controller
    from minihumanoid.controllers.ankle_damping import AnkleDampingParams
    from minihumanoid.controllers.controller import ControllerConfig

# options of the scenario, with their own flags (the paper's K and C among them)
SCENARIO_FLAGS = {
    "rate_hz": "--rate",
    "coupling": "--coupling",
    "vlf_stiffness": "--K",
    "vlf_damping": "--C",
    "K": "--K",
    "C": "--C",
}
NESTED = ("gait", "ankle_damping")


class OverrideError(ValueError):
    """A ``--set`` that names no option or gives it a value of the wrong kind."""


def parse_assignment(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` -> (key, value), the value decoded as JSON when it is JSON."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise OverrideError(f"{text!r}: expected KEY=VALUE")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value


def _finite(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    return all(_finite(v) for v in value) if isinstance(value, tuple | list) else True


def _coerce(key: str, obj: object, field: str, value: object) -> object:
    """``value`` decoded as the field's annotated type (minihumanoid.schema: the one
    validator), every number finite."""
    from minihumanoid.schema import SchemaError, convert

    hint = typing.get_type_hints(type(obj))[field]
    if dataclasses.is_dataclass(hint) or (
        isinstance(hint, types.UnionType) and any(dataclasses.is_dataclass(t) for t in typing.get_args(hint))
    ):
        raise OverrideError(f"{key}: give one of its options, {key}.KEY=VALUE")
    try:
        out = convert(value, hint, key)
    except SchemaError as exc:
        raise OverrideError(str(exc)) from None
    if not _finite(out):
        raise OverrideError(f"{key}: expected finite numbers, got {value!r}")  # NaN, inf: never
    return out


def _replace(obj: object, path: str, field: str, value: object) -> object:
    names = {f.name for f in dataclasses.fields(obj)}
    if field not in names:
        known = ", ".join(sorted(names - set(SCENARIO_FLAGS)))
        raise OverrideError(f"{path}{field}: no such option (known: {known})")
    try:  # the option's own checks (__post_init__)
        return dataclasses.replace(obj, **{field: _coerce(path + field, obj, field, value)})
    except OverrideError:
        raise
    except ValueError as exc:
        raise OverrideError(f"{path}{field}: {exc}") from None


def _damping_on(config: ControllerConfig) -> AnkleDampingParams:
    """The ankle damping turned on: as it is when on already, else the whole-body settings'
    gains (controllers/whole_body_settings.py)."""
    from minihumanoid.controllers import whole_body_settings as whole_body
    from minihumanoid.controllers.ankle_damping import AnkleDampingParams

    if config.ankle_damping is not None:
        return config.ankle_damping
    return AnkleDampingParams(whole_body.ANKLE_DAMPING_NM_S_RAD, whole_body.ANKLE_RECOVERY_S)


def apply_overrides(config: ControllerConfig, assignments: Sequence[tuple[str, object]]) -> ControllerConfig:
    """``config`` with each (key, value) applied in order; OverrideError names a bad one."""
    from minihumanoid.controllers.controller import com_zmp_params

    for key, value in assignments:
        head, _, rest = key.partition(".")
        if head in SCENARIO_FLAGS:
            raise OverrideError(f"{key}: set by the scenario; use {SCENARIO_FLAGS[head]}")
        if head == "ankle_damping" and not rest:
            if value not in ("on", "off"):
                raise OverrideError(f"{key}: expected on or off, got {value!r}")
            config = dataclasses.replace(config, ankle_damping=_damping_on(config) if value == "on" else None)
        elif head in NESTED and rest:
            inner = getattr(config, head)
            if inner is None:  # ankle_damping.KEY turns it on
                inner = _damping_on(config)
            config = dataclasses.replace(config, **{head: _replace(inner, f"{head}.", rest, value)})
        elif head in NESTED:
            raise OverrideError(f"{key}: give one of its options, {head}.KEY=VALUE")
        else:
            config = _replace(config, "", key, value)
            try:  # what the COM-ZMP model checks of these numbers
                com_zmp_params(config, 1.0)
            except ValueError as exc:
                raise OverrideError(f"{key}: {exc}") from None
    return config
