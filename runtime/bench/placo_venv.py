"""placo in a virtual environment of its own, for ``bench ik``.

placo pins its own Pinocchio, which cannot load beside ours (``pin`` 4.x); so when placo
does not import here the bench makes ``<sys.prefix>/bench-placo`` once (``python -m venv``,
then ``pip install`` placo with numpy, ~30 s and ~600 MB from the package index) and runs
each case there through ``placo_ik.py`` on the same URDF, start configuration and targets,
then measures the errors here like every other library's.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from minihumanoid.runtime.bench import placo_ik

PLACO_REQUIREMENT = "placo>=0.9,<1"  # as the bench extra (pyproject.toml)


def default_venv() -> Path:
    return Path(sys.prefix) / "bench-placo"


class PlacoVenvError(RuntimeError):
    """The environment could not be made or placo does not run in it (one line)."""


def _run(command: list[str], what: str, timeout_s: float) -> str:
    try:
        proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise PlacoVenvError(f"{what}: {exc}") from None
    if proc.returncode != 0:
        last = (proc.stderr.strip() or proc.stdout.strip()).splitlines()
        raise PlacoVenvError(f"{what} failed: {last[-1] if last else f'exit {proc.returncode}'}")
    return proc.stdout


def ensure_venv(venv: Path, progress: bool = False) -> tuple[Path, str]:
    """The environment's Python and its placo version, made first if missing."""
    python = venv / "bin" / "python"
    probe = [str(python), "-c", "import importlib.metadata as m, placo; print(m.version('placo'))"]
    if python.exists():
        try:
            return python, _run(probe, f"placo in {venv}", 120).strip()
        except PlacoVenvError:
            pass  # an install that did not finish: finish it
    if progress:
        sys.stderr.write(f"\r  making {venv} for placo (once: ~30 s, ~600 MB)\n")
    if not python.exists():
        _run([sys.executable, "-m", "venv", str(venv)], f"python -m venv {venv}", 300)
    pip = [str(python), "-m", "pip", "install", "--quiet", PLACO_REQUIREMENT, "numpy"]
    _run(pip, f"pip install {PLACO_REQUIREMENT} in {venv}", 1800)
    return python, _run(probe, f"placo in {venv}", 120).strip()


def run_case(
    python: Path,
    robot,  # noqa: ANN001 (RobotModel)
    case,  # noqa: ANN001 (IkCase)
    q0: np.ndarray,
    ticks: int,
    repeat: int,
) -> tuple[list, np.ndarray, np.ndarray]:
    """``repeat`` runs of a case in the environment: (targets, tick times (repeat, ticks),
    configurations (repeat, ticks, nq))."""
    from minihumanoid.runtime.bench.competitors import hold_targets, homogeneous, placo_settings
    from minihumanoid.runtime.bench.ik_bench import yaw_rotation

    targets = [case.targets(k * case.tick_s) for k in range(ticks)]
    hold = hold_targets(robot, q0)
    settings = placo_settings()
    arm_joints = settings["arm_joints"]

    # row 0 holds the start configuration (what reset sets); then one row a tick, as run_case
    left = [homogeneous(hold.left_sole)] + [
        homogeneous((t.left_sole_m, yaw_rotation(t.left_yaw_rad))) for t in targets
    ]
    right = [homogeneous(hold.right_sole)] + [
        homogeneous((t.right_sole_m, yaw_rotation(t.right_yaw_rad))) for t in targets
    ]
    torso = [hold.torso_rotation] + [np.eye(3)] * ticks
    com = [hold.com] + [t.com_m for t in targets]
    arms = [[hold.arm_posture[j] for j in arm_joints]] + [[0.0] * len(arm_joints)] * ticks
    spec = {
        "urdf_path": str(robot.urdf_path),
        "joint_names": list(robot.joint_names),
        "tick_s": case.tick_s,
        "repeat": repeat,
        **settings,
    }
    with tempfile.TemporaryDirectory(prefix="minihumanoid-placo-") as tmp:
        request, reply = Path(tmp) / "request.npz", Path(tmp) / "reply.npz"
        np.savez(
            request,
            spec=json.dumps(spec),
            q0=np.asarray(q0, dtype=float),
            left=np.array(left),
            right=np.array(right),
            torso=np.array(torso),
            com=np.array(com),
            arms=np.array(arms, dtype=float),
        )
        _run([str(python), placo_ik.__file__, str(request), str(reply)], f"placo's {case.name} case", 1800)
        with np.load(reply) as out:
            return targets, out["times_ns"], out["configurations"]
