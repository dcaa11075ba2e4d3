"""Helpers shared by the tests (imported as ``tests.helpers``)."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import subprocess
import sys
from pathlib import Path


def cli() -> list[str]:
    """The installed console script next to this interpreter (falls back to -m)."""
    script = Path(sys.executable).with_name("minihumanoid")
    if script.exists():
        return [str(script)]
    found = shutil.which("minihumanoid")
    return [found] if found else [sys.executable, "-m", "minihumanoid.runtime.cli"]


def run_cli(*args: str, timeout: float = 300.0, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*cli(), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
        check=False,
    )


def run_main(*args: str) -> subprocess.CompletedProcess:
    """The CLI run in this process through ``main([...])`` (a subprocess pays ~0.5-1 s of
    imports each time): its exit code, stdout and stderr, as ``run_cli`` returns them. An
    exception escaping ``main`` propagates: a traceback fails the test either way."""
    from minihumanoid.runtime.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse's own errors
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


ROOT = Path(__file__).resolve().parents[1]
NPM_PACKAGES = ("@mcap/core@2", "fzstd@0", "ajv@8", "protobufjs@7")


def mcap_js_check(path: Path):  # -> dict, or pytest.skip
    """Foxglove's indexed reader (@mcap/core) on ``path``, through tests/js/mcap_check.cjs:
    its JSON report. Skips when node or the npm packages ``make test`` installs are absent."""
    import json

    import pytest

    if shutil.which("node") is None:
        pytest.skip("node is needed for the independent MCAP reader (@mcap/core)")
    folder = Path(os.environ.get("MINIHUMANOID_NODE_MODULES", ROOT / ".venv" / "npm" / "node_modules"))
    if not all((folder / name).is_dir() for name in ("@mcap/core", "fzstd", "ajv", "protobufjs")):
        pytest.skip(
            f"@mcap/core, fzstd, ajv and protobufjs are not all installed "
            f"(make test installs {' '.join(NPM_PACKAGES)})"
        )
    proc = subprocess.run(
        ["node", str(ROOT / "tests" / "js" / "mcap_check.cjs"), str(path), str(folder)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def read_scene(path: Path, robot: str = "robot") -> dict[str, list]:
    """Every 3D scene message of ``path`` (runtime/telemetry/scene.py), decoded by the
    official protobuf decoder: name -> [(log time ns, message)], and the robot
    description's text under ``robot_description``."""
    import json

    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from minihumanoid.runtime.telemetry.scene import scene_topic

    TOPIC = {name: scene_topic(robot, name) for name in ("tf", "joint_states", "markers", "log")}

    out: dict[str, list] = {name: [] for name in TOPIC}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        names = {topic: name for name, topic in TOPIC.items()}
        for _schema, channel, message, decoded in reader.iter_decoded_messages(topics=list(TOPIC.values())):
            out[names[channel.topic]].append((message.log_time, decoded))
        f.seek(0)
        for _schema, _channel, message in make_reader(f).iter_messages(topics=["/robot_description"]):
            out.setdefault("robot_description", []).append(json.loads(message.data)["data"])
    return out


def world_poses(transforms):  # noqa: ANN001, ANN201
    """Each child frame's pose in ``world`` (pinocchio SE3), composed down the parent ->
    child chain of a ``foxglove.FrameTransforms``."""
    import numpy as np
    import pinocchio as pin

    edges = {}
    for tf in transforms:
        rotation = pin.Quaternion(tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z).matrix()
        translation = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        edges[tf.child_frame_id] = (tf.parent_frame_id, pin.SE3(rotation, translation))
    poses = {"world": pin.SE3.Identity()}

    def pose(frame: str):  # noqa: ANN202
        if frame not in poses:
            parent, placement = edges[frame]
            poses[frame] = pose(parent) * placement
        return poses[frame]

    for child in edges:
        pose(child)
    return poses
