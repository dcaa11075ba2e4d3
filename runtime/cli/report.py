"""``minihumanoid report``: the figures of a recorded run (heights reached per phase,
model-robot gap, soles, IK statuses, joint accelerations, distance walked)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from minihumanoid.runtime.cli.plot import open_recording


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="the figures of a recorded run")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.run_report import format_report, run_report

    recording = open_recording("minihumanoid report", Path(args.recording))
    if recording is None:
        return 2
    report = run_report(recording)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0
