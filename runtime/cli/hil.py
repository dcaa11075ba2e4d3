"""``minihumanoid hil --config FILE``: the PyBullet robot in real time on the configured CAN
channels, as its own process."""

from __future__ import annotations

import argparse
import signal
import sys

from minihumanoid.runtime.cli import positive_float
from minihumanoid.runtime.cli.run import prepare_or_exit
from minihumanoid.runtime.cli.sim import add_inject_argument
from minihumanoid.sim.faults import targets_problem, times_problem


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hil", help="hardware in the loop: the PyBullet robot on the configured CAN channels")
    p.add_argument("--config", required=True, metavar="FILE", help="configuration TOML (the daemon's)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S simulated seconds")
    add_inject_argument(p, "inject a fault S seconds after the release from the gantry")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    config, _ = prepare_or_exit(args.config, "minihumanoid hil")  # what check-config and run refuse
    if args.inject:  # each fault's joint or bus is the configured robot's, before anything opens
        from minihumanoid.controllers.robot_model import load_robot_model
        from minihumanoid.drivers.actuators import load_actuator_table

        joints = load_robot_model(config["robot"]["urdf"] or None).joint_names
        buses = load_actuator_table(config["robot"]["actuators"] or None).bus_names
        problem = targets_problem(args.inject, joints, buses)
        if problem is None and args.duration is not None:  # (a fault after the run never fires)
            problem = times_problem(args.inject, args.duration)
        if problem is not None:
            sys.stderr.write(f"minihumanoid hil: error: --inject: {problem}\n")
            return 2
    from minihumanoid.drivers.robot_driver import BusOpenError  # (the CLI's start imports no bus)
    from minihumanoid.runtime.hil import run_hil

    stop = []
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda n, f: stop.append(n))
    try:
        status = run_hil(config, args.duration, lambda: bool(stop), tuple(args.inject))
    except BusOpenError as exc:  # (as run says it: one line, exit 1)
        sys.stderr.write(f"minihumanoid hil: error: {exc}\n")
        return 1
    print(status.describe(), flush=True)
    return 0
