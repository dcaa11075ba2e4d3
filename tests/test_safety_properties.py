"""The last gate before the servos, as properties (hypothesis): whatever the IK asks and
whatever was sent before, what passes is finite, within the joint limits and within the
rate limit — and a target beyond a limit is held exactly at it."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from minihumanoid.controllers.robot_model import RobotModel, default_robot_model
from minihumanoid.controllers.safety import safety_filter

ROBOT: RobotModel = default_robot_model()
N = ROBOT.n_joints
DT_S = 0.004
LOW, HIGH = ROBOT.q_lower_rad, ROBOT.q_upper_rad


@st.composite
def previous_commands(draw) -> np.ndarray:  # noqa: ANN001
    """A command that passed the gate before: within the limits."""
    fractions = draw(st.lists(st.floats(0.0, 1.0), min_size=N, max_size=N))
    return LOW + np.array(fractions) * (HIGH - LOW)


targets = st.lists(
    st.one_of(
        st.floats(allow_nan=True, allow_infinity=True, width=64),
        st.floats(-10.0, 10.0),  # mostly near the joints' ranges
    ),
    min_size=N,
    max_size=N,
).map(np.array)


@settings(max_examples=300, deadline=None)
@given(previous=previous_commands(), target=targets)
def test_whatever_passes_is_finite_within_limits_and_rate(previous: np.ndarray, target: np.ndarray) -> None:
    result = safety_filter(ROBOT, target, previous, DT_S)
    q = result.q_cmd
    assert np.isfinite(q).all()
    if not np.isfinite(target).all():  # refused whole: the last command holds
        assert result.rejected and np.array_equal(q, previous)
        return
    assert not result.rejected
    assert (q >= LOW).all() and (q <= HIGH).all()
    step = ROBOT.velocity_limit_rad_s * DT_S
    assert (np.abs(q - previous) <= step * (1 + 1e-12) + 1e-15).all()
    # nothing is changed that needed no change, and a change is reported
    inside = (np.abs(target - previous) <= step) & (target >= LOW) & (target <= HIGH)
    assert np.array_equal(q[inside], target[inside])
    assert result.clamped == (not inside.all())


def test_a_target_beyond_a_limit_is_held_exactly_at_it() -> None:
    """Each joint one small step inside a limit, the target far beyond it: the rate window
    reaches past the limit, so only the limit clamp holds the command (the limit itself)."""
    step = ROBOT.velocity_limit_rad_s * DT_S
    for side, limit, sign in (("upper", HIGH, 1.0), ("lower", LOW, -1.0)):
        previous = limit - sign * 0.25 * step
        result = safety_filter(ROBOT, limit + sign * 0.5, previous, DT_S)
        assert result.clamped, side
        np.testing.assert_array_equal(result.q_cmd, limit, err_msg=side)
