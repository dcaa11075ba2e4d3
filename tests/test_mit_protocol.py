"""The MIT-mode servo codec against the reference firmware's definition of the frames."""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from minihumanoid.drivers.mit_protocol import (
    CLEAR_ERROR,
    DISABLE,
    ENABLE,
    SET_ZERO,
    SPECIAL_FRAMES,
    STATE_NAMES,
    FrameError,
    RangeArrays,
    ServoCommand,
    ServoReply,
    decode_command,
    decode_command_fields,
    decode_mit6_reply,
    decode_reply,
    decode_reply_fields,
    encode_command,
    encode_commands,
    encode_mit6_reply,
    encode_replies,
    encode_reply,
    float_to_uint,
    special_frame_mask,
    special_frame_name,
    uint_to_float,
)
from minihumanoid.drivers.servo_models import SERVO_MODELS, ServoRanges, servo_model
from tests import mit_reference as reference

DM4310 = servo_model("damiao-4310")
MODELS = ["damiao-4310", "damiao-4340", "damiao-8009", "mini-cheetah", "cubemars-ak80-6"]
FIELDS = ("p", "v", "kp", "kd", "t")


def _bounds(r: ServoRanges) -> dict[str, tuple[float, float, int]]:
    return {
        "p": (-r.p_max_rad, r.p_max_rad, 16),
        "v": (-r.v_max_rad_s, r.v_max_rad_s, 12),
        "kp": (0.0, r.kp_max, 12),
        "kd": (0.0, r.kd_max, 12),
        "t": (-r.t_max_nm, r.t_max_nm, 12),
    }


def _codes(frames: np.ndarray) -> list[np.ndarray]:
    """The five codes (p, v, kp, kd, t) of (n, 8) command frames, as unpack_cmd reads them."""
    d = frames.astype(np.int64).T
    return [
        (d[0] << 8) | d[1],
        (d[2] << 4) | (d[3] >> 4),
        ((d[3] & 0xF) << 8) | d[4],
        (d[5] << 4) | (d[6] >> 4),
        ((d[6] & 0xF) << 8) | d[7],
    ]


def _fields(frame: bytes) -> tuple[int, ...]:
    """The five codes of one command frame, unpacked as the firmware's unpack_cmd does."""
    return tuple(int(c[0]) for c in _codes(np.frombuffer(frame, np.uint8).reshape(1, 8)))


def _float32_code(x: float, lo: float, hi: float, bits: int) -> int:
    """The reference C expression, written out once more in numpy float32."""
    f = np.float32
    x32 = f(min(max(x, lo), hi))
    return int(f(f(f(x32 - f(lo)) * f((1 << bits) - 1)) / f(f(hi) - f(lo))))


# --- known frames -------------------------------------------------------------------------


def test_zero_command_encodes_to_the_hand_computed_frame() -> None:
    # p: 12.5 * 65535 / 25 = 32767.5 -> 0x7FFF; v: 30 * 4095 / 60 = 2047.5 -> 0x7FF;
    # kp = kd = 0; t: 10 * 4095 / 20 = 2047.5 -> 0x7FF (truncation, not rounding)
    frame, adjusted = encode_command(ServoCommand(0.0, 0.0, 0.0, 0.0, 0.0), DM4310)
    assert frame.hex().upper() == "7FFF7FF0000007FF"
    assert not adjusted
    frames, flags = encode_commands([0.0], [0.0], [0.0], [0.0], [0.0], RangeArrays.from_ranges([DM4310]))
    assert bytes(frames[0]).hex().upper() == "7FFF7FF0000007FF"
    assert not flags.any()


def test_command_packing_follows_the_firmware_layout() -> None:
    # p = 0x1234, v = 0x567, kp = 0x89A, kd = 0xBCD, t = 0xEF0 pack to 12 34 56 78 9A BC DE F0
    r = DM4310
    codes = {"p": 0x1234, "v": 0x567, "kp": 0x89A, "kd": 0xBCD, "t": 0xEF0}
    b = _bounds(r)
    # the middle of each code's interval, so truncation lands on the code itself
    values = {k: b[k][0] + (codes[k] + 0.5) * (b[k][1] - b[k][0]) / ((1 << b[k][2]) - 1) for k in FIELDS}
    frame, _ = encode_command(ServoCommand(*(values[k] for k in FIELDS)), r)
    assert frame == bytes.fromhex("123456789ABCDEF0")


@pytest.mark.parametrize(
    ("hex_frame", "expected"),
    [
        ("0000000000000000", (-12.5, -30.0, 0.0, 0.0, -10.0)),
        ("FFFFFFFFFFFFFFFF", (12.5, 30.0, 500.0, 5.0, 10.0)),
        # x = u * span / (2^bits - 1) + min with u = 0x7FFF, 0x7FF, 0, 0, 0x7FF
        (
            "7FFF7FF0000007FF",
            (-12.5 + 32767 * 25 / 65535, -30 + 2047 * 60 / 4095, 0.0, 0.0, -10 + 2047 * 20 / 4095),
        ),
        # u = 0x1234, 0x567, 0x89A, 0xBCD, 0xEF0
        (
            "123456789ABCDEF0",
            (
                -12.5 + 0x1234 * 25 / 65535,
                -30 + 0x567 * 60 / 4095,
                0x89A * 500 / 4095,
                0xBCD * 5 / 4095,
                -10 + 0xEF0 * 20 / 4095,
            ),
        ),
    ],
)
def test_decode_command_of_known_frames(hex_frame: str, expected: tuple[float, ...]) -> None:
    cmd = decode_command(bytes.fromhex(hex_frame), DM4310)
    got = (cmd.p_rad, cmd.v_rad_s, cmd.kp, cmd.kd, cmd.t_ff_nm)
    # float32 maths: within a few float32 ulps of each field's range (far below one code:
    # kd's step is 1.2e-3, its tolerance here 2e-6)
    ranges = (DM4310.p_max_rad, DM4310.v_max_rad_s, DM4310.kp_max, DM4310.kd_max, DM4310.t_max_nm)
    tolerance = [8 * float(np.spacing(np.float32(r))) for r in ranges]
    for value, want, tol in zip(got, expected, tolerance, strict=True):
        assert abs(value - want) <= tol, (got, expected, tolerance)


def test_decode_of_a_hand_computed_reply() -> None:
    # D0 = state 1 (enabled) << 4 | id 1; p = 0x8000, v = 0x800, t = 0x800; 30 and 32 degC
    reply = decode_reply(bytes.fromhex("1180008008001E20"), DM4310, expected_servo_id=1)
    assert (reply.servo_id, reply.state, reply.state_name, reply.is_error) == (1, 1, "enabled", False)
    assert reply.p_rad == pytest.approx(-12.5 + 0x8000 * 25 / 65535, abs=2e-6)
    assert reply.v_rad_s == pytest.approx(-30 + 0x800 * 60 / 4095, abs=5e-6)
    assert reply.t_nm == pytest.approx(-10 + 0x800 * 20 / 4095, abs=2e-6)
    assert (reply.t_mos_c, reply.t_rotor_c) == (30, 32)


# --- float <-> uint --------------------------------------------------------------------------


def test_float_to_uint_follows_float32_where_float64_differs() -> None:
    xs = np.linspace(-12.5, 12.5, 40001)
    ours = np.array([float_to_uint(float(x), -12.5, 12.5, 16) for x in xs])
    np.testing.assert_array_equal(ours, [reference.float_to_uint(float(x), -12.5, 12.5, 16) for x in xs])
    float64 = np.array([int((float(x) + 12.5) * 65535 / 25) for x in xs])
    differ = np.flatnonzero(ours != float64)
    # the firmware pitfall DESIGN §9 names: some values, one code apart, never more
    assert 0 < differ.size < 0.01 * xs.size
    assert np.abs(ours - float64).max() == 1
    for i in differ:
        assert ours[i] == _float32_code(float(xs[i]), -12.5, 12.5, 16)
    # the vectorised encoder does the same float32 maths
    frames, _ = encode_commands(xs, 0.0, 0.0, 0.0, 0.0, RangeArrays.from_ranges([DM4310] * xs.size))
    np.testing.assert_array_equal(_codes(frames)[0], ours)
    # one concrete case: (x + 12.5) * 65535 / 25 = 6234.99.. in float64; float32(-10.1215) is
    # a little larger, so the firmware's float32 maths reaches 6235
    assert int((-10.1215 + 12.5) * 65535 / 25) == 6234
    assert float_to_uint(-10.1215, -12.5, 12.5, 16) == 6235


def test_uint_to_float_is_the_float32_expression() -> None:
    f = np.float32
    for u in (0, 1, 2047, 2048, 4094, 4095):
        expected = f(f(f(f(u) * f(20.0)) / f(4095.0)) + f(-10.0))
        assert uint_to_float(u, -10.0, 10.0, 12) == float(expected)
    with pytest.raises(ValueError, match="outside"):
        uint_to_float(4096, -10.0, 10.0, 12)


def test_float_to_uint_clamps_and_truncates() -> None:
    assert float_to_uint(1e30, -10.0, 10.0, 12) == 4095
    assert float_to_uint(-1e30, -10.0, 10.0, 12) == 0
    assert float_to_uint(10.0, -10.0, 10.0, 12) == 4095
    assert float_to_uint(-10.0, -10.0, 10.0, 12) == 0
    # just below the upper boundary of code 2047 (2047.9999 steps) is still 2047
    assert float_to_uint(-10 + 2047.999 * 20 / 4095, -10.0, 10.0, 12) == 2047
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="finite"):
            float_to_uint(bad, -10.0, 10.0, 12)


# --- round trips, clamping, vectorised == scalar ------------------------------------------


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("field", FIELDS)
def test_command_round_trip_within_one_step_over_the_whole_range(model: str, field: str) -> None:
    r = servo_model(model)
    lo, hi, bits = _bounds(r)[field]
    step = (hi - lo) / ((1 << bits) - 1)
    sweep = 4 * (1 << bits) + 1  # a quarter step apart: every code is hit
    xs = np.concatenate([np.linspace(lo, hi, sweep), [lo, hi, lo + step / 2, hi - step / 2]])
    n = xs.size
    ranges = RangeArrays.from_ranges([r] * n)
    values = {k: np.full(n, 0.5 * (_bounds(r)[k][0] + _bounds(r)[k][1])) for k in FIELDS}
    values[field] = xs
    frames, adjusted = encode_commands(*(values[k] for k in FIELDS), ranges)
    assert not adjusted.any()
    decoded = dict(zip(FIELDS, decode_command_fields(frames, ranges), strict=True))
    error = decoded[field] - xs
    # truncation: never above the value by more than float32 noise, at most one step below
    assert error.max() <= 1e-6 * max(abs(lo), hi)
    assert error.min() >= -step * (1 + 1e-3)
    codes = _codes(frames[:sweep])[FIELDS.index(field)]
    assert np.all(np.diff(codes) >= 0)  # monotone
    assert codes[0] == 0 and codes[-1] == (1 << bits) - 1  # the ends reach the end codes
    assert len(np.unique(codes)) == 1 << bits  # the dense sweep hits every code


@pytest.mark.parametrize("model", MODELS)
def test_out_of_range_values_encode_as_the_range_ends(model: str) -> None:
    r = servo_model(model)
    b = _bounds(r)
    ranges = RangeArrays.from_ranges([r] * 4)
    beyond = {k: [b[k][1] + 1.0, b[k][1] * 1e6, b[k][0] - 1.0, -1e300] for k in FIELDS}
    ends = {k: [b[k][1], b[k][1], b[k][0], b[k][0]] for k in FIELDS}
    # t just under its end so the all-maximum rows are not a special frame to move
    beyond["t"][:2] = ends["t"][:2] = [0.0, 0.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warning for 1e300
        got, _ = encode_commands(*(beyond[k] for k in FIELDS), ranges)
    want, _ = encode_commands(*(ends[k] for k in FIELDS), ranges)
    np.testing.assert_array_equal(got, want)
    assert _fields(bytes(got[0]))[:4] == (0xFFFF, 0xFFF, 0xFFF, 0xFFF)
    assert _fields(bytes(got[2])) == (0, 0, 0, 0, 0)
    scalar, _ = encode_command(ServoCommand(*(beyond[k][3] for k in FIELDS)), r)
    assert scalar == bytes(want[3])


def test_vectorised_encoding_equals_the_reference_one_value_at_a_time() -> None:
    """The package's codec (vectorised; its scalar conveniences the same code on one servo)
    against the reference written one value at a time (tests/mit_reference.py)."""
    rng = np.random.default_rng(7)
    models = [SERVO_MODELS[name] for name in rng.choice(sorted(SERVO_MODELS), size=500)]
    ranges = RangeArrays.from_ranges(models)
    b = [_bounds(r) for r in models]
    # 1.2 x the range: about a sixth of the values are clamped
    values = {k: np.array([rng.uniform(-1.2, 1.2) * bi[k][1] for bi in b]) for k in FIELDS}
    frames, adjusted = encode_commands(*(values[k] for k in FIELDS), ranges)
    for i, r in enumerate(models):
        command = ServoCommand(*(float(values[k][i]) for k in FIELDS))
        frame, flag = reference.encode_command(command, r)
        assert bytes(frames[i]) == frame, i
        assert adjusted[i] == flag
        assert encode_command(command, r) == (frame, flag)
    decoded = decode_command_fields(frames, ranges)
    for i in range(0, 500, 37):
        cmd = reference.decode_command(bytes(frames[i]), models[i])
        assert (cmd.p_rad, cmd.v_rad_s, cmd.kp, cmd.kd, cmd.t_ff_nm) == tuple(float(d[i]) for d in decoded)
        assert decode_command(bytes(frames[i]), models[i]) == cmd


def test_scalar_inputs_broadcast_to_every_servo() -> None:
    ranges = RangeArrays.from_ranges([DM4310] * 3)
    frames, _ = encode_commands(0.0, [0.0, 1.0, 2.0], 10.0, 0.5, 0.0, ranges)
    assert frames.shape == (3, 8) and frames.dtype == np.uint8
    assert bytes(frames[0]) == encode_command(ServoCommand(0.0, 0.0, 10.0, 0.5, 0.0), DM4310)[0]
    with pytest.raises(ValueError, match="v_rad_s must be a number or an array of 3"):
        encode_commands(0.0, [0.0, 1.0], 10.0, 0.5, 0.0, ranges)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_commands_are_refused_naming_the_index(bad: float) -> None:
    ranges = RangeArrays.from_ranges([DM4310] * 9)
    kd = np.full(9, 0.5)
    kd[7] = bad
    with pytest.raises(ValueError, match=r"kd\[7\] is not finite"):
        encode_commands(0.0, 0.0, 10.0, kd, 0.0, ranges)
    with pytest.raises(ValueError, match="t_ff_nm is not finite"):
        encode_command(ServoCommand(0.0, 0.0, 10.0, 0.5, bad), DM4310)
    with pytest.raises(ValueError, match=r"p_rad\[0\] is not finite"):
        encode_replies(1, 1, [bad] + [0.0] * 8, 0.0, 0.0, 30, 30, ranges)


# --- special frames ------------------------------------------------------------------------


def _command_with_torque_code(r: ServoRanges, code: int) -> ServoCommand:
    """All fields at their maximum but the torque, at the middle of ``code``'s interval."""
    t = -r.t_max_nm + (code + 0.5) * 2 * r.t_max_nm / 4095
    assert float_to_uint(t, -r.t_max_nm, r.t_max_nm, 12) == code
    return ServoCommand(r.p_max_rad, r.v_max_rad_s, r.kp_max, r.kd_max, t)


@pytest.mark.parametrize(
    ("code", "sent", "special"),
    [
        (0xFFB, 0xFFA, "clear_error"),  # FFA is 1 away, FFF 4
        (0xFFC, 0xFFA, "enable"),  # FFA 2 away, FFF 3 (FFB, FFD are special themselves)
        (0xFFD, 0xFFF, "disable"),  # FFF 2 away, FFA 3
        (0xFFE, 0xFFF, "set_zero"),  # FFF 1 away
        (0xFFA, 0xFFA, None),  # the neighbours that are not special go out unchanged
        (0xFFF, 0xFFF, None),
        (0xFF9, 0xFF9, None),
    ],
)
@pytest.mark.parametrize("model", ["damiao-4310", "mini-cheetah", "damiao-8009"])
def test_commands_that_encode_to_a_special_frame_are_moved_off_it(
    model: str, code: int, sent: int, special: str | None
) -> None:
    r = servo_model(model)
    cmd = _command_with_torque_code(r, code)
    would_be = bytes.fromhex(f"FFFFFFFFFFFFF{code:03X}")
    assert special_frame_name(would_be) == special
    frame, adjusted = encode_command(cmd, r)
    assert special_frame_name(frame) is None
    assert _fields(frame) == (0xFFFF, 0xFFF, 0xFFF, 0xFFF, sent)
    assert adjusted == (special is not None)
    frames, flags = encode_commands(
        cmd.p_rad, cmd.v_rad_s, cmd.kp, cmd.kd, [cmd.t_ff_nm] * 2, RangeArrays.from_ranges([r] * 2)
    )
    assert bytes(frames[0]) == bytes(frames[1]) == frame
    assert flags.tolist() == [adjusted, adjusted]


def test_near_special_commands_with_another_field_below_maximum_are_untouched() -> None:
    r = DM4310
    cmd = _command_with_torque_code(r, 0xFFC)
    lower_kd = ServoCommand(cmd.p_rad, cmd.v_rad_s, cmd.kp, r.kd_max * 0.999, cmd.t_ff_nm)
    frame, adjusted = encode_command(lower_kd, r)
    assert not adjusted and _fields(frame)[4] == 0xFFC and _fields(frame)[3] < 0xFFF


def test_special_frames_are_recognised_and_not_decoded_as_commands() -> None:
    assert SPECIAL_FRAMES == {
        ENABLE: "enable",
        DISABLE: "disable",
        SET_ZERO: "set_zero",
        CLEAR_ERROR: "clear_error",
    }
    assert ENABLE.hex().upper() == "FFFFFFFFFFFFFFFC"
    raw = np.frombuffer(ENABLE + DISABLE + bytes(8) + SET_ZERO + CLEAR_ERROR + b"\xff" * 8, np.uint8).reshape(
        6, 8
    )
    assert special_frame_mask(raw).tolist() == [True, True, False, True, True, False]
    for frame, name in SPECIAL_FRAMES.items():
        with pytest.raises(FrameError, match=name) as info:
            decode_command(frame, DM4310)
        assert info.value.reason == "special"


@pytest.mark.parametrize("length", [0, 6, 7, 9])
def test_frames_of_the_wrong_length_are_refused(length: int) -> None:
    for decode in (decode_command, decode_reply):
        with pytest.raises(FrameError) as info:
            decode(bytes(length), DM4310)
        assert info.value.reason == "dlc"


# --- replies -------------------------------------------------------------------------------


@pytest.mark.parametrize("model", MODELS)
def test_reply_round_trip_within_one_step(model: str) -> None:
    r = servo_model(model)
    n = 20001
    ranges = RangeArrays.from_ranges([r] * n)
    s = np.linspace(-1.0, 1.0, n)
    p, v, t = s * r.p_max_rad, -s * r.v_max_rad_s, s[::-1] * r.t_max_nm
    ids = np.arange(n) % 16
    states = np.where(np.arange(n) % 3 == 0, 0xA, 1)
    raw = encode_replies(ids, states, p, v, t, np.arange(n) % 120, 25.6, ranges)
    nibble, state, p2, v2, t2, t_mos, t_rotor = decode_reply_fields(raw, ranges)
    np.testing.assert_array_equal(nibble, ids)
    np.testing.assert_array_equal(state, states)
    np.testing.assert_array_equal(t_mos, np.arange(n) % 120)
    assert (t_rotor == 26).all()  # rounded
    for got, want, half_range, bits in (
        (p2, p, r.p_max_rad, 16),
        (v2, v, r.v_max_rad_s, 12),
        (t2, t, r.t_max_nm, 12),
    ):
        step = 2 * half_range / ((1 << bits) - 1)
        assert np.abs(got - want).max() <= step * (1 + 1e-3)
    for i in range(0, n, 997):  # the reference and the scalar path: the same bytes and values
        reply = ServoReply(int(ids[i]), int(states[i]), float(p[i]), float(v[i]), float(t[i]), i % 120, 26)
        assert reference.encode_reply(reply, r) == bytes(raw[i]) == encode_reply(reply, r)
        back = reference.decode_reply(bytes(raw[i]), r, expected_servo_id=int(ids[i]))
        assert (back.p_rad, back.v_rad_s, back.t_nm) == (float(p2[i]), float(v2[i]), float(t2[i]))
        assert back.is_error == (states[i] == 0xA)
        assert decode_reply(bytes(raw[i]), r, expected_servo_id=int(ids[i])) == back


def test_reply_servo_id_is_the_low_nibble_and_temperatures_saturate() -> None:
    reply = ServoReply(0x13, 1, 0.0, 0.0, 0.0, 300, -5)
    frame = encode_reply(reply, DM4310)
    assert frame[0] == 0x13 and frame[6:] == bytes([255, 0])
    assert decode_reply(frame, DM4310, expected_servo_id=0x13).servo_id == 0x13
    assert decode_reply(frame, DM4310).servo_id == 3


def test_reply_for_another_servo_is_an_id_mismatch() -> None:
    frame = encode_reply(ServoReply(2, 1, 0.0, 0.0, 0.0, 30, 30), DM4310)
    with pytest.raises(FrameError, match="expected servo 3") as info:
        decode_reply(frame, DM4310, expected_servo_id=3)
    assert info.value.reason == "id_mismatch"


@pytest.mark.parametrize("state", [2, 3, 4, 7, 0xF])
def test_reply_with_an_unknown_state_code_is_refused(state: int) -> None:
    frame = bytes([(state << 4) | 1]) + bytes.fromhex("7FFF7FF7FF1E1E")
    with pytest.raises(FrameError, match=f"0x{state:X}") as info:
        decode_reply(frame, DM4310, expected_servo_id=1)
    assert info.value.reason == "state"


@pytest.mark.parametrize(
    ("state", "name", "error"),
    [
        (0x0, "disabled", False),
        (0x1, "enabled", False),
        (0x8, "over_voltage", True),
        (0x9, "under_voltage", True),
        (0xA, "over_current", True),
        (0xB, "mos_over_temperature", True),
        (0xC, "rotor_over_temperature", True),
        (0xD, "communication_lost", True),
        (0xE, "overload", True),
    ],
)
def test_damiao_state_codes(state: int, name: str, error: bool) -> None:
    reply = decode_reply(bytes([(state << 4) | 5]) + bytes(7), DM4310, expected_servo_id=5)
    assert (reply.state, reply.state_name, reply.is_error) == (state, name, error)


def test_encode_replies_refuses_state_codes_that_do_not_fit() -> None:
    ranges = RangeArrays.from_ranges([DM4310] * 2)
    with pytest.raises(ValueError, match=r"state\[1\]"):
        encode_replies([1, 2], [1, 16], 0.0, 0.0, 0.0, 30, 30, ranges)


# --- models and ranges ----------------------------------------------------------------------


def test_servo_models_table() -> None:
    assert servo_model("damiao-4310") == ServoRanges(12.5, 30.0, 10.0, 500.0, 5.0)
    with pytest.raises(ValueError, match=r"unknown servo model 'dm9999'; known: .*damiao-4310"):
        servo_model("dm9999")
    with pytest.raises(ValueError, match="t_max_nm must be a finite number > 0"):
        ServoRanges(12.5, 30.0, -10.0)
    with pytest.raises(ValueError, match="kd_max"):
        ServoRanges(12.5, 30.0, 10.0, 500.0, float("nan"))


def test_range_arrays_validate_their_input() -> None:
    ranges = RangeArrays.from_ranges([DM4310, servo_model("damiao-8009")])
    assert len(ranges) == 2 and ranges.t_max_nm.tolist() == [10.0, 54.0]
    assert ranges[1] == servo_model("damiao-8009")
    with pytest.raises(ValueError, match="v_max_rad_s has 1 servos, p_max_rad has 2"):
        RangeArrays([1.0, 2.0], [1.0], [1.0, 1.0], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"kp_max\[1\] must be finite and > 0"):
        RangeArrays([1.0, 2.0], [1.0, 1.0], [1.0, 1.0], [1.0, 0.0], [1.0, 1.0])


@settings(max_examples=400, deadline=None)
@given(
    model=st.sampled_from(MODELS),
    field=st.sampled_from(FIELDS),
    fraction=st.floats(0.0, 1.0),
    others=st.lists(st.floats(0.0, 0.999), min_size=5, max_size=5),
)
def test_any_value_in_range_decodes_to_the_code_just_below_it(
    model: str, field: str, fraction: float, others: list[float]
) -> None:
    """Property (hypothesis): the firmware truncates, so decode(encode(x)) is never above x
    (beyond float32 rounding) and less than one step below it — whatever the other fields."""
    r = servo_model(model)
    bounds = _bounds(r)
    values = {
        k: bounds[k][0] + f * (bounds[k][1] - bounds[k][0]) for k, f in zip(FIELDS, others, strict=True)
    }
    lo, hi, bits = bounds[field]
    values[field] = x = lo + fraction * (hi - lo)
    step = (hi - lo) / ((1 << bits) - 1)
    frames, adjusted = encode_commands(*([values[k]] for k in FIELDS), RangeArrays.from_ranges([r]))
    decoded = dict(zip(FIELDS, decode_command_fields(frames, RangeArrays.from_ranges([r])), strict=True))
    if adjusted[0]:  # moved off a special frame: only the torque field may move, by one code
        assert field != "t" or abs(decoded["t"][0] - x) <= 2 * step
        return
    below = x - float(decoded[field][0])
    float32_noise = 4 * np.finfo(np.float32).eps * max(abs(lo), abs(hi))
    assert -float32_noise <= below < step + float32_noise, (x, below, step)


# --- the codec's own checks: each bound, each field's name, each message --------------------


@pytest.mark.parametrize("bits", [1, 12, 24])
def test_every_width_from_1_to_24_bits_quantises(bits: int) -> None:
    assert float_to_uint(1.0, -1.0, 1.0, bits) == (1 << bits) - 1
    assert uint_to_float((1 << bits) - 1, -1.0, 1.0, bits) == 1.0


@pytest.mark.parametrize("bits", [0, 25, 12.0, "12"])
def test_a_width_outside_1_to_24_bits_is_refused(bits: object) -> None:
    with pytest.raises(ValueError, match=rf"^bits must be an integer in 1\.\.24, got {bits!r}$"):
        float_to_uint(0.0, -1.0, 1.0, bits)  # type: ignore[arg-type]


@pytest.mark.parametrize(("x_min", "x_max"), [(-math.inf, 1.0), (-1.0, math.nan), (1.0, -1.0), (1.0, 1.0)])
def test_a_span_that_is_not_finite_and_increasing_is_refused(x_min: float, x_max: float) -> None:
    message = rf"^need finite x_min < x_max, got \[{re.escape(repr(x_min))}, {re.escape(repr(x_max))}\]$"
    with pytest.raises(ValueError, match=message):
        float_to_uint(0.0, x_min, x_max, 12)
    with pytest.raises(ValueError, match=message):
        uint_to_float(0, x_min, x_max, 12)


def test_a_code_outside_its_width_is_refused() -> None:
    with pytest.raises(ValueError, match=r"^code 4096 is outside 0\.\.4095$"):
        uint_to_float(4096, -1.0, 1.0, 12)


@pytest.mark.parametrize(("decode", "what"), [(decode_command, "command"), (decode_reply, "reply")])
def test_a_frame_of_the_wrong_length_says_which_and_how_long(decode, what: str) -> None:  # noqa: ANN001
    with pytest.raises(FrameError, match=f"^{what} has 7 bytes, an MIT-mode frame has 8$"):
        decode(bytes(7), DM4310)


def test_messages_of_special_frames_and_foreign_replies() -> None:
    with pytest.raises(FrameError, match="^FFFFFFFFFFFFFFFC is the enable special frame, not a command$"):
        decode_command(ENABLE, DM4310)
    with pytest.raises(FrameError, match=r"nibble 0x2, expected servo 19 \(nibble 0x3\)$"):
        decode_reply(bytes([0x12, 0x80, 0, 0x80, 0x08, 0, 30, 30]), DM4310, expected_servo_id=19)


def test_reply_temperatures_decode_as_integers() -> None:
    ranges = RangeArrays.from_ranges([DM4310])
    frames = encode_replies(1, 1, 0.0, 0.0, 0.0, 40, 41, ranges)
    *_, t_mos, t_rotor = decode_reply_fields(frames, ranges)
    assert t_mos.dtype == np.int64 and t_rotor.dtype == np.int64 and (t_mos[0], t_rotor[0]) == (40, 41)


def test_every_state_code_0_to_15_encodes_and_the_first_one_outside_is_named() -> None:
    ranges = RangeArrays.from_ranges([DM4310] * 16)
    frames = encode_replies(np.arange(16), np.arange(16), 0.0, 0.0, 0.0, 30, 30, ranges)
    assert [f[0] >> 4 for f in frames] == list(range(16))
    for state in range(16):
        assert encode_reply(ServoReply(1, state, 0.0, 0.0, 0.0, 30, 30), DM4310)[0] >> 4 == state
    three = RangeArrays.from_ranges([DM4310] * 3)
    for states, index, value in (([0, 15, 16], 2, 16.0), ([1, -1, 1], 1, -1.0), ([1, 1, 2.5], 2, 2.5)):
        with pytest.raises(
            ValueError, match=rf"^state\[{index}\] must be an integer code 0\.\.15, got {value!r}$"
        ):
            encode_replies(1, states, 0.0, 0.0, 0.0, 30, 30, three)
    for state in (16, -1):
        with pytest.raises(ValueError, match=rf"^state must be a code 0\.\.15, got {state}$"):
            encode_reply(ServoReply(1, state, 0.0, 0.0, 0.0, 30, 30), DM4310)


def test_vectorised_reply_temperatures_saturate_at_0_and_255_without_touching_their_neighbour() -> None:
    ranges = RangeArrays.from_ranges([DM4310] * 4)
    frames = encode_replies(1, 1, 0.0, 0.0, 0.0, [-5, 256, 300, 254.6], [0, 1, 2, 3], ranges)
    assert frames[:, 6].tolist() == [0, 255, 255, 255] and frames[:, 7].tolist() == [0, 1, 2, 3]
    assert frames[:, 5].tolist() == [0xFF] * 4  # the torque code's low byte (t = 0: code 2047)


@pytest.mark.parametrize(
    "field", ["servo_id_nibble", "state", "t_mos_c", "t_rotor_c", "p_rad", "v_rad_s", "t_nm"]
)
def test_a_non_finite_reply_field_is_named(field: str) -> None:
    values = {
        "servo_id_nibble": 1,
        "state": 1,
        "p_rad": 0.0,
        "v_rad_s": 0.0,
        "t_nm": 0.0,
        "t_mos_c": 30,
        "t_rotor_c": 30,
    }
    values[field] = [0.0, math.nan]
    with pytest.raises(ValueError, match=rf"^{field}\[1\] is not finite"):
        encode_replies(**values, ranges=RangeArrays.from_ranges([DM4310] * 2))


@pytest.mark.parametrize("field", ["p_max_rad", "v_max_rad_s", "t_max_nm", "kp_max", "kd_max"])
def test_each_range_array_is_checked_by_name_and_read_only(field: str) -> None:
    good = {
        "p_max_rad": [12.5],
        "v_max_rad_s": [30.0],
        "t_max_nm": [10.0],
        "kp_max": [500.0],
        "kd_max": [5.0],
    }
    with pytest.raises(ValueError, match=rf"^{field}\[0\] must be finite and > 0, got -1\.0$"):
        RangeArrays(**{**good, field: [-1.0]})
    with pytest.raises(ValueError, match=rf"^{field} must be one-dimensional, got shape \(1, 1\)$"):
        RangeArrays(**{**good, field: [[1.0]]})
    ranges = RangeArrays(**{name: value[0] for name, value in good.items()})  # a scalar: one servo
    array = getattr(ranges, field)
    assert array.shape == (1,) and array.dtype == np.float64 and not array.flags.writeable
    integers = RangeArrays(**{name: [int(value[0]) + 1] for name, value in good.items()})
    assert getattr(integers, field).dtype == np.float64


def test_range_arrays_index_back_to_every_field() -> None:
    odd = ServoRanges(1.5, 2.5, 3.5, 4.5, 6.5)  # no field equal to a default
    assert RangeArrays.from_ranges([DM4310, odd])[1] == odd


def test_a_field_of_the_wrong_length_is_named_with_its_shape() -> None:
    with pytest.raises(ValueError, match=r"^v_rad_s must be a number or an array of 3, got shape \(2,\)$"):
        encode_replies(1, 1, 0.0, [0.0, 0.0], 0.0, 30, 30, RangeArrays.from_ranges([DM4310] * 3))


def test_a_bus_of_no_servos_encodes_no_frames() -> None:
    empty = RangeArrays([], [], [], [], [])
    frames, adjusted = encode_commands([], [], [], [], [], empty)
    assert frames.shape == (0, 8) and adjusted.shape == (0,)


def test_the_reply_id_is_the_low_nibble_of_any_integer() -> None:
    frames = encode_replies([0x13, -1, 0x20], 1, 0.0, 0.0, 0.0, 30, 30, RangeArrays.from_ranges([DM4310] * 3))
    assert [f[0] & 0xF for f in frames] == [0x3, 0xF, 0x0]


def test_a_six_byte_reply_is_refused_when_it_is_not_one() -> None:
    from minihumanoid.drivers.mit_protocol import decode_mit6_reply, encode_mit6_reply, read_reply

    r = servo_model("mini-cheetah")
    frame = encode_mit6_reply(0x21, 0.5, -1.0, 2.0, r)
    assert len(frame) == 6 and frame[0] == 0x21
    assert read_reply(frame, r, 0x21).p_rad == pytest.approx(0.5, abs=4e-4)
    with pytest.raises(FrameError, match="must be 6 bytes") as dlc:
        decode_mit6_reply(frame + b"\x00\x00", r)
    assert dlc.value.reason == "dlc"
    with pytest.raises(FrameError, match="expected servo 0x22") as other:
        decode_mit6_reply(frame, r, expected_servo_id=0x22)
    assert other.value.reason == "id_mismatch"
    with pytest.raises(FrameError) as damiao:  # a Damiao model reads 8 bytes, not 6
        read_reply(frame, DM4310)
    assert damiao.value.reason == "dlc"
    with pytest.raises(ValueError, match="0..255"):
        encode_mit6_reply(0x100, 0.0, 0.0, 0.0, r)


@settings(max_examples=300, deadline=None)
@given(
    model=st.sampled_from(MODELS),
    fractions=st.lists(st.floats(-1.3, 1.3), min_size=5, max_size=5),
    servo_id=st.integers(0, 0xFF),
    state=st.sampled_from(sorted(STATE_NAMES)),
    temps=st.tuples(st.floats(-20.0, 300.0), st.floats(-20.0, 300.0)),
)
def test_every_scalar_convenience_is_the_reference_on_one_servo(
    model: str, fractions: list[float], servo_id: int, state: int, temps: tuple[float, float]
) -> None:
    """Commands, replies (both layouts), codes: the package's one-servo path (the vectorised
    codec) and the reference (one value at a time), bit for bit, clamped values included."""
    r = servo_model(model)
    b = _bounds(r)
    command = ServoCommand(*(f * b[k][1] for f, k in zip(fractions, FIELDS, strict=True)))
    frame = reference.encode_command(command, r)
    assert encode_command(command, r) == frame
    if special_frame_name(frame[0]) is None:
        assert decode_command(frame[0], r) == reference.decode_command(frame[0], r)
    p, v, t = command.p_rad, command.v_rad_s, command.t_ff_nm
    reply = ServoReply(servo_id, state, p, v, t, *temps)
    data = reference.encode_reply(reply, r)
    assert encode_reply(reply, r) == data
    assert decode_reply(data, r, servo_id) == reference.decode_reply(data, r, servo_id)
    six = reference.encode_mit6_reply(servo_id, p, v, t, r)
    assert encode_mit6_reply(servo_id, p, v, t, r) == six
    assert decode_mit6_reply(six, r, servo_id) == reference.decode_mit6_reply(six, r, servo_id)
    for code, bits in (
        (int(abs(fractions[0]) * 4095) % 4096, 12),
        (int(abs(fractions[1]) * 65535) % 65536, 16),
    ):
        assert uint_to_float(code, -r.t_max_nm, r.t_max_nm, bits) == reference.uint_to_float(
            code, -r.t_max_nm, r.t_max_nm, bits
        )
