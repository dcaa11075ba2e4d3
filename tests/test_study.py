"""``minihumanoid study``: the grid, its runs in parallel processes, the table and the maps;
the figures it reads from ``report`` (the walk against its command at each link of the
chain); the sole friction it varies, as PyBullet really applies it."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from minihumanoid.runtime.lockstep import run_scenario
from minihumanoid.runtime.run_report import run_report
from minihumanoid.runtime.study import (
    MAX_POINTS,
    StudyError,
    grid_points,
    limit_phase,
    paper_damping,
    parse_grid,
)
from minihumanoid.runtime.telemetry.recording import read_recording
from minihumanoid.sim.scenarios import BUILTIN, ScenarioError, parse_scenario
from tests.helpers import run_cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_the_damping_follows_the_stiffness_as_the_paper_pairs_them() -> None:
    assert paper_damping(10.0) == pytest.approx(4.0, abs=1e-12)  # Fig. 9-10
    assert paper_damping(300.0) == pytest.approx(40.0, abs=1e-12)  # Fig. 8
    assert paper_damping(0.0) == 0.0
    assert 4.0 < paper_damping(30.0) < paper_damping(100.0) < 40.0


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["K=10"], "--grid 'K=10': expected AXIS=V1,V2,... with AXIS one of K_xy, K_z"),
        (["K_xy"], "expected AXIS=V1,V2"),
        (["K_xy=10,ten"], "--grid K_xy: '10,ten' is not a comma-separated list of numbers"),
        (["K_xy=10,-1"], "--grid K_xy: every value must be finite and >= 0"),
        (["friction=nan"], "--grid friction: every value must be finite and >= 0"),
        (["K_xy=10,10"], "--grid K_xy: '10,10' repeats a value"),
        (["K_xy=10", "K_xy=30"], "--grid K_xy: given twice"),
        (
            [f"K_xy={','.join(str(i) for i in range(40))}", f"K_z={','.join(str(i) for i in range(40))}"],
            "1600 points",
        ),
    ],
)
def test_a_grid_that_cannot_be_run_is_refused_naming_what(items: list[str], message: str) -> None:
    with pytest.raises(StudyError, match=message.replace("[", r"\[").replace("(", r"\(")):
        parse_grid(items)
    assert MAX_POINTS < 1600


def test_the_grid_points_take_the_scenario_s_values_where_an_axis_is_not_given() -> None:
    fig10 = BUILTIN["fig10"]
    points = grid_points(fig10, parse_grid(["K_xy=10,300", "friction=0.5,1"]))
    assert [(p.K_xy, p.C_xy, p.friction) for p in points] == [
        (10.0, 4.0, 0.5),
        (10.0, 4.0, 1.0),
        (300.0, 40.0, 0.5),
        (300.0, 40.0, 1.0),
    ]
    assert {(p.K_z, p.C_z, p.vlf_z_above) for p in points} == {(fig10.K[2], fig10.C[2], 1.0)}
    # gridded dampings replace the paired ones; an unstable point is refused before any run
    assert {p.C_xy for p in grid_points(fig10, parse_grid(["K_xy=10", "C_xy=1,2"]))} == {1.0, 2.0}
    with pytest.raises(StudyError, match=r"K_xy=20000 .*[KC]\[0\]: VLF gains .* are unstable"):
        grid_points(fig10, parse_grid(["K_xy=20000"]))
    below_one = r"vlf_z_above: vlf_z_above_scale must be within \[0, 1\], got '0,2'"
    with pytest.raises(StudyError, match=below_one):
        parse_grid(["vlf_z_above=0,2"])


def test_friction_is_a_whole_body_option_and_pybullet_applies_it(robot, nominal_q) -> None:
    scenario = BUILTIN["fig10"].with_overrides(friction=0.35)
    assert scenario.friction == 0.35 and scenario.to_dict()["friction"] == 0.35
    with pytest.raises(ScenarioError, match="friction: only a whole-body scenario"):
        BUILTIN["fig6"].with_overrides(friction=0.5)
    with pytest.raises(ScenarioError, match=r"friction: .*0\.01 is outside"):
        parse_scenario(
            {"duration_s": 1.0, "dynamics": "pybullet", "friction": 0.01, "timeline": [{"t": 0.0}]}
        )
    from minihumanoid.sim.whole_body_plant import PlantOptions, WholeBodyPlant

    plant = WholeBodyPlant(robot, nominal_q, 250.0, options=PlantOptions(sole_friction=0.35))
    try:
        physics = plant.sim.physics
        for link in physics.sole_link_ids:
            info = pb.getDynamicsInfo(physics.body, link, physicsClientId=physics.client)
            assert info[1] == pytest.approx(0.35)  # lateral friction
    finally:
        plant.close()
    done = run_cli("sim", "fig6", "--friction", "0.5", "--out", "x.mcap")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "friction: only" in done.stderr


def test_report_says_how_much_of_the_command_each_link_of_the_chain_walked(tmp_path: Path) -> None:
    """A kinematic robot follows its IK: at the height limit the model, the estimate (there:
    the applied joints' FK) walk the commanded sideward 0.05 m/s, measured along it."""
    out = tmp_path / "side.mcap"
    run_scenario(BUILTIN["fig7-sideward"], out, scene_rate_hz=0.0)
    report = run_report(read_recording(out))
    phase = limit_phase(report)
    assert phase["d_z_m"] == 0.30 and phase["commanded"] == [0.0, 0.05, 0.0]
    assert 0.85 < phase["model_speed_fraction"] < 1.15, phase
    assert 0.85 < phase["estimate_speed_fraction"] < 1.15, phase
    assert "true_speed_fraction" not in phase  # no ground truth in a kinematic run
    assert phase["whole_stances"] >= 8
    assert phase["com_z_ref_mean_m"] > phase["com_z_actual_mean_m"]  # the model floats above at the limit


def test_a_study_runs_its_grid_in_parallel_and_writes_the_table_and_maps(tmp_path: Path) -> None:
    out = tmp_path / "study"
    done = run_cli(
        "study", "fig10", "--grid", "K_xy=10,300", "--duration", "2.6", "--jobs", "2", "--out", str(out),
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "2 of 2 runs, 2 walked to the end" in done.stdout
    progress = [line for line in done.stderr.splitlines() if line.startswith("[")]
    assert len(progress) == 2 and progress[-1].startswith("[####################] 2/2"), done.stderr
    assert "pybullet build time" not in done.stderr
    with (out / "study.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["K_xy"], r["C_xy"]) for r in rows] == [("10.0", "4.0"), ("300.0", "40.0")]  # grid order
    table = json.loads((out / "study.json").read_text())
    assert table["complete"] and table["grid"] == {"K_xy": [10.0, 300.0]}
    assert table["scenario"]["name"] == "fig10" and table["scenario"]["duration_s"] == 2.6
    for row in table["rows"]:
        assert row["survived"] and row["walked_s"] == pytest.approx(2.6) and row["fault"] == ""
        assert row["d_z_limit_m"] == 0.30
        # forward at about the commanded speed, the model, the estimate and the truth (over the
        # 0.6 s at the limit each is within a step's sway of it)
        for link in ("model", "estimate", "true"):
            assert 0.5 < row[f"{link}_speed_fraction"] < 1.5, (link, row)
        assert row["stance_slip_mean_mm"] > 0 and row["reach_m"] == pytest.approx(0.294, abs=0.002)
        assert np.isfinite(row["model_above_robot_m"]) and row["true_com_z_below_reach_m"] > 0
    for figure in ("survived", "true_speed_fraction", "stance_slip_mean_mm", "model_above_robot_m"):
        assert (out / f"study-{figure}.png").read_bytes()[:8] == PNG_MAGIC
    assert not list(out.glob("**/*.mcap"))  # no --keep-recordings: the runs' files are gone


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["fig6", "--grid", "K_xy=10"], "fig6: a study needs a whole-body scenario"),
        (["fig10", "--grid", "K_q=10"], "--grid 'K_q=10': expected AXIS"),
        (["nosuch", "--grid", "K_xy=10"], "unknown scenario 'nosuch'"),
        (["fig10", "--grid", "K_xy=10", "--jobs", "0"], "--jobs: must be >= 1"),
    ],
)
def test_a_study_given_bad_arguments_says_so_in_one_line(
    tmp_path: Path, args: list[str], message: str
) -> None:
    done = run_cli("study", *args, "--out", str(tmp_path / "s"))
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert message in done.stderr and not (tmp_path / "s").exists()


def test_a_study_will_not_write_into_a_file(tmp_path: Path) -> None:
    target = tmp_path / "afile"
    target.write_text("keep")
    done = run_cli("study", "fig10", "--grid", "K_xy=10", "--out", str(target))
    assert done.returncode == 2 and "exists and is not a directory" in done.stderr
    assert target.read_text() == "keep"


def test_the_plant_options_are_whole_body_only_and_checked() -> None:
    fig10 = BUILTIN["fig10"]
    with pytest.raises(ScenarioError, match="mass_scale: only a whole-body scenario"):
        BUILTIN["fig6"].with_overrides(mass_scale=1.1)
    with pytest.raises(ScenarioError, match="pushes: only a whole-body scenario"):
        BUILTIN["fig6"].with_overrides(pushes=[{"t": 1.0, "impulse_ns": [1.0, 0.0]}])
    with pytest.raises(ScenarioError, match=r"pushes\[0\].t: 20.0 s is after the end"):
        fig10.with_overrides(pushes=[{"t": 20.0, "impulse_ns": [1.0, 0.0]}])
    with pytest.raises(ScenarioError, match=r"floor_step_m: .*0\.2 is outside"):
        fig10.with_overrides(floor_step_m=0.2)
    shorter = fig10.with_overrides(pushes=[{"t": 6.0, "impulse_ns": [1.0, 0.0]}]).with_overrides(
        duration_s=3.0
    )
    assert shorter.pushes == ()  # a shorter run keeps the pushes it reaches, as its timeline
    points = grid_points(fig10, parse_grid(["push_x_ns=-0.5,0.5", "floor_slope_rad=-0.02"]))
    assert [(p.push_x_ns, p.floor_slope_rad) for p in points] == [(-0.5, -0.02), (0.5, -0.02)]


def test_a_push_at_the_limit_survived_and_one_that_is_not(tmp_path: Path) -> None:
    """fig10 at the height limit, pushed forward on the pelvis 6 s into the walk over 0.1 s:
    0.8 N s (the robot's 3.9 kg given 0.2 m/s) is walked through, 1.6 N s throws it over
    within a second; the push is really applied (PyBullet's COM speeds up while it lasts)."""
    runs = {}
    for impulse in (0.0, 0.8, 1.6):
        scenario = BUILTIN["fig10"].with_overrides(
            duration_s=7.5,
            pushes=[{"t": 6.0, "impulse_ns": [impulse, 0.0], "duration_s": 0.1}] if impulse else [],
        )
        out = tmp_path / f"push-{impulse}.mcap"
        summary = run_scenario(scenario, out, scene_rate_hz=0.0)
        rec = read_recording(out)
        t = rec.column("com", "t")
        com = rec.column("sim", "com")[: len(t)]
        i0, i1 = np.searchsorted(t, [6.0, 6.1])
        runs[impulse] = (summary, (com[i1, 0] - com[i0, 0]) / (t[i1] - t[i0]))
    assert runs[0.0][0].fault is None and runs[0.8][0].fault is None and runs[0.8][0].sim_s == 7.5
    assert runs[1.6][0].fault is not None and runs[1.6][0].sim_s < 7.5
    assert runs[0.8][1] > runs[0.0][1] + 0.03, (runs[0.0][1], runs[0.8][1])


def test_a_run_that_fails_is_its_row_not_the_study_s(tmp_path: Path) -> None:
    """A worker's exception becomes that point's row (no figures, the reason as its fault);
    the table and the maps are written with it."""
    from minihumanoid.runtime.study import COLUMNS, failed_row, write_table
    from minihumanoid.runtime.study_plots import heat_maps

    good, bad = grid_points(BUILTIN["fig10"], parse_grid(["K_xy=10,30"]))
    row = failed_row(bad, "the run failed: RuntimeError: boom")
    assert set(COLUMNS) - {"wall_s"} <= set(row) and row["survived"] is False
    assert row["true_speed_fraction"] is None and row["K_xy"] == 30.0
    walked = failed_row(good, "") | {"survived": True, "walked_s": 16.0, "true_speed_fraction": 0.97}
    csv_path, _ = write_table([row, walked], tmp_path, {"complete": True})
    assert "the run failed: RuntimeError: boom" in csv_path.read_text()
    maps = heat_maps([row, walked], ["K_xy"], tmp_path, "t")
    assert (tmp_path / "study-true_speed_fraction.png") in maps
