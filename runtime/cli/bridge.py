"""``minihumanoid bridge``: a running robot live in Foxglove (runtime/bridge.py)."""

from __future__ import annotations

import argparse
import signal
import sys

from minihumanoid.runtime.cli import positive_float, robot_name, zenoh_endpoint
from minihumanoid.runtime.cli.record import client_options

PROG = "minihumanoid bridge"


def port_number(text: str) -> int:
    """argparse type: a TCP port, 0 (one the system chooses) to 65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be within [0, 65535], got {text!r}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bridge", help="a Foxglove WebSocket server for a running robot: live view and Teleop velocity"
    )
    p.add_argument("--config", metavar="FILE", help="the daemon's configuration (endpoints, robot, limits)")
    p.add_argument(
        "--connect",
        action="append",
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help="Zenoh endpoint (default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--robot", type=robot_name, help="robot name (default: the config's, else minihumanoid)")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh configuration file under the session")
    p.add_argument(
        "--host", default="127.0.0.1", help="address the WebSocket server binds (default 127.0.0.1)"
    )
    p.add_argument("--port", type=port_number, default=8765, help="its port (default 8765; 0: any free one)")
    p.add_argument(
        "--allow-network",
        action="store_true",
        help="bind beyond loopback: whoever reaches the port can watch and steer the robot",
    )
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.bridge import Bridge, BridgeOptions
    from minihumanoid.runtime.commands import CommandLimits
    from minihumanoid.runtime.config import is_loopback_host

    if not args.allow_network and not is_loopback_host(args.host):
        sys.stderr.write(
            f"{PROG}: error: --host {args.host} is not loopback: anyone who reaches it could steer the "
            "robot (add --allow-network to mean it)\n"
        )
        return 2
    options = BridgeOptions(host=args.host, port=args.port)
    config = client_options(options, args, PROG)
    if config is not None:
        options.limits = CommandLimits.from_config(config["commands"])
    bridge = Bridge(options)
    try:
        port = bridge.start()
    except RuntimeError as exc:  # the SDK's bind error (the port in use, the address not ours)
        sys.stderr.write(f"{PROG}: error: --host {args.host} --port {args.port}: {exc}\n")
        return 2
    print(
        f"bridge: ws://{args.host}:{port} (robot {options.robot}, Zenoh via {', '.join(options.connect)}); "
        f"Teleop: publish a Twist on {' or '.join(bridge.teleop_topics)}",
        flush=True,
    )
    stop = []
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda n, f: stop.append(n))
    counters = bridge.run(lambda: bool(stop), args.duration)
    rejected = sum(counters.rejected.values())
    print(
        f"bridge: {counters.forwarded} telemetry messages served ({rejected} not telemetry), "
        f"{counters.teleop_sent} velocity commands sent, {counters.teleop_rejected} rejected"
    )
    return 0
