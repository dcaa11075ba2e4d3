"""The whole-body simulated robot on CAN (paper IV.B): PyBullet physics, emulated servos
and IMU, and the buses between them and a host.

``WholeBodySim`` owns the simulator's end of every bus; the host opens its own end with the
same python-can settings (for the in-process ``virtual`` interface: the same channel).
``advance`` is what happens on the robot between two host cycles: the servos answer and
take the commands that arrived, the physics runs one period, the IMU reports.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from minihumanoid.drivers.actuators import ActuatorTable
from minihumanoid.drivers.robot_driver import open_bus
from minihumanoid.sim.joint_physics import JointInertiaPhysics
from minihumanoid.sim.pybullet_robot import PhysicsParams, PyBulletRobot, SoleContacts
from minihumanoid.sim.servo_emulator import EmulatedRobot, ServoEmulation


def virtual_bus_settings(table: ActuatorTable) -> dict[str, dict[str, Any]]:
    """python-can settings of an in-process ``virtual`` bus per table bus, on channels no
    other run shares."""
    run = uuid.uuid4().hex[:8]
    return {
        name: {"interface": "virtual", "channel": f"minihumanoid-{run}-{name}"} for name in table.bus_names
    }


@dataclass(frozen=True)
class GroundTruth:
    t_s: float
    base_pos_m: np.ndarray
    base_quat_xyzw: np.ndarray
    com_m: np.ndarray
    sole_contacts: SoleContacts  # the (left, right) soles' contact points, forces, pressure centres
    sole_poses: np.ndarray  # (left, right) x [x, y, z, yaw] of the sole frames


class WholeBodySim:
    """The PyBullet robot behind its CAN buses."""

    def __init__(
        self,
        urdf_path: str,
        table: ActuatorTable,
        q0: np.ndarray,
        bus_settings: Mapping[str, Mapping[str, Any]],
        physics: PhysicsParams | None = None,
        emulation: ServoEmulation | None = None,
        servo_level: bool = False,
    ) -> None:
        """``servo_level``: the joints alone on a test stand (``joint_physics``), not PyBullet."""
        joint_names = [a.joint for a in table.actuators]
        armature = [a.armature_kg_m2 for a in table.actuators]
        if servo_level:
            self.physics = JointInertiaPhysics(q0, armature, physics)
        else:
            self.physics = PyBulletRobot(urdf_path, joint_names, q0, armature, physics)
        self.buses = {name: open_bus(name, bus_settings[name]) for name in table.bus_names}
        self.robot = EmulatedRobot(table, self.buses, self.physics, emulation)

    def advance(self, duration_s: float) -> None:
        """The robot's side of one host period."""
        self.robot.receive()
        self.robot.step(duration_s)
        self.robot.send_imu()

    def ground_truth(self) -> GroundTruth:
        position, orientation = self.physics.base_pose()
        return GroundTruth(
            self.physics.t_s,
            position,
            orientation,
            self.physics.com(),
            self.physics.sole_contacts(),
            self.physics.sole_poses(),
        )

    def close(self) -> None:
        for bus in self.buses.values():
            bus.shutdown()
        self.physics.close()
