"""What a stall of the control loop does to the walk at the limit, in the whole-body lockstep:
at each stall the physics runs on ``--periods`` periods with the servos holding their last
command (``--frozen``: the simulator stopped too, none of that time simulated), then the
controller runs one cycle over the time that passed (up to 3 periods, as the daemon does).

    .venv/bin/python tools/loop_stalls.py fig8 --rate 125 --periods 2 --at 6.5,6.75,7.0
    .venv/bin/python tools/loop_stalls.py fig8 --rate 125 --periods 5 --every 0.5

Prints one JSON line: how long it walked and its fault, if any.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from minihumanoid.controllers.controller import Controller
from minihumanoid.controllers.robot_model import load_robot_model
from minihumanoid.controllers.whole_body_ik import stance_configuration
from minihumanoid.runtime.cycle import PHASES, run_cycle
from minihumanoid.runtime.lockstep import controller_config
from minihumanoid.sim.scenarios import BUILTIN
from minihumanoid.sim.whole_body_plant import PlantOptions, WholeBodyPlant

ELAPSED_CAP_PERIODS = 3  # runtime/daemon.py: a cycle after a skipped deadline spans at most 3


def walk_with_stalls(
    name: str,
    rate_hz: float,
    stalls_s: list[float],
    periods: int,
    frozen: bool,
    cap: int = ELAPSED_CAP_PERIODS,
) -> dict:
    scenario = BUILTIN[name].with_overrides(rate_hz=rate_hz)
    robot = load_robot_model(None)
    config = controller_config(scenario, 0.0)
    dt_s = config.dt_s
    q0 = stance_configuration(robot, scenario.timeline[0].d_z)
    controller = Controller(robot, config, q0)
    plant = WholeBodyPlant(robot, q0, rate_hz, (), PlantOptions(sole_friction=scenario.friction))
    plant.activate()
    io = plant
    stall_cycles = {int(round(t * rate_hz)) for t in stalls_s}
    t_s, fault = 0.0, None
    marks = np.zeros(len(PHASES) + 1, dtype=np.int64)
    try:
        for cycle in range(int(round(scenario.duration_s * rate_hz)) + 1):
            elapsed_s = None
            if cycle in stall_cycles:
                for _ in range(0 if frozen else periods):
                    plant.advance()
                t_s += periods * dt_s
                elapsed_s = min(periods + 1, cap) * dt_s
            command = scenario.command_at(t_s).command()
            period_s = dt_s if elapsed_s is None else elapsed_s
            record = run_cycle(controller, io, command, t_s, period_s, marks)
            plant.advance()
            t_s += dt_s
            fault = record.fault or plant.fault()
            if fault is not None:
                break
    finally:
        plant.close()
    return {"walked_s": round(t_s, 2), "fault": str(fault) if fault else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", choices=sorted(BUILTIN))
    parser.add_argument("--rate", type=float, default=125.0)
    parser.add_argument("--periods", type=int, default=2, help="periods the loop misses at each stall")
    parser.add_argument("--at", default="", help="stall times (s), comma separated")
    parser.add_argument("--every", type=float, default=0.0, help="a stall this often from 3 s on")
    parser.add_argument("--cap", type=int, default=ELAPSED_CAP_PERIODS, help="periods a cycle spans at most")
    parser.add_argument("--frozen", action="store_true", help="the simulator stopped too")
    args = parser.parse_args()
    stalls = [float(x) for x in args.at.split(",") if x]
    if args.every > 0:
        duration = BUILTIN[args.scenario].duration_s
        stalls += [3.0 + k * args.every for k in range(int((duration - 3.0) / args.every))]
    started = time.monotonic()
    result = walk_with_stalls(args.scenario, args.rate, stalls, args.periods, args.frozen, args.cap)
    wall_s = round(time.monotonic() - started, 1)
    print(json.dumps(vars(args) | {"stalls": len(stalls)} | result | {"wall_s": wall_s}))


if __name__ == "__main__":
    main()
