"""Snapshots of a recorded walk, like the paper's Fig. 5 and Fig. 9: the robot at chosen
times, drawn by PyBullet's headless renderer (TinyRenderer: no display, no GPU), side by
side in one PNG (``minihumanoid plot RUN.mcap --out DIR --snapshots T1,T2,...``).

The pose at a time is the recording's own: the joints as measured, the pelvis where the
whole-body simulation had it (``sim``: PyBullet's ground truth) or, in a kinematic or a
daemon recording, where the estimate put it (``joints.base``). The robot is the recording's
URDF attachment, so the picture is of the robot that walked.
"""

from __future__ import annotations

import bisect
import tempfile
from pathlib import Path

import numpy as np

from minihumanoid.runtime.telemetry.recording import Recording

SNAPSHOT_PX = (360, 480)  # width, height of each picture
CAMERA_DISTANCE_M = 1.15
CAMERA_YAW_DEG = 50.0  # seen from the front left, as the paper's snapshots
CAMERA_PITCH_DEG = -12.0


def parse_times(text: str) -> list[float]:
    """``T1,T2,...`` (seconds, finite, >= 0, at most 12); ValueError naming what is wrong."""
    import math

    parts = [p.strip() for p in text.split(",")]
    if not 1 <= len(parts) <= 12:
        raise ValueError(f"--snapshots: 1 to 12 times, got {len(parts)}")
    times = []
    for part in parts:
        try:
            t = float(part)
        except ValueError:
            raise ValueError(f"--snapshots: {part[:40]!r} is not a time in seconds") from None
        if not math.isfinite(t) or t < 0:
            raise ValueError(f"--snapshots: {part[:40]!r} must be a finite time >= 0 s")
        times.append(t)
    return times


def pose_at(rec: Recording, t_s: float) -> tuple[np.ndarray, float]:
    """The recorded configuration (Pinocchio layout: pelvis position, quaternion x y z w,
    joints) nearest ``t_s``, and the time it was recorded; ValueError beyond the recording."""
    joints = rec.messages["joints"]
    times = [m.t for m in joints]
    if not times[0] - 0.5 <= t_s <= times[-1] + 0.5:
        raise ValueError(f"--snapshots: {t_s:g} s is outside the recording ({times[0]:g} to {times[-1]:g} s)")
    i = min(bisect.bisect_left(times, t_s), len(times) - 1)
    if i > 0 and t_s - times[i - 1] < times[i] - t_s:
        i -= 1
    sample = joints[i]
    truth = rec.messages.get("sim")
    if truth:  # PyBullet's own pelvis, the one that really walked
        k = min(bisect.bisect_left([s.t for s in truth], sample.t), len(truth) - 1)
        base = [*truth[k].base_pos, *truth[k].base_quat_xyzw]
    elif sample.base is not None:
        base = sample.base
    else:
        raise ValueError("--snapshots: this recording has no base pose (made before it was recorded)")
    return np.array([*base, *sample.q], dtype=float), sample.t


def render(rec: Recording, times_s: list[float], out_png: Path) -> Path:
    """The filmstrip of ``rec`` at ``times_s``, written to ``out_png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from minihumanoid import native

    with native.silenced(2):  # PyBullet's banner, printed on stderr as it is imported
        import pybullet as pb
        import pybullet_data

        from minihumanoid.sim.pybullet_robot import PyBulletRobot

    poses = [pose_at(rec, t) for t in times_s]
    names = rec.messages["joints"][0].name
    urdf = rec.attachments.get("minihumanoid.urdf")
    if urdf is None:
        raise ValueError("--snapshots: the recording carries no URDF attachment")
    width, height = SNAPSHOT_PX
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "robot.urdf"
        path.write_bytes(urdf)
        robot = PyBulletRobot(str(path), names, poses[0][0], [0.0] * len(names))
    try:
        c = robot.client
        pb.loadURDF(str(Path(pybullet_data.getDataPath()) / "plane.urdf"), physicsClientId=c)  # the checkers
        projection = pb.computeProjectionMatrixFOV(40.0, width / height, 0.05, 10.0, physicsClientId=c)
        images = []
        for q, _ in poses:
            robot.reset(q)
            target = [float(q[0]), float(q[1]), 0.28]  # the robot's middle (it stands 0.58 m)
            view = pb.computeViewMatrixFromYawPitchRoll(
                target, CAMERA_DISTANCE_M, CAMERA_YAW_DEG, CAMERA_PITCH_DEG, 0.0, 2, physicsClientId=c
            )
            _, _, rgba, _, _ = pb.getCameraImage(
                width, height, view, projection, renderer=pb.ER_TINY_RENDERER, physicsClientId=c
            )
            images.append(np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3])
    finally:
        robot.close()
    heights = {m.t: m.d_z for m in rec.messages.get("command", [])}
    fig, axes = plt.subplots(1, len(images), figsize=(2.2 * len(images), 3.2), squeeze=False)
    for ax, image, (_, t) in zip(axes[0], images, poses, strict=True):
        ax.imshow(image)
        ax.set_axis_off()
        d_z = heights.get(t)
        ax.set_title(f"t = {t:.1f} s" + ("" if d_z is None else f"\nd_z = {d_z:.2f} m"), fontsize=9)
    fig.suptitle(rec.scenario().get("name", "run") if "scenario" in rec.metadata else "daemon", fontsize=10)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
