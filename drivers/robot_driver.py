"""The whole robot over its CAN buses, in joint terms: joint targets out, joint states and
the IMU in. Converts between joint and servo frames with the actuator table
(servo angle = direction * joint angle + offset) and fans out to one ``ServoBus`` per bus.

Opening buses goes through ``can.Bus(**settings)`` with python-can's own settings
(interface, channel, bitrate, fd, ...), so any python-can interface works.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable, Mapping
from typing import Any

import can
import numpy as np

from minihumanoid.drivers import servo_pass
from minihumanoid.drivers.actuators import ActuatorTable
from minihumanoid.drivers.faults import Fault
from minihumanoid.drivers.imu_frame import ImuSample
from minihumanoid.drivers.mit_protocol import FRAME_BYTES, TORQUE_MOVES, encode_command_rows
from minihumanoid.drivers.servo_bus import STATE_DISABLED, STATE_ENABLED, BusPolicy, ServoArrays, ServoBus

COMMAND_FIELDS = ("q", "dq", "kp", "kd", "tau_ff")  # the rows of a cycle's commands


class BusOpenError(RuntimeError):
    """A bus python-can could not open; the message names the bus and its settings."""


def _fix_for(settings: Mapping[str, Any], exc: BaseException) -> str:
    """What to do about a bus that would not open, when the error says (SocketCAN's; a
    serial adapter's without pyserial)."""
    if "serial module is not installed" in str(exc):  # python-can's slcan, serial, ...
        return "; python-can's serial adapters need pyserial: `pip install pyserial`"
    if settings.get("interface") != "socketcan":
        return ""
    channel = settings.get("channel")
    bitrate = settings.get("bitrate", 1_000_000)
    code = getattr(exc, "errno", None) or getattr(exc.__cause__, "errno", None)
    if code == errno.EAFNOSUPPORT:
        return "; the kernel has no SocketCAN: load it with `modprobe can_raw` (and your adapter's driver)"
    if code == errno.ENODEV or "No such device" in str(exc):
        return f"; no interface {channel}: is the adapter plugged in? (`ip link show {channel}`)"
    if code == errno.ENETDOWN or "Network is down" in str(exc):
        return f"; {channel} is down: `ip link set {channel} up type can bitrate {bitrate}`"
    return ""


def open_bus(name: str, settings: Mapping[str, Any]) -> can.BusABC:
    """``can.Bus(**settings)`` with an error that names the bus (and the fix, when known)."""
    try:
        return can.Bus(**dict(settings))
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        shown = ", ".join(f"{k}={v!r}" for k, v in settings.items())
        message = " ".join(str(exc).split())
        raise BusOpenError(f"bus {name} ({shown}): {message}{_fix_for(settings, exc)}") from exc


class RobotDriver:
    """Joint-level exchange over every bus of an actuator table (resolved to the robot)."""

    def __init__(
        self,
        table: ActuatorTable,
        buses: Mapping[str, can.BusABC],
        policy: BusPolicy | None = None,
        clock: Callable[[], float] = time.monotonic,
        compiled: bool = True,
    ) -> None:
        """``clock``: seconds, for the silence and stall rules (a lockstep passes its own);
        ``compiled``: the compiled per-cycle pass when there is one (False: numpy's)."""
        self.table = table
        self.clock = clock
        self.n_joints = len(table.actuators)
        self.policy = policy or BusPolicy()
        # every servo of every bus in one block, bus after bus: one numpy pass per cycle
        # encodes, decodes and checks them all; each bus works on its view of the block
        on_bus = {name: table.on_bus(name) for name in table.bus_names}
        self.servos = ServoArrays([a for name in table.bus_names for a in on_bus[name]], compiled=compiled)
        self.buses: list[ServoBus] = []
        self._rows: list[slice] = []
        self._bus_of_servo: list[tuple[ServoBus, int]] = []
        start = 0
        for name in table.bus_names:
            if name not in buses:
                raise BusOpenError(f"bus {name}: used by the actuator table but not opened")
            imu = table.imu if table.imu is not None and table.imu.bus == name else None
            block = self.servos.block(start, on_bus[name])
            bus = ServoBus(name, buses[name], on_bus[name], imu, self.policy, servos=block, clock=clock)
            self.buses.append(bus)
            self._rows.append(slice(start, start + len(on_bus[name])))
            self._bus_of_servo += [(bus, i) for i in range(len(on_bus[name]))]
            start += len(on_bus[name])
        self.servos.set_buses(self._rows)
        self._servo_buses = [k for k, rows in enumerate(self._rows) if rows.stop > rows.start]
        self._sent = False  # a frame went out since the last collect (a reply is owed)
        self._owed = False  # ... before the last collect: its replies were due in it
        self._begun = False  # the next collect's receive already begun (take_early)
        # joint order <-> block order
        self._order = np.concatenate([table.joint_indices(name) for name in table.bus_names]).astype(np.intp)
        self._row_of_joint = np.argsort(self._order)
        direction = np.array([a.direction for a in table.actuators], dtype=float)
        offset = np.array([a.offset_rad for a in table.actuators])
        self.direction, self.offset_rad = direction, offset
        self._row_offset = offset[self._order]
        # the command rows' joint -> servo factor: the direction for q, dq and tau_ff, 1 for the gains
        self._row_frame = np.ones((len(COMMAND_FIELDS), self.n_joints))
        self._row_frame[[0, 1, 4]] = direction[self._order]
        self.kp = np.array([a.kp for a in table.actuators])
        self.kd = np.array([a.kd for a in table.actuators])
        # a cycle's commands as the caller gives them (joint frame and order), then per servo
        self.command_rows = np.zeros((len(COMMAND_FIELDS), self.n_joints))
        self._commands = np.zeros((len(COMMAND_FIELDS), self.n_joints))  # servo frame, block order
        self._frames = np.zeros((self.n_joints, FRAME_BYTES), dtype=np.uint8)
        self._adjusted = np.zeros(self.n_joints, dtype=bool)
        self._q, self._dq, self._tau = (np.zeros(self.n_joints) for _ in range(3))
        # the last gate: no q target beyond a joint's limits (URDF) ever goes out
        self.lower_rad = np.array([a.lower_rad for a in table.actuators])
        self.upper_rad = np.array([a.upper_rad for a in table.actuators])
        self._row_lower, self._row_upper = self.lower_rad[self._order], self.upper_rad[self._order]
        self.clamped = 0  # q targets clamped to a limit, in all
        self.last_clamped: tuple[str, float] | None = None  # the last clamped joint and its target
        self._imu_bus = next((b for b in self.buses if b.imu_mount is not None), None)
        self.compiled = self._compiled_pass() if self.servos.compiled is not None else None

    def _compiled_pass(self) -> servo_pass.CommandPass:
        ranges, s = self.servos.ranges._cmd, self.servos
        tables = {
            "joint_rows": self.command_rows,
            "kp": self.kp,
            "kd": self.kd,
            "lower_rad": self.lower_rad,
            "upper_rad": self.upper_rad,
            "order": self._order.astype(np.int64),
            "row_frame": self._row_frame,
            "row_offset": self._row_offset,
            "lo64": np.ascontiguousarray(ranges.lo64),
            "hi64": np.ascontiguousarray(ranges.hi64),
            "lo32": np.ascontiguousarray(ranges.lo32),
            "span32": np.ascontiguousarray(ranges.span32),
            "steps32": np.ascontiguousarray(ranges.steps32.ravel()),
            "torque_moves": TORQUE_MOVES,
            "rows": self._commands,
            "frames": self._frames,
            "adjusted": self._adjusted,
            "row_of_joint": self._row_of_joint.astype(np.int64),
            "offset_rad": self.offset_rad,
            "direction": self.direction,
            "position": s.position_rad,
            "velocity": s.velocity_rad_s,
            "torque": s.torque_nm,
            "q": self._q,
            "dq": self._dq,
            "tau": self._tau,
        }
        return servo_pass.CommandPass(servo_pass.library(), self.n_joints, tables)

    # ---- per cycle --------------------------------------------------------------------
    def send_targets(
        self,
        q_rad: np.ndarray,
        dq_rad_s: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff_nm: np.ndarray,
    ) -> None:
        """One command per joint (joint frame, robot joint order; a scalar: one for all).
        Checks every value is finite before anything is sent on any bus."""
        n = self.n_joints
        fields = (q_rad, dq_rad_s, kp, kd, tau_ff_nm)
        for name, row, values in zip(
            COMMAND_FIELDS, self.command_rows, fields, strict=True
        ):  # pragma: no mutate (strict)
            try:  # one value per joint, or one for all; numbers only (no complex, no text)
                np.copyto(row, values)
            except TypeError:
                kind = np.asarray(values).dtype
                raise ValueError(f"{name} must be real numbers, got {kind}; nothing sent") from None
            except ValueError:
                shape = np.shape(values)
                raise ValueError(f"{name} must have {n} values, got shape {shape}; nothing sent") from None
        self.send_rows()

    def fill_command_rows(
        self,
        q_cmd: np.ndarray,
        last_q: np.ndarray | None,
        period_s: float,
        kp_scale: float,
        kd_scale: float,
        keep_velocity: bool = False,
    ) -> None:
        """``command_rows`` for joint targets (joint frame and order): the velocity row the
        targets' rate since ``last_q`` over ``period_s`` (None: zero; ``keep_velocity``: the
        row as it was last sent), the table's gains scaled, no feed-forward torque. Compiled
        (``servo_pass.CommandPass.fill_rows``), or numpy's, element for element the same."""
        velocity = 0 if last_q is None else 1 if keep_velocity else 2
        if self.compiled is not None:
            self.compiled.fill_rows(q_cmd, last_q, period_s, kp_scale, kd_scale, velocity)
            return
        q, dq, kp, kd, tau_ff = self.command_rows  # filled in place: nothing allocated
        np.copyto(q, q_cmd)
        if velocity == 0:
            dq.fill(0.0)
        elif velocity == 2:
            np.subtract(q, last_q, out=dq)
            dq /= period_s
        np.multiply(self.kp, kp_scale, out=kp)
        np.multiply(self.kd, kd_scale, out=kd)
        tau_ff.fill(0.0)

    def send_rows(self) -> None:
        """Send what ``command_rows`` holds (rows q, dq, kp, kd, tau_ff; joint frame and
        order: a caller may fill it in place). The last gate: a q target beyond its joint's
        limits is clamped to the limit (counted in ``clamped``, the last in ``last_clamped``);
        ValueError naming the joint, and nothing sent, if a value is not finite."""
        rows = self._commands
        if self.compiled is not None:
            not_finite, n_adjusted, n_clamped, first = self.compiled.encode()
            frames, adjusted = self._frames, self._adjusted
        else:  # the numpy path (no compiler), the compiled pass's reference
            q = self.command_rows[0]
            beyond = np.isfinite(q) & ((q < self.lower_rad) | (q > self.upper_rad))  # (the rest: below)
            n_clamped = int(np.count_nonzero(beyond))
            first = int(np.flatnonzero(beyond)[0]) if n_clamped else -1
            np.take(self.command_rows, self._order, axis=1, out=rows)
            if n_clamped:
                within = np.minimum(np.maximum(rows[0], self._row_lower), self._row_upper)
                np.copyto(rows[0], within, where=np.isfinite(rows[0]))
            rows *= self._row_frame  # q, dq, tau_ff: joint frame -> servo frame (gains as they are)
            rows[0] += self._row_offset
            finite = np.isfinite(rows)
            not_finite = -1 if finite.all() else int(np.flatnonzero(~finite)[0])
            if not_finite < 0:
                frames, adjusted = encode_command_rows(rows, self.servos.ranges)
                n_adjusted = int(np.count_nonzero(adjusted))
        if not_finite >= 0:
            field, row = divmod(not_finite, self.n_joints)
            joint = self.servos.actuators[row].joint
            raise ValueError(f"{COMMAND_FIELDS[field]}[{joint}] is not finite; nothing sent")
        if n_clamped:  # rare: the safety filter keeps the walk within the limits
            self.clamped += n_clamped
            self.last_clamped = (self.table.actuators[first].joint, float(self.command_rows[0][first]))
        for bus, block in zip(self.buses, self._rows, strict=True):  # pragma: no mutate (strict)
            bus.send_frames(frames[block], int(np.count_nonzero(adjusted[block])) if n_adjusted else 0)
        self._sent = True

    def send_special(self, frame: bytes) -> None:
        """A special frame (enable, disable, ...) to every servo on every bus."""
        for bus in self.buses:
            bus.send_special(frame)
        self._sent = True

    def take_early(self) -> None:
        """Begin the next collect ahead of its deadline: the frames that have already
        arrived taken off every bus (stored raw, on time: they came before the deadline), so
        that ``collect`` at the deadline only waits for the rest, decodes and accounts. The
        same frames, sorted by the same rules, as one ``collect`` would take; a second call
        before the collect takes what arrived since (``realtime.prewarm_us``'s wake-up)."""
        if not self._begun:
            self._begin()
        for bus in self.buses:
            bus.take_more(None)

    def _begin(self) -> None:
        self.servos.begin_replies()  # once for the block of every bus
        self._owed, self._sent = self._sent, False
        self._begun = True
        for bus in self.buses:
            bus.begin_take()

    def collect(self, deadline_s: float | None) -> None:
        """Replies of every bus until the monotonic deadline (``None``: what has arrived;
        after ``take_early``: the rest), then every servo decoded and checked at once."""
        if not self._begun:
            self._begin()
        self._begun = False
        for bus in self.buses:
            bus.take_more(deadline_s)
        for row, reason in self.servos.decode_fresh():
            bus, index = self._bus_of_servo[row]
            bus.reject([(index, reason)])
        now_s = self.clock()
        for row, code, reason in self.servos.account(now_s, self.policy):
            bus, index = self._bus_of_servo[row]
            bus.latch([(index, code, reason)])
        for bus in self.buses:  # each bus lists its servos' faults before its own (as alone)
            bus.account(now_s)

    def expect_enabled(self, enabled: bool) -> None:
        """From now on a servo reporting itself disabled is (or is no longer) a fault."""
        for bus in self.buses:
            bus.expect_enabled = enabled

    # ---- state ------------------------------------------------------------------------
    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Latest accepted (q, dq, tau) per joint, joint frame."""
        if self.compiled is not None:
            self.compiled.joint_state()
            return self._q.copy(), self._dq.copy(), self._tau.copy()
        rows, s = self._row_of_joint, self.servos
        p, v, t = s.position_rad[rows], s.velocity_rad_s[rows], s.torque_nm[rows]
        return (p - self.offset_rad) * self.direction, v * self.direction, t * self.direction

    def all_replied(self) -> bool:
        return bool(self.servos.ever_replied.all())

    def every_bus_heard(self) -> bool:
        """Whether a servo of every bus replied in the last collect (on time or late) to
        what was sent before it: a bus none of whose servos did is quiet — one cycle of that
        is a lost batch, a few are a stall. True when nothing was sent (nothing was owed)."""
        if not self._owed:
            return True
        # (the accounting of the collect marked each bus; ~0.3 µs for three, where a numpy
        # reduction over the replies costs ~3)
        return all(self.servos.bus_heard(k) for k in self._servo_buses)

    def all_enabled(self) -> bool:
        return bool(np.all(self.servos.state == STATE_ENABLED))

    def confirmed_disabled(self) -> np.ndarray:
        """Which servos' reply this cycle says they are disabled (after a DISABLE), block order."""
        return self.servos.fresh & (self.servos.state == STATE_DISABLED)

    @property
    def imu(self) -> ImuSample | None:
        return None if self._imu_bus is None else self._imu_bus.imu_sample

    def take_can_ns(self) -> int:
        """Time spent inside python-can's send and recv on every bus since the last call."""
        total = 0
        for bus in self.buses:
            total += bus.can_ns
            bus.can_ns = 0
        return total

    def stalls_over(self) -> list:
        """The stalls (every servo of a bus silent at once) that ended since the last call."""
        out: list = []
        for bus in self.buses:
            if bus.stalls_over:  # (rare: the loop asks every cycle)
                out += bus.stalls_over
                bus.stalls_over.clear()
        return out

    @property
    def faults(self) -> list[Fault]:
        """Every latched fault of every bus (never cleared), each with its code."""
        return [fault for bus in self.buses for fault in bus.faults]
