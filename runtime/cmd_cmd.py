"""``minihumanoid cmd velocity|height|mode``: send one command to the daemon over Zenoh."""

from __future__ import annotations

import argparse
import json
import time

from minihumanoid.runtime.cli import finite_float, robot_name
from minihumanoid.runtime.commands import DAEMON_MODES


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("cmd", help="send a command to the daemon (velocity, height, mode)")
    p.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint (default tcp/127.0.0.1:7447)"
    )
    p.add_argument("--robot", type=robot_name, default="minihumanoid", help="robot name")
    p.add_argument("--prefix", type=robot_name, default="minihumanoid", help="key prefix")
    which = p.add_subparsers(dest="what", metavar="COMMAND", required=True)
    velocity = which.add_parser("velocity", help="walking velocity")
    velocity.add_argument("--vx", type=finite_float, default=0.0, help="m/s")
    velocity.add_argument("--vy", type=finite_float, default=0.0, help="m/s")
    velocity.add_argument("--yaw-rate", type=finite_float, default=0.0, help="rad/s")
    height = which.add_parser("height", help="COM height d_z")
    height.add_argument("d_z", type=finite_float, help="m")
    mode = which.add_parser("mode", help="walk, stand or stop")
    mode.add_argument("mode", choices=DAEMON_MODES)
    p.set_defaults(handler=run)


def payload_of(args: argparse.Namespace) -> dict:
    if args.what == "velocity":
        return {"vx": args.vx, "vy": args.vy, "yaw_rate": args.yaw_rate}
    if args.what == "height":
        return {"d_z": args.d_z}
    return {"mode": args.mode}


def run(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.zenoh_link import command_key, open_session

    session = open_session((), args.connect or ["tcp/127.0.0.1:7447"])
    try:
        time.sleep(0.3)  # let the session reach the daemon before the put
        key = command_key(args.prefix, args.robot, args.what)
        session.put(key, json.dumps(payload_of(args)).encode())
        print(f"{key} {json.dumps(payload_of(args))}")
    finally:
        session.close()
    return 0
