"""The daemon's configuration and commands: validation up front, errors that name the key,
nothing sent on a bad file, commands rejected with their reason."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import can
import pytest

from minihumanoid.runtime.cli import main
from minihumanoid.runtime.commands import CommandLimits, CommandRejected, RateLimiter, parse_command
from minihumanoid.runtime.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]
ROBOT_TOML = (ROOT / "configs" / "robot.toml").read_text()


def virtual_config(channel_prefix: str) -> str:
    """configs/robot.toml with python-can virtual buses (in-process, no network)."""
    text = ROBOT_TOML
    for i in range(3):
        text = text.replace(
            f'interface = "socketcan"\nchannel = "can{i}"',
            f'interface = "virtual"\nchannel = "{channel_prefix}{i}"',
        )
    return text


def check_config(tmp_path: Path, text: str, capsys) -> tuple[int, str]:
    path = tmp_path / "c.toml"
    path.write_text(text)
    try:
        code = main(["check-config", str(path)])
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


def test_shipped_configs_validate() -> None:
    # the robot at 250 Hz; the simulated robot's configurations at 125, as it shares the CPUs
    for name, rate_hz in (("robot.toml", 250.0), ("hil-vcan.toml", 125.0)):
        config = load_config(ROOT / "configs" / name)
        assert config.rate_hz == rate_hz and set(config.buses) == {"left_leg", "right_leg", "arms"}
        assert config["telemetry"]["listen"] == ["tcp/127.0.0.1:7447"]  # loopback only by default


def test_the_whole_body_settings_are_the_defaults_and_each_can_be_changed(tmp_path) -> None:
    shipped = load_config(ROOT / "configs" / "robot.toml").controller
    assert (shipped.ankle_damping.damping_nm_s_rad, shipped.ankle_damping.recovery_s) == (7.0, 0.5)
    assert shipped.pole_factors == (0.5, 0.5) and shipped.gait.double_support_s == 0.3
    assert shipped.vertical_bandwidth_rad_s == pytest.approx((0.4 * 300.0) ** 0.5)  # left out: from K_z
    assert shipped.rate_hz == 250.0  # the loop's
    path = tmp_path / "changed.toml"
    table = re.search(r"\[controller\.ankle_damping\].*?recovery_s = [^\n]*\n", ROBOT_TOML, re.DOTALL)
    text = ROBOT_TOML.replace(table[0], "")  # the table gone, and the damping off:
    text = text.replace('preset = "whole_body"', 'preset = "whole_body"\nankle_damping = false')
    text = text.replace("# vertical_bandwidth_rad_s = 11.0", "vertical_bandwidth_rad_s = 10.0")
    text = text.replace("double_support_s = 0.3", "double_support_s = 0.1")
    path.write_text(text)
    changed = load_config(path).controller
    assert changed.ankle_damping is None and changed.vertical_bandwidth_rad_s == 10.0
    assert changed.gait.double_support_s == 0.1
    # w_z from K_z only under VLF coupling, as the lockstep does; 10 rad/s otherwise
    path.write_text(ROBOT_TOML.replace('coupling = "vlf"', 'coupling = "reset"'))
    assert load_config(path).controller.vertical_bandwidth_rad_s == 10.0
    path.write_text(
        ROBOT_TOML.replace("# vertical_bandwidth_rad_s = 11.0", "vertical_bandwidth_rad_s = 0.01")
    )
    with pytest.raises(
        ConfigError, match=r"^controller.vertical_bandwidth_rad_s: 0.01 is outside \[0.1, 100\]"
    ):
        load_config(path)


def test_the_paper_preset_gives_the_paper_values_under_what_the_file_sets(tmp_path) -> None:
    path = tmp_path / "paper.toml"
    path.write_text(ROBOT_TOML.replace('preset = "whole_body"', 'preset = "paper"'))
    paper = load_config(path).controller
    # what the file sets, over the paper's values
    assert paper.pole_factors == (0.5, 0.5) and paper.C == (40.0, 40.0, 40.0)
    assert paper.gait.double_support_s == 0.3 and paper.ankle_damping.damping_nm_s_rad == 7.0
    assert paper.vertical_bandwidth_rad_s == 10.0  # left out: the paper's, not derived from K_z
    lines = [line for line in ROBOT_TOML.splitlines() if not line.startswith(("pole_factors", "C ="))]
    path.write_text("\n".join(lines).replace('preset = "whole_body"', 'preset = "paper"'))
    assert load_config(path).controller.pole_factors == (1.5, 1.5)
    assert load_config(path).controller.C == (50.0, 50.0, 50.0)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("[controller.gait]", "[gait]", r"^gait: moved to controller.gait"),
        ("joint_acceleration_limit_rad_s2 = 200.0", "", None),
        ("damping_nm_s_rad = 7.0", "", None),
        ("[controller]", "[controller]\nankle_recovery_s = 0.5", r"^controller.ankle_recovery_s: moved to"),
        ("[controller]", "[controller]\nrate_hz = 100.0", r"^controller.rate_hz: unknown key"),
        (
            'preset = "whole_body"',
            'preset = "fast"',
            r"^controller.preset: 'fast' is not one of paper, whole_body",
        ),
    ],
)
def test_keys_of_the_old_layout_and_of_the_loop_are_named(
    tmp_path, old: str, new: str, message: str | None
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(ROBOT_TOML.replace(old, new, 1))
    if message is None:  # a key left out: the preset's
        load_config(path)
        return
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_the_lockstep_takes_the_whole_body_settings_behind_pybullet_only() -> None:
    from dataclasses import replace

    from minihumanoid.runtime.lockstep import controller_config
    from minihumanoid.sim.scenarios import BUILTIN

    fig10 = controller_config(BUILTIN["fig10"])
    assert fig10.vertical_bandwidth_rad_s == pytest.approx(2.0) and fig10.pole_factors == (0.5, 0.5)
    assert fig10.ankle_damping is not None and fig10.gait.double_support_s == 0.3
    assert controller_config(replace(BUILTIN["fig10"], coupling="reset")).vertical_bandwidth_rad_s == 10.0
    kinematic = controller_config(BUILTIN["fig6"])  # the paper's simplified-dynamics values
    assert kinematic.vertical_bandwidth_rad_s == 10.0 and kinematic.pole_factors == (1.5, 1.5)
    assert kinematic.ankle_damping is None and kinematic.gait.double_support_s == 0.1


def test_check_config_ok(tmp_path, capsys) -> None:
    assert main(["check-config", str(ROOT / "configs" / "robot.toml")]) == 0
    assert "ok — robot 'robot', 250 Hz" in capsys.readouterr().out


BAD_CONFIGS = [  # (text in configs/robot.toml, replaced by, the error expected)
    ("rate_hz = 250.0", "rat_hz = 250.0", r"loop.rat_hz: unknown key"),
    ("rate_hz = 250.0", 'rate_hz = "fast"', r"loop.rate_hz: expected a number, got 'fast'"),
    ("rate_hz = 250.0", "rate_hz = 5000.0", r"loop.rate_hz: 5000.0 is outside \[1, 2000\]"),
    ("rate_hz = 250.0", "rate_hz = 1000.0", r"loop.rate_hz: bus left_leg: 6 servos, .* exceeds the 80 %"),
    ("K = [300.0, 300.0, 300.0]", "K = [300.0, 300.0]", r"controller.K: expected 3 values, got 2"),
    (
        "vlf_z_above_scale = 1.0",
        "vlf_z_above_scale = 1.5",
        r"controller.vlf_z_above_scale: 1.5 is outside \[0, 1\]",
    ),
    (
        'coupling = "vlf"',
        'coupling = "loose"',
        r"controller.coupling: 'loose' is not one of none, reset, vlf",
    ),
    ("fall_tilt_rad = 0.5", "fall_tilt_rad = nan", r"safety.fall_tilt_rad: nan is outside"),
    ("sched_fifo = true", "sched_fifo = 1", r"realtime.sched_fifo: expected true or false, got 1"),
    ("spin_us = 0.0", "spin_us = 4000.0", r"realtime.spin_us: 4000 us is not within the loop's period"),
    ("spin_us = 0.0", "spin_us = -1.0", r"realtime.spin_us: -1"),
    ("prewarm_us = 800.0", "prewarm_us = 4000.0", r"realtime.prewarm_us: 4000 us is not within the loop's"),
    ("prewarm_us = 800.0", "prewarm_us = -5.0", r"realtime.prewarm_us: -5"),
    ("prewarm_us = 800.0", "prewarm_us = nan", r"realtime.prewarm_us: nan is outside"),
    ("cpu_latency_us = 0 ", "cpu_latency_us = -2 ", r"realtime.cpu_latency_us: -2 is outside \[-1, 1e\+06\]"),
    ("cpu_latency_us = 0 ", "cpu_latency_us = 0.5 ", r"realtime.cpu_latency_us: expected an integer"),
    ("connect = []", 'connect = ["tcp/127.0.0.1:0"]', r"telemetry.connect: tcp/127.0.0.1:0: port 0 is not"),
    ("connect = []", 'connect = ["tcp/127.0.0.1:000"]', r"telemetry.connect: tcp/127.0.0.1:000: port 0 is"),
    (
        "connect = []",
        'connect = ["tcp/10.0.0.1:7447"]',
        r"telemetry.connect: tcp/10.0.0.1:7447 takes commands from the network without TLS",
    ),
    (
        'listen = ["tcp/127.0.0.1:7447"]',
        'listen = ["localhost"]',
        r"telemetry.listen\[0\]: 'localhost' is not a Zenoh endpoint",
    ),
    (
        'listen = ["tcp/127.0.0.1:7447"]',
        'listen = ["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7448"]',
        r"telemetry.listen: tcp/0.0.0.0:7448 accepts commands from the network without TLS",
    ),
    (
        'listen = ["tcp/127.0.0.1:7447"]',
        'listen = ["udp/[fe80::1]:7447"]',
        r"telemetry.listen: udp/\[fe80::1\]:7447 accepts .*allow_insecure_network = true",
    ),
    ('source = "zenoh"', 'source = "scenario"', r"commands.scenario: missing"),
    (
        'listen = ["tcp/127.0.0.1:7447"]',
        'listen = ["tcp/127.0.0.1:99999"]',  # no such port
        r"telemetry.listen\[0\]: 'tcp/127.0.0.1:99999' is not a Zenoh endpoint",
    ),
    ("[buses.arms]", "[buses.spare]", r"buses.arms: missing; joints left_shoulder_pitch"),
    ('channel = "can2"', 'channel = "can2"\nbitrat = 1', r"buses.arms.bitrat: not a setting of .*socketcan"),
    ('interface = "socketcan"', 'interface = "canbus9000"', r"buses.left_leg.interface: 'canbus9000' is not"),
    ("[robot]", "[robots]\n[robot]", r"robots: unknown section"),
    (
        "[controller.gait]",
        "[controller.gait]\nplanning_height_m = [0.3, 0.2]",  # reversed (inf or NaN: divided by zero)
        r"controller.gait: gait planning_height_m must be 0 < low <= high <= 2 m, got \[0.3, 0.2\]",
    ),
]


@pytest.mark.parametrize(("old", "new", "message"), BAD_CONFIGS)
def test_bad_configs_exit_2_naming_the_key(tmp_path, capsys, old, new, message) -> None:
    assert old in ROBOT_TOML
    code, err = check_config(tmp_path, ROBOT_TOML.replace(old, new, 1), capsys)
    assert code == 2
    assert re.search(message, err), err
    assert err.count("\n") == 1  # one line


@pytest.mark.parametrize(
    "listen",
    [
        '["tcp/127.0.0.2:7447"]',
        '["tcp/localhost:7447"]',
        '["tcp/[::1]:7447"]',
        '["tls/0.0.0.0:7447"]',
        '["quic/192.0.2.1:7447"]',
    ],
)
def test_loopback_and_tls_listeners_are_accepted(tmp_path, capsys, listen: str) -> None:
    text = ROBOT_TOML.replace('listen = ["tcp/127.0.0.1:7447"]', f"listen = {listen}", 1)
    if "tls/" in listen or "quic/" in listen:  # needs the file with its certificates
        (tmp_path / "zenoh.json5").write_text("{}")
        text = text.replace("[telemetry]", f'[telemetry]\nzenoh_config = "{tmp_path / "zenoh.json5"}"', 1)
    assert check_config(tmp_path, text, capsys)[0] == 0


def test_a_network_listener_needs_its_explicit_allowance(tmp_path, capsys) -> None:
    text = ROBOT_TOML.replace('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/0.0.0.0:7447"]', 1)
    assert check_config(tmp_path, text, capsys)[0] == 2
    allowed = text.replace("[telemetry]", "[telemetry]\nallow_insecure_network = true", 1)
    assert check_config(tmp_path, allowed, capsys)[0] == 0


def test_an_extra_bus_is_refused(tmp_path, capsys) -> None:
    text = ROBOT_TOML + '\n[buses.spare]\ninterface = "socketcan"\nchannel = "can3"\n'
    code, err = check_config(tmp_path, text, capsys)
    assert code == 2 and "buses.spare: no joint is on this bus" in err


def test_a_bad_config_sends_nothing(tmp_path, capsys) -> None:
    """The daemon validates before it opens a bus: a listener on the configured channel sees
    no frame."""
    text = virtual_config("mh-badconfig-").replace("d_z_m = 0.26", "d_z_m = 2.6")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    listener = can.Bus(interface="virtual", channel="mh-badconfig-0")
    try:
        with pytest.raises(SystemExit) as exc:
            main(["run", "--config", str(path)])
        assert exc.value.code == 2
        assert "lifecycle.d_z_m: 2.6 is outside [0.15, 0.4]" in capsys.readouterr().err
        assert listener.recv(0.2) is None
    finally:
        listener.shutdown()


LIMITS = CommandLimits()


@pytest.mark.parametrize(
    ("key", "payload", "reason"),
    [
        ("velocity", b'{"vx": NaN}', "vx: must be finite, got nan"),
        ("velocity", b'{"vx": Infinity}', "vx: must be finite"),
        ("velocity", b'{"vx": 0.5}', "vx: 0.5 m/s is outside [-0.3, 0.3]"),
        ("velocity", b'{"vx": "fast"}', "vx: expected a number, got 'fast'"),
        ("velocity", b'{"vx": true}', "vx: expected a number, got True"),
        ("velocity", b'{"speed": 0.1}', "velocity: unknown field 'speed'"),
        ("velocity", b"[0.1, 0, 0]", "velocity: expected a JSON object, got list"),
        ("velocity", b"vx=0.1", "velocity: payload is not JSON"),
        ("height", b'{"d_z": 0.05}', "d_z: 0.05 m is outside [0.15, 0.4]"),
        ("height", b"{}", "height: missing field 'd_z'"),
        ("mode", b'{"mode": "run"}', "mode: 'run' is not one of walk, stand, stop"),
        ("mode", b'{"mode": 1}', "mode: 1 is not one of walk, stand, stop"),
        ("jump", b"{}", "unknown command 'jump'"),
    ],
)
def test_bad_commands_are_rejected_with_the_reason(key, payload, reason) -> None:
    with pytest.raises(CommandRejected) as exc:
        parse_command(key, payload, LIMITS)
    assert reason in str(exc.value)


def test_good_commands_update_the_gait_command() -> None:
    from minihumanoid.controllers.gait import GaitCommand

    command = GaitCommand(height_m=0.26, mode="stand")
    command = parse_command("velocity", b'{"vx": 0.1, "yaw_rate": -0.2}', LIMITS).apply(command)
    command = parse_command("height", b'{"d_z": 0.3}', LIMITS).apply(command)
    command = parse_command("mode", b'{"mode": "walk"}', LIMITS).apply(command)
    assert command == GaitCommand(0.1, 0.0, -0.2, 0.3, "walk")
    stop = parse_command("mode", b'{"mode": "stop"}', LIMITS)
    assert stop.stops and stop.apply(command).mode == "stand"  # the lifecycle disables after
    assert not math.isnan(command.vx_m_s)


def test_commands_are_rate_limited_per_key() -> None:
    limiter = RateLimiter(max_rate_hz=10.0)
    assert limiter.allow("velocity", 0.0)
    assert not limiter.allow("velocity", 0.05)  # 20 Hz: too fast
    assert limiter.allow("height", 0.05)  # another key has its own budget
    assert limiter.allow("velocity", 0.1)


DESCRIPTION = ROOT / "controllers" / "description"


def _plays(scenario: object) -> str:
    """configs/robot.toml playing ``scenario``."""
    text = ROBOT_TOML.replace('source = "zenoh"', 'source = "scenario"', 1)
    return text.replace('scenario = ""', f'scenario = "{scenario}"', 1)


def _preflight_cases(tmp_path: Path) -> list[tuple[str, str]]:
    """Configurations whose every key is valid but which describe a robot ``run`` cannot
    build: (the file's text, the error expected)."""
    urdf = tmp_path / "renamed.urdf"
    urdf.write_text(
        (DESCRIPTION / "minihumanoid.urdf").read_text().replace('joint name="left_knee"', 'joint name="lk"')
    )
    imu = tmp_path / "imu.toml"
    imu.write_text((DESCRIPTION / "actuators.toml").read_text().replace('link = "pelvis"', 'link = "hat"'))
    broken_urdf = tmp_path / "broken.urdf"
    broken_urdf.write_text("<robot name='x'><link name='a'>")
    scenario = tmp_path / "walk.toml"
    scenario.write_text("duration_s = 2.0\n[[timeline]]\nt = 0.0\nd_z = 0.9\n")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    garbage = tmp_path / "garbage.toml"
    garbage.write_bytes(bytes(range(256)) * 4)
    deep_zenoh = tmp_path / "deep.json5"
    deep_zenoh.write_text("{a: " * 50_000 + "[]" + "}" * 50_000)
    robot = 'urdf = ""'
    stiff = "K = [300.0, 300.0, 20000.0]"  # unstable at 250 Hz with the w_z it implies
    return [
        (ROBOT_TOML.replace(robot, f'urdf = "{urdf}"', 1), r"robot.actuators: joints.left_knee: not a joint"),
        (ROBOT_TOML.replace('actuators = ""', f'actuators = "{imu}"', 1), r"imu.link: 'hat' is not a link"),
        (ROBOT_TOML.replace(robot, f'urdf = "{broken_urdf}"', 1), r"robot.urdf: .*broken.urdf"),
        (ROBOT_TOML.replace(robot, 'urdf = "/dev/zero"', 1), r"robot.urdf: /dev/zero: is a character device"),
        (ROBOT_TOML.replace('"can1"', '"can0"', 1), r"buses.right_leg.channel: 'can0' is also"),
        (ROBOT_TOML.replace("K = [300.0, 300.0, 300.0]", stiff, 1), r"controller.[KC]\[2\]: VLF gains K = 2"),
        (
            _plays(tmp_path / "none.toml"),
            r"commands.scenario: .*none.toml: no such file",
        ),
        (_plays("x" * 300), r"commands.scenario: x+\.\.\.x+ \(300 characters\): File name too long"),
        # Zenoh's parser recurses: 50,000 levels crashed every command that read the file
        (ROBOT_TOML.replace("[telemetry]", f'[telemetry]\nzenoh_config = "{deep_zenoh}"', 1),
         r"telemetry.zenoh_config: .*deep.json5: values nested 50001 deep \(at most 256\)"),
        # the actuator table read as the configuration is: a regular UTF-8 file, never waited on
        (ROBOT_TOML.replace('actuators = ""', 'actuators = "/dev/zero"', 1),
         r"robot.actuators: /dev/zero: is a character device, not a TOML actuator table"),
        (ROBOT_TOML.replace('actuators = ""', f'actuators = "{fifo}"', 1),
         r"robot.actuators: .*fifo.toml: is a FIFO, not a TOML actuator table"),
        (ROBOT_TOML.replace('actuators = ""', f'actuators = "{garbage}"', 1),
         r"robot.actuators: .*garbage.toml: not a text \(UTF-8\) file"),
        (
            _plays(scenario),
            r"commands.scenario: timeline\[0\].d_z: 0.9 is outside \[0.15, 0.4\] m",
        ),
    ]  # fmt: skip


def test_what_check_config_accepts_run_accepts_and_what_it_refuses_run_refuses(tmp_path: Path) -> None:
    """check-config resolves everything run needs (the URDF, the actuator table against it,
    the IMU link, one channel per bus, stable VLF gains, the scenario): each case is refused
    by both with the same line, before anything is opened."""
    import subprocess
    import sys

    for i, (text, message) in enumerate(_preflight_cases(tmp_path)):
        path = tmp_path / f"case{i}.toml"
        path.write_text(text)
        lines = []
        for args in (["check-config", str(path)], ["run", "--config", str(path)]):
            proc = subprocess.run(
                [sys.executable, "-m", "minihumanoid.runtime.cli", *args],
                capture_output=True, text=True, timeout=120,
            )  # fmt: skip
            err = proc.stderr.strip().splitlines()
            assert proc.returncode == 2 and len(err) == 1, (args, proc.returncode, proc.stderr[-600:])
            assert re.search(message, err[0]), (args, err)
            lines.append(err[0].split(": error: ", 1)[1])
        assert lines[0] == lines[1], lines  # the same reason from both
    ok = tmp_path / "plays.toml"
    ok.write_text(_plays("fig6"))
    proc = subprocess.run(
        [sys.executable, "-m", "minihumanoid.runtime.cli", "check-config", str(ok)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0 and "scenario fig6 (10 s)" in proc.stdout, proc.stderr


def test_every_command_that_takes_the_daemon_s_configuration_refuses_what_check_config_refuses(
    tmp_path: Path,
) -> None:
    """The recorder, the bridge, hil and the servo tool resolve the robot a configuration
    describes as check-config does: a URDF it cannot build is one line from each (was a
    traceback from bridge; accepted by record; three lines from servo, urdfdom's own)."""
    from tests.helpers import run_cli, run_main

    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'>")
    path = tmp_path / "broken.toml"
    path.write_text(ROBOT_TOML.replace('urdf = ""', f'urdf = "{broken}"', 1))
    for args in (
        ["check-config", str(path)],
        ["record", "--config", str(path), "--out", str(tmp_path / "rec"), "--duration", "1"],
        ["bridge", "--config", str(path), "--duration", "1"],
        ["hil", "--config", str(path), "--duration", "1"],
        ["servo", "--config", str(path), "--bus", "left_leg", "scan", "--ids", "1-3"],
    ):
        # (servo in its own process: urdfdom writes its parse errors on fd 2 itself)
        proc = run_cli(*args) if args[0] == "servo" else run_main(*args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, (args[0], proc.returncode, proc.stderr[-600:])
        assert "robot.urdf" in lines[0], (args[0], lines)
    assert not (tmp_path / "rec").exists()  # nothing recorded


def test_files_that_are_not_configurations_are_refused_without_blocking(tmp_path: Path, capsys) -> None:
    """A FIFO (no writer: opening it must not wait), /dev/zero (endless), a directory, a null
    byte or an overlong path, nesting thousands deep, a huge file: exit 2, one short line."""

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000)
    deep_tables = tmp_path / "deep_tables.toml"
    deep_tables.write_text("a = " + "{b = " * 3000 + "1" + "}" * 3000)
    huge = tmp_path / "huge.toml"
    with huge.open("wb") as f:
        f.truncate(80 * 1024 * 1024)  # sparse: costs no disk
    cases = [
        (str(fifo), "is a FIFO, not a configuration file"),
        ("/dev/zero", "is a character device, not a configuration file"),
        (str(tmp_path), "is a directory"),
        (str(tmp_path / "a\x01b"), "no such file"),
        ("x" * 5000, "(5000 characters)"),
        (str(deep), "not valid TOML: values nested too deep"),
        (str(deep_tables), "not valid TOML: values nested too deep"),
        (str(huge), "more than a configuration file may hold"),
    ]
    for path, message in cases:
        try:
            code = main(["check-config", path])
        except SystemExit as exc:
            code = exc.code
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and message in err, (path[:50], err[:300])
        assert len(err) < 600, err[:300]  # the path shown by its ends
    with pytest.raises(ConfigError, match="null byte"):
        load_config("robot\x00.toml")


def test_the_json_schema_agrees_with_the_validator(tmp_path: Path) -> None:
    """check-config --schema: the shipped configurations and the built-in scenarios validate
    against it (a real JSON Schema validator), and values the validator refuses it refuses."""
    import contextlib
    import io
    import json
    import tomllib

    import jsonschema

    from minihumanoid.sim.scenarios import BUILTIN

    schemas = {}
    for kind in ("config", "scenario"):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["check-config", "--schema", kind]) == 0
        schemas[kind] = json.loads(out.getvalue())
        jsonschema.Draft202012Validator.check_schema(schemas[kind])
    config = jsonschema.Draft202012Validator(schemas["config"])
    for name in ("robot.toml", "hil-vcan.toml", "hil-udp.toml"):
        config.validate(tomllib.loads((ROOT / "configs" / name).read_text()))
    scenario = jsonschema.Draft202012Validator(schemas["scenario"])
    for builtin in BUILTIN.values():
        data = builtin.to_dict()
        data.pop("source")
        scenario.validate(json.loads(json.dumps(data)))
    for old, new, _ in BAD_CONFIGS[:8]:
        data = tomllib.loads(ROBOT_TOML.replace(old, new, 1).replace("nan", "5.0"))
        if new.startswith(("rate_hz = 1000.0", "listen")) or "nan" in new:
            continue  # needs more than one value to judge (the bus budget, the network)
        assert not config.is_valid(data), new


def test_udp_multicast_buses_take_the_default_port_into_the_distinct_port_rule(tmp_path, capsys) -> None:
    """A udp_multicast bus without a port has python-can's default, 43113: a second bus on
    it is refused. Only validated here, no bus opened (allow_network lets the check pass
    outside a private network namespace; the buses are opened only inside one, by unshare
    in tests/test_daemon.py)."""
    text = (ROOT / "configs" / "hil-udp.toml").read_text()
    text = text.replace('interface = "udp_multicast"', 'interface = "udp_multicast"\nallow_network = true')
    assert check_config(tmp_path, text, capsys)[0] == 0
    code, err = check_config(tmp_path, text.replace("port = 43114\n", "", 1), capsys)
    assert code == 2 and "buses.right_leg.port: 43113 is also the port of bus left_leg" in err, err
