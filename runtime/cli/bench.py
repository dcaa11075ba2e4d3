"""``minihumanoid bench ik``: the IK benchmark's command line (the benchmark itself is
``runtime/bench/ik_bench.py``, imported only when it runs)."""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

from minihumanoid.runtime.cli import OneLineErrorParser, positive_float, positive_float_up_to, positive_int

MAX_WALK_S = 3600.0  # a scenario's longest (sim/scenarios.py); the rings are sized by it


def walk_seconds(text: str) -> float:
    """argparse type: a run's walk, 0.1 s to an hour (judged before anything runs: a
    scenario refuses a shorter or longer one only once the daemon starts)."""
    value = positive_float_up_to(MAX_WALK_S)(text)
    if value < 0.1:
        raise argparse.ArgumentTypeError(f"must be at least 0.1, got {text!r}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="benchmarks against the libraries used today")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", parser_class=OneLineErrorParser)
    bench_sub.required = True
    p = bench_sub.add_parser("ik", help="our IK against pink, placo and mink on the same cases")
    p.add_argument("--ticks", type=positive_int, default=2000, help="ticks per case (default 2000)")
    p.add_argument(
        "--repeat", type=positive_int, default=3, help="runs per case; the fastest is kept (default 3)"
    )
    p.add_argument(
        "--walk",
        metavar="RUN.mcap",
        help="the recording whose IK targets the walk case replays (default: fig6, recorded first)",
    )
    p.add_argument(
        "--placo-venv",
        metavar="DIR",
        help="where placo runs when it cannot beside our Pinocchio (made once; default <venv>/bench-placo)",
    )
    p.add_argument("--no-placo-venv", action="store_true", help="do not make or use an environment for placo")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run_ik)
    loop = bench_sub.add_parser(
        "loop", help="the daemon's full cycle against the in-process robot, real time"
    )
    loop.add_argument(
        "--rate", type=positive_float, action="append", metavar="HZ", help="rate (default 250 and 1000)"
    )
    loop.add_argument(
        "--seconds",
        type=walk_seconds,
        default=20.0,
        metavar="S",
        help="walk per run (default 20, at most 3600)",
    )
    loop.add_argument(
        "--fifo",
        choices=("off", "on", "both"),
        default="both",
        help="SCHED_FIFO (default both; refused: reported)",
    )
    loop.add_argument(
        "--robot", choices=("servos", "pybullet"), default="servos", help="the robot side (default servos)"
    )
    loop.add_argument(
        "--flood",
        action="store_true",
        help="each run twice: quiet, then with another process flooding the command keys",
    )
    loop.add_argument(
        "--pairs",
        type=positive_int,
        default=1,
        metavar="N",
        help="with --flood: N quiet/flooded pairs in turn, summed up by their median ratio beside the "
        "quiet runs' own spread (default 1)",
    )
    loop.add_argument(
        "--spin-us",
        type=float,
        action="append",
        metavar="US",
        help="each run (and empty cycle) once per value: the last US of each period polled, not slept, "
        "the loop pinned to one CPU (realtime.spin_us; default 0; e.g. --spin-us 0 --spin-us 300 pairs them)",
    )
    loop.add_argument(
        "--prewarm-us",
        type=float,
        action="append",
        metavar="US",
        help="each run once per value: a throwaway step of the controller US before each deadline, "
        "warming the caches (realtime.prewarm_us; default the shipped configuration's; 0: none; "
        "e.g. --prewarm-us 0 --prewarm-us 800 pairs them)",
    )
    loop.add_argument(
        "--cpu-latency-us",
        type=int,
        action="append",
        metavar="US",
        help="each run (and empty cycle) once per value: the CPUs' wake-up latency held "
        "(realtime.cpu_latency_us; default the shipped 0: idle CPUs poll; -1: the machine's own; "
        "e.g. --cpu-latency-us -1 --cpu-latency-us 0 pairs them)",
    )
    loop.add_argument(
        "--baseline",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also time an empty cycle on the same clock (the machine's lateness floor) and the least "
        "cycle a Python loop can orchestrate on the same buses (its compute floor; default on)",
    )
    loop.add_argument("--json", action="store_true", help="print one JSON object")
    loop.set_defaults(handler=run_loop)


def run_ik(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.bench.ik_bench import format_table, run_benchmark
    from minihumanoid.runtime.cli.plot import open_recording

    walk = None
    if args.walk is not None:
        walk = open_recording("minihumanoid bench ik", Path(args.walk))
        if walk is None:
            return 2
        if len(walk.messages.get("feet", [])) < 2:
            sys.stderr.write(
                f"minihumanoid bench ik: error: --walk {args.walk}: no walk in it (no feet topic)\n"
            )
            return 2
    from minihumanoid.runtime.bench.placo_venv import default_venv

    placo_venv = None if args.no_placo_venv else Path(args.placo_venv) if args.placo_venv else default_venv()
    report = run_benchmark(
        args.ticks, args.repeat, progress=sys.stderr.isatty(), walk=walk, placo_venv=placo_venv
    )
    print(json.dumps(report, indent=2) if args.json else format_table(report))
    return 0


def run_loop(args: argparse.Namespace) -> int:
    import logging
    import tempfile
    from pathlib import Path

    from minihumanoid.runtime.bench.floor import format_floor, run_orchestration_floor
    from minihumanoid.runtime.bench.loop_bench import (
        bench_config,
        format_baseline,
        format_flood,
        format_table,
        run_loop_bench,
        run_machine_baseline,
    )
    from minihumanoid.runtime.config import ConfigError

    logging.getLogger("minihumanoid").setLevel(logging.ERROR)  # the table says it all
    rates = args.rate or [250.0, 1000.0]
    fifos = {"off": [False], "on": [True], "both": [False, True]}[args.fifo]
    spins = args.spin_us or [0.0]
    for spin in spins:
        if not 0.0 <= spin < min(1e6 / rate for rate in rates):
            sys.stderr.write(f"minihumanoid bench loop: error: --spin-us {spin:g}: not within a period\n")
            return 2
    prewarms = args.prewarm_us or [None]
    for prewarm in prewarms:
        if prewarm is not None and not 0.0 <= prewarm < min(1e6 / rate for rate in rates):
            sys.stderr.write(
                f"minihumanoid bench loop: error: --prewarm-us {prewarm:g}: not within a period\n"
            )
            return 2
    latencies = args.cpu_latency_us or [None]
    for latency in latencies:
        if latency is not None and not -1 <= latency <= 1_000_000:
            sys.stderr.write(
                f"minihumanoid bench loop: error: --cpu-latency-us {latency}: not within [-1, 1000000]\n"
            )
            return 2
    if args.pairs > 1 and not args.flood:
        sys.stderr.write("minihumanoid bench loop: error: --pairs needs --flood\n")
        return 2
    for rate in rates:  # the daemon's configuration at each rate, checked before anything runs
        try:
            bench_config(rate, False, Path("bench-walk.toml"))
        except ConfigError as exc:  # (out of the loop's range, or a bus over its budget)
            sys.stderr.write(f"minihumanoid bench loop: error: --rate {rate:g}: {exc}\n")
            return 2
    results, baselines, floors = [], [], []
    with tempfile.TemporaryDirectory() as workdir:
        for rate in rates:
            for fifo in fifos:
                for spin, latency in itertools.product(spins, latencies):
                    scheduling = f"SCHED_FIFO {'on' if fifo else 'off'}, spin {spin:g} us"
                    if latency is not None:
                        scheduling += f", wake-up latency {latency} us"
                    what = f"{rate:g} Hz, {scheduling}, {args.seconds:g} s"
                    if args.baseline:
                        if sys.stderr.isatty():
                            sys.stderr.write(f"bench loop: empty cycle, {what}\n")
                        baselines.append(run_machine_baseline(rate, args.seconds, fifo, spin, latency))
                        if sys.stderr.isatty():
                            sys.stderr.write(f"bench loop: the least Python cycle, {what}\n")
                        floors.append(run_orchestration_floor(rate, args.seconds, fifo, spin, latency))
                    if sys.stderr.isatty():
                        sys.stderr.write(f"bench loop: {what}\n")
                    for prewarm, flood in itertools.product(
                        prewarms, (False, True) * args.pairs if args.flood else (False,)
                    ):
                        if sys.stderr.isatty() and (flood or prewarm is not None):
                            also = "" if prewarm is None else f", prewarm {prewarm:g} us"
                            also += ", another process flooding the commands" if flood else ""
                            sys.stderr.write(f"bench loop: {what}{also}\n")
                        run = (rate, args.seconds, fifo, Path(workdir), args.robot, flood, spin, latency)
                        results.append(run_loop_bench(*run, prewarm))
    if args.json:
        report = {
            "runs": [r.as_dict() for r in results],
            "machine": [b.as_dict() for b in baselines],
            "floor": [f.as_dict() for f in floors],
        }
        print(json.dumps(report, indent=2))
    else:
        print(format_table(results))
        if args.flood:
            print(format_flood(results))
        if baselines:
            print(format_baseline(baselines))
            print(format_floor(floors, results))
    return 0
