"""Lockstep runner: a scenario, the controller and a simulated robot in one process,
stepped cycle by cycle (deterministic, faster than real time), recorded to MCAP."""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from minihumanoid import __version__
from minihumanoid.controllers.controller import Controller
from minihumanoid.controllers.params import ControllerConfig, as_data, resolve
from minihumanoid.controllers.robot_model import RobotModel, default_robot_model
from minihumanoid.controllers.whole_body_ik import stance_configuration
from minihumanoid.drivers.bus_load import bus_loads, check_bus_budget
from minihumanoid.drivers.can_robot import robot_actuator_table
from minihumanoid.drivers.faults import Fault
from minihumanoid.runtime.controller_overrides import apply_overrides
from minihumanoid.runtime.cycle import PHASES, RobotIO, compute_us, run_cycle
from minihumanoid.runtime.lifecycle import Lifecycle, LifecycleState
from minihumanoid.runtime.telemetry.frames import EventDetector, can_bus_messages, cycle_messages
from minihumanoid.runtime.telemetry.mcap_recorder import McapRecorder
from minihumanoid.runtime.telemetry.recording_process import RecordingProcess
from minihumanoid.runtime.telemetry.scene import Scene
from minihumanoid.runtime.telemetry.types import (
    DEFAULT_ROBOT_NAME,
    DEFAULT_SCENE_RATE_HZ,
    Event,
    Sim,
    Timing,
)
from minihumanoid.sim import SIM_EPOCH_NS
from minihumanoid.sim.faults import InjectedFault
from minihumanoid.sim.kinematic import KinematicRobot
from minihumanoid.sim.scenarios import Scenario, Stall, StallSide

if TYPE_CHECKING:  # PyBullet is imported only when a run asks for it
    from minihumanoid.sim.whole_body_plant import WholeBodyPlant

ProgressFn = Callable[[float, float, float], None]  # (t_sim, duration, wall seconds)


@dataclass(frozen=True)
class RunSummary:
    scenario: str
    out: str
    cycles: int
    sim_s: float
    wall_s: float  # the loop, recording included
    messages: int
    fault: Fault | None = None  # why the run stopped early, if it did (its .code says which)
    setup_s: float = 0.0  # model, IK (compiled or cached) and start stance, before the loop

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def sim_log_time_ns(t_s: float) -> int:
    """The log time of a simulation's controller time ``t_s``."""
    return SIM_EPOCH_NS + int(round(t_s * 1e9))


class SimulatedRobot(RobotIO, Protocol):
    """A simulated robot as a lockstep run drives it: the cycle's ``read``/``write``, and
    the lifecycle around them — ``activate`` (what it enabled, or None), ``advance`` (the
    robot's side of a period), ``fault`` (a fault of its buses or a fall, or None),
    ``deactivate`` (its safe stop, said, or None), ``close``."""

    def activate(self) -> str | None: ...

    def advance(self) -> None: ...

    def fault(self) -> Fault | None: ...

    def deactivate(self) -> str | None: ...

    def close(self) -> None: ...


# the simulated robots, chosen by a scenario's ``dynamics`` (as python-can chooses a bus by
# its interface's name)
SIM_ROBOTS = ("kinematic", "pybullet")


def open_sim_robot(
    scenario: Scenario,
    robot: RobotModel,
    q0: np.ndarray,
    faults: tuple[InjectedFault, ...] = (),
    compute_delay_s: float = 0.0,
    can_log: str | None = None,
) -> SimulatedRobot:
    """The simulated robot named by ``scenario.dynamics`` (one of ``SIM_ROBOTS``), built at
    ``q0``: the kinematic robot, or PyBullet behind CAN with the scenario's physics."""
    if scenario.dynamics == "kinematic":
        return KinematicRobot(robot, q0)
    if scenario.dynamics != "pybullet":
        raise ValueError(f"dynamics {scenario.dynamics!r}: not one of {', '.join(SIM_ROBOTS)}")
    from minihumanoid.sim.whole_body_plant import PlantOptions, WholeBodyPlant  # PyBullet: if asked

    options = PlantOptions(
        compute_delay_s=compute_delay_s,
        can_log=can_log,
        sole_friction=scenario.friction,
        mass_scale=scenario.mass_scale,
        floor_slope_rad=scenario.floor_slope_rad,
        floor_step_m=scenario.floor_step_m,
        pushes=scenario.pushes,
    )
    return WholeBodyPlant(robot, q0, scenario.rate_hz, faults, options)


def plant_messages(plant: WholeBodyPlant, t_s: float) -> list:
    """The whole-body robot's telemetry of this cycle: the ``can`` topic (per bus) and the
    ``sim`` topic (PyBullet's ground truth: base, COM, soles, contacts, centre of pressure)."""
    out: list = list(can_bus_messages(plant.driver.buses, plant.loads, t_s))
    truth = plant.sim.ground_truth()
    cop = truth.sole_contacts.cop_xy
    out.append(
        Sim(
            t=t_s,
            base_pos=truth.base_pos_m.tolist(),
            base_quat_xyzw=truth.base_quat_xyzw.tolist(),
            com=truth.com_m.tolist(),
            contact=[n > 0 for n in truth.sole_contacts.points],
            contact_points=list(truth.sole_contacts.points),
            left_sole=truth.sole_poses[0].tolist(),
            right_sole=truth.sole_poses[1].tolist(),
            sole_force_n=truth.sole_contacts.force_n.tolist(),
            cop=None if cop is None else cop.tolist(),
        )
    )
    return out


def controller_config(scenario: Scenario, latency_compensation_s: float | None = None) -> ControllerConfig:
    """The controller for a scenario (``controllers/params.py``): its preset — the
    ``[controller]`` table's ``preset``, else that of its dynamics: ``paper`` in the kinematic
    simulation, ``whole_body`` behind PyBullet — under the rest of that table, the
    scenario's rate, coupling, K and C, and the model seeing the robot's COM predicted
    ``latency_compensation_s`` ahead (None: the table's, or 0: a lockstep's plant waits for
    the controller)."""
    table = dict(scenario.controller)
    preset = table.pop("preset", None) or PRESET_OF_DYNAMICS[scenario.dynamics]
    given = table | {"rate_hz": scenario.rate_hz, "coupling": scenario.coupling}
    given |= {"K": list(scenario.K), "C": list(scenario.C)}
    if latency_compensation_s is not None:
        given["latency_compensation_s"] = latency_compensation_s
    given.setdefault("latency_compensation_s", 0.0)
    return resolve(preset, given)


PRESET_OF_DYNAMICS = {"kinematic": "paper", "pybullet": "whole_body"}


def check_scenario_buses(scenario: Scenario, robot: RobotModel) -> None:
    """The CAN robot's start-up check for a whole-body scenario, before anything is built
    or loaded: ``BusBudgetError`` (naming the bus and its load) when the scenario's rate
    would overload a bus."""
    if scenario.dynamics == "pybullet":
        check_bus_budget(bus_loads(robot_actuator_table(robot), scenario.rate_hz), scenario.rate_hz)


def run_scenario(
    scenario: Scenario,
    out: str | Path,
    robot: RobotModel | None = None,
    robot_name: str = DEFAULT_ROBOT_NAME,
    progress: ProgressFn | None = None,
    faults: tuple[InjectedFault, ...] = (),
    compute_delay_s: float = 0.0,
    latency_compensation_s: float | None = None,
    controller_overrides: Sequence[tuple[str, object]] = (),
    should_stop: Callable[[], bool] | None = None,
    scene_rate_hz: float = DEFAULT_SCENE_RATE_HZ,
    can_log: str | None = None,
    recording_process: bool | None = None,
) -> RunSummary:
    """Run ``scenario`` in its simulation (kinematic, or PyBullet behind CAN) and record it
    to ``out`` (MCAP). ``faults`` are injected into the whole-body robot (times from the
    walk's start); ``compute_delay_s``: the whole-body robot moves on this long between the
    controller's read and write, as in real time; ``latency_compensation_s`` how far ahead the
    model predicts the robot's COM (default: by the compute delay); ``controller_overrides``:
    (key, value) pairs of ``sim --set`` (runtime/controller_overrides.py); ``should_stop``,
    asked before each cycle: True ends the run there, the recording finished as at its end
    (a signal handled at a cycle's edge, never inside a write); ``scene_rate_hz``: the
    recording's 3D scene (runtime/telemetry/scene.py; 0: none); ``can_log``: whole body,
    every CAN frame to this log (sim/can_tap.py); ``recording_process``: the MCAP file
    written by a child process on another core (runtime/telemetry/recording_process.py; the
    same bytes as in this one, which ``False`` asks for; default: when this process may run
    on more than one CPU). A whole-body scenario whose
    rate overloads a CAN bus raises ``BusBudgetError`` before anything runs."""
    setup_started = time.monotonic()
    robot = robot or default_robot_model()
    check_scenario_buses(scenario, robot)
    # the model's look-ahead: as asked, else the compute delay, else the scenario's (or 0)
    tau_s = (compute_delay_s or None) if latency_compensation_s is None else latency_compensation_s
    config = apply_overrides(controller_config(scenario, tau_s), controller_overrides)
    dt = config.dt_s
    q0 = stance_configuration(robot, scenario.timeline[0].d_z)
    controller = Controller(robot, config, q0)
    config = controller.config  # resolved (the gait's planning heights from the robot)
    plant = None
    sim = open_sim_robot(scenario, robot, q0, faults, compute_delay_s, can_log)
    plant = sim if scenario.dynamics == "pybullet" else None  # the whole body: its own telemetry
    lifecycle = Lifecycle()  # the daemon's state machine, around the simulated robot
    lifecycle.to(LifecycleState.INACTIVE)  # built: configured
    lifecycle.to(LifecycleState.ACTIVE)
    activated = sim.activate()
    cycles = int(round(scenario.duration_s * scenario.rate_hz)) + 1
    joint_names = list(robot.joint_names)
    detector = EventDetector(gait=controller.config.gait)
    fault: Fault | None = None
    started = time.monotonic()
    setup_s = started - setup_started
    scene = Scene(robot, robot_name, scene_rate_hz) if scene_rate_hz > 0 else None
    if recording_process is None:  # on one CPU the child would only take turns with the run
        recording_process = len(os.sched_getaffinity(0)) > 1
    recorder_type = RecordingProcess if recording_process else McapRecorder
    with recorder_type(out, robot_name, scene=scene, start_ns=SIM_EPOCH_NS) as recorder:
        recorder.add_metadata(
            "scenario",
            {"name": scenario.name, "source": scenario.source, "json": json.dumps(scenario.to_dict())},
        )
        recorder.add_metadata(
            "config",
            {
                "json": json.dumps(as_data(config)),
                "robot": robot_name,
                "dynamics": scenario.dynamics,
                "version": __version__,
                "com_height_range_m": json.dumps([float(h) for h in config.gait.planning_height_m]),
                "mass_kg": repr(robot.mass_kg),
            },
        )
        recorder.add_attachment("minihumanoid.urdf", "application/xml", robot.urdf_text.encode())
        recorder.write(
            Event(
                0.0, "info", "start", f"scenario {scenario.name} ({scenario.dynamics}, {scenario.coupling})"
            ),
            SIM_EPOCH_NS,
        )
        if activated:
            recorder.write(Event(0.0, "info", "lifecycle", activated), SIM_EPOCH_NS)
        marks = [0] * (len(PHASES) + 1)
        stalls = stall_schedule(scenario.stalls, scenario.rate_hz)
        frozen_until = -1  # a stall of the robot side: the robot does not advance until this cycle
        cycle, skipped = -1, 0  # (cycles a stall of the loop left out)
        while cycle + 1 < cycles:
            cycle += 1
            if should_stop is not None and should_stop():  # at a cycle's edge: the file stays whole
                cycle -= 1
                break
            t = cycle * dt
            command = scenario.command_at(t).command()
            record = run_cycle(controller, sim, command, t, dt, marks)
            t_ns = sim_log_time_ns(t)
            for message in detector.events(record):
                recorder.write(message, t_ns)
            timing = Timing(t=t, cycle=cycle, compute_us=compute_us(marks))
            for message in cycle_messages(record, joint_names, scenario.coupling, timing):
                recorder.write(message, t_ns)
            if plant is not None:
                # the ground truth of the moment the cycle measured, before the physics moves on
                for message in plant_messages(plant, t):
                    recorder.write(message, t_ns)
            if cycle >= frozen_until:
                sim.advance()
            stall = stalls.get(cycle)
            if stall is not None:
                side, periods = stall
                recorder.write(Event(t, "warning", "stall", stall_said(side, periods * dt)), t_ns)
                if side is StallSide.LOOP:  # the next cycles do not run; the robot goes on
                    missed = min(periods, cycles - 1 - cycle)
                    for _ in range(missed):
                        sim.advance()
                    cycle += missed
                    skipped += missed
                else:
                    frozen_until = cycle + 1 + periods
            fault = record.fault or sim.fault()
            if fault is not None:  # the safe state: stop here (whole body: damp, then disable)
                lifecycle.to(LifecycleState.ERROR)
                recorder.write(Event(t, "error", "fault", f"{fault}; run stopped", fault.code), t_ns)
                break
            if progress is not None and (cycle % 50 == 0 or cycle == cycles - 1):
                progress(t, scenario.duration_s, time.monotonic() - started)
        done = cycle + 1 - skipped
        end_t = max(cycle, 0) * dt
        stopped = sim.deactivate()
        lifecycle.to(LifecycleState.INACTIVE)
        if plant is not None:
            for message in plant_messages(plant, end_t):
                recorder.write(message, sim_log_time_ns(end_t))
        if stopped:
            recorder.write(Event(end_t, "info", "lifecycle", stopped), sim_log_time_ns(end_t))
        sim.close()
        lifecycle.to(LifecycleState.FINALIZED)
        recorder.write(Event(end_t, "info", "end", f"{done} cycles"), sim_log_time_ns(end_t))
    wall = time.monotonic() - started  # the file finished too
    return RunSummary(scenario.name, str(out), done, end_t, wall, recorder.message_count, fault, setup_s)


def stall_schedule(stalls: Sequence[Stall], rate_hz: float) -> dict[int, tuple[StallSide, int]]:
    """The cycle after which each stall begins and how many periods it lasts (at least one)."""
    out: dict[int, tuple[StallSide, int]] = {}
    for stall in stalls:
        periods = max(1, int(round(stall.length_s * rate_hz)))
        for start_s in stall.starts_s():
            out[int(round(start_s * rate_hz))] = (stall.side, periods)
    return out


def stall_said(side: StallSide, length_s: float) -> str:
    """The event that says a stall of the scenario began: which side, how long."""
    if side is StallSide.LOOP:
        return f"the loop stalls {length_s * 1e3:.0f} ms: no cycle runs, the servos hold the last command"
    return (
        f"the robot side stalls {length_s * 1e3:.0f} ms: the robot and its buses stop, the loop goes on "
        "unanswered"
    )


def terminal_progress(name: str) -> ProgressFn | None:
    """A one-line progress display on stderr when it is a terminal, else None."""
    if not sys.stderr.isatty():
        return None

    def show(t_s: float, duration_s: float, wall_s: float) -> None:
        fraction = min(t_s / duration_s, 1.0) if duration_s > 0 else 1.0
        bar = "#" * int(30 * fraction)
        speed = t_s / wall_s if wall_s > 0 else 0.0
        sys.stderr.write(f"\r{name:<14} [{bar:<30}] {t_s:5.1f}/{duration_s:.1f} s  {speed:5.1f}x real time")
        if fraction >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show
