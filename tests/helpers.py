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
NPM_PACKAGES = ("@mcap/core@2", "fzstd@0", "ajv@8")


def mcap_js_check(path: Path):  # -> dict, or pytest.skip
    """Foxglove's indexed reader (@mcap/core) on ``path``, through tests/js/mcap_check.cjs:
    its JSON report. Skips when node or the npm packages ``make test`` installs are absent."""
    import json

    import pytest

    if shutil.which("node") is None:
        pytest.skip("node is needed for the independent MCAP reader (@mcap/core)")
    folder = Path(os.environ.get("MINIHUMANOID_NODE_MODULES", ROOT / ".venv" / "npm" / "node_modules"))
    if not ((folder / "@mcap" / "core").is_dir() and (folder / "ajv").is_dir()):
        pytest.skip(
            f"@mcap/core, fzstd and ajv are not installed (make test installs {' '.join(NPM_PACKAGES)})"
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
