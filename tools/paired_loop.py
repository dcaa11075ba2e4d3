"""A paired comparison of the control loop: this checkout against another commit, in one run.

    .venv/bin/python tools/paired_loop.py REV [--runs N] [--seconds S]

Checks REV out beside this tree (``git worktree``, under a temporary folder) and alternates,
``--runs`` times, each tree's ``bench loop --rate 250 --fifo off --no-baseline`` (the daemon
against the in-process servos on ``virtual`` buses) and its ``sim fig6`` (kinematic) and
``sim fig10 --duration 4`` (whole body), each in a fresh interpreter with that tree's package
first on ``sys.path``. Also times the controller cycle alone (fig6's walk on the kinematic robot:
no CAN, no telemetry) beside a fixed pure-Python workload. Prints each run's cycle p50 and
its ratio to that workload, the loop's compute (excluding python-can's own send/recv)
p50 / p99, python-can's share, the phases, and the simulations' real-time factors, then the
ratios of the medians: a speed-up measured in the same minutes on the same machine.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

from trees import trees_beside

# the controller cycle alone: fig6's controller and walk on the kinematic robot (no CAN, no
# telemetry), each cycle timed, beside a fixed pure-Python workload timed in the same
# process (the machine's speed of the moment); written out, both trees run the same code
CYCLE = r"""
import gc, json, statistics, sys, time
from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.controllers.whole_body_ik import stance_configuration
try:  # the pure step (controllers/controller.py) and the loop's run_cycle with its period
    import numpy as np
    from minihumanoid.controllers.controller import Controller
    from minihumanoid.runtime.cycle import PHASES, run_cycle
    MARKS = np.zeros(len(PHASES) + 1, dtype=np.int64)
except ImportError:  # a tree from before it
    from minihumanoid.runtime.cycle import Controller, run_cycle
    MARKS = None
from minihumanoid.runtime.lockstep import controller_config
from minihumanoid.sim.kinematic import KinematicRobot
from minihumanoid.sim.scenarios import BUILTIN

def reference_us():
    started = time.perf_counter_ns()
    total = 0
    for i in range(20000):
        total += i * i % 7
    return (time.perf_counter_ns() - started) * 1e-3

scenario = BUILTIN["fig6"]
robot = default_robot_model()
config = controller_config(scenario)
q0 = stance_configuration(robot, scenario.timeline[0].d_z)
ctrl = Controller(robot, config, q0)
io = KinematicRobot(robot, q0) if MARKS is not None else KinematicRobot(robot, q0, config.dt_s)
reference = [reference_us()]
gc.disable()
times = []
for cycle in range(2501):
    command = scenario.command_at(cycle * config.dt_s).command()
    started = time.perf_counter_ns()
    if MARKS is None:
        run_cycle(ctrl, io, command, cycle)
    else:
        run_cycle(ctrl, io, command, cycle * config.dt_s, config.dt_s, MARKS)
    times.append((time.perf_counter_ns() - started) * 1e-3)
reference.append(reference_us())
p50 = statistics.median(times)
print(json.dumps({"cycle_p50": p50, "cycle_ratio": p50 / statistics.median(reference)}))
"""


def cli(tree_path: Path, *args: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(tree_path)}
    command = [sys.executable, "-m", "minihumanoid.runtime.cli", *args]
    return subprocess.run(
        command, env=env, capture_output=True, text=True, check=True, cwd=tree_path.parent
    ).stdout


def measure(tree_path: Path, seconds: float, out: Path) -> dict:
    loop = json.loads(
        cli(tree_path, *f"bench loop --rate 250 --seconds {seconds} --fifo off --no-baseline --json".split())
    )
    timing = loop["runs"][0]["timing_us"]
    env = {**os.environ, "PYTHONPATH": str(tree_path)}
    cycle = json.loads(
        subprocess.run(
            [sys.executable, "-c", CYCLE],
            env=env,
            capture_output=True,
            text=True,
            check=True,
            cwd=tree_path.parent,
        ).stdout
    )
    factors = {}
    for scenario, extra in (("fig6", ()), ("fig10", ("--duration", "4"))):
        text = cli(tree_path, "sim", scenario, *extra, "--out", str(out / f"{scenario}.mcap"))
        factors[scenario] = float(re.search(r"\(([\d.]+)x real time", text).group(1))
    phases = {k[:-3]: round(v["p50"]) for k, v in timing.items() if k.endswith("_us") and "p50" in v}
    return {
        **cycle,
        "compute_p50": timing["compute_us"]["p50"],
        "compute_p99": timing["compute_us"]["p99"],
        "python_can_p50": timing["python_can_us"]["p50"],
        "phases_p50": phases,
        "fig6_x": factors["fig6"],
        "fig10_x": factors["fig10"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the commit to compare this tree with")
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    with trees_beside([args.rev]) as (tmp_path, trees):
        results: dict[str, list[dict]] = {name: [] for name in trees}
        for run in range(args.runs):
            order = list(trees) if run % 2 == 0 else list(reversed(trees))
            for name in order:
                out = tmp_path / f"out-{name.replace('/', '_')}-{run}"
                out.mkdir()
                result = measure(trees[name], args.seconds, out)
                results[name].append(result)
                print(f"{name:>12} run {run}: {json.dumps(result)}", flush=True)
        medians = {
            name: {k: statistics.median(r[k] for r in runs) for k in runs[0] if k != "phases_p50"}
            for name, runs in results.items()
        }
        this, that = medians["this"], medians[args.rev]
        for key in this:
            ratio = this[key] / that[key]
            print(f"{key:>16}: this {this[key]:8.1f}  {args.rev} {that[key]:8.1f}  ratio {ratio:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
