"""The driver layer on real python-can buses: the actuator table, the bus-load budget,
the per-cycle exchange and its accounting, and the faults it latches."""

from __future__ import annotations

import uuid
from dataclasses import replace

import can
import numpy as np
import pytest

from minihumanoid.controllers.controller import JointCommand
from minihumanoid.drivers.actuators import ActuatorTableError, parse_actuator_table
from minihumanoid.drivers.bus_load import BusBudgetError, bus_loads, check_bus_budget, classic_frame_bits
from minihumanoid.drivers.can_robot import CanRobot, robot_actuator_table
from minihumanoid.drivers.mit_protocol import (
    ENABLE,
    RangeArrays,
    ServoReply,
    decode_command,
    decode_command_fields,
    encode_reply,
    special_frame_name,
)
from minihumanoid.drivers.robot_driver import RobotDriver
from minihumanoid.drivers.servo_bus import BusPolicy, ServoBus


@pytest.fixture
def table(robot):
    return robot_actuator_table(robot)


def _pair(name: str = "leg") -> tuple[can.BusABC, can.BusABC]:
    channel = f"test-{uuid.uuid4().hex[:8]}-{name}"
    return can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)


def test_worst_case_frame_bits_match_the_design_figures():
    assert classic_frame_bits(8) == 135
    assert classic_frame_bits(6) == 115


def test_default_layout_fits_at_250_hz_and_is_refused_at_1_khz(table):
    loads = bus_loads(table, 250.0)
    assert set(loads) == {"left_leg", "right_leg", "arms"}
    # 6 servos x (135 + 135) bits at 250 Hz on 1 Mbit/s
    assert loads["left_leg"].load == pytest.approx(6 * 270 * 250 / 1e6)
    assert loads["arms"].load > loads["left_leg"].load  # the IMU's three frames
    check_bus_budget(loads, 250.0)
    with pytest.raises(BusBudgetError, match=r"bus left_leg: 6 servos.*load 162\.0 %.*1000 Hz"):
        check_bus_budget(bus_loads(table, 1000.0), 1000.0)


def test_actuator_table_names_the_bad_key(robot):
    defaults = {"model": "damiao-4310", "kp": 20.0, "kd": 0.5}
    good = {"defaults": defaults, "joints": {"a": {"bus": "b", "id": 1}, "c": {"bus": "b", "id": 2}}}
    assert len(parse_actuator_table(good).actuators) == 2
    with pytest.raises(ActuatorTableError, match=r"joints\.a\.model: missing"):
        parse_actuator_table({"joints": {"a": {"bus": "b", "id": 1}}})
    cases = [
        ({"joints": {"a": {"bus": "b", "id": 1, "gain": 3}}}, r"joints\.a\.gain: unknown key"),
        ({"joints": {"a": {"bus": "b", "id": 1}, "c": {"bus": "b", "id": 1}}}, r"joints\.c\.id: .*0x001"),
        ({"joints": {"a": {"bus": "b", "id": 4096}}}, r"joints\.a\.id: 4096 is outside"),
        ({"joints": {"a": {"bus": "b", "id": 1, "model": "x"}}}, r"joints\.a\.model: unknown servo model"),
        ({"joints": {"a": {"bus": "b", "id": 1, "kp": -1}}}, r"joints\.a\.kp"),
        ({"joints": {"a": {"id": 1}}}, r"joints\.a\.bus: missing"),
    ]
    for data, message in cases:
        with pytest.raises(ActuatorTableError, match=message):
            parse_actuator_table({"defaults": defaults, **data})
    partial = parse_actuator_table(good)
    with pytest.raises(ActuatorTableError, match=r"joints\.a: not a joint of the robot"):
        partial.resolve(robot.joint_names, robot.q_lower_rad, robot.q_upper_rad, robot.effort_limit_nm)


class _Servos:
    """The test plays two servos on the far end of a virtual bus."""

    def __init__(self, bus: can.BusABC, actuators) -> None:
        self.bus = bus
        self.actuators = actuators
        self.ranges = [a.ranges for a in actuators]

    def commands(self) -> list[can.Message]:
        out = []
        while (m := self.bus.recv(0.0)) is not None:
            out.append(m)
        return out

    def reply(self, index: int, p_rad: float = 0.1, state: int = 1, dlc: int = 8) -> None:
        a = self.actuators[index]
        data = encode_reply(ServoReply(a.servo_id, state, p_rad, 0.0, 0.0, 30, 30), self.ranges[index])
        self.bus.send(can.Message(arbitration_id=a.master_id, is_extended_id=False, data=data[:dlc]))


class _Clock:
    """The buses' time, advanced by the test: one period per ``_cycle``."""

    def __init__(self) -> None:
        self.t_s = 100.0

    def __call__(self) -> float:
        return self.t_s


def _servo_bus(table, policy=None, clock=None):
    host_end, servo_end = _pair()
    actuators = table.on_bus("left_leg")[:2]
    policy = policy or BusPolicy(silent_fault_commands=3)
    host = ServoBus("left_leg", host_end, actuators, policy=policy, clock=clock or _Clock())
    return host, _Servos(servo_end, actuators)


def _cycle(host: ServoBus, p=(0.0, 0.0), period_s: float = 0.004) -> None:
    n = len(host.actuators)
    if isinstance(host.clock, _Clock):
        host.clock.t_s += period_s
    host.send_commands(np.array(p), np.zeros(n), np.full(n, 10.0), np.full(n, 0.5), np.zeros(n))


def test_exchange_counts_missing_late_duplicated_and_malformed_replies(table):
    host, servos = _servo_bus(table)
    _cycle(host, p=(0.25, -0.5))
    frames = servos.commands()
    assert [m.arbitration_id for m in frames] == [1, 2]
    fields = decode_command_fields(
        np.array([list(m.data) for m in frames], dtype=np.uint8), RangeArrays.from_ranges(servos.ranges)
    )
    assert np.allclose(fields[0], [0.25, -0.5], atol=12.5 * 2 / 65535)
    servos.reply(0, p_rad=0.3)
    servos.reply(1, p_rad=-0.2)
    servos.reply(1, p_rad=-0.2)  # a second answer to one command
    host.collect(None)
    assert host.fresh.all()
    assert host.position_rad == pytest.approx([0.3, -0.2], abs=4e-4)
    assert host.counters.duplicated == 1 and host.duplicated.tolist() == [0, 1]

    _cycle(host)
    servos.commands()
    servos.reply(0)
    host.collect(None)  # servo 1 missed the deadline...
    assert host.missing.tolist() == [0, 1]
    servos.reply(1)  # ...and answers after it: late, not this cycle's
    _cycle(host)
    assert host.late.tolist() == [0, 1]
    servos.commands()
    servos.reply(0, dlc=6)  # wrong DLC
    servos.reply(1, p_rad=3.0)  # outside the joint's range
    servos.bus.send(can.Message(arbitration_id=0x555, is_extended_id=False, data=bytes(8)))  # nobody's
    host.collect(None)
    assert host.malformed_reasons == {"dlc": 1, "range": 1, "unknown_id": 1}
    assert host.malformed.tolist() == [1, 1]
    assert not host.fresh.any() and host.faults == []  # counted, never raised
    _cycle(host)
    servos.commands()
    for index in (0, 1, 1, 0, 1):  # each answers, then again (servo 1 twice more)
        servos.reply(index)
    host.collect(None)
    assert host.duplicated.tolist() == [1, 3] and host.counters.duplicated == 4
    # the bus's own totals: every frame received, each late and malformed one once
    assert host.counters.received == 3 + 1 + 1 + 3 + 5
    # (missing: servo 1 past the deadline, then servo 0 whose only frame had the wrong DLC)
    assert host.counters.late == 1 and host.counters.malformed == 3 and host.counters.missing == 2
    assert host.counters.sent == 2 * 4
    # the first servo past the deadline, then its late reply: its newest state, taken with
    # the next cycle's replies
    _cycle(host)
    servos.commands()
    servos.reply(1)
    host.collect(None)
    servos.reply(0, p_rad=0.2)
    _cycle(host)
    servos.commands()
    servos.reply(1, p_rad=-0.1)
    host.collect(None)
    assert host.late.tolist() == [1, 1] and host.counters.late == 2
    assert host.position_rad == pytest.approx([0.2, -0.1], abs=4e-4)


def test_silent_servo_and_error_code_are_latched_faults(table):
    host, servos = _servo_bus(table)
    for cycle in range(4):
        _cycle(host)
        servos.commands()
        servos.reply(0, state=0xA if cycle == 1 else 1)  # servo 1 never answers
        host.collect(None)
        if cycle < 2:
            assert all("silent" not in f for f in host.faults)
    assert host.faults == [
        "servo left_hip_yaw (bus left_leg, id 1) reports error 0xA (over_current)",
        "servo left_hip_roll (bus left_leg, id 2) silent: no reply to 3 commands over 8 ms",
    ]
    for _ in range(3):  # answering again clears nothing
        _cycle(host)
        servos.commands()
        servos.reply(0)
        servos.reply(1)
        host.collect(None)
    assert len(host.faults) == 2


def test_silence_takes_commands_sent_and_time_and_a_late_reply_is_an_answer(table):
    """A servo is silent after N commands unanswered over T; a late reply resets it; a
    loop that stalls (sends nothing) makes no servo silent."""
    policy = BusPolicy(silent_fault_commands=3, silent_fault_s=0.02)
    host, servos = _servo_bus(table, policy)
    for _ in range(12):  # servo 1 answers every command, always after the deadline
        _cycle(host)
        servos.commands()
        servos.reply(0)
        host.collect(None)
        servos.reply(1)  # late: drained (and counted late) before the next send
    assert host.faults == [] and host.late[1] == 11 and host.missing[1] == 12
    assert host.counters.late == 11 and host.counters.missing == 12
    # a late reply is an answer: since it, the servo owes only the command just sent
    _cycle(host)  # (the drain before the send took servo 1's late reply)
    assert host.unanswered.tolist() == [1, 1] and host.alone.tolist() == [0, 0]
    servos.commands()
    servos.reply(0)
    host.collect(None)
    servos.reply(1)
    # each late reply is the servo's newest state: taken as data by the next cycle
    _cycle(host)
    servos.commands()
    servos.reply(0)
    host.collect(None)
    assert host.fresh.tolist() == [True, True] and host.position_rad[1] == pytest.approx(0.1, abs=4e-4)
    servos.reply(1)
    # a loop stall: nothing sent for 200 ms, then the next command answered at once
    host.clock.t_s += 0.2
    _cycle(host)
    servos.commands()
    servos.reply(0)
    servos.reply(1)
    host.collect(None)
    assert host.faults == []
    # unanswered commands: three are not silence before the first of them is 20 ms old
    for cycle in range(6):
        _cycle(host)
        servos.commands()
        servos.reply(0)
        host.collect(None)
        assert (host.faults == []) == (cycle < 5), cycle  # the 6th is sent 20 ms after the 1st
    assert host.faults == [
        "servo left_hip_roll (bus left_leg, id 2) silent: no reply to 6 commands over 20 ms"
    ]


def test_a_whole_bus_silent_at_once_is_a_stall_with_its_length_then_a_fault(table):
    policy = BusPolicy(silent_fault_commands=3, silent_fault_s=0.01, stall_fault_s=0.1)
    host, servos = _servo_bus(table, policy)
    _cycle(host)
    servos.commands()
    servos.reply(0)
    servos.reply(1)
    host.collect(None)
    for cycle in range(13):  # nobody answers for 13 periods (52 ms): a simulator descheduled
        _cycle(host)
        servos.commands()
        host.collect(None)
        assert host.faults == [], cycle
    assert host.stall is not None and host.stall.started_s == pytest.approx(100.008)
    _cycle(host)
    servos.commands()
    servos.reply(0)
    servos.reply(1)
    host.collect(None)
    assert host.faults == [] and host.stall is None
    assert [round(s.length_s * 1e3) for s in host.stalls_over] == [52]
    assert [s.bus for s in host.stalls_over] == ["left_leg"]
    assert host.counters.stalls == 1 and host.counters.longest_stall_ms == pytest.approx(52.0)
    for _ in range(26):  # 104 ms: beyond the servos' watchdog, a fault that says what it is
        _cycle(host)
        servos.commands()
        host.collect(None)
    assert host.faults == [
        "bus left_leg stalled: no servo answered for 100 ms (26 commands; the bus or the robot side stopped)"
    ]
    for _ in range(10):  # and it stays one fault, however long the stall goes on
        _cycle(host)
        servos.commands()
        host.collect(None)
    assert len(host.faults) == 1
    _cycle(host)
    servos.commands()
    servos.reply(0)
    servos.reply(1)
    host.collect(None)
    assert host.counters.stalls == 2 and host.counters.longest_stall_ms == pytest.approx(144.0)


def _answering_cycle(table):  # noqa: ANN001, ANN202
    """A bus of two servos (silent after 3 commands over 10 ms, a stall fault at 100 ms) and
    one cycle of it, in which the servos given answer: ``cycle(0, 1)``, ``cycle()``."""
    policy = BusPolicy(silent_fault_commands=3, silent_fault_s=0.01, stall_fault_s=0.1)
    host, servos = _servo_bus(table, policy)

    def cycle(*answering: int) -> None:
        _cycle(host)
        servos.commands()
        for index in answering:
            servos.reply(index)
        host.collect(None)

    cycle.host = host
    return cycle


def test_a_bus_going_quiet_a_servo_at_a_time_is_a_stall_and_one_silent_among_answers_a_fault(table):
    """The robot side stopped between two servos' answers: one servo crosses the silence
    threshold a cycle before the other, with nobody on its bus answering; that is the bus
    going quiet (a stall once all are), not that servo's fault. Silent while the other
    answers, it is."""
    cycle = _answering_cycle(table)
    host = cycle.host

    cycle(0, 1)
    cycle(1)  # servo 0's command of this cycle is the first it leaves unanswered
    for k in range(8):  # then nobody: servo 0 is past the threshold a cycle before servo 1
        cycle()
        assert host.faults == [], k
    assert host.stall is not None
    cycle(0, 1)
    assert host.faults == [] and host.stall is None and len(host.stalls_over) == 1
    for _ in range(4):  # servo 0 silent while servo 1 answers: its own fault
        cycle(1)
    assert host.faults == [
        "servo left_hip_yaw (bus left_leg, id 1) silent: no reply to 4 commands over 12 ms"
    ]


def test_the_cycle_after_a_stall_in_which_one_servo_answers_late_is_no_fault(table):
    """The robot side stopped (every servo past the silence threshold), then resumed, one
    servo's reply a cycle behind the other's as it works through its backlog: the servo
    whose answer is late is not silent while its bus answers; it is when it stays quiet."""
    cycle = _answering_cycle(table)
    host = cycle.host

    cycle(0, 1)
    for _ in range(12):  # nobody answers for 48 ms: a stall
        cycle()
    assert host.stall is not None and host.faults == []
    cycle(1)  # servo 1 first: the bus answers, servo 0 has 13 commands unanswered over 52 ms
    cycle(1)
    assert host.faults == [] and host.stall is None and host.alone[0] == 2
    cycle(0, 1)
    assert host.faults == [] and host.alone[0] == 0
    for k in range(4):  # now silent while servo 1 answers: its own fault, over 10 ms
        assert host.faults == [], k
        cycle(1)
    assert host.faults == [
        "servo left_hip_yaw (bus left_leg, id 1) silent: no reply to 4 commands over 12 ms"
    ]


def test_a_malformed_flood_becomes_a_fault(table):
    """More than ``flood_frames_per_cycle`` malformed frames a cycle, ``flood_fault_cycles``
    cycles running: a fault, latched once. As many as the threshold is no flood, and a
    cycle without one starts the count again."""
    host, servos = _servo_bus(table, BusPolicy(flood_frames_per_cycle=4, flood_fault_cycles=2))

    def cycle(malformed: int) -> None:
        _cycle(host)
        servos.commands()
        servos.reply(0)
        servos.reply(1)
        for _ in range(malformed):
            servos.bus.send(can.Message(arbitration_id=0x600, is_extended_id=False, data=b"\x00"))
        host.collect(None)

    for malformed in (4, 4, 5, 0, 5, 4, 5):  # never two floods running
        cycle(malformed)
        assert host.faults == [], malformed
    for _ in range(2):
        cycle(5)
    assert host.faults == ["bus left_leg floods malformed frames (5 in the last cycle, 2 cycles running)"]
    for _ in range(3):
        cycle(6)
    assert len(host.faults) == 1


def test_nan_never_reaches_a_servo(table):
    ends = {name: _pair(name) for name in table.bus_names}
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()})
    n = len(table.actuators)
    q = np.zeros(n)
    q[3] = np.nan
    with pytest.raises(ValueError, match=r"q\[left_knee\] is not finite; nothing sent"):
        driver.send_targets(q, np.zeros(n), driver.kp, driver.kd, np.zeros(n))
    assert all(pair[1].recv(0.0) is None for pair in ends.values())
    driver.send_special(ENABLE)
    received = [m for pair in ends.values() for m in iter(lambda p=pair: p[1].recv(0.0), None)]
    assert len(received) == n and all(bytes(m.data) == ENABLE for m in received)


def test_the_robot_wide_pass_counts_each_problem_on_its_own_bus_and_servo(table):
    """RobotDriver decodes and checks all buses in one pass: a bad reply, a silence and
    the joint states must still land on the right bus, servo and joint."""
    ends = {name: _pair(name) for name in table.bus_names}
    policy = BusPolicy(silent_fault_commands=2, imu_silent_fault_cycles=2)
    clock = _Clock()
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()}, policy, clock=clock)
    servos = {name: _Servos(pair[1], table.on_bus(name)) for name, pair in ends.items()}
    n = len(table.actuators)
    q_joint = np.linspace(-0.3, 0.3, n)
    bad_bus, silent_bus = table.bus_names[1], table.bus_names[-1]
    for _ in range(2):
        clock.t_s += 0.004
        driver.send_targets(q_joint, np.zeros(n), driver.kp, driver.kd, np.zeros(n))
        for name, end in servos.items():
            assert len(end.commands()) == len(end.actuators)
            for i, a in enumerate(end.actuators):
                if name == silent_bus and i == 0:
                    continue
                p_servo = a.direction * q_joint[table.actuators.index(a)] + a.offset_rad
                end.reply(i, p_rad=3.5 if (name == bad_bus and i == 1) else p_servo)
        driver.collect(None)
    by_name = {bus.name: bus for bus in driver.buses}
    assert by_name[bad_bus].malformed_reasons == {"range": 2}
    assert by_name[bad_bus].malformed.tolist()[:2] == [0, 2]
    assert all(not bus.malformed_reasons for name, bus in by_name.items() if name != bad_bus)
    bad, silent = table.on_bus(bad_bus)[1], table.on_bus(silent_bus)[0]
    assert (
        table.imu.bus == silent_bus
    )  # nobody sends IMU frames here: that bus's own fault, after its servos'
    assert driver.faults == [  # a reply not believed is no reply: that servo is silent too
        *(
            f"servo {a.joint} (bus {a.bus}, id {a.servo_id}) silent: no reply to 2 commands over 4 ms"
            for a in (bad, silent)
        ),
        f"IMU (bus {silent_bus}) silent for 2 cycles (8 ms)",
    ]
    assert by_name[silent_bus].counters.missing == 2 and by_name[silent_bus].missing[0] == 2
    q, _, _ = driver.joint_state()
    believed = [
        i
        for i, a in enumerate(table.actuators)
        if not (a.bus == silent_bus and a is table.on_bus(silent_bus)[0])
        and not (a.bus == bad_bus and a is table.on_bus(bad_bus)[1])
    ]
    assert q[believed] == pytest.approx(q_joint[believed], abs=4e-4)


def test_targets_of_the_wrong_shape_are_refused_before_anything_is_sent(table):
    ends = {name: _pair(name) for name in table.bus_names}
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()})
    n = len(table.actuators)
    for bad in (np.zeros(n + 1), np.zeros(n - 1)):
        with pytest.raises(
            ValueError, match=rf"q must have {n} values, got shape \({len(bad)},\); nothing sent"
        ):
            driver.send_targets(bad, np.zeros(n), driver.kp, driver.kd, np.zeros(n))
    assert all(pair[1].recv(0.0) is None for pair in ends.values())
    driver.send_targets(np.zeros(n), 0.0, np.full(n, 10), driver.kd, 0.0)  # a scalar for all, integer gains
    received = [m for pair in ends.values() for m in iter(lambda p=pair: p[1].recv(0.0), None)]
    assert len(received) == n


def _mounted(table):  # noqa: ANN001, ANN202
    """The table with every other servo mounted reversed and each off its zero by its own
    offset, its buses (host end, servo end) and the driver on them."""
    actuators = tuple(
        replace(a, direction=-1 if i % 2 else 1, offset_rad=0.01 * (i + 1))
        for i, a in enumerate(table.actuators)
    )
    mounted = replace(table, actuators=actuators)
    ends = {name: _pair(name) for name in mounted.bus_names}
    return mounted, ends, RobotDriver(mounted, {name: pair[0] for name, pair in ends.items()})


def test_what_is_sent_is_each_joint_target_in_its_servos_frame(table):
    """The frames on the wire, decoded as each servo would: servo angle = direction * joint
    angle + offset, servo velocity and feed-forward torque = direction * the joint's; gains
    as they are. Half the servos mounted reversed, every one with its own offset."""
    mounted, ends, driver = _mounted(table)
    actuators = mounted.actuators
    n = len(actuators)
    lower, upper = (np.array([getattr(a, k) for a in actuators]) for k in ("lower_rad", "upper_rad"))
    q = lower + (upper - lower) * np.linspace(0.1, 0.9, n)  # within every joint's limits
    dq, tau = np.linspace(1.0, -1.0, n), np.linspace(-0.5, 0.5, n)
    kp, kd = np.linspace(5.0, 40.0, n), np.linspace(0.1, 1.0, n)
    driver.send_targets(q, dq, kp, kd, tau)
    for name, (_, servo_end) in ends.items():
        frames = list(iter(lambda e=servo_end: e.recv(0.0), None))
        on_bus = mounted.on_bus(name)
        assert len(frames) == len(on_bus)
        for frame in frames:
            (a,) = [a for a in on_bus if a.servo_id == frame.arbitration_id]
            j = actuators.index(a)
            got = decode_command(bytes(frame.data), a.ranges)
            step = 2 * a.ranges.p_max_rad / 65535
            assert got.p_rad == pytest.approx(a.direction * q[j] + a.offset_rad, abs=step), a.joint
            for value, want, span in [
                (got.v_rad_s, a.direction * dq[j], 2 * a.ranges.v_max_rad_s),
                (got.t_ff_nm, a.direction * tau[j], 2 * a.ranges.t_max_nm),
                (got.kp, kp[j], a.ranges.kp_max),
                (got.kd, kd[j], a.ranges.kd_max),
            ]:
                assert value == pytest.approx(want, abs=span / 4095), a.joint
    assert all(bus.counters.adjusted == 0 for bus in driver.buses)


def test_a_command_moved_off_a_special_frame_is_counted_on_its_own_bus(table):
    # a servo test stand: joints free over their servos' whole range (the robot's limits
    # keep every target far from the special frames, at the top of the range)
    wide = tuple(
        replace(a, lower_rad=-a.ranges.p_max_rad, upper_rad=a.ranges.p_max_rad) for a in table.actuators
    )
    table = replace(table, actuators=wide)
    ends = {name: _pair(name) for name in table.bus_names}
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()})
    n = len(table.actuators)
    j = 7  # a joint of the second bus, commanded at every range's maximum: ENABLE's bytes
    a = table.actuators[j]
    q, dq, kp, kd, tau = (np.zeros(n) for _ in range(5))
    assert a.offset_rad == 0.0
    q[j], dq[j] = (
        a.direction * a.ranges.p_max_rad,
        a.direction * a.ranges.v_max_rad_s,
    )  # servo frame: the maxima
    kp[j], kd[j] = a.ranges.kp_max, a.ranges.kd_max
    tau[j] = a.direction * a.ranges.t_max_nm * (1 - 3 / 4095)  # the torque code of ENABLE (0xFFC)
    for _ in range(2):
        driver.send_targets(q, dq, kp, kd, tau)
    counts = {bus.name: bus.counters.adjusted for bus in driver.buses}
    assert counts == {name: (2 if name == a.bus else 0) for name in counts}, counts
    frames = [m for m in iter(lambda: ends[a.bus][1].recv(0.0), None) if m.arbitration_id == a.servo_id]
    assert len(frames) == 2 and all(special_frame_name(bytes(f.data)) is None for f in frames)


def test_a_target_beyond_a_joint_limit_never_goes_out(table):
    """The last gate: whatever the caller sends (a lifecycle ramp, a bug), a q target
    beyond its joint's URDF limits is clamped to the limit, counted and named."""
    ends = {name: _pair(name) for name in table.bus_names}
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()})
    n = len(table.actuators)
    j = next(i for i, a in enumerate(table.actuators) if a.joint == "left_knee")
    a = table.actuators[j]
    q = 0.5 * (driver.lower_rad + driver.upper_rad)
    q[j] = 5.0  # far beyond the knee
    driver.send_targets(q, 0.0, driver.kp, driver.kd, 0.0)
    assert driver.clamped == 1 and driver.last_clamped == ("left_knee", 5.0)
    (frame,) = [m for m in iter(lambda: ends[a.bus][1].recv(0.0), None) if m.arbitration_id == a.servo_id]
    got = decode_command(bytes(frame.data), a.ranges)
    step = 2 * a.ranges.p_max_rad / 65535
    assert got.p_rad == pytest.approx(a.direction * a.upper_rad + a.offset_rad, abs=step)
    q[j] = -np.inf  # not finite: refused, not clamped
    with pytest.raises(ValueError, match=r"q\[left_knee\] is not finite; nothing sent"):
        driver.send_targets(q, 0.0, driver.kp, driver.kd, 0.0)
    assert driver.clamped == 1 and n == len(driver.lower_rad)
    q[j] = driver.upper_rad[j]  # at the limit: within it, not clamped
    q[0] = driver.lower_rad[0]
    driver.send_targets(q, 0.0, driver.kp, driver.kd, 0.0)
    assert driver.clamped == 1
    q[0], q[j] = driver.lower_rad[0] - 0.1, -5.0  # two at once: counted each, the first named
    driver.send_targets(q, 0.0, driver.kp, driver.kd, 0.0)
    assert driver.clamped == 3 and driver.last_clamped == (table.actuators[0].joint, float(q[0]))


def test_a_backlog_of_stale_frames_costs_a_cycle_a_bounded_time(table):
    """100 000 frames queued on a bus (a stuck peer, a replayed log): one cycle's receive
    takes at most FRAMES_PER_RECEIVE of them and says so; the rest wait for later cycles."""
    from minihumanoid.drivers.servo_bus import FRAMES_PER_RECEIVE

    ends = {name: _pair(name) for name in table.bus_names}
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()})
    flood = can.Message(arbitration_id=0x6F0, is_extended_id=False, data=bytes(8))  # nobody's id
    for _ in range(100_000):
        ends["arms"][1].send(flood)
    driver.send_targets(0.5 * (driver.lower_rad + driver.upper_rad), 0.0, driver.kp, driver.kd, 0.0)
    arms = next(bus for bus in driver.buses if bus.name == "arms")
    assert arms.counters.backlog_cut == 1  # the drain before the send stopped at its cap
    assert arms.counters.malformed == FRAMES_PER_RECEIVE  # each taken frame counted
    driver.collect(None)
    assert arms.counters.backlog_cut == 2 and arms.counters.malformed == 2 * FRAMES_PER_RECEIVE
    others = [bus for bus in driver.buses if bus.name != "arms"]
    assert all(bus.counters.backlog_cut == 0 for bus in others)


def test_an_imu_sample_flagged_as_a_sensor_error_is_a_fault_not_an_attitude(table):
    from minihumanoid.drivers.faults import FaultCode
    from minihumanoid.drivers.imu_frame import STATUS_SENSOR_ERROR, ImuSample, encode_imu

    ends = {name: _pair(name) for name in table.bus_names}
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()})
    mount = table.imu
    upright = ImuSample(np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 9.81]), 1)
    tilted = ImuSample(np.array([0.3, 0.0, 0.0, 0.954]), np.zeros(3), np.array([0.0, 0.0, 9.81]), 2)
    tilted = ImuSample(
        tilted.orientation_xyzw, tilted.angular_rate_rad_s, tilted.acceleration_m_s2, 2, STATUS_SENSOR_ERROR
    )
    for sample in (upright, tilted):
        for arbitration_id, data in encode_imu(sample, mount.base_id):
            ends[mount.bus][1].send(
                can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)
            )
        driver.collect(None)
    assert driver.imu is not None and driver.imu.sequence == 1  # the flagged sample never taken
    faults = [f for f in driver.faults if f.code == FaultCode.IMU_SENSOR_ERROR]
    assert [str(f) for f in faults] == [f"IMU (bus {mount.bus}) reports a sensor error (status 0x02)"]


def test_an_imu_quiet_with_its_whole_bus_is_the_bus_stall_and_alone_is_its_own_fault(table):
    """A simulator or a cable that stops takes the IMU's bus quiet as a whole: that is a
    stall (a fault only at ``stall_fault_s``), not the IMU's silence, even where the IMU's
    threshold is the lower; the IMU silent while its bus answers is the IMU's fault."""
    from minihumanoid.drivers.faults import FaultCode
    from minihumanoid.drivers.imu_frame import ImuSample, encode_imu

    ends = {name: _pair(name) for name in table.bus_names}
    policy = BusPolicy(
        silent_fault_commands=10,
        silent_fault_s=0.04,
        stall_fault_s=0.1,
        imu_silent_fault_cycles=10,
        imu_silent_fault_s=0.04,
    )
    clock = _Clock()
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()}, policy, clock=clock)
    servos = {name: _Servos(pair[1], table.on_bus(name)) for name, pair in ends.items()}
    n, mount = len(table.actuators), table.imu
    sequence = 0

    def cycle(imu_bus_answers: bool, imu_reports: bool) -> None:
        nonlocal sequence
        clock.t_s += 0.004
        driver.send_targets(np.zeros(n), np.zeros(n), driver.kp, driver.kd, np.zeros(n))
        for name, end in servos.items():
            end.commands()
            if name != mount.bus or imu_bus_answers:
                for i, a in enumerate(end.actuators):
                    end.reply(i, p_rad=a.offset_rad)
        if imu_reports:
            sequence = (sequence + 1) & 0xFF
            sample = ImuSample(
                np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 9.81]), sequence
            )
            for arbitration_id, data in encode_imu(sample, mount.base_id):
                message = can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)
                ends[mount.bus][1].send(message)
        driver.collect(None)

    for _ in range(3):
        cycle(imu_bus_answers=True, imu_reports=True)
    for _ in range(20):  # the IMU's whole bus quiet for 80 ms: past the IMU's 10 cycles and 40 ms
        cycle(imu_bus_answers=False, imu_reports=False)
    by_name = {bus.name: bus for bus in driver.buses}
    assert driver.faults == [] and by_name[mount.bus].stall is not None
    for _ in range(9):  # the bus back, the IMU still quiet: its own silence counts from here
        cycle(imu_bus_answers=True, imu_reports=False)
    assert driver.faults == [] and by_name[mount.bus].counters.stalls == 1
    cycle(imu_bus_answers=True, imu_reports=False)
    assert [(f.code, str(f)) for f in driver.faults] == [
        (FaultCode.IMU_SILENT, f"IMU (bus {mount.bus}) silent for 10 cycles (120 ms)")
    ]
    for _ in range(5):  # one fault, however long the silence goes on
        cycle(imu_bus_answers=True, imu_reports=False)
    assert len(driver.faults) == 1


def test_a_bus_that_answers_nothing_makes_the_measurement_say_so_and_holds_the_velocity_targets(table, robot):
    """A cycle in which every servo of some bus stayed quiet (one bus of three, the others
    answering) reads as the robot not answering (``Measurement.answered``: the plan then
    holds); what is written meanwhile goes out with the velocity targets last sent, so the
    servos, hearing again, find the command they were holding. An answer ends it, and a
    read with nothing sent before it is no quiet bus."""
    ends = {name: _pair(name) for name in table.bus_names}
    clock = _Clock()
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()}, clock=clock)
    servos = {name: _Servos(pair[1], table.on_bus(name)) for name, pair in ends.items()}
    io = CanRobot(driver, robot, 0.004)
    quiet_bus = table.bus_names[-1]
    n, period_s = len(table.actuators), 0.004
    lower = np.array([a.lower_rad for a in table.actuators])
    upper = np.array([a.upper_rad for a in table.actuators])
    middle, rate = 0.5 * (lower + upper), np.linspace(-0.5, 0.5, n)  # rad, rad/s

    def cycle(k: int, quiet: tuple[str, ...] = (), held: bool = False) -> tuple[bool, dict[str, list]]:
        """Write cycle k's targets (``held``: cycle k - 1's again, as a held step does), the
        servos answer (but those of ``quiet``), then read."""
        base = robot.neutral_q()
        io.write(k * period_s, period_s, JointCommand(middle + rate * (k - held) * period_s, base[:7]))
        sent = {}
        for name, end in servos.items():
            sent[name] = [decode_command(bytes(m.data), end.ranges[0]) for m in end.commands()]
            if name not in quiet:
                for i in range(len(end.actuators)):
                    end.reply(i, p_rad=0.1)
        clock.t_s += period_s
        return io.read(k * period_s, period_s).answered, sent

    assert cycle(0)[0] and cycle(1)[0]
    answered, _ = cycle(2, quiet=(quiet_bus,))
    assert not answered  # one bus quiet for a cycle: not answering
    answered, sent = cycle(3, quiet=(quiet_bus,), held=True)
    assert not answered
    # the held targets go out with the velocity last sent, not 0 (a brake)
    on_quiet = table.on_bus(quiet_bus)
    for a, frame in zip(on_quiet, sent[quiet_bus], strict=True):
        j = table.actuators.index(a)
        assert frame.v_rad_s == pytest.approx(a.direction * rate[j], abs=2 * a.ranges.v_max_rad_s / 4095)
        assert frame.p_rad == pytest.approx(
            a.direction * (middle[j] + rate[j] * 2 * period_s) + a.offset_rad, abs=1e-3
        )
    assert cycle(4)[0]  # every bus answered again
    assert not driver.faults  # a quiet bus is a stall (long: a fault), not a servo's silence
    # a read with nothing sent since the last (the loop's first, after the lifecycle's
    # last): no reply was owed, so none missing says nothing
    clock.t_s += period_s
    assert io.read(5 * period_s, period_s).answered


def test_what_the_robot_interface_writes_and_reads_is_each_joint_s_own(table, robot):
    """``CanRobot`` (the loop's ``write`` and ``read``) over mounted servos (half reversed,
    each with its own offset), decoded as each servo would: the step's joint target, its
    rate over the period as the velocity target (none on the first command), the driver's
    gains times the lifecycle's ramp scale, and no feed-forward torque; then each reply's
    position, velocity and torque back in the joint's frame, and the IMU's attitude."""
    from minihumanoid.drivers.imu_frame import QUATERNION_LSB, ImuSample, encode_imu

    mounted, ends, driver = _mounted(table)
    actuators = mounted.actuators
    io = CanRobot(driver, robot, 0.004)
    joint = [robot.joint_index(a.joint) for a in actuators]  # actuator -> its joint's index
    n, period_s = len(actuators), 0.004
    lower, upper = robot.q_lower_rad, robot.q_upper_rad
    q0 = lower + (upper - lower) * np.linspace(0.2, 0.8, n)
    rate = np.linspace(-0.8, 0.6, n)  # rad/s
    base = robot.neutral_q()[:7]

    def sent() -> dict[str, object]:
        out = {}
        for name, (_, servo_end) in ends.items():
            for frame in iter(lambda e=servo_end: e.recv(0.0), None):
                (a,) = [a for a in actuators if a.servo_id == frame.arbitration_id and a.bus == name]
                out[a.joint] = (a, decode_command(bytes(frame.data), a.ranges))
        assert len(out) == n
        return out

    def check(got: dict[str, object], q: np.ndarray, dq: np.ndarray, scale_p: float, scale_d: float) -> None:
        for a, command in got.values():
            j, r = joint[actuators.index(a)], a.ranges
            p_step, v_step = 2 * r.p_max_rad / 65535, 2 * r.v_max_rad_s / 4095
            assert command.p_rad == pytest.approx(a.direction * q[j] + a.offset_rad, abs=p_step), a.joint
            assert command.v_rad_s == pytest.approx(a.direction * dq[j], abs=v_step), a.joint
            assert command.kp == pytest.approx(a.kp * scale_p, abs=r.kp_max / 4095), a.joint
            assert command.kd == pytest.approx(a.kd * scale_d, abs=r.kd_max / 4095), a.joint
            assert command.t_ff_nm == pytest.approx(0.0, abs=2 * r.t_max_nm / 4095), a.joint

    io.kp_scale, io.kd_scale = 0.5, 0.25  # a lifecycle ramp under way
    io.write(0.0, period_s, JointCommand(q0, base))
    check(sent(), q0, np.zeros(n), 0.5, 0.25)
    assert io.sent_kp_scale == 0.5
    io.kp_scale = io.kd_scale = 1.0
    q1 = q0 + rate * period_s
    io.write(period_s, period_s, JointCommand(q1, base))
    check(sent(), q1, rate, 1.0, 1.0)
    assert io.sent_kp_scale == 1.0
    # each servo answers with a state of its own (servo frame); the IMU with an attitude
    p_servo = np.linspace(-0.3, 0.4, n)
    v_servo, t_servo = np.linspace(1.5, -1.0, n), np.linspace(-2.0, 1.0, n)
    for k, a in enumerate(actuators):
        data = encode_reply(ServoReply(a.servo_id, 1, p_servo[k], v_servo[k], t_servo[k], 30, 31), a.ranges)
        ends[a.bus][1].send(can.Message(arbitration_id=a.master_id, is_extended_id=False, data=data))
    attitude = np.array([0.05, -0.1, 0.2, 1.0]) / np.linalg.norm([0.05, -0.1, 0.2, 1.0])
    sample = ImuSample(attitude, np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.5, 9.8]), 7)
    for can_id, data in encode_imu(sample, mounted.imu.base_id):
        ends[mounted.imu.bus][1].send(can.Message(arbitration_id=can_id, is_extended_id=False, data=data))
    measured = io.read(2 * period_s, period_s)
    assert measured.answered
    np.testing.assert_array_equal(measured.q[:7], robot.neutral_q()[:7])  # the base: not measured here
    for k, a in enumerate(actuators):
        j, r = joint[k], a.ranges
        p_step, v_step, t_step = 2 * r.p_max_rad / 65535, 2 * r.v_max_rad_s / 4095, 2 * r.t_max_nm / 4095
        assert measured.q[7 + j] == pytest.approx(a.direction * (p_servo[k] - a.offset_rad), abs=p_step)
        assert measured.dq_joints_rad_s[j] == pytest.approx(a.direction * v_servo[k], abs=v_step)
        assert measured.tau_joints_nm[j] == pytest.approx(a.direction * t_servo[k], abs=t_step)
    np.testing.assert_allclose(measured.imu_orientation_xyzw, attitude, atol=4 * QUATERNION_LSB)
    assert not driver.faults


def test_a_frame_with_a_servo_s_id_that_is_no_reply_is_malformed_and_not_taken(table):
    """Remote, extended-id and error frames are no replies whatever their id; a frame
    claiming 8 bytes but carrying fewer is a wrong DLC; an id just past the IMU's three is
    an unknown id, not an IMU frame. Each is counted by its reason; none is taken as the
    servo's answer, which is still awaited."""
    host, servos = _servo_bus(table)
    master = servos.actuators[0].master_id
    _cycle(host)
    servos.commands()
    for frame in (
        can.Message(arbitration_id=master, is_extended_id=False, is_remote_frame=True, dlc=8),
        can.Message(arbitration_id=master, is_extended_id=True, data=bytes(8)),
        can.Message(arbitration_id=master, is_extended_id=False, is_error_frame=True, data=bytes(8)),
        can.Message(arbitration_id=master, is_extended_id=False, dlc=8, data=bytes(6), check=False),
    ):
        servos.bus.send(frame)
    servos.reply(1)
    host.collect(None)
    assert host.malformed_reasons == {"frame_type": 3, "dlc": 1}
    assert host.fresh.tolist() == [False, True] and host.missing.tolist() == [1, 0]


def test_an_imu_s_faults_latch_once_and_its_samples_are_counted(table):
    """An IMU that keeps flagging a sensor error is one fault, not one a sample; a bad frame
    just past its three ids is an unknown id; every good sample is counted."""
    from minihumanoid.drivers.faults import FaultCode
    from minihumanoid.drivers.imu_frame import STATUS_SENSOR_ERROR, ImuSample, encode_imu

    ends = {name: _pair(name) for name in table.bus_names}
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()})
    mount = table.imu
    imu_end = ends[mount.bus][1]

    def send(sequence: int, status: int = 0) -> None:
        sample = ImuSample(
            np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 9.81]), sequence, status
        )
        for arbitration_id, data in encode_imu(sample, mount.base_id):
            imu_end.send(can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data))

    for sequence in range(1, 6):
        send(sequence)
        driver.collect(None)
    imu_bus = {bus.name: bus for bus in driver.buses}[mount.bus]
    assert imu_bus.counters.imu_samples == 5 and driver.imu.sequence == 5
    imu_end.send(can.Message(arbitration_id=mount.base_id + 3, is_extended_id=False, data=bytes(8)))
    for sequence in range(6, 10):
        send(sequence, STATUS_SENSOR_ERROR)
        driver.collect(None)
    imu_end.send(can.Message(arbitration_id=mount.base_id + 1, is_extended_id=False, data=bytes(6)))
    driver.collect(None)
    assert imu_bus.malformed_reasons == {"unknown_id": 1, "imu_dlc": 1}
    assert imu_bus.counters.imu_samples == 5  # a flagged sample is no attitude
    assert [f.code for f in driver.faults] == [FaultCode.IMU_SENSOR_ERROR]


def test_the_receive_waits_for_the_replies_until_the_deadline_and_no_longer(table):
    """A reply that comes while the receive waits (here 50 ms after the send, the deadline
    2 s away) is on time; the receive returns once every servo has answered, long before
    the deadline. A servo that never answers keeps it waiting until the deadline, then is
    missing. (The bounds are generous: what is checked is the waiting, not the speed.)"""
    import threading
    import time

    host, servos = _servo_bus(table)

    def cycle(deadline_in_s: float, *answering: int) -> float:
        """A send, the servos given answering 50 ms later: how long the receive waited."""
        _cycle(host)
        servos.commands()
        timer = threading.Timer(0.05, lambda: [servos.reply(i) for i in answering])
        timer.start()
        started = time.monotonic()
        host.collect(started + deadline_in_s)
        waited = time.monotonic() - started
        timer.join()
        return waited

    waited = cycle(2.0, 0, 1)
    assert host.fresh.tolist() == [True, True] and host.missing.tolist() == [0, 0]
    assert 0.04 <= waited < 1.0, waited
    waited = cycle(0.2, 0)  # servo 1 never answers
    assert host.fresh.tolist() == [True, False] and host.missing.tolist() == [0, 1]
    assert 0.19 <= waited < 0.7, waited
    # the robot's driver waits the same way for all its buses, to one deadline
    ends = {name: _pair(name) for name in table.bus_names}
    driver = RobotDriver(table, {name: pair[0] for name, pair in ends.items()})
    far = {name: _Servos(pair[1], table.on_bus(name)) for name, pair in ends.items()}
    n = len(table.actuators)
    driver.send_targets(np.zeros(n), 0.0, driver.kp, driver.kd, 0.0)
    for end in far.values():
        end.commands()
    timer = threading.Timer(0.05, lambda: [e.reply(i) for e in far.values() for i in range(len(e.actuators))])
    timer.start()
    started = time.monotonic()
    driver.collect(started + 2.0)
    waited = time.monotonic() - started
    timer.join()
    assert driver.servos.fresh.all() and 0.04 <= waited < 1.0, waited


def test_a_broken_bus_is_counted_and_the_time_inside_python_can_is_summed(table):
    """Each send and receive python-can refuses (a closed bus here) is counted as a
    transmit error, and nothing raises into the loop; the time spent inside python-can's
    calls is the sum over every call of the cycle (each here made to take 2 ms)."""
    import time

    host, servos = _servo_bus(table)
    send, recv = host.bus.send, host.bus.recv

    def slow_send(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        time.sleep(0.002)
        return send(*args, **kwargs)

    def slow_recv(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        time.sleep(0.002)
        return recv(*args, **kwargs)

    host.bus.send, host.bus.recv = slow_send, slow_recv
    host.can_ns = 0
    started = time.perf_counter_ns()
    _cycle(host)  # the drain (one recv: nothing), two sends
    servos.commands()
    servos.reply(0)
    servos.reply(1)
    host.collect(None)  # two replies, then the receive that finds nothing more
    wall_ns = time.perf_counter_ns() - started
    assert 6 * 2_000_000 <= host.can_ns <= wall_ns, (host.can_ns, wall_ns)
    host.bus.send, host.bus.recv = send, recv
    host.bus.shutdown()
    _cycle(host)
    host.collect(None)
    # the drain's receive, both sends and the collect's receive: refused, counted, survived
    assert host.counters.tx_errors == 4 and host.counters.sent == 2
    assert host.missing.tolist() == [1, 1]
