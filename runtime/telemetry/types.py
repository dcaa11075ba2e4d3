"""Telemetry topics: one msgspec Struct per topic is the single definition (DESIGN §11).

A field that may be None is left out of a message while it is None (``omit_defaults``),
never sent as null: what a topic's JSON Schema says of a field is then one type, the
subset of JSON Schema Foxglove reads (``schema_of``).

Each struct gives the JSON encoding (msgspec: ~2.5 us for 100 floats) and its JSON Schema
(``schema_of``). Topic names map to MCAP channels ``/minihumanoid/<robot>/telemetry/<name>``
and, in the daemon, to Zenoh keys ``minihumanoid/<robot>/telemetry/<name>`` (``<robot>``:
``[robot] name``, by default ``robot``). Vectors are
lists of floats in SI units; poses are ``[x, y, z, roll, pitch, yaw]`` (m, rad); ``t`` is
controller time in seconds. See docs/telemetry.md for every field.
"""

from __future__ import annotations

import msgspec

Vec = list[float]


class Com(msgspec.Struct, frozen=True):
    """COM-ZMP model, robot and pattern generator, once per cycle."""

    t: float
    desired: Vec  # d p_G, the pattern generator's desired COM (m)
    desired_vel: Vec  # d dp_G (m/s)
    desired_zmp: Vec  # [d_x, d_y]: the generator's reference ZMP (m)
    ref: Vec  # ref p_G: the model's COM, the IK's COM target (m)
    ref_vel: Vec  # ref dp_G (m/s)
    actual: Vec  # p_G: the robot's COM, from the state estimate (m)
    actual_vel: Vec  # dp_G (m/s)
    zmp_cmd: Vec  # p~_Z of (7)(8), before the constraint (10) (m)
    zmp_ref: Vec  # ref p_Z, after (10): inside the support region (m)
    fz_cmd: float  # f~_z of (9) (N)
    fz_ref: float  # ref f_z after (11) (N)
    vlf_force: Vec  # u_t of (14), subtracted from the model acceleration (m/s^2)
    coupling: str  # vlf | reset | none


class Joints(msgspec.Struct, frozen=True, omit_defaults=True):
    """Joint references and states, lists in ``name`` order."""

    t: float
    name: list[str]
    q_ref: Vec  # the IK's output (rad)
    q: Vec  # measured (rad)
    dq: Vec  # measured velocity (rad/s)
    tau: Vec  # measured torque (Nm); zeros in the kinematic simulation
    # the estimated base pose [x, y, z, qx, qy, qz, qw] (m; the pelvis in the world); None in
    # recordings made before it was recorded
    base: Vec | None = None


class Feet(msgspec.Struct, frozen=True, omit_defaults=True):
    """Sole references (pattern generator) and actual poses (FK of the measured joints)."""

    t: float
    support: str  # left | right | double
    left_ref: Vec
    left: Vec
    right_ref: Vec
    right: Vec
    # [x, y, yaw] where the swing sole of the step in progress is planned to land (single
    # support only; None otherwise and in recordings made before it was recorded)
    next_step: Vec | None = None


class Ik(msgspec.Struct, frozen=True):
    t: float
    status: str  # converged | limited | infeasible | held (not solved: the robot not answering)
    iterations: int
    solve_us: float  # wall-clock time of the solve
    errors: dict[str, float]  # task name -> residual norm (m or rad)


class Timing(msgspec.Struct, frozen=True, omit_defaults=True):
    t: float
    cycle: int
    compute_us: float  # wall-clock time of the cycle's computation
    period_us: float | None = None  # daemon: measured period
    lateness_us: float | None = None  # daemon: start of the cycle after its deadline
    overruns: int | None = None  # daemon: cycles that ran past the next deadline, so far
    # daemon: commands, read, step, write, publish (the whole cycle)
    phase_us: dict[str, float] | None = None
    can_us: float | None = None  # daemon: of those, the time inside python-can's send and recv


class Command(msgspec.Struct, frozen=True):
    t: float
    vx: float  # m/s
    vy: float  # m/s
    yaw_rate: float  # rad/s
    d_z: float  # commanded COM height (m)
    mode: str  # walk | stand


class Event(msgspec.Struct, frozen=True, omit_defaults=True):
    t: float
    level: str  # info | warning | error
    kind: str  # e.g. start, command, ik_status, end
    message: str
    code: str | None = None  # a fault's code (drivers/faults.py FaultCode), for kind "fault"


class CanBus(msgspec.Struct, frozen=True):
    """One CAN bus's running totals (whole-body runs and the daemon), once per cycle."""

    t: float
    bus: str
    sent: int  # frames transmitted
    received: int  # frames received (replies, IMU, anything else)
    missing: int  # replies not in by their deadline
    late: int  # replies that came after their deadline
    duplicated: int  # second replies to one command
    malformed: int  # wrong DLC, unknown id, id nibble / state / range that does not fit
    adjusted: int  # commands whose torque field was moved off a special frame
    tx_errors: int
    load: float  # worst-case bus load of the layout at the control rate (fraction)
    faults: list[str]  # latched faults of this bus
    backlog_cut: int = 0  # receives that stopped at their frame cap, a backlog left queued


class Sim(msgspec.Struct, frozen=True, omit_defaults=True):
    """Ground truth of the whole-body simulation, once per cycle."""

    t: float
    base_pos: Vec  # pelvis position (m)
    base_quat_xyzw: Vec
    com: Vec  # the robot's COM (m)
    contact: list[bool]  # (left, right) sole touches the ground
    contact_points: list[int]  # (left, right) contact points (4: flat on the ground)
    # [x, y, z, yaw] of the sole frames: where they really are, slip included (None in
    # recordings made before they were recorded)
    left_sole: Vec | None = None
    right_sole: Vec | None = None
    # the (left, right) soles' normal force (N) and the robot's centre of pressure [x, y]
    # (m; None in the air), from PyBullet's contact points: where the ground really pushes,
    # beside the ZMP the controller commanded (None in recordings made before)
    sole_force_n: Vec | None = None
    cop: Vec | None = None


class CommandReply(msgspec.Struct, frozen=True):
    """The daemon's answer to a command that asked for one (``minihumanoid cmd``: a request
    id in the put's attachment): accepted, or rejected with the reason."""

    t: float
    key: str  # velocity | height | mode | what was sent
    request: str  # the request id the command carried
    accepted: bool
    reason: str  # why it was rejected ("" when accepted)


class Servos(msgspec.Struct, frozen=True):
    """Each servo's own report, as its last reply said (the daemon, 10 times a second): the
    state by name (enabled, disabled, or the error: over_voltage, ...) and the MOSFET
    temperature, lists in ``name`` order (the buses' order)."""

    t: float
    name: list[str]  # the joints
    state: list[str]  # "unknown": no reply yet
    t_mos_c: list[float]


class Publisher(msgspec.Struct, frozen=True):
    """The daemon's telemetry hand-off, running totals (every drop is counted here)."""

    t: float
    offered: int  # messages the loop handed to the queue
    published: int  # messages put on Zenoh
    dropped: int  # messages dropped because the queue was full
    queue_depth: int
    failed: int = 0  # messages not built or not encodable (a bug; logged): never put


TOPICS: dict[str, type[msgspec.Struct]] = {
    "com": Com,
    "joints": Joints,
    "feet": Feet,
    "ik": Ik,
    "timing": Timing,
    "command": Command,
    "events": Event,
    "can": CanBus,
    "sim": Sim,
    "publisher": Publisher,
    "command_reply": CommandReply,
    "servos": Servos,
}
# each struct's topic (the publishers' lookup)
TOPIC_OF: dict[type[msgspec.Struct], str] = {struct: name for name, struct in TOPICS.items()}


# the names in every key and topic, ``<prefix>/<robot>/telemetry/<topic>``: the project's
# prefix, then which robot (a fleet names each; one robot on its own is just "robot", so
# its keys read minihumanoid/robot/..., not the prefix twice)
KEY_PREFIX = "minihumanoid"
DEFAULT_ROBOT_NAME = "robot"

# the recordings' 3D scene (runtime/telemetry/scene.py): every 5th cycle at 250 Hz in a
# simulation; 10 Hz in the recorder process, which shares the robot's computer with the
# loop (at 50 Hz its ~5 % of a core more was enough, beside a CPU-bound process on 2
# cores, to starve the daemon's helper threads: docs/telemetry.md)
DEFAULT_SCENE_RATE_HZ = 50.0
RECORDER_SCENE_RATE_HZ = 10.0

WHOLE_BODY_TOPICS = ("can", "sim")  # recorded only by whole-body (CAN) runs
DAEMON_TOPICS = ("publisher", "command_reply", "servos")  # published only by the daemon


MAX_MESSAGE_BYTES = 1 << 20  # the largest telemetry message is a few KiB


class TelemetryRejected(ValueError):
    """A sample that is not a telemetry message of its topic (the reason is the message)."""


class TelemetryDecoder:
    """Each topic's own schema: a sample is taken only as what its key says it is (the
    recorder and the bridge alike: what a publisher sends is checked before it is used)."""

    def __init__(self) -> None:
        self._decoders = {topic: msgspec.json.Decoder(struct) for topic, struct in TOPICS.items()}

    def decode(self, topic: str, payload: bytes) -> msgspec.Struct:
        """The struct of ``topic`` that ``payload`` holds; raises TelemetryRejected."""
        decoder = self._decoders.get(topic)
        if decoder is None:
            raise TelemetryRejected("not a telemetry topic")
        if len(payload) > MAX_MESSAGE_BYTES:
            raise TelemetryRejected(f"over {MAX_MESSAGE_BYTES} bytes")
        try:
            return decoder.decode(payload)
        except (msgspec.DecodeError, RecursionError):  # not JSON, or not this topic's schema
            raise TelemetryRejected("does not match its schema") from None


# the keys of the topics' maps, listed in their schemas (Foxglove's JSON Schema reader
# takes an object's fields from its "properties" only): the walking IK's tasks and the
# daemon's phases (tests/test_recording.py holds both to where they are defined); other
# keys are still valid, as "additionalProperties"
MAP_KEYS: dict[tuple[str, str], tuple[str, ...]] = {
    ("ik", "errors"): ("left_sole", "right_sole", "torso", "arms", "com", "knees"),
    ("timing", "phase_us"): ("commands", "read", "step", "write", "publish"),
}


def schema_of(topic: str) -> dict:
    """JSON Schema of a topic's struct in the subset Foxglove reads (its ``parseJsonSchema``:
    an object's fields from "properties", each of one "type"): inlined (no ``$ref``), an
    optional field as its one type (None is never sent, see above), a map with its known
    keys as properties."""
    schema = msgspec.json.schema(TOPICS[topic])
    definitions = schema.pop("$defs", {})
    if "$ref" in schema:
        name = schema.pop("$ref").rsplit("/", 1)[-1]
        schema = {**definitions[name], **schema}
    properties = {}
    for field, spec in schema["properties"].items():
        alternatives = [a for a in spec.get("anyOf", ()) if a.get("type") != "null"]
        if len(alternatives) == 1:  # X | None with default None: X, or absent
            spec = alternatives[0]
        if spec.get("type") == "object" and "properties" not in spec:  # a map
            keys = MAP_KEYS.get((topic, field), ())
            spec = {**spec, "properties": {key: spec["additionalProperties"] for key in keys}}
        properties[field] = spec
    return {**schema, "properties": properties}


def channel_topic(robot: str, topic: str) -> str:
    """MCAP channel topic of a telemetry topic."""
    return f"/minihumanoid/{robot}/telemetry/{topic}"
