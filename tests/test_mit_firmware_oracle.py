"""The MIT codec against the firmware's own arithmetic, by a different route than the
code's: the reference C expressions (bgkatz/motorcontrol ``math_ops.c``; Damiao's example
code), compiled here with the system C compiler and called through ctypes — single
precision done by the C compiler, not by numpy. Every code of every field, and random
values over and beyond each range, for every servo model."""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest

from minihumanoid.drivers.mit_protocol import RangeArrays, decode_command_fields, encode_commands
from minihumanoid.drivers.servo_models import ServoRanges, servo_model

MODELS = ["damiao-4310", "damiao-4340", "damiao-8009", "mini-cheetah", "cubemars-ak80-6"]
FIELDS = ("p", "v", "kp", "kd", "t")

FIRMWARE_C = r"""
/* math_ops.c of the reference firmware, with the hosts' clamp before it */
int float_to_uint(float x, float x_min, float x_max, int bits) {
    float span = x_max - x_min;
    float offset = x_min;
    if (x < x_min) x = x_min;
    if (x > x_max) x = x_max;
    return (int) ((x - offset) * ((float)((1 << bits) - 1)) / span);
}
float uint_to_float(int x_int, float x_min, float x_max, int bits) {
    float span = x_max - x_min;
    float offset = x_min;
    return ((float)x_int) * span / ((float)((1 << bits) - 1)) + offset;
}
/* the mini-cheetah controller's 6-byte reply (its CAN_com pack_reply), and the host's unpack */
void pack_reply(unsigned char *msg, int id, float p, float v, float t,
                float p_max, float v_max, float t_max) {
    int p_int = float_to_uint(p, -p_max, p_max, 16);
    int v_int = float_to_uint(v, -v_max, v_max, 12);
    int t_int = float_to_uint(t, -t_max, t_max, 12);
    msg[0] = id;
    msg[1] = p_int >> 8;
    msg[2] = p_int & 0xFF;
    msg[3] = v_int >> 4;
    msg[4] = ((v_int & 0xF) << 4) + (t_int >> 8);
    msg[5] = t_int & 0xFF;
}
void unpack_reply(const unsigned char *msg, float p_max, float v_max, float t_max, int *id, float *pvt) {
    *id = msg[0];
    pvt[0] = uint_to_float((msg[1] << 8) | msg[2], -p_max, p_max, 16);
    pvt[1] = uint_to_float((msg[3] << 4) | (msg[4] >> 4), -v_max, v_max, 12);
    pvt[2] = uint_to_float(((msg[4] & 0xF) << 8) | msg[5], -t_max, t_max, 12);
}
"""


@pytest.fixture(scope="module")
def firmware(tmp_path_factory: pytest.TempPathFactory) -> ctypes.CDLL:
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler to build the firmware's arithmetic with")
    folder = tmp_path_factory.mktemp("firmware")
    source, library = folder / "math_ops.c", folder / "math_ops.so"
    source.write_text(FIRMWARE_C)
    # -ffp-contract=off: no fused multiply-add, as the firmware's Cortex-M4F code has none here
    subprocess.run(
        [compiler, "-O1", "-ffp-contract=off", "-fPIC", "-shared", "-o", str(library), str(source)],
        check=True,
    )
    lib = ctypes.CDLL(str(library))
    lib.float_to_uint.argtypes = (ctypes.c_float, ctypes.c_float, ctypes.c_float, ctypes.c_int)
    lib.float_to_uint.restype = ctypes.c_int
    lib.uint_to_float.argtypes = (ctypes.c_int, ctypes.c_float, ctypes.c_float, ctypes.c_int)
    lib.uint_to_float.restype = ctypes.c_float
    lib.pack_reply.argtypes = (ctypes.c_char_p, ctypes.c_int, *(ctypes.c_float,) * 6)
    lib.unpack_reply.argtypes = (
        ctypes.c_char_p,
        *(ctypes.c_float,) * 3,
        ctypes.POINTER(ctypes.c_int),
        ctypes.POINTER(ctypes.c_float),
    )
    return lib


# each field: (its range as a function of the servo's ranges, bits, where it sits in the
# 64-bit big-endian frame: the shift of its lowest bit)
LAYOUT = {
    "p": (lambda r: (-r.p_max_rad, r.p_max_rad), 16, 48),
    "v": (lambda r: (-r.v_max_rad_s, r.v_max_rad_s), 12, 36),
    "kp": (lambda r: (0.0, r.kp_max), 12, 24),
    "kd": (lambda r: (0.0, r.kd_max), 12, 12),
    "t": (lambda r: (-r.t_max_nm, r.t_max_nm), 12, 0),
}


def _bounds(r: ServoRanges) -> dict[str, tuple[float, float, int]]:
    return {field: (*limits(r), bits) for field, (limits, bits, _) in LAYOUT.items()}


def _code(frame: bytes, field: str) -> int:
    """A field's code read from the frame as one 64-bit big-endian word (the layout of
    DESIGN §9), not by the byte-wise unpacking the code and the other tests use."""
    _, bits, shift = LAYOUT[field]
    return (int.from_bytes(frame, "big") >> shift) & ((1 << bits) - 1)


@pytest.mark.parametrize("model", MODELS)
def test_every_field_encodes_as_the_firmware_computes_it(firmware: ctypes.CDLL, model: str) -> None:
    r = servo_model(model)
    rng = np.random.default_rng(7)
    for field in FIELDS:
        lo, hi, bits = _bounds(r)[field]
        span = hi - lo
        # every code's own value, values between codes, and beyond both ends
        grid = lo + np.arange(1 << bits) * span / ((1 << bits) - 1)
        xs = np.concatenate([grid, rng.uniform(lo - 0.1 * span, hi + 0.1 * span, 4000)])
        n = xs.size
        values = {f: np.full(n, 0.5 * (_bounds(r)[f][0] + _bounds(r)[f][1])) for f in FIELDS}
        values[field] = xs
        frames, adjusted = encode_commands(*(values[f] for f in FIELDS), RangeArrays.from_ranges([r] * n))
        got = np.array([_code(bytes(row), field) for row in frames])
        # float64 -> float (C's conversion on the call, as a host passing a double would do)
        want = np.array([firmware.float_to_uint(float(x), lo, hi, bits) for x in xs])
        moved = adjusted  # a command moved off a special frame differs by design (its torque code)
        assert np.array_equal(got[~moved], want[~moved]), (model, field, np.flatnonzero(got != want)[:5])


@pytest.mark.parametrize("model", MODELS)
def test_every_code_decodes_as_the_firmware_computes_it(firmware: ctypes.CDLL, model: str) -> None:
    """Exactly, to the float32 the firmware returns (no tolerance: the same arithmetic)."""
    r = servo_model(model)
    bounds = _bounds(r)
    codes = np.arange(1 << 16)
    frames = np.zeros((codes.size, 8), dtype=np.uint8)
    frames[:, 0], frames[:, 1] = codes >> 8, codes & 0xFF  # p: 16 bits
    c12 = codes & 0xFFF  # v, kp, kd, t: 12 bits each, every code many times over
    frames[:, 2] = c12 >> 4
    frames[:, 3] = ((c12 & 0xF) << 4) | (c12 >> 8)
    frames[:, 4] = c12 & 0xFF
    frames[:, 5] = c12 >> 4
    frames[:, 6] = ((c12 & 0xF) << 4) | (c12 >> 8)
    frames[:, 7] = c12 & 0xFF
    decoded = decode_command_fields(frames, RangeArrays.from_ranges([r] * codes.size))
    for k, field in enumerate(FIELDS):
        lo, hi, bits = bounds[field]
        field_codes = codes if bits == 16 else c12
        first = {}
        for i, code in enumerate(field_codes.tolist()):
            first.setdefault(code, i)
        rows = np.array(list(first.values()))
        want = np.array([firmware.uint_to_float(int(field_codes[i]), lo, hi, bits) for i in rows])
        np.testing.assert_array_equal(np.float32(decoded[k][rows]), want.astype(np.float32), err_msg=field)


def test_the_six_byte_reply_is_the_mini_cheetah_firmwares_pack_reply(firmware: ctypes.CDLL) -> None:
    """The emulator's and the CLI's 6-byte MIT reply against the firmware's own packing and
    the host's unpacking (C), over and beyond every range."""
    from minihumanoid.drivers.mit_protocol import (
        ServoReply,
        decode_mit6_reply,
        encode_mit6_reply,
        encode_reply,
        mit6_from_damiao,
    )

    r = servo_model("mini-cheetah")
    assert str(r.reply_layout) == "mit-6"
    rng = np.random.default_rng(11)
    maxima = (r.p_max_rad, r.v_max_rad_s, r.t_max_nm)
    for _ in range(3000):
        servo_id = int(rng.integers(0, 256))
        p, v, t = (float(rng.uniform(-1.1 * m, 1.1 * m)) for m in maxima)
        want = ctypes.create_string_buffer(6)
        firmware.pack_reply(want, servo_id, p, v, t, *maxima)
        frame = encode_mit6_reply(servo_id, p, v, t, r)
        assert frame == want.raw, (servo_id, p, v, t)
        # the emulator's route: the Damiao reply of the same values, in the 6-byte layout
        damiao = encode_reply(ServoReply(servo_id & 0xF, 1, p, v, t, 30, 30), r)
        assert mit6_from_damiao(damiao, servo_id) == frame
        got_id, pvt = ctypes.c_int(), (ctypes.c_float * 3)()
        firmware.unpack_reply(frame, *maxima, ctypes.byref(got_id), pvt)
        reply = decode_mit6_reply(frame, r, expected_servo_id=servo_id)
        assert reply.servo_id == got_id.value == servo_id
        assert [np.float32(x) for x in (reply.p_rad, reply.v_rad_s, reply.t_nm)] == list(pvt)
        assert reply.state_name == "unreported" and reply.t_mos_c is None and not reply.is_error
