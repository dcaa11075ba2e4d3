"""``minihumanoid check-config FILE`` and ``minihumanoid run --config FILE``: the daemon."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from typing import TYPE_CHECKING

from minihumanoid.runtime.config import ConfigError, DaemonConfig, check_robot, load_config
from minihumanoid.schema import shown_path

if TYPE_CHECKING:
    from minihumanoid.sim.scenarios import Scenario

EXIT_CONFIG = 2
EXIT_FAULT = 1


def add_parser(sub: argparse._SubParsersAction) -> None:
    check = sub.add_parser("check-config", help="validate a daemon configuration (exit 2 naming the bad key)")
    check.add_argument("config", metavar="FILE", nargs="?", help="configuration TOML")
    check.add_argument(
        "--schema",
        nargs="?",
        const="config",
        choices=("config", "scenario"),
        help="print the JSON Schema of a configuration (default) or a scenario file, for editors",
    )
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
        _refuse(prog, path, str(exc))


def _refuse(prog: str, path: str, problem: str) -> None:
    """One line, the file's path first (once), and exit 2."""
    shown = shown_path(path)
    where = "" if problem.startswith(shown) else f"{shown}: "
    sys.stderr.write(f"{prog}: error: {where}{problem}\n")
    raise SystemExit(EXIT_CONFIG)


def prepare_or_exit(path: str, prog: str) -> tuple[DaemonConfig, Scenario | None]:
    """Everything ``run`` needs resolved before it opens anything — the configuration, the
    robot it describes (``check_robot``) and the scenario it plays — or exit 2 with one line
    naming the key. ``check-config`` and ``run`` both call this: what one accepts, so does
    the other."""
    from minihumanoid.sim.scenarios import ScenarioError, resolve_scenario

    config = load_or_exit(path, prog)
    try:
        check_robot(config)
    except ConfigError as exc:
        _refuse(prog, path, str(exc))
    scenario = None
    if config["commands"]["source"] == "scenario":
        try:
            scenario = resolve_scenario(config["commands"]["scenario"])
        except ScenarioError as exc:
            _refuse(prog, path, f"commands.scenario: {exc}")
    return config, scenario


def run_check(args: argparse.Namespace) -> int:
    if args.schema:
        from minihumanoid.schema import json_schema

        if args.schema == "config":
            from minihumanoid.runtime.config_schema import ConfigFile as document
        else:
            from minihumanoid.sim.scenarios import ScenarioFile as document
        print(json.dumps(json_schema(document), indent=2))
        return 0
    if args.config is None:
        sys.stderr.write("minihumanoid check-config: error: give a configuration FILE (or --schema)\n")
        return EXIT_CONFIG
    config, scenario = prepare_or_exit(args.config, "minihumanoid check-config")
    buses = ", ".join(f"{name} ({s['interface']} {s['channel']})" for name, s in config.buses.items())
    plays = f", scenario {scenario.name} ({scenario.duration_s:g} s)" if scenario is not None else ""
    print(f"{args.config}: ok — robot {config.robot_name!r}, {config.rate_hz:g} Hz, buses {buses}{plays}")
    return 0


def run_daemon(args: argparse.Namespace) -> int:
    config, scenario = prepare_or_exit(args.config, "minihumanoid run")
    from minihumanoid.runtime.daemon import Daemon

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
                    "held_cycles": result.held_cycles,
                    "timing": result.timing,
                }
            )
        )
    else:
        t = result.timing
        print(
            f"{result.reason}: {result.cycles} cycles, {result.overruns} overruns, "
            f"{result.held_cycles} held; lateness p99 {t['lateness_us']['p99']:.0f} us, "
            f"compute p99 {t['total_us']['p99']:.0f} us"
        )
    return 0 if result.exit_code == 0 else EXIT_FAULT
