"""``minihumanoid check-config FILE`` and ``minihumanoid run --config FILE``: the daemon."""

from __future__ import annotations

import argparse
import json
import signal
import sys

from minihumanoid.runtime.config import ConfigError, DaemonConfig, load_config

EXIT_CONFIG = 2
EXIT_FAULT = 1


def add_parser(sub: argparse._SubParsersAction) -> None:
    check = sub.add_parser("check-config", help="validate a daemon configuration (exit 2 naming the bad key)")
    check.add_argument("config", metavar="FILE", help="configuration TOML")
    check.set_defaults(handler=run_check)
    run = sub.add_parser("run", help="the daemon: fixed-rate loop on the configured CAN buses")
    run.add_argument("--config", required=True, metavar="FILE", help="configuration TOML")
    run.add_argument("--json", action="store_true", help="print the run's summary (timing) as JSON at exit")
    run.set_defaults(handler=run_daemon)


def load_or_exit(path: str, prog: str) -> DaemonConfig:
    """The validated configuration, or exit 2 with one line naming the key."""
    try:
        return load_config(path)
    except ConfigError as exc:
        sys.stderr.write(f"{prog}: error: {path}: {exc}\n")
        raise SystemExit(EXIT_CONFIG) from None


def run_check(args: argparse.Namespace) -> int:
    config = load_or_exit(args.config, "minihumanoid check-config")
    buses = ", ".join(f"{name} ({s['interface']} {s['channel']})" for name, s in config.buses.items())
    print(f"{args.config}: ok — robot {config.robot_name}, {config.rate_hz:g} Hz, buses {buses}")
    return 0


def run_daemon(args: argparse.Namespace) -> int:
    config = load_or_exit(args.config, "minihumanoid run")
    from minihumanoid.runtime.daemon import Daemon
    from minihumanoid.sim.scenarios import ScenarioError, resolve_scenario

    scenario = None
    if config["commands"]["source"] == "scenario":
        try:
            scenario = resolve_scenario(config["commands"]["scenario"])
        except ScenarioError as exc:
            sys.stderr.write(f"minihumanoid run: error: {args.config}: commands.scenario: {exc}\n")
            return EXIT_CONFIG
    daemon = Daemon(config)
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, daemon.request_stop)
    result = daemon.run(scenario)
    if args.json:
        print(
            json.dumps(
                {
                    "reason": result.reason,
                    "fault_code": None if result.fault is None else str(result.fault.code),
                    "cycles": result.cycles,
                    "overruns": result.overruns,
                    "timing": result.timing,
                }
            )
        )
    else:
        t = result.timing
        print(
            f"{result.reason}: {result.cycles} cycles, {result.overruns} overruns; lateness p99 "
            f"{t['lateness_us']['p99']:.0f} us, compute p99 {t['total_us']['p99']:.0f} us"
        )
    return 0 if result.exit_code == 0 else EXIT_FAULT
