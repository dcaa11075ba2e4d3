"""``minihumanoid sim`` / ``plot`` / scenario files as a user meets them."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest
from mcap.reader import make_reader

from minihumanoid.sim.scenarios import BUILTIN, ScenarioError, load_scenario
from tests.helpers import run_cli, run_main

GOOD = """
name = "short"
duration_s = 1.5
coupling = "vlf"
K = [300, 300, 300]
C = [50, 50, 50]
rate_hz = 200

[[timeline]]
t = 0.0
vx = 0.05
d_z = 0.26

[[timeline]]
t = 1.0
d_z = 0.28
"""


def test_sim_list_names_every_builtin() -> None:
    proc = run_cli("sim", "--list")
    assert proc.returncode == 0, proc.stderr
    for name in ("fig6", "fig7-backward", "fig7-sideward", "fig7-turning"):
        assert name in proc.stdout


def test_sim_toml_then_plot(tmp_path: Path) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(GOOD)
    out = tmp_path / "short.mcap"
    proc = run_cli("sim", str(scenario), "--K", "100", "100", "100", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "real time" in proc.stdout and out.is_file()
    from minihumanoid.runtime.telemetry.recording import read_recording

    rec = read_recording(out)
    meta = rec.scenario()
    assert meta["K"] == [100.0, 100.0, 100.0] and meta["rate_hz"] == 200.0  # the override won
    assert len(rec.messages["com"]) == round(1.5 * 200) + 1
    assert rec.messages["command"][-1].d_z == 0.28 and rec.messages["command"][-1].vx == 0.05  # carried over
    figures = tmp_path / "fig"
    proc = run_cli("plot", str(out), "--out", str(figures))
    assert proc.returncode == 0, proc.stderr
    for name in (
        "fig6.png",
        "com_x.png",
        "com_y.png",
        "com_z.png",
        "knees.png",
        "sagittal.png",
        "xy_path.png",
    ):
        png = figures / name
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert png.stat().st_size > 10_000  # something was drawn


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("duration_s = 1.5", "duration_s = -1"), "duration_s"),
        (("d_z = 0.28", 'd_z = "high"'), "timeline[1].d_z"),
        (("d_z = 0.28", "d_z = 0.9"), "timeline[1].d_z"),
        (("d_z = 0.28", "d_z = 0.05"), "timeline[1].d_z"),
        (("t = 1.0", "t = 0.0"), "timeline[1].t"),
        (('coupling = "vlf"', 'coupling = "spring"'), "coupling"),
        (("K = [300, 300, 300]", "K = [300, 300]"), "K"),
        (("rate_hz = 200", "rate_hz = 200\nspeed = 3"), "speed"),
        (("vx = 0.05", "vx = 0.05\nvelocity = 1"), "timeline[0].velocity"),
        (("t = 0.0", "t = 0.5"), "timeline[0].t"),
    ],
)
def test_malformed_scenario_is_one_line_naming_the_field(
    tmp_path: Path, change: tuple[str, str], field: str
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace(*change, 1))
    with pytest.raises(ScenarioError, match=field.replace("[", r"\[").replace("]", r"\]")):
        load_scenario(bad)
    proc = run_main("sim", str(bad), "--out", str(tmp_path / "never.mcap"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], proc.stderr
    assert not (tmp_path / "never.mcap").exists()  # nothing was run or written


def test_unparsable_or_missing_files_and_arguments(tmp_path: Path) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("duration_s = [")
    for args, message in (
        (["sim", str(broken), "--out", "x.mcap"], "not valid TOML"),
        (["sim", str(tmp_path / "absent.toml"), "--out", "x.mcap"], "no such file"),
        (["sim", "fig99", "--out", "x.mcap"], "unknown scenario"),
        (["sim", "fig6"], "--out"),
        (["sim", "fig6", "--coupling", "magnet", "--out", "x.mcap"], "invalid choice"),
        (["sim", "fig6", "--rate", "0", "--out", "x.mcap"], "must be > 0"),
        (["plot", str(tmp_path / "absent.mcap"), "--out", str(tmp_path)], "absent.mcap: no such file"),
        (["sim", "fig6", "--compute-delay-ms", "2", "--out", "x.mcap"], "needs --dynamics pybullet"),
        (["sim", "fig8", "--compute-delay-ms", "4", "--out", "x.mcap"], "must be within [0, 4) (the period)"),
        (["sim", "fig8", "--compensation-ms", "-1", "--out", "x.mcap"], "--compensation-ms: must be within"),
    ):
        proc = run_main(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and message in proc.stderr, (args, proc.stderr)


def test_builtins_match_the_paper() -> None:
    fig6 = BUILTIN["fig6"]
    assert fig6.duration_s >= 10.0 and fig6.K == (300.0,) * 3 and fig6.C == (50.0,) * 3
    schedule = [(p.t, p.d_z) for p in fig6.timeline]
    assert schedule == [(0.0, 0.26), (2.0, 0.30), (6.0, 0.20), (8.0, 0.26)]
    assert all(p.vx == 0.1 for p in fig6.timeline)
    for name in ("fig7-backward", "fig7-sideward", "fig7-turning"):
        assert max(p.d_z for p in BUILTIN[name].timeline) == 0.30  # above the reachable height


def test_scenario_docstring_example_loads(tmp_path: Path) -> None:
    from minihumanoid.sim import scenarios

    doc = scenarios.__doc__
    example = textwrap.dedent(doc[doc.index('    name = "slow-walk"') : doc.index("``mode``")])
    path = tmp_path / "example.toml"
    path.write_text(example)
    scenario = load_scenario(path)
    assert scenario.name == "slow-walk" and scenario.command_at(3.5).d_z == 0.30


def test_paths_and_files_that_cannot_work_exit_2_with_one_line(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not an mcap file")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [
        (["sim", "fig6", "--out", str(tmp_path)], "is a directory"),
        (["sim", "fig6", "--out", str(a_file / "run.mcap")], "not a directory"),
        (["sim", str(tmp_path), "--out", "x.mcap"], "is a directory"),
        (["sim", str(binary), "--out", "x.mcap"], "not a text"),
        (["sim", "fig6", "--C", "1000", "1000", "1000", "--out", "x.mcap"], "C[0]"),
        (["sim", "fig6", "--rate", "10", "--out", "x.mcap"], "rate_hz: 10.0 is outside [50, 2000] Hz"),
        (["sim", "fig6", "--rate", "50", "--out", "x.mcap"], "unstable at rate_hz = 50"),
        (["plot", str(not_mcap), "--out", str(tmp_path / "figs")], "not a readable MCAP"),
        (["plot", str(not_mcap), "--out", str(a_file)], "not a directory"),
    ]
    if Path("/proc").is_dir():
        cases.append((["sim", "fig6", "--out", "/proc/minihumanoid.mcap"], "--out"))
    for args, message in cases:
        proc = run_main(*args)
        assert proc.returncode == 2, (args, proc.returncode, proc.stderr[-500:])
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, proc.stderr)
    assert {p.name for p in tmp_path.iterdir()} == {"good.toml", "binary.toml", "notes.mcap", "a_file"}


def test_hostile_arguments_exit_2_with_one_line_before_anything_runs(tmp_path: Path) -> None:
    """Names and paths longer than the system takes, a FIFO as the output, values nested
    thousands deep or not UTF-8, faults aimed at no joint or bus of the robot: each refused
    in one line, nothing recorded."""
    import os

    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    out = str(tmp_path / "never.mcap")
    deep = "[" * 30_000 + "]" * 30_000
    heights = tmp_path / "heights.toml"  # a pendulum planned at an infinite height: zeta 0
    heights.write_text(GOOD + "\n[controller.gait]\nplanning_height_m = [inf, inf]\n")
    cases = [
        (["sim", "a" * 5000, "--out", out], "(5000 characters): File name too long"),
        (["sim", "fig6", "--out", str(tmp_path / ("a" * 300 + ".mcap"))], "File name too long"),
        (["sim", "fig6", "--out", str(fifo)], "is a FIFO, not a file"),  # (its open would block)
        (
            ["sim", "fig6", "--set", f"pole_factors={deep}", "--out", out],
            "pole_factors: the value is nested too deep",
        ),
        (["sim", "fig6", "--set", "pole_factors=\udcff", "--out", out], "not UTF-8 text"),
        # (the knee's fade divides by it: 0 was a ZeroDivisionError at the first swing)
        (["sim", "fig6", "--set", "gait.swing_release=0", "--out", out], "gait swing_release must be > 0"),
        (["sim", "fig8", "--inject", "servo_silent:nojoint@0.5", "--out", out], "unknown joint 'nojoint'"),
        (
            ["sim", "fig8", "--inject", "servo_error:left_knee@0.5@1", "--out", out],
            "unknown joint 'left_knee@0.5'",
        ),
        (
            ["sim", "fig8", "--inject", "bus_flood:nobus@0.5", "--out", out],
            "unknown bus 'nobus'; buses: left_leg",
        ),
        (
            ["sim", str(heights), "--out", out],
            "heights.toml: controller: gait: gait planning_height_m must be",
        ),
        (["demo", "--duration", "1e308"], "--duration: must be at most 3600"),
        (["cmd", "--timeout", "1e308", "height", "0.26"], "--timeout: must be at most 3600"),
        # (judged before any daemon is looked for: no height is below the ground)
        (["cmd", "height", "--", "-1"], "d_z: must be > 0"),
        (["can", "dbc", "--out", str(fifo)], "--out " + str(fifo) + ": a FIFO no process reads"),
    ]
    if Path("/proc").is_dir():
        cases.append((["sim", "fig8", "--can-log", "/proc/x.log", "--out", out], "--can-log /proc/x.log"))
    for args, message in cases:
        proc = run_main(*args)
        assert proc.returncode == 2, (args[:3], proc.returncode, proc.stderr[-500:])
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args[:3], proc.stderr[-500:])
    assert {p.name for p in tmp_path.iterdir()} == {"fifo.mcap", "heights.toml"}  # nothing recorded


def _rewritten(path: Path, out: Path, topic=None, change=None, metadata=None) -> Path:  # noqa: ANN001
    """A copy of the recording ``path`` with each message of ``topic`` (its JSON) passed
    through ``change`` (None: dropped), or its metadata item replaced (``metadata``: name,
    fields): a readable MCAP file whose content is not what the readers expect."""
    from mcap.writer import Writer

    with path.open("rb") as stream:
        reader = make_reader(stream)
        items = [(schema, channel, message) for schema, channel, message in reader.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = [(a.name, a.media_type, bytes(a.data)) for a in reader.iter_attachments()]
    if metadata is not None:
        meta[metadata[0]] = metadata[1]
    with out.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in items:
            data = bytes(message.data)
            if topic is not None and channel.topic.endswith("/" + topic):
                if change is None:
                    continue
                data = change(json.loads(data)).encode()
            if channel.id not in channels:
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                sid = schemas[schema.id] if schema is not None else 0
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time)
        for name, fields in meta.items():
            writer.add_metadata(name, fields)
        for name, media_type, data in attachments:
            writer.add_attachment(0, 0, name, media_type, data)
        writer.finish()
    return out


def test_a_recording_whose_content_is_not_ours_is_refused_in_one_line(run_recorded, tmp_path: Path) -> None:
    """report and plot on a readable MCAP file with a topic missing, a vector cut short, a
    message nested thousands deep, or metadata of another shape: exit 2, one line naming
    the file, no traceback."""
    _, _, path = run_recorded("fig6")
    scenario = {"json": "[]", "name": "x", "source": "x"}
    variants = {
        "no_ik": _rewritten(path, tmp_path / "no_ik.mcap", "ik"),
        "short_com": _rewritten(
            path, tmp_path / "short_com.mcap", "com", lambda d: json.dumps({**d, "actual": d["actual"][:1]})
        ),
        "deep": _rewritten(path, tmp_path / "deep.mcap", "com", lambda d: "[" * 100_000 + "]" * 100_000),
        "scenario_list": _rewritten(path, tmp_path / "scenario_list.mcap", metadata=("scenario", scenario)),
    }
    for name, variant in variants.items():
        for args in (["report", str(variant)], ["plot", str(variant), "--out", str(tmp_path / "figs")]):
            if name == "no_ik" and args[0] == "plot":
                continue  # (plot draws without the IK's topic)
            proc = run_main(*args)
            lines = proc.stderr.strip().splitlines()
            assert proc.returncode == 2 and len(lines) == 1, (
                name,
                args[0],
                proc.returncode,
                proc.stderr[-800:],
            )
            assert str(variant) in lines[0] and "not a" in lines[0], (name, lines)


def test_a_truncated_recording_is_refused(run_recorded, tmp_path: Path) -> None:
    _, _, path = run_recorded("fig6")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:40_000])
    proc = run_main("plot", str(cut), "--out", str(tmp_path / "figs"))
    assert proc.returncode == 2 and "not a readable MCAP" in proc.stderr, proc.stderr


def test_a_run_stopped_by_a_fault_exits_3(tmp_path: Path) -> None:
    out = tmp_path / "none.mcap"
    proc = run_main("sim", "nocouple", "--out", str(out))
    assert proc.returncode == 3, proc.stderr
    assert "stopped early" in proc.stdout and "diverged" in proc.stdout
    assert out.is_file()  # the recording up to the fault is kept


def test_timeline_fields_carry_over_including_mode(tmp_path: Path) -> None:
    path = tmp_path / "modes.toml"
    path.write_text(
        "duration_s = 3.0\n"
        "[[timeline]]\nt = 0.0\nvx = 0.05\n"
        '[[timeline]]\nt = 1.0\nmode = "stand"\n'
        "[[timeline]]\nt = 2.0\nd_z = 0.25\n"
    )
    scenario = load_scenario(path)
    modes = [p.mode for p in scenario.timeline]
    assert modes == ["walk", "stand", "stand"]  # the last point keeps 'stand'
    assert [p.vx for p in scenario.timeline] == [0.05, 0.05, 0.05]
    path.write_text("duration_s = 3.0\n[[timeline]]\nt = 0.0\n[[timeline]]\nt = 1.0\nvx = 0.1\n")
    assert [p.mode for p in load_scenario(path).timeline] == ["stand", "walk"]  # asked to move: walks
    path.write_text("duration_s = 1.0\n[[timeline]]\nt = 0.0\n[[timeline]]\nt = 2.0\n")
    with pytest.raises(ScenarioError, match=r"timeline\[1\]\.t: .*after the end"):
        load_scenario(path)
    path.write_text("duration_s = 1.0\n[[timeline]]\nt = 0.0\n")
    assert load_scenario(path).timeline[0].mode == "stand"  # no velocity at the first point


def test_more_arguments_that_cannot_work(tmp_path: Path) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(GOOD)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [
        (["sim", str(scenario), "--out", str(scenario)], "is the scenario file itself"),
        (["sim", "fig6", "--robot", "a/b c", "--out", "x.mcap"], "--robot"),
        (["sim", "fig6", "--robot", "", "--out", "x.mcap"], "--robot"),
        (["demo", "--out", str(a_file)], "not a directory"),
        (["ik", "--com", "1e300", "0", "0.25"], "must be within"),
        (["ik", "--com", "0", "0", "0.25", "--stance-width", "1e308"], "at most 1 m"),
        # 18 servos on three 1 Mbit/s buses at 500 Hz: the legs' bus would be 81 % loaded
        (["sim", "fig10", "--rate", "500", "--out", str(tmp_path / "r.mcap")], "bus left_leg: 6 servos"),
    ]
    if Path("/dev/full").exists():
        cases.append((["sim", "fig6", "--duration", "1", "--out", "/dev/full"], "No space left"))
    for args, message in cases:
        proc = run_main(*args)
        assert proc.returncode == 2, (args, proc.returncode, proc.stderr[-400:])
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, proc.stderr)
    assert scenario.read_text() == GOOD  # never overwritten


def test_report_prints_the_figures_of_a_run(run_recorded, tmp_path: Path) -> None:
    import json

    rec, _, path = run_recorded("fig6")
    proc = run_main("report", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert [p["d_z_m"] for p in report["phases"]] == [0.26, 0.30, 0.20, 0.26]
    upper = report["phases"][1]
    assert upper["knee_min_rad"] <= 0.02 and upper["com_z_actual_m"][1] > 0.29
    assert report["ik_status_cycles"]["infeasible"] == 0
    assert report["gap_max_m"] < 0.03 and report["displacement_m"][0] > 0.85
    lowest, median, highest = upper["stance_knee_min_rad"]  # each whole stance's lowest knee
    assert lowest <= median <= highest and median < 0.05  # the stance knees stretch at the limit
    assert report["whole_body"] is None  # a kinematic run has no ground truth beside it
    com = rec.column("com", "actual")
    assert report["displacement_m"][0] == float(com[-1, 0] - com[0, 0])  # computed from the recording
    text = run_cli("report", str(path))
    assert text.returncode == 0 and "phase (s)" in text.stdout and "soles" in text.stdout
    bad = tmp_path / "bad.mcap"
    bad.write_text("nope")
    proc = run_main("report", str(bad))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_set_changes_a_controller_option_for_one_run_and_refuses_bad_ones(tmp_path: Path) -> None:
    out = tmp_path / "set.mcap"
    proc = run_cli(
        "sim", "fig6", "--duration", "0.5", "--out", str(out),
        "--set", "pole_factors=[1.0,2.0]", "--set", "gait.double_support_s=0.2", "--set", "ankle_damping=on",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-400:]
    with out.open("rb") as f:
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    config = json.loads(meta["config"]["json"])  # what the run used, in the recording
    assert config["pole_factors"] == [1.0, 2.0] and config["gait"]["double_support_s"] == 0.2
    assert config["ankle_damping"]["damping_nm_s_rad"] == 7.0  # on: the whole-body settings' gain
    assert config["K"] == [300.0] * 3 and config["C"] == [50.0] * 3  # the paper's names, as the flags
    for bad, message in [
        ("nope=1", "--set nope: unknown key (allowed: "),
        ("K=[1,1,1]", "--set K: set by the scenario; use --K"),
        ("pole_factors=[0.3]", "--set pole_factors: expected 2 values, got 1"),
        ("pole_factors=[0,1]", "--set pole_factors[0]: 0 is outside [0.1, 10]"),
        ("gait.double_support_s=-1", "--set gait.double_support_s: -1 is outside [0.02, 5]"),
        ("gait.single_support_s={}", "--set gait.single_support_s: expected a value, got a table"),
        ("gait.preview_steps=2.5", "--set gait.preview_steps: expected an integer"),
        ("ankle_damping.recovery_s=nan", "--set ankle_damping.recovery_s: expected a number, got 'nan'"),
        ("ankle_damping.recovery_s=NaN", "--set ankle_damping.recovery_s: expected finite numbers"),  # JSON's
        ("gait.max_step_m=[0.1, Infinity]", "--set gait.max_step_m: expected finite numbers"),
        ("ankle_damping=maybe", "--set ankle_damping: expected on or off"),
    ]:
        proc = run_main("sim", "fig6", "--out", str(tmp_path / "x.mcap"), "--set", bad)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and message in lines[0], (bad, proc.stderr)


def _in_force(timeline, t_s: float):  # noqa: ANN001, ANN202 (the linear scan it replaced: the reference)
    current = timeline[0]
    for point in timeline:
        if point.t > t_s + 1e-12:
            break
        current = point
    return current


def test_a_scenario_file_sets_the_controller_tree_under_its_dynamics_preset(tmp_path: Path) -> None:
    """A scenario's [controller] table: the same tree and names as the daemon's TOML, over
    the preset of its dynamics; --set over it; the scenario's own keys refused there."""
    from minihumanoid.runtime.controller_overrides import apply_overrides
    from minihumanoid.runtime.lockstep import controller_config

    path = tmp_path / "tree.toml"
    base = "duration_s = 1.0\ndynamics = 'pybullet'\nK = [10, 10, 10]\nC = [4, 4, 4]\n"
    table = (
        "[controller]\npole_factors = [0.8, 0.8]\nankle_damping = false\n[controller.gait]\nshift_s = 0.7\n"
    )
    path.write_text(base + table + "[[timeline]]\nt = 0.0\n")
    scenario = load_scenario(path)
    config = controller_config(scenario)
    assert config.pole_factors == (0.8, 0.8) and config.ankle_damping is None and config.gait.shift_s == 0.7
    assert config.gait.double_support_s == 0.3  # whole_body's, not given
    assert config.vertical_bandwidth_rad_s == pytest.approx(2.0)  # whole_body's, from the scenario's K_z
    assert config.K == (10.0, 10.0, 10.0) and config.latency_compensation_s == 0.0  # a lockstep's
    kinematic = controller_config(scenario.with_overrides(dynamics="kinematic"))
    assert kinematic.pole_factors == (0.8, 0.8) and kinematic.gait.double_support_s == 0.1  # the paper's
    assert controller_config(scenario.with_overrides(duration_s=0.5)).gait.shift_s == 0.7  # kept
    assert apply_overrides(config, [("gait.shift_s", 0.9)]).gait.shift_s == 0.9
    path.write_text(
        base + table.replace("[controller]\n", "[controller]\npreset = 'paper'\n") + "[[timeline]]\nt = 0.0\n"
    )
    paper = controller_config(load_scenario(path))  # the paper's values behind PyBullet, as asked
    assert paper.gait.double_support_s == 0.1 and paper.vertical_bandwidth_rad_s == 10.0
    assert paper.pole_factors == (0.8, 0.8)  # the table's, still
    for bad, message in [
        ("[controller]\nK = [1, 1, 1]\n", "controller.K: unknown key"),
        ("[controller]\npole_factors = [0.0, 1.0]\n", "controller.pole_factors[0]: 0.0 is outside [0.1, 10]"),
        ("[controller.gait]\nswing_height = 0.1\n", "controller.gait.swing_height: unknown key"),
    ]:
        path.write_text(base + bad + "[[timeline]]\nt = 0.0\n")
        with pytest.raises(ScenarioError) as error:
            load_scenario(path)
        assert str(error.value).startswith(message), (bad, str(error.value))


def test_sim_preset_gives_a_run_another_presets_values(tmp_path: Path) -> None:
    out = tmp_path / "preset.mcap"
    proc = run_cli("sim", "fig6", "--duration", "0.3", "--preset", "whole_body", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-400:]
    with out.open("rb") as f:
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    config = json.loads(meta["config"]["json"])
    assert config["pole_factors"] == [0.5, 0.5] and config["gait"]["double_support_s"] == 0.3
    assert config["ankle_damping"]["damping_nm_s_rad"] == 7.0 and config["K"] == [300.0] * 3
    assert json.loads(meta["scenario"]["json"])["controller"] == {"preset": "whole_body"}
    proc = run_main("sim", "fig6", "--preset", "fast", "--out", str(out))
    assert proc.returncode == 2 and "--preset" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_the_point_in_force_is_found_by_bisection_on_a_long_timeline(tmp_path: Path) -> None:
    import random
    from dataclasses import replace

    from minihumanoid.sim.scenarios import CommandPoint

    timeline = tuple(CommandPoint(t=0.001 * k, vx=0.0001 * (k % 50), d_z=0.26) for k in range(100_000))
    scenario = replace(BUILTIN["fig6"], timeline=timeline)
    rng = random.Random(5)
    times = [-1.0, 0.0, 0.0005, 0.001, 99.9995, 99.999, 1e9] + [rng.uniform(0, 100) for _ in range(2000)]
    times += [point.t for point in timeline[::997]]  # exactly on a point: that point is in force
    for t in times:
        assert scenario.command_at(t) is _in_force(timeline, t), t
    for name, builtin in BUILTIN.items():  # and the built-ins, at every cycle of their run
        for k in range(0, int(builtin.duration_s * builtin.rate_hz) + 1, 7):
            t = k / builtin.rate_hz
            assert builtin.command_at(t) is _in_force(builtin.timeline, t), (name, t)


def test_every_cli_that_reads_a_file_refuses_a_fifo_or_a_device_without_waiting(tmp_path: Path) -> None:
    """A FIFO with no writer would block an open(); /dev/zero never ends: each command that
    reads a file names it as what it is, one line, exit 2, at once."""
    import os

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for target, kind in ((str(fifo), "is a FIFO"), ("/dev/zero", "is a character device")):
        for args in (
            ["sim", target, "--out", str(tmp_path / "x.mcap")],
            ["plot", target, "--out", str(tmp_path / "figs")],
            ["report", target],
            ["record", "--salvage", target],
            ["check-config", target],
            ["cmd", "--zenoh-config", target, "mode", "stop"],
        ):
            proc = run_main(*args)
            lines = proc.stderr.strip().splitlines()
            assert proc.returncode == 2 and len(lines) == 1 and kind in lines[0], (args, proc.stderr[-300:])


def test_stalls_are_checked_naming_the_field_and_survive_a_round_trip() -> None:
    """``[[stalls]]`` (the whole body's: the kinematic robot follows every command at once):
    each bad entry refused with its field named; a good one kept through ``to_dict`` and
    ``with_overrides`` (what ``sim --duration`` does) exactly."""
    from minihumanoid.sim.scenarios import Stall, StallSide, parse_scenario

    base = {
        "duration_s": 2.0,
        "dynamics": "pybullet",
        "K": [300] * 3,
        "C": [40] * 3,
        "timeline": [{"t": 0.0}],
    }
    good = {"t": 1.0, "side": "robot", "length_ms": 40.0, "count": 3, "every_ms": 65.0}
    scenario = parse_scenario(base | {"stalls": [good]})
    assert scenario.stalls == (Stall(1.0, StallSide.ROBOT, 0.04, 3, 0.065),)
    assert scenario.stalls[0].starts_s() == pytest.approx((1.0, 1.065, 1.13))
    assert scenario.with_overrides(rate_hz=200.0).stalls == scenario.stalls
    assert scenario.with_overrides(duration_s=0.5).stalls == ()  # a shorter run: none it reaches
    cases = [
        (
            {"dynamics": "kinematic", "K": [300] * 3, "C": [50] * 3},
            good,
            r"stalls: only a whole-body scenario",
        ),
        ({}, good | {"side": "cpu"}, r"stalls\[0\]\.side"),
        ({}, good | {"length_ms": 0.0}, r"stalls\[0\]\.length_ms"),
        ({}, good | {"every_ms": 40.0}, r"stalls\[0\]\.every_ms: 40 ms must exceed length_ms"),
        ({}, good | {"t": 2.5}, r"stalls\[0\]\.t: 2\.5 s is after the end"),
        ({}, good | {"for": 1}, r"stalls\[0\]\.for"),
    ]
    for changes, stall, message in cases:
        with pytest.raises(ScenarioError, match=message):
            parse_scenario(base | changes | {"stalls": [stall]})
