"""The IMU over classic CAN: one sample in three 8-byte frames at ids base, base+1, base+2.

Each frame carries three big-endian int16 values, then the sequence counter and the
status byte (the same in all three frames of a sample, so the receiver can tell frames of
different samples apart)::

    frame 0 (base):     qx qy qz         int16, LSB 1/32767 (w = +sqrt(1 - x^2 - y^2 - z^2))
    frame 1 (base + 1): wx wy wz         int16, LSB 1e-3 rad/s, body frame
    frame 2 (base + 2): ax ay az         int16, LSB 5e-3 m/s^2, body frame specific force
    byte 6: sequence (uint8), byte 7: status (bit 0 saturated, bit 1 sensor error)

The encoder flips the sign of the whole quaternion so w >= 0 (q and -q are the same
rotation), which is what lets w travel implicitly. See ``docs/can.md``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from minihumanoid.drivers.frame_error import FrameError

__all__ = [
    "ACCELERATION_LSB_M_S2",
    "ANGULAR_RATE_LSB_RAD_S",
    "IMU_FRAME_COUNT",
    "QUATERNION_LSB",
    "QUATERNION_TOLERANCE",
    "STATUS_SATURATED",
    "STATUS_SENSOR_ERROR",
    "FrameError",
    "ImuAssembler",
    "ImuSample",
    "decode_imu",
    "encode_imu",
]

IMU_FRAME_COUNT = 3
IMU_FRAME_BYTES = 8
QUATERNION_LSB = 1.0 / 32767.0
ANGULAR_RATE_LSB_RAD_S = 1e-3  # +-32.767 rad/s
ACCELERATION_LSB_M_S2 = 5e-3  # +-163.8 m/s^2 (16.7 g)
STATUS_SATURATED = 0x01  # set by the encoder when a value was clamped to the int16 range
STATUS_SENSOR_ERROR = 0x02  # the sensor reports a fault: do not trust the sample
# x^2 + y^2 + z^2 of a unit quaternion after rounding each component by up to half an LSB
# exceeds 1 by at most 2 sqrt(3) LSB/2 ~ 5.3e-5; more means a corrupt frame.
QUATERNION_TOLERANCE = 1e-4
_MAX_ID = 0x7FF
_SCALES = (QUATERNION_LSB, ANGULAR_RATE_LSB_RAD_S, ACCELERATION_LSB_M_S2)
_SCALE_PER_VALUE = np.repeat(_SCALES, 3)  # x y z of the quaternion, rate, acceleration
_INT16_X3 = struct.Struct(">3h")
_FIELD_NAMES = ("orientation", "angular rate", "acceleration")


def _vector(name: str, value: object, size: int) -> np.ndarray:
    array = np.array(value, dtype=np.float64).reshape(-1)
    if array.shape != (size,):
        raise ValueError(f"{name} must have {size} components, got shape {np.shape(value)}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class ImuSample:
    """One IMU sample: attitude (x, y, z, w), body angular rate, body specific force."""

    orientation_xyzw: np.ndarray  # (4,)
    angular_rate_rad_s: np.ndarray  # (3,) body frame
    acceleration_m_s2: np.ndarray  # (3,) body frame specific force (gravity reads +9.81 up)
    sequence: int  # 0..255, wraps
    status: int = 0  # STATUS_* bits

    def __post_init__(self) -> None:
        object.__setattr__(self, "orientation_xyzw", _vector("orientation_xyzw", self.orientation_xyzw, 4))
        object.__setattr__(
            self, "angular_rate_rad_s", _vector("angular_rate_rad_s", self.angular_rate_rad_s, 3)
        )
        object.__setattr__(self, "acceleration_m_s2", _vector("acceleration_m_s2", self.acceleration_m_s2, 3))
        for name in ("sequence", "status"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or not 0 <= value <= 0xFF:
                raise ValueError(f"{name} must be an integer 0..255, got {value!r}")

    @classmethod
    def decoded(
        cls,
        orientation_xyzw: np.ndarray,
        angular_rate_rad_s: np.ndarray,
        acceleration_m_s2: np.ndarray,
        sequence: int,
        status: int,
    ) -> ImuSample:
        """A sample from a decoder whose values are finite and in range by construction:
        the checks of ``__init__`` (13 us, once per cycle) skipped, the arrays made read-only."""
        for array in (orientation_xyzw, angular_rate_rad_s, acceleration_m_s2):
            array.setflags(write=False)
        sample = object.__new__(cls)
        sample.__dict__.update(  # (frozen: its fields are set once, here, as __init__ would)
            orientation_xyzw=orientation_xyzw,
            angular_rate_rad_s=angular_rate_rad_s,
            acceleration_m_s2=acceleration_m_s2,
            sequence=sequence,
            status=status,
        )
        return sample

    @classmethod
    def of_values(cls, values: np.ndarray, sequence: int, status: int) -> ImuSample:
        """``decoded`` of a decoder's ten values in one array (x y z w, the rate, the
        acceleration; made read-only: the sample's arrays are views of it, so one
        ``setflags`` a cycle, not three)."""
        values.setflags(write=False)
        sample = object.__new__(cls)
        sample.__dict__.update(
            orientation_xyzw=values[0:4],
            angular_rate_rad_s=values[4:7],
            acceleration_m_s2=values[7:10],
            sequence=sequence,
            status=status,
        )
        return sample

    @property
    def saturated(self) -> bool:
        """Some value was clamped to what the frame can carry."""
        return bool(self.status & STATUS_SATURATED)

    @property
    def sensor_error(self) -> bool:
        """The sensor flagged the sample as bad."""
        return bool(self.status & STATUS_SENSOR_ERROR)


def _check_base_id(base_id: int) -> None:
    if not isinstance(base_id, int | np.integer) or not 0 <= base_id <= _MAX_ID - (IMU_FRAME_COUNT - 1):
        raise ValueError(f"IMU base id must be 0..0x{_MAX_ID - IMU_FRAME_COUNT + 1:X}, got {base_id!r}")


def encode_imu(sample: ImuSample, base_id: int) -> list[tuple[int, bytes]]:
    """The three frames of a sample, as (arbitration id, 8 bytes), in id order.

    The quaternion is normalised and flipped to w >= 0; values beyond the int16 range are
    clamped and the saturated bit set. ValueError for a zero quaternion, a non-finite
    value or a bad base id. One numpy pass over the nine carried values (a simulated IMU
    encodes a sample every control period).
    """
    _check_base_id(base_id)
    q = sample.orientation_xyzw
    norm = math.hypot(*q.tolist())
    if not norm >= 1e-6:  # (NaN too)
        raise ValueError(f"orientation_xyzw must be a unit quaternion, got {q.tolist()}")
    values = np.concatenate(
        (q[:3] * ((1.0 if q[3] >= 0.0 else -1.0) / norm), sample.angular_rate_rad_s, sample.acceleration_m_s2)
    )
    if not np.isfinite(values).all():
        raise ValueError(f"IMU sample must be finite, got {values.tolist()}")
    counts = np.rint(values / _SCALE_PER_VALUE)
    clamped = np.minimum(np.maximum(counts, -32768.0), 32767.0)
    status = sample.status | (STATUS_SATURATED if (clamped != counts).any() else 0)
    payload = clamped.astype(">i2").tobytes()
    tail = bytes((sample.sequence, status))
    return [(base_id + i, payload[6 * i : 6 * i + 6] + tail) for i in range(IMU_FRAME_COUNT)]


def _frame_dict(frames: dict[int, bytes] | Iterable[tuple[int, bytes]]) -> dict[int, bytes]:
    if isinstance(frames, dict):
        return {int(k): bytes(v) for k, v in frames.items()}
    out: dict[int, bytes] = {}
    for arbitration_id, data in frames:
        if arbitration_id in out:
            raise FrameError("duplicate", f"IMU frame 0x{arbitration_id:03X} given twice")
        out[int(arbitration_id)] = bytes(data)
    return out


def _check_frame(arbitration_id: int, data: bytes, base_id: int) -> int:
    """The frame's index 0..2; FrameError "unknown_id" / "dlc"."""
    index = arbitration_id - base_id
    if not 0 <= index < IMU_FRAME_COUNT:
        raise FrameError(
            "unknown_id",
            f"id 0x{arbitration_id:03X} is not an IMU frame (0x{base_id:03X}..0x{base_id + 2:03X})",
        )
    if len(data) != IMU_FRAME_BYTES:
        raise FrameError("dlc", f"IMU frame 0x{arbitration_id:03X} has {len(data)} bytes, expected 8")
    return index


def decode_imu(frames: dict[int, bytes] | Iterable[tuple[int, bytes]], base_id: int) -> ImuSample:
    """One sample from its three frames (a dict id -> data, or (id, data) pairs).

    FrameError reasons: ``"unknown_id"``, ``"dlc"``, ``"missing"`` (not all three),
    ``"duplicate"`` (an id twice in a list), ``"sequence"`` (the frames' counters differ),
    ``"quaternion"`` (x^2 + y^2 + z^2 > 1 + QUATERNION_TOLERANCE). The status bits of the
    three frames are or-ed. The quaternion comes back normalised.
    """
    _check_base_id(base_id)
    by_id = _frame_dict(frames)
    by_index: dict[int, bytes] = {}
    for arbitration_id, data in by_id.items():
        by_index[_check_frame(arbitration_id, data, base_id)] = data
    missing = [f"0x{base_id + i:03X}" for i in range(IMU_FRAME_COUNT) if i not in by_index]
    if missing:
        raise FrameError("missing", f"IMU sample lacks frame(s) {', '.join(missing)}")
    sequences = {data[6] for data in by_index.values()}
    if len(sequences) != 1:
        raise FrameError("sequence", f"IMU frames carry different sequence counters {sorted(sequences)}")
    return _decode_checked(by_index)


def _decode_checked(by_index: dict[int, bytes]) -> ImuSample:
    """The sample of three frames already checked (index -> 8 bytes, one sequence);
    FrameError ``"quaternion"``. Scalar maths: numpy's per-call cost dominates 9 numbers,
    and the sample's three arrays are views of one (one numpy call, not three)."""
    first, second, third = by_index[0], by_index[1], by_index[2]
    qx, qy, qz = _INT16_X3.unpack_from(first)
    x, y, z = qx * QUATERNION_LSB, qy * QUATERNION_LSB, qz * QUATERNION_LSB
    squared = x * x + y * y + z * z
    if squared > 1.0 + QUATERNION_TOLERANCE:
        raise FrameError("quaternion", f"IMU quaternion x^2 + y^2 + z^2 = {squared:.6f} > 1")
    w = math.sqrt(max(0.0, 1.0 - squared))
    norm = math.sqrt(squared + w * w)  # (divided by, as before: a reciprocal is not bit-exact)
    wx, wy, wz = _INT16_X3.unpack_from(second)
    ax, ay, az = _INT16_X3.unpack_from(third)
    rate, acceleration = ANGULAR_RATE_LSB_RAD_S, ACCELERATION_LSB_M_S2
    values = np.array(
        (x / norm, y / norm, z / norm, w / norm,
         wx * rate, wy * rate, wz * rate, ax * acceleration, ay * acceleration, az * acceleration)
    )  # fmt: skip
    return ImuSample.of_values(values, first[6], first[7] | second[7] | third[7])


class ImuAssembler:
    """Collects IMU frames as they arrive and returns each complete sample once.

    A sample is complete when the three frames of one sequence counter have arrived (in
    any order). A frame with a new counter abandons an unfinished sample (counted in
    ``incomplete``). A bad frame raises FrameError so the caller can count it by reason;
    it is also counted in ``malformed`` and, for a quaternion out of range, drops the sample.
    """

    def __init__(self, base_id: int) -> None:
        _check_base_id(base_id)
        self.base_id = base_id
        self.samples = 0
        self.malformed = 0
        self.incomplete = 0
        self._sequence: int | None = None
        self._pending: dict[int, bytes] = {}

    def feed(self, arbitration_id: int, data: bytes) -> ImuSample | None:
        """Take one frame; the sample if it completed one, else None."""
        data = bytes(data)
        index = arbitration_id - self.base_id
        if not (0 <= index < IMU_FRAME_COUNT and len(data) == IMU_FRAME_BYTES):  # (inline: once a frame)
            self.malformed += 1
            _check_frame(arbitration_id, data, self.base_id)  # raises, with the reason
        sequence = data[6]
        if self._sequence is not None and sequence != self._sequence:
            self.incomplete += 1
            self._pending = {}
        self._sequence = sequence
        self._pending[index] = data
        if len(self._pending) < IMU_FRAME_COUNT:
            return None
        frames = self._pending
        self._pending = {}
        self._sequence = None
        try:
            sample = _decode_checked(frames)
        except FrameError:
            self.malformed += 1
            raise
        self.samples += 1
        return sample
