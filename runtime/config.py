"""The daemon's configuration: one TOML file, validated up front (DESIGN §10).

Every key is checked before anything is opened or sent: an unknown key, a wrong type, an
out-of-range value or an inconsistent layout (a joint on no configured bus, a bus no joint
is on, a bus over its load budget) raises ``ConfigError`` whose message starts with the
key (``loop.rate_hz: 5000 is outside [1, 2000]``); the CLI exits with code 2.

Sections (every key has a default except ``buses``; see ``configs/robot.toml``)::

    [robot]      name, urdf, actuators          the description (default: packaged)
    [buses.X]    python-can settings of bus X   interface, channel, bitrate, fd, ...
    [loop]       rate_hz, reply_deadline_us, overrun_fault_cycles, warn_interval_s
    [realtime]   sched_fifo, priority, lock_memory, cpu_affinity
    [controller] coupling, K, C, pole_factors, vertical_bandwidth_rad_s, com_velocity_cutoff_hz,
                 latency_compensation_s, ankle_damping_nm_s_rad, ankle_recovery_s
    [gait]       single_support_s, double_support_s
    [ik]         joint_acceleration_limit_rad_s2
    [lifecycle]  answer_timeout_s, ramp_s, stand_up_s, d_z_m
    [safety]     fall_tilt_rad, silent_fault_commands, silent_fault_ms, stall_fault_ms,
                 imu_silent_fault_cycles, imu_silent_fault_ms
    [commands]   source, scenario, max_rate_hz, max_per_cycle, drain_budget_us, vx/vy/yaw_rate
                 limits, d_z range
    [telemetry]  listen, connect, key_prefix, queue_size, allow_insecure_network, zenoh_config

``udp_multicast`` buses send to the network: they are refused unless the process is in a
network namespace whose only interface is loopback (``minihumanoid demo`` makes one), or the
bus sets ``allow_network = true``.
"""

from __future__ import annotations

import ipaddress
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from minihumanoid.controllers.com_zmp import COUPLING_MODES
from minihumanoid.controllers.gait import GaitParams
from minihumanoid.runtime import whole_body_settings as whole_body


class ConfigError(ValueError):
    """A configuration that cannot be run; the message starts with the key."""


@dataclass(frozen=True)
class Field:
    """One key: its kind (``float``, ``int``, ``bool``, ``str``, ``list[float]``, ``list[int]``,
    ``list[str]``), default, range or choices, list length."""

    kind: str
    default: Any
    low: float = -math.inf
    high: float = math.inf
    choices: tuple[str, ...] = ()
    length: int | None = None
    check: Callable[[Any], str | None] | None = None  # extra rule: a message, or None


def _name_rule(value: str) -> str | None:
    ok = re.fullmatch(r"[A-Za-z0-9_-]{1,64}", value)
    return None if ok else "must be 1-64 letters, digits, '_' or '-'"


def _endpoint_rule(values: list[str]) -> str | None:
    for value in values:
        if not re.fullmatch(r"(tcp|udp|tls|quic)/[^\s]+:\d{1,5}", value):
            return f"{value!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447'"
    return None


def _endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint 'proto/host:port' (brackets of an IPv6 address off)."""
    host = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False  # a name: it may resolve to any interface


def _insecure_listeners(listen: list[str]) -> list[str]:
    """The endpoints that accept connections from beyond this machine without TLS."""
    return [e for e in listen if not e.startswith(("tls/", "quic/")) and not _is_loopback(_endpoint_host(e))]


def _check_zenoh_config(telemetry: dict[str, Any]) -> None:
    """The Zenoh file loads (Zenoh's own parser), and a tls/ endpoint has one to use."""
    from minihumanoid.runtime.zenoh_link import ZenohConfigError, load_zenoh_config

    path = telemetry["zenoh_config"]
    if path:
        try:
            load_zenoh_config(path)
        except ZenohConfigError as exc:
            raise ConfigError(f"telemetry.zenoh_config: {exc}") from None
    endpoints = [*telemetry["listen"], *telemetry["connect"]]
    tls = [e for e in endpoints if e.startswith(("tls/", "quic/"))]
    if tls and not path:
        raise ConfigError(
            f"telemetry.zenoh_config: missing; {tls[0]} needs the certificates a Zenoh configuration "
            "file names (transport/link/tls, docs/daemon.md)"
        )


def _zero_or_at_least(low: float) -> Callable[[float], str | None]:
    def rule(value: float) -> str | None:
        return None if value == 0.0 or value >= low else f"{value!r} must be 0 (derived) or at least {low:g}"

    return rule


SECTIONS: dict[str, dict[str, Field]] = {
    "robot": {
        "name": Field("str", "minihumanoid", check=_name_rule),
        "urdf": Field("str", ""),  # "": the packaged URDF
        "actuators": Field("str", ""),  # "": the packaged actuator table
    },
    "loop": {
        "rate_hz": Field("float", 250.0, 1.0, 2000.0),
        # replies are collected until this long after the cycle starts
        "reply_deadline_us": Field("float", 1500.0, 50.0, 100_000.0),
        "overrun_fault_cycles": Field("int", 25, 1, 100_000),
        "warn_interval_s": Field("float", 1.0, 0.0, 3600.0),
        "gc_every_cycles": Field("int", 250, 1, 1_000_000),  # gen-0/1 collection in the slack
    },
    "realtime": {
        "sched_fifo": Field("bool", True),
        "priority": Field("int", 80, 1, 99),
        "lock_memory": Field("bool", True),
        "cpu_affinity": Field("list[int]", [], 0, 4095),
    },
    "controller": {
        "coupling": Field("str", "vlf", choices=COUPLING_MODES),
        "K": Field("list[float]", [300.0, 300.0, 300.0], 0.0, 1e5, length=3),
        "C": Field("list[float]", [40.0, 40.0, 40.0], 0.0, 1e4, length=3),
        # the whole-body settings (runtime/whole_body_settings.py) are the defaults
        "pole_factors": Field("list[float]", list(whole_body.POLE_FACTORS), 0.1, 10.0, length=2),
        # w_z; 0: sqrt(0.4 K_z) under VLF coupling (10 under reset / none)
        "vertical_bandwidth_rad_s": Field("float", 0.0, 0.0, 100.0, check=_zero_or_at_least(0.1)),
        "com_velocity_cutoff_hz": Field("float", whole_body.COM_VELOCITY_CUTOFF_HZ, 0.1, 1000.0),
        "latency_compensation_s": Field("float", 0.0025, 0.0, 0.05),
        # D; 0: off (stiff ankles)
        "ankle_damping_nm_s_rad": Field("float", whole_body.ANKLE_DAMPING_NM_S_RAD, 0.0, 1e4),
        "ankle_recovery_s": Field("float", whole_body.ANKLE_RECOVERY_S, 0.01, 100.0),  # its T_recover
    },
    "gait": {
        "single_support_s": Field("float", GaitParams.single_support_s, 0.05, 5.0),
        "double_support_s": Field("float", whole_body.DOUBLE_SUPPORT_S, 0.02, 5.0),
    },
    "ik": {
        "joint_acceleration_limit_rad_s2": Field("float", 200.0, 1.0, 1e5),
    },
    "lifecycle": {
        "answer_timeout_s": Field("float", 5.0, 0.01, 600.0),  # configure: every servo answers
        "ramp_s": Field("float", 0.3, 0.0, 10.0),  # gains in (enable), out (stop)
        "stand_up_s": Field("float", 2.0, 0.0, 30.0),  # measured pose -> initial stance
        "d_z_m": Field("float", 0.26, 0.15, 0.40),  # the initial stance's COM height
    },
    "safety": {
        "fall_tilt_rad": Field("float", 0.5, 0.05, 1.5),
        # a servo is silent after this many commands unanswered over at least this long
        "silent_fault_commands": Field("int", 5, 1, 10_000),
        "silent_fault_ms": Field("float", 20.0, 0.0, 10_000.0),
        # every servo of a bus silent at once (a stall) this long is a fault: the servo watchdog
        "stall_fault_ms": Field("float", 100.0, 1.0, 10_000.0),
        "imu_silent_fault_cycles": Field("int", 5, 1, 10_000),
        "imu_silent_fault_ms": Field("float", 20.0, 0.0, 10_000.0),
    },
    "commands": {
        "source": Field("str", "zenoh", choices=("zenoh", "scenario")),
        "scenario": Field("str", ""),  # built-in name or TOML file, when source = scenario
        "max_rate_hz": Field("float", 50.0, 0.1, 10_000.0),  # per command key
        "max_per_cycle": Field("int", 8, 1, 64),  # taken a cycle (mode always); the rest wait
        "drain_budget_us": Field("float", 150.0, 10.0, 10_000.0),  # and within this long
        "vx_max_m_s": Field("float", 0.3, 0.0, 1.0),
        "vy_max_m_s": Field("float", 0.2, 0.0, 1.0),
        "yaw_rate_max_rad_s": Field("float", 1.0, 0.0, 5.0),
        "d_z_range_m": Field("list[float]", [0.15, 0.40], 0.05, 1.0, length=2),
    },
    "telemetry": {
        "listen": Field("list[str]", ["tcp/127.0.0.1:7447"], check=_endpoint_rule),
        "connect": Field("list[str]", [], check=_endpoint_rule),
        "key_prefix": Field("str", "minihumanoid", check=_name_rule),
        "queue_size": Field("int", 4096, 16, 1_000_000),
        # listening beyond loopback without TLS lets anyone on the network command the robot
        "allow_insecure_network": Field("bool", False),
        # a Zenoh configuration file (Zenoh's JSON5) under every session: TLS, mTLS, access control
        "zenoh_config": Field("str", ""),
    },
}

# python-can settings with a known type; other keys are passed to can.Bus as they are
BUS_KEYS: dict[str, Field] = {
    "interface": Field("str", None, choices=tuple(sorted(can.VALID_INTERFACES))),
    "channel": Field("str", None),
    "bitrate": Field("int", 1_000_000, 10_000, 8_000_000),
    "fd": Field("bool", False),
    "data_bitrate": Field("int", 2_000_000, 10_000, 16_000_000),
    "port": Field("int", 43113, 1, 65535),
    "allow_network": Field("bool", False),  # udp_multicast outside a loopback-only namespace
}


@dataclass(frozen=True)
class DaemonConfig:
    """The validated configuration: ``values[section][key]`` plus the bus settings."""

    path: str
    values: dict[str, dict[str, Any]]
    buses: dict[str, dict[str, Any]]  # bus name -> python-can settings (allow_network removed)
    text: str = field(default="", repr=False)  # the file as read (recorded as metadata)

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.values[section]

    @property
    def robot_name(self) -> str:
        return self.values["robot"]["name"]

    @property
    def rate_hz(self) -> float:
        return self.values["loop"]["rate_hz"]


def _kind_ok(kind: str, value: Any) -> bool:
    if kind == "bool":
        return isinstance(value, bool)
    if kind == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "float":
        return isinstance(value, int | float) and not isinstance(value, bool)
    if kind == "str":
        return isinstance(value, str)
    if kind.startswith("list["):
        inner = kind[5:-1]
        return isinstance(value, list) and all(_kind_ok(inner, v) for v in value)
    raise AssertionError(kind)


_KIND_WORDS = {
    "bool": "true or false",
    "int": "an integer",
    "float": "a number",
    "str": "a string",
    "list[float]": "a list of numbers",
    "list[int]": "a list of integers",
    "list[str]": "a list of strings",
}


def check_value(key: str, spec: Field, value: Any) -> Any:
    """``value`` checked against ``spec`` (floats as float); ConfigError names ``key``."""
    if not _kind_ok(spec.kind, value):
        raise ConfigError(f"{key}: expected {_KIND_WORDS[spec.kind]}, got {value!r}")
    items = value if isinstance(value, list) else [value]
    if spec.length is not None and len(items) != spec.length:
        raise ConfigError(f"{key}: expected {spec.length} values, got {len(items)}")
    for item in items:
        numeric = isinstance(item, int | float) and not isinstance(item, bool)
        # (an integer compares exactly, however many digits it has: no float conversion)
        if numeric and ((isinstance(item, float) and math.isnan(item)) or not spec.low <= item <= spec.high):
            huge = isinstance(item, int) and abs(item) >= 10**30
            shown = f"a {len(str(item))}-digit integer" if huge else item
            raise ConfigError(f"{key}: {shown} is outside [{spec.low:g}, {spec.high:g}]")
        if spec.choices and item not in spec.choices:
            raise ConfigError(f"{key}: {item!r} is not one of {', '.join(spec.choices)}")
    if spec.check is not None:
        problem = spec.check(value)
        if problem:
            raise ConfigError(f"{key}: {problem}")
    if spec.kind == "float":
        return float(value)
    if spec.kind == "list[float]":
        return [float(v) for v in value]
    return value


def _section(name: str, data: Any, fields: Mapping[str, Field]) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: expected a table, got {data!r}")
    for key in data:
        if key not in fields:
            raise ConfigError(f"{name}.{key}: unknown key (allowed: {', '.join(fields)})")
    return {
        key: check_value(f"{name}.{key}", spec, data[key]) if key in data else spec.default
        for key, spec in fields.items()
    }


def loopback_only_namespace(net_dev: str = "/proc/self/net/dev") -> bool:
    """True when the only network interface of this process's network namespace is ``lo``
    (``/proc/self/net`` follows the namespace; ``/sys/class/net`` does not until remounted)."""
    try:
        lines = Path(net_dev).read_text().splitlines()[2:]
    except OSError:
        return False
    return [line.split(":", 1)[0].strip() for line in lines] == ["lo"]


def interface_parameters(interface: str) -> set[str] | None:
    """The keyword settings python-can's ``interface`` bus class takes (None: its module
    cannot be imported here, e.g. a vendor driver is missing; then nothing is checked)."""
    import importlib
    import inspect

    module_name, class_name = can.interfaces.BACKENDS[interface]
    try:
        bus_class = getattr(importlib.import_module(module_name), class_name)
    except Exception:  # noqa: BLE001 - a vendor library that fails to load in its own way
        return None
    names = set()
    for cls in (bus_class, can.BusABC):
        for p in inspect.signature(cls.__init__).parameters.values():
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name != "self":
                names.add(p.name)
    return names


def _bus(name: str, data: Any) -> dict[str, Any]:
    key = f"buses.{name}"
    if not isinstance(data, dict):
        raise ConfigError(f"{key}: expected a table of python-can settings, got {data!r}")
    for required in ("interface", "channel"):
        if required not in data:
            raise ConfigError(f"{key}.{required}: missing")
    settings: dict[str, Any] = {}
    interface = check_value(f"{key}.interface", BUS_KEYS["interface"], data["interface"])
    accepted = interface_parameters(interface)
    for option, value in data.items():
        spec = BUS_KEYS.get(option)
        if spec is not None:
            settings[option] = check_value(f"{key}.{option}", spec, value)
        elif accepted is not None and option not in accepted:
            allowed = ", ".join(sorted(set(BUS_KEYS) | accepted))
            raise ConfigError(
                f"{key}.{option}: not a setting of python-can's {interface} bus (settings: {allowed})"
            )
        elif isinstance(value, str | int | float | bool):
            settings[option] = value  # python-can's own settings, passed through
        else:
            raise ConfigError(f"{key}.{option}: expected a string, number or boolean, got {value!r}")
    allow_network = settings.pop("allow_network", False)
    if settings["interface"] == "udp_multicast":
        try:
            group = ipaddress.ip_address(settings["channel"])
        except ValueError:
            raise ConfigError(f"{key}.channel: {settings['channel']!r} is not an IP address") from None
        if not group.is_multicast:
            raise ConfigError(f"{key}.channel: {group} is not a multicast group")
        if not allow_network and not loopback_only_namespace():
            raise ConfigError(
                f"{key}.interface: udp_multicast sends to every network this host is on; run "
                "inside a network namespace with only loopback (minihumanoid demo makes one), "
                f"or set {key}.allow_network = true"
            )
    return settings


def parse_config(data: dict[str, Any], path: str = "<config>", text: str = "") -> DaemonConfig:
    """Validate parsed TOML (the layout too); ConfigError names the first bad key."""
    for key in data:
        if key not in SECTIONS and key != "buses":
            raise ConfigError(f"{key}: unknown section (allowed: buses, {', '.join(SECTIONS)})")
    values = {name: _section(name, data.get(name, {}), fields) for name, fields in SECTIONS.items()}
    raw_buses = data.get("buses")
    if not isinstance(raw_buses, dict) or not raw_buses:
        raise ConfigError("buses: missing (one [buses.NAME] table of python-can settings per bus)")
    buses = {name: _bus(name, settings) for name, settings in raw_buses.items()}
    low, high = values["commands"]["d_z_range_m"]
    if low >= high:
        raise ConfigError(f"commands.d_z_range_m: lower {low} must be below upper {high}")
    if values["commands"]["source"] == "scenario" and not values["commands"]["scenario"]:
        raise ConfigError("commands.scenario: missing (commands.source is 'scenario')")
    _check_zenoh_config(values["telemetry"])
    insecure = _insecure_listeners(values["telemetry"]["listen"])
    if insecure and not values["telemetry"]["allow_insecure_network"]:
        raise ConfigError(
            f"telemetry.listen: {', '.join(insecure)} accepts commands from the network without TLS "
            "(anyone who reaches it can walk the robot); listen on tcp/127.0.0.1, use tls/ endpoints, "
            "or set telemetry.allow_insecure_network = true"
        )
    ports: dict[int, str] = {}
    for name, settings in buses.items():
        if settings["interface"] == "udp_multicast":
            port = settings.get("port", BUS_KEYS["port"].default)
            if port in ports:
                raise ConfigError(
                    f"buses.{name}.port: {port} is also the port of bus {ports[port]}; udp_multicast buses "
                    "need distinct ports (Linux hands a port's multicast to every socket bound to it)"
                )
            ports[port] = name
    config = DaemonConfig(path, values, buses, text)
    check_layout(config)
    return config


def load_config(path: str | Path) -> DaemonConfig:
    """Read and validate a configuration file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_config(data, str(path), text)


def check_layout(config: DaemonConfig) -> None:
    """The actuator table against the buses: every table bus configured, every configured
    bus used, the description loadable, each bus within its load budget at the rate."""
    from minihumanoid.drivers.actuators import ActuatorTableError, load_actuator_table
    from minihumanoid.drivers.bus_load import BusBudgetError, bus_loads, check_bus_budget

    robot = config["robot"]
    try:
        table = load_actuator_table(robot["actuators"] or None)
    except ActuatorTableError as exc:
        raise ConfigError(f"robot.actuators: {exc}") from None
    if robot["urdf"] and not Path(robot["urdf"]).is_file():
        raise ConfigError(f"robot.urdf: {robot['urdf']}: no such file")
    for bus in table.bus_names:
        if bus not in config.buses:
            joints = ", ".join(a.joint for a in table.on_bus(bus))
            raise ConfigError(f"buses.{bus}: missing; joints {joints} are on it")
    for bus in config.buses:
        if bus not in table.bus_names:
            raise ConfigError(f"buses.{bus}: no joint is on this bus (buses: {', '.join(table.bus_names)})")
    try:
        check_bus_budget(bus_loads(table, config.rate_hz, config.buses), config.rate_hz)
    except BusBudgetError as exc:
        raise ConfigError(f"loop.rate_hz: {exc}") from None
