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
    # 6 s at ~500 messages a second: ~175 kB at 20 kB a file; 3 files even at a third of that
    # (a slow machine's thread, sharing the GIL with the recorder, publishes less)
    [("--split-duration", "0.6", 3), ("--split-size", "0.02", 3)],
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
            "6",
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
    assert cycles == sorted(set(cycles)) and len(cycles) > 200  # (what came before it subscribed: not)
    if option == "--split-size":
        assert all(path.stat().st_size < 3 * 20_000 for path in files[:-1])


class AnsweringPeer:
    """What ``cmd`` talks to, on a real Zenoh session: a liveliness token and a command
    subscriber that answers each command with a ``command_reply`` (accepted unless the
    payload has ``reject``), as the daemon does."""

    def __init__(self, prefix: str, robot: str) -> None:
        import msgspec

        from minihumanoid.runtime.telemetry.types import CommandReply
        from minihumanoid.runtime.zenoh_link import liveliness_key, telemetry_key

        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.session = open_session([self.endpoint])
        self.received: list[tuple[str, dict]] = []
        self.token = self.session.liveliness().declare_token(liveliness_key(prefix, robot))
        reply_key = telemetry_key(prefix, robot, "command_reply")

        def answer(sample) -> None:  # noqa: ANN001
            payload = json.loads(sample.payload.to_bytes())
            self.received.append((str(sample.key_expr), payload))
            request = sample.attachment.to_bytes().decode()
            reply = CommandReply(
                0.0, str(sample.key_expr).rsplit("/", 1)[-1], request, "reject" not in payload, ""
            )
            self.session.put(reply_key, msgspec.json.encode(reply))

        self.subscriber = self.session.declare_subscriber(f"{prefix}/{robot}/cmd/**", answer)

    def close(self) -> None:
        self.subscriber.undeclare()
        self.token.undeclare()
        self.session.close()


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
def test_cmd_puts_the_command_on_the_robots_key_and_reports_its_answer(
    capsys, args: list[str], key: str, payload: dict
) -> None:
    peer = AnsweringPeer("bot-prefix", "bot-7")
    try:
        code = main(["cmd", "--connect", peer.endpoint, "--robot", "bot-7", "--prefix", "bot-prefix", *args])
    finally:
        peer.close()
    assert code == 0, capsys.readouterr().err
    assert peer.received == [(f"bot-prefix/bot-7/cmd/{key}", payload)]
    assert capsys.readouterr().out.strip() == f"bot-prefix/bot-7/cmd/{key} {json.dumps(payload)}: accepted"


def test_cmd_with_no_daemon_alive_sends_nothing_and_says_so(capsys) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session([endpoint])  # someone listens, but no daemon of that robot
    received = []
    subscriber = session.declare_subscriber("minihumanoid/**", lambda s: received.append(s))
    try:
        code = main(["cmd", "--connect", endpoint, "--timeout", "0.5", "mode", "stop"])
    finally:
        subscriber.undeclare()
        session.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "no daemon alive for robot 'robot'" in err[0], err
    assert received == []  # nothing was sent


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
    import uuid

    from tests.helpers import ROOT, run_cli

    run = uuid.uuid4().hex[:8]
    text = (ROOT / "configs" / "robot.toml").read_text()
    text = text.replace('interface = "socketcan"', 'interface = "virtual"')
    text = re.sub(r'channel = "(can\d)"', rf'channel = "hil-{run}-\1"', text)
    text = text.replace("sched_fifo = true", "sched_fifo = false")
    config = tmp_path / "virtual.toml"
    config.write_text(text)
    proc = run_cli("hil", "--config", str(config), "--duration", "1.0", timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    status = next(line for line in proc.stdout.splitlines() if line.startswith("hil: "))
    assert status.startswith("hil: 1.0 s simulated, never released, no fall"), status
