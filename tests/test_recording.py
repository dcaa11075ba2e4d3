"""The recording: MCAP structure, an independent reader (Foxglove's @mcap/core), determinism."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader

from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.runtime.telemetry.types import (
    DAEMON_TOPICS,
    MAP_KEYS,
    TOPICS,
    WHOLE_BODY_TOPICS,
    schema_of,
)
from minihumanoid.sim import SIM_EPOCH_NS
from tests.foxglove_json_schema import FoxgloveRejects, foxglove_datatypes
from tests.helpers import mcap_js_check

SCENE_SCHEMAS = {
    "tf": "foxglove.FrameTransforms",
    "joint_states": "foxglove.JointStates",
    "markers": "foxglove.SceneUpdate",
    "log": "foxglove.Log",
}

ROOT = Path(__file__).resolve().parents[1]


def test_channels_schemas_times_metadata_and_urdf(run_recorded, robot: RobotModel) -> None:
    rec, summary, path = run_recorded("fig6")
    assert set(rec.channels) == set(TOPICS) - set(WHOLE_BODY_TOPICS) - set(DAEMON_TOPICS)  # a kinematic run
    for topic, channel in rec.channels.items():
        assert channel == f"/minihumanoid/robot/telemetry/{topic}"
    # log time = controller time in ns from the simulations' epoch (2000-01-01), for every
    # message of every topic, the events at the start included (a viewer's timeline starts
    # at the earliest: one at 0 makes it 30 years long)
    for topic, messages in rec.messages.items():
        times = [SIM_EPOCH_NS + round(m.t * 1e9) for m in messages]
        assert rec.log_times_ns[topic] == times, topic
    with path.open("rb") as f:
        reader = make_reader(f)
        assert min(m.log_time for _, _, m in reader.iter_messages()) == SIM_EPOCH_NS  # the scene's too
        attachments = list(reader.iter_attachments())
    assert [(a.name, a.log_time) for a in attachments] == [("minihumanoid.urdf", SIM_EPOCH_NS)]
    assert len(rec.messages["com"]) == summary.cycles
    scenario = rec.scenario()
    assert scenario["name"] == "fig6" and scenario["K"] == [300.0, 300.0, 300.0]
    assert rec.config()["coupling"] == "vlf"
    assert rec.attachments["minihumanoid.urdf"].decode() == robot.urdf_text
    kinds = [e.kind for e in rec.messages["events"]]
    assert kinds[0] == "start" and kinds[-1] == "end" and kinds.count("command") == 4


def test_every_topic_has_a_json_schema_that_matches_its_struct() -> None:
    for topic, struct in TOPICS.items():
        schema = schema_of(topic)
        assert schema["type"] == "object" and "$ref" not in json.dumps(schema)
        fields = set(struct.__struct_fields__)
        assert set(schema["properties"]) == fields, topic
        assert set(schema["required"]) <= fields


def test_foxglove_reads_every_field_of_every_topic() -> None:
    """Each schema in the subset Foxglove's JSON Schema reader takes (tests/foxglove_json_schema.py):
    a field of one type, a map with its keys; null is never sent (it would not validate)."""
    for topic, struct in TOPICS.items():
        datatypes = foxglove_datatypes(schema_of(topic), topic)
        assert set(datatypes[topic]) == set(struct.__struct_fields__), topic
    assert set(datatypes_of("ik")["ik.errors"]) == set(MAP_KEYS["ik", "errors"])
    # an optional field left at None is left out, not sent as null: every struct with one omits it
    assert b"null" not in msgspec.json.encode(TOPICS["feet"](0.0, "double", [], [], [], []))
    for topic, struct in TOPICS.items():
        if None in struct.__struct_defaults__:
            assert struct.__struct_config__.omit_defaults, topic
    # msgspec's own schema (what the recordings carried before): anyOf [X, null] for X | None
    raw = msgspec.json.schema(TOPICS["feet"])["$defs"]["Feet"]
    with pytest.raises(FoxgloveRejects, match="unsupported type None for next_step"):
        foxglove_datatypes(raw, "feet")


def datatypes_of(topic: str) -> dict[str, dict]:
    return foxglove_datatypes(schema_of(topic), topic)


def test_the_maps_known_keys_are_those_the_ik_and_the_daemon_write(robot: RobotModel) -> None:
    from minihumanoid.controllers.whole_body_ik import WholeBodyIk, loop_ik_options
    from minihumanoid.runtime.daemon import DAEMON_PHASES

    ik = WholeBodyIk(robot, loop_ik_options(0.004), walking=True)
    assert MAP_KEYS["ik", "errors"] == tuple(ik.data.task_errors())
    assert MAP_KEYS["timing", "phase_us"] == DAEMON_PHASES


def test_foxglove_indexed_reader_opens_the_recording(run_recorded) -> None:
    rec, summary, path = run_recorded("fig6")
    report = mcap_js_check(path)
    total = summary.messages  # the telemetry and the 3D scene derived from it
    assert total > sum(len(v) for v in rec.messages.values())
    assert report["messages"] == total and report["statisticsMessageCount"] == str(total)
    assert report["compression"] == ["zstd"] and report["chunks"] > 1
    assert report["firstError"] is None
    for topic, channel in rec.channels.items():
        entry = report["channels"][channel]
        assert entry["messageEncoding"] == "json" and entry["schemaEncoding"] == "jsonschema"
        assert entry["count"] == len(rec.messages[topic]) and entry["invalid"] == 0
    # the scene: Foxglove's schemas, each message decoded and verified by protobufjs
    for name, schema in SCENE_SCHEMAS.items():
        entry = report["channels"][f"/minihumanoid/robot/scene/{name}"]
        assert (entry["messageEncoding"], entry["schemaEncoding"]) == ("protobuf", "protobuf")
        assert entry["schemaName"] == schema and entry["count"] > 0 and entry["invalid"] == 0, entry
    description = report["channels"]["/robot_description"]
    assert description["count"] == 1 and description["invalid"] == 0
    assert set(report["metadata"]) == {"scenario", "config"}
    assert report["attachments"][0]["name"] == "minihumanoid.urdf"


# wall-clock fields: the only telemetry that may differ between two runs
_WALL_CLOCK = {"ik": ("solve_us",), "timing": ("compute_us",)}


def _values(rec, topic: str) -> list[bytes]:  # noqa: ANN001
    skip = _WALL_CLOCK.get(topic)
    if not skip:
        return rec.raw[topic]
    encoder = msgspec.json.Encoder()
    out = []
    for message in rec.messages[topic]:
        data = msgspec.structs.asdict(message)
        for name in skip:
            data.pop(name)
        out.append(encoder.encode(data))
    return out


def test_the_same_scenario_twice_gives_identical_telemetry(run_recorded, tmp_path: Path) -> None:
    """In this process and in another one (the CLI): byte for byte, wall-clock fields aside."""
    from minihumanoid.runtime.telemetry.recording import read_recording
    from tests.helpers import run_cli

    first, _, _ = run_recorded("fig6")
    second_path = tmp_path / "again.mcap"
    proc = run_cli("sim", "fig6", "--out", str(second_path))
    assert proc.returncode == 0, proc.stderr
    second = read_recording(second_path)
    for topic in set(TOPICS) - set(WHOLE_BODY_TOPICS) - set(DAEMON_TOPICS):
        assert _values(first, topic) == _values(second, topic), topic


def test_a_sim_sample_recorded_before_the_true_soles_still_decodes() -> None:
    """Whole-body recordings made before ``sim`` carried the true sole poses stay readable."""
    import msgspec

    from minihumanoid.runtime.telemetry.types import TOPICS

    old = b'{"t":0.0,"base_pos":[0,0,0.28],"base_quat_xyzw":[0,0,0,1],"com":[0,0,0.26],'
    old += b'"contact":[true,true],"contact_points":[4,4]}'
    sample = msgspec.json.Decoder(TOPICS["sim"]).decode(old)
    assert sample.left_sole is None and sample.right_sole is None and sample.contact_points == [4, 4]


def test_a_non_finite_number_comes_back_as_nan_and_a_wrong_type_still_fails(tmp_path) -> None:
    """JSON has no NaN: msgspec writes NaN and inf as null, which a float field does not take
    back (a faulted cycle's joints.q_ref); the reader makes such a null NaN, nothing else."""
    import math

    from minihumanoid.runtime.telemetry.mcap_recorder import McapRecorder
    from minihumanoid.runtime.telemetry.recording import decode_non_finite, read_recording
    from minihumanoid.runtime.telemetry.types import Feet, Ik, Joints

    nan, inf = float("nan"), float("inf")
    path = tmp_path / "fault.mcap"
    with McapRecorder(path, "robot") as recorder:
        recorder.write(
            Ik(t=0.0, status="failed", iterations=3, solve_us=nan, errors={"com": nan, "knees": 0.5}), 1
        )
        recorder.write(
            Joints(t=0.0, name=["a", "b"], q_ref=[nan, 1.0], q=[0.1, 0.2], dq=[0.0, inf], tau=[0.0, 0.0]), 1
        )
        zeros = [0.0] * 6
        recorder.write(
            Feet(t=0.0, support="double", left_ref=zeros, left=zeros, right_ref=zeros, right=zeros), 1
        )
    rec = read_recording(path)
    ik, joints, feet = rec.messages["ik"][0], rec.messages["joints"][0], rec.messages["feet"][0]
    assert math.isnan(ik.solve_us) and math.isnan(ik.errors["com"]) and ik.errors["knees"] == 0.5
    assert math.isnan(joints.q_ref[0]) and joints.q_ref[1] == 1.0 and math.isnan(joints.dq[1])
    assert joints.base is None and feet.next_step is None  # an absent optional stays absent
    with pytest.raises(msgspec.ValidationError):  # not a non-finite number: still refused
        decode_non_finite(Ik, b'{"t":0.0,"status":"x","iterations":1,"solve_us":"fast","errors":{}}')
    with pytest.raises(msgspec.ValidationError):
        decode_non_finite(Ik, b'{"t":null,"status":null,"iterations":1,"solve_us":1.0,"errors":{}}')
