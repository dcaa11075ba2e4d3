"""The humanoid's IK as the walking controller uses it (paper §II.B, DESIGN §2, §6).

Priorities: level 0 — both sole poses, the torso upright (yaw free to follow the walk)
and the arms held at their posture (so the arms never lift the COM); level 1 — the COM.
Legs and base then have exactly as many unknowns as the level-0 and COM rows (18), so
at the knee limit the COM is what gives way, never the feet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from minihumanoid.controllers.ik.problem import build_ik_problem
from minihumanoid.controllers.ik.solver import IkData, IkOptions, IkResult, IkSolver
from minihumanoid.controllers.ik.tasks import ComTask, FrameOrientationTask, FramePoseTask, PostureTask, Task
from minihumanoid.controllers.robot_model import ARM_JOINTS, TORSO_FRAME, RobotModel

LEFT_SOLE, RIGHT_SOLE, TORSO, ARMS, COM = "left_sole", "right_sole", "torso", "arms", "com"
# The straight knee is a stationary point of the COM height (d height / d knee = 0 at 0):
# a gradient method that lands exactly on knee = 0 can never bend the knee again when the
# COM target drops. The IK keeps the knees this far above their limit of 0 (it costs
# ~1e-6 m of COM height).
KNEE_SINGULARITY_MARGIN_RAD = 0.01


def arm_joint_names() -> tuple[str, ...]:
    return tuple(f"{side}_{joint}" for side in ("left", "right") for joint in ARM_JOINTS)


def loop_ik_options(dt_s: float, acceleration_limit_rad_s2: float | None = None) -> IkOptions:
    """IK options for a control loop of period ``dt_s``: each solve moves every joint at
    most ``v_max dt`` (its velocity limit over one period) — optionally also within an
    acceleration limit, braking before bounds — and once the soles are held a short last
    step ends the solve (the COM finishes converging over the next ticks)."""
    return IkOptions(
        max_iterations=10,
        step_bound_dt_s=dt_s,
        carry_over_step=1e-4,
        acceleration_limit_rad_s2=acceleration_limit_rad_s2,
    )


KNEES = "knees"
_WALK_TARGETS = (LEFT_SOLE, RIGHT_SOLE, TORSO, KNEES, COM)  # set each cycle (set_walk_targets)
_WALK_TARGET_SIZES = (12, 12, 9, 2, 3)  # sole poses (position, rotation), a rotation, knees, COM
_NOT_FINITE_TARGET = "target of IK task {!r} contains NaN or inf; no target changed"
KNEE_BEND_WEIGHT = 0.05  # of the knee-bend request, beside the COM's (1, 1, 0.1)


def walking_tasks(robot: RobotModel) -> list[Task]:
    """The walking IK: the whole-body tasks plus a knee-bend request for the swing leg
    (level 1, weighted by the pattern generator; see ``GaitParams.swing_knee_bend_rad``)."""
    knees = tuple(f"{side}_knee" for side in ("left", "right"))
    return [
        *whole_body_tasks(robot),
        PostureTask(KNEES, level=1, weight=KNEE_BEND_WEIGHT, joints=knees, side="below"),
    ]


def whole_body_tasks(robot: RobotModel) -> list[Task]:
    """The task list of the walking IK."""
    del robot  # the frames are the robot's standard ones (checked when it loads)
    return [
        FramePoseTask(LEFT_SOLE, level=0, frame="left_sole"),
        FramePoseTask(RIGHT_SOLE, level=0, frame="right_sole"),
        FrameOrientationTask(TORSO, level=0, frame=TORSO_FRAME),
        PostureTask(ARMS, level=0, joints=arm_joint_names()),
        ComTask(COM, level=1),
    ]


@dataclass(frozen=True)
class StanceTargets:
    """Sole positions of a stance: soles flat on z = 0 at y = +-width/2 around the origin."""

    left_m: np.ndarray
    right_m: np.ndarray

    @staticmethod
    def standing(width_m: float) -> StanceTargets:
        if not (np.isfinite(width_m) and width_m > 0.0):
            raise ValueError(f"stance width must be finite and > 0, got {width_m}")
        return StanceTargets(np.array([0.0, width_m / 2, 0.0]), np.array([0.0, -width_m / 2, 0.0]))


class WholeBodyIk:
    """The walking IK: one solver (constant) and its workspace (per run)."""

    def __init__(self, robot: RobotModel, options: IkOptions | None = None, walking: bool = False) -> None:
        self.robot = robot
        tasks = walking_tasks(robot) if walking else whole_body_tasks(robot)
        self.solver = IkSolver(build_ik_problem(robot, tasks), options)
        self.data: IkData = self.solver.create_data()
        lower = robot.q_lower_rad.copy()
        for knee in (robot.joint_index(f"{side}_knee") for side in ("left", "right")):
            lower[knee] = max(lower[knee], robot.q_lower_rad[knee] + KNEE_SINGULARITY_MARGIN_RAD)
        self.data.set_joint_bounds(lower, robot.q_upper_rad)
        self.data.set_posture(ARMS, np.zeros(len(arm_joint_names())))
        self.set_torso_yaw(0.0)
        self.stand(StanceTargets.standing(robot.nominal_stance_width_m))
        # where each per-cycle target lives in the solver's target vector (the walking IK):
        # the entries set_walk_targets writes, in the order it lists their values
        self._walk_index: np.ndarray | None = None
        if walking:
            problem = self.solver.problem
            rows = [problem.slot(name).targets for name in _WALK_TARGETS]
            sizes = tuple(r.stop - r.start for r in rows)
            if sizes != _WALK_TARGET_SIZES:
                raise ValueError(f"walking IK: {_WALK_TARGETS} sized {sizes}, not {_WALK_TARGET_SIZES}")
            self._walk_index = np.concatenate([np.arange(r.start, r.stop) for r in rows])
            # (task, the end of its values in the list): the task a bad value belongs to
            self._walk_ends = tuple(zip(_WALK_TARGETS, np.cumsum(sizes).tolist(), strict=True))

    def stand(self, stance: StanceTargets, com_m: np.ndarray | None = None) -> None:
        """Soles flat at ``stance``, torso upright; COM target default: above the stance centre."""
        self.set_soles(stance.left_m, 0.0, stance.right_m, 0.0)
        if com_m is None:
            com_m = np.array([0.0, 0.0, 0.26]) + 0.5 * (stance.left_m + stance.right_m)
        self.set_com(com_m)

    def set_soles(
        self, left_m: np.ndarray, left_yaw_rad: float, right_m: np.ndarray, right_yaw_rad: float
    ) -> None:
        """Sole targets: positions of the sole centres and their yaw (soles flat)."""
        for task, position, yaw in ((LEFT_SOLE, left_m, left_yaw_rad), (RIGHT_SOLE, right_m, right_yaw_rad)):
            self.data.set_position(task, position)
            self.data.set_yaw(task, yaw)

    def set_sole_pose(self, task_name: str, position_m: np.ndarray, rotation: np.ndarray) -> None:
        self.data.set_pose(task_name, position_m, rotation)

    def set_torso_yaw(self, yaw_rad: float) -> None:
        self.data.set_yaw(TORSO, yaw_rad)

    def set_com(self, com_m: np.ndarray) -> None:
        self.data.set_position(COM, com_m)

    def set_knee_bends(self, left: float, right: float, bend_rad: float) -> None:
        """Ask (softly) for knees bent at least to ``strength * bend_rad``, each strength in
        [0, 1] (walking IK only). The request fades through its target, so a request that
        is off asks nothing (a knee is never below 0) and leaves every status true."""
        self.data.set_posture(KNEES, np.array([left * bend_rad, right * bend_rad]))

    def set_walk_targets(
        self,
        left_m: np.ndarray,
        left_yaw_rad: float,
        right_m: np.ndarray,
        right_yaw_rad: float,
        torso_yaw_rad: float,
        knee_bends: tuple[float, float],
        bend_rad: float,
        com_m: np.ndarray,
    ) -> None:
        """Every per-cycle target of the walking IK at once (``set_soles``,
        ``set_torso_yaw``, ``set_knee_bends``, ``set_com``), written straight into the
        solver's target buffer in one indexed assignment, after every value is checked
        finite as a Python float (a non-finite target changes nothing: ValueError)."""
        if self._walk_index is None:
            raise TypeError("set_walk_targets needs the walking IK (walking=True)")
        if left_m.shape != (3,) or right_m.shape != (3,) or com_m.shape != (3,):
            shapes = f"{left_m.shape}, {right_m.shape}, {com_m.shape}"
            raise ValueError(f"walk targets: the soles and the COM need 3 numbers each, got shapes {shapes}")
        for task, yaw in ((LEFT_SOLE, left_yaw_rad), (RIGHT_SOLE, right_yaw_rad), (TORSO, torso_yaw_rad)):
            if not math.isfinite(yaw):  # (before its cosine: math.cos(inf) raises its own error)
                raise ValueError(_NOT_FINITE_TARGET.format(task))
        cl, sl = math.cos(left_yaw_rad), math.sin(left_yaw_rad)
        cr, sr = math.cos(right_yaw_rad), math.sin(right_yaw_rad)
        ct, st = math.cos(torso_yaw_rad), math.sin(torso_yaw_rad)
        values = [  # in _WALK_TARGETS order; each sole's rotation level, turned by its yaw
            *left_m.tolist(), cl, sl, 0.0, -sl, cl, 0.0, 0.0, 0.0, 1.0,
            *right_m.tolist(), cr, sr, 0.0, -sr, cr, 0.0, 0.0, 0.0, 1.0,
            ct, st, 0.0, -st, ct, 0.0, 0.0, 0.0, 1.0,
            knee_bends[0] * bend_rad, knee_bends[1] * bend_rad,
            *com_m.tolist(),
        ]  # fmt: skip
        # a sum of finite values is finite but for an overflow (then: each value checked)
        if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
            first = next(k for k, value in enumerate(values) if not math.isfinite(value))
            task = next(task for task, end in self._walk_ends if first < end)
            raise ValueError(_NOT_FINITE_TARGET.format(task))
        self.data.targets[self._walk_index] = values

    def solve(self) -> IkResult:
        return self.solver.solve(self.data)

    @property
    def q(self) -> np.ndarray:
        """The current solution (a live view: copy it to keep it)."""
        return self.data.q


def solve_to_rest(ik: WholeBodyIk, max_solves: int = 200) -> IkResult:
    """Repeat solves until the configuration stops moving (for off-line queries)."""
    result = ik.solve()
    for _ in range(max_solves):
        if result.iterations == 0:
            break
        result = ik.solve()
    return result


NOMINAL_COM_HEIGHT_M = 0.26  # the paper's walking height d_z


def _bent_knee_seed(robot: RobotModel) -> np.ndarray:
    """A crouched configuration to start from: away from the straight-knee singularity."""
    q = robot.neutral_q()
    for side in ("left", "right"):
        q[7 + robot.joint_index(f"{side}_knee")] = 0.8
        q[7 + robot.joint_index(f"{side}_hip_pitch")] = -0.4
        q[7 + robot.joint_index(f"{side}_ankle_pitch")] = -0.4
    q[2] -= 2 * 0.115 * (1 - np.cos(0.4))  # thigh and shank tilted by 0.4 rad
    return q


def nominal_stance_q(ik: WholeBodyIk, stance_width_m: float | None = None) -> np.ndarray:
    """The nominal stance: soles flat at y = +-width/2, torso upright, arms down, COM
    ``NOMINAL_COM_HEIGHT_M`` above the stance centre. Leaves ``ik`` at that stance."""
    robot = ik.robot
    width = robot.nominal_stance_width_m if stance_width_m is None else stance_width_m
    ik.data.set_configuration(_bent_knee_seed(robot))
    ik.data.reset_multipliers()
    ik.stand(StanceTargets.standing(width), np.array([0.0, 0.0, NOMINAL_COM_HEIGHT_M]))
    solve_to_rest(ik)
    return ik.q.copy()


def stance_configuration(robot: RobotModel, com_height_m: float) -> np.ndarray:
    """Standing at the nominal stance with the COM ``com_height_m`` above its centre (the
    start of a walk)."""
    ik = WholeBodyIk(robot)
    nominal_stance_q(ik)
    ik.set_com(np.array([0.0, 0.0, com_height_m]))
    solve_to_rest(ik)
    return ik.q.copy()


def com_height_range_m(robot: RobotModel, stance_width_m: float | None = None) -> tuple[float, float]:
    """Lowest and highest COM height reachable with both soles flat at the stance and the
    torso upright, the COM above the stance centre (straight knees give the highest)."""
    ik = WholeBodyIk(robot, IkOptions(max_iterations=50))
    ik.data.set_weight(COM, [1e3, 1e3, 1.0])  # hold x, y over the stance centre; z gives way
    heights = []
    for z_m in (0.05, 0.60):
        stance_q = nominal_stance_q(ik, stance_width_m)
        ik.data.set_configuration(stance_q)
        ik.set_com(np.array([0.0, 0.0, z_m]))
        solve_to_rest(ik)
        heights.append(com_position_m(robot, ik.q)[2])
    return heights[0], heights[1]


def com_position_m(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """COM of configuration q (Pinocchio; for reporting, not for the loop)."""
    import pinocchio as pin

    model = robot.pin_model
    return np.array(pin.centerOfMass(model, model.createData(), q))
