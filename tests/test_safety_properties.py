"""The last gates before the servos, as properties (hypothesis): whatever the IK asks and
whatever was sent before, what the safety filter passes is finite, within the joint limits
and within the rate limit — and a target beyond a limit is held exactly at it; whatever
the driver is given, it sends every servo one valid frame within its ranges, or nothing."""

from __future__ import annotations

import uuid

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from minihumanoid.controllers.robot_model import RobotModel, default_robot_model
from minihumanoid.controllers.safety import safety_filter
from minihumanoid.drivers.can_robot import robot_actuator_table
from minihumanoid.drivers.mit_protocol import decode_command, special_frame_name
from minihumanoid.drivers.robot_driver import RobotDriver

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


# --- the driver: the last gate before the buses --------------------------------------------

TABLE = robot_actuator_table(ROBOT)
commands = st.lists(
    st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.floats(-1e3, 1e3)),
    min_size=N,
    max_size=N,
).map(np.array)


@settings(max_examples=150, deadline=None)
@given(q=commands, dq=commands, kp=commands, kd=commands, tau=commands)
def test_the_driver_sends_a_valid_frame_per_servo_or_nothing_at_all(q, dq, kp, kd, tau) -> None:  # noqa: ANN001
    """Property (hypothesis): whatever the five command rows hold, the driver either refuses
    them (a ValueError, not one frame on any bus) or sends every servo one frame that is no
    special frame and that the servo decodes to finite values within its ranges."""
    ends = {}
    for name in TABLE.bus_names:
        channel = f"gate-{uuid.uuid4().hex[:8]}-{name}"
        ends[name] = (
            can.Bus(interface="virtual", channel=channel),
            can.Bus(interface="virtual", channel=channel),
        )
    try:
        driver = RobotDriver(TABLE, {name: pair[0] for name, pair in ends.items()})
        finite = all(np.isfinite(row).all() for row in (q, dq, kp, kd, tau))
        try:
            driver.send_targets(q, dq, kp, kd, tau)
        except ValueError as exc:
            assert not finite and "is not finite; nothing sent" in str(exc)
            assert all(pair[1].recv(0.0) is None for pair in ends.values())
            return
        assert finite
        for name, (_, servo_end) in ends.items():
            frames = list(iter(lambda e=servo_end: e.recv(0.0), None))
            on_bus = TABLE.on_bus(name)
            assert sorted(f.arbitration_id for f in frames) == sorted(a.servo_id for a in on_bus)
            for frame in frames:
                (a,) = [a for a in on_bus if a.servo_id == frame.arbitration_id]
                data = bytes(frame.data)
                assert special_frame_name(data) is None
                got = decode_command(data, a.ranges)
                r = a.ranges
                assert abs(got.p_rad) <= r.p_max_rad and abs(got.v_rad_s) <= r.v_max_rad_s
                assert (
                    0.0 <= got.kp <= r.kp_max and 0.0 <= got.kd <= r.kd_max and abs(got.t_ff_nm) <= r.t_max_nm
                )
    finally:
        for pair in ends.values():
            for bus in pair:
                bus.shutdown()
