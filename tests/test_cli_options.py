"""The README's CLI options that no other test runs, each run once in process through
``main([...])`` and checked for its effect: the recorder's rotation by duration and by
size, ``cmd velocity/mode`` on a real Zenoh session, ``sim --inject/--robot/--compensation-ms``
and ``bench loop --robot pybullet --no-baseline``."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from minihumanoid.runtime.bench.loop_bench import _free_port
from minihumanoid.runtime.cli import main
from minihumanoid.runtime.telemetry.recording import read_recording
from minihumanoid.runtime.telemetry.salvage import is_finished
from minihumanoid.runtime.zenoh_link import open_session
from tests.test_recorder import timing


class Publishing:
    """A real Zenoh session listening on loopback and putting ``timing`` telemetry at ~500
    Hz from a thread (the recorder under test connects to it, as to a daemon)."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.session = open_session([self.endpoint])
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sent += 1
            key, payload, attachment = timing(self.sent)
            self.session.put(key, payload, attachment=attachment)
            time.sleep(0.002)

    def __enter__(self) -> Publishing:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.session.close()


@pytest.mark.parametrize(
    ("option", "value", "at_least"),
    [("--split-duration", "0.6", 3), ("--split-size", "0.02", 3)],  # 2.4 s; ~70 kB at 20 kB a file
)
def test_record_rotates_its_files(tmp_path, capsys, option: str, value: str, at_least: int) -> None:
    out = tmp_path / "rec"
    with Publishing() as publishing:
        args = [
            "record",
            "--connect",
            publishing.endpoint,
            "--out",
            str(out),
            option,
            value,
            "--duration",
            "2.4",
        ]
        assert main(args) == 0
    files = [Path(line) for line in capsys.readouterr().out.split()]
    assert len(files) >= at_least, files
    assert sorted(files) == sorted(out.glob("*.mcap"))
    cycles = []
    for path in files:
        assert is_finished(path)
        cycles.extend(int(c) for c in read_recording(path).column("timing", "cycle"))
    # one stream cut into files: increasing across them, nothing recorded twice
    assert cycles == sorted(set(cycles)) and len(cycles) > 0.5 * publishing.sent
    if option == "--split-size":
        assert all(path.stat().st_size < 3 * 20_000 for path in files[:-1])


@pytest.mark.parametrize(
    ("args", "key", "payload"),
    [
        (
            ["velocity", "--vx", "0.1", "--vy", "-0.05", "--yaw-rate", "0.2"],
            "velocity",
            {"vx": 0.1, "vy": -0.05, "yaw_rate": 0.2},
        ),
        (["mode", "walk"], "mode", {"mode": "walk"}),
        (["height", "0.27"], "height", {"d_z": 0.27}),
    ],
)
def test_cmd_puts_the_command_on_the_robots_key(capsys, args: list[str], key: str, payload: dict) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session([endpoint])
    received = []
    subscriber = session.declare_subscriber(
        "bot-prefix/bot-7/cmd/**", lambda s: received.append((str(s.key_expr), s.payload.to_bytes()))
    )
    try:
        assert main(["cmd", "--connect", endpoint, "--robot", "bot-7", "--prefix", "bot-prefix", *args]) == 0
        deadline = time.monotonic() + 5
        while not received and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        subscriber.undeclare()
        session.close()
    assert [(k, json.loads(p)) for k, p in received] == [(f"bot-prefix/bot-7/cmd/{key}", payload)]
    assert capsys.readouterr().out.startswith(f"bot-prefix/bot-7/cmd/{key} ")


def test_sim_inject_is_a_fault_of_the_named_servo_exit_3(tmp_path, capsys) -> None:
    out = tmp_path / "inject.mcap"
    args = ["sim", "fig8", "--duration", "1.0", "--inject", "servo_silent:left_knee@0.3", "--out", str(out)]
    assert main(args) == 3
    rec = read_recording(out)
    (fault,) = [e for e in rec.messages["events"] if e.kind == "fault"]
    assert fault.code == "servo_silent" and fault.message.startswith(
        "servo left_knee (bus left_leg, id 4) silent"
    )
    assert "fault" in capsys.readouterr().out


def test_sim_robot_name_and_compensation_are_what_the_run_records(tmp_path) -> None:
    out = tmp_path / "named.mcap"
    args = ["sim", "fig8", "--duration", "0.4", "--robot", "bench-bot", "--compute-delay-ms", "2"]
    assert main([*args, "--compensation-ms", "3.5", "--out", str(out)]) == 0
    rec = read_recording(out)
    config = rec.metadata["config"]
    assert config["robot"] == "bench-bot"
    assert json.loads(config["json"])["latency_compensation_s"] == pytest.approx(0.0035)
    assert all("/bench-bot/" in topic for topic in rec.channels.values()), rec.channels


def test_bench_loop_against_the_whole_body_without_the_baseline(capsys) -> None:
    args = ["bench", "loop", "--rate", "250", "--seconds", "0.5", "--robot", "pybullet", "--no-baseline"]
    args += ["--fifo", "off"]
    assert main([*args, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report.get("machine") in (None, [])  # no empty-cycle baseline was run
    (run,) = report["runs"]
    assert run["robot"] == "pybullet" and run["reason"] == "scenario finished"
    assert run["sim_us_per_cycle"] > 0  # PyBullet stepped in every period


def test_hil_alone_for_a_duration_reports_its_status(tmp_path) -> None:
    """``hil --duration``: the simulated robot on its own virtual buses, nobody commanding it:
    it stays on its gantry for the simulated seconds asked, then says so and exits 0."""
    import re
    import subprocess
    import uuid

    from tests.helpers import ROOT, cli

    run = uuid.uuid4().hex[:8]
    text = (ROOT / "configs" / "robot.toml").read_text()
    text = text.replace('interface = "socketcan"', 'interface = "virtual"')
    text = re.sub(r'channel = "(can\d)"', rf'channel = "hil-{run}-\1"', text)
    text = text.replace("sched_fifo = true", "sched_fifo = false")
    config = tmp_path / "virtual.toml"
    config.write_text(text)
    proc = subprocess.run(
        [*cli(), "hil", "--config", str(config), "--duration", "1.0"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    status = next(line for line in proc.stdout.splitlines() if line.startswith("hil: "))
    assert status.startswith("hil: 1.0 s simulated, never released, no fall"), status
