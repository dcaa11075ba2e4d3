"""The daemon's configuration: one TOML file, validated up front (DESIGN §10).

Every key is checked before anything is opened or sent: an unknown key, a wrong type, an
out-of-range value (the typed schema, ``runtime/config_schema.py``, decoded by
``minihumanoid.schema``) or an inconsistent layout (a joint on no configured bus, a bus no
joint is on, a bus over its load budget) raises ``ConfigError`` whose message starts with
the key (``loop.rate_hz: 5000 is outside [1, 2000]``); the CLI exits with code 2.

Sections (every key has a default except ``buses``; see ``configs/robot.toml``)::

    [robot]      name, urdf, actuators          the description (default: packaged)
    [buses.X]    python-can settings of bus X   interface, channel, bitrate, fd, ...
    [loop]       rate_hz, reply_deadline_us, overrun_fault_cycles, warn_interval_s
    [realtime]   sched_fifo, priority, lock_memory, cpu_affinity, spin_us, prewarm_us
    [controller] preset, coupling, K, C, vlf_z_above_scale, pole_factors, vertical_bandwidth_rad_s,
                 joint_acceleration_limit_rad_s2, com_velocity_cutoff_hz, latency_compensation_s
                 — the controller's parameter tree (controllers/params.py), with its tables
                 [controller.gait] and [controller.ankle_damping]; a key left out is the
                 preset's (whole_body by default)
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import can
import msgspec

from minihumanoid import native
from minihumanoid.controllers.params import ControllerConfig, as_data, given_data, resolve
from minihumanoid.drivers.bus_lock import UDP_MULTICAST_PORT
from minihumanoid.drivers.lifecycle_params import LifecycleParams
from minihumanoid.runtime.config_schema import (
    BUS_KEYS,
    MOVED_KEYS,
    SECTION_NAMES,
    Bus,
    Sections,
    unreachable_port,
)
from minihumanoid.schema import DocumentError, SchemaError, convert, parse_toml, read_document, shown_path

T = TypeVar("T")


def shown_key(key: object) -> str:
    """A table key as it may appear in a one-line message (bounded, escaped)."""
    return shown_path(key)


class ConfigError(ValueError):
    """A configuration that cannot be run; the message starts with the key."""


def _endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint 'proto/host:port' (brackets of an IPv6 address off)."""
    host = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (an address, or ``localhost``) is this machine's loopback only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False  # a name: it may resolve to any interface


def _insecure_listeners(listen: list[str]) -> list[str]:
    """The endpoints that accept connections from beyond this machine without TLS."""
    return [
        e for e in listen if not e.startswith(("tls/", "quic/")) and not is_loopback_host(_endpoint_host(e))
    ]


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


def defaults() -> dict[str, dict[str, Any]]:
    """Every section's defaults, as ``DaemonConfig.values`` holds them."""
    return _values(Sections())


def _values(sections: Sections) -> dict[str, dict[str, Any]]:
    """Each section's values; the controller's its whole parameter tree (the preset's
    values under the file's, at the loop's rate: ``controllers/params.py``)."""
    values = {name: msgspec.structs.asdict(getattr(sections, name)) for name in SECTION_NAMES}
    section = sections.controller
    given = {k: v for k, v in given_data(section).items() if k != "preset"} | {
        "rate_hz": sections.loop.rate_hz
    }
    try:
        values["controller"] = as_data(resolve(section.preset, given, "controller"))
    except SchemaError as exc:
        raise ConfigError(str(exc)) from None
    return values


def _moved(data: dict[str, Any]) -> None:
    """ConfigError naming a key of the configuration before the parameter tree, and its
    place now."""
    controller = data.get("controller")
    for old, new in MOVED_KEYS.items():
        section, _, key = old.partition(".")
        here = (isinstance(controller, dict) and key in controller) if key else section in data
        if here:
            raise ConfigError(f"{old}: moved to {new} (the controller's parameter tree, configs/robot.toml)")


def _decode(data: object, type_: type[T], where: str = "") -> T:
    try:
        return convert(data, type_, where)
    except SchemaError as exc:
        raise ConfigError(str(exc)) from None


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

    @property
    def lifecycle(self) -> LifecycleParams:
        """The servo lifecycle's parameters (``[lifecycle]``)."""
        return msgspec.convert(self.values["lifecycle"], LifecycleParams)

    @property
    def controller(self) -> ControllerConfig:
        """The controller's parameter tree (``[controller]`` over its preset)."""
        return msgspec.convert(self.values["controller"], ControllerConfig)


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


def bus_settings(name: str, data: Any) -> dict[str, Any]:
    """The python-can settings of ``[buses.NAME]`` judged (the interface, the bitrate's
    range, a udp_multicast channel a multicast group and refused outside a loopback-only
    network namespace): ConfigError naming the key. ``minihumanoid servo --interface``
    judges its own settings by it too."""
    key = f"buses.{name}"
    if not isinstance(data, dict):
        raise ConfigError(f"{key}: expected a table of python-can settings, got {data!r}")
    known = _decode({k: v for k, v in data.items() if k in BUS_KEYS}, Bus, key)
    settings = {
        k: v for k, v in msgspec.structs.asdict(known).items() if k in data or k in ("interface", "channel")
    }
    accepted = interface_parameters(known.interface)
    for option, value in data.items():
        if option in BUS_KEYS:
            continue
        if accepted is not None and option not in accepted:
            allowed = ", ".join(sorted(set(BUS_KEYS) | accepted))
            raise ConfigError(
                f"{key}.{option}: not a setting of python-can's {known.interface} bus (settings: {allowed})"
            )
        if isinstance(value, str | int | float | bool) and not (
            isinstance(value, float) and not math.isfinite(value)
        ):
            settings[option] = value  # python-can's own settings, passed through
        else:
            raise ConfigError(f"{key}.{option}: expected a string, finite number or boolean, got {value!r}")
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
    _moved(data)
    for key in data:
        if key not in SECTION_NAMES and key != "buses":
            raise ConfigError(
                f"{shown_key(key)}: unknown section (allowed: buses, {', '.join(SECTION_NAMES)})"
            )
    values = _values(_decode({k: v for k, v in data.items() if k != "buses"}, Sections))
    raw_buses = data.get("buses")
    if not isinstance(raw_buses, dict) or not raw_buses:
        raise ConfigError("buses: missing (one [buses.NAME] table of python-can settings per bus)")
    buses = {name: bus_settings(shown_key(name), settings) for name, settings in raw_buses.items()}
    _check_zenoh_config(values["telemetry"])
    for endpoint in values["telemetry"]["connect"]:
        if unreachable_port(endpoint):  # (listen's 0 is any free port; nothing answers on 0)
            raise ConfigError(f"telemetry.connect: {endpoint}: port 0 is not a port to connect to")
    for key, does in (("listen", "accepts"), ("connect", "takes")):
        insecure = _insecure_listeners(values["telemetry"][key])
        if insecure and not values["telemetry"]["allow_insecure_network"]:
            # a router reached without TLS forwards whatever its network puts: commands too
            raise ConfigError(
                f"telemetry.{key}: {', '.join(insecure)} {does} commands from the network without TLS "
                f"(anyone who reaches it can walk the robot); {key} on tcp/127.0.0.1, use tls/ endpoints, "
                "or set telemetry.allow_insecure_network = true"
            )
    period_us = 1e6 / values["loop"]["rate_hz"]
    for key in ("spin_us", "prewarm_us"):
        if (lead_us := values["realtime"][key]) >= period_us:
            raise ConfigError(
                f"realtime.{key}: {lead_us:g} us is not within the loop's period ({period_us:g} us at "
                f"{values['loop']['rate_hz']:g} Hz)"
            )
    ports: dict[int, str] = {}
    for name, settings in buses.items():
        if settings["interface"] == "udp_multicast":
            port = settings.get("port", UDP_MULTICAST_PORT)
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
    """Read and validate a configuration file (a regular UTF-8 file, read without blocking)."""
    try:
        text = read_document(path, "configuration file")
        data = parse_toml(text, shown_path(path))
    except DocumentError as exc:
        raise ConfigError(str(exc)) from None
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
    if robot["urdf"]:
        try:
            read_document(robot["urdf"], "URDF")  # a regular text file, read without blocking
        except DocumentError as exc:
            raise ConfigError(f"robot.urdf: {exc}") from None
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


def check_robot(config: DaemonConfig) -> None:
    """What ``run`` builds before it opens a bus, built here too, so that what
    ``check-config`` calls ok ``run`` accepts: the URDF loads and names every joint of the
    actuator table with a range (lower < upper), the IMU's link is a frame of the robot, no
    two buses share a channel, and the VLF gains are stable at the configured rate with the
    feedback the daemon will use."""
    from minihumanoid.controllers.com_zmp import vlf_instability
    from minihumanoid.controllers.robot_model import load_robot_model
    from minihumanoid.drivers.actuators import ActuatorTableError
    from minihumanoid.drivers.can_robot import robot_actuator_table
    from minihumanoid.drivers.servo_models import ReplyLayout

    urdf = config["robot"]["urdf"]
    try:  # (check_layout has read the file)
        with native.silenced(2):  # urdfdom prints its parse errors itself, on fd 2
            robot = load_robot_model(urdf or None)
    except Exception as exc:  # noqa: BLE001 - Pinocchio's parser raises its own kinds
        said = " ".join(str(exc).split())
        said = said.removeprefix(f"{Path(urdf).resolve()}: ") if urdf else said  # (named once)
        raise ConfigError(f"robot.urdf: {shown_path(urdf)}: {said[:200]}") from None
    try:
        table = robot_actuator_table(robot, config["robot"]["actuators"] or None)
    except ActuatorTableError as exc:
        raise ConfigError(f"robot.actuators: {exc}") from None
    if table.imu is not None and not robot.pin_model.existFrame(table.imu.link):
        raise ConfigError(f"robot.actuators: imu.link: {table.imu.link!r} is not a link of the URDF")
    short = [a for a in table.actuators if a.ranges.reply_layout == ReplyLayout.MIT_6]
    if short:  # its faults are read from the state and temperatures a 6-byte reply lacks
        raise ConfigError(
            f"robot.actuators: joints.{short[0].joint}.model: {short[0].model!r} replies in the 6-byte "
            "MIT layout, which the daemon's driver does not read (no state, no temperatures for its "
            "fault checks); can decode, servo and hil take it"
        )
    seen: dict[tuple[str, str], str] = {}
    for name, settings in config.buses.items():
        if settings["interface"] == "udp_multicast":
            continue  # its groups share a channel by port (checked with the settings)
        where = (settings["interface"], str(settings["channel"]))
        if where in seen:
            raise ConfigError(
                f"buses.{name}.channel: {where[1]!r} is also the channel of bus {seen[where]} "
                f"({where[0]}); each bus needs its own"
            )
        seen[where] = name
    controller = config.controller
    problem = vlf_instability(controller.K, controller.C, controller.vertical_bandwidth_rad_s, config.rate_hz)
    if problem:
        raise ConfigError(f"controller.{problem}")
