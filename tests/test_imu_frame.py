"""The IMU-over-CAN frame codec: layout, round trip, every malformed case, the assembler."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from minihumanoid.drivers.imu_frame import (
    ACCELERATION_LSB_M_S2,
    ANGULAR_RATE_LSB_RAD_S,
    IMU_FRAME_COUNT,
    QUATERNION_LSB,
    STATUS_SATURATED,
    STATUS_SENSOR_ERROR,
    FrameError,
    ImuAssembler,
    ImuSample,
    decode_imu,
    encode_imu,
)
from minihumanoid.drivers.mit_protocol import FrameError as ServoFrameError

BASE = 0x60
# Rounding x, y, z (half an LSB each) turns the rotation by up to 2 sqrt(3) LSB/2 = 5.3e-5
# rad and moves x^2 + y^2 + z^2 by up to as much, which moves w = sqrt(1 - x^2 - y^2 - z^2)
# by up to sqrt(w^2 + 5.3e-5) - w or w - sqrt(w^2 - 5.3e-5): 7.3e-3 at a half turn (w = 0),
# a rotation error of twice that.
SUM_SQUARES_ERROR = 2.0 * np.sqrt(3.0) * QUATERNION_LSB / 2.0


def _angle_error_bound_rad(w: float) -> float:
    w_error = max(w - np.sqrt(max(0.0, w * w - SUM_SQUARES_ERROR)), np.sqrt(w * w + SUM_SQUARES_ERROR) - w)
    return SUM_SQUARES_ERROR + 2.0 * w_error


MAX_ANGLE_ERROR_NEAR_HALF_TURN_RAD = _angle_error_bound_rad(0.0)  # 0.0146 rad, 0.84 deg


def _sample(q=(0.0, 0.0, 0.0, 1.0), rate=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 9.81), seq=0, status=0) -> ImuSample:
    return ImuSample(np.array(q), np.array(rate), np.array(acc), sequence=seq, status=status)


def _random_unit_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_frame_layout_by_hand() -> None:
    sample = _sample(rate=(0.001, -0.002, 32.767), acc=(0.0, -0.005, 9.81), seq=7, status=STATUS_SENSOR_ERROR)
    frames = encode_imu(sample, BASE)
    assert [i for i, _ in frames] == [BASE, BASE + 1, BASE + 2]
    # identity: x = y = z = 0; 0.001 rad/s = 1 LSB, -0.002 = -2 = FFFE, 32.767 = 7FFF;
    # -0.005 m/s^2 = -1 = FFFF, 9.81 / 0.005 = 1962 = 07AA; then sequence 7, status 2
    assert frames[0][1] == bytes.fromhex("0000000000000702")
    assert frames[1][1] == bytes.fromhex("0001FFFE7FFF0702")
    assert frames[2][1] == bytes.fromhex("0000FFFF07AA0702")
    # a 90 degree turn about z: z = sin 45 deg = 0.70711 -> round(0.70711 * 32767) = 23170 = 5A82
    q = (0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4))
    assert encode_imu(_sample(q=q), BASE)[0][1][:6] == bytes.fromhex("000000005A82")


def test_round_trip_within_half_an_lsb() -> None:
    rng = np.random.default_rng(3)
    quaternions = _random_unit_quaternions(rng, 300)
    for i, q in enumerate(quaternions):
        rate = rng.uniform(-30.0, 30.0, 3)
        acc = rng.uniform(-150.0, 150.0, 3)
        sample = _sample(q=q, rate=rate, acc=acc, seq=i % 256, status=i % 2 * STATUS_SENSOR_ERROR)
        back = decode_imu(encode_imu(sample, BASE), BASE)
        assert back.sequence == i % 256 and back.status == sample.status
        np.testing.assert_allclose(back.angular_rate_rad_s, rate, atol=ANGULAR_RATE_LSB_RAD_S / 2 + 1e-12)
        np.testing.assert_allclose(back.acceleration_m_s2, acc, atol=ACCELERATION_LSB_M_S2 / 2 + 1e-12)
        # the same rotation, with w >= 0 (q and -q are one rotation)
        expected = q if q[3] >= 0 else -q
        assert back.orientation_xyzw[3] >= 0.0
        assert np.linalg.norm(back.orientation_xyzw) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(back.orientation_xyzw[:3], expected[:3], atol=QUATERNION_LSB)
        angle_error_rad = 2.0 * np.arccos(min(1.0, abs(float(back.orientation_xyzw @ expected))))
        # w = sqrt(1 - x^2 - y^2 - z^2) is ill-conditioned near half turns (w ~ 0): docs/can.md
        assert angle_error_rad <= _angle_error_bound_rad(expected[3]) * 1.01


def test_decoded_values_are_the_layouts_arithmetic_to_the_bit() -> None:
    """Each value is its int16 times its LSB, the quaternion divided by its norm: computed
    here from the frames' bytes with numpy, vectorised (not the decoder's scalar code), and
    compared exactly (a reciprocal multiplied instead of the division is off by an ulp in
    ~3 % of samples: the daemon's recordings would no longer replay bit for bit)."""
    rng = np.random.default_rng(12)
    quaternions = _random_unit_quaternions(rng, 2000)
    rates, accelerations = rng.uniform(-30, 30, size=(2000, 3)), rng.uniform(-150, 150, size=(2000, 3))
    frames, decoded = [], []
    for q, rate, acc in zip(quaternions, rates, accelerations, strict=True):
        sample_frames = encode_imu(_sample(q=q, rate=rate, acc=acc, seq=3), BASE)
        frames.append(b"".join(data[:6] for _, data in sample_frames))
        decoded.append(decode_imu(sample_frames, BASE))
    counts = np.frombuffer(b"".join(frames), dtype=">i2").astype(float).reshape(-1, 9)
    xyz = counts[:, 0:3] * QUATERNION_LSB
    squared = (xyz[:, 0] * xyz[:, 0] + xyz[:, 1] * xyz[:, 1]) + xyz[:, 2] * xyz[:, 2]
    w = np.sqrt(np.maximum(0.0, 1.0 - squared))
    norm = np.sqrt(squared + w * w)
    expected_q = np.column_stack((xyz / norm[:, None], w / norm))
    np.testing.assert_array_equal(np.array([d.orientation_xyzw for d in decoded]), expected_q)
    np.testing.assert_array_equal(np.array([d.angular_rate_rad_s for d in decoded]), counts[:, 3:6] * 1e-3)
    np.testing.assert_array_equal(np.array([d.acceleration_m_s2 for d in decoded]), counts[:, 6:9] * 5e-3)
    for sample in decoded[:3]:
        for array in (sample.orientation_xyzw, sample.angular_rate_rad_s, sample.acceleration_m_s2):
            with pytest.raises(ValueError):
                array.setflags(write=True)


def test_negative_w_is_flipped_and_the_quaternion_normalised() -> None:
    q = np.array([0.1, -0.2, 0.3, -0.9])
    back = decode_imu(encode_imu(_sample(q=2 * q), BASE), BASE)
    np.testing.assert_allclose(back.orientation_xyzw, -q / np.linalg.norm(q), atol=1e-4)


def test_values_beyond_int16_saturate_and_say_so() -> None:
    sample = _sample(rate=(40.0, -40.0, 1.0), acc=(0.0, 0.0, -200.0), status=STATUS_SENSOR_ERROR)
    frames = encode_imu(sample, BASE)
    back = decode_imu(frames, BASE)
    np.testing.assert_allclose(back.angular_rate_rad_s, [32.767, -32.768, 1.0])
    np.testing.assert_allclose(back.acceleration_m_s2, [0.0, 0.0, -163.84])
    assert back.saturated and back.sensor_error
    assert all(data[7] == STATUS_SATURATED | STATUS_SENSOR_ERROR for _, data in frames)
    assert not decode_imu(encode_imu(_sample(rate=(32.0, 0.0, 0.0)), BASE), BASE).saturated


def test_frames_in_any_order_as_a_dict_or_a_list() -> None:
    frames = encode_imu(_sample(rate=(1.0, 2.0, 3.0), seq=200), BASE)
    from_list = decode_imu(list(reversed(frames)), BASE)
    from_dict = decode_imu(dict(frames), BASE)
    np.testing.assert_array_equal(from_list.angular_rate_rad_s, from_dict.angular_rate_rad_s)
    assert from_list.sequence == 200


def _frames(**kwargs: object) -> dict[int, bytes]:
    return dict(encode_imu(_sample(**kwargs), BASE))


def _with_byte(data: bytes, index: int, value: int) -> bytes:
    out = bytearray(data)
    out[index] = value
    return bytes(out)


@pytest.mark.parametrize(
    ("corrupt", "reason"),
    [
        (lambda f: {**f, BASE + 1: f[BASE + 1][:7]}, "dlc"),
        (lambda f: {**f, BASE + 2: f[BASE + 2] + b"\x00"}, "dlc"),
        (lambda f: {**f, BASE + 3: f[BASE]}, "unknown_id"),
        (lambda f: {BASE - 1: f[BASE], BASE + 1: f[BASE + 1], BASE + 2: f[BASE + 2]}, "unknown_id"),
        (lambda f: {BASE: f[BASE], BASE + 2: f[BASE + 2]}, "missing"),
        (lambda f: {**f, BASE + 2: _with_byte(f[BASE + 2], 6, 8)}, "sequence"),
        # x = y = z = 0.7 (0x599A): x^2 + y^2 + z^2 = 1.47, no unit quaternion
        (lambda f: {**f, BASE: bytes.fromhex("599A599A599A") + f[BASE][6:]}, "quaternion"),
    ],
)
def test_malformed_samples_are_refused_with_a_reason(
    corrupt: Callable[[dict[int, bytes]], dict[int, bytes]], reason: str
) -> None:
    with pytest.raises(FrameError) as info:
        decode_imu(corrupt(_frames(seq=7)), BASE)
    assert info.value.reason == reason


def test_a_frame_given_twice_in_a_list_is_refused() -> None:
    frames = encode_imu(_sample(), BASE)
    with pytest.raises(FrameError) as info:
        decode_imu([*frames, frames[1]], BASE)
    assert info.value.reason == "duplicate"


@pytest.mark.parametrize("axis", [(1.0, 1.0, 1.0), (0.0, 0.0, 1.0), (0.3, -0.5, 0.8)])
def test_half_turns_at_the_rounding_limit_are_accepted(axis: tuple[float, float, float]) -> None:
    # w = 0: rounding can push x^2 + y^2 + z^2 a little above 1, within the tolerance
    q = np.append(np.array(axis) / np.linalg.norm(axis), 0.0)
    back = decode_imu(encode_imu(_sample(q=q), BASE), BASE)
    angle_error_rad = 2.0 * np.arccos(min(1.0, abs(float(back.orientation_xyzw @ q))))
    assert angle_error_rad <= MAX_ANGLE_ERROR_NEAR_HALF_TURN_RAD


def test_one_frame_error_type_for_both_codecs() -> None:
    assert FrameError is ServoFrameError
    assert issubclass(FrameError, ValueError)


def test_encoder_refuses_what_cannot_be_sent() -> None:
    with pytest.raises(ValueError, match="unit quaternion"):
        encode_imu(_sample(q=(0.0, 0.0, 0.0, 0.0)), BASE)
    with pytest.raises(ValueError, match="finite"):
        _sample(rate=(float("nan"), 0.0, 0.0))
    with pytest.raises(ValueError, match="0..255"):
        _sample(seq=256)
    with pytest.raises(ValueError, match="base id"):
        encode_imu(_sample(), 0x7FE)  # base + 2 would not be an 11-bit id
    assert encode_imu(_sample(), 0x7FD)[-1][0] == 0x7FF


# --- the assembler ---------------------------------------------------------------------------


def test_assembler_returns_each_sample_once_in_any_frame_order() -> None:
    assembler = ImuAssembler(BASE)
    for seq, order in enumerate([(0, 1, 2), (2, 0, 1), (1, 2, 0)]):
        frames = encode_imu(_sample(rate=(seq, 0.0, 0.0), seq=seq), BASE)
        results = [assembler.feed(*frames[i]) for i in order]
        assert results[:2] == [None, None]
        assert results[2].sequence == seq and results[2].angular_rate_rad_s[0] == pytest.approx(seq)
    assert (assembler.samples, assembler.incomplete, assembler.malformed) == (3, 0, 0)


def test_assembler_counts_an_abandoned_sample_as_incomplete() -> None:
    assembler = ImuAssembler(BASE)
    first = encode_imu(_sample(seq=1), BASE)
    second = encode_imu(_sample(seq=2), BASE)
    assert assembler.feed(*first[0]) is None
    assert assembler.feed(*first[1]) is None
    # frame 2 of sample 1 is lost; sample 2 starts: sample 1 is given up, 2 completes alone
    assert assembler.feed(*second[2]) is None
    assert assembler.feed(*second[0]) is None
    sample = assembler.feed(*second[1])
    assert sample is not None and sample.sequence == 2
    assert (assembler.samples, assembler.incomplete, assembler.malformed) == (1, 1, 0)


def test_assembler_raises_on_bad_frames_counts_them_and_carries_on() -> None:
    assembler = ImuAssembler(BASE)
    frames = encode_imu(_sample(seq=9), BASE)
    with pytest.raises(FrameError) as info:
        assembler.feed(BASE + IMU_FRAME_COUNT, frames[0][1])
    assert info.value.reason == "unknown_id"
    with pytest.raises(FrameError) as info:
        assembler.feed(BASE + 1, frames[1][1][:5])
    assert info.value.reason == "dlc"
    bad_quaternion = bytes.fromhex("599A599A599A") + frames[0][1][6:]
    assembler.feed(BASE + 1, frames[1][1])
    assembler.feed(BASE + 2, frames[2][1])
    with pytest.raises(FrameError) as info:
        assembler.feed(BASE, bad_quaternion)
    assert info.value.reason == "quaternion"
    assert assembler.malformed == 3
    # the next sample goes through
    for frame in encode_imu(_sample(seq=10), BASE):
        result = assembler.feed(*frame)
    assert result is not None and result.sequence == 10
    assert assembler.samples == 1
