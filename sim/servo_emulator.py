"""Emulated servos and IMU (DESIGN §8, §9): the PyBullet robot as the host sees a real one,
through the CAN protocol of ``minihumanoid.drivers`` on any python-can bus.

Each servo runs the MIT-mode law every physics step,
``tau = kp (p - theta) + kd (v - omega) + t_ff``, clipped to its torque limit, on its own
encoder reading (quantised to ``encoder_counts_per_rev``). A command takes effect
``command_latency_s`` after it is received. Every received frame is answered with the
servo's state at that moment (the Damiao reply), special frames included. The servo-side
watchdog: no valid command for ``watchdog_s`` -> kp = 0 (zero gains) with ``watchdog_kd``
of damping and no feed-forward, until the next valid command.

A disabled servo (or one in an error state) produces no torque. Faults can be injected
(``inject``) to test the host: a servo going silent, a servo reporting an error code, a
bus flooded with malformed frames, an IMU going silent.
"""

from __future__ import annotations

import math
import select
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import can
import numpy as np

from minihumanoid.drivers import servo_pass
from minihumanoid.drivers.actuators import ActuatorTable
from minihumanoid.drivers.echo_filter import drop_own_frames
from minihumanoid.drivers.imu_frame import IMU_FRAME_COUNT, ImuSample, encode_imu
from minihumanoid.drivers.mit_protocol import (
    CLEAR_ERROR,
    DISABLE,
    ENABLE,
    SET_ZERO,
    SPECIAL_FRAMES,
    RangeArrays,
    decode_command_fields,
    encode_replies,
    mit6_from_damiao,
)
from minihumanoid.drivers.servo_models import ReplyLayout
from minihumanoid.sim.faults import FAULT_KINDS, InjectedFault, target_problem
from minihumanoid.sim.pybullet_robot import PyBulletRobot

STATE_DISABLED, STATE_ENABLED = 0, 1


@dataclass(frozen=True)
class ServoEmulation:
    command_latency_s: float = 0.5e-3
    encoder_counts_per_rev: int = 16384  # 14-bit absolute encoder
    watchdog_s: float = 0.1
    watchdog_kd: float = 0.2  # Nm s/rad of damping once the watchdog has tripped
    temperature_c: float = 35.0
    flood_frames_per_cycle: int = 20
    turnaround_s: float = 0.25e-3  # from the first frame of a burst to the replies (hil)


def _bus_fds(buses: Mapping[str, can.BusABC]) -> list[int] | None:
    """Every bus's file descriptor, or None when one has none (python-can's ``virtual``)."""
    fds = []
    for bus in buses.values():
        try:
            fd = bus.fileno()
        except NotImplementedError:
            return None
        if fd < 0:
            return None
        fds.append(fd)
    return fds


class EmulatedRobot:
    """Servos + IMU of ``table`` on ``buses`` (bus name -> the simulator's end of it),
    moving the PyBullet robot ``physics``."""

    def __init__(
        self,
        table: ActuatorTable,
        buses: Mapping[str, can.BusABC],
        physics: PyBulletRobot,
        emulation: ServoEmulation | None = None,
    ) -> None:
        self.table = table
        self.physics = physics
        self.emulation = emulation or ServoEmulation()
        actuators = table.actuators
        n = len(actuators)
        self.buses = dict(buses)
        self.joint_names = tuple(a.joint for a in actuators)
        self._joint_of = {(a.bus, a.servo_id): i for i, a in enumerate(actuators)}
        self._master_id = np.array([a.master_id for a in actuators])
        self._servo_nibble = np.array([a.servo_id & 0xF for a in actuators])
        self._bus_of = [a.bus for a in actuators]
        self.ranges = RangeArrays.from_ranges([a.ranges for a in actuators])
        lib = servo_pass.library()
        # the compiled encode and decode (None: numpy's, the same maths)
        self._pass = servo_pass.EmulatorPass(lib, self.ranges) if lib is not None else None
        if self._pass is not None:
            self._pass.nibble[:] = self._servo_nibble
        self._command_rows = (
            self._pass.command_frames if self._pass else np.zeros((len(actuators), 8), dtype=np.uint8)
        )
        self.direction = np.array([a.direction for a in actuators], dtype=float)
        self.offset_rad = np.array([a.offset_rad for a in actuators])
        self.torque_limit_nm = np.array([a.torque_limit_nm for a in actuators])
        self._negative_torque_limit_nm = -self.torque_limit_nm
        self.encoder_step_rad = 2.0 * math.pi / self.emulation.encoder_counts_per_rev

        # servo state (servo frame)
        self.state = np.full(n, STATE_DISABLED)
        self.kp = np.zeros(n)
        self.kd = np.zeros(n)
        self.p_target = np.zeros(n)
        self.v_target = np.zeros(n)
        self.t_ff = np.zeros(n)
        self.zero_offset = np.zeros(n)  # set by SET_ZERO
        self.last_command_s = np.full(n, -math.inf)
        self.watchdog_tripped = np.zeros(n, dtype=bool)
        # commands in flight, a batch per receive: (apply at, joints, their p v kp kd t rows)
        self._pending: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._targets = (self.p_target, self.v_target, self.kp, self.kd, self.t_ff)
        self.frames_received = 0
        self.torque_nm = np.zeros(n)
        self._oldest_command_s = -math.inf  # min(last_command_s): the watchdog checks one number
        self._reading: tuple[float, np.ndarray, np.ndarray] | None = None  # (t_s, theta, omega)

        self._faults: list[InjectedFault] = []
        self.silent = np.zeros(n, dtype=bool)
        self.forced_state = np.full(n, -1)
        self.imu_silent = False
        self._flooding: set[str] = set()
        self._imu_sequence = 0
        # the base velocity and simulated time at the last sample, and the acceleration it gave
        self._previous_base_velocity: tuple[float, np.ndarray] | None = None
        self._acceleration = np.zeros(3)
        self._imu_bus = self.buses[table.imu.bus] if table.imu is not None else None
        # a servo of a 6-byte MIT model answers in its layout (the same values: mit6_from_damiao)
        self._short_reply = [a.ranges.reply_layout == ReplyLayout.MIT_6 for a in actuators]
        self._reply_messages = [
            can.Message(arbitration_id=a.master_id, is_extended_id=False, dlc=6 if short else 8)
            for a, short in zip(actuators, self._short_reply, strict=True)
        ]
        self._reply_buses = [self.buses[a.bus] for a in actuators]
        base_id = table.imu.base_id if table.imu is not None else 0
        self._imu_messages = [
            can.Message(arbitration_id=base_id + i, is_extended_id=False, dlc=8)
            for i in range(IMU_FRAME_COUNT)
        ]
        # what this robot sends (replies, IMU, flood frames) echoed back on udp_multicast (in
        # the private network namespace that bus needs, DESIGN §12):
        # dropped in the kernel, and a step with nothing to read costs one select()
        for bus_name, bus in self.buses.items():
            own = {a.master_id for a in actuators if a.bus == bus_name}
            own |= {0x7F0 - k for k in range(1, self.emulation.flood_frames_per_cycle, 2)}
            if table.imu is not None and table.imu.bus == bus_name:
                own |= set(range(table.imu.base_id, table.imu.base_id + IMU_FRAME_COUNT))
            drop_own_frames(bus, own)
        self._fds = _bus_fds(self.buses)

    # ---- fault injection --------------------------------------------------------------
    def inject(self, fault: InjectedFault) -> None:
        if fault.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {fault.kind!r}; known: {', '.join(FAULT_KINDS)}")
        problem = target_problem(fault, self.joint_names, tuple(self.buses))
        if problem:
            raise ValueError(problem)
        self._faults.append(fault)

    def _activate_faults(self) -> None:
        now = self.physics.t_s
        for fault in [f for f in self._faults if f.t_s <= now]:
            self._faults.remove(fault)
            if fault.kind == "servo_silent":
                self.silent[self.joint_names.index(fault.target)] = True
            elif fault.kind == "servo_error":
                self.forced_state[self.joint_names.index(fault.target)] = fault.code
            elif fault.kind == "bus_flood":
                self._flooding.add(fault.target)
            else:
                self.imu_silent = True

    # ---- CAN side ----------------------------------------------------------------------
    def receive(self) -> None:
        """Handle every frame waiting on every bus: commands, special frames; answer each."""
        now = self.physics.t_s
        self._activate_faults()
        theta = omega = None  # read only when a frame needs an answer
        answered: list[int] = []
        commanded: list[int] = []
        buses = self.buses.items()
        if self._fds is not None:  # only the buses with something to read
            ready = set(select.select(self._fds, [], [], 0.0)[0])
            buses = [
                (name, bus)
                for (name, bus), fd in zip(self.buses.items(), self._fds, strict=True)
                if fd in ready
            ]
        for bus_name, bus in buses:
            while (message := bus.recv(0.0)) is not None:
                joint = self._joint_of.get((bus_name, message.arbitration_id))
                if joint is None or message.dlc != 8 or message.is_extended_id:
                    continue  # replies of other servos, the IMU, garbage: a servo ignores them
                self.frames_received += 1
                if self.silent[joint]:
                    continue
                data = bytes(message.data)
                if theta is None:
                    theta, omega = self._encoder()
                special = SPECIAL_FRAMES.get(data)
                if special is not None:
                    self._special(joint, data, theta)
                else:  # decoded below, every servo's in one pass
                    self._command_rows[joint] = np.frombuffer(data, dtype=np.uint8)
                    commanded.append(joint)
                    self.last_command_s[joint] = now
                answered.append(joint)
        if commanded:
            if self._pass is not None:
                self._pass.decode_commands()
                values = self._pass.command_values
            else:
                values = np.array(decode_command_fields(self._command_rows, self.ranges))
            joints = np.array(commanded)  # (a servo commanded twice in one step takes the last)
            self._pending.append((now + self.emulation.command_latency_s, joints, values[:, joints]))
        if answered:
            self._oldest_command_s = float(self.last_command_s.min())
            # one reply per servo however many of its frames were waiting: a backlog (the
            # simulator stopped while the host sent on) is answered at once, not frame by frame
            self._reply(np.unique(np.array(answered)), theta, omega)
        for bus_name in self._flooding:
            self._flood(self.buses[bus_name])

    def serve(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for a frame on any bus and handle what has come, a
        burst at a time: a servo answers within its turnaround time, not at the next
        physics step. Without file descriptors (python-can ``virtual``), sleep."""
        if self._fds is None:
            time.sleep(timeout_s)
        elif select.select(self._fds, [], [], timeout_s)[0]:
            # the host's commands come as a burst (18 frames over a few hundred us): wait
            # for the rest of it, as the frames of a real bus take ~135 us each on the wire,
            # and answer them together (one decode and one encode for all, not one per frame)
            time.sleep(min(self.emulation.turnaround_s, timeout_s))
            self.receive()

    def _special(self, joint: int, data: bytes, theta: np.ndarray) -> None:
        if data == ENABLE and self.state[joint] == STATE_DISABLED:
            self.state[joint] = STATE_ENABLED
            self.kp[joint] = self.kd[joint] = self.t_ff[joint] = 0.0  # MIT servos enable with no gains
        elif data == DISABLE:
            self.state[joint] = STATE_DISABLED
        elif data == SET_ZERO:
            self.zero_offset[joint] += theta[joint]
            self._reading = None  # the encoder now reads from the new zero
        elif data == CLEAR_ERROR and self.state[joint] not in (STATE_DISABLED, STATE_ENABLED):
            self.state[joint] = STATE_DISABLED
        self.last_command_s[joint] = self.physics.t_s

    def _reply(self, joints: np.ndarray, theta: np.ndarray, omega: np.ndarray) -> None:
        # encoding every servo's reply is one numpy pass; only those addressed are sent
        state = np.where(self.forced_state >= 0, self.forced_state, self.state)
        temperature = self.emulation.temperature_c
        fast = self._pass
        if fast is not None:
            np.copyto(fast.state, state)
            for row, values in zip(fast.reply_values[:3], (theta, omega, self.torque_nm), strict=True):
                np.copyto(row, values)
            fast.reply_values[3:] = temperature
        if fast is not None and fast.encode_replies():
            data = fast.reply_frames.tobytes()
        else:  # numpy's (no compiler), which also names a value it cannot encode
            frames = encode_replies(
                self._servo_nibble, state, theta, omega, self.torque_nm, temperature, temperature, self.ranges
            )
            data = frames.tobytes()
        for joint in joints.tolist():
            message = self._reply_messages[joint]  # python-can encodes it within send: reusable
            frame = data[8 * joint : 8 * joint + 8]  # bytes: the virtual bus copies them cheaply
            if self._short_reply[joint]:
                frame = mit6_from_damiao(frame, self.table.actuators[joint].servo_id)
            message.data = frame
            self._reply_buses[joint].send(message)

    def _flood(self, bus: can.BusABC) -> None:
        """Frames a host must reject: wrong DLC on a master id, ids nobody owns."""
        for k in range(self.emulation.flood_frames_per_cycle):
            if k % 2:
                message = can.Message(arbitration_id=0x7F0 - k, is_extended_id=False, data=bytes(8))
            else:
                message = can.Message(
                    arbitration_id=int(self._master_id[0]), is_extended_id=False, data=b"\x01"
                )
            bus.send(message)

    def send_imu(self) -> None:
        """One IMU sample (three frames) of the pelvis: orientation, body rates, specific force."""
        if self._imu_bus is None or self.imu_silent:
            return
        _, orientation = self.physics.base_pose()
        linear, angular = self.physics.base_velocity()
        rotation = self.physics.rotation_matrix(orientation)
        now_s = self.physics.t_s
        previous = self._previous_base_velocity
        # the mean acceleration since the last sample (the IMU's own filter would smooth more);
        # a sample with no physics step since the last one (a simulator behind the wall clock,
        # whose IMU keeps reporting) repeats it
        if previous is not None and now_s > previous[0]:
            self._acceleration = (linear - previous[1]) / (now_s - previous[0])
        self._previous_base_velocity = (now_s, linear)
        acceleration = self._acceleration
        gravity = np.array([0.0, 0.0, -self.physics.params.gravity_m_s2])
        # unchecked: encode_imu refuses a non-finite value (PyBullet's, if it ever blew up)
        sample = ImuSample.decoded(
            orientation, rotation.T @ angular, rotation.T @ (acceleration - gravity), self._imu_sequence, 0
        )
        self._imu_sequence = (self._imu_sequence + 1) & 0xFF
        for message, (_, data) in zip(
            self._imu_messages, encode_imu(sample, self.table.imu.base_id), strict=True
        ):
            message.data = data
            self._imu_bus.send(message)

    # ---- physics side ------------------------------------------------------------------
    def _encoder(self) -> tuple[np.ndarray, np.ndarray]:
        """Servo-frame angle (quantised encoder, minus the set zero) and rate; read once per
        physics step (a reply and the next step's servo law see the same reading)."""
        now = self.physics.t_s
        if self._reading is not None and self._reading[0] == now:
            return self._reading[1], self._reading[2]
        theta_joint, omega_joint = self.physics.joint_state()
        theta = self.direction * theta_joint + self.offset_rad - self.zero_offset
        theta = np.round(theta / self.encoder_step_rad) * self.encoder_step_rad
        omega = self.direction * omega_joint
        self._reading = (now, theta, omega)
        return theta, omega

    def _trip_watchdogs(self, now: float) -> None:
        """Zero gains and damping for every servo whose last valid command is too old."""
        newly = (now - self.last_command_s > self.emulation.watchdog_s) & ~self.watchdog_tripped
        if newly.any():
            self.kp[newly] = 0.0
            self.kd[newly] = self.emulation.watchdog_kd
            self.t_ff[newly] = 0.0
            self.v_target[newly] = 0.0
            self.watchdog_tripped |= newly

    def step(self, duration_s: float) -> None:
        """Advance the physics by ``duration_s`` (whole physics steps), servos in the loop."""
        steps = max(1, int(round(duration_s / self.physics.params.time_step_s)))
        for _ in range(steps):
            now = self.physics.t_s
            while self._pending and self._pending[0][0] <= now:
                _, joints, values = self._pending.popleft()
                for target, row in zip(self._targets, values, strict=True):
                    target[joints] = row  # repeated joints: numpy keeps the last
                self.watchdog_tripped[joints] = False
            if now - self._oldest_command_s > self.emulation.watchdog_s:  # some servo's has run out
                self._trip_watchdogs(now)
            theta, omega = self._encoder()
            torque = self.kp * (self.p_target - theta)
            torque += self.kd * (self.v_target - omega)
            torque += self.t_ff
            np.minimum(torque, self.torque_limit_nm, out=torque)  # (np.clip costs 4x as much)
            np.maximum(torque, self._negative_torque_limit_nm, out=torque)
            active = (self.state == STATE_ENABLED) & (self.forced_state < 0)
            np.copyto(torque, 0.0, where=~active)  # disabled or in error: no torque at all
            self.torque_nm = torque
            self.physics.step(self.direction * torque)
