"""The compiled CAN pass (``drivers/servo_pass.c``) is the numpy path it replaced.

The numpy path (``ServoArrays`` and ``RobotDriver`` built with ``compiled=False``) is the
fallback without a compiler and the reference: on random replies (valid, from another
servo, with unknown states, out of range, random bytes) and random servo states, the
decode, the checks and the accounting must leave every array and return every rejection
and fault exactly as numpy does; on random commands (beyond range, on the special frames,
not finite) the frames sent must be the same bytes; and a whole-body walk over CAN must
record the same thing either way, bit for bit. A collect begun early (``take_early``) takes
what one collect takes.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from dataclasses import replace

import can
import numpy as np
import pytest

from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.drivers import servo_pass
from minihumanoid.drivers.can_robot import robot_actuator_table
from minihumanoid.drivers.faults import FaultCode
from minihumanoid.drivers.imu_frame import ImuSample, encode_imu
from minihumanoid.drivers.mit_protocol import (
    ENABLE,
    STATE_NAMES,
    ServoReply,
    decode_command_fields,
    encode_replies,
    encode_reply,
)
from minihumanoid.drivers.robot_driver import RobotDriver
from minihumanoid.drivers.servo_bus import _SHARED, FRAMES_PER_RECEIVE, BusPolicy, ServoArrays, ServoBus
from minihumanoid.runtime.lockstep import run_scenario
from minihumanoid.runtime.telemetry.recording import read_recording
from minihumanoid.sim.scenarios import BUILTIN

TABLE = robot_actuator_table(default_robot_model())
ACTUATORS = [a for name in TABLE.bus_names for a in TABLE.on_bus(name)]
N = len(ACTUATORS)


def test_the_pass_is_compiled_here() -> None:
    assert servo_pass.library() is not None, "gcc is on every machine this project supports"
    assert ServoArrays(ACTUATORS).compiled is not None
    assert ServoArrays(ACTUATORS, compiled=False).compiled is None


def _random_state(rng: np.random.Generator, arrays: ServoArrays) -> dict[str, np.ndarray]:
    """Random per-servo state and replies: what any cycle could leave behind."""
    state = {
        name: rng.random(N) < p
        for name, p in (
            ("awaiting", 0.3),
            ("fresh", 0.8),
            ("late_taken", 0.2),
            ("late_pending", 0.1),
            ("expect_enabled", 0.7),
            ("faulted", 0.1),
            ("ever_replied", 0.5),
            ("silent", 0.1),
        )
    }
    state |= {
        "unanswered": rng.integers(0, 6, N),
        "alone": rng.integers(0, 6, N),
        "unanswered_since_s": rng.uniform(0.0, 1.0, N),
        "missing": rng.integers(0, 9, N),
        "position_rad": rng.normal(size=N),
        "velocity_rad_s": rng.normal(size=N),
        "torque_nm": rng.normal(size=N),
        "temperature_c": rng.uniform(20, 60, N),
        "state": rng.integers(-1, 16, N),
    }
    for name in ("late", "duplicated", "malformed"):
        state[name] = rng.integers(0, 3, N)
    codes = sorted(STATE_NAMES)
    states = rng.choice(codes, N, p=[0.1 if c in (0, 1) else 0.8 / (len(codes) - 2) for c in codes])
    states = np.where(rng.random(N) < 0.5, 1, states)  # mostly enabled
    states = np.where(rng.random(N) < 0.05, rng.choice([2, 3, 4, 7, 15], N), states)  # unknown codes
    nibble = np.where(rng.random(N) < 0.05, rng.integers(0, 16, N), arrays.id_nibble)
    span = arrays.p_high - arrays.p_low
    p = arrays.p_low + span * rng.uniform(-0.2, 1.2, N)  # some outside the believable range
    replies = encode_replies(
        nibble, states, p, rng.normal(size=N), rng.normal(size=N), rng.uniform(0, 90, N), 30, arrays.ranges
    )
    replies[rng.random(N) < 0.05] = rng.integers(0, 256, (1, 8), dtype=np.uint8)  # garbage
    state["raw"] = replies
    return state


@pytest.mark.parametrize("seed", range(4))
def test_begin_decode_and_account_are_numpy_s_on_random_replies(seed: int) -> None:
    rng = np.random.default_rng(seed)
    compiled, reference = ServoArrays(ACTUATORS), ServoArrays(ACTUATORS, compiled=False)
    buses = [slice(0, 4), slice(4, 11), slice(11, N)]
    blocks = [[a.block(r.start, ACTUATORS[r]) for r in buses] for a in (compiled, reference)]
    for arrays in (compiled, reference):
        arrays.set_buses(buses)
    seen_rejections, seen_faults, stalled = set(), set(), 0
    for trial in range(150):
        state = _random_state(rng, compiled)
        if trial % 10 == 0:  # a bus whose every servo is silent: a stall, no servo's fault
            state["unanswered"][buses[1]] = 5
            state["fresh"][buses[1]] = False
        for arrays in (compiled, reference):
            for name, value in state.items():
                np.copyto(getattr(arrays, name), value)
        if trial % 3 == 0:  # a cycle's receive begins: the late replies kept are its first data
            for arrays in (compiled, reference):
                arrays.begin_replies()
            for name in _SHARED:
                np.testing.assert_array_equal(getattr(compiled, name), getattr(reference, name), err_msg=name)
        rejected = [arrays.decode_fresh() for arrays in (compiled, reference)]
        assert rejected[0] == rejected[1]
        seen_rejections |= {reason for _, reason in rejected[0]}
        policy = BusPolicy(
            silent_fault_commands=int(rng.integers(1, 5)), silent_fault_s=rng.choice([0.0, 0.3])
        )
        now_s = float(rng.uniform(0.5, 1.5))
        faults = [arrays.account(now_s, policy) for arrays in (compiled, reference)]
        assert faults[0] == faults[1]
        seen_faults |= {code for _, code, _ in faults[0]}
        stalls = [[block.all_silent() for block in row] for row in blocks]
        assert stalls[0] == stalls[1]
        stalled += stalls[0][1]
        for name in _SHARED:
            np.testing.assert_array_equal(getattr(compiled, name), getattr(reference, name), err_msg=name)
        for arrays in (compiled, reference):
            arrays.note_sent(now_s)
        for name in _SHARED:
            np.testing.assert_array_equal(getattr(compiled, name), getattr(reference, name), err_msg=name)
    # every branch was taken
    assert seen_rejections == {"id_mismatch", "state", "range"}
    assert seen_faults == {FaultCode.SERVO_SILENT, FaultCode.SERVO_ERROR, FaultCode.SERVO_DISABLED}
    assert stalled


def test_a_bus_s_block_and_the_robot_wide_block_share_one_state() -> None:
    robot = ServoArrays(ACTUATORS)
    block = robot.block(4, ACTUATORS[4:11])
    assert block.compiled is not None
    block.note_sent(0.25)
    assert robot.awaiting[4:11].all() and not robot.awaiting[:4].any() and not robot.awaiting[11:].any()
    assert (robot.unanswered[4:11] == 1).all() and (robot.unanswered_since_s[4:11] == 0.25).all()


def _drivers(tag: str, table=TABLE) -> tuple[list[RobotDriver], list[list[tuple[bytes, int]]]]:  # noqa: ANN001
    """A compiled and a numpy driver on their own virtual buses, each send recorded."""
    drivers, sent = [], []
    for compiled in (True, False):
        buses = {
            name: can.Bus(interface="virtual", channel=f"pass-{tag}-{compiled}-{name}")
            for name in table.bus_names
        }
        driver = RobotDriver(table, buses, compiled=compiled)
        log: list[tuple[bytes, int]] = []
        for bus in driver.buses:
            original = bus.send_frames
            bus.send_frames = lambda frames, adjusted=0, _o=original, _log=log: (
                _log.append((frames.tobytes(), adjusted)),
                _o(frames, adjusted),
            )
        drivers.append(driver)
        sent.append(log)
    return drivers, sent


# a servo test stand: joints free over their servos' whole range, where the special frames are
STAND = replace(
    TABLE,
    actuators=tuple(
        replace(a, lower_rad=-a.ranges.p_max_rad, upper_rad=a.ranges.p_max_rad) for a in TABLE.actuators
    ),
)


# servos mounted reversed (every other one) and off their zero: the frame change of both paths
MOUNTED = replace(
    TABLE,
    actuators=tuple(
        replace(a, direction=-1 if i % 2 else 1, offset_rad=0.01 * (i + 1))
        for i, a in enumerate(TABLE.actuators)
    ),
)


@pytest.mark.parametrize("table", [TABLE, STAND, MOUNTED], ids=["robot", "test-stand", "mounted"])
def test_the_encoded_commands_are_numpy_s_byte_for_byte(table) -> None:  # noqa: ANN001
    rng = np.random.default_rng(7)
    drivers, sent = _drivers(f"encode-{id(table)}", table)
    limits = np.array([ACTUATORS[TABLE.joint_indices(b)[0]].ranges.t_max_nm for b in TABLE.bus_names])
    adjusted = errors = 0
    try:
        for trial in range(400):
            q = rng.normal(scale=1.5, size=N)  # some beyond the servos' range
            dq = rng.normal(scale=20.0, size=N)
            kp = rng.uniform(-5, 600, N)
            kd = rng.uniform(-1, 30, N)
            tau = rng.normal(scale=limits.max(), size=N)
            if trial % 4 == 0:  # at the top of every range: the special frames' neighbourhood
                q, dq, kp, kd = 1e3, 1e3, 1e4, 1e4
                tau = np.array([a.ranges.t_max_nm for a in TABLE.actuators]) * rng.uniform(0.99, 1.01, N)
            if trial % 7 == 0:
                field = [q, dq, kp, kd, tau][trial % 5]
                if np.ndim(field):
                    field[rng.integers(N)] = rng.choice([np.nan, np.inf, -np.inf])
            outcome = []
            for driver, log in zip(drivers, sent, strict=True):
                log.clear()
                try:
                    driver.send_targets(q, dq, kp, kd, tau)
                    outcome.append(list(log))
                except ValueError as exc:
                    outcome.append(str(exc))
                    assert not log  # nothing sent on any bus
            assert outcome[0] == outcome[1]
            assert (
                drivers[0].clamped == drivers[1].clamped
                and drivers[0].last_clamped == drivers[1].last_clamped
            )
            errors += isinstance(outcome[0], str)
            adjusted += sum(a for _, a in outcome[0]) if isinstance(outcome[0], list) else 0
    finally:
        for driver in drivers:
            for bus in driver.buses:
                bus.bus.shutdown()
    assert errors  # refused
    if table is STAND:
        assert adjusted  # moved off the special frames, at the top of the servos' range
    else:
        assert drivers[0].clamped and not adjusted  # the joints' limits keep them far from those


def test_the_joint_state_is_numpy_s() -> None:
    rng = np.random.default_rng(3)
    drivers, _ = _drivers("joints")
    try:
        for _ in range(20):
            values = rng.normal(size=(3, N))
            for driver in drivers:
                for name, row in zip(("position_rad", "velocity_rad_s", "torque_nm"), values, strict=True):
                    getattr(driver.servos, name)[:] = row
            states = [driver.joint_state() for driver in drivers]
            for a, b in zip(*states, strict=True):
                np.testing.assert_array_equal(a, b)
            first = states[0][0]
            drivers[0].joint_state()
            assert first is not drivers[0].joint_state()[0]  # the caller's to keep
    finally:
        for driver in drivers:
            for bus in driver.buses:
                bus.bus.shutdown()


def test_a_whole_body_walk_records_the_same_either_way(tmp_path, monkeypatch) -> None:
    scenario = replace(BUILTIN["fig10"], duration_s=2.0)
    compiled = run_scenario(scenario, tmp_path / "compiled.mcap")
    with monkeypatch.context() as patch:
        patch.setattr(servo_pass, "library", lambda: None)
        reference = run_scenario(scenario, tmp_path / "numpy.mcap")
    assert compiled.fault is None and reference.fault is None
    recordings = [read_recording(tmp_path / f"{name}.mcap") for name in ("compiled", "numpy")]
    for topic in ("joints", "com", "feet", "command", "can", "sim"):
        assert recordings[0].raw[topic] == recordings[1].raw[topic], topic
    assert len(recordings[0].raw["joints"]) == compiled.cycles == 501


def test_the_emulated_servos_encode_and_decode_as_numpy_does() -> None:
    rng = np.random.default_rng(11)
    ranges = ServoArrays(ACTUATORS).ranges
    fast = servo_pass.EmulatorPass(servo_pass.library(), ranges)
    for trial in range(300):
        nibble = rng.integers(0, 64, N)
        state = rng.integers(0, 16, N)
        scale = np.array([[r.p_max_rad, r.v_max_rad_s, r.t_max_nm] for r in (ranges[i] for i in range(N))]).T
        values = np.vstack([rng.normal(scale=1.2 * scale), rng.normal(40, 200, (2, N))])  # beyond the ranges
        if trial % 9 == 0:
            values[rng.integers(5), rng.integers(N)] = rng.choice([np.nan, np.inf])
        fast.nibble[:], fast.state[:], fast.reply_values[:] = nibble, state, values
        if trial % 9 == 0:
            assert not fast.encode_replies()
            with pytest.raises(ValueError, match="not finite"):
                encode_replies(nibble, state, *values, ranges)
            continue
        assert fast.encode_replies()
        np.testing.assert_array_equal(fast.reply_frames, encode_replies(nibble, state, *values, ranges))
        fast.command_frames[:] = rng.integers(0, 256, (N, 8), dtype=np.uint8)
        fast.decode_commands()
        np.testing.assert_array_equal(
            fast.command_values, np.array(decode_command_fields(fast.command_frames, ranges))
        )
    fast.state[0] = 16  # not a 4-bit code: refused, as numpy refuses it
    fast.reply_values[:] = 0.0
    assert not fast.encode_replies()


def test_a_c_struct_and_its_ctypes_mirror_are_compared_at_load_field_by_field():
    """A field moved, retyped or added on one side only is refused by name when the
    library loads (the real libraries load, so their mirrors agree)."""
    import ctypes

    from minihumanoid import native
    from minihumanoid.controllers.ik.solver import _CSolver
    from minihumanoid.drivers import servo_pass

    lib = servo_pass.library()
    assert lib is not None
    for c_name, mirror in servo_pass._STRUCTS:
        native.check_layout(lib, c_name, mirror)
    fields = list(servo_pass._Joints._fields_)

    def mirror(changed: list) -> type:
        return type("_Joints", (ctypes.Structure,), {"_fields_": changed})

    swapped = [fields[0], fields[2], fields[1], *fields[3:]]  # two pointers in the other order
    narrow = [("n", ctypes.c_int32), *fields[1:]]  # the same offsets, a narrower count
    for changed, detail in (
        (swapped, r"field 'offset_rad' at offset 16 in C, 8 in the mirror \(and 1 more\)"),
        (narrow, "field 'n' of size 8 in C, 4 in the mirror"),
        (fields[:-1], "field 'tau' only in C"),
        ([*fields, ("spare", ctypes.c_double)], "field 'spare' only in the mirror"),
    ):
        with pytest.raises(
            native.LayoutMismatch, match=f"mh_joints and its ctypes mirror _Joints disagree: {detail}$"
        ):
            native.check_layout(lib, "mh_joints", mirror(changed))
    assert len(_CSolver._fields_) > 30  # (the IK's mirror is checked in IkSolver, on every build)


def _frames_of_a_cycle(rng: np.random.Generator, actuators: list, imu_base: int, sequence: int) -> list:
    """What a bus might carry between two of the host's steps: replies (some twice, some
    missing), the IMU's frames (some corrupt), and every kind of frame the host must count
    and not believe — each a (id, data, extended, remote, error[, dlc]) tuple."""
    frames = []
    for a in actuators:
        for _ in range(int(rng.choice([0, 1, 1, 1, 2]))):  # missing, answered, a duplicate
            reply = ServoReply(a.servo_id, 1, float(rng.uniform(-0.5, 0.5)), 0.0, 0.0, 30, 30)
            frames.append((a.master_id, encode_reply(reply, a.ranges), False, False, False))
    quaternion = rng.normal(size=4)
    status = int(rng.choice([0, 0, 0, 0, 0, 0, 1, 2]))  # saturated, sensor error now and then
    rate, acceleration = rng.normal(scale=2.0, size=3), rng.normal(scale=5.0, size=3) + [0.0, 0.0, 9.81]
    sample = ImuSample(quaternion / np.linalg.norm(quaternion), rate, acceleration, sequence, status)
    imu = [(i, bytearray(d), False, False, False) for i, d in encode_imu(sample, imu_base)]
    roll = rng.random()
    if roll < 0.2:
        imu[0][1][0:4] = b"\x7f\xff\x7f\xff"  # a quaternion past unit length
    elif roll < 0.3:  # just past it: x^2 + y^2 = 1.00015, beyond the tolerance of 1e-4
        count = round(32767 * math.sqrt(1.00015 / 2)).to_bytes(2, "big")
        imu[0][1][0:6] = count + count + b"\x00\x00"
    elif roll < 0.4:
        imu[2][1][7] |= 0x02  # the sensor's error in the last frame alone (the three are or-ed)
    frames += imu[: int(rng.choice([1, 3, 3]))]  # sometimes a sample cut short
    a = actuators[int(rng.integers(len(actuators)))]
    odd = [
        (a.master_id, bytes(7), False, False, False),  # a reply of 7 bytes
        (a.master_id, bytes(8), False, False, False, 7),  # 8 bytes that say 7
        (a.master_id, bytes(7), False, False, False, 8),  # 7 that say 8
        (a.master_id, bytes(8), True, False, False),  # its id as an extended one
        (a.master_id, bytes(8), False, True, False),  # a remote frame
        (0, bytes(8), False, False, True),  # an error frame
        (0x7AB, bytes(8), False, False, False),  # an id no one has
        (a.servo_id, bytes(8), False, False, False),  # a command (another master's, echoed)
    ]
    frames += [odd[k] for k in rng.choice(len(odd), int(rng.integers(0, 4)))]
    order = rng.permutation(len(frames))
    return [frames[k] for k in order]


def _send(far: can.BusABC, frames: list) -> None:
    for can_id, data, extended, remote, error, *dlc in frames:
        far.send(
            can.Message(
                arbitration_id=can_id,
                data=data,
                is_extended_id=extended,
                is_remote_frame=remote,
                is_error_frame=error,
                dlc=dlc[0] if dlc else len(data),
            )
        )


@pytest.mark.parametrize("seed", range(3))
def test_the_compiled_frame_loops_sort_and_send_every_frame_as_python_does(seed: int) -> None:
    """``can_io.c`` (the servo replies sorted in C, the rest handed back; the commands
    sent) against the Python loops it replaced: on random traffic — replies on time, late
    (after the deadline, before the next send), duplicated, missing; malformed frames of
    every kind; IMU samples whole, cut short and corrupt; a backlog past
    FRAMES_PER_RECEIVE; a bus that refuses frames or a recv/send with a bug — both buses
    must send the same bytes and hold the same arrays, counters, reasons, faults and IMU
    sample after every step."""
    assert servo_pass.io_module() is not None  # (CI has a compiler and the headers)
    rng = np.random.default_rng(seed)
    name = TABLE.imu.bus
    actuators = list(TABLE.on_bus(name))
    hosts, fars = [], []
    now_s = [0.0]  # one clock for both (silence and stalls are judged by it)
    for compiled in (True, False):
        channel = f"receive-{seed}-{compiled}"
        servos = ServoArrays(actuators, compiled=compiled)
        bus = can.Bus(interface="virtual", channel=channel)
        hosts.append(ServoBus(name, bus, actuators, TABLE.imu, servos=servos, clock=lambda: now_s[0]))
        fars.append(can.Bus(interface="virtual", channel=channel))
    assert hosts[0]._loops is not None and hosts[1]._loops is None
    hosts[0].expect_enabled = hosts[1].expect_enabled = True
    seen = collections.Counter()

    def same(step: str) -> None:
        compiled, reference = hosts
        for field in _SHARED:
            np.testing.assert_array_equal(
                getattr(compiled, field), getattr(reference, field), err_msg=step + field
            )
        assert dataclasses.asdict(compiled.counters) == dataclasses.asdict(reference.counters), step
        assert compiled.malformed_reasons == reference.malformed_reasons, step
        assert compiled.faults == reference.faults, step
        assert compiled._waiting_for == reference._waiting_for, step
        assembled = [(h._imu.samples, h._imu.malformed, h._imu.incomplete) for h in hosts]
        assert assembled[0] == assembled[1], step
        samples = [h.imu_sample for h in hosts]
        assert (samples[0] is None) == (samples[1] is None), step
        if samples[0] is not None:  # (the same to the bit, and read-only)
            for field in ("orientation_xyzw", "angular_rate_rad_s", "acceleration_m_s2"):
                got, want = getattr(samples[0], field), getattr(samples[1], field)
                assert got.tobytes() == want.tobytes() and not got.flags.writeable, step + field
            assert (samples[0].sequence, samples[0].status) == (samples[1].sequence, samples[1].status)
        assert all(h.can_ns >= 0 for h in hosts)

    try:
        for step in range(120):
            now_s[0] += 0.004
            action = str(rng.choice(["send", "collect", "frames", "frames"])) if step != 60 else "backlog"
            seen[action] += 1
            if action == "send":  # the drain before it sorts what came after the deadline
                commands = rng.integers(0, 256, (len(actuators), 8), dtype=np.uint8)
                heard = []
                for host, far in zip(hosts, fars, strict=True):
                    if rng.random() < 0.2:
                        host.send_special(ENABLE)
                        expected = [ENABLE] * len(actuators)
                    else:
                        host.send_frames(commands)
                        expected = [bytes(row) for row in commands]
                    heard.append([])
                    while (message := far.recv(0.0)) is not None:
                        heard[-1].append((message.arbitration_id, bytes(message.data)))
                    assert heard[-1] == [(a.servo_id, e) for a, e in zip(actuators, expected, strict=True)]
            elif action == "collect":
                deadline = None if rng.random() < 0.7 else time.monotonic() + 0.0005
                for host in hosts:
                    host.collect(deadline)
            else:
                frames = (
                    [(0x7AB, bytes(8), False, False, False)] * (FRAMES_PER_RECEIVE + 5)
                    if action == "backlog"
                    else _frames_of_a_cycle(rng, actuators, TABLE.imu.base_id, step & 0xFF)
                )
                for far in fars:
                    _send(far, frames)
            same(f"step {step} ({action}): ")
        for host in hosts:  # what is still queued, taken
            host.collect(None)
            host.collect(None)
        same("the end: ")
        for error, raised in ((can.CanOperationError("gone"), None), (ValueError("a bug"), ValueError)):
            frames = _frames_of_a_cycle(rng, actuators, TABLE.imu.base_id, 1)
            for host, far in zip(hosts, fars, strict=True):
                _send(far, frames)
                recv = host.bus.recv
                taken = [0]

                def failing(timeout: float, _recv=recv, _taken=taken, _error=error) -> can.Message | None:
                    _taken[0] += 1  # the bus fails after a few frames
                    if _taken[0] > 3:
                        raise _error
                    return _recv(timeout)

                host.bus.recv = failing
                if raised is None:  # the bus's own error: counted, and the receive ends
                    host.collect(None)
                else:  # anything else is a bug: raised on, what was taken before counted
                    with pytest.raises(raised):
                        host.collect(None)
                host.bus.recv = recv
                while far.recv(0.0) is not None:
                    pass
                while recv(0.0) is not None:
                    pass
            same(f"recv raising {error!r}: ")
        assert hosts[0].counters.tx_errors == 1
        for error, raised in ((can.CanOperationError("full"), None), (ValueError("a bug"), ValueError)):
            for host, far in zip(hosts, fars, strict=True):
                send, calls = host.bus.send, [0]

                def failing_send(
                    message: can.Message, timeout: float, _send=send, _calls=calls, _e=error
                ) -> None:
                    _calls[0] += 1  # every third refused
                    if _calls[0] % 3 == 0:
                        raise _e
                    _send(message, timeout)

                host.bus.send = failing_send
                if raised is None:  # the bus's own error: counted, the others sent
                    host.send_frames(np.zeros((len(actuators), 8), dtype=np.uint8))
                else:  # anything else is a bug: raised on
                    with pytest.raises(raised):
                        host.send_frames(np.zeros((len(actuators), 8), dtype=np.uint8))
                host.bus.send = send
                while far.recv(0.0) is not None:
                    pass
            same(f"send raising {error!r}: ")
        assert hosts[0].counters.tx_errors == 1 + len(actuators) // 3
    finally:
        for bus in (*[h.bus for h in hosts], *fars):
            bus.shutdown()
    counters = hosts[0].counters
    # every branch was taken
    assert counters.late and counters.duplicated and counters.missing and counters.backlog_cut
    assert counters.imu_samples and hosts[0]._imu.incomplete
    assert any(f.code == FaultCode.IMU_SENSOR_ERROR for f in hosts[0].faults)
    assert set(hosts[0].malformed_reasons) >= {"dlc", "frame_type", "unknown_id", "imu_quaternion"}


def test_without_a_compiler_or_headers_the_frame_loops_run_in_python(monkeypatch, tmp_path) -> None:  # noqa: ANN001
    """The frame loops' module does not build (no compiler here): a warning says so and a
    bus loops in Python — receiving and sending as before."""
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    servo_pass.io_module.cache_clear()
    try:
        with pytest.warns(servo_pass.CanPassFallbackWarning, match="frame loops run in Python"):
            assert servo_pass.io_module() is None
        name = TABLE.bus_names[0]
        actuators = list(TABLE.on_bus(name))
        host = ServoBus(name, can.Bus(interface="virtual", channel="no-cc"), actuators)
        far = can.Bus(interface="virtual", channel="no-cc")
        assert host._loops is None
        host.send_special(ENABLE)
        assert [m.arbitration_id for m in iter(lambda: far.recv(0.0), None)] == [
            a.servo_id for a in actuators
        ]
        for a in actuators:
            data = encode_reply(ServoReply(a.servo_id, 1, 0.0, 0.0, 0.0, 30, 30), a.ranges)
            far.send(can.Message(arbitration_id=a.master_id, is_extended_id=False, data=data))
        host.collect(None)
        assert host.counters.received == len(actuators) and host.fresh.all() and not host.faults
        host.bus.shutdown()
        far.shutdown()
    finally:
        monkeypatch.undo()
        servo_pass.io_module.cache_clear()
    assert servo_pass.io_module() is not None


def test_the_command_rows_from_targets_are_numpy_s() -> None:
    """``RobotDriver.fill_command_rows`` (CanRobot's rows each cycle) compiled and in numpy:
    on random targets, last targets, periods and gain scales, each velocity rule (none, kept
    as sent, the rate since the last), the same rows to the bit — NaN carried, not cleaned."""
    drivers, _ = _drivers("rows")
    rng = np.random.default_rng(7)
    n = drivers[0].n_joints
    try:
        for trial in range(60):
            q, last = rng.normal(size=n), rng.normal(size=n)
            if trial % 10 == 9:
                q[rng.integers(n)] = np.nan
            period, kp_scale, kd_scale = rng.uniform(1e-4, 0.01), rng.uniform(0, 1.5), rng.uniform(0, 1.5)
            keep = bool(trial % 3 == 1)
            given = None if trial % 3 == 0 else last
            for driver in drivers:
                driver.command_rows[1] = trial  # what a kept velocity keeps
                driver.command_rows[4] = -trial  # a torque row that must go back to 0
                driver.fill_command_rows(q, given, period, kp_scale, kd_scale, keep)
            compiled, reference = (d.command_rows for d in drivers)
            assert compiled.tobytes() == reference.tobytes(), trial
            if given is not None and not keep:
                assert np.allclose(compiled[1], (q - last) / period, equal_nan=True)
            assert (compiled[1] == trial).all() if keep else True
    finally:
        for driver in drivers:
            for bus in driver.buses:
                bus.bus.shutdown()


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "python"])
def test_a_collect_begun_early_takes_what_one_collect_takes(compiled: bool) -> None:
    """``RobotDriver.take_early`` (the prewarm's, before the deadline) then ``collect``
    against ``collect`` alone, on the same random traffic — frames arriving before the
    early take, between two of them and after it; replies missing, late, duplicated,
    malformed; IMU samples whole, cut short and corrupt; the cycle's deadline waited for or
    not: every servo array, counter, reason, fault, IMU sample and joint state the same."""
    rng = np.random.default_rng(11)
    now_s = [0.0]
    drivers, fars = [], []
    for early in (False, True):
        buses, far = {}, {}
        for name in TABLE.bus_names:
            channel = f"early-{compiled}-{early}-{name}"
            buses[name] = can.Bus(interface="virtual", channel=channel)
            far[name] = can.Bus(interface="virtual", channel=channel)
        driver = RobotDriver(TABLE, buses, clock=lambda: now_s[0], compiled=compiled)
        driver.expect_enabled(True)
        drivers.append(driver)
        fars.append(far)
    reference, begun = drivers

    def arrive() -> None:  # the same frames on both robots' buses
        for name in TABLE.bus_names:
            base = TABLE.imu.base_id if name == TABLE.imu.bus else 0x600
            frames = _frames_of_a_cycle(rng, list(TABLE.on_bus(name)), base, int(rng.integers(256)))
            for far in fars:
                _send(far[name], frames)

    taken_early = 0
    try:
        for cycle in range(80):
            now_s[0] += 0.004
            q = rng.uniform(TABLE.actuators[0].lower_rad, TABLE.actuators[0].upper_rad, N) * 0.1
            for driver, far in zip(drivers, fars, strict=True):
                driver.send_targets(q, 0.0, 5.0, 0.1, 0.0)
                for bus in far.values():  # the servos take their commands
                    while bus.recv(0.0) is not None:
                        pass
            arrive()
            for _ in range(int(rng.choice([0, 1, 1, 2]))):  # a late wake-up runs none
                before = sum(bus.counters.received for bus in begun.buses)
                begun.take_early()
                taken_early += sum(bus.counters.received for bus in begun.buses) > before
                if rng.random() < 0.5:
                    arrive()  # between the early take and the deadline
            if rng.random() < 0.5:
                arrive()
            deadline = None if rng.random() < 0.7 else time.monotonic() + 0.0005
            for driver in drivers:
                driver.collect(deadline)
            step = f"cycle {cycle}: "
            for field in _SHARED:
                np.testing.assert_array_equal(
                    getattr(begun.servos, field), getattr(reference.servos, field), err_msg=step + field
                )
            for got, want in zip(begun.buses, reference.buses, strict=True):
                assert dataclasses.asdict(got.counters) == dataclasses.asdict(want.counters), step
                assert got.malformed_reasons == want.malformed_reasons, step
                assert got.faults == want.faults, step
            for got, want in zip(begun.joint_state(), reference.joint_state(), strict=True):
                assert got.tobytes() == want.tobytes(), step
            assert begun.every_bus_heard() == reference.every_bus_heard(), step
            samples = (begun.imu, reference.imu)
            assert (samples[0] is None) == (samples[1] is None), step
            if samples[0] is not None:
                assert samples[0].orientation_xyzw.tobytes() == samples[1].orientation_xyzw.tobytes(), step
                assert samples[0].sequence == samples[1].sequence, step
            if rng.random() < 0.3:
                arrive()  # after the deadline: late, taken by the drain before the next send
    finally:
        for driver, far in zip(drivers, fars, strict=True):
            for bus in (*[b.bus for b in driver.buses], *far.values()):
                bus.shutdown()
    assert taken_early > 40  # the early take did take the frames, most cycles
    counters = [bus.counters for bus in reference.buses]
    assert all(c.late and c.duplicated and c.missing and c.malformed for c in counters)
    assert sum(c.imu_samples for c in counters) > 10
