"""Hostile arguments and files, as an audit found them: each command exits 2 with one line
on stderr naming what is wrong, before anything is sent, opened, created or overwritten."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pytest

from minihumanoid.drivers.bus_lock import LOCK_DIR_ENV
from tests.helpers import ROOT, run_cli, run_main

ZERO = ["--p", "0", "--v", "0", "--kp", "0", "--kd", "0", "--t", "0"]
# a whole-body scenario that ends almost at once (only its argument checks matter here)
SHORT_PYBULLET = 'duration_s = 0.1\ndynamics = "pybullet"\n\n[[timeline]]\nt = 0.0\n'


def snapshot(folder: Path) -> dict[str, bytes | str]:
    """Every entry under ``folder``: a file's bytes, a symlink's target, a folder's mark."""
    out: dict[str, bytes | str] = {}
    for path in sorted(folder.rglob("*")):
        name = str(path.relative_to(folder))
        if path.is_symlink():
            out[name] = f"-> {os.readlink(path)}"
        elif path.is_dir():
            out[name] = "<dir>"
        else:
            out[name] = path.read_bytes()
    return out


def refused(proc, *named: str) -> str:  # noqa: ANN001
    """The one stderr line of an exit-2 refusal, which names each of ``named``."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-800:])
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr[-800:]
    assert lines[0].startswith("minihumanoid "), lines[0]
    assert ": error: " in lines[0] and "Traceback" not in proc.stderr, lines[0]
    for word in named:
        assert word in lines[0], (word, lines[0])
    assert proc.stdout == "", proc.stdout
    return lines[0]


# -- 1. can encode / decode / dbc: --ranges a float32 codec cannot hold ---------------------


@pytest.mark.parametrize(
    "ranges",
    [["1e38", "1", "1"], ["1e308", "1e308", "1e308"], ["1e-50", "1", "1"], ["12.5", "30", "10", "1e7", "5"]],
)
@pytest.mark.parametrize("command", ["encode", "decode", "dbc"])
def test_can_refuses_ranges_beyond_what_float32_encodes(command: str, ranges: list[str]) -> None:
    args = {
        "encode": ["encode", "--id", "1", *ZERO],
        "decode": ["decode", "001#7FFF7FF0000007FF"],
        "dbc": ["dbc"],
    }[command]
    line = refused(run_main("can", *args, "--ranges", *ranges), "argument --ranges", "must be within")
    assert line.startswith(f"minihumanoid can {command}: error:")


def test_can_ranges_end_at_1e6_and_within_it_decode_to_valid_json() -> None:
    import json
    import math

    for value in ("1e-6", "1e6"):
        ranges = ["--ranges", value, value, value, value, value]
        proc = run_main("can", "encode", "--id", "1", *ZERO, *ranges)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
        proc = run_main("can", "decode", "001#7FFF7FF0000007FF", *ranges)
        assert proc.returncode == 0, proc.stderr
        assert all(math.isfinite(v) for v in json.loads(proc.stdout).values() if isinstance(v, float))
    for value in ("1.000001e6", "9.9e-7"):
        proc = run_main("can", "decode", "001#7FFF7FF0000007FF", "--ranges", "12.5", "30", value)
        refused(proc, "argument --ranges", f"got '{value}'")


def test_can_encode_refuses_a_huge_range_in_its_own_process() -> None:
    # the real console script: numpy's RuntimeWarnings would be lines of its stderr
    refused(run_cli("can", "encode", "--id", "1", *ZERO, "--ranges", "1e38", "1", "1"), "--ranges")


# -- 2. sim: an output that is an input, or both outputs one file ---------------------------


def test_sim_refuses_one_file_as_both_the_recording_and_the_can_log(tmp_path: Path) -> None:
    same = tmp_path / "X.log"
    proc = run_main("sim", "fig8", "--duration", "0.1", "--can-log", str(same), "--out", str(same))
    refused(proc, "--can-log", "is the --out file itself")
    assert snapshot(tmp_path) == {}  # nothing made

    # a symlink to the recording (which does not exist yet)
    link = tmp_path / "link.log"
    link.symlink_to(tmp_path / "run.mcap")
    before = snapshot(tmp_path)
    proc = run_main(
        "sim", "fig8", "--duration", "0.1", "--can-log", str(link), "--out", str(tmp_path / "run.mcap")
    )
    refused(proc, "--can-log", "is the --out file itself")
    assert snapshot(tmp_path) == before


def test_sim_refuses_a_can_log_hard_linked_to_the_recording(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    out.write_bytes(b"kept")
    os.link(out, tmp_path / "run.log")
    before = snapshot(tmp_path)
    proc = run_main(
        "sim", "fig8", "--duration", "0.1", "--can-log", str(tmp_path / "run.log"), "--out", str(out)
    )
    refused(proc, "--can-log", "is the --out file itself")
    assert snapshot(tmp_path) == before


def test_sim_refuses_to_write_over_its_scenario_through_a_hard_link(tmp_path: Path) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT_PYBULLET)
    os.link(scenario, tmp_path / "short.mcap")
    os.link(scenario, tmp_path / "short.log")
    before = snapshot(tmp_path)
    proc = run_main("sim", str(scenario), "--out", str(tmp_path / "short.mcap"))
    refused(proc, "--out", "is the scenario file itself")
    proc = run_main(
        "sim", str(scenario), "--can-log", str(tmp_path / "short.log"), "--out", str(tmp_path / "run.mcap")
    )
    refused(proc, "--can-log", "is the scenario file itself")
    assert snapshot(tmp_path) == before
    assert scenario.read_text() == SHORT_PYBULLET


def test_sim_makes_no_can_log_when_the_recording_is_refused(tmp_path: Path) -> None:
    if not Path("/proc").is_dir():
        pytest.skip("no /proc here")
    proc = run_main("sim", "fig8", "--can-log", str(tmp_path / "new.log"), "--out", "/proc/minihumanoid.mcap")
    refused(proc, "--out /proc/minihumanoid.mcap")
    assert snapshot(tmp_path) == {}


# -- 3. cmd, record, bridge: --connect; record and demo: --out; record: --split-size --------

BAD_ENDPOINTS = [
    ("garbage", "is not a Zenoh endpoint"),
    ("", "is not a Zenoh endpoint"),
    ("tcp/127.0.0.1:99999", "is not a Zenoh endpoint"),
    ("tcp/127.0.0.1:0", "port 0"),
]


@pytest.mark.parametrize(("endpoint", "message"), BAD_ENDPOINTS)
def test_cmd_record_and_bridge_refuse_a_bad_endpoint_before_opening_anything(
    tmp_path: Path, endpoint: str, message: str
) -> None:
    out = tmp_path / "recordings"
    # (--timeout, --duration and --port 0: had one run, it would end soon, on a free port)
    commands = {
        "cmd": ["cmd", "--connect", endpoint, "--timeout", "0.5", "mode", "stand"],
        "record": ["record", "--connect", endpoint, "--out", str(out), "--duration", "0.3"],
        "bridge": ["bridge", "--connect", endpoint, "--port", "0", "--duration", "0.3"],
    }
    for name, args in commands.items():
        line = refused(run_main(*args), "argument --connect", message)
        assert line.startswith(f"minihumanoid {name}: error:")
    assert snapshot(tmp_path) == {}  # the recorder's folder never made


def test_record_refuses_a_bad_endpoint_in_its_own_process(tmp_path: Path) -> None:
    out = tmp_path / "recordings"
    refused(run_cli("record", "--connect", "garbage", "--out", str(out), "--duration", "0.3"), "--connect")
    assert not out.exists()


def test_record_and_demo_refuse_an_out_that_cannot_be_a_folder(tmp_path: Path) -> None:
    a_file = tmp_path / "full.mcap"
    a_file.write_bytes(b"a recording")
    cases = [
        (str(a_file), "exists and is not a directory"),
        (str(a_file / "sub"), f"{a_file} is not a directory"),
        (str(a_file / "deeper" / "sub"), f"{a_file} is not a directory"),
    ]
    if Path("/proc").is_dir():
        cases.append(("/proc/minihumanoid-recordings", "cannot be made"))
    before = snapshot(tmp_path)
    for out, message in cases:
        refused(run_main("record", "--out", out, "--duration", "0.3"), f"--out {out}", message)
        refused(run_main("demo", "--out", out, "--duration", "1"), f"--out {out}", message)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("size", ["1e308", "1e-9", "0.01", "2e6"])
def test_record_refuses_a_split_size_beyond_its_range(tmp_path: Path, size: str) -> None:
    out = tmp_path / "recordings"
    proc = run_main("record", "--out", str(out), "--split-size", size, "--duration", "0.3")
    refused(proc, "argument --split-size")
    assert snapshot(tmp_path) == {}


# -- 4. servo: --bitrate, and udp_multicast's network-namespace guard -----------------------


@pytest.mark.parametrize("bitrate", ["-5", "0", "9999", "8000001"])
def test_servo_refuses_a_bitrate_the_configuration_would(tmp_path: Path, monkeypatch, bitrate: str) -> None:
    monkeypatch.setenv(LOCK_DIR_ENV, str(tmp_path / "locks"))
    channel = f"servo-hostile-{uuid.uuid4().hex[:8]}"
    args = ["--interface", "virtual", "--channel", channel, f"--bitrate={bitrate}", "--bus", "left_leg"]
    refused(run_main("servo", *args, "scan", "--ids", "1-1"), "--bitrate", "outside [10000, 8e+06]")
    assert snapshot(tmp_path) == {}  # no bus locked


def test_servo_refuses_udp_multicast_outside_a_loopback_only_namespace(tmp_path: Path, monkeypatch) -> None:
    """As a configuration's udp_multicast bus is refused: never opened (a bus that opened
    would fail the test, not send to the network)."""
    import can

    import minihumanoid.drivers.robot_driver as robot_driver

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("a udp_multicast bus was opened outside a loopback-only namespace")

    monkeypatch.setattr("minihumanoid.runtime.config.loopback_only_namespace", lambda *a: False)
    monkeypatch.setattr(robot_driver, "open_bus", never)
    monkeypatch.setattr(can, "Bus", never)
    monkeypatch.setenv(LOCK_DIR_ENV, str(tmp_path / "locks"))
    args = ["--interface", "udp_multicast", "--channel", "239.74.163.2", "--bus", "left_leg", "scan"]
    refused(run_main("servo", *args, "--ids", "1-1"), "--interface", "udp_multicast", "network namespace")
    assert snapshot(tmp_path) == {}


# -- 5. sim --inject: a target a fault does not take, a time past the run's end -------------


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        ("imu_silent:x@0.05", "imu_silent takes no target"),
        ("imu_silent:@0.05", "imu_silent takes no target"),
        ("imu_silent@1e9", "1e+09 s is after the end (duration_s = 0.1)"),
        ("servo_silent:left_knee@0.2", "0.2 s is after the end (duration_s = 0.1)"),
    ],
)
def test_sim_refuses_an_injection_that_would_never_be_what_it_says(
    tmp_path: Path, fault: str, message: str
) -> None:
    proc = run_main("sim", "fig8", "--duration", "0.1", "--inject", fault, "--out", str(tmp_path / "r.mcap"))
    refused(proc, "--inject", message)
    assert snapshot(tmp_path) == {}


def test_hil_refuses_an_injection_after_its_duration_before_opening_anything() -> None:
    config = str(ROOT / "configs" / "hil-vcan.toml")  # (refused before its vcan buses are looked for)
    proc = run_main("hil", "--config", config, "--duration", "1", "--inject", "imu_silent@5")
    refused(proc, "--inject", "5 s is after the end (duration_s = 1)")


# -- 6. can decode --log: python-can's own log lines ----------------------------------------


def test_can_decode_of_an_empty_trc_log_is_one_summary_line(tmp_path: Path) -> None:
    log = tmp_path / "empty.trc"
    log.write_text("")
    proc = run_cli("can", "decode", "--log", str(log))  # (its own process: python-can logs to stderr)
    assert proc.returncode == 0 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert lines == ["minihumanoid can decode: 0 frames, 0 not decoded"], proc.stderr  # (none "skipped")
