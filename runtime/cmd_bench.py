"""``minihumanoid bench ik``: the IK benchmark's command line (the benchmark itself is
``runtime/bench/ik_bench.py``, imported only when it runs)."""

from __future__ import annotations

import argparse
import json
import sys

from minihumanoid.runtime.cli import OneLineErrorParser, positive_int


def add_parser(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="benchmarks against the libraries used today")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", parser_class=OneLineErrorParser)
    bench_sub.required = True
    p = bench_sub.add_parser("ik", help="our IK against pink, placo and mink on the same cases")
    p.add_argument("--ticks", type=positive_int, default=2000, help="ticks per case (default 2000)")
    p.add_argument(
        "--repeat", type=positive_int, default=3, help="runs per case; the fastest is kept (default 3)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run_ik)


def run_ik(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.bench.ik_bench import format_table, run_benchmark

    report = run_benchmark(args.ticks, args.repeat, progress=sys.stderr.isatty())
    print(json.dumps(report, indent=2) if args.json else format_table(report))
    return 0
