"""The whole-body robot for a lockstep run: controller -> codec -> python-can ``virtual``
bus -> emulated servos -> PyBullet, and back (paper IV.B, DESIGN §8).

Start-up is what it is on the robot: the layout's bus load is checked against its
budget, the buses open, every servo is enabled and its gains ramp in while the robot
hangs on a gantry (it is released once the servos hold it). A fault — from the buses
(servo silent or in error, IMU silent, malformed flood) or a fall — ends the walk with the
safe stop: gains ramped out to damping, then disable.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from minihumanoid.controllers.controller import JointCommand
from minihumanoid.controllers.estimator import Measurement
from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.safety import FallPolicy
from minihumanoid.drivers.bus_load import bus_loads
from minihumanoid.drivers.can_robot import CanRobot, robot_actuator_table
from minihumanoid.drivers.faults import Fault, FaultCode
from minihumanoid.drivers.lifecycle_params import LifecycleParams
from minihumanoid.drivers.robot_driver import RobotDriver, open_bus
from minihumanoid.sim import SIM_EPOCH_NS, SOLE_FRICTION
from minihumanoid.sim.can_tap import CanTap
from minihumanoid.sim.faults import InjectedFault
from minihumanoid.sim.pybullet_robot import PhysicsParams
from minihumanoid.sim.scenarios import Push
from minihumanoid.sim.whole_body import WholeBodySim, virtual_bus_settings


@dataclass(frozen=True)
class PlantOptions:
    # gains ramp in (enable) and out (safe stop): the daemon's [lifecycle] parameters
    lifecycle: LifecycleParams = field(default_factory=LifecycleParams)
    settle_s: float = 0.3  # released from the gantry, standing, before the walk starts
    # the robot moves on this long between the controller's read and its write, as it does
    # while a real-time loop computes (0: the plant waits for the controller)
    compute_delay_s: float = 0.0
    can_log: str | None = None  # every frame of the buses to this log (sim/can_tap.py)
    sole_friction: float = SOLE_FRICTION  # the soles' Coulomb coefficient on the ground
    # the plant unlike the controller's model of it (sim/pybullet_robot.py PhysicsParams)
    mass_scale: float = 1.0
    floor_slope_rad: float = 0.0
    floor_step_m: float = 0.0
    pushes: tuple[Push, ...] = ()  # times from the walk's start
    fall_policy: FallPolicy = FallPolicy()  # judged on the ground truth: tilt and pelvis height


class DelayedRead:
    """``RobotIO`` whose robot keeps moving for ``delay_s`` after each read."""

    def __init__(self, io: CanRobot, sim: WholeBodySim, delay_s: float) -> None:
        self.io, self.sim, self.delay_s = io, sim, delay_s

    def read(self, t_s: float, period_s: float) -> Measurement:
        measurement = self.io.read(t_s, period_s)
        self.sim.advance(self.delay_s)
        return measurement

    def write(self, t_s: float, period_s: float, command: JointCommand) -> None:
        self.io.write(t_s, period_s, command)


class WholeBodyPlant:
    """Everything between the controller and the simulated robot, for one run: built
    (configured) here, ``activate`` enables the servos and releases the robot from its
    gantry, ``read``/``write`` are the cycle's, ``advance`` runs the robot's side of a
    period, ``deactivate`` is the safe stop."""

    def __init__(
        self,
        robot: RobotModel,
        q0: np.ndarray,
        rate_hz: float,
        faults: tuple[InjectedFault, ...] = (),
        options: PlantOptions | None = None,
    ) -> None:
        self.options = options or PlantOptions()
        self.dt_s = 1.0 / rate_hz
        table = robot_actuator_table(robot)
        settings = virtual_bus_settings(table)
        self.loads = bus_loads(table, rate_hz, settings)  # within budget: run_scenario checked
        o = self.options
        physics = PhysicsParams(
            sole_friction=o.sole_friction,
            mass_scale=o.mass_scale,
            floor_slope_rad=o.floor_slope_rad,
            floor_step_m=o.floor_step_m,
        )
        self.sim = WholeBodySim(str(robot.urdf_path), table, q0, settings, physics)
        self.tap = None  # listening before the first frame, the enable's
        if self.options.can_log is not None:
            self.tap = CanTap(self.options.can_log, settings, SIM_EPOCH_NS * 1e-9)
        self._host_buses = {name: open_bus(name, settings[name]) for name in table.bus_names}
        # silence and stalls judged on the simulation's clock (the lockstep outruns the wall's)
        self.driver = RobotDriver(table, self._host_buses, clock=lambda: self.sim.physics.t_s)
        self.io = CanRobot(self.driver, robot, self.dt_s)
        delay = self.options.compute_delay_s
        if not 0.0 <= delay < self.dt_s:
            raise ValueError(f"compute delay {delay * 1e3:g} ms must be within [0, {self.dt_s * 1e3:g}) ms")
        self._q0, self._faults = q0, faults
        self.cycle_io: CanRobot | DelayedRead = self.io
        self._delayed = False

    def activate(self) -> str:
        """Every servo enabled, its gains ramped in while the robot hangs on the gantry, then
        released and settled; injected faults and pushes count from here. Says what it did."""
        q0 = self._q0
        self.sim.physics.hold_base(True)
        self.io.activate(q0[7:], self._cycles(self.options.lifecycle.ramp_s), self.advance)
        self.sim.physics.hold_base(False)
        for _ in range(self._cycles(self.options.settle_s)):
            self.io.hold(q0[7:])
            self.advance()
            self.io.measure()
        delay = self.options.compute_delay_s
        # what the control cycle talks to; advance() then runs the rest of the period
        self.cycle_io = DelayedRead(self.io, self.sim, delay) if delay > 0 else self.io
        self._delayed = delay > 0
        for fault in self._faults:  # injected faults count from the walk's start
            self.sim.robot.inject(
                InjectedFault(fault.kind, fault.t_s + self.sim.physics.t_s, fault.target, fault.code)
            )
        self.t0_s = self.sim.physics.t_s
        for push in self.options.pushes:  # as the faults, from the walk's start
            self.sim.physics.push(self.t0_s + push.t, push.impulse_ns, push.duration_s)
        return "servos enabled, gains ramped in, released from the gantry"

    def read(self, t_s: float, period_s: float) -> Measurement:
        """The cycle's measurement (after the compute delay's share of the period, if any)."""
        return self.cycle_io.read(t_s, period_s)

    def write(self, t_s: float, period_s: float, command: JointCommand) -> None:
        """The cycle's command, to the servos over CAN."""
        self.cycle_io.write(t_s, period_s, command)

    def _cycles(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.dt_s)))

    def advance(self) -> None:
        """The robot's side of one period (of its rest, after a delayed read)."""
        self.sim.advance(self.dt_s - self.options.compute_delay_s if self._delayed else self.dt_s)
        if self.tap is not None:
            self.tap.drain(self.sim.physics.t_s)

    def fault(self) -> Fault | None:
        """The first fault of the buses, or a fall (ground truth), else None."""
        faults = self.driver.faults
        if faults:
            return faults[0]
        position, orientation = self.sim.physics.base_pose()  # the pelvis is all a fall needs
        fallen = self.options.fall_policy.fallen(orientation, float(position[2]))
        return None if fallen is None else Fault(FaultCode.FALL, fallen)

    def deactivate(self) -> str:
        """Gains ramped out to damping, then every servo disabled; says how many confirmed."""
        self._delayed = False  # the safe stop's ramp runs whole periods
        confirmed = self.io.deactivate(self._cycles(self.options.lifecycle.ramp_s), self.advance)
        return (
            f"gains ramped out to damping, servos disabled "
            f"({confirmed} of {self.driver.n_joints} confirm disabled)"
        )

    def close(self) -> None:
        if self.tap is not None:
            self.tap.close(self.sim.physics.t_s)
        for bus in self._host_buses.values():
            bus.shutdown()
        self.sim.close()
