"""Helpers shared by the tests (imported as ``tests.helpers``)."""

from __future__ import annotations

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
