"""``minihumanoid cmd velocity|height|mode``: send one command to the daemon over Zenoh and
report its answer (the daemon replies on ``telemetry/command_reply`` to a command whose put
carries a request id as its attachment)."""

from __future__ import annotations

import argparse
import json
import sys
import time

from minihumanoid.runtime.cli import (
    finite_float,
    positive_float,
    positive_float_up_to,
    robot_name,
    zenoh_endpoint,
)
from minihumanoid.runtime.commands import DAEMON_MODES
from minihumanoid.runtime.telemetry.types import DEFAULT_ROBOT_NAME, KEY_PREFIX


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("cmd", help="send a command to the daemon (velocity, height, mode)")
    p.add_argument(
        "--connect",
        action="append",
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help="Zenoh endpoint (default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--zenoh-config", metavar="FILE", help="a Zenoh configuration file under the session: TLS, mTLS"
    )
    p.add_argument("--robot", type=robot_name, default=DEFAULT_ROBOT_NAME, help="robot name")
    p.add_argument("--prefix", type=robot_name, default=KEY_PREFIX, help="key prefix")
    p.add_argument(
        "--timeout",
        type=positive_float_up_to(3600.0),
        default=5.0,
        metavar="S",
        help="wait this long for the daemon, then for its answer (default 5)",
    )
    which = p.add_subparsers(dest="what", metavar="COMMAND", required=True)
    velocity = which.add_parser("velocity", help="walking velocity")
    velocity.add_argument("--vx", type=finite_float, default=0.0, help="m/s")
    velocity.add_argument("--vy", type=finite_float, default=0.0, help="m/s")
    velocity.add_argument("--yaw-rate", type=finite_float, default=0.0, help="rad/s")
    height = which.add_parser("height", help="COM height d_z")
    height.add_argument("d_z", type=positive_float, help="m (> 0; the daemon holds it to its limits)")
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
    """Send one command and report the daemon's answer: 0 when it was accepted; 1, one
    line, when no daemon of that robot is alive (nothing is sent), when it rejected the
    command (with its reason) or did not answer within ``--timeout``."""
    import uuid

    import msgspec
    import zenoh

    from minihumanoid.runtime.telemetry.types import CommandReply
    from minihumanoid.runtime.zenoh_link import (
        close_session,
        command_key,
        liveliness_key,
        open_session,
        telemetry_key,
        zenoh_config_problem,
    )

    prog = "minihumanoid cmd"
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    if args.zenoh_config and (problem := zenoh_config_problem(args.zenoh_config)) is not None:
        sys.stderr.write(f"{prog}: error: --zenoh-config {problem}\n")
        return 2
    session = open_session((), connect, args.zenoh_config)
    try:
        # the reply subscription first: declared before the liveliness query on the same link,
        # it is known to the daemon by the time the query is answered
        replies = session.declare_subscriber(
            telemetry_key(args.prefix, args.robot, "command_reply"), zenoh.handlers.FifoChannel(64)
        )
        alive_key = liveliness_key(args.prefix, args.robot)
        asked_until = time.monotonic() + args.timeout
        alive = False
        while not alive and time.monotonic() < asked_until:  # asked again until the link is up
            answers = session.liveliness().get(alive_key, timeout=0.25)
            alive = any(answer.ok is not None for answer in answers)
            if not alive:
                time.sleep(0.05)
        if not alive:
            sys.stderr.write(
                f"{prog}: error: no daemon alive for robot {args.robot!r} (no {alive_key} token via "
                f"{', '.join(connect)}); nothing sent\n"
            )
            return 1
        key = command_key(args.prefix, args.robot, args.what)
        payload = json.dumps(payload_of(args))
        request = uuid.uuid4().hex
        session.put(key, payload.encode(), attachment=request.encode())
        decoder = msgspec.json.Decoder(CommandReply)
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline:
            sample = replies.try_recv()
            if sample is None:
                time.sleep(0.01)  # a person's command: 10 ms of latency is nothing
                continue
            reply = decoder.decode(sample.payload.to_bytes())
            if reply.request != request:
                continue  # another cmd's answer
            if reply.accepted:
                print(f"{key} {payload}: accepted")
                return 0
            sys.stderr.write(f"{prog}: error: rejected by the daemon: {reply.reason}\n")
            return 1
        sys.stderr.write(f"{prog}: error: {key}: no answer from the daemon within {args.timeout:g} s\n")
        return 1
    finally:
        close_session(session)
