"""What stalls do to a whole-body walk: one scenario run in lockstep with the same stalls
begun at several phases of the walk (``[[stalls]]`` of sim/scenarios.py: of the loop,
the robot holding its last command, or of the robot side, the loop going on unanswered),
two runs at a time, and whether each walked to its end.

    .venv/bin/python tools/stalls.py fig8 --side robot --length-ms 40 --count 6 --every-ms 65
    .venv/bin/python tools/stalls.py fig8 --side loop --length-ms 60 --count 6 --every-ms 100 \\
        --from 10 --phases 8 --spacing 0.041

Prints one line per run (the first stall's start, and the fall or fault that ended it)
and the tally; the runs' recordings are kept in a temporary folder only while they run.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from minihumanoid.runtime.lockstep import run_scenario
from minihumanoid.sim.scenarios import BUILTIN, ScenarioError


def walk(name: str, stall: dict, duration_s: float | None, folder: str) -> tuple[float, str | None, float]:
    """One run: (the first stall's start, its fault or None, the simulated time it reached)."""
    base = BUILTIN[name]
    scenario = base.with_overrides(duration_s=duration_s, stalls=[stall])
    summary = run_scenario(scenario, Path(folder) / f"{stall['t']:.3f}.mcap", recording_process=False)
    return stall["t"], None if summary.fault is None else str(summary.fault), summary.sim_s


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", choices=sorted(n for n, s in BUILTIN.items() if s.dynamics == "pybullet"))
    parser.add_argument("--side", choices=("loop", "robot"), required=True)
    parser.add_argument("--length-ms", type=float, required=True)
    parser.add_argument("--count", type=int, default=1)
    parser.add_argument("--every-ms", type=float, default=1000.0)
    parser.add_argument("--from", dest="from_s", type=float, default=3.0, help="the first phase's start (s)")
    parser.add_argument("--phases", type=int, default=8, help="starts tried")
    parser.add_argument("--spacing", type=float, default=0.041, help="s between the starts tried")
    parser.add_argument(
        "--walk-after", type=float, default=3.0, help="s the runs go on after the first stall"
    )
    args = parser.parse_args()
    starts = [round(args.from_s + k * args.spacing, 3) for k in range(args.phases)]
    stalls = [
        {
            "t": t,
            "side": args.side,
            "length_ms": args.length_ms,
            "count": args.count,
            "every_ms": args.every_ms,
        }
        for t in starts
    ]
    duration_s = min(BUILTIN[args.scenario].duration_s, starts[-1] + args.walk_after)
    try:  # checked once, before any run: a bad stall is one line
        BUILTIN[args.scenario].with_overrides(duration_s=duration_s, stalls=stalls[:1])
    except ScenarioError as exc:
        print(f"stalls: {exc}", file=sys.stderr)
        return 2
    started, walked = time.monotonic(), 0
    with tempfile.TemporaryDirectory() as folder, ProcessPoolExecutor(2) as pool:
        runs = [pool.submit(walk, args.scenario, s, duration_s, folder) for s in stalls]
        for run in runs:
            t, fault, reached_s = run.result()
            walked += fault is None
            print(
                f"stalls from {t:.3f} s: "
                + ("walked on" if fault is None else f"{fault} at {reached_s:.2f} s")
            )
    print(
        f"{walked} of {len(stalls)} walked on ({args.side}: {args.count} x {args.length_ms:g} ms every "
        f"{args.every_ms:g} ms; {time.monotonic() - started:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
