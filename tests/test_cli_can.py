"""``minihumanoid can encode`` / ``can decode`` as a user runs them."""

from __future__ import annotations

import json

import pytest

from minihumanoid.drivers.mit_protocol import ServoCommand, decode_command, encode_command
from minihumanoid.drivers.servo_models import ServoRanges, servo_model
from tests.helpers import run_cli, run_main

ZERO = ["--p", "0", "--velocity", "0", "--kp", "0", "--kd", "0", "--t", "0"]


def test_encode_zero_command_in_cansend_syntax() -> None:
    proc = run_cli("can", "encode", "--id", "1", *ZERO)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "001#7FFF7FF0000007FF\n"
    assert proc.stderr == ""


def test_encode_the_short_velocity_option_of_the_issue() -> None:
    # `--v` as the issue spells it; the top-level parser must not abbreviate its own
    # --version / --verbose (allow_abbrev=False in runtime/cli/__init__.py), or --v is ambiguous
    proc = run_main(
        "can", "encode", "--id", "1", "--p", "0", "--v", "0", "--kp", "0", "--kd", "0", "--t", "0"
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "001#7FFF7FF0000007FF\n"


def test_encode_with_a_model_and_with_explicit_ranges() -> None:
    args = ["--p", "1.5", "--velocity", "-2", "--kp", "40", "--kd", "1.2", "--t", "3"]
    proc = run_main("can", "encode", "--id", "0x12", *args, "--model", "mini-cheetah")
    assert proc.returncode == 0, proc.stderr
    frame, _ = encode_command(ServoCommand(1.5, -2.0, 40.0, 1.2, 3.0), servo_model("mini-cheetah"))
    assert proc.stdout == f"012#{frame.hex().upper()}\n"
    # the same ranges given explicitly give the same frame
    proc = run_main("can", "encode", "--id", "18", *args, "--ranges", "12.5", "65", "18", "500", "5")
    assert proc.stdout == f"012#{frame.hex().upper()}\n"
    # three values: kp and kd keep their defaults (500, 5)
    proc = run_main("can", "encode", "--id", "18", *args, "--ranges", "12.5", "65", "18")
    assert proc.stdout == f"012#{frame.hex().upper()}\n"


def test_encode_says_when_it_clamps_and_when_it_moves_off_a_special_frame() -> None:
    proc = run_main(
        "can",
        "encode",
        "--id",
        "2",
        "--p",
        "20",
        "--velocity",
        "30",
        "--kp",
        "600",
        "--kd",
        "5",
        "--t",
        "9.99",
    )
    assert proc.returncode == 0, proc.stderr
    # all at maximum, torque code 0xFFC: that is the enable frame, sent as 0xFFA instead
    assert proc.stdout == "002#FFFFFFFFFFFFFFFA\n"
    assert "--p 20 is outside [-12.5, 12.5]" in proc.stderr
    assert "--kp 600 is outside [0, 500]" in proc.stderr
    assert "enable special frame" in proc.stderr and "0xFFC -> 0xFFA" in proc.stderr


def test_decode_a_command() -> None:
    proc = run_main("can", "decode", "001#123456789ABCDEF0")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    cmd = decode_command(bytes.fromhex("123456789ABCDEF0"), servo_model("damiao-4310"))
    assert out["kind"] == "command" and out["id"] == 1 and out["model"] == "damiao-4310"
    assert (out["p_rad"], out["v_rad_s"], out["kp"], out["kd"], out["t_ff_nm"]) == (
        cmd.p_rad,
        cmd.v_rad_s,
        cmd.kp,
        cmd.kd,
        cmd.t_ff_nm,
    )
    assert out["p_rad"] == pytest.approx(-12.5 + 0x1234 * 25 / 65535, abs=1e-5)


def test_decode_a_reply_by_its_master_id() -> None:
    # master id 0x11 (servo 1 + 0x10): D0 = enabled << 4 | 1, p = 0x8000, 30 / 32 degC
    proc = run_main("can", "decode", "011#1180008008001E20", "--model", "damiao-8009")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["kind"] == "reply" and out["servo_id_nibble"] == 1
    assert (out["state"], out["state_name"], out["is_error"]) == (1, "enabled", False)
    assert out["t_nm"] == pytest.approx(-54 + 0x800 * 108 / 4095, abs=1e-5)
    assert (out["t_mos_c"], out["t_rotor_c"]) == (30, 32)
    fault = json.loads(run_main("can", "decode", "011#A180008008001E20").stdout)
    assert (fault["state_name"], fault["is_error"]) == ("over_current", True)
    # the boundary of the auto rule: 0x10 (servo 0's master id) is a reply, 0x0F a command
    assert json.loads(run_main("can", "decode", "010#1080008008001E20").stdout)["kind"] == "reply"
    assert json.loads(run_main("can", "decode", "00F#1080008008001E20").stdout)["kind"] == "command"


def test_decode_special_frames_and_forced_kinds() -> None:
    out = json.loads(run_main("can", "decode", "003#FFFFFFFFFFFFFFFC").stdout)
    assert (out["kind"], out["special"], out["id"]) == ("special", "enable", 3)
    # a special frame stays special whatever the id
    assert json.loads(run_main("can", "decode", "013#FFFFFFFFFFFFFFFB").stdout)["special"] == "clear_error"
    forced = json.loads(run_main("can", "decode", "011#7FFF7FF0000007FF", "--kind", "command").stdout)
    assert forced["kind"] == "command" and forced["kp"] == 0.0
    explicit = json.loads(
        run_main(
            "can", "decode", "001#7FFF7FF0000007FF", "--ranges", "1", "2", "3", "--kind", "command"
        ).stdout
    )
    ranges = ServoRanges(1.0, 2.0, 3.0)
    assert explicit["t_ff_nm"] == decode_command(bytes.fromhex("7FFF7FF0000007FF"), ranges).t_ff_nm


def test_decode_help_documents_the_auto_rule() -> None:
    proc = run_main("can", "decode", "--help")
    assert proc.returncode == 0
    assert "0x10" in proc.stdout and "special" in proc.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["decode", "001#7FFF7FF0000007FG"], "expected ID#HEX"),
        (["decode", "0017FFF7FF0000007FF"], "expected ID#HEX"),
        (["decode", "001#7FFF7FF00000"], "6 data bytes"),
        (["decode", "001#7FFF7FF0000007FF00"], "9 data bytes"),
        (["decode", "001#7FFF7FF0000007F"], "odd number of hex digits"),
        (["decode", "800#7FFF7FF0000007FF"], "not an 11-bit id"),
        (["decode", "011#F17FFF7FF7FF1E20"], "state code 0xF"),
        (["decode", "001#7FFF7FF0000007FF", "--model", "dm9999"], "unknown servo model 'dm9999'"),
        (["decode", "001#7FFF7FF0000007FF", "--kind", "what"], "invalid choice"),
        (["encode", "--id", "0x800", *ZERO], "11-bit id"),
        (["encode", "--id", "-1", *ZERO], "11-bit id"),
        (["encode", "--id", "one", *ZERO], "not an integer"),
        (["encode", "--id", "1", *ZERO[:-1], "nan"], "must be finite"),
        (["encode", "--id", "1", "--p", "inf", *ZERO[2:]], "must be finite"),
        (["encode", "--id", "1", *ZERO, "--model", "nope"], "unknown servo model 'nope'; known:"),
        (
            ["encode", "--id", "1", *ZERO, "--model", "damiao-4310", "--ranges", "1", "2", "3"],
            "not allowed with",
        ),
        (["encode", "--id", "1", *ZERO, "--ranges", "12.5", "-30", "10"], "must be > 0"),
        (["encode", "--id", "1", *ZERO, "--ranges", "12.5", "0", "10"], "must be > 0"),
        (["encode", "--id", "1", *ZERO, "--ranges", "12.5", "30"], "expected 3 or 5 values, got 2"),
        (["encode", "--id", "1", "--p", "0"], "required"),
    ],
)
def test_bad_input_exits_2_with_one_line(args: list[str], message: str) -> None:
    proc = run_main("can", *args)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("minihumanoid can ")
    assert message in lines[0]


def _logged_frames() -> list:
    """Frames as a bus carries them: a command, a reply, a special frame, an extended id,
    a short frame, each as python-can's Message."""
    import can

    from minihumanoid.drivers.mit_protocol import ENABLE, ServoReply, encode_reply

    ranges = servo_model("damiao-4310")
    command, _ = encode_command(ServoCommand(0.5, -1.0, 20.0, 0.5, 0.25), ranges)
    reply = encode_reply(ServoReply(1, 0x1, 0.25, 0.5, -0.75, 31, 33), ranges)
    t0 = 1_700_000_000.0
    return [
        can.Message(timestamp=t0, arbitration_id=0x001, is_extended_id=False, data=command, channel="can0"),
        can.Message(
            timestamp=t0 + 0.001, arbitration_id=0x011, is_extended_id=False, data=reply, channel="can0"
        ),
        can.Message(
            timestamp=t0 + 0.002, arbitration_id=0x002, is_extended_id=False, data=ENABLE, channel="can0"
        ),
        can.Message(
            timestamp=t0 + 0.003, arbitration_id=0x1234567, is_extended_id=True, data=b"\x01", channel="can0"
        ),
        can.Message(
            timestamp=t0 + 0.004, arbitration_id=0x003, is_extended_id=False, data=bytes(6), channel="can0"
        ),
    ]


def _check_decoded(lines: list[dict], absolute_times: bool = True) -> None:
    kinds = [line["kind"] for line in lines]
    assert kinds == ["command", "reply", "special", "other", "other"], kinds
    command, reply = lines[0], lines[1]
    assert command["p_rad"] == pytest.approx(0.5, abs=1e-3) and command["kp"] == pytest.approx(20.0, abs=0.2)
    assert reply["state_name"] == "enabled" and (reply["t_mos_c"], reply["t_rotor_c"]) == (31, 33)
    assert reply["t_nm"] == pytest.approx(-0.75, abs=0.01)
    assert lines[2]["special"] == "enable" and lines[3]["extended"] is True
    times = [line["t"] for line in lines]
    start = 1_700_000_000.0 if absolute_times else times[0]  # .asc: from the log's start
    assert times == pytest.approx([start + 0.001 * k for k in range(5)], abs=1e-5)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv"])
def test_decode_reads_the_logs_candump_and_python_can_write(tmp_path, suffix: str) -> None:
    """Written by python-can's own writers (``.log`` is candump -l's format), read back by
    ``can decode --log``: one JSON line per frame, what each frame means."""
    import can

    path = tmp_path / f"bus{suffix}"
    with can.Logger(str(path)) as writer:
        for message in _logged_frames():
            writer.on_message_received(message)
    proc = run_main("can", "decode", "--log", str(path))
    assert proc.returncode == 0, proc.stderr
    _check_decoded([json.loads(line) for line in proc.stdout.splitlines()], absolute_times=suffix != ".asc")
    assert "5 frames, 0 not decoded" in proc.stderr


def test_decode_reads_candump_lines_on_stdin_and_counts_what_is_not_a_frame() -> None:
    import subprocess
    import sys

    frames = _logged_frames()
    text = "\n".join(
        [
            f"({frames[0].timestamp:.6f}) can0 001#{frames[0].data.hex().upper()}",  # candump -l
            f"  can0  011   [8]  {' '.join(f'{b:02X}' for b in frames[1].data)}",  # candump
            f"002#{bytes(frames[2].data).hex()}",  # cansend
            "01234567#01",  # 8 digits: an extended id
            "003#000000000000",
            "not a frame",
            "(1.0) can0 001#" + "A" * 5000 + " x" * 10,  # refused at once, not backtracked over
        ]
    )
    proc = subprocess.run(
        [sys.executable, "-m", "minihumanoid.runtime.cli", "can", "decode", "-"],
        input=text, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert lines[0]["t"] == pytest.approx(1_700_000_000.0) and lines[1]["t"] is None  # (candump: none)
    for line in lines[1:5]:
        line["t"] = lines[0]["t"] + 0.001 * lines.index(line)
    _check_decoded(lines[:5])
    assert lines[5]["kind"] == "error" and "line 6" in lines[5]["error"]
    assert lines[6]["kind"] == "error" and "longer than any frame's line" in lines[6]["error"]
    assert "7 frames, 2 not decoded" in proc.stderr


def test_decode_refuses_a_log_it_cannot_read_in_one_line(tmp_path) -> None:
    for path, message in (
        (tmp_path / "absent.log", "no such file"),
        (tmp_path, "is a directory"),
        (tmp_path / "x.unknown", "python-can cannot read it"),
        (tmp_path / "garbage.blf", "python-can cannot read it"),  # (python-can raises struct.error)
    ):
        if path.suffix in (".unknown", ".blf"):
            path.write_text("x")
        proc = run_main("can", "decode", "--log", str(path))
        assert proc.returncode == 2 and message in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    proc = run_main("can", "decode")
    assert proc.returncode == 2 and "give one frame" in proc.stderr


def test_decode_reads_the_six_byte_mit_reply_of_a_model_that_uses_it() -> None:
    """The mini-cheetah's replies (6 bytes: the id, p, v, t) beside its 8-byte commands, as
    candump shows a bus of them; the same frames as a Damiao model reads them: not replies."""
    import subprocess
    import sys

    from minihumanoid.drivers.mit_protocol import ENABLE, encode_mit6_reply

    ranges = servo_model("mini-cheetah")
    command, _ = encode_command(ServoCommand(0.5, -1.0, 20.0, 0.5, 0.25), ranges)
    reply = encode_mit6_reply(0x05, 0.25, 3.0, -4.5, ranges)
    text = "\n".join(
        [
            f"  can0  005   [8]  {' '.join(f'{b:02X}' for b in command)}",
            f"  can0  000   [6]  {' '.join(f'{b:02X}' for b in reply)}",  # master id 0, as the firmware sends
            f"(1.5) can0 005#{ENABLE.hex().upper()}",
        ]
    )
    out = {}
    for model in ("mini-cheetah", "damiao-4310"):
        proc = subprocess.run(
            [sys.executable, "-m", "minihumanoid.runtime.cli", "can", "decode", "-", "--model", model],
            input=text, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        out[model] = [json.loads(line) for line in proc.stdout.splitlines()]
    cheetah = out["mini-cheetah"]
    assert [line["kind"] for line in cheetah] == ["command", "reply", "special"]
    got = cheetah[1]
    assert (got["layout"], got["servo_id"]) == ("mit-6", 5) and "state" not in got and "t_mos_c" not in got
    assert got["p_rad"] == pytest.approx(0.25, abs=4e-4) and got["v_rad_s"] == pytest.approx(3.0, abs=0.04)
    assert got["t_nm"] == pytest.approx(-4.5, abs=0.01)
    assert cheetah[0]["kp"] == pytest.approx(20.0, abs=0.2)
    assert [line["kind"] for line in out["damiao-4310"]] == ["command", "other", "special"]
    single = run_main("can", "decode", f"000#{reply.hex()}", "--model", "mini-cheetah")
    assert single.returncode == 0 and json.loads(single.stdout)["servo_id"] == 5
    refused = run_main("can", "decode", f"000#{reply.hex()}")
    assert (
        refused.returncode == 2 and "6 data bytes, an MIT-mode frame of damiao-4310 has 8" in refused.stderr
    )


def test_the_dbc_decodes_what_the_host_sends_and_says_where_it_differs(tmp_path) -> None:
    """`can dbc`: cantools reads the file back and decodes our frames as our decoder does; a
    frame cantools encodes is at most one code off ours (it rounds, the firmware truncates:
    the DBC says so)."""
    from pathlib import Path

    import cantools
    import numpy as np

    from minihumanoid.drivers.mit_protocol import ServoReply, decode_command, encode_mit6_reply, encode_reply

    config = str(Path(__file__).resolve().parents[1] / "configs" / "robot.toml")

    out = tmp_path / "left_leg.dbc"
    proc = run_main("can", "dbc", "--config", config, "--bus", "left_leg", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    db = cantools.database.load_file(str(out))
    assert len(db.messages) == 12
    ranges = servo_model("damiao-4310")
    command = db.get_message_by_name("left_knee_cmd")
    reply = db.get_message_by_name("left_knee_reply")
    assert "truncates" in command.comment and (command.frame_id, reply.frame_id) == (0x4, 0x14)
    rng = np.random.default_rng(3)
    span = {"p_rad": 25.0, "v_rad_s": 60.0, "kp": 500.0, "kd": 5.0, "t_ff_nm": 20.0}
    for _ in range(300):
        cmd = ServoCommand(*(float(x) for x in rng.uniform([-12, -30, 0, 0, -10], [12, 30, 500, 5, 10])))
        frame, adjusted = encode_command(cmd, ranges)
        if adjusted:
            continue
        ours = decode_command(frame, ranges)
        theirs = db.decode_message(command.frame_id, frame)
        for name, value in theirs.items():
            assert value == pytest.approx(getattr(ours, name), abs=1e-6 * span[name]), name
        # cantools' own encoding of the same targets: the nearest code, ours the one below
        again = db.decode_message(command.frame_id, command.encode({k: getattr(cmd, k) for k in span}))
        for name, value in again.items():
            assert abs(value - getattr(ours, name)) <= span[name] / 4095 * 1.001, name
    data = encode_reply(ServoReply(4, 0xA, 0.5, -2.0, 3.0, 41, 55), ranges)
    decoded = db.decode_message(reply.frame_id, data)
    assert decoded["state"] == "over_current" and (decoded["t_mos_c"], decoded["t_rotor_c"]) == (41, 55)
    assert decoded["p_rad"] == pytest.approx(0.5, abs=4e-4) and decoded["servo_id_nibble"] == 4
    # one model's servos by id, in its own reply layout
    proc = run_main(
        "can", "dbc", "--model", "mini-cheetah", "--id", "1", "--id", "2", "--master-id-offset", "0x20"
    )
    assert proc.returncode == 0, proc.stderr
    cheetah = cantools.database.load_string(proc.stdout, database_format="dbc")
    short = cheetah.get_message_by_frame_id(0x21)
    assert short.length == 6
    values = cheetah.decode_message(0x21, encode_mit6_reply(1, -1.0, 10.0, -5.0, servo_model("mini-cheetah")))
    assert values["servo_id"] == 1 and values["v_rad_s"] == pytest.approx(10.0, abs=0.04)
    for args, message in (
        (["--config", config], "one DBC describes one bus"),
        (["--config", config, "--bus", "left_leg", "--id", "3"], "no --id"),
        (["--id", "0x7F0"], "beyond 0x7FF"),
        (["--id", "1", "--out", str(tmp_path / "absent" / "x.dbc")], "--out"),
    ):
        proc = run_main("can", "dbc", *args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and message in proc.stderr and len(lines) == 1, (args, proc.stderr)


def test_decode_with_the_table_names_each_frame_and_asks_for_the_bus_when_ids_repeat() -> None:
    from pathlib import Path

    from minihumanoid.drivers.mit_protocol import ServoReply, encode_reply

    config = str(Path(__file__).resolve().parents[1] / "configs" / "robot.toml")
    reply = encode_reply(ServoReply(4, 0x1, 0.5, 0.0, 0.0, 30, 30), servo_model("damiao-4310")).hex()
    ambiguous = run_main("can", "decode", f"014#{reply}", "--config", config)
    assert ambiguous.returncode == 0
    line = json.loads(ambiguous.stdout)
    assert line["kind"] == "other" and "left_leg" in line["why"] and "--bus" in line["why"]
    named = json.loads(
        run_main("can", "decode", f"014#{reply}", "--config", config, "--bus", "left_leg").stdout
    )
    assert (named["joint"], named["bus"], named["kind"]) == ("left_knee", "left_leg", "reply")
    assert named["p_rad"] == pytest.approx(0.5, abs=4e-4)
    for args, message in (
        (["--bus", "tail"], "the table's buses are"),
        (["--model", "mini-cheetah"], "no --model"),
    ):
        proc = run_main("can", "decode", f"014#{reply}", "--config", config, *args)
        assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    proc = run_main("can", "decode", f"014#{reply}", "--bus", "left_leg")
    assert proc.returncode == 2 and "--bus names a bus of --config's table" in proc.stderr
