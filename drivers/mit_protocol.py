"""The MIT-mode servo protocol: command and reply frames, special frames, float <-> uint.

Command (host -> servo, 11-bit arbitration id = servo id, 8 bytes, MSB first)::

    p[15:8] p[7:0] v[11:4] v[3:0]|kp[11:8] kp[7:0] kd[11:4] kd[3:0]|t[11:8] t[7:0]

Reply (servo -> host, Damiao layout, arbitration id = the servo's master id, 8 bytes)::

    state<<4|id[3:0]  p[15:8] p[7:0] v[11:4] v[3:0]|t[11:8] t[7:0] T_mos T_rotor

Reply of the original mini-cheetah firmware and the servos that copy it (``ReplyLayout.MIT_6``,
6 bytes; no state, no temperatures)::

    id[7:0]  p[15:8] p[7:0] v[11:4] v[3:0]|t[11:8] t[7:0]

Every number goes through the reference firmware's float <-> uint maths in single
precision, operation by operation, so what the host sends is exactly what the servo
decodes (and a float64 shortcut would be one code off on some values). The layouts, the
special frames, the state codes and the arithmetic are documented in ``docs/can.md``.

The vectorised functions (``encode_commands``, ``encode_replies``, ``decode_reply_fields``,
``decode_command_fields``) are the per-cycle path: one numpy pass over all servos (of a bus,
or of every bus at once: ``RobotDriver``), no Python loop per servo. The scalar ones
(``encode_command``, ``decode_reply``, ...: the CLI's and the servo tool's) are that codec
on one servo, with one frame's checks: one implementation of the maths. The reference the
tests hold it to, written independently one value at a time, is ``tests/mit_reference.py``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from minihumanoid.drivers.frame_error import FrameError
from minihumanoid.drivers.servo_models import ReplyLayout, ServoRanges

__all__ = [
    "CLEAR_ERROR",
    "DISABLE",
    "ENABLE",
    "ERROR_STATES",
    "FRAME_BYTES",
    "SET_ZERO",
    "SPECIAL_FRAMES",
    "STATE_NAMES",
    "FrameError",
    "RangeArrays",
    "ServoCommand",
    "ServoReply",
    "decode_command",
    "decode_command_fields",
    "decode_reply",
    "decode_reply_fields",
    "decode_mit6_reply",
    "encode_mit6_reply",
    "mit6_from_damiao",
    "read_reply",
    "reply_bytes",
    "encode_command",
    "encode_command_rows",
    "encode_commands",
    "encode_replies",
    "encode_reply",
    "float_to_uint",
    "special_frame_mask",
    "special_frame_name",
    "uint_to_float",
]

FRAME_BYTES = 8

ENABLE: bytes = bytes.fromhex("FFFFFFFFFFFFFFFC")
DISABLE: bytes = bytes.fromhex("FFFFFFFFFFFFFFFD")
SET_ZERO: bytes = bytes.fromhex("FFFFFFFFFFFFFFFE")
CLEAR_ERROR: bytes = bytes.fromhex(
    "FFFFFFFFFFFFFFFB"
)  # Damiao only; harmless elsewhere, and refused as a command
SPECIAL_FRAMES: dict[bytes, str] = {
    ENABLE: "enable",
    DISABLE: "disable",
    SET_ZERO: "set_zero",
    CLEAR_ERROR: "clear_error",
}

# Damiao reply state codes (D0 high nibble), as the vendor documents them and every
# Damiao driver we checked enumerates them (DMError / DM_STATUS_* / STATUS_NAMES tables).
# 5 and 6 are listed by the Arduino DAMIAO_Control library (sensor / parameter read
# error); they are faults too, so a servo reporting them is a fault, not a malformed frame.
STATE_NAMES: dict[int, str] = {
    0x0: "disabled",
    0x1: "enabled",
    0x5: "sensor_error",
    0x6: "parameter_error",
    0x8: "over_voltage",
    0x9: "under_voltage",
    0xA: "over_current",
    0xB: "mos_over_temperature",
    0xC: "rotor_over_temperature",
    0xD: "communication_lost",
    0xE: "overload",
}
ERROR_STATES: frozenset[int] = frozenset(code for code in STATE_NAMES if code not in (0x0, 0x1))
STATE_UNREPORTED = -1  # a 6-byte MIT reply says nothing of the servo's state
MIT6_REPLY_BYTES = 6

# Command fields in frame order (p, v, kp, kd, t): bit widths and where each sits in the
# frame read as one big-endian 64-bit word.
_CMD_BITS = (16, 12, 12, 12, 12)
_CMD_SHIFTS = np.array([48, 36, 24, 12, 0], dtype=np.uint64)[:, None]
_CMD_MASKS = np.array([0xFFFF, 0xFFF, 0xFFF, 0xFFF, 0xFFF], dtype=np.uint64)[:, None]
_CMD_NAMES = ("p_rad", "v_rad_s", "kp", "kd", "t_ff_nm")
# Reply fields (D0, p, v, t, T_mos, T_rotor) in the 64-bit word.
_REPLY_SHIFTS = np.array([56, 40, 28, 16, 8, 0], dtype=np.uint64)[:, None]
_REPLY_MASKS = np.array([0xFF, 0xFFFF, 0xFFF, 0xFFF, 0xFF, 0xFF], dtype=np.uint64)[:, None]
_REPLY_BITS = (16, 12, 12)  # p, v, t
_SPECIAL_WORDS = np.array([int.from_bytes(f, "big") for f in SPECIAL_FRAMES], dtype=np.uint64)
_ALL_ONES_BUT_TORQUE = (1 << 52) - 1  # word >> 12 of every special frame


def _special_torque_moves() -> np.ndarray:
    """Per torque code, the code the encoder sends instead (identity unless special).

    Every special frame is p = 0xFFFF, v = kp = kd = 0xFFF with a torque code in
    0xFFB..0xFFE; such a command is moved to the nearest torque code whose frame is not
    special (its neighbours may be special too), a tie going to the code nearer zero torque.
    """
    words = [int(w) for w in _SPECIAL_WORDS]
    if any(w >> 12 != _ALL_ONES_BUT_TORQUE for w in words):
        raise AssertionError("a special frame outside the all-ones-but-torque pattern")  # pragma: no mutate
    special_t = {w & 0xFFF for w in words}
    # pragma: no mutate start (the bounds of a search that ends at distance 2: equivalent)
    moves = np.arange(1 << 12, dtype=np.uint64)
    for t in special_t:
        for distance in range(1, 1 << 12):
            # the lower code first: nearer zero torque, as all special codes are near +T_MAX
            options = [c for c in (t - distance, t + distance) if 0 <= c <= 0xFFF and c not in special_t]
            # pragma: no mutate end
            if options:
                moves[t] = options[0]
                break
    return moves


_TORQUE_MOVES = _special_torque_moves()
_TORQUE_MOVES.setflags(write=False)
TORQUE_MOVES = _TORQUE_MOVES  # the table, for the compiled encoder (drivers/servo_pass.c)
_FIRST_SPECIAL_WORD = _SPECIAL_WORDS.min()


def _check_bits(bits: int) -> None:
    if not isinstance(bits, int) or not 1 <= bits <= 24:
        raise ValueError(f"bits must be an integer in 1..24, got {bits!r}")


def _check_span(x_min: float, x_max: float) -> None:
    if not (math.isfinite(x_min) and math.isfinite(x_max) and x_min < x_max):
        raise ValueError(f"need finite x_min < x_max, got [{x_min!r}, {x_max!r}]")


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """``x`` quantised as the firmware does it: clamp, then single-precision maths.

    Same operations, in the same order, as the reference firmware's
    ``(int)((x - offset) * ((float)((1 << bits) - 1)) / span)`` (bgkatz/motorcontrol
    Core/Src/math_ops.c, also Damiao's example code), after clamping to [x_min, x_max] as
    the hosts do: truncation toward zero, every intermediate a float32. NaN/inf refused.
    The vectorised codec's quantiser on one value (one implementation of the maths).
    """
    _check_bits(bits)
    _check_span(x_min, x_max)
    if not math.isfinite(x):
        raise ValueError(f"value must be finite, got {x!r}")
    table = _QuantisationTable(np.array([[float(x_min)]]), np.array([[float(x_max)]]), (bits,))
    return int(table.quantise(np.array([[float(x)]]))[0, 0])


def uint_to_float(u: int, x_min: float, x_max: float, bits: int) -> float:
    """The value a code stands for, as the firmware computes it (float32):
    ``((float)u) * span / ((float)((1 << bits) - 1)) + offset`` (math_ops.c); the
    vectorised codec's dequantiser on one code."""
    _check_bits(bits)
    _check_span(x_min, x_max)
    if not 0 <= u < (1 << bits):
        raise ValueError(f"code {u!r} is outside 0..{(1 << bits) - 1}")
    table = _QuantisationTable(np.array([[float(x_min)]]), np.array([[float(x_max)]]), (bits,))
    return float(table.dequantise(np.array([[u]], dtype=np.uint64))[0, 0])


@dataclass(frozen=True)
class ServoCommand:
    """One MIT-mode command: servo torque = kp (p - theta) + kd (v - omega) + t_ff."""

    p_rad: float
    v_rad_s: float
    kp: float  # Nm/rad
    kd: float  # Nm s/rad
    t_ff_nm: float


@dataclass(frozen=True)
class ServoReply:
    """One decoded reply. ``servo_id`` is the id nibble of D0, or the full id the caller
    expected when it was given (and matched)."""

    servo_id: int
    state: int
    p_rad: float
    v_rad_s: float
    t_nm: float
    t_mos_c: int | None  # None: a 6-byte MIT reply (no temperatures)
    t_rotor_c: int | None

    @property
    def state_name(self) -> str:
        """The vendor's name of the state code (``"enabled"``, ``"over_current"``, ...);
        ``"unreported"`` for a 6-byte MIT reply."""
        if self.state == STATE_UNREPORTED:
            return "unreported"
        return STATE_NAMES.get(self.state, f"unknown_0x{self.state:X}")

    @property
    def is_error(self) -> bool:
        """True when the servo reports a fault (any code but disabled / enabled)."""
        return self.state in ERROR_STATES


def _as_ranges_array(name: str, values: object) -> np.ndarray:
    array = np.array(values, dtype=np.float64, ndmin=1)
    if array.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {array.shape}")
    bad = ~(np.isfinite(array) & (array > 0.0))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}[{i}] must be finite and > 0, got {float(array[i])!r}")
    array.setflags(write=False)
    return array


class RangeArrays:
    """The ranges of the n servos of one bus as (n,) float64 arrays, plus the float32
    bounds and spans the vectorised codec uses (computed once, not per cycle)."""

    def __init__(
        self,
        p_max_rad: object,
        v_max_rad_s: object,
        t_max_nm: object,
        kp_max: object,
        kd_max: object,
    ) -> None:
        self.p_max_rad = _as_ranges_array("p_max_rad", p_max_rad)
        self.v_max_rad_s = _as_ranges_array("v_max_rad_s", v_max_rad_s)
        self.t_max_nm = _as_ranges_array("t_max_nm", t_max_nm)
        self.kp_max = _as_ranges_array("kp_max", kp_max)
        self.kd_max = _as_ranges_array("kd_max", kd_max)
        n = self.p_max_rad.shape[0]
        for name in ("v_max_rad_s", "t_max_nm", "kp_max", "kd_max"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} servos, p_max_rad has {n}")
        zeros = np.zeros(n)
        cmd_hi = np.stack([self.p_max_rad, self.v_max_rad_s, self.kp_max, self.kd_max, self.t_max_nm])
        cmd_lo = np.stack([-self.p_max_rad, -self.v_max_rad_s, zeros, zeros, -self.t_max_nm])
        self._cmd = _QuantisationTable(cmd_lo, cmd_hi, _CMD_BITS)
        reply_hi = np.stack([self.p_max_rad, self.v_max_rad_s, self.t_max_nm])
        self._reply = _QuantisationTable(-reply_hi, reply_hi, _REPLY_BITS)

    @classmethod
    def from_ranges(cls, ranges: Sequence[ServoRanges]) -> RangeArrays:
        """One entry per servo, in bus order."""
        return cls(
            [r.p_max_rad for r in ranges],
            [r.v_max_rad_s for r in ranges],
            [r.t_max_nm for r in ranges],
            [r.kp_max for r in ranges],
            [r.kd_max for r in ranges],
        )

    @property
    def n(self) -> int:
        """Number of servos."""
        return self.p_max_rad.shape[0]

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> ServoRanges:
        return ServoRanges(
            float(self.p_max_rad[i]),
            float(self.v_max_rad_s[i]),
            float(self.t_max_nm[i]),
            float(self.kp_max[i]),
            float(self.kd_max[i]),
        )


@functools.lru_cache(maxsize=64)
def _one(ranges: ServoRanges) -> RangeArrays:
    """The vectorised codec's ranges of one servo (the scalar conveniences' path)."""
    return RangeArrays.from_ranges([ranges])


class _QuantisationTable:
    """Bounds of k fields x n servos, in float64 (for clamping) and float32 (the maths)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, bits: Sequence[int]) -> None:
        self.lo64 = lo
        self.hi64 = hi
        self.lo32 = lo.astype(np.float32)
        self.span32 = hi.astype(np.float32) - self.lo32
        self.steps32 = np.array([(1 << b) - 1 for b in bits], dtype=np.float32)[:, None]

    def quantise(self, values: np.ndarray) -> np.ndarray:
        """(k, n) finite float64 -> (k, n) uint64 codes, float_to_uint row by row."""
        x32 = np.clip(values, self.lo64, self.hi64).astype(np.float32)
        return (((x32 - self.lo32) * self.steps32) / self.span32).astype(np.uint64)

    def dequantise(self, codes: np.ndarray) -> np.ndarray:
        """(k, n) codes -> (k, n) float64 holding the float32 values uint_to_float gives."""
        scaled = (codes.astype(np.float32) * self.span32) / self.steps32 + self.lo32
        return scaled.astype(np.float64)  # pragma: no mutate (astype(None) is float64 too)


def _finite_stack(names: Sequence[str], values: Sequence[object], n: int) -> np.ndarray:
    """(k, n) float64 of the inputs (each (n,) or a scalar); ValueError naming the first
    non-finite entry, so NaN never reaches a servo."""
    stack = np.empty((len(names), n))
    for row, (name, value) in enumerate(zip(names, values, strict=True)):  # pragma: no mutate (strict)
        try:
            stack[row] = value
        except (ValueError, TypeError) as exc:
            shape = np.shape(value)
            raise ValueError(f"{name} must be a number or an array of {n}, got shape {shape}") from exc
    if not np.isfinite(stack).all():
        row, col = (int(i) for i in np.argwhere(~np.isfinite(stack))[0])
        raise ValueError(f"{names[row]}[{col}] is not finite: {float(stack[row, col])!r}")
    return stack


def _frames_from_words(words: np.ndarray) -> np.ndarray:
    return words.astype(">u8").view(np.uint8).reshape(-1, FRAME_BYTES)  # pragma: no mutate (-2 == -1)


def _words_from_frames(raw: np.ndarray) -> np.ndarray:
    frames = np.ascontiguousarray(raw, dtype=np.uint8)  # pragma: no mutate (callers pass uint8)
    frames = frames.reshape(-1, FRAME_BYTES)  # pragma: no mutate (reshape(-2, 8) is reshape(-1, 8))
    return frames.view(">u8")[:, 0].astype(np.uint64)


def encode_commands(
    p_rad: object,
    v_rad_s: object,
    kp: object,
    kd: object,
    t_ff_nm: object,
    ranges: RangeArrays,
) -> tuple[np.ndarray, np.ndarray]:
    """Commands of n servos (a bus's, or the whole robot's) in one pass.

    Each input is an (n,) array (or a scalar for all); values are clamped to the servo's
    range, then quantised in float32 as the firmware does. Returns the frames, uint8
    (n, 8), and ``adjusted``, bool (n,): True where the encoding was a special frame and
    its torque code was moved to the nearest one that is not (see ``docs/can.md``).
    ValueError naming the input and index if any value is not finite.
    """
    return encode_command_rows(_finite_stack(_CMD_NAMES, (p_rad, v_rad_s, kp, kd, t_ff_nm), ranges.n), ranges)


def encode_command_rows(values: np.ndarray, ranges: RangeArrays) -> tuple[np.ndarray, np.ndarray]:
    """``encode_commands`` of a (5, n) float64 stack (rows p, v, kp, kd, t_ff) the caller
    has already checked finite: the whole robot's commands in one pass."""
    codes = ranges._cmd.quantise(values)
    words = np.bitwise_or.reduce(codes << _CMD_SHIFTS, axis=0)  # pragma: no mutate (the default axis)
    if words.size and words.max() >= _FIRST_SPECIAL_WORD:  # rare: only near-maximum commands
        torque = words & np.uint64(0xFFF)
        moved = _TORQUE_MOVES[torque]
        adjusted = ((words >> np.uint64(12)) == np.uint64(_ALL_ONES_BUT_TORQUE)) & (moved != torque)
        words = np.where(adjusted, words ^ torque ^ moved, words)
    else:
        adjusted = np.zeros(ranges.n, dtype=bool)
    return _frames_from_words(words), adjusted


def encode_command(cmd: ServoCommand, ranges: ServoRanges) -> tuple[bytes, bool]:
    """One command frame and whether its torque was moved off a special frame
    (``encode_commands`` on one servo). ValueError naming a value that is not finite."""
    values = (cmd.p_rad, cmd.v_rad_s, cmd.kp, cmd.kd, cmd.t_ff_nm)
    for name, value in zip(_CMD_NAMES, values, strict=True):
        if not math.isfinite(value):
            raise ValueError(f"{name} is not finite: {value!r}")
    frames, adjusted = encode_command_rows(np.array(values, dtype=np.float64)[:, None], _one(ranges))
    return bytes(frames[0]), bool(adjusted[0])


def special_frame_name(data: bytes) -> str | None:
    """``"enable"``, ``"disable"``, ``"set_zero"``, ``"clear_error"``, or None."""
    return SPECIAL_FRAMES.get(bytes(data))


def special_frame_mask(raw: np.ndarray) -> np.ndarray:
    """(n, 8) uint8 frames -> bool (n,): which rows are special frames."""
    return (_words_from_frames(raw)[:, None] == _SPECIAL_WORDS).any(axis=1)  # 4 words: no np.isin


def _check_dlc(data: bytes, what: str) -> None:
    if len(data) != FRAME_BYTES:
        raise FrameError("dlc", f"{what} has {len(data)} bytes, an MIT-mode frame has {FRAME_BYTES}")


def decode_command(data: bytes, ranges: ServoRanges) -> ServoCommand:
    """What a servo with these ranges makes of a command frame (firmware maths:
    ``decode_command_fields`` on one frame).

    FrameError ``"dlc"`` unless 8 bytes, ``"special"`` for a special frame.
    """
    data = bytes(data)
    _check_dlc(data, "command")
    name = special_frame_name(data)
    if name is not None:
        raise FrameError("special", f"{data.hex().upper()} is the {name} special frame, not a command")
    p, v, kp, kd, t = decode_command_fields(np.frombuffer(data, dtype=np.uint8)[None, :], _one(ranges))
    return ServoCommand(
        p_rad=float(p[0]), v_rad_s=float(v[0]), kp=float(kp[0]), kd=float(kd[0]), t_ff_nm=float(t[0])
    )


def decode_command_fields(
    raw: np.ndarray, ranges: RangeArrays
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised ``decode_command`` without validation (the servo emulator's path):
    (n, 8) uint8 -> p_rad, v_rad_s, kp, kd, t_ff_nm, each (n,) float64. Check
    ``special_frame_mask`` first: a special frame decodes to numbers like any other."""
    words = _words_from_frames(raw)
    codes = (words[None, :] >> _CMD_SHIFTS) & _CMD_MASKS
    p, v, kp, kd, t = ranges._cmd.dequantise(codes)
    return p, v, kp, kd, t


def encode_replies(
    servo_id_nibble: object,
    state: object,
    p_rad: object,
    v_rad_s: object,
    t_nm: object,
    t_mos_c: object,
    t_rotor_c: object,
    ranges: RangeArrays,
) -> np.ndarray:
    """Replies of n servos (the emulator's path), (n, 8) uint8, Damiao layout.

    ``servo_id_nibble`` is masked to its low 4 bits (what the servo puts in D0); state codes
    must fit in 4 bits (unknown codes are allowed, to emulate faulty servos); p, v, t are
    clamped and quantised like the firmware's pack_reply; temperatures are rounded and
    clamped to 0..255 degC. ValueError on non-finite values or a state outside 0..15.
    """
    n = ranges.n
    ints = _finite_stack(
        ("servo_id_nibble", "state", "t_mos_c", "t_rotor_c"), (servo_id_nibble, state, t_mos_c, t_rotor_c), n
    )
    if ((ints[1] < 0) | (ints[1] > 0xF) | (ints[1] != np.rint(ints[1]))).any():
        i = int(np.flatnonzero((ints[1] < 0) | (ints[1] > 0xF) | (ints[1] != np.rint(ints[1])))[0])
        raise ValueError(f"state[{i}] must be an integer code 0..15, got {float(ints[1][i])!r}")
    ids = ints[0].astype(np.int64).astype(np.uint64) & np.uint64(0xF)
    codes = ranges._reply.quantise(_finite_stack(("p_rad", "v_rad_s", "t_nm"), (p_rad, v_rad_s, t_nm), n))
    temps = np.clip(np.rint(ints[2:]), 0, 255).astype(np.uint64)
    d0 = (ints[1].astype(np.uint64) << np.uint64(4)) | ids
    fields = np.concatenate([d0[None, :], codes, temps])
    words = np.bitwise_or.reduce(fields << _REPLY_SHIFTS, axis=0)  # pragma: no mutate (the default axis)
    return _frames_from_words(words)


def encode_reply(reply: ServoReply, ranges: ServoRanges) -> bytes:
    """One reply frame (``encode_replies`` on one servo)."""
    if not 0 <= reply.state <= 0xF:
        raise ValueError(f"state must be a code 0..15, got {reply.state!r}")
    frames = encode_replies(
        reply.servo_id,
        reply.state,
        reply.p_rad,
        reply.v_rad_s,
        reply.t_nm,
        reply.t_mos_c,
        reply.t_rotor_c,
        _one(ranges),
    )
    return bytes(frames[0])


def decode_reply_fields(
    raw: np.ndarray, ranges: RangeArrays
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised reply decode over (n, 8) uint8 rows, no validation (the per-cycle path;
    the caller checks ids and states against what it expects, in numpy too).

    Returns id_nibble, state (int64), p_rad, v_rad_s, t_nm (float64 holding the firmware's
    float32 values), t_mos_c, t_rotor_c (int64), each (n,).
    """
    words = _words_from_frames(raw)
    fields = (words[None, :] >> _REPLY_SHIFTS) & _REPLY_MASKS
    p, v, t = ranges._reply.dequantise(fields[1:4])
    d0 = fields[0].astype(np.int64)
    temps = fields[4:6].astype(np.int64)
    return d0 & 0xF, d0 >> 4, p, v, t, temps[0], temps[1]


def decode_reply(data: bytes, ranges: ServoRanges, expected_servo_id: int | None = None) -> ServoReply:
    """One reply frame, validated (``decode_reply_fields`` on one frame).

    FrameError ``"dlc"`` unless 8 bytes, ``"id_mismatch"`` when the id nibble is not
    ``expected_servo_id & 0xF``, ``"state"`` for a state code not in the vendor's table.
    """
    data = bytes(data)
    _check_dlc(data, "reply")
    id_nibble, state = data[0] & 0xF, data[0] >> 4
    if expected_servo_id is not None and id_nibble != expected_servo_id & 0xF:
        raise FrameError(
            "id_mismatch",
            f"reply carries servo id nibble 0x{id_nibble:X}, expected servo {expected_servo_id} "
            f"(nibble 0x{expected_servo_id & 0xF:X})",
        )
    if state not in STATE_NAMES:
        raise FrameError("state", f"reply state code 0x{state:X} is not a known servo state")
    _, _, p, v, t, _, _ = decode_reply_fields(np.frombuffer(data, dtype=np.uint8)[None, :], _one(ranges))
    return ServoReply(
        servo_id=id_nibble if expected_servo_id is None else expected_servo_id,
        state=state,
        p_rad=float(p[0]),
        v_rad_s=float(v[0]),
        t_nm=float(t[0]),
        t_mos_c=data[6],
        t_rotor_c=data[7],
    )


def reply_bytes(ranges: ServoRanges) -> int:
    """The length of a reply of this model's layout."""
    return MIT6_REPLY_BYTES if ranges.reply_layout == ReplyLayout.MIT_6 else FRAME_BYTES


def mit6_from_damiao(frame: bytes, servo_id: int) -> bytes:
    """The 6-byte MIT reply of the same values as a Damiao reply (``encode_replies``): the
    full id in byte 0, bytes 1-5 as they are (the two layouts pack p, v and t identically),
    no state, no temperatures (the emulator speaks either layout this way)."""
    return bytes([servo_id & 0xFF]) + bytes(frame[1:MIT6_REPLY_BYTES])


def encode_mit6_reply(servo_id: int, p_rad: float, v_rad_s: float, t_nm: float, ranges: ServoRanges) -> bytes:
    """One 6-byte MIT reply, as the mini-cheetah firmware's pack_reply builds it (the
    Damiao layout's p, v and t: ``mit6_from_damiao`` of ``encode_replies``)."""
    if not 0 <= servo_id <= 0xFF:
        raise ValueError(f"servo_id must be 0..255 (one byte), got {servo_id!r}")
    frames = encode_replies(servo_id, 0, p_rad, v_rad_s, t_nm, 0, 0, _one(ranges))
    return mit6_from_damiao(bytes(frames[0]), servo_id)


def decode_mit6_reply(data: bytes, ranges: ServoRanges, expected_servo_id: int | None = None) -> ServoReply:
    """One 6-byte MIT reply, validated: FrameError ``"dlc"`` unless 6 bytes,
    ``"id_mismatch"`` when byte 0 is not ``expected_servo_id`` (its low 8 bits). The state is
    ``STATE_UNREPORTED`` and the temperatures None: the layout carries neither. Bytes 1-5
    are the Damiao layout's, decoded by ``decode_reply_fields``."""
    data = bytes(data)
    if len(data) != MIT6_REPLY_BYTES:
        raise FrameError("dlc", f"6-byte MIT reply must be 6 bytes, got {len(data)}")
    if expected_servo_id is not None and data[0] != expected_servo_id & 0xFF:
        raise FrameError(
            "id_mismatch", f"reply carries servo id 0x{data[0]:02X}, expected servo 0x{expected_servo_id:X}"
        )
    frame = np.zeros((1, FRAME_BYTES), dtype=np.uint8)
    frame[0, 1:MIT6_REPLY_BYTES] = np.frombuffer(data, dtype=np.uint8)[1:]
    _, _, p, v, t, _, _ = decode_reply_fields(frame, _one(ranges))
    return ServoReply(
        servo_id=data[0] if expected_servo_id is None else expected_servo_id,
        state=STATE_UNREPORTED,
        p_rad=float(p[0]),
        v_rad_s=float(v[0]),
        t_nm=float(t[0]),
        t_mos_c=None,
        t_rotor_c=None,
    )


def read_reply(data: bytes, ranges: ServoRanges, expected_servo_id: int | None = None) -> ServoReply:
    """A reply in the layout of its servo model (``ranges.reply_layout``)."""
    if ranges.reply_layout == ReplyLayout.MIT_6:
        return decode_mit6_reply(data, ranges, expected_servo_id)
    return decode_reply(data, ranges, expected_servo_id)
