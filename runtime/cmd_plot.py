"""``minihumanoid plot``: the paper's figures from a recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from minihumanoid.runtime.plots import write_figures


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="draw the paper's Fig. 6-style figures from a recording")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the PNGs")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    path = Path(args.recording)
    if not path.is_file():
        sys.stderr.write(f"minihumanoid plot: error: no such recording: {path}\n")
        return 2
    try:
        written = write_figures(path, args.out)
    except (ValueError, KeyError) as exc:
        sys.stderr.write(f"minihumanoid plot: error: {path}: {exc}\n")
        return 2
    for figure in written:
        print(figure)
    return 0
