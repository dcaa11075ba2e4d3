"""``minihumanoid demo``: the paper's fig6 walk in the kinematic simulation, recorded and
plotted (what ``make demo`` runs)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run fig6 in the kinematic simulation, write the MCAP and the figures")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output directory (default out/demo)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.cmd_sim import print_summary
    from minihumanoid.runtime.lockstep import run_scenario, terminal_progress
    from minihumanoid.runtime.plots import write_figures
    from minihumanoid.sim.scenarios import BUILTIN

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        sys.stderr.write(f"minihumanoid demo: error: --out {out}: exists and is not a directory\n")
        return 2
    scenario = BUILTIN["fig6"]
    recording = out / "fig6.mcap"
    summary = run_scenario(scenario, recording, progress=terminal_progress(scenario.name))
    print_summary(summary)
    figures = write_figures(recording, out)
    print("figures:")
    for figure in figures:
        print(f"  {figure.resolve()}")
    print(f"open {recording.resolve()} in Foxglove (File > Open local file) to browse every topic")
    return 0
