"""``minihumanoid plot``: the paper's figures from a recording."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="draw the paper's Fig. 6-style figures from a recording")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the PNGs")
    p.add_argument(
        "--snapshots",
        metavar="T1,T2,...",
        help="also a filmstrip of the robot at these times (s), drawn by PyBullet: snapshots.png",
    )
    p.set_defaults(handler=run)


# what a recording whose content is not what the readers expect raises (a topic missing, a
# field of another shape, metadata or an attachment that is not ours, values nested
# thousands deep): said in one line naming the file, never a traceback
CONTENT_ERRORS = (ValueError, KeyError, IndexError, TypeError, AttributeError, RecursionError, SyntaxError)


def content_error(prog: str, path: Path, exc: BaseException) -> str:
    """The one line that says ``path``'s content is not what a reader expected."""
    detail = " ".join(str(exc).split())[:200]
    return f"{prog}: error: {path}: not a recording it can read ({type(exc).__name__}: {detail})\n"


def open_recording(prog: str, path: Path):  # noqa: ANN201 (a Recording, or None)
    """Read a recording, or write one line on stderr and return None."""
    import struct

    import msgspec
    from mcap.exceptions import McapError

    from minihumanoid.runtime.telemetry.recording import read_recording
    from minihumanoid.schema import not_a_regular_file

    problem = not_a_regular_file(path, "recording")
    if problem:
        sys.stderr.write(f"{prog}: error: {problem}\n")
        return None
    try:
        recording = read_recording(path)
    except (
        McapError,
        struct.error,
        EOFError,
        OSError,
        ValueError,
        KeyError,
        RecursionError,
        msgspec.DecodeError,
    ) as exc:
        sys.stderr.write(f"{prog}: error: {path}: not a readable MCAP recording ({type(exc).__name__})\n")
        return None
    if "com" not in recording.messages or "joints" not in recording.messages:
        sys.stderr.write(f"{prog}: error: {path}: no com/joints telemetry in it\n")
        return None
    return recording


def run(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.plots import draw_figures  # matplotlib: only when plotting

    prog = "minihumanoid plot"
    path, out = Path(args.recording), Path(args.out)
    if out.exists() and not out.is_dir():
        sys.stderr.write(f"{prog}: error: --out {out}: exists and is not a directory\n")
        return 2
    times = None
    if args.snapshots is not None:
        from minihumanoid.runtime.snapshots import parse_times

        try:
            times = parse_times(args.snapshots)
        except ValueError as exc:
            sys.stderr.write(f"{prog}: error: {exc}\n")
            return 2
    recording = open_recording(prog, path)
    if recording is None:
        return 2
    try:
        if times is not None:  # every time in the recording, before anything is drawn
            from minihumanoid.runtime.snapshots import pose_at, render

            for t in times:
                pose_at(recording, t)
        with warnings.catch_warnings():  # (extreme values: the error below says what failed)
            warnings.simplefilter("ignore", RuntimeWarning)
            written = draw_figures(recording, out)
        if times is not None:
            written.append(render(recording, times, out / "snapshots.png"))
    except CONTENT_ERRORS as exc:
        sys.stderr.write(content_error(prog, path, exc))
        return 2
    except OSError as exc:
        sys.stderr.write(f"{prog}: error: --out {out}: {exc.strerror or exc}\n")
        return 2
    for figure in written:
        print(figure)
    return 0
