"""``minihumanoid report``: the figures of a recorded run (heights reached per phase,
model-robot gap, soles, IK statuses, joint accelerations, distance walked)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from minihumanoid.runtime.cli.plot import CONTENT_ERRORS, content_error, open_recording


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
    try:
        report = run_report(recording)
        text = json.dumps(report, indent=2) if args.json else format_report(report)
    except CONTENT_ERRORS as exc:
        sys.stderr.write(content_error("minihumanoid report", Path(args.recording), exc))
        return 2
    print(text)
    return 0
