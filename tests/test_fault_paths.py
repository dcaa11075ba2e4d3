"""The fault paths, each driven to its end: a fall in the lockstep whole body, and the
daemon's own faults — a fall seen by the IMU, consecutive overruns, a non-finite target —
with the real daemon (lifecycle, CAN codec on python-can ``virtual`` buses, Zenoh
telemetry) against the emulated servos in the same thread. Where real time is not the
point the test brings its own: an IMU that reports a tilt, a clock on which every cycle is
late. Each fault must end the same way: the reason named, the gains ramped out, every
servo disabled, exit code 1."""

from __future__ import annotations

import logging
import math
import re
import signal
import subprocess
import time
from collections.abc import Callable

import numpy as np
import pytest

from minihumanoid.controllers.controller import JointCommand
from minihumanoid.drivers.faults import FaultCode
from minihumanoid.runtime.bench.loop_bench import SCENARIO, SimulatedRobotClock, bench_config
from minihumanoid.runtime.daemon import Daemon, DaemonResult
from minihumanoid.runtime.hil import HardwareInTheLoop
from minihumanoid.runtime.lifecycle import LifecycleState
from minihumanoid.runtime.lockstep import run_scenario
from minihumanoid.runtime.realtime import scheduling_restored
from minihumanoid.runtime.telemetry.recording import read_recording
from minihumanoid.sim.scenarios import BUILTIN, load_scenario
from minihumanoid.sim.servo_emulator import STATE_DISABLED
from tests.helpers import cli

FAULT_AT_CYCLE = 60  # well into the walk: stood up, operating for a quarter of a second


def tilt_of(quat_xyzw: np.ndarray) -> np.ndarray:
    """The angle between the body's z axis and the vertical (rotation matrix element R22)."""
    x, y = quat_xyzw[..., 0], quat_xyzw[..., 1]
    return np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0))


def test_a_fall_in_the_lockstep_whole_body_stops_the_run_on_the_cycle_it_happens(tmp_path) -> None:
    # the reset coupling (the model reset to the robot every cycle) cannot hold the whole
    # body at the limit: it tips over in its first second
    scenario = BUILTIN["fig10"].with_overrides(coupling="reset", duration_s=3.0)
    summary = run_scenario(scenario, tmp_path / "fall.mcap")
    assert summary.fault is not None and summary.fault.code is FaultCode.FALL, repr(summary.fault)
    assert 0.3 < summary.sim_s < 2.0, summary.sim_s
    rec = read_recording(tmp_path / "fall.mcap")
    # ground truth at the start of each cycle (then one sample after the safe stop)
    tilt = tilt_of(rec.column("sim", "base_quat_xyzw"))[: summary.cycles]
    fault_tilt = float(re.match(r"fall: torso tilt ([0-9.]+) rad", summary.fault).group(1))
    # caught in the cycle the torso passed the limit (it tips ~0.012 rad a cycle by then),
    # not some cycles later
    assert tilt.max() < 0.5 <= fault_tilt + 0.005 and fault_tilt - tilt[-1] < 0.03, (tilt[-3:], fault_tilt)
    kinds, messages = rec.strings("events", "kind"), rec.strings("events", "message")
    assert kinds.count("fault") == 1
    assert [e.code for e in rec.messages["events"] if e.kind == "fault"] == ["fall"]
    stop = messages[kinds.index("lifecycle", kinds.index("fault"))]
    assert stop.startswith("gains ramped out to damping, servos disabled"), stop


def run_daemon(
    tmp_path,
    script: Callable[[Daemon, HardwareInTheLoop, SimulatedRobotClock], None],
    setup: Callable[[SimulatedRobotClock], None] | None = None,
    **loop: object,
) -> tuple[DaemonResult, Daemon, HardwareInTheLoop]:
    """The daemon walking 3 s at 250 Hz on virtual buses against the emulated servos,
    ``script(daemon, hil, clock)`` called before each of the clock's waits; ``setup(clock)``
    once, before the daemon starts (e.g. to give the clock a time of its own)."""
    path = tmp_path / "walk.toml"
    path.write_text(SCENARIO.format(duration=3.0))
    config = bench_config(250.0, False, path)
    config["loop"].update(loop)
    hil = HardwareInTheLoop(config, servo_level=True)

    class ScriptedClock(SimulatedRobotClock):
        def wait(self) -> int:
            script(daemon, hil, self)
            return super().wait()

    try:
        with scheduling_restored():
            daemon = Daemon(config)
            daemon.clock = ScriptedClock(config.rate_hz, hil)
            if setup is not None:
                setup(daemon.clock)
            result = daemon.run(load_scenario(path))
    finally:
        hil.close()
    return result, daemon, hil


def assert_safe_state(
    result: DaemonResult, daemon: Daemon, hil: HardwareInTheLoop, code: FaultCode, fault: str
) -> None:
    assert result.exit_code == 1, result.reason
    assert result.fault is not None and result.fault.code is code, repr(result.fault)
    assert result.reason.startswith(f"fault: {fault}"), result.reason
    assert FAULT_AT_CYCLE <= result.cycles <= FAULT_AT_CYCLE + 30, result.cycles
    assert not daemon.enabled and daemon.lifecycle.state is LifecycleState.FINALIZED
    assert (hil.sim.robot.state == STATE_DISABLED).all()  # every servo, as the servos see it
    assert (hil.sim.robot.kp == 0).all()  # the stiffness ramped out before the disable


def test_a_fall_seen_by_the_imu_is_a_fault_then_damping_and_disable(tmp_path) -> None:
    tilted = False

    def script(daemon: Daemon, hil: HardwareInTheLoop, clock: SimulatedRobotClock) -> None:
        nonlocal tilted
        if daemon.cycle == FAULT_AT_CYCLE and not tilted:  # the IMU now reports a torso at 0.8 rad
            tilted = True
            physics = hil.sim.robot.physics
            upright = physics.base_pose

            def leaning() -> tuple[np.ndarray, np.ndarray]:
                position, _ = upright()
                return position, np.array([math.sin(0.4), 0.0, 0.0, math.cos(0.4)])

            physics.base_pose = leaning

    result, daemon, hil = run_daemon(tmp_path, script)
    assert_safe_state(result, daemon, hil, FaultCode.FALL, "fall: torso tilt 0.80 rad")
    assert result.cycles <= FAULT_AT_CYCLE + 3  # the next IMU sample is the fault


def test_consecutive_overruns_are_a_fault_then_damping_and_disable(tmp_path) -> None:
    """The loop's clock on a time of its own: a sleep takes no real time, each cycle costs
    0.3 of a period until FAULT_AT_CYCLE and 1.5 periods from then on — so the overruns are
    the test's alone, however slow or busy this machine is."""
    virtual = {"t_ns": 0}

    def sleep_s(seconds: float) -> None:
        virtual["t_ns"] += round(seconds * 1e9)

    def setup(clock: SimulatedRobotClock) -> None:
        clock._now_ns, clock._sleep_s = (lambda: virtual["t_ns"]), sleep_s
        clock.restart()

    def script(daemon: Daemon, hil: HardwareInTheLoop, clock: SimulatedRobotClock) -> None:
        late = daemon.cycle >= FAULT_AT_CYCLE
        virtual["t_ns"] += clock.period_ns * 3 // 2 if late else clock.period_ns * 3 // 10

    result, daemon, hil = run_daemon(tmp_path, script, setup, overrun_fault_cycles=12)
    assert_safe_state(result, daemon, hil, FaultCode.OVERRUN, "12 consecutive overruns (limit 12)")
    # the 12th late cycle is the fault (it runs, then the check ends the walk)
    assert result.cycles == FAULT_AT_CYCLE + 11
    assert daemon.clock.skipped > 0  # 1.5 periods late: every other deadline skipped, not run


def test_a_non_finite_target_is_a_fault_and_nothing_of_it_is_sent(tmp_path) -> None:
    sent: list[int] = []  # commands sent on every bus, counted before each wait from the fault on

    def script(daemon: Daemon, hil: HardwareInTheLoop, clock: SimulatedRobotClock) -> None:
        if daemon.cycle == FAULT_AT_CYCLE and not sent:  # a stiffness scale gone NaN
            daemon.io.kp_scale = float("nan")
        if daemon.cycle == FAULT_AT_CYCLE and len(sent) < 2:
            sent.append(sum(bus.counters.sent for bus in daemon.driver.buses))

    result, daemon, hil = run_daemon(tmp_path, script)
    assert_safe_state(result, daemon, hil, FaultCode.NON_FINITE_TARGET, "kp[")
    assert "is not finite; nothing sent" in result.reason
    assert result.cycles == FAULT_AT_CYCLE
    # between the faulty cycle's wait and the next, one command per servo: the safe stop's
    # first (damping) hold; the faulty cycle itself sent nothing
    assert sent[1] - sent[0] == daemon.driver.n_joints, sent


@pytest.mark.parametrize(
    ("signal_name", "code", "word"), [("SIGTERM", 143, "terminated"), ("SIGINT", 130, "interrupted")]
)
def test_a_signal_stops_a_simulation_with_its_exit_code(tmp_path, signal_name: str, code: int, word: str):
    out = tmp_path / "long.mcap"
    proc = subprocess.Popen(
        [*cli(), "sim", "fig6", "--duration", "600", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 200_000):
        time.sleep(0.2)  # until the run is well under way
    proc.send_signal(getattr(signal, signal_name))
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code, stderr
    assert word in stderr and "Traceback" not in stderr
    rec = read_recording(out)  # finished properly: summary and index written
    assert len(rec.messages["com"]) > 100


def test_a_target_beyond_a_joint_limit_is_clamped_and_reported(tmp_path, caplog) -> None:
    """The driver's last gate: one cycle's knee target pushed to 5 rad (a bug upstream, say)
    never reaches the servo beyond the knee's limit; the walk goes on and the event says it."""
    held: list[float] = []  # the knee servo's position target, as the emulated servo holds it
    pushed = []

    def script(daemon: Daemon, hil: HardwareInTheLoop, clock: SimulatedRobotClock) -> None:
        knee = daemon.robot.joint_index("left_knee")
        if daemon.cycle == FAULT_AT_CYCLE and not pushed:
            pushed.append(True)
            write = daemon.io.write

            def beyond(t_s: float, period_s: float, command: JointCommand) -> None:
                q = command.q_joints_rad.copy()
                q[knee] = 5.0
                daemon.io.write = write  # this cycle only
                write(t_s, period_s, JointCommand(q, command.base_q))

            daemon.io.write = beyond
        robot = hil.sim.robot
        held.append(float(robot.direction[knee] * (robot.p_target[knee] - robot.offset_rad[knee])))

    with caplog.at_level(logging.WARNING, logger="minihumanoid.daemon"):
        result, daemon, hil = run_daemon(tmp_path, script)
    assert result.exit_code == 0, result.reason
    upper = daemon.driver.upper_rad[daemon.robot.joint_index("left_knee")]
    step = 2 * daemon.table.actuators[daemon.robot.joint_index("left_knee")].ranges.p_max_rad / 65535
    assert max(held) <= upper + step < 5.0
    assert daemon.driver.clamped == 1
    messages = [r.getMessage() for r in caplog.records if "command_clamped" in r.getMessage()]
    assert messages == [
        "command_clamped: 1 joint target(s) beyond a URDF limit clamped to it before sending "
        "(1 in all; the last: left_knee 5.000 rad)"
    ]


@pytest.mark.parametrize("ongoing", [True, False], ids=["hold-at-the-end", "answering-at-the-end"])
def test_holds_and_clamps_the_rate_limit_kept_back_are_said_when_the_run_ends(
    tmp_path, caplog, ongoing: bool
) -> None:
    """The warnings are rate-limited (one a ``warn_interval_s``), and what they held back is
    said when the run ends, not lost: two clamps and three holds of the plan close together
    (the measurement saying the robot did not answer, as a quiet bus makes it) — and a last
    hold still going on when the walk ends, or none."""
    from dataclasses import replace

    clamp_at, hold_at = (FAULT_AT_CYCLE, FAULT_AT_CYCLE + 10), (FAULT_AT_CYCLE + 20, FAULT_AT_CYCLE + 40)
    patched = []

    def script(daemon: Daemon, hil: HardwareInTheLoop, clock: SimulatedRobotClock) -> None:
        if patched:
            return
        patched.append(True)
        knee = daemon.robot.joint_index("left_knee")
        write, read = daemon.io.write, daemon.io.read

        def beyond(t_s: float, period_s: float, command: JointCommand) -> None:
            if daemon.cycle in clamp_at:
                q = command.q_joints_rad.copy()
                q[knee] = 5.0
                command = JointCommand(q, command.base_q)
            write(t_s, period_s, command)

        def quiet(t_s: float, period_s: float):
            measurement = read(t_s, period_s)
            held = daemon.cycle in hold_at or daemon.cycle == FAULT_AT_CYCLE + 30
            held = held or (ongoing and bool(daemon.stop_reason))
            return replace(measurement, answered=False) if held else measurement

        daemon.io.write, daemon.io.read = beyond, quiet

    with caplog.at_level(logging.WARNING, logger="minihumanoid.daemon"):
        result, daemon, _ = run_daemon(tmp_path, script, warn_interval_s=60.0)
    assert result.exit_code == 0, result.reason
    said = [r.getMessage() for r in caplog.records]
    clamps = [m for m in said if m.startswith("command_clamped")]
    assert clamps == [
        "command_clamped: 1 joint target(s) beyond a URDF limit clamped to it before sending "
        "(1 in all; the last: left_knee 5.000 rad)",
        "command_clamped: 1 joint target(s) beyond a URDF limit clamped to it before sending "
        "(2 in all; the last: left_knee 5.000 rad)",
    ], clamps
    holds = [m for m in said if m.startswith(("stall: the robot did not answer", "stall: 2 more hold(s)"))]
    assert len(holds) == 2, holds
    assert holds[0].startswith("stall: the robot did not answer for 1 cycle(s) (4 ms"), holds
    if ongoing:  # the walk's standing end held from the stop on, said at the end with the
        # two single-cycle holds the rate limit kept back
        pattern = r"stall: the robot did not answer for (\d+) cycle\(s\).* \(2 more hold\(s\), 2 cycles"
        last = re.match(pattern, holds[1])
        assert last and int(last[1]) >= 10, holds
        assert result.held_cycles == 3 + int(last[1]), (result.held_cycles, holds)
    else:  # the two the rate limit kept back, said when the walk ends
        assert holds[1] == (
            "stall: 2 more hold(s) of the plan, 2 cycles, since the last warning (the robot not "
            "answering: some bus quiet)"
        ), holds
        assert result.held_cycles == 3


def test_the_simulator_s_duty_budget_lets_bursts_through_and_holds_the_long_run_below_rt_throttling() -> None:
    """hil's CPU budget (runtime/hil.py DutyBudget): a catch-up burst at full speed is not
    paused; a simulator that would need 100 % of a core for 3 s is held to DUTY_LIMIT with
    short pauses, and no second of it reaches the kernel's RT throttle (95 %)."""
    from minihumanoid.runtime.hil import DUTY_BURST_S, DUTY_LIMIT, DutyBudget

    step_ns = 1_000_000
    burst = DutyBudget()
    # 30 ms of back-to-back steps, then its usual 60 %: never a pause
    pauses = [burst.pause_after(step_ns, step_ns) for _ in range(30)]
    pauses += [burst.pause_after(step_ns, 0.6 * step_ns) for _ in range(1000)]
    assert max(pauses) == 0.0
    # saturated for 3 s: every step's CPU is its wall time, and the pauses it is given
    budget, wall_ns, used = DutyBudget(), [], []
    pause_ns = 0.0
    while sum(wall_ns) < 3e9:
        wall_ns.append(step_ns + pause_ns)
        used.append(step_ns)
        pause_ns = budget.pause_after(wall_ns[-1], used[-1])
        assert pause_ns <= 2.5 * step_ns  # short pauses, never a stall
    t = np.cumsum(wall_ns)
    cpu = np.cumsum(used)
    for start in np.arange(0.0, t[-1] - 1e9, 0.1e9):  # every 1 s window
        a, b = np.searchsorted(t, [start, start + 1e9])
        share = (cpu[b - 1] - cpu[a]) / (t[b - 1] - t[a])
        assert share < 0.95 and share < DUTY_LIMIT + DUTY_BURST_S + 0.01, (start, share)
    assert (cpu[-1] - cpu[len(cpu) // 2]) / (t[-1] - t[len(t) // 2]) == pytest.approx(DUTY_LIMIT, abs=0.01)
