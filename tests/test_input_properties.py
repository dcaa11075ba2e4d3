"""What arrives from outside, as properties (hypothesis): whatever a command payload, a
configuration or a scenario holds, its parser returns a valid value or raises its own
error — never anything else (an exception escaping the command parser would end a walk) —
and what it accepts is within its limits."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from minihumanoid.runtime.commands import (
    COMMAND_KEYS,
    MAX_PAYLOAD_BYTES,
    CommandLimits,
    CommandRejected,
    parse_command,
)
from minihumanoid.runtime.config import ConfigError, parse_config
from minihumanoid.sim.faults import FAULT_KINDS, parse_fault
from minihumanoid.sim.scenarios import Scenario, ScenarioError, parse_scenario

LIMITS = CommandLimits()
ROBOT_TOML = tomllib.loads((Path(__file__).resolve().parents[1] / "configs" / "robot.toml").read_text())
FIELDS = ("vx", "vy", "yaw_rate", "d_z", "mode")

# numbers as hostile input has them: huge integers, float edge values, NaN and infinities
numbers = st.one_of(
    st.integers(),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -0.0, 1e-310, 1.7976931348623157e308, 2**63, -(2**64)]),
)
json_scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=20))


def containers(inner: st.SearchStrategy) -> st.SearchStrategy:
    return st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4))


json_values = st.recursive(json_scalars, containers, max_leaves=12)
# objects whose keys are the command fields (the values anything): past the key checks
command_objects = st.dictionaries(
    st.sampled_from(FIELDS), st.one_of(json_values, st.sampled_from(["walk", "stand", "stop"])), max_size=3
)


def encoded(value: Any) -> bytes:
    return json.dumps(value, allow_nan=True).encode()


payloads = st.one_of(
    st.binary(max_size=64),
    json_values.map(encoded),
    command_objects.map(encoded),
    st.integers(1, 3000).map(lambda depth: b"[" * depth + b"]" * depth),  # nested past the stack
    st.integers(400, 5000).map(lambda digits: b'{"vx": ' + b"9" * digits + b"}"),  # beyond float range
    st.just(b'{"vx": 0.1, "pad": "' + b"x" * MAX_PAYLOAD_BYTES + b'"}'),
)


@settings(max_examples=600, deadline=None)
@given(key=st.one_of(st.sampled_from(COMMAND_KEYS), st.text(max_size=10)), payload=payloads)
def test_a_command_is_accepted_within_its_limits_or_rejected_never_an_exception(key: str, payload: bytes):
    try:
        update = parse_command(key, payload, LIMITS)
    except CommandRejected as exc:
        assert str(exc) and len(str(exc)) < 400  # a reason that fits a log line
        return
    assert len(payload) <= MAX_PAYLOAD_BYTES and key in COMMAND_KEYS
    for name, value in update.values.items():
        if name == "mode":
            assert value in ("walk", "stand", "stop")
            continue
        assert type(value) is float and math.isfinite(value)
        low, high = {
            "vx": (-LIMITS.vx_max_m_s, LIMITS.vx_max_m_s),
            "vy": (-LIMITS.vy_max_m_s, LIMITS.vy_max_m_s),
            "yaw_rate": (-LIMITS.yaw_rate_max_rad_s, LIMITS.yaw_rate_max_rad_s),
            "d_z": LIMITS.d_z_range_m,
        }[name]
        assert low <= value <= high, (name, value)


# values a TOML file can hold (tomllib also gives dates and times)
toml_scalars = st.one_of(st.booleans(), numbers, st.text(max_size=12), st.datetimes(), st.dates(), st.times())
toml_values = st.recursive(toml_scalars, containers, max_leaves=8)


def replaced(data: dict, path: tuple[str, ...], value: Any) -> dict:
    """A deep copy of ``data`` with the value at ``path`` set (tables made as needed)."""
    out = json.loads(json.dumps(data))
    node = out
    for key in path[:-1]:
        if not isinstance(node.get(key), dict):
            node[key] = {}
        node = node[key]
    node[path[-1]] = value
    return out


def config_paths() -> list[tuple[str, ...]]:
    paths = []
    for section, table in ROBOT_TOML.items():
        paths.append((section,))
        for key, value in table.items():
            paths.append((section, key))
            if isinstance(value, dict):
                paths.extend((section, key, inner) for inner in value)
    return paths


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    path=st.one_of(
        st.sampled_from(config_paths()),
        st.tuples(st.text(max_size=8)),
        st.tuples(st.sampled_from(sorted(ROBOT_TOML)), st.text(max_size=8)),
    ),
    value=toml_values,
)
def test_a_configuration_is_valid_or_refused_naming_a_key_never_an_exception(
    path: tuple[str, ...], value: Any
) -> None:
    data = replaced(ROBOT_TOML, path, value)
    try:
        config = parse_config(data, "<property>")
    except ConfigError as exc:
        assert str(exc), exc
        return
    assert config.rate_hz > 0 and config.buses


SCENARIO = {
    "name": "walk",
    "duration_s": 2.0,
    "K": [300.0, 300.0, 300.0],
    "timeline": [{"t": 0.0, "vx": 0.1, "d_z": 0.26}, {"t": 1.0, "mode": "stand"}],
}
SCENARIO_PATHS = [
    ("name",), ("description",), ("duration_s",), ("dynamics",), ("coupling",), ("K",), ("C",),
    ("rate_hz",), ("timeline",), ("extra",),
]  # fmt: skip
POINT_KEYS = ("t", "vx", "vy", "yaw_rate", "d_z", "mode", "other")


@settings(max_examples=400, deadline=None)
@given(
    top=st.one_of(st.none(), st.sampled_from(SCENARIO_PATHS)),
    point=st.tuples(st.integers(0, 1), st.sampled_from(POINT_KEYS)),
    value=toml_values,
)
def test_a_scenario_is_valid_or_refused_naming_a_field_never_an_exception(
    top: tuple[str, ...] | None, point: tuple[int, str], value: Any
) -> None:
    raw = json.loads(json.dumps(SCENARIO))
    if top is not None:
        raw[top[0]] = value
    else:
        raw["timeline"][point[0]][point[1]] = value
    try:
        scenario = parse_scenario(raw)
    except ScenarioError as exc:
        assert str(exc), exc
        return
    assert isinstance(scenario, Scenario) and math.isfinite(scenario.duration_s) and scenario.duration_s > 0
    for p in scenario.timeline:
        assert all(math.isfinite(x) for x in (p.t, p.vx, p.vy, p.yaw_rate, p.d_z))


@settings(max_examples=300, deadline=None)
@given(
    text=st.one_of(
        st.text(max_size=30),
        st.builds(
            lambda kind, target, t: f"{kind}{target}@{t}",
            st.sampled_from(FAULT_KINDS),
            st.one_of(st.just(""), st.text(max_size=8).map(lambda s: ":" + s)),
            st.one_of(st.text(max_size=8), numbers.map(str)),
        ),
    )
)
def test_a_fault_spec_is_parsed_or_refused_never_an_exception(text: str) -> None:
    try:
        fault = parse_fault(text)
    except ValueError as exc:
        assert str(exc).startswith(repr(text)), exc  # names what it was given
        return
    assert fault.kind in FAULT_KINDS and math.isfinite(fault.t_s) and fault.t_s >= 0
