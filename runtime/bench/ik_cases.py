"""The IK benchmark's cases: target trajectories shared by the benchmark and the tests.

Every case starts at the nominal stance (soles at +-W/2, torso upright, COM 0.26 m) and
runs warm-started ticks of its ``tick_s``; ``targets(t)`` gives the sole and COM targets at
time t. The ``walk`` case replays the targets of a recorded walk at its own rate, with our
IK set as the loop runs it (its acceleration limit): what the benchmark times is then what
the loop asks of the IK.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.whole_body_ik import NOMINAL_COM_HEIGHT_M


@dataclass(frozen=True)
class IkTargets:
    left_sole_m: np.ndarray
    right_sole_m: np.ndarray
    com_m: np.ndarray
    left_yaw_rad: float = 0.0
    right_yaw_rad: float = 0.0


@dataclass(frozen=True)
class IkCase:
    name: str
    description: str
    targets: Callable[[float], IkTargets]
    tick_s: float = 0.001
    # our IK's acceleration limit in this case (None: the step bound alone, as loop_ik_options)
    acceleration_limit_rad_s2: float | None = None


def sole_positions(robot: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    half = robot.nominal_stance_width_m / 2
    return np.array([0.0, half, 0.0]), np.array([0.0, -half, 0.0])


def sway_targets(robot: RobotModel, t_s: float) -> IkTargets:
    """Walking-like motion: the COM sways +-3 cm sideways at 1 Hz at the nominal height;
    during the half-period the COM is over the right sole, the left sole lifts 2 cm and
    comes back (a smooth sin^2 bump)."""
    left, right = sole_positions(robot)
    phase = (t_s % 1.0) * 2 * math.pi
    com = np.array([0.0, -0.03 * math.sin(phase), NOMINAL_COM_HEIGHT_M])
    lift = 0.02 * math.sin(phase) ** 2 if math.sin(phase) > 0 else 0.0
    return IkTargets(left + np.array([0.0, 0.0, lift]), right, com)


def ik_cases(
    robot: RobotModel, straight_knee_com_height_m: float, lowest_com_height_m: float
) -> list[IkCase]:
    """The four benchmark cases for ``robot``, given its reachable COM height range."""
    left, right = sole_positions(robot)
    nominal = np.array([0.0, 0.0, NOMINAL_COM_HEIGHT_M])

    def constant(com: np.ndarray) -> Callable[[float], IkTargets]:
        targets = IkTargets(left, right, com)
        return lambda t_s: targets

    return [
        IkCase(
            "feasible",
            "COM moved 1 cm forward, 1 cm left, 1 cm down",
            constant(nominal + [0.01, 0.01, -0.01]),
        ),
        IkCase(
            "above_limit",
            "COM 3 cm above the straight-knee height (unreachable)",
            constant(np.array([0.0, 0.0, straight_knee_com_height_m + 0.03])),
        ),
        IkCase(
            "below_limit",
            "COM 6 cm below the lowest reachable height (unreachable)",
            constant(np.array([0.0, 0.0, lowest_com_height_m - 0.06])),
        ),
        IkCase(
            "sway",
            "COM sways +-3 cm at 1 Hz while the left sole lifts 2 cm",
            lambda t: sway_targets(robot, t),
        ),
    ]


def recorded_walk_case(rec, label: str, acceleration_limit_rad_s2: float = 200.0) -> IkCase:  # noqa: ANN001
    """The IK targets of a recording (a ``Recording``: its ``feet`` sole references and
    ``com`` model COM, what the cycle asked of the IK), replayed one per recorded cycle."""
    feet, com_topic = rec.messages.get("feet", []), rec.messages.get("com", [])
    if len(feet) < 2 or len(com_topic) != len(feet):
        raise ValueError(f"{label}: no walk to replay ({len(feet)} feet and {len(com_topic)} com messages)")
    t = rec.column("feet", "t")
    left, right, com = (
        rec.column("feet", "left_ref"),
        rec.column("feet", "right_ref"),
        rec.column("com", "ref"),
    )
    tick_s = float(np.median(np.diff(t)))
    cycles = [
        IkTargets(left[k, :3], right[k, :3], com[k], float(left[k, 5]), float(right[k, 5]))
        for k in range(len(t))
    ]

    def targets(t_s: float) -> IkTargets:
        return cycles[min(int(round(t_s / tick_s)), len(cycles) - 1)]

    return IkCase(
        "walk",
        f"the targets of a recorded walk ({label}, {len(t)} cycles at {1 / tick_s:.0f} Hz), "
        f"ours with the loop's acceleration limit ({acceleration_limit_rad_s2:g} rad/s^2)",
        targets,
        tick_s,
        acceleration_limit_rad_s2,
    )
