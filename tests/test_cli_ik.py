"""``minihumanoid ik`` and ``minihumanoid bench ik`` as a user runs them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.whole_body_ik import com_position_m
from tests.helpers import run_cli, run_main


def test_ik_json_feasible_target(robot: RobotModel) -> None:
    proc = run_main("ik", "--com", "0.01", "-0.005", "0.25", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) >= {"q", "base", "com", "errors", "iterations", "solve_us", "status"}
    assert out["status"] == "converged"
    assert set(out["q"]) == set(robot.joint_names)
    assert set(out["base"]) == {"pos", "quat_xyzw"}
    assert max(out["errors"].values()) < 1e-6
    # the printed configuration really puts the COM there
    q = np.concatenate(
        [out["base"]["pos"], out["base"]["quat_xyzw"], [out["q"][n] for n in robot.joint_names]]
    )
    np.testing.assert_allclose(com_position_m(robot, q), [0.01, -0.005, 0.25], atol=1e-6)
    np.testing.assert_allclose(out["com"], [0.01, -0.005, 0.25], atol=1e-6)


def test_ik_above_the_limit_is_limited_with_the_soles_exact() -> None:
    proc = run_main("ik", "--com", "0", "0", "0.30", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["status"] == "limited"
    assert out["errors"]["left_sole"] < 1e-6 and out["errors"]["right_sole"] < 1e-6
    assert 0.0 <= out["q"]["left_knee"] <= 0.02
    assert out["errors"]["com"] > 0.005


def test_ik_stance_width_moves_the_soles(robot: RobotModel) -> None:
    proc = run_main("ik", "--com", "0", "0", "0.25", "--stance-width", "0.12", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["status"] == "converged"
    assert out["q"]["left_hip_roll"] > 0.05  # legs spread


def test_ik_human_readable_output() -> None:
    proc = run_cli("ik", "--com", "0", "0", "0.26")
    assert proc.returncode == 0, proc.stderr
    for word in ("status", "COM", "base", "task errors", "left_knee", "iterations"):
        assert word in proc.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["ik", "--com", "0", "nan", "0.25"], "must be finite"),
        (["ik", "--com", "0", "0", "inf"], "must be finite"),
        (["ik", "--com", "0", "0"], "expected 3 arguments"),
        (["ik"], "--com"),
        (["ik", "--com", "0", "0", "0.25", "--stance-width", "-1"], "must be > 0"),
        (["ik", "--com", "a", "0", "0.25"], "not a number"),
        (["bench", "ik", "--walk", "/nonexistent/run.mcap"], "run.mcap: no such file"),
        (["bench", "ik", "--walk", "/proc/self/status"], "not a readable MCAP recording"),
    ],
)
def test_ik_bad_arguments_exit_2_with_one_line(args: list[str], message: str) -> None:
    proc = run_main(*args)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr


def test_bench_ik_json_has_every_case_and_library() -> None:
    proc = run_main("bench", "ik", "--ticks", "300", "--repeat", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert set(report["cases"]) == {"feasible", "above_limit", "below_limit", "sway", "walk"}
    # the walk case: a recorded fig6 walk's targets at the loop's 250 Hz, ours as the loop runs it
    assert report["case_tick_s"]["walk"] == pytest.approx(0.004) and report["case_tick_s"]["sway"] == 0.001
    walk = report["cases"]["walk"]["minihumanoid"]
    assert walk["iterations"]["max"] >= walk["iterations"]["p99"] >= 1  # it does iterate
    assert walk["ticks_sole_error_over_1um"] <= 3 and walk["worst_sole_error_m"] < 1e-3, walk
    # placo cannot load beside our Pinocchio: it ran in its own environment (made once)
    assert "placo" not in report["skipped"] and "bench-placo" in report["versions"]["placo_environment"]
    for case, libraries in report["cases"].items():
        assert {"minihumanoid", "pink", "placo"} <= set(libraries), (case, report["skipped"])
        # placo held its hard sole tasks (its errors measured here, with our Pinocchio)
        assert libraries["placo"]["worst_sole_error_m"] < 1e-3, (case, libraries["placo"])
        for name, figures in libraries.items():
            for key in ("median_us", "p99_us", "worst_sole_error_m", "final_com_error_m"):
                assert np.isfinite(figures[key]) and figures[key] >= 0.0, (case, name, key)
            assert "ticks_to_converge" in figures
    # our feet hold at the limit, which is the point of the exercise
    assert report["cases"]["above_limit"]["minihumanoid"]["ticks_sole_error_over_1um"] == 0
    assert report["cases"]["above_limit"]["minihumanoid"]["worst_sole_error_m"] < 1e-6


def test_bench_ik_replays_the_walk_of_a_given_recording(run_recorded) -> None:
    _, _, path = run_recorded("fig7-sideward")
    args = ("--ticks", "100", "--repeat", "1", "--walk", str(path), "--no-placo-venv", "--json")
    proc = run_main("bench", "ik", *args)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert "placo" in report["skipped"]  # not beside us, and not in an environment of its own
    assert "fig7-sideward" in report["case_descriptions"]["walk"]
    walk = report["cases"]["walk"]["minihumanoid"]
    assert walk["ticks_sole_error_over_1um"] <= 2, walk  # sideward steps, the soles held
