"""``minihumanoid servo``: bring-up of the servos on one CAN bus (``drivers/servo_tool.py``).

    minihumanoid servo --config robot.toml --bus left_leg scan
    minihumanoid servo --interface socketcan --channel can0 --bus left_leg info
    minihumanoid servo --config robot.toml --bus left_leg move left_knee 0.4 --speed 0.2

The bus comes from a daemon configuration (``--config`` and ``--bus``: its python-can
settings and actuator table) or as python-can takes it (``--interface``, ``--channel``,
``--bitrate``; ``--bus`` then names which bus of the packaged actuator table is on it). The
bus is locked for the action (``drivers/bus_lock.py``): while a daemon owns it, every action
is refused naming the bus and the daemon. Exit 0 done, 1 a servo did not answer, 2 a bad
argument, a target beyond the joint's limits, or a bus that is owned or will not open.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

from minihumanoid.runtime.cli import finite_float, positive_float

if TYPE_CHECKING:
    from minihumanoid.drivers.actuators import Actuator
    from minihumanoid.drivers.servo_tool import Answer

EXIT_NO_ANSWER, EXIT_BAD = 1, 2
JOINT_ACTIONS = ("enable", "disable", "zero", "clear")


class Refused(Exception):
    """A one-line reason to exit 2."""


def _ids(text: str) -> range:
    """argparse type: ``A-B`` or ``A`` (decimal or 0x-hex), within the 11-bit ids."""
    try:
        low, _, high = text.partition("-")
        first, last = int(low, 0), int(high or low, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A-B or A (servo ids), got {text!r}") from None
    if not 1 <= first <= last <= 0x7FF:
        raise argparse.ArgumentTypeError(f"ids must be within 1-0x7FF and A <= B, got {text!r}")
    return range(first, last + 1)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "servo", help="bring-up on one CAN bus: scan, info, enable, disable, zero, clear, move"
    )
    where = p.add_argument_group("the bus")
    where.add_argument(
        "--config", metavar="FILE", help="a daemon configuration: the bus's settings and table"
    )
    where.add_argument("--bus", metavar="NAME", help="the bus of the actuator table (left_leg, ...)")
    where.add_argument("--interface", help="python-can interface (instead of --config)")
    where.add_argument("--channel", help="python-can channel (instead of --config)")
    where.add_argument("--bitrate", type=int, default=1_000_000, help="with --interface (default 1000000)")
    p.add_argument("--timeout-ms", type=positive_float, default=20.0, help="wait this long for a reply")
    p.add_argument("--json", action="store_true", help="one JSON object per servo instead of a table")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    scan = actions.add_parser("scan", help="which servo ids answer (each is sent DISABLE: it goes limp)")
    scan.add_argument("--ids", type=_ids, default=range(1, 0x80), help="ids to try, A-B (default 1-127)")
    info = actions.add_parser("info", help="each servo of the bus: position, temperatures, state")
    info.add_argument("joints", nargs="*", metavar="JOINT", help="only these (default: every one on the bus)")
    for name, text in (
        ("enable", "ENABLE (MIT motor mode, zero gains)"),
        ("disable", "DISABLE (limp)"),
        ("zero", "SET_ZERO: the present position becomes the servo's zero (needs --yes)"),
        ("clear", "CLEAR_ERROR"),
    ):
        action = actions.add_parser(name, help=text)
        action.add_argument("joint", metavar="JOINT")
        if name == "zero":
            action.add_argument("--yes", action="store_true", help="yes: change the servo's calibration")
    move = actions.add_parser("move", help="one joint slowly to a target within its limits, then limp")
    move.add_argument("joint", metavar="JOINT")
    move.add_argument("target", type=finite_float, metavar="RAD", help="joint angle (joint frame, URDF)")
    move.add_argument("--speed", type=positive_float, default=0.2, help="rad/s, at most 2 (default 0.2)")
    move.add_argument(
        "--stiffness", type=positive_float, default=0.5, help="of the table's gains (default 0.5)"
    )
    p.set_defaults(handler=run)


def _bus_and_table(args: argparse.Namespace) -> tuple[str, dict[str, Any], tuple[Actuator, ...]]:
    """(the bus's name, its python-can settings, the table's actuators on it)."""
    from minihumanoid import native
    from minihumanoid.controllers.robot_model import load_robot_model
    from minihumanoid.drivers.actuators import ActuatorTableError
    from minihumanoid.drivers.can_robot import robot_actuator_table
    from minihumanoid.runtime.config import ConfigError, load_config

    if args.config and (args.interface or args.channel):
        raise Refused("give --config or --interface/--channel, not both")
    urdf = actuators = None
    if args.config:
        try:
            config = load_config(args.config)
        except ConfigError as exc:
            raise Refused(f"{args.config}: {exc}") from None
        if not args.bus:
            raise Refused(f"--bus: missing (the buses of {args.config}: {', '.join(config.buses)})")
        if args.bus not in config.buses:
            raise Refused(f"--bus {args.bus}: not a bus of {args.config} ({', '.join(config.buses)})")
        settings = dict(config.buses[args.bus])
        urdf, actuators = config["robot"]["urdf"] or None, config["robot"]["actuators"] or None
    elif args.interface and args.channel:
        settings = _checked_bus(args)
    else:
        raise Refused("the bus: give --config FILE --bus NAME, or --interface and --channel")
    try:
        with native.silenced(2):  # urdfdom prints its parse errors itself, on fd 2
            robot = load_robot_model(urdf)
    except Exception as exc:  # noqa: BLE001 - Pinocchio's parser raises its own kinds
        raise Refused(f"robot.urdf: {' '.join(str(exc).split())[:200]}") from None
    try:
        table = robot_actuator_table(robot, actuators)
    except ActuatorTableError as exc:
        raise Refused(f"the actuator table: {exc}") from None
    name = args.bus or f"{settings['interface']}:{settings['channel']}"
    if args.bus and args.bus not in table.bus_names:
        raise Refused(
            f"--bus {args.bus}: no joint of the actuator table is on it ({', '.join(table.bus_names)})"
        )
    return name, settings, table.on_bus(args.bus) if args.bus else ()


def _checked_bus(args: argparse.Namespace) -> dict[str, Any]:
    """--interface, --channel and --bitrate as python-can settings, judged as a
    configuration's ``[buses.NAME]`` table is (``runtime/config.py``: the interface, the
    bitrate's range; a udp_multicast channel a multicast group, refused outside a private
    network namespace that has only loopback: ``runtime/netns.py``), before the bus is
    locked or opened."""
    from minihumanoid.runtime.config import ConfigError, bus_settings

    name = args.bus or "NAME"
    given = {"interface": args.interface, "channel": args.channel, "bitrate": args.bitrate}
    try:
        return bus_settings(name, given)
    except ConfigError as exc:
        # "buses.NAME.bitrate: ..." -> "--bitrate: ...": the option the value came from
        key, _, what = str(exc).partition(": ")
        option = key.removeprefix(f"buses.{name}.")
        shown = f"--{option}" if option in given else key
        raise Refused(f"{shown}: {what}") from None


def _actuator(on_bus: tuple[Actuator, ...], joint: str, bus: str) -> Actuator:
    for actuator in on_bus:
        if actuator.joint == joint:
            return actuator
    joints = ", ".join(a.joint for a in on_bus) or "none: give --bus"
    raise Refused(f"{joint}: not a joint on bus {bus} (its joints: {joints})")


def _row(answer: Answer, actuator: Actuator | None) -> dict[str, Any]:
    from minihumanoid.drivers.servo_tool import joint_angle_rad

    row: dict[str, Any] = {
        "joint": actuator.joint if actuator else None,
        "servo_id": answer.servo_id,
        "master_id": answer.master_id,
        "model": actuator.model if actuator else None,
        "state": answer.state_name,
        "frame": answer.data.hex().upper(),
    }
    reply = answer.reply
    if reply is not None and actuator is not None:
        row |= {
            "servo_position_rad": round(reply.p_rad, 4),
            "joint_position_rad": round(joint_angle_rad(actuator, reply.p_rad), 4),
            "velocity_rad_s": round(reply.v_rad_s, 3),
            "torque_nm": round(reply.t_nm, 3),
            "t_mos_c": reply.t_mos_c,
            "t_rotor_c": reply.t_rotor_c,
        }
    return row


def _print(rows: list[dict[str, Any]], as_json: bool) -> None:
    if as_json:
        for row in rows:
            print(json.dumps(row))
        return
    columns = [c for c in rows[0] if c != "frame"] if rows else []
    print("  ".join(f"{c:>12}" for c in columns))
    for row in rows:
        print("  ".join(f"{'-' if row.get(c) is None else row[c]!s:>12}" for c in columns))


def run(args: argparse.Namespace) -> int:
    prog = "minihumanoid servo"
    try:
        return _run(args)
    except Refused as exc:
        sys.stderr.write(f"{prog}: error: {exc}\n")
        return EXIT_BAD


def _run(args: argparse.Namespace) -> int:
    import can

    from minihumanoid.drivers import servo_tool
    from minihumanoid.drivers.bus_lock import BusLock, BusOwnedError
    from minihumanoid.drivers.robot_driver import BusOpenError, open_bus

    name, settings, on_bus = _bus_and_table(args)
    timeout_s = args.timeout_ms * 1e-3
    target = None
    if args.action in (*JOINT_ACTIONS, "move"):
        target = _actuator(on_bus, args.joint, name)
    if args.action == "zero" and not args.yes:
        raise Refused(f"zero {args.joint}: sets the servo's zero at its present position; add --yes")
    if args.action == "move":
        try:
            servo_tool.check_target(target, args.target)
        except ValueError as exc:
            raise Refused(str(exc)) from None
    lock = BusLock.of(name, settings)
    try:
        lock.acquire("minihumanoid servo")
    except BusOwnedError as exc:
        raise Refused(f"{exc}: stop it first (the servo tool never commands a bus a daemon drives)") from None
    try:
        try:
            bus = open_bus(name, settings)
        except BusOpenError as exc:
            raise Refused(str(exc)) from None
        try:
            return _act(args, bus, on_bus, target, timeout_s)
        except can.CanError as exc:  # the bus refused a frame (bus-off, a full queue)
            sys.stderr.write(f"minihumanoid servo: bus {name}: {' '.join(str(exc).split())[:200]}\n")
            return EXIT_NO_ANSWER
        finally:
            bus.shutdown()
    finally:
        lock.release()


def _act(
    args: argparse.Namespace,
    bus: Any,
    on_bus: tuple[Actuator, ...],
    target: Actuator | None,
    timeout_s: float,
) -> int:
    """The action on the open, locked bus; the exit code."""
    from minihumanoid.drivers import servo_tool
    from minihumanoid.drivers.mit_protocol import CLEAR_ERROR, DISABLE, ENABLE, SET_ZERO

    by_id = {a.servo_id: a for a in on_bus}
    if args.action == "scan":
        found = servo_tool.scan(bus, args.ids, lambda i: by_id[i].ranges if i in by_id else None, timeout_s)
        if not found:
            sys.stderr.write(
                f"minihumanoid servo: no servo answered on ids {args.ids.start}-{args.ids.stop - 1}\n"
            )
            return EXIT_NO_ANSWER
        _print([_row(answer, by_id.get(answer.servo_id)) for answer in found], args.json)
        return 0
    if args.action == "info":
        chosen = (
            [_actuator(on_bus, joint, args.bus) for joint in args.joints] if args.joints else list(on_bus)
        )
        if not chosen:
            raise Refused("info: give --bus (the table's joints on it are the servos to ask)")
        rows, silent = [], []
        for actuator in chosen:
            try:
                rows.append(_row(servo_tool.special(bus, actuator, DISABLE, timeout_s), actuator))
            except servo_tool.NoAnswer as exc:
                silent.append(str(exc))
        _print(rows, args.json)
        for line in silent:
            sys.stderr.write(f"minihumanoid servo: {line}\n")
        return EXIT_NO_ANSWER if silent else 0
    if args.action == "move":
        try:
            measured, worst = servo_tool.move(bus, target, args.target, args.speed, args.stiffness, timeout_s)
        except ValueError as exc:
            raise Refused(str(exc)) from None
        except servo_tool.NoAnswer as exc:
            sys.stderr.write(f"minihumanoid servo: {exc}\n")  # (then DISABLE was sent until confirmed)
            return EXIT_NO_ANSWER
        result = {"joint": target.joint, "target_rad": args.target, "measured_rad": round(measured, 4),
                  "max_following_error_rad": round(worst, 4), "then": "disabled (limp)"}  # fmt: skip
        print(json.dumps(result) if args.json else " ".join(f"{k} {v}" for k, v in result.items()))
        return 0
    frame = {"enable": ENABLE, "disable": DISABLE, "zero": SET_ZERO, "clear": CLEAR_ERROR}[args.action]
    try:
        answer = servo_tool.special(bus, target, frame, timeout_s)
    except servo_tool.NoAnswer as exc:
        sys.stderr.write(f"minihumanoid servo: {exc}\n")
        return EXIT_NO_ANSWER
    _print([_row(answer, target)], args.json)
    return 0
