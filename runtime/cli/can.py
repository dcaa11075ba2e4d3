"""``minihumanoid can``: encode and decode MIT-mode servo frames in cansend syntax.

``can encode`` prints the command frame for given targets (``ID#HEX``, as ``cansend``
takes it); ``can decode ID#HEX`` prints what a frame means, as one JSON object. Both use
the protocol codec of ``drivers/mit_protocol.py``, so what they print is byte for byte what
the runtime sends and reads.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import re
import sys
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

from minihumanoid.runtime.cli import finite_float, float_within, positive_float

if TYPE_CHECKING:
    from minihumanoid.drivers.servo_models import ServoRanges

MAX_STANDARD_ID = 0x7FF
# In the default actuator table a servo's master (reply) id is its id + 0x10.
REPLY_ID_OFFSET = 0x10

DECODE_EPILOG = (
    "--kind auto: a special frame (FF FF FF FF FF FF FF FC enable, ..FD disable, ..FE set zero, "
    "..FB clear error) is reported as such; otherwise an id >= 0x10 is read as a reply (the "
    "default actuator table puts master ids at servo id + 0x10) and a lower id as a command."
)


def _can_id(text: str) -> int:
    """argparse type: an 11-bit id, decimal or 0x-hex."""
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= value <= MAX_STANDARD_ID:
        raise argparse.ArgumentTypeError(f"must be an 11-bit id 0..0x7FF, got {text!r}")
    return value


def parse_frame(text: str) -> tuple[int, bool, bytes]:
    """``ID#HEX`` as cansend writes it -> (id, extended, data): 8 hex digits of id mean an
    extended (29-bit) id, fewer a standard one; '.' between bytes allowed. ValueError says
    what is wrong."""
    match = re.fullmatch(r"([0-9A-Fa-f]{1,8})#([0-9A-Fa-f.]*)", text)
    if match is None:
        raise ValueError(f"expected ID#HEX (e.g. 001#7FFF7FF0000007FF), got {text!r}")
    extended = len(match.group(1)) == 8
    arbitration_id = int(match.group(1), 16)
    if not extended and arbitration_id > MAX_STANDARD_ID:
        raise ValueError(f"id 0x{arbitration_id:X} is not an 11-bit id (max 0x7FF; 8 digits: an extended id)")
    if extended and arbitration_id > 0x1FFFFFFF:
        raise ValueError(f"id 0x{arbitration_id:X} is not a 29-bit id")
    digits = match.group(2).replace(".", "")
    if len(digits) % 2:
        raise ValueError(f"odd number of hex digits in {match.group(2)!r}")
    return arbitration_id, extended, bytes.fromhex(digits)


def _frame(text: str) -> tuple[int, bool, bytes]:
    """argparse type: ``ID#HEX`` (``parse_frame``)."""
    try:
        return parse_frame(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# one frame of a candump log or of candump's output: "(1436509052.249713) can0 001#DATA",
# "can0  001   [8]  7F FF ...", or a bare cansend frame
_CANDUMP_LOG = re.compile(
    r"\s*\((?P<t>[0-9.]+)\)\s+(?P<ch>\S+)\s+(?P<frame>[0-9A-Fa-f]{1,8}#[0-9A-Fa-f.]*)(?:\s+\S+)?\s*"
)
MAX_LINE_CHARS = 512  # a CAN FD frame in candump's syntax is ~170
_CANDUMP = re.compile(
    r"\s*(?:\((?P<t>[0-9.]+)\)\s+)?(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})\s+\[(?P<n>\d)\]\s*(?P<data>(?:[0-9A-Fa-f]{2}\s*)*)"
)


def parse_line(line: str) -> tuple[float | None, str | None, tuple[int, bool, bytes]]:
    """(timestamp, channel, frame) of one line as candump prints or logs it; ValueError."""
    if len(line) > MAX_LINE_CHARS:
        raise ValueError(f"{len(line)} characters: longer than any frame's line")
    if match := _CANDUMP_LOG.fullmatch(line):
        return float(match["t"]), match["ch"], parse_frame(match["frame"])
    if match := _CANDUMP.fullmatch(line):
        data = bytes.fromhex(match["data"].replace(" ", ""))
        if len(data) != int(match["n"]):
            raise ValueError(f"[{match['n']}] but {len(data)} data bytes")
        extended = len(match["id"]) == 8
        return (
            (float(match["t"]) if match["t"] else None),
            match["ch"],
            (int(match["id"], 16), extended, data),
        )
    return None, None, parse_frame(line.strip())


def _model(text: str) -> str:
    """argparse type: a name from the actuator table."""
    from minihumanoid.drivers.servo_models import servo_model

    try:
        servo_model(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


# --ranges: a servo's P_MAX, V_MAX, T_MAX, KP_MAX, KD_MAX. The codec takes any finite value
# > 0 (drivers/servo_models.py, drivers/mit_protocol.py), but its maths are the firmware's
# float32: beyond ~1e38 a bound is infinite there (the frame garbage, decoded values NaN),
# below ~1e-38 it is denormal or zero. Within [1e-6, 1e6] a bound, its span and span x
# 65535 (the 16-bit codes) are ordinary float32 values whose rounding (2^-24 relative) is
# far below one code: the frames are what the firmware computes. The packaged models are
# 5 to 500.
RANGE_BOUNDS = (1e-6, 1e6)


_within_bounds = float_within(*RANGE_BOUNDS)


def _range_max(text: str) -> float:
    """argparse type: one of --ranges' maxima, > 0 and within RANGE_BOUNDS."""
    positive_float(text)  # (a negative or zero one said as such)
    return _within_bounds(text)


class _RangesAction(argparse.Action):
    """--ranges P_MAX V_MAX T_MAX [KP_MAX KD_MAX]: three or five values > 0."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        values = list(values or [])
        if len(values) not in (3, 5):
            parser.error(f"argument --ranges: expected 3 or 5 values, got {len(values)}")
        setattr(namespace, self.dest, values)


def _add_ranges_options(p: argparse.ArgumentParser) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--model",
        type=_model,
        default=None,
        help="actuator model from the table (default: damiao-4310)",
    )
    group.add_argument(
        "--ranges",
        nargs="+",
        type=_range_max,
        action=_RangesAction,
        metavar="MAX",
        help="explicit ranges P_MAX V_MAX T_MAX [KP_MAX KD_MAX] (rad, rad/s, Nm; kp/kd default 500, 5)",
    )
    p.add_argument(
        "--reply-layout",
        choices=("damiao-8", "mit-6"),
        default=None,
        help="how replies are laid out (default: the model's; damiao-8 for --ranges): damiao-8 "
        "(state, id nibble, p, v, t, temperatures) or mit-6 (the mini-cheetah's 6 bytes: id, p, v, t)",
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("can", help="encode / decode MIT-mode servo CAN frames (cansend syntax)")
    can_sub = p.add_subparsers(dest="can_command", metavar="ACTION", parser_class=type(p))
    can_sub.required = True

    enc = can_sub.add_parser(
        "encode",
        help="print the command frame for position / velocity / gains / torque targets",
        description="Print the MIT-mode command frame as ID#HEX (cansend syntax). Values outside "
        "the model's ranges are clamped (said on stderr); a command that would encode to a "
        "special frame has its torque moved to the nearest code that is not (said on stderr).",
    )
    enc.add_argument("--id", type=_can_id, required=True, metavar="N", help="servo id (11-bit, 0x.. allowed)")
    enc.add_argument("--p", type=finite_float, required=True, metavar="RAD", help="position target (rad)")
    # a bare --v works only because the top-level parser does not abbreviate (--version and
    # --verbose would make it ambiguous); --velocity spells it out
    enc.add_argument(
        "--v",
        "--velocity",
        dest="v",
        type=finite_float,
        required=True,
        metavar="RAD_S",
        help="velocity target (rad/s)",
    )
    enc.add_argument("--kp", type=finite_float, required=True, metavar="KP", help="stiffness (Nm/rad)")
    enc.add_argument("--kd", type=finite_float, required=True, metavar="KD", help="damping (Nm s/rad)")
    enc.add_argument("--t", type=finite_float, required=True, metavar="NM", help="feed-forward torque (Nm)")
    _add_ranges_options(enc)
    enc.set_defaults(handler=run_encode)

    dec = can_sub.add_parser(
        "decode",
        help="print what a frame means (command, reply or special frame) as JSON",
        description="Decode one frame given as ID#HEX (cansend syntax) and print it as one JSON object.",
        epilog=DECODE_EPILOG,
    )
    dec.add_argument(
        "frame",
        nargs="?",
        metavar="ID#HEX | -",
        help="the frame, e.g. 001#7FFF7FF0000007FF; '-': lines from stdin, as candump prints or logs them",
    )
    dec.add_argument(
        "--log",
        metavar="FILE",
        help="a log python-can reads (candump -l .log, .asc, .blf, .csv, .trc, .mf4): a JSON line a frame",
    )
    dec.add_argument(
        "--kind",
        choices=("auto", "command", "reply"),
        default="auto",
        help="how to read the frame (default auto, see below)",
    )
    dec.add_argument(
        "--config",
        metavar="FILE",
        help="read each id as the configuration's actuator table says: its joint and model, or the IMU",
    )
    dec.add_argument(
        "--bus", metavar="NAME", help="with --config: the bus of frames whose channel is not known"
    )
    _add_ranges_options(dec)
    dec.set_defaults(handler=run_decode)

    db = can_sub.add_parser(
        "dbc",
        help="write a DBC of the command and reply frames, for monitoring tools",
        description="A DBC (built with cantools) of each servo's command frame (its id) and reply "
        "(its master id), scaled by its model's ranges: every servo of a configuration's actuator "
        "table (--config), or servos of one model (--model or --ranges, with --id).",
    )
    db.add_argument("--config", metavar="FILE", help="the servos of this configuration's actuator table")
    db.add_argument("--bus", metavar="NAME", help="with --config: the bus (its table's only one by default)")
    db.add_argument(
        "--id", type=_can_id, action="append", metavar="N", help="a servo id (repeatable; default 1)"
    )
    db.add_argument(
        "--master-id-offset",
        type=_can_id,
        default=REPLY_ID_OFFSET,
        metavar="N",
        help=f"with --id: each reply on servo id + N (default 0x{REPLY_ID_OFFSET:X})",
    )
    db.add_argument("--out", metavar="FILE.dbc", help="write it here (default: stdout)")
    _add_ranges_options(db)
    db.set_defaults(handler=run_dbc)


def _ranges(args: argparse.Namespace) -> tuple[str, ServoRanges]:
    """(label, ranges) from --ranges or --model (default damiao-4310), in --reply-layout."""
    import dataclasses

    from minihumanoid.drivers.servo_models import DEFAULT_SERVO_MODEL, ReplyLayout, ServoRanges, servo_model

    if args.ranges is not None:
        label, ranges = "ranges", ServoRanges(*args.ranges)
    else:
        label = args.model or DEFAULT_SERVO_MODEL
        ranges = servo_model(label)
    if args.reply_layout is not None:
        ranges = dataclasses.replace(ranges, reply_layout=ReplyLayout(args.reply_layout))
    return label, ranges


def run_encode(args: argparse.Namespace) -> int:
    from minihumanoid.drivers.mit_protocol import (
        ServoCommand,
        encode_command,
        float_to_uint,
        special_frame_name,
    )

    label, ranges = _ranges(args)
    prog = "minihumanoid can encode"
    limits = {
        "--p": (args.p, -ranges.p_max_rad, ranges.p_max_rad),
        "--v": (args.v, -ranges.v_max_rad_s, ranges.v_max_rad_s),
        "--kp": (args.kp, 0.0, ranges.kp_max),
        "--kd": (args.kd, 0.0, ranges.kd_max),
        "--t": (args.t, -ranges.t_max_nm, ranges.t_max_nm),
    }
    for option, (value, lo, hi) in limits.items():
        if not lo <= value <= hi:
            sent = min(max(value, lo), hi)
            sys.stderr.write(
                f"{prog}: note: {option} {value:g} is outside [{lo:g}, {hi:g}] ({label}), sent as {sent:g}\n"
            )
    data, adjusted = encode_command(ServoCommand(args.p, args.v, args.kp, args.kd, args.t), ranges)
    if adjusted:
        wanted = float_to_uint(args.t, -ranges.t_max_nm, ranges.t_max_nm, 12)
        special = special_frame_name(data[:6] + bytes([(data[6] & 0xF0) | (wanted >> 8), wanted & 0xFF]))
        sent = ((data[6] & 0xF) << 8) | data[7]
        sys.stderr.write(
            f"{prog}: note: the command encodes to the {special} special frame; torque code moved "
            f"0x{wanted:03X} -> 0x{sent:03X}, the nearest that is not special\n"
        )
    print(f"{args.id:03X}#{data.hex().upper()}")
    return 0


def _error(message: str) -> int:
    sys.stderr.write(f"minihumanoid can decode: error: {message}\n")
    return 2


def decode_frame(
    arbitration_id: int, extended: bool, data: bytes, kind: str, ranges: ServoRanges, label: str
) -> dict:
    """What one frame means as a JSON-able dict; FrameError when it cannot be what ``kind``
    says (an extended id, or a length that is neither 8 nor the model's reply length, is
    ``other``: not an MIT-mode frame). A 6-byte frame of a ``mit-6`` model is a reply."""
    from minihumanoid.drivers.mit_protocol import (
        FRAME_BYTES,
        decode_command,
        read_reply,
        reply_bytes,
        special_frame_name,
    )

    width = 8 if extended else 3
    out: dict = {"id": arbitration_id, "id_hex": f"0x{arbitration_id:0{width}X}", "data": data.hex().upper()}
    if extended or len(data) not in (FRAME_BYTES, reply_bytes(ranges)):
        why = "an extended id" if extended else f"{len(data)} data bytes"
        return out | {"kind": "other", "extended": extended, "why": f"not an MIT-mode frame: {why}"}
    special = special_frame_name(data) if len(data) == FRAME_BYTES else None
    if kind == "auto":
        short = len(data) != FRAME_BYTES  # (commands are 8 bytes: a short one is a reply)
        kind = "special" if special else "reply" if short or arbitration_id >= REPLY_ID_OFFSET else "command"
    elif kind == "command" and special:
        kind = "special"  # a servo acts on it as the special frame, whatever was meant
    if kind == "special":
        return out | {"kind": "special", "special": special}
    if kind == "command":
        cmd = decode_command(data, ranges)
        out |= {"kind": "command", "model": label, "p_rad": cmd.p_rad, "v_rad_s": cmd.v_rad_s}
        return out | {"kp": cmd.kp, "kd": cmd.kd, "t_ff_nm": cmd.t_ff_nm}
    reply = read_reply(data, ranges)
    if reply.t_mos_c is None:  # the 6-byte layout: no state, no temperatures
        out |= {"kind": "reply", "model": label, "layout": str(ranges.reply_layout)}
        values = {"p_rad": reply.p_rad, "v_rad_s": reply.v_rad_s, "t_nm": reply.t_nm}
        return out | {"servo_id": reply.servo_id, **values}
    return out | {
        "kind": "reply",
        "model": label,
        "layout": str(ranges.reply_layout),
        "servo_id_nibble": reply.servo_id,
        "state": reply.state,
        "state_name": reply.state_name,
        "is_error": reply.is_error,
        "p_rad": reply.p_rad,
        "v_rad_s": reply.v_rad_s,
        "t_nm": reply.t_nm,
        "t_mos_c": reply.t_mos_c,
        "t_rotor_c": reply.t_rotor_c,
    }


def _frames_of_log(path: str) -> Iterator[tuple[float | None, str | None, tuple[int, bool, bytes]]]:
    import can

    from minihumanoid.schema import not_a_regular_file

    problem = not_a_regular_file(path, "CAN log")
    if problem:
        raise ValueError(problem)
    try:
        reader = can.LogReader(path)
    except Exception as exc:  # noqa: BLE001 - each python-can reader fails in its own way
        raise ValueError(f"{path}: python-can cannot read it: {_one_line(exc)}") from None
    messages = iter(reader)
    while True:
        try:
            message = next(messages)
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - a corrupt log (BLFParseError, struct.error, ...)
            raise ValueError(f"{path}: python-can stopped reading it: {_one_line(exc)}") from None
        if message.is_error_frame or message.is_remote_frame:
            continue
        channel = None if message.channel is None else str(message.channel)
        yield (
            message.timestamp,
            channel,
            (message.arbitration_id, message.is_extended_id, bytes(message.data)),
        )


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())[:160]}"


def _frames_of_stdin() -> Iterator[tuple[float | None, str | None, tuple[int, bool, bytes] | str]]:
    for number, line in enumerate(sys.stdin, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            yield parse_line(line.rstrip("\n"))
        except ValueError as exc:
            yield None, None, f"line {number}: {exc}"


def run_decode(args: argparse.Namespace) -> int:
    from minihumanoid.drivers.mit_protocol import FRAME_BYTES, FrameError, reply_bytes

    if (args.frame is None) == (args.log is None):
        return _error("give one frame ID#HEX, '-' (stdin) or --log FILE")
    if args.config:
        if args.model or args.ranges is not None or args.reply_layout:
            return _error(
                "--config reads each id's model from its table: no --model, --ranges, --reply-layout"
            )
        config, table = _table_or_exit(args.config, "minihumanoid can decode")
        if args.bus is not None and args.bus not in table.bus_names:
            return _error(f"--bus {args.bus!r}: the table's buses are {', '.join(table.bus_names)}")
        table_decoder = TableDecoder(config, table, args.bus)

        def decode(channel: str | None, arbitration_id: int, extended: bool, data: bytes) -> dict:
            return table_decoder.decode(channel, arbitration_id, extended, data, args.kind)
    else:
        if args.bus is not None:
            return _error("--bus names a bus of --config's table")
        label, ranges = _ranges(args)

        def decode(channel: str | None, arbitration_id: int, extended: bool, data: bytes) -> dict:
            return decode_frame(arbitration_id, extended, data, args.kind, ranges, label)

    if args.frame not in (None, "-"):
        try:
            arbitration_id, extended, data = parse_frame(args.frame)
            if extended:
                raise ValueError(f"{args.frame}: an extended id; an MIT-mode frame has an 11-bit one")
            if not args.config:
                lengths = sorted({FRAME_BYTES, reply_bytes(ranges)})
                if len(data) not in lengths:
                    shown = " or ".join(map(str, lengths))
                    what = f"an MIT-mode frame of {label} has {shown}"
                    raise ValueError(f"{args.frame}: {len(data)} data bytes, {what}")
            print(json.dumps(decode(None, arbitration_id, extended, data)))
        except (ValueError, FrameError) as exc:
            return _error(str(exc))
        return 0
    frames = _frames_of_stdin() if args.frame == "-" else _frames_of_log(args.log)
    count = bad = 0
    skipped = _ReaderNotices()
    try:
        with skipped:
            for t, channel, frame in frames:
                count += 1
                where = {"t": t, "channel": channel}
                if isinstance(frame, str):  # a line that is not a frame: counted, said, skipped
                    bad += 1
                    print(json.dumps(where | {"kind": "error", "error": frame}))
                    continue
                try:
                    print(json.dumps(where | decode(channel, *frame)))
                except FrameError as exc:
                    bad += 1
                    print(json.dumps(where | {"id_hex": f"0x{frame[0]:03X}", "data": frame[2].hex().upper(),
                                              "kind": "error", "error": str(exc)}))  # fmt: skip
    except ValueError as exc:
        return _error(str(exc))
    unread = f", python-can skipped {skipped.count} line(s) it could not parse" if skipped.count else ""
    sys.stderr.write(f"minihumanoid can decode: {count} frames, {bad} not decoded{unread}\n")
    return 0


class _ReaderNotices(logging.Handler):
    """While entered, python-can's log readers' messages (``can.io.*``: an empty .trc says
    it assumes version 1.0, then that it failed to parse ''; a line it cannot parse is a
    warning) are kept off stderr, which stays one summary line; its warnings are counted
    (lines the reader skipped) for that line."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.count = 0
        self._logger = logging.getLogger("can.io")

    def emit(self, record: logging.LogRecord) -> None:
        # (the .trc reader's "failed to parse ''" of an empty file is no line it skipped)
        if record.levelno >= logging.WARNING and not (record.args and str(record.args[-1]).strip() == ""):
            self.count += 1

    def __enter__(self) -> _ReaderNotices:
        self._propagate = self._logger.propagate
        self._logger.addHandler(self)
        self._logger.propagate = False
        return self

    def __exit__(self, *exc: object) -> None:
        self._logger.removeHandler(self)
        self._logger.propagate = self._propagate


def _table_or_exit(path: str, prog: str):  # noqa: ANN202 - (DaemonConfig, ActuatorTable)
    """A configuration's actuator table, resolved against its robot; exit 2, one line."""
    from minihumanoid.controllers.robot_model import load_robot_model
    from minihumanoid.drivers.actuators import ActuatorTableError
    from minihumanoid.drivers.can_robot import robot_actuator_table
    from minihumanoid.runtime.cli.run import load_or_exit

    config = load_or_exit(path, prog)
    try:
        robot = load_robot_model(config["robot"]["urdf"] or None)
        return config, robot_actuator_table(robot, config["robot"]["actuators"] or None)
    except (ActuatorTableError, OSError, ValueError) as exc:
        sys.stderr.write(f"{prog}: error: {path}: {' '.join(str(exc).split())[:300]}\n")
        raise SystemExit(2) from None


class TableDecoder:
    """Frames read with a configuration's actuator table: each id is a servo's (its joint
    and model) or the IMU's, on the bus the frame came from — the log's channel, a bus's
    name or its configured channel, else ``bus`` (ids repeat from bus to bus)."""

    IMU_FRAMES = ("orientation", "angular_rate", "acceleration")

    def __init__(self, config, table, bus: str | None) -> None:  # noqa: ANN001
        self.bus = bus
        self.bus_of_channel = {name: name for name in table.bus_names}
        for name, settings in config.buses.items():
            self.bus_of_channel.setdefault(str(settings["channel"]), name)
        self.ids: dict[tuple[str, int], tuple[str, object]] = {}
        for a in table.actuators:
            self.ids[(a.bus, a.servo_id)] = ("command", a)
            self.ids[(a.bus, a.master_id)] = ("reply", a)
        if table.imu is not None:
            for i, name in enumerate(self.IMU_FRAMES):
                self.ids[(table.imu.bus, table.imu.base_id + i)] = ("imu", name)

    def decode(
        self, channel: str | None, arbitration_id: int, extended: bool, data: bytes, kind: str
    ) -> dict:
        bus = self.bus or self.bus_of_channel.get(channel or "")
        found = [(b, what) for (b, i), what in self.ids.items() if i == arbitration_id and b == (bus or b)]
        out = {"id": arbitration_id, "id_hex": f"0x{arbitration_id:03X}", "data": data.hex().upper()}
        if len(found) != 1 or extended:
            if not found or extended:
                why = "on no bus of the table"
            else:
                buses = ", ".join(sorted(b for b, _ in found))
                why = f"a frame of {buses}: give --bus (or a log with channels)"
            return out | {"kind": "other", "extended": extended, "why": f"id 0x{arbitration_id:X} is {why}"}
        bus, (role, owner) = found[0]
        if role == "imu":
            return out | {"kind": "imu", "frame": owner, "bus": bus}
        read_as = role if kind == "auto" else kind
        decoded = decode_frame(arbitration_id, extended, data, read_as, owner.ranges, owner.model)
        return decoded | {"joint": owner.joint, "bus": bus}


def run_dbc(args: argparse.Namespace) -> int:
    from minihumanoid.drivers.dbc import DbcServo, build_database

    prog = "minihumanoid can dbc"
    if args.config:
        if args.id or args.model or args.ranges is not None or args.reply_layout:
            sys.stderr.write(
                f"{prog}: error: --config takes the servos from its table: no --id, --model, --ranges\n"
            )
            return 2
        _, table = _table_or_exit(args.config, prog)
        buses = table.bus_names
        if args.bus is None and len(buses) > 1 or args.bus is not None and args.bus not in buses:
            shown = ", ".join(buses)
            sys.stderr.write(f"{prog}: error: --bus: one DBC describes one bus; the table's: {shown}\n")
            return 2
        on_bus = [a for a in table.actuators if a.bus == (args.bus or buses[0])]
        servos = [DbcServo(a.joint, a.servo_id, a.master_id, a.model, a.ranges) for a in on_bus]
    else:
        label, ranges = _ranges(args)
        ids = args.id or [1]
        if max(ids) + args.master_id_offset > MAX_STANDARD_ID:
            sys.stderr.write(f"{prog}: error: --id 0x{max(ids):X} + --master-id-offset is beyond 0x7FF\n")
            return 2
        servos = [DbcServo(f"servo_{i:X}", i, i + args.master_id_offset, label, ranges) for i in ids]
    try:
        text = build_database(servos).as_dbc_string()
    except ValueError as exc:
        sys.stderr.write(f"{prog}: error: {exc}\n")
        return 2
    if args.out is None:
        sys.stdout.write(text)
        return 0
    try:
        # opened without blocking: a FIFO no process reads fails (ENXIO) rather than waits
        fd = os.open(args.out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NONBLOCK | os.O_CLOEXEC, 0o666)
        os.set_blocking(fd, True)  # (then written as any file)
        with os.fdopen(fd, "w") as f:
            f.write(text)
    except OSError as exc:
        reason = "a FIFO no process reads" if exc.errno == errno.ENXIO else exc.strerror or exc
        sys.stderr.write(f"{prog}: error: --out {args.out}: {reason}\n")
        return 2
    sys.stderr.write(f"{prog}: {len(servos)} servos, {2 * len(servos)} messages: {args.out}\n")
    return 0
