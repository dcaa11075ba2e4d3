"""The compiled per-cycle pass of the CAN drivers (``servo_pass.c``), over numpy's buffers,
and their compiled frame loops (``can_io.c``, ``BusLoops``).

Between python-can's receive and send, a cycle's work per servo — decoding and checking
the replies, the accounting, the joint state, the encoding of the commands — was ~60 small
numpy calls (~300 us a cycle on a slow machine, DESIGN §10); here it is one C call each,
through a ctypes struct of pointers into the same arrays, built once. ``library()`` is
None without a working C compiler (a ``CanPassFallbackWarning`` says so once); the numpy
path in ``servo_bus``/``robot_driver`` then runs, the same maths — and it is the reference
the tests hold this pass against, frame by frame and cycle by cycle.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import warnings
from importlib import resources
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from minihumanoid import native
from minihumanoid.drivers.imu_frame import ImuSample

if TYPE_CHECKING:
    from minihumanoid.drivers.mit_protocol import RangeArrays
    from minihumanoid.drivers.servo_bus import BusPolicy, ServoArrays, ServoBus

log = logging.getLogger("minihumanoid.can")
REJECT_REASONS = ("id_mismatch", "state", "range")  # mh_servo_decode's codes 1, 2, 3


class CanPassFallbackWarning(UserWarning):
    """No C compiler: the CAN drivers' per-cycle pass runs in numpy (slower, same result)."""


_P = ctypes.c_void_p


class _ServoBlock(ctypes.Structure):
    _fields_ = [  # noqa: RUF012 (ctypes' own declaration)
        ("n", ctypes.c_int64),
        *((name, _P) for name in ("id_nibble", "p_low", "p_high", "known_state", "error_state")),
        *((name, _P) for name in ("reply_lo", "reply_span", "reply_steps", "raw")),
        *((name, _P) for name in ("awaiting", "fresh", "late_taken", "expect_enabled", "faulted")),
        *((name, _P) for name in ("silent", "ever_replied")),
        *((name, _P) for name in ("position_rad", "velocity_rad_s", "torque_nm", "temperature_c")),
        *((name, _P) for name in ("state", "unanswered", "missing", "unanswered_since_s")),
        ("rejected", _P),
        ("new_fault", _P),
        *((name, _P) for name in ("alone", "bus_of", "heard", "late_pending")),
    ]


class _Commands(ctypes.Structure):
    _fields_ = [  # noqa: RUF012
        ("n", ctypes.c_int64),
        *(
            (name, _P)
            for name in ("joint_rows", "lower_rad", "upper_rad", "order", "row_frame", "row_offset")
        ),
        *((name, _P) for name in ("lo64", "hi64", "lo32", "span32", "steps32", "torque_moves", "rows")),
        *((name, _P) for name in ("frames", "adjusted")),
        *((name, ctypes.c_int64) for name in ("not_finite", "n_adjusted", "n_clamped", "first_clamped")),
    ]


class _CommandRows(ctypes.Structure):
    _fields_ = [  # noqa: RUF012
        ("n", ctypes.c_int64),
        *((name, _P) for name in ("q_cmd", "last_q", "kp_base", "kd_base", "rows")),
        *((name, ctypes.c_double) for name in ("period_s", "kp_scale", "kd_scale")),
        ("velocity", ctypes.c_int64),
    ]


class _Joints(ctypes.Structure):
    _fields_ = [  # noqa: RUF012
        ("n", ctypes.c_int64),
        *((name, _P) for name in ("row_of_joint", "offset_rad", "direction", "position", "velocity")),
        *((name, _P) for name in ("torque", "q", "dq", "tau")),
    ]


class _Replies(ctypes.Structure):
    _fields_ = [  # noqa: RUF012
        ("n", ctypes.c_int64),
        *((name, _P) for name in ("nibble", "state", "values", "lo64", "hi64", "lo32", "span32", "steps32")),
        ("frames", _P),
    ]


class _CommandFields(ctypes.Structure):
    _fields_ = [  # noqa: RUF012
        ("n", ctypes.c_int64),
        *((name, _P) for name in ("raw", "lo32", "span32", "steps32", "values")),
    ]


class _Receive(ctypes.Structure):
    _fields_ = [  # noqa: RUF012
        ("n", ctypes.c_int64),
        ("index_of_id", _P),
        *((name, _P) for name in ("awaiting", "fresh", "late_taken", "late_pending")),
        *((name, _P) for name in ("late", "duplicated", "unanswered", "alone", "raw")),
        ("frames_left", ctypes.c_int64),
        *((name, ctypes.c_int64) for name in ("imu_base", "imu_sequence", "imu_pending")),
        ("imu_frames", ctypes.c_uint8 * 24),
        ("imu_values", _P),
        *((name, ctypes.c_int64) for name in ("imu_out_sequence", "imu_out_status")),
    ]


STANDARD_IDS = 2048  # 11-bit identifiers: can_io.c's table of reply ids

_STRUCTS = (
    ("mh_servo_block", _ServoBlock),
    ("mh_commands", _Commands),
    ("mh_joints", _Joints),
    ("mh_command_rows", _CommandRows),
    ("mh_replies", _Replies),
    ("mh_command_fields", _CommandFields),
)


def c_source() -> str:
    return (resources.files("minihumanoid.drivers") / "servo_pass.c").read_text()


@functools.cache
def library() -> ctypes.CDLL | None:
    """The compiled pass (built once per machine, cached), or None without a compiler."""
    try:
        lib = native.build(
            [("servo_pass.c", c_source()), native.layout_header()], "can", "CAN drivers' per-cycle pass"
        )
    except native.NoCompiler as exc:
        warnings.warn(f"{exc}; the CAN pass runs in numpy (slower)", CanPassFallbackWarning, stacklevel=2)
        return None
    for c_name, mirror in _STRUCTS:  # a field moved on one side only fails here, loudly
        native.check_layout(lib, c_name, mirror)
    lib.mh_servo_decode.argtypes = [_P]
    lib.mh_servo_decode.restype = ctypes.c_int64
    lib.mh_servo_account.argtypes = [_P, ctypes.c_double, ctypes.c_int64, ctypes.c_double]
    lib.mh_servo_account.restype = ctypes.c_int64
    lib.mh_servo_begin.argtypes = [_P]
    lib.mh_servo_begin.restype = None
    lib.mh_servo_sent.argtypes = [_P, ctypes.c_double]
    lib.mh_servo_sent.restype = None
    lib.mh_servo_all_silent.argtypes = [_P]
    lib.mh_servo_all_silent.restype = ctypes.c_int64
    lib.mh_fill_command_rows.argtypes = [_P]
    lib.mh_fill_command_rows.restype = None
    lib.mh_encode.argtypes = [_P]
    lib.mh_encode.restype = ctypes.c_int64
    lib.mh_joint_state.argtypes = [_P]
    lib.mh_joint_state.restype = None
    lib.mh_encode_replies.argtypes = [_P]
    lib.mh_encode_replies.restype = ctypes.c_int64
    lib.mh_decode_commands.argtypes = [_P]
    lib.mh_decode_commands.restype = None
    return lib


def c_io_source() -> str:
    return (resources.files("minihumanoid.drivers") / "can_io.c").read_text()


@functools.cache
def io_module() -> ModuleType | None:
    """The compiled frame loops (an extension module: they call python-can's ``recv`` and
    ``send``), or None without a compiler or the Python headers (a ``CanPassFallbackWarning``
    says so once; ``ServoBus`` then loops in Python, the same rules)."""
    try:
        module, lib = native.build_module(
            [("can_io.c", c_io_source()), native.layout_header()], "mh_can_io", "CAN frame loops"
        )
    except native.NoCompiler as exc:
        warnings.warn(
            f"{exc}; the CAN frame loops run in Python (slower)", CanPassFallbackWarning, stacklevel=2
        )
        return None
    native.check_layout(lib, "mh_receive", _Receive)
    return module


def _pointer(array: np.ndarray, dtype: type, shape: tuple[int, ...]) -> int:
    """The address of ``array``, checked to be what the C side reads: contiguous, its
    dtype, its shape (a mismatch is a programming error, caught when the pass is built)."""
    if array.dtype != dtype or array.shape != shape or not array.flags.c_contiguous:
        wanted = f"a contiguous {np.dtype(dtype)} {shape}"
        raise TypeError(f"CAN pass: need {wanted}, got {array.dtype} {array.shape}")
    return array.ctypes.data


class ServoPass:
    """The compiled decode, accounting, ``begin_replies`` and ``note_sent`` of one
    ``ServoArrays`` block."""

    def __init__(
        self, lib: ctypes.CDLL, servos: ServoArrays, known_state: np.ndarray, error_state: np.ndarray
    ) -> None:
        n = len(servos.actuators)
        self.rejected = np.zeros(n, dtype=np.int8)
        self.new_fault = np.zeros(n, dtype=bool)
        table = servos.ranges._reply
        # the float32 tables as the C side reads them (kept alive here)
        self._keep = (
            np.ascontiguousarray(table.lo32),
            np.ascontiguousarray(table.span32),
            np.ascontiguousarray(table.steps32.ravel()),
            np.ascontiguousarray(known_state, dtype=bool),
            np.ascontiguousarray(error_state, dtype=bool),
            np.ascontiguousarray(servos.id_nibble, dtype=np.int64),
        )
        lo, span, steps, known, error, nibble = self._keep
        s = self._struct = _ServoBlock(n=n)
        s.id_nibble = _pointer(nibble, np.int64, (n,))
        s.p_low, s.p_high = (_pointer(getattr(servos, k), np.float64, (n,)) for k in ("p_low", "p_high"))
        s.known_state, s.error_state = _pointer(known, np.bool_, (16,)), _pointer(error, np.bool_, (16,))
        s.reply_lo, s.reply_span = _pointer(lo, np.float32, (3, n)), _pointer(span, np.float32, (3, n))
        s.reply_steps = _pointer(steps, np.float32, (3,))
        s.raw = _pointer(servos.raw, np.uint8, (n, 8))
        flags = ("awaiting", "fresh", "late_taken", "late_pending", "expect_enabled", "faulted", "silent")
        flags += ("ever_replied",)
        for name in flags:
            setattr(s, name, _pointer(getattr(servos, name), np.bool_, (n,)))
        for name in ("position_rad", "velocity_rad_s", "torque_nm", "temperature_c", "unanswered_since_s"):
            setattr(s, name, _pointer(getattr(servos, name), np.float64, (n,)))
        for name in ("state", "unanswered", "missing", "alone", "bus_of"):
            setattr(s, name, _pointer(getattr(servos, name), np.int64, (n,)))
        s.heard = _pointer(servos._heard, np.bool_, (max(n, 1),))
        s.rejected = _pointer(self.rejected, np.int8, (n,))
        s.new_fault = _pointer(self.new_fault, np.bool_, (n,))
        address = ctypes.addressof(s)
        self.decode = native.bind(lib.mh_servo_decode, native.CallKind.INT_P, address)
        self._account = native.bind(lib.mh_servo_account, native.CallKind.INT_PDLD, address)
        self.begin = native.bind(lib.mh_servo_begin, native.CallKind.VOID_P, address)
        self.sent = native.bind(lib.mh_servo_sent, native.CallKind.VOID_PD, address)
        self.all_silent = native.bind(lib.mh_servo_all_silent, native.CallKind.INT_P, address)

    def account(self, now_s: float, policy: BusPolicy) -> int:
        """How many servos fault this cycle (their ``new_fault`` set)."""
        return self._account(now_s, policy.silent_fault_commands, policy.silent_fault_s)

    def rejections(self) -> list[tuple[int, str]]:
        """The replies ``decode`` did not believe, (index, reason), by reason then index."""
        return [
            (int(i), reason)
            for code, reason in enumerate(REJECT_REASONS, start=1)
            for i in np.flatnonzero(self.rejected == code)
        ]


IMU_SAMPLE, IMU_QUATERNION = 1, 2  # take's answers: a sample decoded, one not believed


class BusLoops:
    """The compiled frame loops of one ``ServoBus``: ``take`` (its frames off python-can,
    each servo reply sorted and the IMU's samples assembled and decoded in C, every other
    frame back for ``ServoBus._classify``) and ``send_all`` (its messages given their bytes
    and sent)."""

    def __init__(self, module: ModuleType, bus: ServoBus) -> None:
        n = len(bus.actuators)
        self.index_of_id = np.full(STANDARD_IDS, -1, dtype=np.int64)
        for master_id, index in bus._index_of_master.items():
            if 0 <= master_id < STANDARD_IDS:  # (an id past 11 bits: never a standard frame's)
                self.index_of_id[master_id] = index
        s = self.state = _Receive(n=n)
        s.index_of_id = _pointer(self.index_of_id, np.int64, (STANDARD_IDS,))
        for name in ("awaiting", "fresh", "late_taken", "late_pending"):
            setattr(s, name, _pointer(getattr(bus, name), np.bool_, (n,)))
        for name in ("late", "duplicated", "unanswered", "alone"):
            setattr(s, name, _pointer(getattr(bus, name), np.int64, (n,)))
        s.raw = _pointer(bus.raw, np.uint8, (n, 8))
        # the IMU's sample as can_io.c decodes it (x y z w, rate, acceleration)
        self.imu_values = np.zeros(10)
        s.imu_values = _pointer(self.imu_values, np.float64, (10,))
        s.imu_base = -1 if bus._imu is None else bus._imu.base_id
        s.imu_sequence = -1
        self.address = ctypes.addressof(s)
        self.take = module.take
        self.send_all = module.send_all

    def imu_sample(self) -> ImuSample:
        """The sample ``take`` just decoded (its arrays views of one read-only copy)."""
        return ImuSample.of_values(
            self.imu_values.copy(), self.state.imu_out_sequence, self.state.imu_out_status
        )


class CommandPass:
    """The compiled encode of the whole robot's commands and its joint state (RobotDriver)."""

    def __init__(self, lib: ctypes.CDLL, n: int, tables: dict[str, np.ndarray]) -> None:
        """``tables``: the arrays the C side reads and writes, by its field names."""
        self._keep = tables
        c = self._commands = _Commands(n=n)
        shapes = {"order": (n,), "row_offset": (n,), "adjusted": (n,), "frames": (n, 8)}
        shapes |= {"lower_rad": (n,), "upper_rad": (n,)}
        shapes |= {"steps32": (5,), "torque_moves": (4096,)}
        for name, dtype in (
            ("joint_rows", np.float64),
            ("lower_rad", np.float64),
            ("upper_rad", np.float64),
            ("order", np.int64),
            ("row_frame", np.float64),
            ("row_offset", np.float64),
            ("lo64", np.float64),
            ("hi64", np.float64),
            ("lo32", np.float32),
            ("span32", np.float32),
            ("steps32", np.float32),
            ("torque_moves", np.uint64),
            ("rows", np.float64),
            ("frames", np.uint8),
            ("adjusted", np.bool_),
        ):
            setattr(c, name, _pointer(tables[name], dtype, shapes.get(name, (5, n))))
        j = self._joints = _Joints(n=n)
        for name, dtype in (
            ("row_of_joint", np.int64),
            *((k, np.float64) for k in ("offset_rad", "direction", "position", "velocity", "torque")),
            *((k, np.float64) for k in ("q", "dq", "tau")),
        ):
            setattr(j, name, _pointer(tables[name], dtype, (n,)))
        self._encode = native.bind(lib.mh_encode, native.CallKind.INT_P, ctypes.addressof(c))
        self.joint_state = native.bind(lib.mh_joint_state, native.CallKind.VOID_P, ctypes.addressof(j))
        # a cycle's rows from its targets: the targets and the last ones copied in, then C
        self._q_cmd, self._last_q = np.zeros(n), np.zeros(n)
        r = self._rows = _CommandRows(n=n)
        r.q_cmd, r.last_q = _pointer(self._q_cmd, np.float64, (n,)), _pointer(self._last_q, np.float64, (n,))
        r.kp_base = _pointer(tables["kp"], np.float64, (n,))
        r.kd_base = _pointer(tables["kd"], np.float64, (n,))
        r.rows = _pointer(tables["joint_rows"], np.float64, (5, n))
        self._fill = native.bind(lib.mh_fill_command_rows, native.CallKind.VOID_P, ctypes.addressof(r))

    def fill_rows(
        self,
        q_cmd: np.ndarray,
        last_q: np.ndarray,
        period_s: float,
        kp_scale: float,
        kd_scale: float,
        velocity: int,
    ) -> None:
        """The command rows from the targets (``RobotDriver.fill_command_rows``)."""
        np.copyto(self._q_cmd, q_cmd)
        r = self._rows
        if velocity == 2:
            np.copyto(self._last_q, last_q)
            r.period_s = period_s
        r.kp_scale, r.kd_scale, r.velocity = kp_scale, kd_scale, velocity
        self._fill()

    def encode(self) -> tuple[int, int, int, int]:
        """(first non-finite index field * n + row, or -1; how many were adjusted; how many
        q targets were clamped to a joint limit; the first of them, joint order, or -1)."""
        self._encode()
        c = self._commands
        return c.not_finite, c.n_adjusted, c.n_clamped, c.first_clamped


class EmulatorPass:
    """The emulated servos' side, compiled: their replies encoded (``encode_replies``) and
    the commands they received decoded (``decode_command_fields``), all n at once."""

    def __init__(self, lib: ctypes.CDLL, ranges: RangeArrays) -> None:
        n = ranges.n
        self.nibble = np.zeros(n, dtype=np.int64)
        self.state = np.zeros(n, dtype=np.int64)
        self.reply_values = np.zeros((5, n))  # p, v, t, T_mos, T_rotor
        self.reply_frames = np.zeros((n, 8), dtype=np.uint8)
        self.command_frames = np.zeros((n, 8), dtype=np.uint8)
        self.command_values = np.zeros((5, n))  # p, v, kp, kd, t
        reply, command = ranges._reply, ranges._cmd
        self._keep = [
            np.ascontiguousarray(a)
            for a in (reply.lo64, reply.hi64, reply.lo32, reply.span32, reply.steps32.ravel())
        ] + [np.ascontiguousarray(a) for a in (command.lo32, command.span32, command.steps32.ravel())]
        lo64, hi64, lo32, span32, steps32, c_lo32, c_span32, c_steps32 = self._keep
        r = self._replies = _Replies(n=n)
        r.nibble, r.state = _pointer(self.nibble, np.int64, (n,)), _pointer(self.state, np.int64, (n,))
        r.values = _pointer(self.reply_values, np.float64, (5, n))
        r.lo64, r.hi64 = _pointer(lo64, np.float64, (3, n)), _pointer(hi64, np.float64, (3, n))
        r.lo32, r.span32 = _pointer(lo32, np.float32, (3, n)), _pointer(span32, np.float32, (3, n))
        r.steps32 = _pointer(steps32, np.float32, (3,))
        r.frames = _pointer(self.reply_frames, np.uint8, (n, 8))
        c = self._commands = _CommandFields(n=n)
        c.raw = _pointer(self.command_frames, np.uint8, (n, 8))
        c.lo32, c.span32 = _pointer(c_lo32, np.float32, (5, n)), _pointer(c_span32, np.float32, (5, n))
        c.steps32 = _pointer(c_steps32, np.float32, (5,))
        c.values = _pointer(self.command_values, np.float64, (5, n))
        self._encode = native.bind(lib.mh_encode_replies, native.CallKind.INT_P, ctypes.addressof(r))
        decode = lib.mh_decode_commands
        self.decode_commands = native.bind(decode, native.CallKind.VOID_P, ctypes.addressof(c))

    def encode_replies(self) -> bool:
        """``reply_frames`` from ``nibble``, ``state`` and ``reply_values``; False, with
        nothing written, when a value is not finite or a state is not a 4-bit code."""
        return self._encode() == 0
