"""``minihumanoid sim`` / ``plot`` / scenario files as a user meets them."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from minihumanoid.sim.scenarios import BUILTIN, ScenarioError, load_scenario
from tests.helpers import run_cli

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
    proc = run_cli("sim", str(bad), "--out", str(tmp_path / "never.mcap"))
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
        (["plot", str(tmp_path / "absent.mcap"), "--out", str(tmp_path)], "no such recording"),
    ):
        proc = run_cli(*args)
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
    example = textwrap.dedent(doc[doc.index('    name = "slow-walk"') : doc.index("Every field")])
    path = tmp_path / "example.toml"
    path.write_text(example)
    scenario = load_scenario(path)
    assert scenario.name == "slow-walk" and scenario.command_at(3.5).d_z == 0.30
