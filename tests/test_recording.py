"""The recording: MCAP structure, an independent reader (Foxglove's @mcap/core), determinism."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec

from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.runtime.telemetry.types import DAEMON_TOPICS, TOPICS, WHOLE_BODY_TOPICS, schema_of
from minihumanoid.sim import SIM_EPOCH_NS
from tests.helpers import mcap_js_check

SCENE_SCHEMAS = {
    "tf": "foxglove.FrameTransforms",
    "joint_states": "foxglove.JointStates",
    "markers": "foxglove.SceneUpdate",
    "log": "foxglove.Log",
}

ROOT = Path(__file__).resolve().parents[1]


def test_channels_schemas_times_metadata_and_urdf(run_recorded, robot: RobotModel) -> None:
    rec, summary, _ = run_recorded("fig6")
    assert set(rec.channels) == set(TOPICS) - set(WHOLE_BODY_TOPICS) - set(DAEMON_TOPICS)  # a kinematic run
    for topic, channel in rec.channels.items():
        assert channel == f"/minihumanoid/robot/telemetry/{topic}"
    # log time = controller time in ns from the simulations' epoch (2000-01-01), for every message
    for topic in ("com", "joints", "feet", "ik", "timing", "command"):
        times = [SIM_EPOCH_NS + round(m.t * 1e9) for m in rec.messages[topic]]
        assert rec.log_times_ns[topic] == times, topic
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
