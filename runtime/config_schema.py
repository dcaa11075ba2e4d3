"""The daemon configuration's typed schema: one Struct per TOML section (DESIGN §10).

The annotations are the rules: ranges by ``Meta(ge=…, le=…)`` (every bound finite, so NaN
and infinities are refused), choices by ``Literal``, a description for editors (``minihumanoid
check-config --schema`` prints the JSON Schema). ``runtime/config.py`` decodes through it
with ``minihumanoid.schema.convert`` and adds what needs more than one file to check (the
actuator table, the URDF, the buses' budget). No ``from __future__ import annotations``
here: msgspec reads the annotations as objects.
"""

from typing import Annotated, Literal

import can
import msgspec
from msgspec import Meta

from minihumanoid.controllers.params import ControllerConfig, PresetName, given_type
from minihumanoid.controllers.safety import FALL_TILT_RAD
from minihumanoid.drivers.bus_lock import UDP_MULTICAST_PORT
from minihumanoid.drivers.lifecycle_params import LifecycleParams
from minihumanoid.runtime.telemetry.types import DEFAULT_ROBOT_NAME, KEY_PREFIX, RECORDER_SCENE_RATE_HZ
from minihumanoid.schema import Integer, Number, Numbers

# a port is 0-65535 (0: any free one)
_PORT = r"(6553[0-5]|655[0-2]\d|65[0-4]\d{2}|6[0-4]\d{3}|[1-5]\d{4}|\d{1,4})"
_ENDPOINT = rf"^(tcp|udp|tls|quic)/[^\s]+:{_PORT}$"

Name = Annotated[
    str,
    Meta(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="1-64 letters, digits, '_' or '-'",
         extra={"means": "1-64 letters, digits, '_' or '-'"}),
]  # fmt: skip
Endpoint = Annotated[
    str,
    Meta(pattern=_ENDPOINT, description="a Zenoh endpoint, e.g. tcp/127.0.0.1:7447",
         extra={"means": "a Zenoh endpoint like 'tcp/127.0.0.1:7447'"}),
]  # fmt: skip
Path = Annotated[str, Meta(max_length=4096, description="a file path ('' for the default)")]


def unreachable_port(endpoint: str) -> bool:
    """Whether an ``Endpoint``'s port is 0 (``:0``, ``:00``, ...): any free one to listen on,
    none to connect to."""
    return int(endpoint.rsplit(":", 1)[-1]) == 0


def listed(*values: object) -> object:
    """A list default (each Struct gets its own copy)."""
    return msgspec.field(default_factory=lambda: list(values))


class Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A TOML table whose keys are all known."""


class Robot(Section):
    """[robot] the description: its name (Zenoh keys, MCAP topics), URDF and actuator table."""

    name: Name = DEFAULT_ROBOT_NAME
    urdf: Path = ""  # "": the packaged URDF
    actuators: Path = ""  # "": the packaged actuator table


class Loop(Section):
    """[loop] the fixed-rate loop."""

    rate_hz: Number(1.0, 2000.0, "control rate") = 250.0
    reply_deadline_us: Number(50.0, 100_000.0, "replies collected until this long after the cycle starts") = (
        1500.0
    )
    overrun_fault_cycles: Integer(1, 100_000, "this many consecutive overruns are a fault") = 25
    warn_interval_s: Number(0.0, 3600.0, "overrun warnings at most this often") = 1.0
    gc_every_cycles: Integer(1, 1_000_000, "a young-generation collection in the slack") = 250


class Realtime(Section):
    """[realtime] scheduling and memory of the loop (SCHED_FIFO needs CAP_SYS_NICE)."""

    sched_fifo: bool = True
    priority: Integer(1, 99) = 80
    lock_memory: bool = True
    cpu_affinity: list[Integer(0, 4095)] = []
    spin_us: Number(
        0.0, 1e6, "the last this long of each period polled, not slept (the loop pinned to a CPU of its own)"
    ) = 0.0
    prewarm_us: Number(
        0.0,
        1e6,
        "at most this long before each deadline (the lead follows its cost) the replies already in are "
        "taken and a throwaway step of the controller brings its code and data back into the caches "
        "(~the step's CPU again, each period; 0: none)",
    ) = 0.0
    cpu_latency_us: Integer(
        -1,
        1_000_000,
        "no CPU idles in a state slower than this to wake from while the daemon runs "
        "(/dev/cpu_dma_latency; 0: idle CPUs poll; -1: the machine's own)",
    ) = 0


# [controller], [controller.gait], [controller.ankle_damping]: the controller's parameter tree
# (controllers/params.py), each key optional — left out, the preset's value — and the loop's
# rate its own (loop.rate_hz)
ControllerSection = msgspec.defstruct(
    "ControllerSection",
    [("preset", PresetName, "whole_body")],
    bases=(given_type(ControllerConfig, ("rate_hz",)),),
    kw_only=True,
    forbid_unknown_fields=True,
    frozen=True,
    module=__name__,
)
ControllerSection.__doc__ = (
    "[controller] the controller's parameter tree (controllers/params.py): each key left out "
    "takes the preset's value (whole_body, or paper)"
)
# keys of the configuration before the parameter tree, and where they are now
MOVED_KEYS = {
    "gait": "controller.gait",
    "ik": "controller",
    "controller.ankle_damping_nm_s_rad": "controller.ankle_damping.damping_nm_s_rad",
    "controller.ankle_recovery_s": "controller.ankle_damping.recovery_s",
}


class Safety(Section):
    """[safety] the faults: fall, silent servos, stalls, a silent IMU."""

    fall_tilt_rad: Number(0.05, 1.5, "torso tilt that is a fall (the IMU's)") = FALL_TILT_RAD
    silent_fault_commands: Integer(1, 10_000, "a servo is silent after this many commands unanswered") = 5
    silent_fault_ms: Number(0.0, 10_000.0, "... over at least this long") = 20.0
    stall_fault_ms: Number(1.0, 10_000.0, "every servo of a bus silent this long: a stall fault") = 100.0
    imu_silent_fault_cycles: Integer(1, 10_000, "no IMU sample for this many cycles its bus answered in") = 5
    imu_silent_fault_ms: Number(0.0, 10_000.0) = 20.0


class Commands(Section):
    """[commands] where commands come from and their limits."""

    source: Literal["zenoh", "scenario"] = "zenoh"
    scenario: Path = ""  # built-in name or TOML file, when source = scenario
    max_rate_hz: Number(0.1, 10_000.0, "per command key") = 50.0
    max_per_cycle: Integer(1, 64, "taken a cycle (mode always); the rest wait") = 8
    drain_budget_us: Number(10.0, 10_000.0, "the drain's time budget a cycle") = 150.0
    vx_max_m_s: Number(0.0, 1.0) = 0.3
    vy_max_m_s: Number(0.0, 1.0) = 0.2
    yaw_rate_max_rad_s: Number(0.0, 5.0) = 1.0
    d_z_range_m: Numbers(0.05, 1.0, 2, "the COM heights a command may ask") = listed(0.15, 0.40)

    def __post_init__(self) -> None:
        low, high = self.d_z_range_m
        if low >= high:
            raise ValueError(f"d_z_range_m: lower {low} must be below upper {high}")
        if self.source == "scenario" and not self.scenario:
            raise ValueError("scenario: missing (commands.source is 'scenario')")


class Telemetry(Section):
    """[telemetry] Zenoh: endpoints (loopback by default), keys, TLS."""

    listen: list[Endpoint] = listed("tcp/127.0.0.1:7447")
    connect: list[Endpoint] = []
    key_prefix: Name = KEY_PREFIX
    queue_size: Integer(16, 1_000_000) = 4096
    # listening beyond loopback without TLS lets anyone on the network command the robot
    allow_insecure_network: bool = False
    # a Zenoh configuration file (Zenoh's JSON5) under every session: TLS, mTLS, access control
    zenoh_config: Path = ""
    # the recorder's 3D scene for Foxglove (runtime/telemetry/scene.py); 0: none
    scene_rate_hz: Number(0.0, 1000.0) = RECORDER_SCENE_RATE_HZ


# a udp_multicast bus is refused outside a private network namespace with only loopback
# (runtime/config.py), unless allow_network is set


class Bus(msgspec.Struct, kw_only=True):
    """python-can settings with a known type; other keys go to ``can.Bus`` as they are
    (checked against the interface's own parameters)."""

    interface: Literal[tuple(sorted(can.VALID_INTERFACES))]
    channel: Annotated[str, Meta(min_length=1, max_length=256)]
    bitrate: Integer(10_000, 8_000_000) = 1_000_000
    fd: bool = False
    data_bitrate: Integer(10_000, 16_000_000) = 2_000_000
    port: Integer(1, 65535) = UDP_MULTICAST_PORT
    allow_network: bool = False  # udp_multicast outside a loopback-only namespace


class Sections(Section, kw_only=True):
    """Every section but the buses (each bus is decoded on its own, so an error names it)."""

    robot: Robot = msgspec.field(default_factory=Robot)
    loop: Loop = msgspec.field(default_factory=Loop)
    realtime: Realtime = msgspec.field(default_factory=Realtime)
    controller: ControllerSection = msgspec.field(default_factory=ControllerSection)
    lifecycle: LifecycleParams = msgspec.field(default_factory=LifecycleParams)
    safety: Safety = msgspec.field(default_factory=Safety)
    commands: Commands = msgspec.field(default_factory=Commands)
    telemetry: Telemetry = msgspec.field(default_factory=Telemetry)


class ConfigFile(Sections, kw_only=True):
    """A minihumanoid daemon configuration (configs/robot.toml): the sections and one
    ``[buses.NAME]`` table of python-can settings per bus of the actuator table."""

    buses: Annotated[dict[str, Bus], Meta(min_length=1)]


SECTION_NAMES: tuple[str, ...] = Sections.__struct_fields__
BUS_KEYS: tuple[str, ...] = Bus.__struct_fields__
