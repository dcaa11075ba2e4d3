"""Open a recording in Foxglove Studio itself, in headless Chromium: what Foxglove calls a
problem with it, and a screenshot with the project's layout (docs/telemetry.md).

    python tools/foxglove/check.py RUN.mcap [--layout docs/foxglove-layout.json]
        [--png OUT.png] [--play-s 3.6]

Foxglove is the last open-source Foxglove Studio, 1.48.0 from the npm registry
(``@foxglove/studio-base``: its prebuilt browser bundle), rendered by ``index.html`` here
and driven by ``shoot.cjs`` with playwright-core. Needs Node.js and npm, and Debian's
Chromium (``apt-get install chromium``); the npm packages are installed once, into
``.venv/foxglove``. Loopback only: the page, the bundle and the recording are served on
127.0.0.1 from a temporary folder. Exit 0: no problem; 1: Foxglove reported problems
(printed); 2: cannot run (what is missing, in one line).
"""

from __future__ import annotations

import argparse
import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
PACKAGES = ("@foxglove/studio-base@1.48.0", "playwright-core@1", "react@17.0.2", "react-dom@17.0.2")


class RangeHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with byte ranges: Foxglove's remote-file reader fetches the MCAP in ranges."""

    extensions_map = {
        **http.server.SimpleHTTPRequestHandler.extensions_map,
        ".wasm": "application/wasm",
        ".js": "text/javascript",
        ".mcap": "application/octet-stream",
    }

    def end_headers(self) -> None:
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Cache-Control", "no-store")
        super().end_headers()

    def send_head(self):  # noqa: ANN201 (the base class's signature)
        match = re.fullmatch(r"bytes=(\d*)-(\d*)", self.headers.get("Range", ""))
        path = self.translate_path(self.path)
        if match is None or not os.path.isfile(path):
            self._left = None
            return super().send_head()
        size = os.path.getsize(path)
        first, last = match.groups()
        start = int(first) if first else size - int(last)
        end = min(int(last) if first and last else size - 1, size - 1)
        if start > end:
            self.send_error(416)
            return None
        body = open(path, "rb")  # noqa: SIM115 (closed by the base class after copyfile)
        body.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", self.guess_type(path))
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        self._left = end - start + 1
        return body

    def copyfile(self, source, outputfile) -> None:  # noqa: ANN001
        if self._left is None:
            return super().copyfile(source, outputfile)
        while self._left > 0:
            chunk = source.read(min(1 << 16, self._left))
            if not chunk:
                break
            outputfile.write(chunk)
            self._left -= len(chunk)
        return None

    def log_message(self, *args: object) -> None:
        pass


class QuietServer(http.server.ThreadingHTTPServer):
    """The browser drops range requests it no longer needs: not an error worth a traceback."""

    daemon_threads = True

    def handle_error(self, request: object, client_address: object) -> None:
        pass


def install(prefix: Path) -> Path:
    """The npm packages, installed once under ``prefix``; their node_modules."""
    modules = prefix / "node_modules"
    if not (modules / "@foxglove" / "studio-base" / "assets" / "index.js").exists():
        print(f"installing {', '.join(PACKAGES)} into {prefix} ...", file=sys.stderr)
        subprocess.run(
            ["npm", "install", "--silent", "--no-audit", "--no-fund", "--prefix", str(prefix), *PACKAGES],
            check=True,
        )
    return modules


def first_message_time(path: Path) -> str:
    """The log time of the recording's first message, RFC 3339 with nanoseconds."""
    import datetime

    from mcap.reader import make_reader

    with path.open("rb") as f:
        statistics = make_reader(f).get_summary().statistics
    sec, nsec = divmod(statistics.message_start_time, 1_000_000_000)
    day = datetime.datetime.fromtimestamp(sec, datetime.UTC).strftime("%Y-%m-%dT%H:%M:%S")
    return f"{day}.{nsec:09d}Z"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("--layout", type=Path, default=ROOT / "docs" / "foxglove-layout.json")
    parser.add_argument(
        "--png", type=Path, default=Path("foxglove.png"), help="the screenshot (default foxglove.png)"
    )
    parser.add_argument(
        "--play-s", type=float, default=3.6, help="played from the start before the screenshot"
    )
    parser.add_argument(
        "--start", help="where the playback starts (RFC 3339; default: the recording's first message)"
    )
    args = parser.parse_args(argv)
    chromium = os.environ.get("CHROMIUM", "/usr/bin/chromium")
    for what, ok, fix in (
        ("node", shutil.which("node") and shutil.which("npm"), "install Node.js and npm"),
        ("chromium", os.access(chromium, os.X_OK), "apt-get install chromium (or set CHROMIUM)"),
        (str(args.recording), args.recording.is_file(), "no such file"),
        (str(args.layout), args.layout.is_file(), "no such file"),
    ):
        if not ok:
            print(f"check.py: error: {what}: {fix}", file=sys.stderr)
            return 2
    try:
        start = args.start or first_message_time(args.recording)
    except Exception as error:  # noqa: BLE001 (whatever the reader says of a file that is not MCAP)
        print(f"check.py: error: {args.recording}: not a readable MCAP file ({error})", file=sys.stderr)
        return 2
    modules = install(ROOT / ".venv" / "foxglove")
    with tempfile.TemporaryDirectory() as served:
        site = Path(served)
        (site / "node_modules").symlink_to(modules)
        (site / "package").symlink_to(modules / "@foxglove" / "studio-base")
        shutil.copy(HERE / "index.html", site / "index.html")
        (site / "run.mcap").symlink_to(args.recording.resolve())
        (site / "layout.json").symlink_to(args.layout.resolve())
        handler = functools.partial(RangeHandler, directory=served)
        server = QuietServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        base = f"http://127.0.0.1:{server.server_address[1]}"
        try:
            run = subprocess.run(
                ["node", str(HERE / "shoot.cjs"), base, "run.mcap", "layout.json", start,
                 str(int(args.play_s * 1000)), str(args.png.resolve())],
                env={**os.environ, "NODE_PATH": str(modules), "CHROMIUM": chromium},
                capture_output=True, text=True, timeout=600,
            )  # fmt: skip
        finally:
            server.shutdown()
    if run.returncode != 0:
        print(f"check.py: error: the browser run failed: {run.stderr.strip()[-300:]}", file=sys.stderr)
        return 2
    report = json.loads(run.stdout.strip().splitlines()[-1])
    problems = [p for p in report["problems"] if not p.lower().startswith("no problems")]
    print(f"{args.recording}: webgl {report['webgl']}; screenshot {args.png}")
    print(f"problems Foxglove reports: {len(problems)}")
    for line in problems:
        print(f"  {line}")
    for line in report["errors"][:10]:
        print(f"  console error: {line}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
