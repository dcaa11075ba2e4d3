"""``plot --snapshots``: the robot at chosen times, drawn by PyBullet's headless renderer
from the recording's own URDF and poses (the paper's Fig. 5 / Fig. 9 kind of picture)."""

from __future__ import annotations

import numpy as np
import pytest

from minihumanoid.runtime.snapshots import SNAPSHOT_PX, parse_times, pose_at
from tests.helpers import run_main


def _robot_mask(panel: np.ndarray) -> np.ndarray:
    """Pixels of the robot's grey (the ground is white and blue, the soles near black)."""
    r, g, b = panel[..., 0], panel[..., 1], panel[..., 2]
    return (abs(r - g) < 0.03) & (abs(g - b) < 0.03) & (r > 0.3) & (r < 0.55)


def _robot_pixels(panel: np.ndarray) -> int:
    return int(_robot_mask(panel).sum())


def _head_row(panel: np.ndarray) -> int:
    """The highest image row with the robot in it (the camera's height is fixed)."""
    return int(np.flatnonzero(_robot_mask(panel).sum(axis=1) > 3)[0])


def test_the_filmstrip_shows_the_robot_at_each_time(run_recorded, tmp_path) -> None:
    import matplotlib.image

    rec, _, path = run_recorded("fig6")
    proc = run_main("plot", str(path), "--out", str(tmp_path), "--snapshots", "1.0,4.3,6.1")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1].endswith("snapshots.png") and proc.stderr == ""
    image = matplotlib.image.imread(tmp_path / "snapshots.png")[..., :3]
    height, width = image.shape[:2]
    panels = [image[:, k * width // 3 : (k + 1) * width // 3] for k in range(3)]
    counts = [_robot_pixels(p) for p in panels]
    assert min(counts) > 2000, counts  # a robot in every picture, not an empty floor
    # at 4.3 s the knees are stretched at the height limit, at 6.1 s it walks crouched at
    # d_z = 0.20 m: the head stands higher in the first picture, by the ~8 cm between them
    assert _head_row(panels[2]) - _head_row(panels[1]) > 10, (_head_row(panels[1]), _head_row(panels[2]))
    # the pose drawn is the recorded one: the joints and the estimate's base at that cycle
    q, t = pose_at(rec, 4.3)
    joints = min(rec.messages["joints"], key=lambda m: abs(m.t - 4.3))
    assert t == joints.t and list(q[:7]) == joints.base and list(q[7:]) == joints.q
    assert SNAPSHOT_PX[0] > 0


def test_snapshot_times_that_are_not_are_refused_in_one_line(run_recorded, tmp_path) -> None:
    _, _, path = run_recorded("fig6")
    for times, message in (
        ("soon", "is not a time"),
        ("-1", "finite time >= 0"),
        ("nan", "finite time >= 0"),
        ("99", "outside the recording"),
        (",".join(["1"] * 13), "1 to 12 times"),
    ):
        proc = run_main("plot", str(path), "--out", str(tmp_path / "x"), "--snapshots", times)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and message in lines[0], (times, proc.stderr)
    assert not (tmp_path / "x").exists()  # refused before anything is written
    with pytest.raises(ValueError, match="is not a time"):
        parse_times("")
