"""Real-time hardware in the loop (``minihumanoid hil``): the PyBullet robot of the CAN
issue, its emulated servos and IMU, on the configured CAN channels, as its own process.

The physics runs in 1 ms steps paced to the wall clock (absolute deadlines); between steps
the servos answer and take every frame that has arrived; the IMU reports at the control
rate. The robot starts in the initial stance hanging on a gantry, as a robot is brought
up; it is released once every servo is enabled with its full gains (the daemon's enable
ramp), and from then on it stands or falls on its own.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from minihumanoid.controllers.robot_model import load_robot_model
from minihumanoid.controllers.whole_body_ik import stance_configuration
from minihumanoid.runtime.can_robot import robot_actuator_table
from minihumanoid.runtime.config import DaemonConfig
from minihumanoid.runtime.daemon import tilt_rad
from minihumanoid.runtime.loop_clock import LoopClock
from minihumanoid.sim.servo_emulator import STATE_ENABLED, ServoEmulation
from minihumanoid.sim.whole_body import WholeBodySim

log = logging.getLogger("minihumanoid.hil")

PHYSICS_STEP_S = 1e-3
RELEASE_AFTER_S = 0.2  # full gains this long before the gantry lets go


@dataclass
class HilStatus:
    sim_s: float = 0.0
    released_at_s: float | None = None
    fell_at_s: float | None = None
    late_steps: int = 0  # physics steps that started after their deadline
    max_lateness_us: float = 0.0


class HardwareInTheLoop:
    """The simulated robot on real (or virtual, or multicast) CAN channels."""

    def __init__(self, config: DaemonConfig, watchdog_s: float = 0.1) -> None:
        robot = load_robot_model(config["robot"]["urdf"] or None)
        self.table = robot_actuator_table(robot, config["robot"]["actuators"] or None)
        q0 = stance_configuration(robot, config["lifecycle"]["d_z_m"])
        self.sim = WholeBodySim(
            str(robot.urdf_path),
            self.table,
            q0,
            config.buses,
            emulation=ServoEmulation(watchdog_s=watchdog_s),
        )
        self.sim.physics.hold_base(True)
        self.imu_every = max(1, int(round(1.0 / (config.rate_hz * PHYSICS_STEP_S))))
        self.full_kp = np.array([a.kp for a in self.table.actuators]) * 0.95
        self.fall_tilt_rad = config["safety"]["fall_tilt_rad"]
        self.status = HilStatus()
        self._enabled_since_s: float | None = None

    def step(self, k: int) -> None:
        """One physics step with the servos in the loop (and the IMU every ``imu_every``)."""
        servos = self.sim.robot
        servos.receive()
        servos.step(PHYSICS_STEP_S)
        if k % self.imu_every == 0:
            servos.send_imu()
        now = self.sim.physics.t_s
        self.status.sim_s = now
        if self.status.released_at_s is None:
            held = bool(np.all(servos.state == STATE_ENABLED) and np.all(servos.kp >= self.full_kp))
            if not held:
                self._enabled_since_s = None
            elif self._enabled_since_s is None:
                self._enabled_since_s = now
            elif now - self._enabled_since_s >= RELEASE_AFTER_S:
                self.sim.physics.hold_base(False)
                self.status.released_at_s = now
                log.info("t=%.2f s: every servo enabled with full gains; released from the gantry", now)
        elif self.status.fell_at_s is None and k % 50 == 0:
            _, orientation = self.sim.physics.base_pose()
            if tilt_rad(orientation) > self.fall_tilt_rad:
                self.status.fell_at_s = now
                log.warning("t=%.2f s: the robot fell (torso tilt > %.2f rad)", now, self.fall_tilt_rad)

    def run(self, duration_s: float | None = None, should_stop=lambda: False) -> HilStatus:
        """Real time until ``duration_s`` (None: until ``should_stop``)."""
        clock = LoopClock(1.0 / PHYSICS_STEP_S, catch_up=True)  # physics never skips time
        k = 0
        next_report = 5.0
        while not should_stop() and (duration_s is None or self.status.sim_s < duration_s):
            lateness_ns = clock.wait()
            if lateness_ns > 1_000_000:  # a whole step late: count it
                self.status.late_steps += 1
            self.status.max_lateness_us = max(self.status.max_lateness_us, lateness_ns * 1e-3)
            self.step(k)
            k += 1
            if self.status.sim_s >= next_report:
                log.info(
                    "t=%.0f s: %d late steps, max lateness %.0f us",
                    self.status.sim_s,
                    self.status.late_steps,
                    self.status.max_lateness_us,
                )
                next_report += 5.0
        return self.status

    def close(self) -> None:
        self.sim.close()
        self.sim.physics.close()


def run_hil(config: DaemonConfig, duration_s: float | None, should_stop) -> HilStatus:
    hil = HardwareInTheLoop(config)
    try:
        started = time.monotonic()
        status = hil.run(duration_s, should_stop)
        log.info("hil done: %.1f s simulated in %.1f s", status.sim_s, time.monotonic() - started)
        return status
    finally:
        hil.close()
