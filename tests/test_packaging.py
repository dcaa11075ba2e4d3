"""``pip install .`` ships a working package: the URDF, the C kernel, the console script."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_contains_the_package_and_its_data(tmp_path: Path) -> None:
    # build from a copy: setuptools writes build/ and *.egg-info next to the sources
    source = tmp_path / "src"
    shutil.copytree(
        ROOT, source, ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "out")
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(source),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    wheel = next(tmp_path.glob("minihumanoid-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in (
        "minihumanoid/__init__.py",
        "minihumanoid/controllers/description/minihumanoid.urdf",
        "minihumanoid/controllers/description/actuators.toml",
        "minihumanoid/configs/robot.toml",
        "minihumanoid/configs/hil-udp.toml",
        "minihumanoid/configs/minihumanoid.service",
        "minihumanoid/controllers/ik/boxqp.c",
        "minihumanoid/controllers/ik/solve.c",
        "minihumanoid/drivers/servo_pass.c",
        "minihumanoid/mh_layout.h",
        "minihumanoid/runtime/cli/__init__.py",
        "minihumanoid/drivers/__init__.py",
        "minihumanoid/sim/__init__.py",
    ):
        assert needed in names, needed
    # every C source the package compiles at run time (read through importlib.resources)
    sources = [
        p.relative_to(ROOT).as_posix()
        for p in ROOT.rglob("*.c")
        if p.relative_to(ROOT).parts[0] not in {".venv", "build", "tests", "tools", "out"}
    ]
    assert "drivers/can_io.c" in sources and "controllers/gait_eval.c" in sources
    for source in sources:
        assert f"minihumanoid/{source}" in names, source
    assert not any(n.startswith(("minihumanoid/tests", "tests/", "minihumanoid/tools")) for n in names)
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert (
        "minihumanoid = minihumanoid.runtime.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()
    )

    # installed (without dependencies: they are this environment's) it runs from its own files
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True,
        timeout=300,
    )
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import minihumanoid.controllers.robot_model as m; print(m.default_urdf_path())",
        ],
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
        cwd=tmp_path,
        timeout=120,
        check=False,
    )
    assert probe.returncode == 0, probe.stderr
    assert Path(probe.stdout.strip()).is_relative_to(target)
    # and its C sources are there to build: the CAN pass compiles and loads from the wheel's files
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "from minihumanoid.drivers import servo_pass; lib = servo_pass.library(); "
            "print(servo_pass.__file__, lib is not None)",
        ],
        capture_output=True,
        text=True,
        env={
            "PYTHONPATH": str(target),
            "PATH": "/usr/bin:/bin",
            "MINIHUMANOID_CACHE_DIR": str(tmp_path / "cache"),
        },
        cwd=tmp_path,
        timeout=300,
        check=False,
    )
    assert probe.returncode == 0, probe.stderr
    where, loaded = probe.stdout.split()
    assert Path(where).is_relative_to(target) and loaded == "True", probe.stdout + probe.stderr
