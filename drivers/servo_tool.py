"""Bring-up over one CAN bus, one servo at a time: what ``minihumanoid servo`` does.

Every action is a frame to one servo and its reply, in the MIT-mode protocol of
``mit_protocol.py``: ``scan`` and ``query`` send DISABLE (a servo answers with its state and
goes, or stays, limp: the one frame that is safe to send to a servo nobody knows),
``special`` sends ENABLE, DISABLE, SET_ZERO or CLEAR_ERROR, and ``move`` walks one joint from
where it is to a target within its limits at a bounded speed, then leaves it limp. The
caller owns the bus (``bus_lock.py``): nothing here runs beside a daemon.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import can

from minihumanoid.drivers.actuators import Actuator
from minihumanoid.drivers.mit_protocol import (
    DISABLE,
    ENABLE,
    FRAME_BYTES,
    MIT6_REPLY_BYTES,
    STATE_NAMES,
    STATE_UNREPORTED,
    FrameError,
    ServoCommand,
    ServoReply,
    encode_command,
    read_reply,
)
from minihumanoid.drivers.servo_models import ServoRanges

DEFAULT_TIMEOUT_S = 0.02  # a servo answers within its turnaround (~0.1 ms); a bus, a few ms
MOVE_RATE_HZ = 100.0  # commands a second during a move (the servo's watchdog is ~0.1 s)
HOLD_S = 0.5  # at the target before the joint is left limp


class NoAnswer(RuntimeError):
    """The servo sent no reply in time; the message names it."""


@dataclass(frozen=True)
class Answer:
    """A servo that answered: its id, the id it answered on and its reply (decoded with
    ``ranges`` when known, else only the raw frame)."""

    servo_id: int
    master_id: int
    data: bytes
    reply: ServoReply | None

    @property
    def state_name(self) -> str:
        if self.reply is not None:
            return self.reply.state_name
        if len(self.data) == MIT6_REPLY_BYTES:
            return "unreported"  # the 6-byte MIT layout carries no state
        return STATE_NAMES.get(self.data[0] >> 4, f"0x{self.data[0] >> 4:X}")


def _is_reply_of(message: can.Message, servo_id: int, master_id: int | None) -> bool:
    if message.is_extended_id or message.is_error_frame:
        return False
    if message.dlc == MIT6_REPLY_BYTES:  # the 6-byte MIT layout: the full id in byte 0
        elsewhere = master_id is not None and message.arbitration_id != master_id
        return message.arbitration_id != servo_id and not elsewhere and message.data[0] == servo_id & 0xFF
    if message.dlc != FRAME_BYTES:
        return False
    if message.arbitration_id == servo_id:
        return False  # a command, not a reply (another host, or an echo)
    if master_id is not None and message.arbitration_id != master_id:
        return False
    return message.data[0] & 0xF == servo_id & 0xF and message.data[0] >> 4 in STATE_NAMES


def exchange(
    bus: can.BusABC, servo_id: int, data: bytes, master_id: int | None, timeout_s: float
) -> can.Message | None:
    """Send ``data`` to ``servo_id`` and wait up to ``timeout_s`` for its reply (frames
    already waiting are stale and dropped first)."""
    while bus.recv(0.0) is not None:
        pass
    bus.send(can.Message(arbitration_id=servo_id, is_extended_id=False, data=data))
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        message = bus.recv(left)
        if message is not None and _is_reply_of(message, servo_id, master_id):
            return message
    return None


def _answer(message: can.Message, servo_id: int, ranges: ServoRanges | None) -> Answer:
    data = bytes(message.data)
    reply = None
    if ranges is not None:
        try:
            reply = read_reply(data, ranges, servo_id)
        except FrameError:
            reply = None
    return Answer(servo_id, message.arbitration_id, data, reply)


def scan(
    bus: can.BusABC,
    ids: Iterable[int],
    ranges_of: Callable[[int], ServoRanges | None],
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> list[Answer]:
    """The servos among ``ids`` that answer a DISABLE."""
    found = []
    for servo_id in ids:
        message = exchange(bus, servo_id, DISABLE, None, timeout_s)
        if message is not None:
            found.append(_answer(message, servo_id, ranges_of(servo_id)))
    return found


def special(
    bus: can.BusABC, actuator: Actuator, frame: bytes, timeout_s: float = DEFAULT_TIMEOUT_S
) -> Answer:
    """One special frame (or DISABLE as a query) to ``actuator``'s servo; its reply."""
    message = exchange(bus, actuator.servo_id, frame, actuator.master_id, timeout_s)
    if message is None:
        raise NoAnswer(
            f"{actuator.joint} (servo 0x{actuator.servo_id:X}) did not answer on 0x{actuator.master_id:X} "
            f"within {timeout_s * 1e3:.0f} ms"
        )
    return _answer(message, actuator.servo_id, actuator.ranges)


def joint_angle_rad(actuator: Actuator, servo_angle_rad: float) -> float:
    """The joint angle of a servo angle (servo = direction * joint + offset)."""
    return (servo_angle_rad - actuator.offset_rad) / actuator.direction


def check_target(actuator: Actuator, target_rad: float) -> None:
    """ValueError unless ``target_rad`` is a finite joint angle within the joint's limits."""
    if not math.isfinite(target_rad):
        raise ValueError(f"{actuator.joint}: the target must be finite, got {target_rad!r}")
    if not actuator.lower_rad <= target_rad <= actuator.upper_rad:
        raise ValueError(
            f"{actuator.joint}: {target_rad:g} rad is outside its limits "
            f"[{actuator.lower_rad:.3f}, {actuator.upper_rad:.3f}] rad"
        )


def move(
    bus: can.BusABC,
    actuator: Actuator,
    target_rad: float,
    speed_rad_s: float,
    stiffness: float = 0.5,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    progress: Callable[[float, float], None] | None = None,
) -> tuple[float, float]:
    """ENABLE, then the joint from its measured angle to ``target_rad`` (joint frame,
    within the limits) at ``speed_rad_s``, with ``stiffness`` times the table's gains; held
    ``HOLD_S``; then DISABLE, limp. Returns (the joint angle measured at the target before
    the release, the largest |commanded - measured| on the way). ``progress(commanded,
    measured)`` is called at each command. Any missing reply stops the move (DISABLE)."""
    check_target(actuator, target_rad)
    if not (0.0 < speed_rad_s <= 2.0):
        raise ValueError(f"speed {speed_rad_s:g} rad/s: must be within (0, 2]")
    if not (0.0 < stiffness <= 1.0):
        raise ValueError(f"stiffness {stiffness:g}: must be within (0, 1] of the table's gains")
    try:
        start = special(bus, actuator, ENABLE, timeout_s)  # (inside: a lost reply still ends limp)
        if start.reply is None:
            raise NoAnswer(f"{actuator.joint}: its reply does not decode ({start.data.hex()})")
        q0 = joint_angle_rad(actuator, start.reply.p_rad)
        if not actuator.lower_rad <= q0 <= actuator.upper_rad:  # every command between q0 and the target
            raise ValueError(
                f"{actuator.joint}: it measures {q0:.3f} rad, outside its limits "
                f"[{actuator.lower_rad:.3f}, {actuator.upper_rad:.3f}] rad (a wrong zero?); not moved"
            )
        kp, kd = actuator.kp * stiffness, actuator.kd * max(stiffness, 0.5)
        period_s = 1.0 / MOVE_RATE_HZ
        ramp_s = abs(target_rad - q0) / speed_rad_s
        ticks = int(math.ceil((ramp_s + HOLD_S) / period_s))
        measured, worst = q0, 0.0
        next_s = time.monotonic()
        for k in range(1, ticks + 1):
            fraction = min(1.0, k * period_s / ramp_s) if ramp_s > 0 else 1.0
            commanded = q0 + (target_rad - q0) * fraction
            p_servo = actuator.direction * commanded + actuator.offset_rad
            data, _ = encode_command(ServoCommand(p_servo, 0.0, kp, kd, 0.0), actuator.ranges)
            message = exchange(bus, actuator.servo_id, data, actuator.master_id, timeout_s)
            if message is None:
                raise NoAnswer(f"{actuator.joint}: no reply during the move (at {commanded:.3f} rad)")
            answer = _answer(message, actuator.servo_id, actuator.ranges)
            # (a 6-byte MIT reply reports no state: that it answered is all it says)
            if answer.reply is None or answer.reply.state not in (0x1, STATE_UNREPORTED):
                raise NoAnswer(f"{actuator.joint}: the servo reports {answer.state_name} during the move")
            measured = joint_angle_rad(actuator, answer.reply.p_rad)
            worst = max(worst, abs(commanded - measured))
            if progress is not None:
                progress(commanded, measured)
            next_s += period_s
            time.sleep(max(0.0, next_s - time.monotonic()))
        return measured, worst
    finally:
        release(bus, actuator, timeout_s)  # limp, whatever happened


def release(
    bus: can.BusABC, actuator: Actuator, timeout_s: float = DEFAULT_TIMEOUT_S, tries: int = 5
) -> None:
    """DISABLE until the servo confirms it (its reply says disabled; a servo whose 6-byte
    MIT reply reports no state: that it answered the DISABLE), ``tries`` times at most;
    NoAnswer when it never did (the servo may still be enabled: its watchdog remains)."""
    for _ in range(tries):
        try:
            message = exchange(bus, actuator.servo_id, DISABLE, actuator.master_id, timeout_s)
        except can.CanError:
            continue
        if message is None:
            continue
        if len(message.data) == MIT6_REPLY_BYTES or message.data[0] >> 4 == 0x0:
            return
    raise NoAnswer(f"{actuator.joint}: DISABLE not confirmed after {tries} tries; it may still be enabled")
