"""``minihumanoid servo`` against the emulated servos: the simulated robot (``hil``, real
PyBullet, hanging on its gantry) on python-can's virtual buses in this process, the tool
on the same channels as a bring-up engineer would run it."""

from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from minihumanoid.drivers.bus_lock import LOCK_DIR_ENV, BusLock
from minihumanoid.runtime.config import load_config
from tests.helpers import run_cli, run_main

ROOT = Path(__file__).resolve().parents[1]


def _virtual_config(path: Path) -> Path:
    run = uuid.uuid4().hex[:8]
    text = (ROOT / "configs" / "robot.toml").read_text()
    for i in range(3):
        text = text.replace(
            f'interface = "socketcan"\nchannel = "can{i}"',
            f'interface = "virtual"\nchannel = "servo-{run}-{i}"',
        )
    path.write_text(text)
    return path


def _mini_cheetah_config(path: Path) -> Path:
    """The virtual configuration with every servo a mini-cheetah (6-byte MIT replies)."""
    table = (ROOT / "controllers" / "description" / "actuators.toml").read_text()
    assert 'model = "damiao-4310"' in table
    (path.parent / "actuators.toml").write_text(
        table.replace('model = "damiao-4310"', 'model = "mini-cheetah"')
    )
    config = _virtual_config(path)
    config.write_text(
        config.read_text().replace('actuators = ""', f'actuators = "{path.parent / "actuators.toml"}"')
    )
    return config


@pytest.fixture(params=["damiao-4310"])
def robot(request, tmp_path, monkeypatch):
    """The emulated robot answering on the configuration's virtual buses, in a thread."""
    from minihumanoid.runtime.hil import HardwareInTheLoop

    monkeypatch.setenv(LOCK_DIR_ENV, str(tmp_path / "locks"))
    make = _mini_cheetah_config if request.param == "mini-cheetah" else _virtual_config
    config_path = make(tmp_path / "robot.toml")
    hil = HardwareInTheLoop(load_config(config_path))
    stop = threading.Event()
    thread = threading.Thread(target=hil.run, kwargs={"should_stop": stop.is_set}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30.0  # stepping, so answering (its set-up may take a while)
    while hil.status.sim_s <= 0.01 and time.monotonic() < deadline:
        time.sleep(0.01)
    yield config_path, hil
    stop.set()
    thread.join(timeout=10.0)
    hil.close()


def servo(config: Path, *args: str):  # noqa: ANN201
    # the emulated servos answer from a thread of this process, sharing its GIL with the tool:
    # on a slow machine that took over the tool's 20 ms for a real servo, so 500 here
    if "--timeout-ms" not in args:
        args = ("--timeout-ms", "500", *args)
    return run_main("servo", "--config", str(config), "--bus", "left_leg", "--json", *args)


def rows(proc) -> list[dict]:  # noqa: ANN001
    return [json.loads(line) for line in proc.stdout.splitlines()]


def test_scan_finds_each_servo_of_the_bus_and_info_reads_it(robot) -> None:
    config, hil = robot
    table = hil.table.on_bus("left_leg")
    proc = servo(config, "scan", "--ids", "1-0x3F")
    assert proc.returncode == 0, proc.stderr
    found = rows(proc)
    assert [(r["servo_id"], r["master_id"]) for r in found] == [(a.servo_id, a.master_id) for a in table]
    assert all(r["state"] == "disabled" for r in found)
    proc = servo(config, "info")
    assert proc.returncode == 0, proc.stderr
    info = {r["joint"]: r for r in rows(proc)}
    assert list(info) == [a.joint for a in table]
    q, _ = hil.sim.physics.joint_state()
    for actuator in table:
        row = info[actuator.joint]
        i = hil.table.actuators.index(actuator)
        assert row["joint_position_rad"] == pytest.approx(q[i], abs=2e-3)  # 16-bit position over +-12.5 rad
        assert row["t_mos_c"] > 0 and row["state"] == "disabled" and row["model"] == actuator.model


def test_enable_disable_and_clear_change_what_the_servo_reports(robot) -> None:
    config, hil = robot
    proc = servo(config, "enable", "left_knee")
    assert proc.returncode == 0 and rows(proc)[0]["state"] == "enabled", proc.stderr
    knee = hil.table.actuators.index(next(a for a in hil.table.actuators if a.joint == "left_knee"))
    assert hil.sim.robot.state[knee] == 1
    proc = servo(config, "disable", "left_knee")
    assert proc.returncode == 0 and rows(proc)[0]["state"] == "disabled"
    assert hil.sim.robot.state[knee] == 0
    assert servo(config, "clear", "left_knee").returncode == 0
    proc = servo(config, "zero", "left_knee")
    assert proc.returncode == 2 and "--yes" in proc.stderr  # a calibration change is asked for


def test_move_walks_one_joint_to_its_target_within_limits_then_leaves_it_limp(robot) -> None:
    config, hil = robot
    actuators = hil.table.actuators
    knee = next(i for i, a in enumerate(actuators) if a.joint == "left_knee")
    q0 = float(hil.sim.physics.joint_state()[0][knee])
    target = float(np.clip(q0 + 0.3, actuators[knee].lower_rad + 0.05, actuators[knee].upper_rad - 0.05))
    started = time.monotonic()
    proc = servo(config, "move", "left_knee", f"{target:.4f}", "--speed", "0.5")
    assert proc.returncode == 0, proc.stderr
    (result,) = rows(proc)
    assert result["measured_rad"] == pytest.approx(target, abs=0.05)  # held there before the release
    assert time.monotonic() - started >= abs(target - q0) / 0.5  # no faster than asked
    a = actuators[knee]
    assert hil.sim.robot.p_target[knee] == pytest.approx(a.direction * target + a.offset_rad, abs=1e-3)
    assert hil.sim.robot.state[knee] == 0  # limp after the move


def test_a_target_beyond_the_limits_or_an_unknown_joint_sends_nothing(robot) -> None:
    config, hil = robot
    knee = next(a for a in hil.table.actuators if a.joint == "left_knee")
    before = hil.sim.robot.frames_received
    for args, message in (
        (["move", "left_knee", str(knee.upper_rad + 0.1)], "is outside its limits"),
        (["move", "left_knee", "nan"], "finite"),
        (["enable", "right_knee"], "not a joint on bus left_leg"),
        (["info", "elbow"], "not a joint on bus left_leg"),
    ):
        proc = servo(config, *args)
        assert proc.returncode == 2 and message in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1
    time.sleep(0.05)
    assert hil.sim.robot.frames_received == before


def test_a_bus_a_daemon_owns_is_refused_naming_it(robot) -> None:
    config, hil = robot
    settings = load_config(config).buses["left_leg"]
    before = hil.sim.robot.frames_received
    with BusLock("left_leg", settings["interface"], settings["channel"]) as lock:
        lock.acquire("a minihumanoid daemon")
        proc = servo(config, "scan")
        assert proc.returncode == 2
        assert (
            f"bus left_leg (virtual {settings['channel']}) is owned by a minihumanoid daemon (pid"
            in proc.stderr
        )
    assert hil.sim.robot.frames_received == before  # nothing was sent
    assert servo(config, "info", "left_knee").returncode == 0  # released: the tool may use it again


def test_no_servo_on_the_bus_is_exit_1(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv(LOCK_DIR_ENV, str(tmp_path / "locks"))
    config = _virtual_config(tmp_path / "robot.toml")  # nobody on these channels
    proc = servo(config, "--timeout-ms", "5", "scan", "--ids", "1-4")
    assert proc.returncode == 1 and "no servo answered on ids 1-4" in proc.stderr
    proc = servo(config, "--timeout-ms", "5", "info", "left_knee")
    assert proc.returncode == 1 and "left_knee (servo 0x" in proc.stderr
    proc = servo(config, "--timeout-ms", "5", "move", "left_knee", "0.3")  # ENABLE unanswered: DISABLE tried
    assert proc.returncode == 1 and "DISABLE not confirmed after 5 tries" in proc.stderr, proc.stderr


def test_a_daemon_refuses_a_bus_another_process_holds(tmp_path, monkeypatch) -> None:
    """The lock works both ways: a daemon started while the servo tool (or another daemon)
    holds one of its buses stops before it opens any, naming the bus and the holder."""
    from minihumanoid.drivers.faults import FaultCode
    from minihumanoid.runtime.daemon import Daemon

    monkeypatch.setenv(LOCK_DIR_ENV, str(tmp_path / "locks"))
    path = _virtual_config(tmp_path / "robot.toml")
    text = (
        path.read_text()
        .replace("sched_fifo = true", "sched_fifo = false")
        .replace("lock_memory = true", "lock_memory = false")
    )
    path.write_text(text.replace('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/127.0.0.1:0"]'))
    config = load_config(path)
    settings = config.buses["right_leg"]
    with BusLock("right_leg", settings["interface"], settings["channel"]) as lock:
        lock.acquire("minihumanoid servo")
        result = Daemon(config).run()
    assert result.exit_code == 1 and result.fault.code == FaultCode.BUS_UNAVAILABLE
    assert (
        f"bus right_leg (virtual {settings['channel']}) is owned by minihumanoid servo (pid" in result.fault
    )


def test_a_bus_that_will_not_open_is_one_line_with_the_fix(tmp_path, monkeypatch) -> None:
    """SocketCAN as this kernel has it or not: the daemon's fault and the tool's refusal say
    what to do (load can_raw, or the interface is missing or down), never a traceback."""
    from minihumanoid.drivers.faults import FaultCode
    from minihumanoid.runtime.daemon import Daemon

    monkeypatch.setenv(LOCK_DIR_ENV, str(tmp_path / "locks"))
    channel = f"mhnone{uuid.uuid4().hex[:6]}"  # no such interface on any machine
    fixes = ("modprobe can_raw", f"no interface {channel}", f"`ip link set {channel} up")
    proc = run_main("servo", "--interface", "socketcan", "--channel", channel, "--bus", "left_leg", "scan")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert any(fix in proc.stderr for fix in fixes), proc.stderr
    text = (ROOT / "configs" / "robot.toml").read_text().replace('"can0"', f'"{channel}"', 1)
    text = text.replace("sched_fifo = true", "sched_fifo = false").replace(
        "lock_memory = true", "lock_memory = false"
    )
    path = tmp_path / "robot.toml"
    path.write_text(text.replace('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/127.0.0.1:0"]'))
    result = Daemon(load_config(path)).run()
    assert result.exit_code == 1 and result.fault.code == FaultCode.BUS_UNAVAILABLE
    assert any(fix in result.fault for fix in fixes), result.fault


def test_a_serial_adapter_without_pyserial_is_one_line_with_the_fix() -> None:
    """python-can's slcan needs pyserial (not a dependency: most robots use SocketCAN): one
    line that says so and how to get it, not python-can's notice beside the error."""
    import importlib.util

    if importlib.util.find_spec("serial") is not None:
        pytest.skip("pyserial is installed here: the adapter's own error would be another")
    # (its own process: python-can's notice comes when it first imports slcan)
    proc = run_cli("servo", "--interface", "slcan", "--channel", "/dev/ttyNONE", "--bus", "left_leg", "scan")
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "The serial module is not installed" in lines[0] and "`pip install pyserial`" in lines[0]


@pytest.mark.parametrize("robot", ["mini-cheetah"], indirect=True)
def test_servos_of_the_six_byte_mit_layout_are_found_read_and_moved(robot) -> None:
    """The emulated servos answer in the mini-cheetah's 6 bytes (the full id, p, v, t): the
    tool finds them, reads their position, moves one, releases it; no state or temperature
    is invented; and the daemon refuses the table, naming why."""
    config, hil = robot
    table = hil.table.on_bus("left_leg")
    assert {a.model for a in table} == {"mini-cheetah"}
    proc = servo(config, "scan", "--ids", "1-0x3F")
    assert proc.returncode == 0, proc.stderr
    found = rows(proc)
    assert [(r["servo_id"], r["master_id"]) for r in found] == [(a.servo_id, a.master_id) for a in table]
    assert all(r["state"] == "unreported" and len(r["frame"]) == 12 for r in found)  # 6 bytes
    info = {r["joint"]: r for r in rows(servo(config, "info"))}
    q, _ = hil.sim.physics.joint_state()
    for actuator in table:
        row = info[actuator.joint]
        assert row["joint_position_rad"] == pytest.approx(q[hil.table.actuators.index(actuator)], abs=2e-3)
        assert row["t_mos_c"] is None and row["state"] == "unreported"
    knee = next(i for i, a in enumerate(hil.table.actuators) if a.joint == "left_knee")
    target = float(q[knee]) + 0.2
    proc = servo(config, "move", "left_knee", f"{target:.4f}", "--speed", "0.5")
    assert proc.returncode == 0, proc.stderr
    assert rows(proc)[0]["measured_rad"] == pytest.approx(target, abs=0.05)
    assert hil.sim.robot.state[knee] == 0  # limp after the move
    refused = run_main("check-config", str(config))
    assert refused.returncode == 2, refused.stdout
    assert "6-byte MIT layout, which the daemon's driver does not read" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
