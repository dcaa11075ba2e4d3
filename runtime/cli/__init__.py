"""The ``minihumanoid`` command line.

Every subcommand lives in its own module and registers itself through ``add_parser``.
Bad arguments exit with code 2 and one line on stderr (argparse's multi-line usage dump
is replaced by ``minihumanoid <cmd>: error: <what is wrong>``).
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from minihumanoid import __version__


class OneLineErrorParser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def finite_float(text: str) -> float:
    """argparse type: a finite float (NaN and inf are refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    value = finite_float(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def positive_float_up_to(limit: float) -> Callable[[str], float]:
    """argparse type: a finite float in (0, limit] (a time a process waits: 1e308 s would
    be forever, or overflow the wait)."""

    def parse(text: str) -> float:
        value = positive_float(text)
        if value > limit:
            raise argparse.ArgumentTypeError(f"must be at most {limit:g}, got {text!r}")
        return value

    return parse


def float_within(low: float, high: float, unit: str = "") -> Callable[[str], float]:
    """argparse type: a finite float in [low, high] (``unit`` said after the range)."""

    def parse(text: str) -> float:
        value = finite_float(text)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be within [{low:g}, {high:g}]{unit}, got {text!r}")
        return value

    return parse


def bounded_float(limit: float) -> Callable[[str], float]:
    """argparse type: a finite float within +-limit."""

    def parse(text: str) -> float:
        value = finite_float(text)
        if abs(value) > limit:
            raise argparse.ArgumentTypeError(f"must be within +-{limit:g}, got {text!r}")
        return value

    return parse


def robot_name(text: str) -> str:
    """argparse type: a name usable in topic names and Zenoh keys."""
    if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", text):
        raise argparse.ArgumentTypeError(f"must be 1-64 letters, digits, '_' or '-', got {text!r}")
    return text


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return value


def zenoh_endpoint(text: str) -> str:
    """argparse type: a Zenoh endpoint to connect to, as the configuration takes one
    (``runtime/config_schema.py``'s ``Endpoint``: ``tcp/127.0.0.1:7447``, a port 0-65535),
    and not port 0 (any free one: a port to listen on, not one to reach). Judged when the
    arguments are read, before any session, server or file is opened: Zenoh's own refusal
    of a malformed endpoint is a traceback."""
    from minihumanoid.runtime.config_schema import Endpoint, unreachable_port
    from minihumanoid.schema import SchemaError, convert

    try:
        convert(text, Endpoint)
    except SchemaError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if unreachable_port(text):
        raise argparse.ArgumentTypeError(f"{text!r}: port 0 is not a port to connect to")
    return text


def parent_problem(path: Path) -> str | None:
    """Why ``path``'s folders cannot be made, or None: its nearest existing ancestor is not
    a directory (a path under a file). (OSError from a look at the path is the caller's.)"""
    existing = path.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    return None if existing.is_dir() else f"{existing} is not a directory"


def output_directory_problem(path: Path) -> str | None:
    """Why ``path`` cannot be a directory to write into, or None. Checked by making it (and
    its parents) before anything runs, so a bad ``--out`` costs nothing: an existing file,
    a path under a file, one the system refuses (/proc, a read-only mount) are said here in
    one line rather than as a traceback once the work has started."""
    import os

    try:
        if path.exists() and not path.is_dir():
            return "exists and is not a directory"
        if problem := parent_problem(path):
            return problem
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return f"cannot be made: {exc.strerror or exc}"
        if not os.access(path, os.W_OK | os.X_OK):
            return "Permission denied"
    except OSError as exc:  # (ENAMETOOLONG, EACCES, ENOENT under /proc, EROFS)
        return exc.strerror or str(exc)
    return None


def build_parser() -> argparse.ArgumentParser:
    from minihumanoid.runtime.cli import (
        bench,
        bridge,
        can,
        cmd,
        demo,
        hil,
        ik,
        model,
        plot,
        record,
        report,
        run,
        servo,
        sim,
        study,
    )

    parser = OneLineErrorParser(
        prog="minihumanoid",
        allow_abbrev=False,  # subcommands own short forms such as `can encode --v`
        description="Hardware-interface runtime for the 58 cm minihumanoid.",
    )
    parser.add_argument("--version", action="version", version=f"minihumanoid {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)
    sub.required = True
    demo.add_parser(sub)
    sim.add_parser(sub)
    study.add_parser(sub)
    plot.add_parser(sub)
    report.add_parser(sub)
    model.add_parser(sub)
    ik.add_parser(sub)
    bench.add_parser(sub)
    can.add_parser(sub)
    servo.add_parser(sub)
    run.add_parser(sub)
    hil.add_parser(sub)
    record.add_parser(sub)
    bridge.add_parser(sub)
    cmd.add_parser(sub)
    return parser


LOG_FORMAT = "%(levelname)s %(name)s: %(message)s"


def setup_logging(verbose: bool = False) -> None:
    """Log lines on stderr; with their syslog priority when stderr is the journal."""
    formatter = JournalFormatter(LOG_FORMAT) if stderr_is_the_journal() else logging.Formatter(LOG_FORMAT)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(formatter)
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, handlers=[handler])
    # python-can says at import that slcan needs pyserial; the bus's error says so with the fix
    logging.getLogger("can.interfaces.slcan").addFilter(_NoSerialNotice())


class _NoSerialNotice(logging.Filter):
    """Drops python-can's import-time notice that its slcan backend lacks pyserial."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "without the serial module installed" not in record.getMessage()


def stderr_is_the_journal() -> bool:
    """Whether stderr is systemd's journal stream (``$JOURNAL_STREAM`` names its device and
    inode, as systemd sets it for a service)."""
    import os

    stream = os.environ.get("JOURNAL_STREAM", "")
    try:
        device, inode = (int(part) for part in stream.split(":"))
        info = os.fstat(sys.stderr.fileno())
    except (ValueError, OSError):
        return False
    return (info.st_dev, info.st_ino) == (device, inode)


class JournalFormatter(logging.Formatter):
    """Each line with its syslog priority (``<3>`` error, ``<4>`` warning, ``<6>`` info,
    ``<7>`` debug), which journald reads: ``journalctl -p warning`` then filters."""

    PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}

    def format(self, record: logging.LogRecord) -> str:
        priority = self.PRIORITY.get(record.levelno, 6)
        return "\n".join(f"<{priority}>{line}" for line in super().format(record).splitlines())


class Terminated(Exception):
    """SIGTERM: unwind like Ctrl-C, so open recordings are finished and stay readable."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise Terminated


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.handler(args) or 0)
    except BrokenPipeError:  # e.g. piped into head
        return 0
    except KeyboardInterrupt:
        sys.stderr.write(f"{parser.prog}: interrupted\n")
        return 130
    except Terminated:
        sys.stderr.write(f"{parser.prog}: terminated\n")
        return 143
