"""Generated C: compiled once and cached; the no-compiler fallback; the box-QP kernels."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from minihumanoid.controllers.ik import boxqp, codegen
from minihumanoid.controllers.ik.problem import build_ik_problem
from minihumanoid.controllers.ik.solver import IkSolver
from minihumanoid.controllers.ik.tasks import ComTask, FrameOrientationTask, FramePoseTask
from minihumanoid.controllers.robot_model import RobotModel
from minihumanoid.controllers.whole_body_ik import WholeBodyIk


def _small_problem(robot: RobotModel, com_level: int = 1, torso: bool = False):
    tasks = [FramePoseTask("left_sole", 0, frame="left_sole"), ComTask("com", com_level)]
    if torso:
        tasks.append(FrameOrientationTask("torso", 0, frame="torso"))
    return build_ik_problem(robot, tasks)


def test_compiled_once_then_loaded_from_the_cache(
    robot: RobotModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv("MINIHUMANOID_CACHE_DIR", str(tmp_path))
    caplog.set_level("INFO", logger="minihumanoid.native")
    first = IkSolver(_small_problem(robot))
    assert first.compiled
    libraries = list(tmp_path.glob("ik_*.so"))
    assert len(libraries) == 1
    assert "compiling the IK functions" in caplog.text
    stamp = libraries[0].stat().st_mtime_ns
    caplog.clear()
    second = IkSolver(_small_problem(robot))
    assert second.compiled and "compiling" not in caplog.text
    assert libraries[0].stat().st_mtime_ns == stamp
    # weights and levels are inputs: the same code, the same library
    IkSolver(_small_problem(robot, com_level=2))
    assert len(list(tmp_path.glob("ik_*.so"))) == 1
    # a different task structure is a different library (the key is the generated code)
    IkSolver(_small_problem(robot, torso=True))
    assert len(list(tmp_path.glob("ik_*.so"))) == 2
    assert not list(tmp_path.glob(".build-*"))  # no temporary build left behind


def test_without_a_compiler_it_falls_back_with_a_warning(
    robot: RobotModel, nominal_q: np.ndarray, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    compiled = WholeBodyIk(robot)
    monkeypatch.setenv("MINIHUMANOID_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    with pytest.warns(codegen.CompilerFallbackWarning, match="no C compiler"):
        fallback = WholeBodyIk(robot)
    assert not fallback.solver.compiled and compiled.solver.compiled
    assert not list(tmp_path.glob("ik_*.so"))
    target = np.array([0.01, -0.005, 0.25])
    for ik in (compiled, fallback):
        ik.data.set_configuration(nominal_q)
        ik.set_com(target)
    results = [ik.solve() for ik in (compiled, fallback)]
    assert results[0].status == results[1].status == "converged"
    assert results[0].iterations == results[1].iterations
    np.testing.assert_allclose(compiled.q, fallback.q, atol=1e-9)


def test_a_failing_compiler_also_falls_back(
    robot: RobotModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = tmp_path / "broken-cc"
    fake.write_text("#!/bin/sh\necho 'broken on purpose' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("MINIHUMANOID_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", str(fake))
    with pytest.warns(codegen.CompilerFallbackWarning, match="broken on purpose"):
        solver = IkSolver(_small_problem(robot))
    assert not solver.compiled


def test_a_compiler_with_arguments_and_a_damaged_cache_entry(
    robot: RobotModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os
    import subprocess
    import sys

    monkeypatch.setenv("MINIHUMANOID_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "gcc -pipe")  # a wrapper or extra flags, as CC often is
    assert IkSolver(_small_problem(robot)).compiled
    (library,) = tmp_path.glob("ik_*.so")
    damaged = tmp_path / "damaged"
    damaged.write_bytes(b"not a shared library")  # e.g. a cache shared with another machine
    os.replace(damaged, library)  # a new file: this process keeps its mapping of the old one
    # a new process finds the damaged entry: it rebuilds it instead of falling back
    probe = (
        "import warnings;"
        "from minihumanoid.controllers.robot_model import default_robot_model as d;"
        "from minihumanoid.controllers.ik.problem import build_ik_problem as b;"
        "from minihumanoid.controllers.ik.solver import IkSolver;"
        "from minihumanoid.controllers.ik.codegen import CompilerFallbackWarning as W;"
        "from minihumanoid.controllers.ik.tasks import ComTask, FramePoseTask;"
        "warnings.simplefilter('error', W);"
        "t = [FramePoseTask('left_sole', 0, frame='left_sole'), ComTask('com', 1)];"
        "print(IkSolver(b(d(), t)).compiled)"
    )
    command = [sys.executable, "-c", probe]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "True" and "rebuilding" in proc.stderr
    assert library.read_bytes()[:4] == b"\x7fELF"


def _random_qp(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    a = rng.normal(size=(n + 3, n))
    h = a.T @ a + 1e-3 * np.eye(n)
    g = rng.normal(size=n) * 3
    lo = -rng.uniform(0.0, 1.0, n)
    hi = rng.uniform(0.0, 1.0, n)
    lo[:2], hi[:2] = -np.inf, np.inf  # some free variables, like the floating base
    return h, g, lo, hi


def _kkt_violation(h, g, lo, hi, x) -> float:  # noqa: ANN001
    gradient = h @ x + g
    at_lo, at_hi = np.isclose(x, lo), np.isclose(x, hi)
    free = ~(at_lo | at_hi)
    return max(
        float(np.abs(gradient[free]).max(initial=0.0)),
        float((-gradient[at_lo]).max(initial=0.0)),  # at the lower bound the gradient pushes down
        float(gradient[at_hi].max(initial=0.0)),
        float((lo - x).max()),
        float((x - hi).max()),
    )


def test_box_qp_c_kernel_and_numpy_twin_agree_and_solve_the_kkt(robot: RobotModel) -> None:
    lib = IkSolver(_small_problem(robot)).lib
    assert lib is not None
    rng = np.random.default_rng(3)
    for trial in range(300):
        h, g, lo, hi = _random_qp(rng, 12)
        compiled = boxqp.BoxQp(h.copy(), g.copy(), lo.copy(), hi.copy(), lib)
        twin = boxqp.BoxQp(h.copy(), g.copy(), lo.copy(), hi.copy(), None)
        assert compiled.solve() > 0 and twin.solve() > 0
        np.testing.assert_allclose(compiled.x, twin.x, atol=1e-9, err_msg=f"trial {trial}")
        np.testing.assert_array_equal(compiled.active, twin.active)
        assert _kkt_violation(h, g, lo, hi, compiled.x) < 1e-8


def test_box_qp_warm_start_and_indefinite_input(robot: RobotModel) -> None:
    lib = IkSolver(_small_problem(robot)).lib
    rng = np.random.default_rng(5)
    h, g, lo, hi = _random_qp(rng, 10)
    qp = boxqp.BoxQp(h, g, lo, hi, lib)
    cold = qp.solve()
    warm = qp.solve()  # same problem, active set kept
    assert warm == 1 <= cold
    # a hopeless (negative definite) H: the kernel says so and leaves a zero step
    for kernel in (lib, None):
        hopeless = boxqp.BoxQp(-np.eye(10), g.copy(), lo, hi, kernel)
        assert hopeless.solve() == boxqp.NUMERICAL_TROUBLE
        assert np.all(hopeless.x == 0.0)
    # a barely indefinite H (round-off on a singular one): extra damping recovers a step
    a = rng.normal(size=(9, 10))
    singular = a.T @ a
    singular[0, 0] -= 1e-13 * np.abs(singular).max()
    for kernel in (lib, None):
        qp = boxqp.BoxQp(singular.copy(), g.copy(), lo, hi, kernel)
        assert qp.solve() > 0
        assert np.isfinite(qp.x).all() and np.all(qp.x >= lo) and np.all(qp.x <= hi)
        assert np.abs(qp.x).max() > 0.0


def test_solver_never_returns_nan_from_numerical_trouble(robot: RobotModel, nominal_q: np.ndarray) -> None:
    ik = WholeBodyIk(robot)
    ik.data.set_configuration(nominal_q)
    ik.set_com(np.array([0.01, 0.0, 0.25]))
    ik.data.weights[-3:] = np.nan  # poison the weights of the COM rows: H and g become NaN
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        result = ik.solve()
    assert result.status == "infeasible"
    np.testing.assert_array_equal(ik.q, nominal_q)  # nothing applied
    # healthy weights again: the same workspace solves normally
    ik.data.set_weight("com", 1.0)
    assert ik.solve().status == "converged"


def test_compiled_loop_and_python_twin_agree_tick_by_tick(robot: RobotModel, nominal_q: np.ndarray) -> None:
    """solve.c and IkSolver._solve_python: same iterations, statuses and configurations on a
    loop that exercises every exit (met, vanished step, carry-over, budget, step bound,
    acceleration limit and its second pass, a bound raised past the joint, COM above reach)."""
    from minihumanoid.controllers.whole_body_ik import loop_ik_options
    from minihumanoid.runtime.bench.ik_cases import sway_targets

    twins = [WholeBodyIk(robot, loop_ik_options(0.004, acceleration_limit_rad_s2=200.0)) for _ in range(2)]
    twins[1].data.use_compiled_loop = False
    assert twins[0].data.use_compiled_loop
    for ik in twins:
        ik.data.set_configuration(nominal_q)
    exits = set()
    knee = robot.joint_index("left_knee")
    relaxed_ticks = 0
    for tick in range(1500):
        t = tick * 0.004
        targets = sway_targets(robot, t)
        com = targets.com_m + (np.array([0.0, 0.0, 0.05]) if 2.0 < t < 4.0 else 0.0)  # above reach
        knee_min = 0.4 if 1.0 < t < 1.5 else 0.01  # a bound raised past the joint
        left = targets.left_sole_m + (np.array([0.0, 0.0, 0.004]) if tick % 300 == 299 else 0.0)  # a kick
        results = []
        for ik in twins:
            ik.set_sole_pose("left_sole", left, np.eye(3))
            ik.set_sole_pose("right_sole", targets.right_sole_m, np.eye(3))
            ik.set_com(com)
            ik.data.set_joint_bound(knee, knee_min, robot.q_upper_rad[knee])
            results.append(ik.solve())
        assert results[0].status == results[1].status, tick
        assert results[0].iterations == results[1].iterations, tick
        assert results[0].relaxed == results[1].relaxed, tick
        relaxed_ticks += results[0].relaxed > 0
        np.testing.assert_allclose(twins[0].q, twins[1].q, atol=1e-9, err_msg=f"tick {tick}")
        assert twins[0].data.task_errors() == pytest.approx(twins[1].data.task_errors(), abs=1e-9)
        exits.add((str(results[0].status), results[0].iterations))
    assert {s for s, _ in exits} >= {"converged", "limited"}
    assert max(i for _, i in exits) >= 3 and min(i for _, i in exits) == 0
    assert relaxed_ticks > 0  # the kicks made the acceleration limit give way, in both twins


def test_a_box_qp_the_old_method_cycled_on_is_solved_in_a_few_passes(robot: RobotModel) -> None:
    """A box QP of a fig6 walk (tests/data/box_qp_cycling_case.json, its warm start
    included) on which adding every violated bound at once cycled until its 50-pass budget
    ran out: the feasible active-set method solves it, both kernels alike."""
    import json

    case = json.loads((Path(__file__).parent / "data" / "box_qp_cycling_case.json").read_text())
    h, g, lo, hi, x0 = (np.array(case[k], dtype=float) for k in ("h", "g", "lo", "hi", "x"))
    lib = IkSolver(_small_problem(robot)).lib
    solutions = []
    for kernel in (lib, None):
        qp = boxqp.BoxQp(h.copy(), g.copy(), lo.copy(), hi.copy(), kernel)
        qp.active[:] = case["active"]
        qp.x[:] = x0
        passes = qp.solve()
        assert 0 < passes <= 2 * g.size, passes
        assert _kkt_violation(h, g, lo, hi, qp.x) < 1e-8
        solutions.append(qp.x.copy())
    np.testing.assert_allclose(*solutions, atol=1e-12)


def test_box_qp_never_spends_its_budget_from_any_warm_start(robot: RobotModel) -> None:
    """Tight boxes (most bounds active at the optimum) from random warm starts — active sets
    and previous solutions that have nothing to do with the problem, as when the IK's
    linearisation moves between solves: the cost falls at every pass, so the solve ends
    within a few passes per bound and is exact, compiled or not."""
    lib = IkSolver(_small_problem(robot)).lib
    rng = np.random.default_rng(11)
    worst = 0
    for trial in range(300):
        n = int(rng.integers(4, 25))
        h, g, lo, hi = _random_qp(rng, n)
        lo, hi = lo * 0.05, hi * 0.05  # tight: the unconstrained step leaves the box
        active = rng.integers(-1, 2, n).astype(np.int8)
        active[np.isinf(lo) & (active < 0)] = 0
        active[np.isinf(hi) & (active > 0)] = 0
        x0 = rng.normal(size=n)
        results = []
        for kernel in (lib, None):
            qp = boxqp.BoxQp(h.copy(), g.copy(), lo.copy(), hi.copy(), kernel)
            qp.active[:], qp.x[:] = active, x0
            passes = qp.solve()
            assert 0 < passes <= 2 * n + 2, (trial, passes)
            assert _kkt_violation(h, g, lo, hi, qp.x) < 1e-8, trial
            assert np.all(qp.x >= lo) and np.all(qp.x <= hi)  # exactly inside: no tolerance
            results.append((passes, qp.x.copy()))
            worst = max(worst, passes)
        assert results[0][0] == results[1][0]
        np.testing.assert_allclose(results[0][1], results[1][1], atol=1e-9)
    assert worst > 5  # the cases do need many passes (the test is not vacuous)
