"""Tally how often the real-time runs hold on this machine: the cross-process daemon tests
and the demo, N times in a row, optionally with CPU-bound processes running beside them.

    .venv/bin/python tools/tally.py daemon-tests --runs 10 [--hogs 1]
    .venv/bin/python tools/tally.py demo --runs 10 [--hogs 1]

A demo counts as walked when the daemon finished its scenario without a fault, the
simulated robot did not fall, and every whole stance at the height limit (d_z 0.30 m) had
its stance knee below 0.1 rad (``minihumanoid report``). Prints one line per run and the
tally; exit 0 when every run held.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable


def _hog() -> None:  # a CPU-bound process beside the runs
    while True:
        pass


def daemon_tests(_: int) -> tuple[bool, str]:
    done = subprocess.run(
        [PYTHON, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_daemon.py"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    last = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr[-300:]
    failures = [line for line in done.stdout.splitlines() if line.startswith("E  ")][:3]
    return done.returncode == 0, last + ("".join(f"\n    {f}" for f in failures))


def demo(k: int) -> tuple[bool, str]:
    out = Path(tempfile.mkdtemp(prefix=f"tally-demo-{k}-"))
    done = subprocess.run(
        [PYTHON, "-m", "minihumanoid.runtime.cli", "demo", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    run = next((line for line in done.stdout.splitlines() if line.startswith("run:")), "run: ?")
    hil = next((line for line in done.stdout.splitlines() if line.startswith("hil:")), "hil: ?")
    files = sorted((out / "recordings").glob("*.mcap"))
    if not files:
        return False, f"{run} | no recording"
    report = subprocess.run(
        [PYTHON, "-m", "minihumanoid.runtime.cli", "report", "--json", str(files[-1])],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if report.returncode != 0:  # (a walk that ended before it recorded a cycle)
        return False, f"FAILED: {run} | report: {report.stderr.strip()[-200:]}"
    limit = [p for p in json.loads(report.stdout)["phases"] if abs(p["d_z_m"] - 0.30) < 1e-9]
    knees = [p["stance_knee_min_rad"] for p in limit if p["stance_knee_min_rad"]]
    worst = max((k[2] for k in knees), default=float("nan"))
    walked = "scenario finished" in run and "no fall" in hil and knees and worst < 0.1
    overruns = re.search(r"(\d+) cycles, (\d+) overruns", run)
    shown = f"{overruns.group(2)}/{overruns.group(1)} overruns" if overruns else run
    cpu = re.search(r"CPU (\d+)% of a core", hil)
    return bool(walked), (
        f"{'walked' if walked else 'FAILED'}: {shown}, stance knees at the limit <= {worst:.3f} rad, "
        f"hil CPU {cpu.group(1) if cpu else '?'}% ({run[5:60]})"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("daemon-tests", "demo"))
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--hogs", type=int, default=0, help="CPU-bound processes beside the runs")
    args = parser.parse_args()
    hogs = [multiprocessing.Process(target=_hog, daemon=True) for _ in range(args.hogs)]
    for hog in hogs:
        hog.start()
    one = daemon_tests if args.what == "daemon-tests" else demo
    held = 0
    try:
        for k in range(1, args.runs + 1):
            started = time.monotonic()
            ok, line = one(k)
            held += ok
            print(f"{k:2d}/{args.runs} {time.monotonic() - started:5.0f} s  {line}", flush=True)
    finally:
        for hog in hogs:
            hog.terminate()
    print(f"{args.what}: {held} of {args.runs} held ({args.hogs} CPU-bound process(es) beside)")
    return 0 if held == args.runs else 1


if __name__ == "__main__":
    raise SystemExit(main())
