"""placo's whole-body IK set up as ``bench ik`` compares it, needing only numpy and placo.

placo pins its own Pinocchio (``pin==3.x``), which breaks beside ours in one environment
("libboost_python311.so...: cannot open shared object file"). So this module imports
nothing of minihumanoid: the in-process adapter (``competitors.PlacoAdapter``) wraps
``PlacoIk`` when placo imports beside us, and otherwise ``bench ik`` runs this file as a
script in placo's own virtual environment (``.venv/bench-placo``, made by the bench):

    <venv>/bin/python placo_ik.py REQUEST.npz REPLY.npz

REQUEST holds the robot (URDF path, joint order, frames, costs), the start configuration
and every tick's targets; REPLY each run's tick times (only ``tick()``, as for every
library) and configurations, from which the bench measures the errors with its own
Pinocchio, the same way for all.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


class PlacoIk:
    """placo's ``KinematicsSolver`` with the benchmark's tasks (``competitors`` documents
    them): hard sole frame tasks, soft torso orientation, arm posture and COM tasks with
    weights given as placo's (squared-residual) weights, joint and velocity limits."""

    def __init__(
        self,
        urdf_path: str,
        joint_names: list[str],
        frames: dict[str, str],
        weights: dict[str, float],
        arm_joints: list[str],
        damping: float | None = None,
        velocity_limits: bool = True,
    ) -> None:
        import placo

        self.robot = placo.RobotWrapper(urdf_path, placo.Flags.ignore_collisions)
        self.nq = 7 + len(joint_names)
        if self.robot.state.q.shape[0] != self.nq:
            raise ValueError(f"placo's model has nq = {self.robot.state.q.shape[0]}, not {self.nq}")
        # placo's configuration has Pinocchio's free-flyer layout; its joints by name
        self.q_index = np.arange(self.nq)
        for i, name in enumerate(joint_names):
            self.q_index[7 + i] = self.robot.get_joint_offset(name)
        self.robot.update_kinematics()
        solver = self.solver = placo.KinematicsSolver(self.robot)
        eye = np.eye(4)
        self.left = solver.add_frame_task(frames["left_sole"], eye)
        self.left.configure(frames["left_sole"], "hard", 1.0, 1.0)
        self.right = solver.add_frame_task(frames["right_sole"], eye)
        self.right.configure(frames["right_sole"], "hard", 1.0, 1.0)
        self.torso = solver.add_orientation_task(frames["torso"], np.eye(3))
        self.torso.configure("torso_orientation", "soft", weights["torso"])
        self.arms = solver.add_joints_task()
        self.arms.set_joints(dict.fromkeys(arm_joints, 0.0))
        self.arms.configure("arm_posture", "soft", weights["arms"])
        self.com = solver.add_com_task(np.zeros(3))
        self.com.configure("com", "soft", weights["com"])
        if damping is not None:
            solver.add_regularization_task(float(damping))
        solver.enable_joint_limits(True)
        solver.enable_velocity_limits(velocity_limits)

    def set_configuration(self, q0: np.ndarray) -> None:
        """``q0`` in the Pinocchio layout of the caller's joint order, at rest."""
        q = np.empty(self.nq)
        q[self.q_index] = q0
        self.robot.state.q = q
        self.robot.state.qd = np.zeros(self.nq - 1)
        self.robot.update_kinematics()

    def apply(
        self,
        left_world_sole: np.ndarray,
        right_world_sole: np.ndarray,
        torso_rotation: np.ndarray,
        com_m: np.ndarray,
        arm_posture: dict[str, float],
    ) -> None:
        """The targets: the soles as 4x4 transforms, the torso's rotation, the COM, the arms."""
        self.left.T_world_frame = left_world_sole
        self.right.T_world_frame = right_world_sole
        self.torso.R_world_frame = torso_rotation
        self.com.target_world = com_m
        self.arms.set_joints(arm_posture)

    def tick(self, dt: float) -> None:
        """One solve and the integration by ``dt``, as placo's examples run a tick."""
        self.solver.dt = dt
        self.robot.update_kinematics()
        self.solver.solve(True)

    def configuration(self) -> np.ndarray:
        return np.array(self.robot.state.q, dtype=float)[self.q_index]


def serve(request_path: str, reply_path: str) -> None:
    """Run a case ``repeat`` times (see the module's docstring); the garbage collector off
    while timing, as for every library."""
    import gc

    request = np.load(request_path, allow_pickle=False)
    spec = json.loads(str(request["spec"]))
    ik = PlacoIk(
        spec["urdf_path"],
        spec["joint_names"],
        spec["frames"],
        spec["weights"],
        spec["arm_joints"],
        spec["damping"],
        spec["velocity_limits"],
    )
    arm_joints, tick_s = spec["arm_joints"], float(spec["tick_s"])
    left, right, torso, com, arms = (request[k] for k in ("left", "right", "torso", "com", "arms"))
    ticks = com.shape[0] - 1  # row 0: the targets that hold the start configuration
    times_ns = np.empty((spec["repeat"], ticks))
    configurations = np.empty((spec["repeat"], ticks, ik.nq))
    gc.disable()
    for run in range(spec["repeat"]):
        ik.set_configuration(request["q0"])
        for k in range(ticks + 1):
            posture = dict(zip(arm_joints, arms[k].tolist(), strict=True))
            ik.apply(left[k], right[k], torso[k], com[k], posture)
            if k == 0:
                continue
            started = time.perf_counter_ns()
            ik.tick(tick_s)
            times_ns[run, k - 1] = time.perf_counter_ns() - started
            configurations[run, k - 1] = ik.configuration()
    import importlib.metadata

    np.savez(
        reply_path,
        times_ns=times_ns,
        configurations=configurations,
        version=importlib.metadata.version("placo"),
    )


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.stderr.write("usage: placo_ik.py REQUEST.npz REPLY.npz\n")
        sys.exit(2)
    serve(sys.argv[1], sys.argv[2])
