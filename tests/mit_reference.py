"""The MIT-mode codec one value at a time, written from the firmware's maths
independently of the package's vectorised codec (``drivers/mit_protocol.py``), whose
scalar conveniences are that codec on one servo: the reference the tests hold it to
(``tests/test_mit_protocol.py``), beside the firmware's own C (``test_mit_firmware_oracle``).
"""

from __future__ import annotations

import math

import numpy as np

from minihumanoid.drivers.mit_protocol import (  # the constants and argument checks, not the maths
    _ALL_ONES_BUT_TORQUE,
    _CMD_BITS,
    _CMD_NAMES,
    _TORQUE_MOVES,
    FRAME_BYTES,
    STATE_UNREPORTED,
    ServoCommand,
    ServoReply,
    _check_bits,
    _check_span,
)
from minihumanoid.drivers.servo_models import ServoRanges

_TORQUE_MOVES_LIST = [int(c) for c in _TORQUE_MOVES]


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """``x`` quantised as the firmware does it: clamp, then single-precision maths.

    Same operations, in the same order, as the reference firmware's
    ``(int)((x - offset) * ((float)((1 << bits) - 1)) / span)`` (bgkatz/motorcontrol
    Core/Src/math_ops.c, also Damiao's example code), after clamping to [x_min, x_max] as
    the hosts do: truncation toward zero, every intermediate a float32. NaN/inf refused.
    """
    _check_bits(bits)
    _check_span(x_min, x_max)
    if not math.isfinite(x):
        raise ValueError(f"value must be finite, got {x!r}")
    lo = np.float32(x_min)
    hi = np.float32(x_max)
    # clamp before rounding to float32: the same result (rounding is monotone), no overflow
    x32 = np.float32(min(max(float(x), float(x_min)), float(x_max)))
    span = np.float32(hi - lo)
    steps = np.float32((1 << bits) - 1)
    return int(np.float32(np.float32(np.float32(x32 - lo) * steps) / span))


def uint_to_float(u: int, x_min: float, x_max: float, bits: int) -> float:
    """The value a code stands for, as the firmware computes it (float32):
    ``((float)u) * span / ((float)((1 << bits) - 1)) + offset`` (math_ops.c)."""
    _check_bits(bits)
    _check_span(x_min, x_max)
    if not 0 <= u < (1 << bits):
        raise ValueError(f"code {u!r} is outside 0..{(1 << bits) - 1}")
    lo = np.float32(x_min)
    span = np.float32(np.float32(x_max) - lo)
    steps = np.float32((1 << bits) - 1)
    return float(np.float32(np.float32(np.float32(np.float32(u) * span) / steps) + lo))


def encode_command(cmd: ServoCommand, ranges: ServoRanges) -> tuple[bytes, bool]:
    """One command frame and whether its torque was moved off a special frame."""
    bounds = (
        (cmd.p_rad, -ranges.p_max_rad, ranges.p_max_rad),
        (cmd.v_rad_s, -ranges.v_max_rad_s, ranges.v_max_rad_s),
        (cmd.kp, 0.0, ranges.kp_max),
        (cmd.kd, 0.0, ranges.kd_max),
        (cmd.t_ff_nm, -ranges.t_max_nm, ranges.t_max_nm),
    )
    word = 0
    for name, bits, (value, lo, hi) in zip(_CMD_NAMES, _CMD_BITS, bounds, strict=True):  # pragma: no mutate
        if not math.isfinite(value):
            raise ValueError(f"{name} is not finite: {value!r}")
        word = (word << bits) | float_to_uint(value, lo, hi, bits)
    adjusted = False
    if word >> 12 == _ALL_ONES_BUT_TORQUE:
        moved = _TORQUE_MOVES_LIST[word & 0xFFF]
        adjusted = moved != word & 0xFFF
        word = (word & ~0xFFF) | moved
    return word.to_bytes(FRAME_BYTES, "big"), adjusted  # pragma: no mutate (big is the default)


def decode_command(data: bytes, ranges: ServoRanges) -> ServoCommand:
    """What a servo with these ranges makes of a command frame's values, unchecked (the
    package refuses a wrong length and the special frames)."""
    p = int.from_bytes(data[0:2], "big")  # pragma: no mutate (big is the default)
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return ServoCommand(
        p_rad=uint_to_float(p, -ranges.p_max_rad, ranges.p_max_rad, 16),
        v_rad_s=uint_to_float(v, -ranges.v_max_rad_s, ranges.v_max_rad_s, 12),
        kp=uint_to_float(kp, 0.0, ranges.kp_max, 12),
        kd=uint_to_float(kd, 0.0, ranges.kd_max, 12),
        t_ff_nm=uint_to_float(t, -ranges.t_max_nm, ranges.t_max_nm, 12),
    )


def encode_reply(reply: ServoReply, ranges: ServoRanges) -> bytes:
    """One reply frame (scalar ``encode_replies``, same maths)."""
    if not 0 <= reply.state <= 0xF:
        raise ValueError(f"state must be a code 0..15, got {reply.state!r}")
    p = float_to_uint(reply.p_rad, -ranges.p_max_rad, ranges.p_max_rad, 16)
    v = float_to_uint(reply.v_rad_s, -ranges.v_max_rad_s, ranges.v_max_rad_s, 12)
    t = float_to_uint(reply.t_nm, -ranges.t_max_nm, ranges.t_max_nm, 12)
    temps = [min(max(round(c), 0), 255) for c in (reply.t_mos_c, reply.t_rotor_c)]
    d0 = (reply.state << 4) | (reply.servo_id & 0xF)
    return bytes([d0, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF, *temps])


def decode_reply(data: bytes, ranges: ServoRanges, expected_servo_id: int | None = None) -> ServoReply:
    """One 8-byte reply's values, unchecked (the package checks ids and states)."""
    p = int.from_bytes(data[1:3], "big")
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    return ServoReply(
        expected_servo_id if expected_servo_id is not None else data[0] & 0xF,
        data[0] >> 4,
        uint_to_float(p, -ranges.p_max_rad, ranges.p_max_rad, 16),
        uint_to_float(v, -ranges.v_max_rad_s, ranges.v_max_rad_s, 12),
        uint_to_float(t, -ranges.t_max_nm, ranges.t_max_nm, 12),
        data[6],
        data[7],
    )


def encode_mit6_reply(servo_id: int, p_rad: float, v_rad_s: float, t_nm: float, ranges: ServoRanges) -> bytes:
    """One 6-byte MIT reply, as the mini-cheetah firmware's pack_reply builds it."""
    if not 0 <= servo_id <= 0xFF:
        raise ValueError(f"servo_id must be 0..255 (one byte), got {servo_id!r}")
    p = float_to_uint(p_rad, -ranges.p_max_rad, ranges.p_max_rad, 16)
    v = float_to_uint(v_rad_s, -ranges.v_max_rad_s, ranges.v_max_rad_s, 12)
    t = float_to_uint(t_nm, -ranges.t_max_nm, ranges.t_max_nm, 12)
    return bytes([servo_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF])


def decode_mit6_reply(data: bytes, ranges: ServoRanges, expected_servo_id: int | None = None) -> ServoReply:
    """One 6-byte reply's values, unchecked: no state, no temperatures."""
    full = decode_reply(bytes([0]) + bytes(data[1:6]) + bytes(2), ranges)
    servo_id = expected_servo_id if expected_servo_id is not None else data[0]
    return ServoReply(servo_id, STATE_UNREPORTED, full.p_rad, full.v_rad_s, full.t_nm, None, None)
