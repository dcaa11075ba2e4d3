"""The PyBullet robot behind CAN: the servo watchdog, standing in lockstep with the state
estimate checked against ground truth, and faults detected, damped and disabled."""

from __future__ import annotations

import numpy as np
import pytest

from minihumanoid.drivers.can_robot import CanRobot, robot_actuator_table
from minihumanoid.drivers.faults import FaultCode
from minihumanoid.drivers.mit_protocol import ENABLE
from minihumanoid.drivers.robot_driver import RobotDriver, open_bus
from minihumanoid.runtime.lockstep import run_scenario
from minihumanoid.runtime.run_report import run_report
from minihumanoid.runtime.telemetry.recording import read_recording
from minihumanoid.sim.faults import InjectedFault, parse_fault
from minihumanoid.sim.scenarios import load_scenario
from minihumanoid.sim.servo_emulator import ServoEmulation
from minihumanoid.sim.whole_body import WholeBodySim, virtual_bus_settings

STAND = """
name = "stand-wb"
duration_s = {duration}
dynamics = "pybullet"
K = [300, 300, 300]
C = [40, 40, 40]
[[timeline]]
t = 0.0
d_z = 0.26
mode = "stand"
"""


@pytest.fixture(scope="module")
def stand_scenario(tmp_path_factory):
    def make(duration_s: float):
        path = tmp_path_factory.mktemp("scen") / f"stand-{duration_s}.toml"
        path.write_text(STAND.format(duration=duration_s))
        return load_scenario(path)

    return make


def test_servo_watchdog_zeroes_the_gains_when_commands_stop(robot, nominal_q):
    table = robot_actuator_table(robot)
    settings = virtual_bus_settings(table)
    emulation = ServoEmulation(watchdog_s=0.05)
    sim = WholeBodySim(str(robot.urdf_path), table, nominal_q, settings, emulation=emulation)
    buses = {name: open_bus(name, settings[name]) for name in table.bus_names}
    try:
        io = CanRobot(RobotDriver(table, buses), robot, 0.004)
        sim.physics.hold_base(True)
        io.activate(nominal_q[7:], 10, lambda: sim.advance(0.004))
        servos = sim.robot
        assert servos.kp == pytest.approx(io.driver.kp, abs=500 / 4095)  # one kp quantisation step
        assert not servos.watchdog_tripped.any()
        for _ in range(11):  # the last command came 4 ms ago: now 48 ms, still inside the 50 ms
            sim.advance(0.004)
        assert (servos.kp > 0).all()
        sim.advance(0.004)  # 52 ms
        assert (servos.kp == 0).all() and (servos.kd == emulation.watchdog_kd).all()
        assert servos.watchdog_tripped.all()
        io.driver.send_special(ENABLE)  # a special frame is not a target: the gains stay at zero
        sim.advance(0.004)
        assert (servos.kp == 0).all()
    finally:
        for bus in buses.values():
            bus.shutdown()
        sim.close()


def test_standing_whole_body_estimate_matches_ground_truth(stand_scenario, tmp_path):
    summary = run_scenario(stand_scenario(2.0), tmp_path / "stand.mcap")
    assert summary.fault is None
    rec = read_recording(tmp_path / "stand.mcap")
    estimate = rec.column("com", "actual")
    n = len(estimate)  # the last ground truth is after the safe stop
    truth = rec.column("sim", "com")[:n]
    flat = (rec.column("sim", "contact_points")[:n] >= 3).all(axis=1)
    assert flat.mean() > 0.9
    error = np.linalg.norm(truth[flat] - estimate[flat], axis=1)
    assert error.max() < 0.01, error.max()
    quat = rec.column("sim", "base_quat_xyzw")
    assert (1 - 2 * (quat[:, 0] ** 2 + quat[:, 1] ** 2) > np.cos(0.5)).all()  # upright throughout
    assert (rec.column("sim", "base_pos")[:, 2] > 0.2).all()
    can_sent = rec.column("can", "sent")
    assert can_sent[-1] > can_sent[0] and (rec.column("can", "malformed") == 0).all()
    assert (rec.column("can", "missing") == 0).all()
    # the robot's lifecycle, recorded: activated (enabled, released) first, the safe stop last
    lifecycle = [e.message for e in rec.messages["events"] if e.kind == "lifecycle"]
    assert lifecycle == [
        "servos enabled, gains ramped in, released from the gantry",
        "gains ramped out to damping, servos disabled (18 of 18 confirm disabled)",
    ]


@pytest.mark.parametrize(
    ("fault", "expected", "max_cycles", "code"),
    [
        (
            "servo_silent:left_knee@0.2",
            "servo left_knee (bus left_leg, id 4) silent: no reply to 3 commands",
            5,
            FaultCode.SERVO_SILENT,
        ),
        (
            "servo_error:right_ankle_pitch@0.2",
            "servo right_ankle_pitch (bus right_leg, id 5) reports",
            3,
            FaultCode.SERVO_ERROR,
        ),
        ("bus_flood:arms@0.2", "bus arms floods malformed frames", 5, FaultCode.BUS_FLOOD),
        ("imu_silent@0.2", "IMU (bus arms) silent for 5 cycles", 7, FaultCode.IMU_SILENT),
    ],
)
def test_faults_are_detected_then_the_robot_is_damped_and_disabled(
    stand_scenario, tmp_path, fault, expected, max_cycles, code
):
    injected = parse_fault(fault)
    summary = run_scenario(stand_scenario(1.0), tmp_path / "f.mcap", faults=(injected,))
    assert summary.fault is not None and summary.fault.code is code, repr(summary.fault)
    assert summary.fault.startswith(expected), summary.fault
    assert injected.t_s < summary.sim_s <= injected.t_s + max_cycles * 0.004 + 1e-9
    rec = read_recording(tmp_path / "f.mcap")
    kinds = rec.strings("events", "kind")
    messages = rec.strings("events", "message")
    assert kinds.count("fault") == 1
    (event,) = [e for e in rec.messages["events"] if e.kind == "fault"]
    assert event.code == code and event.message == f"{summary.fault}; run stopped"
    stop = messages[kinds.index("lifecycle", kinds.index("fault"))]
    assert stop.startswith("gains ramped out to damping, servos disabled")
    # the silent servo cannot confirm, the one in error keeps reporting its error code
    confirming = 17 if injected.kind in ("servo_silent", "servo_error") else 18
    assert stop.endswith(f"({confirming} of 18 confirm disabled)"), stop
    assert (rec.column("sim", "base_pos")[:, 2] > 0.2).all()  # damped, not dropped


def test_fault_specs_are_checked():
    assert parse_fault("servo_error:left_knee@1.5") == InjectedFault("servo_error", 1.5, "left_knee")
    for bad, message in [
        ("servo_silent@1", "needs a target"),
        ("melt:left_knee@1", "unknown fault"),
        ("imu_silent", "expected KIND"),
        ("imu_silent@soon", "not a time"),
        ("imu_silent@nan", "finite"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_fault(bad)


def test_fig8_walks_through_the_rise_to_the_height_limit(tmp_path):
    """K = 300: the whole body walks forward and rises to the limit with stretched knees
    (the first 4 s of fig8: the height step comes at 2 s)."""
    from dataclasses import replace

    from minihumanoid.sim.scenarios import BUILTIN

    summary = run_scenario(replace(BUILTIN["fig8"], duration_s=4.0), tmp_path / "fig8.mcap")
    assert summary.fault is None
    rec = read_recording(tmp_path / "fig8.mcap")
    n = len(rec.column("com", "t"))  # the ground truth after the walk is the safe stop's
    t, com = rec.column("sim", "t")[:n], rec.column("sim", "com")[:n]
    quat = rec.column("sim", "base_quat_xyzw")[:n]
    assert (1 - 2 * (quat[:, 0] ** 2 + quat[:, 1] ** 2) > np.cos(0.5)).all()
    advance_m = com[-1, 0] - com[0, 0]
    assert 0.2 < advance_m < 0.45, advance_m  # 0.1 m/s commanded for ~3.5 s of walking
    risen = com[t > 3.0, 2]
    # at the reach limit (~0.29 m, dipping as each swing knee bends and in the 0.3 s double
    # support, feet apart), not the 0.30 m asked
    assert risen.mean() > 0.285 and risen.min() > 0.255 and risen.max() < 0.297, risen
    q, joint_t = rec.column("joints", "q"), rec.column("joints", "t")
    knees = q[joint_t > 3.0][:, [3, 9]]
    assert knees.min(axis=0).max() < 0.05  # each stance knee stretched at some point
    # the 3D scene shows PyBullet's pelvis and COM beside the estimate's, at the scene's rate
    from tests.helpers import read_scene

    scene = read_scene(tmp_path / "fig8.mcap")
    truth: dict[int, list] = {}  # log time -> samples (the safe stop's last one shares its time)
    for log_ns, sample in zip(rec.log_times_ns["sim"], rec.messages["sim"], strict=True):
        truth.setdefault(log_ns, []).append(sample)
    shown = 0
    for log_ns, message in scene["tf"]:
        for tf in message.transforms:
            if tf.child_frame_id == "true_pelvis":
                sample = truth[log_ns].pop(0)
                assert [tf.translation.x, tf.translation.y, tf.translation.z] == sample.base_pos
                assert [tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w] == sample.base_quat_xyzw
                shown += 1
    assert abs(shown - n / 5) <= 2, (shown, n)
    true_com = [e for _, u in scene["markers"] for e in u.entities if e.id == "true_com"]
    assert len(true_com) == shown
    # contact truth: the soles carry the robot's weight (at rest, the first cycle: m g), the
    # centre of pressure sits under the COM at rest and never leaves the true soles
    first = rec.messages["sim"][0]
    weight_n = 9.81 * float(rec.metadata["config"]["mass_kg"])
    assert sum(first.sole_force_n) == pytest.approx(weight_n, rel=0.05), first.sole_force_n
    assert np.hypot(*(np.array(first.cop) - np.array(first.com[:2]))) < 0.01
    from minihumanoid.runtime.run_report import run_report

    body = run_report(rec)["whole_body"]
    assert body["cop_edge_margin_min_m"] > -0.002, body  # on the soles (their edge, within 2 mm)
    assert 0.005 < body["cop_edge_margin_median_m"] < 0.05, body
    assert body["cop_zmp_distance_median_m"] < 0.03, body  # the ground pushes near where it was asked


def test_fig10_walks_at_the_height_limit_with_knees_stretched(tmp_path):
    """K = 10, C = 4 (paper Fig. 9-10), the whole 16 s: upright, at the reach limit with
    the stance knees stretched, forward at about the commanded 0.1 m/s (a little slower:
    the soles slip back), the estimate's COM within 1 cm of PyBullet's while both soles
    are flat — in the soles' frame over the whole run (slip is invisible to any
    proprioceptive estimate) and in the world over the first 4 s."""
    from minihumanoid.sim.scenarios import BUILTIN

    summary = run_scenario(BUILTIN["fig10"], tmp_path / "fig10.mcap")
    assert summary.fault is None and summary.sim_s == 16.0
    rec = read_recording(tmp_path / "fig10.mcap")
    t = rec.column("com", "t")
    n = len(t)  # the ground truth after the walk is the safe stop's
    com, pelvis = rec.column("sim", "com")[:n], rec.column("sim", "base_pos")[:n]
    quat = rec.column("sim", "base_quat_xyzw")[:n]
    assert (1 - 2 * (quat[:, 0] ** 2 + quat[:, 1] ** 2) > np.cos(0.5)).all()  # tilt < 0.5 rad
    assert pelvis[:, 2].min() > 0.2
    limit = (t > 4.0) & (t < 12.5)  # d_z = 0.30, beyond reach, from 2 s to 13 s
    assert 0.285 < com[limit, 2].mean() < 0.295, com[limit, 2].mean()
    support = np.array(rec.strings("feet", "support"))
    q = rec.column("joints", "q")
    steps = 0
    for side, knee in (("left", 3), ("right", 9)):
        stance = np.flatnonzero(limit & (support == side))
        for step in np.split(stance, np.flatnonzero(np.diff(stance) > 1) + 1):
            if t[step[-1]] - t[step[0]] < 0.35:  # cut by the window's ends (single support: 0.4 s)
                continue
            # every step at the limit: the stance knee stretches (the paper's Fig. 6(d):
            # "the angles reaching 0") and the COM rises to the top of its reach
            assert q[step, knee].min() < 0.1 and com[step, 2].max() > 0.29, (side, t[step[0]])
            steps += 1
    assert steps >= 10  # 8.5 s of 0.7 s steps
    speed_m_s = (com[limit][-1, 0] - com[limit][0, 0]) / (t[limit][-1] - t[limit][0])
    assert 0.08 < speed_m_s < 0.1, speed_m_s
    flat = (rec.column("sim", "contact_points")[:n] >= 3).all(axis=1) & (support == "double")
    estimate = rec.column("com", "actual")
    soles_estimated = 0.5 * (rec.column("feet", "left")[:, :3] + rec.column("feet", "right")[:, :3])
    soles_true = 0.5 * (rec.column("sim", "left_sole")[:n, :3] + rec.column("sim", "right_sole")[:n, :3])
    in_soles_frame = np.linalg.norm((estimate - soles_estimated) - (com - soles_true), axis=1)
    assert in_soles_frame[flat].max() < 0.01, in_soles_frame[flat].max()
    early = flat & (t < 4.0)
    assert np.linalg.norm(estimate - com, axis=1)[early].max() < 0.01
    # `minihumanoid report` prints the same figures from the ground truth
    truth = run_report(rec)["whole_body"]
    assert truth["estimate_error_flat_soles_frame_max_m"] == pytest.approx(in_soles_frame[flat].max())
    assert truth["tilt_max_rad"] < 0.5 and 0.08 < truth["true_speed_m_s"] < 0.1


def test_a_compute_delay_lets_the_robot_move_on_between_read_and_write(stand_scenario, tmp_path):
    """With --compute-delay-ms the physics runs that long after each read and the rest of
    the period after the write: the robot still stands, the period is still one period, no
    bus fault; a delay of a period or more is refused."""
    summary = run_scenario(stand_scenario(1.0), tmp_path / "d.mcap", compute_delay_s=0.002)
    assert summary.fault is None
    rec = read_recording(tmp_path / "d.mcap")
    t = rec.column("sim", "t")
    assert np.allclose(np.diff(t[:-1]), 0.004)
    assert all(m.faults == [] for m in rec.messages["can"])
    with pytest.raises(ValueError, match=r"compute delay 5 ms must be within \[0, 4\) ms"):
        run_scenario(stand_scenario(1.0), tmp_path / "e.mcap", compute_delay_s=0.005)


def test_fig8_with_a_real_time_loop_delay_walks_on_with_latency_compensation(tmp_path):
    """The robot moves on 2.5 ms between read and write (as in real time): with the model
    seeing the COM predicted by as much, fig8 walks past the rise to the limit, where it
    fell at 4.2-4.4 s without (docs/daemon-measurements.md)."""
    from dataclasses import replace

    from minihumanoid.sim.scenarios import BUILTIN

    summary = run_scenario(
        replace(BUILTIN["fig8"], duration_s=6.0), tmp_path / "d.mcap", compute_delay_s=0.0025
    )
    assert summary.fault is None
    rec = read_recording(tmp_path / "d.mcap")
    assert rec.config()["latency_compensation_s"] == 0.0025
    com = rec.column("sim", "com")[: len(rec.column("com", "t"))]
    assert com[-1, 0] - com[0, 0] > 0.45  # 0.1 m/s
    assert com[-250:, 2].mean() > 0.28  # still at the limit


def test_every_can_frame_goes_to_a_log_python_can_and_canplayer_replay(stand_scenario, tmp_path):
    """``sim --can-log``: the buses' every frame, both directions, in candump -l format on
    the simulation's clock; python-can reads it back (as can.player does), each bus's frames
    are what its counters say went over it, and `can decode --log` reads every servo frame."""
    import json

    import can

    from minihumanoid.sim import SIM_EPOCH_NS
    from tests.helpers import run_main

    log = tmp_path / "bus.log"
    summary = run_scenario(stand_scenario(1.0), tmp_path / "stand.mcap", can_log=str(log))
    assert summary.fault is None
    frames = list(can.LogReader(str(log)))
    rec = read_recording(tmp_path / "stand.mcap")
    last = {}
    for message in rec.messages["can"]:
        last[message.bus] = message
    by_bus = {name: [f for f in frames if f.channel == name] for name in last}
    for name, counters in last.items():
        heard = len(by_bus[name])
        assert counters.sent + counters.received <= heard <= counters.sent + counters.received + 40, (
            name,
            heard,
        )
    stamps = np.array([f.timestamp for f in frames]) - SIM_EPOCH_NS * 1e-9
    assert (np.diff(stamps) >= 0).all() and stamps[0] > 0.0 and stamps[-1] > 1.0  # the robot's clock
    assert len(frames) == sum(len(v) for v in by_bus.values())  # every frame named by its bus
    proc = run_main("can", "decode", "--log", str(log))
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(lines) == len(frames)
    kinds = {line["kind"] for line in lines}
    assert {"command", "reply", "special"} <= kinds
    imu_ids = {f"0x{0x60 + i:03X}" for i in range(3)}
    assert {line["id_hex"] for line in lines if line["kind"] == "error"} <= imu_ids  # (it knows no IMU)
    # with the configuration's table every frame is named: its bus (the log's channel), the
    # servo's joint and model, or the IMU's frame
    from pathlib import Path

    config = str(Path(__file__).resolve().parents[1] / "configs" / "robot.toml")
    proc = run_main("can", "decode", "--log", str(log), "--config", config)
    assert proc.returncode == 0 and "0 not decoded" in proc.stderr, proc.stderr
    named = [json.loads(line) for line in proc.stdout.splitlines()]
    assert {line["kind"] for line in named} == {"command", "reply", "special", "imu"}
    assert all(line["bus"] == line["channel"] for line in named)
    knee = [line for line in named if line.get("joint") == "left_knee" and line["kind"] == "reply"]
    states = [line["state_name"] for line in knee]
    assert "enabled" in states and states[-1] == "disabled"  # walked on, left disabled by the safe stop
    imu = {line["frame"] for line in named if line["kind"] == "imu"}
    assert imu == {"orientation", "angular_rate", "acceleration"}


@pytest.mark.parametrize(
    ("name", "least_fraction"),
    [
        ("wb-backward", 0.9),
        ("wb-sideward", 0.9),
        ("wb-turning", 0.9),
    ],
)
def test_every_direction_walks_at_the_height_limit_with_knees_stretched(tmp_path, name, least_fraction):
    """fig7's directions in the whole body (16 s, d_z 0.30 beyond reach from 2 s): no fall,
    every whole stance at the limit from 4 s on with its knee below 0.1 rad, the COM at the
    top of its reach, and the true walk along the command (PyBullet's COM, in the pelvis's
    true heading) at least ``least_fraction`` of it."""
    from minihumanoid.runtime.study import limit_phase
    from minihumanoid.sim.scenarios import BUILTIN

    out = tmp_path / f"{name}.mcap"
    summary = run_scenario(BUILTIN[name], out, scene_rate_hz=0.0)
    assert summary.fault is None and summary.sim_s == 16.0, summary.fault
    rec = read_recording(out)
    report = run_report(rec)
    assert report["whole_body"]["tilt_max_rad"] < 0.3
    t, q = rec.column("com", "t"), rec.column("joints", "q")
    com = rec.column("sim", "com")[: len(t)]
    support = np.array(rec.strings("feet", "support"))
    steps = 0
    for side, knee in (("left", 3), ("right", 9)):
        stance = np.flatnonzero((t > 4.0) & (support == side))
        for step in np.split(stance, np.flatnonzero(np.diff(stance) > 1) + 1):
            if len(step) == 0 or t[step[-1]] - t[step[0]] < 0.35:
                continue
            assert q[step, knee].min() < 0.1 and com[step, 2].max() > 0.285, (side, t[step[0]])
            steps += 1
    assert steps >= 14, steps  # 12 s of 0.65-0.7 s steps
    phase = limit_phase(report)
    assert phase["d_z_m"] == 0.30 and phase["stance_knee_min_rad"][1] < 0.02
    assert least_fraction <= phase["true_speed_fraction"] < 1.15, phase


@pytest.mark.parametrize(
    ("side", "length_ms", "count", "every_ms"), [("robot", 40.0, 6, 65.0), ("loop", 24.0, 3, 250.0)]
)
def test_the_walk_at_the_height_limit_goes_on_through_stalls(tmp_path, side, length_ms, count, every_ms):
    """Stalls a second into fig8's walk at the height limit (docs/realtime.md, "Stalls").
    The robot side stalling six times 40 ms in 0.4 s (the simulation and its buses stop,
    the loop goes on unanswered: what a host taking the simulator's CPU did to the demo):
    the plan holds while no reply comes — 10 held cycles a stall, the IK not solved, the
    last command again — and the walk goes on (without the hold it fell at each of four
    phases tried; with it, 12 of 12 phases walked). The loop stalling three times 24 ms,
    250 ms apart (the robot goes on, its servos holding the last command: the stalls of a
    demo that fell on 2026-12-18): the cycles that did not run are missing from the
    recording, and the next advances the plan one period, as after any cycle (12 of 12
    phases walked; longer or closer stalls of the loop alone fall at some phases)."""
    from minihumanoid.sim.scenarios import BUILTIN

    stalls = [{"t": 3.0, "side": side, "length_ms": length_ms, "count": count, "every_ms": every_ms}]
    scenario = BUILTIN["fig8"].with_overrides(duration_s=5.0, stalls=stalls)
    summary = run_scenario(scenario, tmp_path / "stalls.mcap", recording_process=False)
    assert summary.fault is None, summary.fault
    rec = read_recording(tmp_path / "stalls.mcap")
    said = [e.message for e in rec.messages["events"] if e.kind == "stall"]
    length = f"{length_ms:.0f} ms"
    assert len(said) == count and all(m.startswith(f"the {side}") and length in m for m in said), said
    statuses = rec.strings("ik", "status")
    cycles = rec.column("timing", "cycle")
    periods = round(length_ms / 4.0)  # fig8's 250 Hz
    if side == "robot":
        assert statuses.count("held") == count * periods
        assert np.array_equal(cycles, np.arange(1251))
        held = np.array([s == "held" for s in statuses])
        q_ref = rec.column("joints", "q_ref")  # the IK kept as it was: the last command again
        assert np.array_equal(q_ref[1:][held[1:]], q_ref[:-1][held[1:]])
        # nor does the generator's plan (the first held cycle's: planned by the cycle before)
        desired, still = rec.column("com", "desired"), held[1:] & held[:-1]
        assert still.sum() == count * (periods - 1) and np.array_equal(
            desired[1:][still], desired[:-1][still]
        )
    else:
        assert "held" not in statuses
        assert summary.cycles == len(cycles) == 1251 - count * periods
        assert sorted(set(np.diff(cycles))) == [1, periods + 1]
    com = rec.column("sim", "com")[: len(cycles)]
    assert com[-1, 0] - com[0, 0] > 0.3  # it walked on, at the limit: risen and forward
    assert com[-len(cycles) // 5 :, 2].mean() > 0.28
