"""``minihumanoid plot``: the paper's figures from a recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="draw the paper's Fig. 6-style figures from a recording")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the PNGs")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import struct

    import msgspec
    from mcap.exceptions import McapError

    from minihumanoid.runtime.plots import draw_figures  # matplotlib: only when plotting
    from minihumanoid.runtime.telemetry.recording import read_recording

    prog = "minihumanoid plot"
    path, out = Path(args.recording), Path(args.out)
    if not path.is_file():
        sys.stderr.write(f"{prog}: error: no such recording: {path}\n")
        return 2
    if out.exists() and not out.is_dir():
        sys.stderr.write(f"{prog}: error: --out {out}: exists and is not a directory\n")
        return 2
    try:
        recording = read_recording(path)
    except (McapError, struct.error, EOFError, OSError, ValueError, KeyError, msgspec.DecodeError) as exc:
        sys.stderr.write(f"{prog}: error: {path}: not a readable MCAP recording ({type(exc).__name__})\n")
        return 2
    try:
        written = draw_figures(recording, out)
    except (ValueError, KeyError, IndexError) as exc:
        sys.stderr.write(f"{prog}: error: {path}: {exc}\n")
        return 2
    except OSError as exc:
        sys.stderr.write(f"{prog}: error: --out {out}: {exc.strerror or exc}\n")
        return 2
    for figure in written:
        print(figure)
    return 0
