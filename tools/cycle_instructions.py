"""Instructions a cycle costs, counted by valgrind: a measure of the code that the machine's
speed does not move.

    .venv/bin/python tools/cycle_instructions.py [REV ...] [--workload controller|can|can-floor]

This machine's speed moves by up to 3x within minutes (another tenant on the host), so a
change of 5 % in a cycle's time is lost in the spread of any timed run. Counted
instructions are not: each workload runs under ``valgrind --tool=cachegrind`` twice, for
``--short`` and ``--long`` cycles, and the difference over the extra cycles is the
instructions of one cycle (the imports and the set-up cancel out), to the instruction from
one run to the next (hash seed fixed, BLAS and OpenMP single-threaded). It is not time: a
cache miss costs more than an instruction, and the loop's cycle wakes to cold caches. It
says what a change did to the work itself.

``--footprint`` counts what the cold caches cost instead: before each cycle the run sweeps
a buffer twice the simulated last-level cache (``LL_BYTES``), as the loop's sleep, the
other processes and python-can's own calls do to it, and cachegrind's cache simulation
counts the cache lines the cycle then has to fetch (last-level misses, code and data; the
sweep's own lines, counted by the same run without the cycle, subtracted). After a sleep
the loop's cycle costs about its misses times the latency of the memory it fetches from,
so a change that touches less memory is faster in the loop even when it executes more.

Workloads, each in a fresh interpreter with the tree's package first on ``sys.path``:

* ``controller``: fig6's controller cycle on the kinematic robot (``run_cycle``; no CAN,
  no telemetry), its walk at the limit;
* ``can``: a cycle of the CAN exchange, ``RobotDriver.send_rows`` then ``collect`` over
  python-can ``virtual`` buses, every servo of the actuator table answering and the IMU's
  three frames (python-can's own calls included: the same code in every tree);
* ``can-floor``: the same frames through python-can's calls alone, no driver; with both,
  the table adds ``can - floor``, the driver's own instructions.

Each REV is checked out beside this tree (``git worktree``) and counted the same way;
the table gives each tree's count and its ratio to this tree's.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from trees import trees_beside

CONTROLLER = r"""
import gc, os
import numpy as np
from minihumanoid.controllers.controller import Controller
from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.controllers.whole_body_ik import stance_configuration
from minihumanoid.runtime.cycle import PHASES, run_cycle
from minihumanoid.runtime.lockstep import controller_config
from minihumanoid.sim.kinematic import KinematicRobot
from minihumanoid.sim.scenarios import BUILTIN

scenario = BUILTIN["fig6"]
robot = default_robot_model()
config = controller_config(scenario)
q0 = stance_configuration(robot, scenario.timeline[0].d_z)
ctrl = Controller(robot, config, q0)
io = KinematicRobot(robot, q0)
marks = np.zeros(len(PHASES) + 1, dtype=np.int64)
gc.disable()
for cycle in range(int(os.environ["CYCLES"])):
    command = scenario.command_at(cycle * config.dt_s).command()
    run_cycle(ctrl, io, command, cycle * config.dt_s, config.dt_s, marks)
"""

CAN = r"""
import gc, os, uuid
import can
import numpy as np
from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.drivers.can_robot import robot_actuator_table
from minihumanoid.drivers.imu_frame import ImuSample, encode_imu
from minihumanoid.drivers.mit_protocol import ServoReply, encode_reply
from minihumanoid.drivers.robot_driver import RobotDriver

table = robot_actuator_table(default_robot_model())
host, far = {}, {}
for name in table.bus_names:
    channel = f"instructions-{uuid.uuid4().hex[:8]}"
    host[name] = can.Bus(interface="virtual", channel=channel)
    far[name] = can.Bus(interface="virtual", channel=channel)
driver = RobotDriver(table, host)
replies = []
for a in table.actuators:
    data = encode_reply(ServoReply(a.servo_id, 1, 0.05, 0.0, 0.0, 30, 30), a.ranges)
    replies.append((far[a.bus], can.Message(arbitration_id=a.master_id, is_extended_id=False, data=data)))
imu = []
if table.imu is not None:
    sample = ImuSample(np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 9.81]), 0, 0)
    for frame_id, data in encode_imu(sample, table.imu.base_id):
        message = can.Message(arbitration_id=frame_id, is_extended_id=False, data=data)
        imu.append((far[table.imu.bus], message))
FLOOR = False  # True: python-can's calls alone, the same frames (the can-floor workload)
commands = [(host[a.bus], can.Message(arbitration_id=a.servo_id, is_extended_id=False, dlc=8))
            for a in table.actuators]
for _, message in commands:
    message.data = bytes(8)  # immutable, as the driver sends them (a bytearray is deep-copied)
driver.expect_enabled(True)
gc.disable()
for cycle in range(int(os.environ["CYCLES"])):
    if FLOOR:
        for bus in host.values():  # the drain before the send
            bus.recv(0.0)
        for bus, message in commands:
            bus.send(message, timeout=0.0)
    else:
        driver.send_rows()
    for bus in far.values():  # the servos take their commands
        while bus.recv(0.0) is not None:
            pass
    for bus, message in replies:
        bus.send(message)
    for bus, message in imu:
        message.data[6] = cycle & 0xFF  # the sample's sequence counter
        bus.send(message)
    if FLOOR:
        for bus in host.values():
            while bus.recv(0.0) is not None:
                pass
    else:
        driver.collect(None)
        driver.take_can_ns()
assert not driver.faults, driver.faults
"""

# can-floor: the can workload's python-can calls alone (every frame sent and received, no
# driver): what the can workload's count minus it leaves is the driver's own
WORKLOADS = {"controller": CONTROLLER, "can": CAN, "can-floor": CAN.replace("FLOOR = False", "FLOOR = True")}
# --footprint: the simulated caches (an EPYC core's L1s; a small last level, so that a sweep
# of twice its size is quick under valgrind) and the sweep before each cycle
CACHES = ("--I1=32768,8,64", "--D1=32768,8,64", "--LL=1048576,16,64")
LL_BYTES = 1 << 20
SWEEP = f"""
_sweep = __import__("numpy").zeros({2 * LL_BYTES // 8})
def _cold():
    _sweep.__iadd__(1.0)  # every line of twice the last level read and written: caches cold
"""
LOOP = 'for cycle in range(int(os.environ["CYCLES"])):\n'  # each workload's, once
EMPTY = "import gc, os\ngc.disable()\n" + LOOP + "    pass\n"  # --footprint: the sweep's own
DETERMINISTIC = {"PYTHONHASHSEED": "0", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def cold(source: str) -> str:
    """``source`` with the cache sweep before each of its cycles (``--footprint``)."""
    head, tail = source.split(LOOP, 1)
    return head + SWEEP + LOOP + "    _cold()\n" + tail


def instructions(package: Path, source: str, cycles: int, footprint: bool = False) -> int:
    """The instructions valgrind counted for a run of ``cycles`` cycles (``footprint``: the
    last-level cache misses, code and data, with the caches swept before each cycle)."""
    env = {**os.environ, **DETERMINISTIC, "PYTHONPATH": str(package), "CYCLES": str(cycles)}
    command = ["valgrind", "--tool=cachegrind", "--cachegrind-out-file=/dev/null"]
    command += [*CACHES, "--cache-sim=yes"] if footprint else ["--cache-sim=no"]
    if footprint:
        source = cold(source)
    run = subprocess.run(
        [*command, sys.executable, "-c", source], env=env, capture_output=True, text=True, cwd=package.parent
    )
    if footprint:
        found = [re.search(rf"{kind}\s+misses:\s+([\d,]+)", run.stderr) for kind in ("LLi", "LLd")]
    else:
        found = [re.search(r"I\s+refs:\s+([\d,]+)", run.stderr)]
    if run.returncode != 0 or None in found:
        tail = run.stderr.strip().splitlines()[-1:] or ["no output"]
        raise SystemExit(f"cycle_instructions: the run failed (exit {run.returncode}): {tail[0]}")
    return sum(int(f.group(1).replace(",", "")) for f in found)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("revs", nargs="*", help="commits to count beside this tree")
    parser.add_argument("--workload", action="append", choices=sorted(WORKLOADS), help="default: all three")
    parser.add_argument("--short", type=int, default=300, help="cycles of the first run (default 300)")
    parser.add_argument("--long", type=int, default=1300, help="cycles of the second (default 1300)")
    parser.add_argument(
        "--footprint", action="store_true", help="cache lines a cycle fetches after the caches were swept"
    )
    args = parser.parse_args()
    if shutil.which("valgrind") is None:
        print("cycle_instructions: valgrind not found (apt install valgrind)", file=sys.stderr)
        return 2
    if not 0 < args.short < args.long:
        print("cycle_instructions: --short must be positive and below --long", file=sys.stderr)
        return 2
    counts: dict[tuple[str, str], float] = {}
    footprint = args.footprint

    def row(workload: str, name: str, per_cycle: float) -> None:
        this = counts.setdefault((workload, "this"), per_cycle)
        print(f"{workload:<13} {name:<12} {per_cycle:>18,.0f} {per_cycle / this:>7.3f}", flush=True)

    def per_cycle(package: Path, source: str) -> float:
        extra = instructions(package, source, args.long, footprint)
        return (extra - instructions(package, source, args.short, footprint)) / (args.long - args.short)

    with trees_beside(args.revs) as (_, trees):
        unit = "LL misses/cycle" if footprint else "instructions/cycle"
        print(f"{'workload':<13} {'tree':<12} {unit:>18} {'x this':>7}", flush=True)
        # the sweep's own lines, the same in every tree
        sweep = per_cycle(trees["this"], EMPTY) if footprint else 0.0
        if footprint:
            print(f"(the sweep's own: {sweep:,.0f} a cycle, subtracted)", flush=True)
        for workload in args.workload or sorted(WORKLOADS, reverse=True):
            for name, package in trees.items():
                counts[workload, name] = per_cycle(package, WORKLOADS[workload]) - sweep
                row(workload, name, counts[workload, name])
        if ("can", "this") in counts and ("can-floor", "this") in counts:  # the driver's own
            for name in trees:
                row("can - floor", name, counts["can", name] - counts["can-floor", name])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
