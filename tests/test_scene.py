"""The recording's 3D scene (runtime/telemetry/scene.py), read back with the mcap reader and
the official protobuf decoder: each link where Pinocchio's forward kinematics puts it, the
markers and joint states what the telemetry says, every event in the log."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pinocchio as pin
import pytest

from minihumanoid.controllers.robot_model import RobotModel, default_robot_model
from minihumanoid.runtime.telemetry.scene import Scene
from tests.helpers import read_scene, world_poses


@pytest.fixture(scope="module")
def fig6_scene(run_recorded):  # noqa: ANN001, ANN201
    rec, summary, path = run_recorded("fig6")
    return rec, summary, read_scene(path)


def test_every_link_is_where_pinocchio_puts_the_recorded_joints(fig6_scene, robot: RobotModel) -> None:
    rec, summary, scene = fig6_scene
    joints = {t: m for t, m in zip(rec.log_times_ns["joints"], rec.messages["joints"], strict=True)}
    tfs = scene["tf"]
    # 50 Hz of a 250 Hz run: every 5th cycle, from the first
    assert len(tfs) == (summary.cycles + 4) // 5, (len(tfs), summary.cycles)
    model, data = robot.pin_model, robot.pin_model.createData()
    links = [f.name for f in model.frames if f.type == pin.BODY]
    assert len(links) == 23 and "left_sole" in links
    worst, moved = 0.0, 0.0
    for t, message in tfs:
        recorded = joints[t]
        q = np.concatenate([recorded.base, recorded.q])
        pin.framesForwardKinematics(model, data, q)
        poses = world_poses(message.transforms)
        assert set(poses) == {"world", *links}
        for name in links:
            expected = data.oMf[model.getFrameId(name, pin.BODY)]
            error = (poses[name].inverse() * expected).homogeneous - np.eye(4)
            worst = max(worst, float(np.abs(error).max()))
            assert message.transforms[0].timestamp.ToNanoseconds() == t
        apart = poses["left_sole"].translation - poses["right_sole"].translation
        moved = max(moved, float(np.linalg.norm(apart)))
    assert worst < 1e-9, worst
    assert moved > robot.nominal_stance_width_m  # the soles did move apart (a walk, not a still pose)
    # the base pose is the estimate's: the pelvis walks forward with the recorded COM
    x = [world_poses(m.transforms)["pelvis"].translation[0] for _, m in tfs]
    assert x[-1] - x[0] > 0.5, x[-1] - x[0]


def test_markers_and_joint_states_are_the_recorded_telemetry(fig6_scene, robot: RobotModel) -> None:
    rec, _, scene = fig6_scene
    by_time = {
        name: dict(zip(rec.log_times_ns[name], rec.messages[name], strict=True)) for name in ("com", "joints")
    }
    for t, states in scene["joint_states"]:
        recorded = by_time["joints"][t]
        assert [j.name for j in states.joints] == list(robot.joint_names)
        assert [j.position for j in states.joints] == recorded.q
        assert [j.velocity for j in states.joints] == recorded.dq
    planned = 0
    for t, update in scene["markers"]:
        com = by_time["com"][t]
        entities = {e.id: e for e in update.entities}
        assert {"model_com", "robot_com", "zmp", "support_polygon", "sole_references"} <= set(entities)
        centre = {k: entities[k].spheres[0].pose.position for k in ("model_com", "robot_com", "zmp")}
        assert [centre["model_com"].x, centre["model_com"].y, centre["model_com"].z] == com.ref
        assert [centre["robot_com"].x, centre["robot_com"].y, centre["robot_com"].z] == com.actual
        for key, at in (("model_com", com.ref), ("robot_com", com.actual)):  # down to the ground
            top, foot = entities[key].lines[0].points
            assert [top.x, top.y, top.z, foot.x, foot.y, foot.z] == [at[0], at[1], at[2], at[0], at[1], 0.0]
        assert [centre["zmp"].x, centre["zmp"].y, centre["zmp"].z] == [*com.zmp_ref[:2], 0.0]
        polygon = entities["support_polygon"].lines[0].points
        assert len(polygon) >= 4 and all(e.frame_id == "world" for e in update.entities)
        planned += len(entities["planned_footstep"].lines)
    assert planned > 0.3 * len(scene["markers"])  # a footstep planned in every single support


def test_the_planned_footstep_is_where_the_swing_sole_lands(run_recorded) -> None:
    rec, _, _ = run_recorded("fig6")
    feet = rec.messages["feet"]
    checked = 0
    for before, after in zip(feet, feet[1:], strict=False):
        if before.next_step is not None and after.next_step is None:  # the swing sole has landed
            swing = after.left_ref if before.support == "right" else after.right_ref
            assert np.allclose([swing[0], swing[1], swing[5]], before.next_step, atol=1e-12)
            checked += 1
    assert checked >= 10, checked


def test_every_event_is_logged_and_the_robot_description_is_the_urdf(fig6_scene, robot: RobotModel) -> None:
    rec, _, scene = fig6_scene
    events = rec.messages["events"]
    logs = scene["log"]
    assert [m.message for _, m in logs] == [e.message for e in events]
    assert [m.name for _, m in logs] == [f"robot/{e.kind}" for e in events]
    levels = {"info": 2, "warning": 3, "error": 4}  # foxglove.LogLevel
    assert [m.level for _, m in logs] == [levels[e.level] for e in events]
    assert [t for t, _ in logs] == rec.log_times_ns["events"]
    assert scene["robot_description"] == [robot.urdf_text]


def test_a_scene_rate_that_is_not_positive_is_refused(robot: RobotModel) -> None:
    with pytest.raises(ValueError, match="rate_hz must be > 0"):
        Scene(robot, "robot", rate_hz=0.0)


def test_the_foxglove_layout_names_what_the_recordings_hold(run_recorded, robot: RobotModel) -> None:
    """docs/foxglove-layout.json: every topic it shows is a channel of a recording, every
    plotted field a field of its topic, the knees the knees."""
    import json
    import re

    from mcap.reader import make_reader

    from minihumanoid.runtime.telemetry.types import TOPICS

    _, _, path = run_recorded("fig6")
    with path.open("rb") as f:
        channels = {c.topic for c in make_reader(f).get_summary().channels.values()}
    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    three_d = panels["3D!robot"]
    # the robot drawn from the /robot_description topic: the topic entry every Foxglove has
    # (a custom URDF layer's "topic" source is newer than 1.48, and beside the entry it
    # draws the robot twice)
    assert three_d["topics"]["/robot_description"]["visible"] is True
    assert all(layer["layerId"] != "foxglove.Urdf" for layer in three_d["layers"].values())
    assert set(three_d["topics"]) <= channels
    assert panels["RosOut!log"]["topicToRender"] in channels
    plots = [panel for name, panel in panels.items() if name.startswith("Plot!")]
    plotted = [p["value"] for panel in plots for p in panel["paths"]]
    assert plotted
    for value in plotted:
        topic, field, index = re.fullmatch(r"(/[\w/]+)\.(\w+)(?:\[(\d+)\])?", value).groups()
        assert topic in channels, value
        assert field in TOPICS[topic.rsplit("/", 1)[-1]].__struct_fields__, value
        if topic.endswith("/joints"):
            assert robot.joint_names[int(index)] in ("left_knee", "right_knee"), value
    # every panel of the configuration is placed in the layout, and only those
    placed = re.findall(r'"(\w+![\w]+)"', json.dumps(layout["layout"]))
    assert sorted(placed) == sorted(panels)


def test_what_the_scene_cannot_draw_is_counted_and_the_telemetry_kept(run_recorded, tmp_path: Path) -> None:
    """A hostile publisher's messages decode as their topics but are no robot of ours: the
    recorder keeps them, the scene skips them (counted by type), and draws the next good cycle."""
    import contextlib

    from hypothesis import given, settings
    from hypothesis import strategies as st

    from minihumanoid.runtime.telemetry.mcap_recorder import McapRecorder
    from minihumanoid.runtime.telemetry.recording import read_recording
    from minihumanoid.runtime.telemetry.scene import SceneError
    from minihumanoid.runtime.telemetry.types import Com, Feet, Joints, Sim

    rec, _, _ = run_recorded("fig6")
    good = [rec.messages[topic][0] for topic in ("com", "joints", "feet")]
    later = [rec.messages[topic][100] for topic in ("com", "joints", "feet")]
    robot = default_robot_model()
    floats = st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=9)
    names = st.one_of(st.just(list(robot.joint_names)), st.lists(st.text(max_size=5), max_size=20))
    hostile = st.one_of(
        st.builds(
            Joints, t=st.just(0.0), name=names, q_ref=floats, q=floats, dq=floats, tau=floats, base=floats
        ),
        st.builds(
            Com,
            **{f: floats for f in ("desired", "desired_vel", "desired_zmp", "ref", "ref_vel")},
            **{f: floats for f in ("actual", "actual_vel", "zmp_cmd", "zmp_ref", "vlf_force")},
            t=st.just(0.0),
            fz_cmd=st.floats(),
            fz_ref=st.floats(),
            coupling=st.text(max_size=5),
        ),
        st.builds(
            Feet,
            t=st.just(0.0),
            support=st.text(max_size=8),
            left_ref=floats,
            left=floats,
            right_ref=floats,
            right=floats,
            next_step=st.one_of(st.none(), floats),
        ),
        st.builds(
            Sim,
            t=st.just(0.0),
            base_pos=floats,
            base_quat_xyzw=floats,
            com=floats,
            contact=st.lists(st.booleans(), max_size=3),
            contact_points=st.lists(st.integers(0, 9), max_size=3),
        ),
    )

    @settings(max_examples=300, deadline=None)
    @given(st.lists(hostile, min_size=1, max_size=4), st.integers(-(2**70), 2**70))
    def never_more_than_a_scene_error(messages, log_time_ns) -> None:  # noqa: ANN001
        scene = Scene(robot, "robot")
        for message in [*messages, *good]:
            with contextlib.suppress(SceneError):
                scene.observe(message, log_time_ns)
        # whatever came before, a later good cycle is drawn whole
        assert len([m for g in later for m in scene.observe(g, 10**9)]) == 3

    never_more_than_a_scene_error()

    path = tmp_path / "hostile.mcap"
    with McapRecorder(path, "robot", scene=Scene(robot, "robot")) as recorder:
        other = msgspec.structs.replace(good[1], name=["a", "b"], q=[0.0, 1.0])
        recorder.write(good[0], 1000)
        recorder.write(other, 1000)  # not this robot's joints: kept, not drawn
        recorder.write(good[2], 1000)  # no drawable joints of this cycle: no scene
        for message in good:
            recorder.write(message, 2000)
        assert recorder.scene_rejected == {"Joints": 1}
    kept = read_recording(path)
    assert kept.messages["joints"][0].name == ["a", "b"] and len(kept.messages["joints"]) == 2
    assert len(read_scene(path)["tf"]) == 1
