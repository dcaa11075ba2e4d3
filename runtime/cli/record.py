"""``minihumanoid record --out DIR``: the recorder process; ``--salvage FILE`` repairs an
unfinished recording."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from minihumanoid.controllers.params import as_data
from minihumanoid.runtime.cli import (
    float_within,
    output_directory_problem,
    positive_float,
    robot_name,
    zenoh_endpoint,
)
from minihumanoid.runtime.cli.run import prepare_or_exit
from minihumanoid.runtime.config import DaemonConfig
from minihumanoid.runtime.realtime import raise_priority

RECORDER_NICE = -5
# --split-size, MB: a new file already holds ~16 kB (the packaged URDF as an attachment,
# the configuration as metadata), so a split below 0.02 MB would start a file at every
# message; above 1e6 MB (a terabyte) it is no split at all (and 1e308 overflows the count)
SPLIT_SIZE_MB = (0.02, 1e6)


split_size_mb = float_within(*SPLIT_SIZE_MB, " MB")  # argparse type: --split-size


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record the robot's telemetry from Zenoh to MCAP (its own process)")
    p.add_argument("--out", metavar="DIR", help="directory of the recordings")
    p.add_argument(
        "--config", metavar="FILE", help="the daemon's configuration (endpoints, robot name; stored)"
    )
    p.add_argument(
        "--connect",
        action="append",
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help="Zenoh endpoint (default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--robot", type=robot_name, help="robot name (default: the config's, else minihumanoid)")
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh configuration file under the session: TLS, mTLS (default: the config's)",
    )
    p.add_argument(
        "--split-size",
        type=split_size_mb,
        metavar="MB",
        help=f"start a new file after MB megabytes ({SPLIT_SIZE_MB[0]:g} to {SPLIT_SIZE_MB[1]:g})",
    )
    p.add_argument(
        "--split-duration", type=positive_float, metavar="S", help="start a new file after S seconds"
    )
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds")
    p.add_argument("--salvage", metavar="FILE", help="salvage one unfinished recording in place, then exit")
    p.set_defaults(handler=run)


def client_options(options: object, args: argparse.Namespace, prog: str) -> DaemonConfig | None:
    """A telemetry client's settings (the recorder's, the bridge's: ``robot``, ``key_prefix``,
    ``connect``, ``zenoh_config``, ``scene_rate_hz``, ``urdf_path``) from ``--config`` — where
    the daemon listens, its robot — then the flags; the configuration, or None without one.
    Exits 2 with one line on a configuration or Zenoh file that does not hold."""
    from minihumanoid.runtime.zenoh_link import zenoh_config_problem

    config = None
    if args.config:
        # resolved as check-config and run resolve it (the robot it describes too): what
        # they refuse, the recorder and the bridge refuse with the same line
        config, _ = prepare_or_exit(args.config, prog)
        telemetry = config["telemetry"]
        options.robot, options.key_prefix = config.robot_name, telemetry["key_prefix"]
        options.connect = tuple(telemetry["listen"])  # where the daemon listens
        options.zenoh_config = telemetry["zenoh_config"]
        options.scene_rate_hz = telemetry["scene_rate_hz"]
        if config["robot"]["urdf"]:  # the robot the config describes: attached, drawn in 3D
            options.urdf_path = config["robot"]["urdf"]
    if args.robot:
        options.robot = args.robot
    if args.connect:
        options.connect = tuple(args.connect)
    if args.zenoh_config:
        options.zenoh_config = args.zenoh_config
    if options.zenoh_config and (problem := zenoh_config_problem(options.zenoh_config)) is not None:
        sys.stderr.write(f"{prog}: error: --zenoh-config {problem}\n")
        raise SystemExit(2)
    return config


def run(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.recorder import Recorder, RecorderOptions
    from minihumanoid.runtime.telemetry.salvage import NotMcapError, salvage
    from minihumanoid.schema import not_a_regular_file

    if args.salvage:
        problem = not_a_regular_file(args.salvage, "recording")
        if problem:
            sys.stderr.write(f"minihumanoid record: error: --salvage {problem}\n")
            return 2
        try:
            result = salvage(args.salvage)
        except (NotMcapError, OSError) as exc:
            sys.stderr.write(f"minihumanoid record: error: --salvage {exc}\n")
            return 2
        skipped = f", {result.damaged_chunks} damaged chunk(s) skipped" if result.damaged_chunks else ""
        print(
            f"{result.path}: {result.messages} messages salvaged ({result.stopped_at}{skipped}); "
            f"{args.salvage} kept as it was"
        )
        return 0
    if not args.out:
        sys.stderr.write("minihumanoid record: error: --out DIR is required (or --salvage FILE)\n")
        return 2
    options = RecorderOptions(out_dir=Path(args.out))
    config = client_options(options, args, "minihumanoid record")
    # the folder made once every other argument holds: a bad one creates nothing
    if problem := output_directory_problem(options.out_dir):
        sys.stderr.write(f"minihumanoid record: error: --out {args.out}: {problem}\n")
        return 2
    if config is not None:
        options.config_text = config.text
        options.controller_json = json.dumps(as_data(config.controller))
        # every CPU, the loop's too, ahead of ordinary processes: the loop is SCHED_FIFO (an
        # ordinary process never delays it), and off its CPU the recorder shares what the
        # simulated robot leaves with everything else — starved there beside a CPU-bound
        # process, it fell seconds behind and a SIGKILL then lost them
        raise_priority(RECORDER_NICE, "record")
    options.split_size_bytes = None if args.split_size is None else int(args.split_size * 1e6)
    options.split_duration_s = args.split_duration
    stop = []
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda n, f: stop.append(n))
    files = Recorder(options).run(lambda: bool(stop), args.duration)
    for path in files:
        print(path)
    return 0
