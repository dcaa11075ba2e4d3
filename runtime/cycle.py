"""One control cycle of a loop — read, step, write — from one place (DESIGN §2)::

    robot read -> controllers.controller.step -> robot write -> (the loop: telemetry)

The robot is anything with ``read(t_s, period_s)`` and ``write(t_s, period_s, command)``,
ros2_control's hardware-interface shape with the period passed explicitly: CAN on the
robot (``drivers/can_robot.py``), a simulator in lockstep. The controller's step is pure
(``controllers/controller.py``); the timing marks are the loop's, here. The daemon and the
lockstep both call ``run_cycle``.
"""

from __future__ import annotations

import time
from collections.abc import MutableSequence, Sequence
from typing import Protocol

from minihumanoid.controllers.controller import Controller, CycleRecord, JointCommand, step
from minihumanoid.controllers.estimator import Measurement
from minihumanoid.controllers.gait import GaitCommand


class RobotIO(Protocol):
    """The robot as the cycle sees it (CAN on the robot, a simulator in lockstep)."""

    def read(self, t_s: float, period_s: float) -> Measurement: ...

    def write(self, t_s: float, period_s: float, command: JointCommand) -> None: ...


# run_cycle's phases, timed by its marks: the robot's read, the controller's step, the write
PHASES = ("read", "step", "write")


def run_cycle(
    ctrl: Controller,
    io: RobotIO,
    command: GaitCommand,
    t_s: float,
    period_s: float,
    marks: MutableSequence[int],
) -> CycleRecord:
    """Read the robot, step the controller by ``period_s`` (the period: the plan advances
    one a cycle, after a stall too; docs/realtime.md "Stalls"), write its command.
    ``marks`` (len(PHASES) + 1: a list, or an int64 array) receives ``perf_counter_ns`` at
    the start and after each phase: the cycle's compute time is ``marks[-1] - marks[0]``."""
    clock = time.perf_counter_ns
    marks[0] = clock()
    measurement = io.read(t_s, period_s)  # CAN rx (servo replies, IMU)
    marks[1] = clock()
    joint_command, record = step(ctrl, measurement, command, t_s, period_s)
    marks[2] = clock()
    io.write(t_s, period_s, joint_command)  # CAN tx (servo targets)
    marks[3] = clock()
    return record


def compute_us(marks: Sequence[int]) -> float:
    """The cycle's compute time (read, step and write) from ``run_cycle``'s marks."""
    return float(marks[-1] - marks[0]) * 1e-3
