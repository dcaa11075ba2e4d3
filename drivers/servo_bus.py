"""One CAN bus and the servos (and IMU) on it: send a cycle's targets, collect the replies
against a deadline, count everything that went wrong (DESIGN §9).

Nothing here raises into the control loop. Every reply is checked: a missing reply (none
by the deadline), a late one (it came after the deadline, before the next send), a
duplicated one (a second reply to one command), a malformed one (wrong DLC, unknown id,
id nibble or state code that does not fit, position outside the joint's range) — each is
counted per servo and per bus. Faults latch and are never cleared here:

* a servo silent for ``silent_fault_cycles`` consecutive cycles,
* a servo reporting a vendor error code (or reporting itself disabled while enabled),
* the IMU without a complete sample for ``imu_silent_fault_cycles`` cycles,
* malformed frames above ``flood_frames_per_cycle`` for ``flood_fault_cycles`` cycles.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import can
import numpy as np

from minihumanoid.drivers.actuators import Actuator, ImuMount
from minihumanoid.drivers.imu_frame import IMU_FRAME_COUNT, ImuAssembler, ImuSample
from minihumanoid.drivers.mit_protocol import (
    ERROR_STATES,
    STATE_NAMES,
    FrameError,
    RangeArrays,
    decode_reply_fields,
    encode_commands,
)

STATE_DISABLED = 0
STATE_ENABLED = 1
RANGE_MARGIN_RAD = 0.2  # a reported angle this far outside the joint's range is not believed


@dataclass(frozen=True)
class BusPolicy:
    """When counted problems become faults."""

    silent_fault_cycles: int = 3
    imu_silent_fault_cycles: int = 5
    flood_frames_per_cycle: int = 8
    flood_fault_cycles: int = 3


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


class ServoBus:
    """The servos of one bus, in actuator-table order; angles here are the servo's own."""

    def __init__(
        self,
        name: str,
        bus: can.BusABC,
        actuators: Sequence[Actuator],
        imu: ImuMount | None = None,
        policy: BusPolicy | None = None,
    ) -> None:
        self.name = name
        self.bus = bus
        self.actuators = tuple(actuators)
        self.policy = policy or BusPolicy()
        n = len(self.actuators)
        self.ranges = RangeArrays.from_ranges([a.ranges for a in self.actuators])
        self._index_of_master = {a.master_id: i for i, a in enumerate(self.actuators)}
        self._id_nibble = np.array([a.servo_id & 0x0F for a in self.actuators])
        self._command_ids = frozenset(a.servo_id for a in self.actuators)
        # lookup tables over the 4-bit state code (np.isin costs ~50 us a call)
        self._known_state = np.isin(np.arange(16), sorted(STATE_NAMES))
        self._error_state = np.isin(np.arange(16), sorted(ERROR_STATES))
        lower = np.array([a.direction * a.lower_rad + a.offset_rad for a in self.actuators])
        upper = np.array([a.direction * a.upper_rad + a.offset_rad for a in self.actuators])
        self._p_low = np.minimum(lower, upper) - RANGE_MARGIN_RAD
        self._p_high = np.maximum(lower, upper) + RANGE_MARGIN_RAD
        self._messages = [
            can.Message(arbitration_id=a.servo_id, is_extended_id=False, data=bytearray(8), dlc=8)
            for a in self.actuators
        ]
        self.imu_mount = imu
        self._imu = ImuAssembler(imu.base_id) if imu is not None else None
        self.imu_sample: ImuSample | None = None
        self.imu_silent_cycles = 0

        # the latest accepted reply per servo (servo frame)
        self.position_rad = np.zeros(n)
        self.velocity_rad_s = np.zeros(n)
        self.torque_nm = np.zeros(n)
        self.state = np.full(n, -1)
        self.temperature_c = np.zeros(n)
        self.fresh = np.zeros(n, dtype=bool)  # replied this cycle
        self.ever_replied = np.zeros(n, dtype=bool)
        self.silent_cycles = np.zeros(n, dtype=np.int64)
        self.missing = np.zeros(n, dtype=np.int64)
        self.late = np.zeros(n, dtype=np.int64)
        self.duplicated = np.zeros(n, dtype=np.int64)
        self.malformed = np.zeros(n, dtype=np.int64)
        self.counters = BusCounters()
        self.malformed_reasons: dict[str, int] = {}
        self.faults: list[str] = []
        self.expect_enabled = False  # a disabled reply is then a fault

        self._awaiting = np.zeros(n, dtype=bool)
        self._imu_since_collect = False
        self._raw = np.zeros((n, 8), dtype=np.uint8)
        self._malformed_this_cycle = 0
        self._flood_cycles = 0
        self._faulted_servo = np.zeros(n, dtype=bool)
        self._imu_faulted = False
        self._flood_faulted = False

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
        self.counters.adjusted += int(np.count_nonzero(adjusted))
        self._drain_before_send()
        for message, frame in zip(self._messages, frames, strict=True):
            message.data[:] = frame.tobytes()
            self._send(message)
        self._awaiting[:] = True

    def send_special(self, frame: bytes) -> None:
        """Send a special frame (enable, disable, set zero, clear error) to every servo; each
        answers it like a command."""
        self._drain_before_send()
        for message in self._messages:
            message.data[:] = frame
            self._send(message)
        self._awaiting[:] = True

    def _send(self, message: can.Message) -> None:
        try:
            self.bus.send(message, timeout=0.0)
            self.counters.sent += 1
        except can.CanError:  # a full or broken bus: counted, the reply will be missing
            self.counters.tx_errors += 1

    def _drain_before_send(self) -> None:
        """Whatever arrived since the last deadline: late replies, duplicates, the IMU."""
        while True:
            message = self._recv(0.0)
            if message is None:
                return
            self._imu_since_collect |= self._classify(message, after_deadline=True)

    # ---- receive --------------------------------------------------------------------
    def collect(self, deadline_s: float | None) -> None:
        """Take replies until every servo answered or the monotonic ``deadline_s`` passed
        (``None``: only what has already arrived), then account for the cycle."""
        self.fresh[:] = False
        self._malformed_this_cycle = 0
        got_imu = self._imu_since_collect  # a sample completed while draining before the send
        self._imu_since_collect = False
        while True:
            timeout = 0.0 if deadline_s is None else max(deadline_s - time.monotonic(), 0.0)
            # the IMU streams at its own phase: its latest sample is taken, never waited for
            waiting = self._awaiting.any()
            if not waiting and deadline_s is not None:
                timeout = 0.0  # all in: only drain what is already queued
            message = self._recv(timeout)
            if message is None:
                break
            got_imu |= self._classify(message, after_deadline=False)
        self._decode_fresh()
        self._account(got_imu)

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except can.CanError:
            self.counters.tx_errors += 1
            return None

    def _classify(self, message: can.Message, after_deadline: bool) -> bool:
        """Sort one received frame; True when it completed an IMU sample."""
        self.counters.received += 1
        can_id = message.arbitration_id
        if message.is_error_frame or message.is_remote_frame or message.is_extended_id:
            self._malformed("frame_type")
            return False
        index = self._index_of_master.get(can_id)
        if index is not None:
            if message.dlc != 8:
                self._malformed("dlc", index)
            elif after_deadline and not self._awaiting[index] and not self.fresh[index]:
                self.late[index] += 1  # the answer to a command whose deadline had passed
                self.counters.late += 1
            elif self._awaiting[index]:
                self._raw[index] = np.frombuffer(bytes(message.data), dtype=np.uint8)
                self._awaiting[index] = False
                self.fresh[index] = True
            else:
                self.duplicated[index] += 1
                self.counters.duplicated += 1
            return False
        if self._imu is not None and 0 <= can_id - self._imu.base_id < IMU_FRAME_COUNT:
            try:
                sample = self._imu.feed(can_id, bytes(message.data))
            except FrameError as error:
                self._malformed(f"imu_{error.reason}")
                return False
            if sample is not None:
                self.imu_sample = sample
                self.counters.imu_samples += 1
                return True
            return False
        if can_id in self._command_ids:
            return False  # a command seen on a bus that echoes (another master): not ours to judge
        self._malformed("unknown_id")
        return False

    def _malformed(self, reason: str, index: int | None = None) -> None:
        self.counters.malformed += 1
        self._malformed_this_cycle += 1
        self.malformed_reasons[reason] = self.malformed_reasons.get(reason, 0) + 1
        if index is not None:
            self.malformed[index] += 1

    def _decode_fresh(self) -> None:
        if not self.fresh.any():
            return
        nibble, state, p, v, t, t_mos, _t_rotor = decode_reply_fields(self._raw, self.ranges)
        # one check per reason over all servos; a reply failing one is not believed
        for reason, bad in (
            ("id_mismatch", nibble != self._id_nibble),
            ("state", ~self._known_state[state & 0xF]),
            ("range", (p < self._p_low) | (p > self._p_high)),
        ):
            for i in np.flatnonzero(self.fresh & bad):
                self._malformed(reason, int(i))
            self.fresh &= ~bad
        rows = self.fresh
        self.position_rad[rows] = p[rows]
        self.velocity_rad_s[rows] = v[rows]
        self.torque_nm[rows] = t[rows]
        self.state[rows] = state[rows]
        self.temperature_c[rows] = t_mos[rows]
        self.ever_replied |= rows

    def _account(self, got_imu: bool) -> None:
        missed = self._awaiting.copy()
        self.missing[missed] += 1
        self.counters.missing += int(np.count_nonzero(missed))
        self._awaiting[:] = False
        self.silent_cycles[self.fresh] = 0
        self.silent_cycles[~self.fresh] += 1
        policy = self.policy
        silent = self.silent_cycles >= policy.silent_fault_cycles
        error = self.fresh & self._error_state[self.state & 0xF]
        disabled = self.fresh & (self.state == STATE_DISABLED) & self.expect_enabled
        for i in np.flatnonzero((silent | error | disabled) & ~self._faulted_servo):  # rare: a Python loop
            if silent[i]:
                reason = f"silent for {self.silent_cycles[i]} cycles"
            elif error[i]:
                reason = f"reports error 0x{self.state[i]:X} ({STATE_NAMES[int(self.state[i])]})"
            else:
                reason = "reports itself disabled"
            a = self.actuators[i]
            self._faulted_servo[i] = True
            self.faults.append(f"servo {a.joint} (bus {self.name}, id {a.servo_id}) {reason}")
        if self._imu is not None:
            self.imu_silent_cycles = 0 if got_imu else self.imu_silent_cycles + 1
            if not self._imu_faulted and self.imu_silent_cycles >= policy.imu_silent_fault_cycles:
                self._imu_faulted = True
                self.faults.append(f"IMU (bus {self.name}) silent for {self.imu_silent_cycles} cycles")
        if self._malformed_this_cycle > policy.flood_frames_per_cycle:
            self._flood_cycles += 1
        else:
            self._flood_cycles = 0
        if not self._flood_faulted and self._flood_cycles >= policy.flood_fault_cycles:
            self._flood_faulted = True
            self.faults.append(
                f"bus {self.name} floods malformed frames "
                f"({self._malformed_this_cycle} in the last cycle, {self._flood_cycles} cycles running)"
            )
