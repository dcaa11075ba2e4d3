"""One CAN bus and the servos (and IMU) on it: send a cycle's targets, collect the replies
against a deadline, count everything that went wrong (DESIGN §9, §10).

Nothing here raises into the control loop. Every reply is checked: a missing reply (none
by the deadline), a late one (it came after the deadline, before the next send), a
duplicated one (a second reply to one command), a malformed one (wrong DLC, unknown id,
id nibble or state code that does not fit, position outside the joint's range) — each is
counted per servo and per bus. Faults latch and are never cleared here, and they say what
happened:

* a servo is silent when it has left ``silent_fault_commands`` commands actually sent
  unanswered, the first of them at least ``silent_fault_s`` ago, and as many of them in
  cycles in which its bus answered (a late reply is an answer; a loop that stalls sends
  nothing, and a bus quiet as a whole is the stall below, so neither is a servo's silence —
  nor is the cycle after a stall in which the rest of the bus answers first);
* every servo of a bus silent at once is a stall of the bus or of the robot side (a
  simulator descheduled, a cable): counted with its length, a fault only when it lasts
  ``stall_fault_s`` (the servos' own watchdog drops their gains about then);
* a servo reporting a vendor error code (or reporting itself disabled while enabled);
* the IMU without a complete sample for ``imu_silent_fault_cycles`` cycles in which a
  servo of its bus answered, and at least ``imu_silent_fault_s`` (the IMU silent while its
  bus talks; a bus gone quiet as a whole is the stall above, whichever threshold is lower);
* malformed frames above ``flood_frames_per_cycle`` for ``flood_fault_cycles`` cycles.

Time comes from the clock the bus is given (the monotonic clock; a lockstep simulation
passes its own). Frames are taken one by one (``ServoBus.receive``), the servo replies
sorted and the IMU's samples assembled in C as they come (``can_io.c``; the rest, and
everything without a compiler, in Python); everything per servo — decoding, checking,
counting — is numpy over a ``ServoArrays`` block. A bus alone checks its own block
(``ServoBus.collect``); ``RobotDriver`` gives each bus a view of one robot-wide block and
checks all servos of all buses in one pass (numpy's cost is per call, not per servo).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can
import numpy as np

from minihumanoid.drivers import servo_pass
from minihumanoid.drivers.actuators import Actuator, ImuMount
from minihumanoid.drivers.echo_filter import drop_own_frames
from minihumanoid.drivers.faults import Fault, FaultCode
from minihumanoid.drivers.imu_frame import IMU_FRAME_COUNT, ImuAssembler, ImuSample
from minihumanoid.drivers.mit_protocol import (
    ERROR_STATES,
    FRAME_BYTES,
    STATE_NAMES,
    FrameError,
    RangeArrays,
    decode_reply_fields,
    encode_commands,
)

STATE_DISABLED = 0
STATE_ENABLED = 1
RANGE_MARGIN_RAD = 0.2  # a reported angle this far outside the joint's range is not believed
# frames taken off a bus in one receive (or one drain before a send), at most: a 1 Mbit/s bus
# carries ~30 a 4 ms cycle, so this is a backlog of many cycles; the rest stays queued for the
# next cycles, so a bus full of stale frames costs the loop a bounded time (and its replies,
# behind them, go missing: the servos' silence says so)
FRAMES_PER_RECEIVE = 256


@dataclass(frozen=True)
class BusPolicy:
    """When counted problems become faults (the daemon's defaults and their reasons:
    ``docs/daemon.md``; these are a bare bus's, by count alone)."""

    silent_fault_commands: int = 3
    silent_fault_s: float = 0.0
    stall_fault_s: float = 0.1
    imu_silent_fault_cycles: int = 5
    imu_silent_fault_s: float = 0.0
    flood_frames_per_cycle: int = 8
    flood_fault_cycles: int = 3


@dataclass
class Stall:
    """Every servo of a bus silent at once: since when, and (once over) how long."""

    bus: str
    started_s: float
    length_s: float = 0.0


@dataclass
class BusCounters:
    """Running totals of one bus (published as the ``can`` topic)."""

    sent: int = 0
    received: int = 0
    missing: int = 0
    late: int = 0
    duplicated: int = 0
    malformed: int = 0
    adjusted: int = 0  # commands moved off a special frame
    tx_errors: int = 0
    imu_samples: int = 0
    stalls: int = 0  # every servo silent at once, then answering again
    longest_stall_ms: float = 0.0
    backlog_cut: int = 0  # receives that stopped at FRAMES_PER_RECEIVE, the rest left queued


# the per-servo arrays a bus writes while it receives and the checks read (views in a block)
_SHARED = (
    "raw",
    "awaiting",
    "fresh",
    "late_pending",
    "late_taken",
    "position_rad",
    "velocity_rad_s",
    "torque_nm",
    "state",
    "temperature_c",
    "ever_replied",
    "unanswered",
    "unanswered_since_s",
    "alone",
    "silent",
    "missing",
    "late",
    "duplicated",
    "malformed",
    "faulted",
    "expect_enabled",
)


class ServoArrays:
    """Per-servo state of a contiguous block of servos (servo frame), and the vectorised
    checks of a cycle's replies. ``block`` gives a sub-block whose arrays are views."""

    def __init__(
        self,
        actuators: Sequence[Actuator],
        parent: ServoArrays | None = None,
        start: int = 0,
        compiled: bool = True,
    ) -> None:
        """``compiled``: use the compiled pass when there is one (False: the numpy path)."""
        self.actuators = tuple(actuators)
        n = len(self.actuators)
        self.ranges = RangeArrays.from_ranges([a.ranges for a in self.actuators])
        self.id_nibble = np.array([a.servo_id & 0x0F for a in self.actuators])
        lower = np.array([a.direction * a.lower_rad + a.offset_rad for a in self.actuators])
        upper = np.array([a.direction * a.upper_rad + a.offset_rad for a in self.actuators])
        self.p_low = np.minimum(lower, upper) - RANGE_MARGIN_RAD
        self.p_high = np.maximum(lower, upper) + RANGE_MARGIN_RAD
        if parent is not None:
            rows = slice(start, start + n)
            self.raw_bytes = parent.raw_bytes[FRAME_BYTES * start : FRAME_BYTES * (start + n)]
            for name in _SHARED:
                setattr(self, name, getattr(parent, name)[rows])
        else:
            self._allocate(n)
        # which bus each servo is on (0 .. buses - 1; set_buses): the block accounts per bus
        self.bus_of = np.zeros(n, dtype=np.int64)
        self._heard = np.zeros(max(n, 1), dtype=bool)  # per bus: a servo answered this cycle
        lib = servo_pass.library() if compiled else None
        # the compiled pass over these arrays (None: the numpy path, its reference)
        self.compiled = None if lib is None else servo_pass.ServoPass(lib, self, _KNOWN_STATE, _ERROR_STATE)

    def _allocate(self, n: int) -> None:
        # the replies' bytes as they arrive (a memoryview: a frame is stored by slice assignment)
        self.raw_bytes = memoryview(bytearray(FRAME_BYTES * n))
        self.raw = np.frombuffer(self.raw_bytes, dtype=np.uint8).reshape(n, FRAME_BYTES)
        self.awaiting = np.zeros(n, dtype=bool)  # commanded, no reply yet
        self.fresh = np.zeros(n, dtype=bool)  # replied this cycle (on time, or late since the last)
        # a late reply's bytes are kept for the next cycle (the servo's newest state); taken:
        # this cycle's fresh data is such a late reply, not an answer to this cycle's command
        self.late_pending = np.zeros(n, dtype=bool)
        self.late_taken = np.zeros(n, dtype=bool)
        # the latest accepted reply per servo
        self.position_rad = np.zeros(n)
        self.velocity_rad_s = np.zeros(n)
        self.torque_nm = np.zeros(n)
        self.state = np.full(n, -1)
        self.temperature_c = np.zeros(n)
        self.ever_replied = np.zeros(n, dtype=bool)
        # commands sent since the servo last answered (on time or late), the first one's time
        self.unanswered = np.zeros(n, dtype=np.int64)
        self.unanswered_since_s = np.zeros(n)
        # of those, the ones left unanswered in a cycle in which its bus answered (the servo's
        # own silence; a stall, the bus quiet as a whole, adds none)
        self.alone = np.zeros(n, dtype=np.int64)
        self.silent = np.zeros(n, dtype=bool)  # by the policy's rule, at the last accounting
        self.missing = np.zeros(n, dtype=np.int64)
        self.late = np.zeros(n, dtype=np.int64)
        self.duplicated = np.zeros(n, dtype=np.int64)
        self.malformed = np.zeros(n, dtype=np.int64)
        self.faulted = np.zeros(n, dtype=bool)
        self.expect_enabled = np.zeros(n, dtype=bool)  # a disabled reply is then a fault

    def note_sent(self, now_s: float) -> None:
        """A command (or special frame) went to every servo of this block at ``now_s``: each
        now awaits its reply."""
        if self.compiled is not None:
            self.compiled.sent(now_s)
            return
        self.unanswered += 1
        np.copyto(self.unanswered_since_s, now_s, where=self.unanswered == 1)
        self.awaiting[:] = True

    def begin_replies(self) -> None:
        """A cycle's receive begins: the late replies taken since the last one are its
        first data (decoded with its replies; not answers to its commands)."""
        if self.compiled is not None:
            self.compiled.begin()
            return
        np.copyto(self.fresh, self.late_pending)
        np.copyto(self.late_taken, self.late_pending)
        self.late_pending[:] = False

    def all_silent(self) -> bool:
        """Every servo of the block silent at the last accounting (a stall); False if empty."""
        if self.compiled is not None:
            return bool(self.compiled.all_silent())
        return len(self.actuators) > 0 and bool(self.silent.all())

    def bus_heard(self, bus: int) -> bool:
        """Whether a servo of bus number ``bus`` (of ``set_buses``) answered, on time or
        late, by the last accounting."""
        return bool(self._heard[bus])

    def set_buses(self, buses: Sequence[slice]) -> None:
        """The rows of each bus in this block (the default: one bus), for the accounting."""
        for k, rows in enumerate(buses):
            self.bus_of[rows] = k

    def block(self, start: int, actuators: Sequence[Actuator]) -> ServoArrays:
        """The servos ``start .. start + len(actuators)``, sharing this block's arrays."""
        return ServoArrays(actuators, self, start, compiled=self.compiled is not None)

    def decode_fresh(self) -> list[tuple[int, str]]:
        """Decode this cycle's replies into the latest state. Returns the replies not
        believed, (servo index, reason): an id nibble or state code that does not fit, a
        position outside the joint's range (one check per reason over all servos)."""
        if self.compiled is not None:
            return self.compiled.rejections() if self.compiled.decode() else []
        fresh = self.fresh
        if not fresh.any():
            return []
        nibble, state, p, v, t, t_mos, _t_rotor = decode_reply_fields(self.raw, self.ranges)
        id_bad = nibble != self.id_nibble
        state_bad = ~_KNOWN_STATE[state & 0xF]
        range_bad = (p < self.p_low) | (p > self.p_high)
        rejected: list[tuple[int, str]] = []
        if (fresh & (id_bad | state_bad | range_bad)).any():  # rare: a Python loop
            for reason, bad in (("id_mismatch", id_bad), ("state", state_bad), ("range", range_bad)):
                rejected += [(int(i), reason) for i in np.flatnonzero(fresh & bad)]
                fresh &= ~bad
        if fresh.all():
            self.position_rad[:] = p
            self.velocity_rad_s[:] = v
            self.torque_nm[:] = t
            self.state[:] = state
            self.temperature_c[:] = t_mos
            self.ever_replied[:] = True
            return rejected
        self.position_rad[fresh] = p[fresh]
        self.velocity_rad_s[fresh] = v[fresh]
        self.torque_nm[fresh] = t[fresh]
        self.state[fresh] = state[fresh]
        self.temperature_c[fresh] = t_mos[fresh]
        self.ever_replied |= fresh
        return rejected

    def account(self, now_s: float, policy: BusPolicy) -> list[tuple[int, FaultCode, str]]:
        """End of a cycle: unanswered commands counted missing, silence judged, and the new
        servo faults returned, (servo index, code, reason) — each servo latches once.
        ``silent`` is silence by count and time, which a stall (a bus whose every servo is
        silent, ``ServoBus.account`` judges it) is made of; a servo's fault is its own
        silence, the commands it left unanswered while its bus answered (``alone``)."""
        if self.compiled is not None:
            if not self.compiled.account(now_s, policy):
                return []
            return self._new_faults(self.compiled.new_fault, now_s, policy)
        missed = self.awaiting
        self.missing += missed
        self.awaiting[:] = False
        fresh = self.fresh
        kept = ~(fresh & ~self.late_taken)  # False: an answer to this cycle's command
        self.unanswered *= kept
        self.alone *= kept
        heard = self._heard
        heard[:] = False
        heard[self.bus_of[fresh]] = True  # the bus answered (on time or late)
        self.alone += (self.unanswered > 0) & heard[self.bus_of]
        silent = self.silent
        np.greater_equal(self.unanswered, policy.silent_fault_commands, out=silent)
        silent &= now_s - self.unanswered_since_s >= policy.silent_fault_s
        error = fresh & _ERROR_STATE[self.state & 0xF]
        disabled = fresh & (self.state == STATE_DISABLED) & self.expect_enabled
        new = ((silent & (self.alone >= policy.silent_fault_commands)) | error | disabled) & ~self.faulted
        if not new.any():
            return []
        return self._new_faults(new, now_s, policy)

    def _new_faults(
        self, new: np.ndarray, now_s: float, policy: BusPolicy
    ) -> list[tuple[int, FaultCode, str]]:
        """The faults of the servos in ``new`` (rare: Python), each latched."""
        silent = self.silent & (self.alone >= policy.silent_fault_commands)
        error = self.fresh & _ERROR_STATE[self.state & 0xF]
        faults = []
        for i in np.flatnonzero(new):  # rare: a Python loop
            if silent[i]:
                waited_ms = (now_s - self.unanswered_since_s[i]) * 1e3
                code = FaultCode.SERVO_SILENT
                reason = f"silent: no reply to {self.unanswered[i]} commands over {waited_ms:.0f} ms"
            elif error[i]:
                code = FaultCode.SERVO_ERROR
                reason = f"reports error 0x{self.state[i]:X} ({STATE_NAMES[int(self.state[i])]})"
            else:
                code, reason = FaultCode.SERVO_DISABLED, "reports itself disabled"
            self.faulted[i] = True
            faults.append((int(i), code, reason))
        return faults


# lookup tables over the 4-bit state code (np.isin costs ~50 us a call)
_KNOWN_STATE = np.isin(np.arange(16), sorted(STATE_NAMES))
_ERROR_STATE = np.isin(np.arange(16), sorted(ERROR_STATES))


class ServoBus:
    """The servos of one bus, in actuator-table order; angles here are the servo's own.
    ``servos``: this bus's block of a robot-wide ``ServoArrays`` (default: its own)."""

    def __init__(
        self,
        name: str,
        bus: can.BusABC,
        actuators: Sequence[Actuator],
        imu: ImuMount | None = None,
        policy: BusPolicy | None = None,
        servos: ServoArrays | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.name = name
        self.clock = clock
        self.bus = bus
        self.actuators = tuple(actuators)
        self.policy = policy or BusPolicy()
        self.servos = servos if servos is not None else ServoArrays(self.actuators)
        if self.servos.actuators != self.actuators:
            raise ValueError(f"bus {name}: the servo block does not hold this bus's actuators")
        for field in _SHARED:  # the per-servo arrays under their usual names (views)
            if field != "expect_enabled":  # a property of the bus (below)
                setattr(self, field, getattr(self.servos, field))
        self.ranges = self.servos.ranges
        # each servo's reply bytes, a view a frame is stored into by one slice assignment
        raw = self.servos.raw_bytes
        self._raw_rows = [raw[FRAME_BYTES * k : FRAME_BYTES * (k + 1)] for k in range(len(self.actuators))]
        self._index_of_master = {a.master_id: i for i, a in enumerate(self.actuators)}
        self._command_ids = frozenset(a.servo_id for a in self.actuators)
        # our own commands echoed back (udp_multicast, used only inside a private
        # network namespace: DESIGN §12) dropped before python-can sees them
        self.echo_filtered = drop_own_frames(bus, self._command_ids)
        module = servo_pass.io_module() if self.servos.compiled is not None else None
        # the compiled frame loops (None: in Python; they read the attributes set below)
        self._loops: servo_pass.BusLoops | None = None
        self._messages = [
            can.Message(arbitration_id=a.servo_id, is_extended_id=False, data=bytearray(8), dlc=8)
            for a in self.actuators
        ]
        self.imu_mount = imu
        self._imu = ImuAssembler(imu.base_id) if imu is not None else None
        self.imu_sample: ImuSample | None = None
        self.imu_silent_cycles = 0
        self.counters = BusCounters()
        self.can_ns = 0  # time spent inside python-can's send and recv (the loop's share of it)
        self.malformed_reasons: dict[str, int] = {}
        self.faults: list[Fault] = []
        self.stall: Stall | None = None  # every servo silent now
        self.stalls_over: list[Stall] = []  # ended stalls not yet reported (the daemon takes them)

        self._got_imu = False  # an IMU sample completed since the last accounting
        self._last_imu_s = clock()  # when the last accounting had one
        self._waiting_for = 0  # servos commanded and not answered yet
        self._malformed_this_cycle = 0
        self._flood_cycles = 0
        self._imu_faulted = False
        self._imu_error_faulted = False
        self._stall_faulted = False
        self._flood_faulted = False
        if module is not None:
            self._loops = servo_pass.BusLoops(module, self)

    @property
    def expect_enabled(self) -> bool:
        """Whether a servo reporting itself disabled is a fault."""
        return bool(self.servos.expect_enabled.all())

    @expect_enabled.setter
    def expect_enabled(self, enabled: bool) -> None:
        self.servos.expect_enabled[:] = enabled

    # ---- transmit -------------------------------------------------------------------
    def send_commands(
        self,
        p_rad: np.ndarray,
        v_rad_s: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        t_ff_nm: np.ndarray,
    ) -> None:
        """Encode and send one MIT-mode command per servo (servo frame). Raises ValueError
        on a non-finite value before anything is sent (NaN never reaches a servo)."""
        frames, adjusted = encode_commands(p_rad, v_rad_s, kp, kd, t_ff_nm, self.ranges)
        self.send_frames(frames, int(np.count_nonzero(adjusted)))

    def send_frames(self, frames: np.ndarray, adjusted: int = 0) -> None:
        """Send encoded commands, (n, 8) uint8 in actuator order; ``adjusted``: how many
        were moved off a special frame."""
        self.counters.adjusted += adjusted
        self._take(None, after_deadline=True)  # what arrived since the deadline: late, duplicated, IMU
        data = frames.tobytes()
        if len(data) != FRAME_BYTES * len(self._messages):
            raise ValueError(f"bus {self.name}: {frames.shape} frames for {len(self._messages)} servos")
        self._send_all(data)

    def send_special(self, frame: bytes) -> None:
        """Send a special frame (enable, disable, set zero, clear error) to every servo; each
        answers it like a command."""
        self._take(None, after_deadline=True)
        frame = bytes(frame)
        for message in self._messages:
            message.data = frame
        self._send_all()

    def _send_all(self, data: bytes | None = None) -> None:
        """Every servo's message, given its ``FRAME_BYTES`` of ``data`` (None: as it stands),
        sent; then each awaits its reply. Compiled: ``servo_pass.BusLoops.send_all``."""
        if self._loops is not None:
            self._loops.send_all(self, self.bus.send, self._messages, data)
        else:
            self._send_each(data)
        self.servos.note_sent(self.clock())
        self._waiting_for = len(self._messages)  # a count: numpy's any() costs ~1.5 us a frame

    def _send_each(self, data: bytes | None) -> None:
        """``_send_all``'s sending in Python (no compiler): the compiled one's reference."""
        if data is not None:  # immutable bytes: python-can's virtual bus deep-copies a bytearray at ~4 us
            for k, message in enumerate(self._messages):
                message.data = data[FRAME_BYTES * k : FRAME_BYTES * (k + 1)]
        send, clock = self.bus.send, time.perf_counter_ns
        counters, can_ns = self.counters, 0
        for message in self._messages:
            started = clock()  # (the loop's share of python-can: its send call, timed alone)
            try:
                send(message, timeout=0.0)
                counters.sent += 1
            except can.CanError:  # a full or broken bus: counted, the reply will be missing
                counters.tx_errors += 1
            can_ns += clock() - started
        self.can_ns += can_ns

    # ---- receive --------------------------------------------------------------------
    def collect(self, deadline_s: float | None) -> None:
        """Take replies until every servo answered or the monotonic ``deadline_s`` passed
        (``None``: only what has already arrived), then check and account for the cycle."""
        self.receive(deadline_s)
        self.reject(self.servos.decode_fresh())
        now_s = self.clock()
        self.latch(self.servos.account(now_s, self.policy))
        self.account(now_s)

    def receive(self, deadline_s: float | None) -> None:
        """The frame part of ``collect``: replies stored raw until the deadline."""
        self.servos.begin_replies()
        self.begin_take()
        self.take_more(deadline_s)

    def begin_take(self) -> None:
        """A cycle's receive begins, after its block's ``ServoArrays.begin_replies`` (a
        robot-wide block begins once for all its buses)."""
        self._malformed_this_cycle = 0

    def take_more(self, deadline_s: float | None) -> None:
        """The cycle's replies, once its receive began: until every awaited one is in or
        the deadline passed (``None``: what has arrived). Called more than once (the
        driver's ``take_early``), the calls take what one call would."""
        self._take(deadline_s, after_deadline=False)

    def _take(self, deadline_s: float | None, after_deadline: bool) -> None:
        """Frames off the bus, each sorted as it comes (at most FRAMES_PER_RECEIVE): until
        every awaited reply is in or the monotonic ``deadline_s`` passed (``None``: what has
        already arrived), then what is already queued. ``after_deadline``: the drain before
        a send, whose replies are late. Compiled (``servo_pass.BusLoops``): the servo
        replies sorted and the IMU's samples assembled in C, every other frame here, by
        ``_classify``."""
        loops = self._loops
        if loops is None:
            self._take_each(deadline_s, after_deadline)
            return
        loops.state.frames_left = FRAMES_PER_RECEIVE
        take, address, recv, classify = loops.take, loops.address, self.bus.recv, self._classify
        while True:
            message = take(address, self, recv, deadline_s, after_deadline)
            if message is None:
                return
            if message is False:
                self.counters.backlog_cut += 1
                return
            if message.__class__ is int:  # the IMU's sample (1) or one not believed (2)
                assert self._imu is not None  # (take assembles only with an IMU)
                if message == servo_pass.IMU_SAMPLE:
                    self._imu.samples += 1
                    self._took_imu_sample(loops.imu_sample())
                else:
                    self._imu.malformed += 1
                    self._malformed("imu_quaternion")
                continue
            classify(message, after_deadline)

    def _take_each(self, deadline_s: float | None, after_deadline: bool) -> None:
        """``_take`` in Python (no compiler), frame by frame: the compiled one's reference."""
        recv, clock, classify = self.bus.recv, time.perf_counter_ns, self._classify
        can_ns = 0
        try:
            for _ in range(FRAMES_PER_RECEIVE):
                timeout = 0.0
                # the IMU streams at its own phase: its latest sample is taken, never waited for
                if deadline_s is not None and self._waiting_for:
                    timeout = max(deadline_s - time.monotonic(), 0.0)
                started = clock()  # (waiting for a reply counts too: it is time inside python-can)
                try:
                    message = recv(timeout)
                except can.CanError:
                    message = None
                    self.counters.tx_errors += 1
                can_ns += clock() - started
                if message is None:
                    return
                classify(message, after_deadline)
            self.counters.backlog_cut += 1
        finally:
            self.can_ns += can_ns

    def reject(self, rejected: list[tuple[int, str]]) -> None:
        """Count the replies the checks did not believe (index in this bus's block)."""
        for index, reason in rejected:
            self._malformed(reason, index)

    def latch(self, faults: list[tuple[int, FaultCode, str]]) -> None:
        """Latch new servo faults (index in this bus's block, code, reason)."""
        for index, code, reason in faults:
            a = self.actuators[index]
            self.faults.append(Fault(code, f"servo {a.joint} (bus {self.name}, id {a.servo_id}) {reason}"))

    def account(self, now_s: float) -> None:
        """The bus's part of the end of a cycle, after ``ServoArrays.account`` (a bus lists
        its servos' faults before its own): missing replies, stalls, IMU silence, floods."""
        self.counters.missing += self._waiting_for
        self._waiting_for = 0
        policy = self.policy
        stalled = self._account_stall(now_s)
        if self._imu is not None:
            if self._got_imu:
                self.imu_silent_cycles, self._last_imu_s = 0, now_s
            elif not self.actuators or self.servos.fresh.any():
                # counted only while its bus answers: quiet with the rest of the bus (a
                # simulator or cable stopped, not yet a stall), it is the bus that is silent
                self.imu_silent_cycles += 1
            self._got_imu = False
            silent_s = now_s - self._last_imu_s
            if (
                not self._imu_faulted
                and not stalled  # the IMU is quiet with the rest of its bus: the stall says so
                and self.imu_silent_cycles >= policy.imu_silent_fault_cycles
                and silent_s >= policy.imu_silent_fault_s
            ):
                self._imu_faulted = True
                cycles, ms = self.imu_silent_cycles, silent_s * 1e3
                message = f"IMU (bus {self.name}) silent for {cycles} cycles ({ms:.0f} ms)"
                self.faults.append(Fault(FaultCode.IMU_SILENT, message))
        if self._malformed_this_cycle > policy.flood_frames_per_cycle:
            self._flood_cycles += 1
        else:
            self._flood_cycles = 0
        if not self._flood_faulted and self._flood_cycles >= policy.flood_fault_cycles:
            self._flood_faulted = True
            self.faults.append(
                Fault(
                    FaultCode.BUS_FLOOD,
                    f"bus {self.name} floods malformed frames "
                    f"({self._malformed_this_cycle} in the last cycle, {self._flood_cycles} cycles running)",
                )
            )

    def _account_stall(self, now_s: float) -> bool:
        """Every servo silent at once: a stall, started when the oldest unanswered command
        was sent; a fault once it lasts ``stall_fault_s``. Returns whether the bus is stalled."""
        servos = self.servos
        if servos.all_silent():
            if self.stall is None:
                self.stall = Stall(self.name, float(servos.unanswered_since_s.min()))
            length_s = now_s - self.stall.started_s
            if length_s >= self.policy.stall_fault_s and not self._stall_faulted:
                self._stall_faulted = True
                self.faults.append(
                    Fault(
                        FaultCode.BUS_STALL,
                        f"bus {self.name} stalled: no servo answered for {length_s * 1e3:.0f} ms "
                        f"({int(servos.unanswered.min())} commands; the bus or the robot side stopped)",
                    )
                )
            return True
        if self.stall is not None:  # answering again
            self.stall.length_s = now_s - self.stall.started_s
            self.counters.stalls += 1
            self.counters.longest_stall_ms = max(self.counters.longest_stall_ms, self.stall.length_s * 1e3)
            self.stalls_over.append(self.stall)
            self.stall = None
        return False

    def _classify(self, message: can.Message, after_deadline: bool) -> None:
        """Sort one received frame (a servo reply is stored raw, an IMU frame assembled)."""
        self.counters.received += 1
        can_id = message.arbitration_id
        if message.is_error_frame or message.is_remote_frame or message.is_extended_id:
            self._malformed("frame_type")
            return
        index = self._index_of_master.get(can_id)
        if index is not None:
            data = message.data
            if message.dlc != FRAME_BYTES or len(data) != FRAME_BYTES:
                self._malformed("dlc", index)
            elif self.awaiting[index]:  # the answer to this cycle's command (before or after its deadline)
                self._raw_rows[index][:] = data
                self.awaiting[index] = False
                self.fresh[index] = True
                self.late_taken[index] = False  # this cycle's answer replaces a late one
                self._waiting_for -= 1
            elif after_deadline and (not self.fresh[index] or self.late_taken[index]):
                # the answer to a command whose deadline had passed (last cycle: no answer of its own)
                self.late[index] += 1
                self.counters.late += 1
                self.unanswered[index] = 0  # late, but an answer: the servo is not silent
                self.alone[index] = 0
                self._raw_rows[index][:] = data  # its newest state: decoded with the next cycle's replies
                self.late_pending[index] = True
            else:
                self.duplicated[index] += 1
                self.counters.duplicated += 1
            return
        if self._imu is not None and 0 <= can_id - self._imu.base_id < IMU_FRAME_COUNT:
            try:
                sample = self._imu.feed(can_id, bytes(message.data))
            except FrameError as error:
                self._malformed(f"imu_{error.reason}")
                return
            if sample is not None:
                self._took_imu_sample(sample)
            return
        if can_id in self._command_ids:
            return  # a command seen on a bus that echoes (another master): not ours to judge
        self._malformed("unknown_id")

    def _took_imu_sample(self, sample: ImuSample) -> None:
        """A complete IMU sample: the bus's latest, or its sensor's error latched."""
        if sample.sensor_error:  # not an attitude to walk or judge a fall by
            if not self._imu_error_faulted:
                self._imu_error_faulted = True
                message = f"IMU (bus {self.name}) reports a sensor error (status 0x{sample.status:02X})"
                self.faults.append(Fault(FaultCode.IMU_SENSOR_ERROR, message))
        else:
            self.imu_sample = sample
            self.counters.imu_samples += 1
            self._got_imu = True

    def _malformed(self, reason: str, index: int | None = None) -> None:
        self.counters.malformed += 1
        self._malformed_this_cycle += 1
        self.malformed_reasons[reason] = self.malformed_reasons.get(reason, 0) + 1
        if index is not None:
            self.malformed[index] += 1
