"""Shared fixtures: the packaged robot and warm IK instances (built once per session)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from minihumanoid.controllers.robot_model import RobotModel, default_robot_model
from minihumanoid.controllers.whole_body_ik import (
    WholeBodyIk,
    com_height_range_m,
    loop_ik_options,
    nominal_stance_q,
)
from minihumanoid.drivers.faults import FaultCode


def pytest_configure(config: pytest.Config) -> None:
    """Compiled IK libraries go to a cache inside this checkout unless one is given (``make
    test`` gives .venv/cache): never the user's ~/.cache, never a folder other sessions or
    checkouts share (entries are keyed by their code, but a shared /tmp folder is another
    process's to change)."""
    os.environ.setdefault(
        "MINIHUMANOID_CACHE_DIR", str(config.rootpath / ".pytest_cache" / "minihumanoid-cache")
    )


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    return default_robot_model()


@pytest.fixture(scope="session")
def com_range(robot: RobotModel) -> tuple[float, float]:
    """(lowest, highest) reachable COM height at the nominal stance."""
    return com_height_range_m(robot)


@pytest.fixture(scope="session")
def nominal_q(robot: RobotModel) -> np.ndarray:
    return nominal_stance_q(WholeBodyIk(robot))


@pytest.fixture
def loop_ik(robot: RobotModel, nominal_q: np.ndarray) -> WholeBodyIk:
    """The IK as a 1 kHz loop runs it (step bound from the velocity limits, carry-over)."""
    ik = WholeBodyIk(robot, loop_ik_options(0.001))
    ik.data.set_configuration(nominal_q)
    return ik


@pytest.fixture(scope="session")
def run_recorded(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """Run a scenario once per session (memoised) and return its Recording and summary."""
    from minihumanoid.runtime.lockstep import run_scenario
    from minihumanoid.runtime.telemetry.recording import read_recording
    from minihumanoid.sim.scenarios import BUILTIN

    cache: dict = {}
    folder = tmp_path_factory.mktemp("runs")

    def run(name: str, expect_fault: FaultCode | None = None, **overrides: object):  # noqa: ANN202
        """``expect_fault``: the code of the fault the run must end on; without it the run
        must reach its duration with no fault (every caller gets that checked)."""
        key = (name, tuple(sorted(overrides.items())))
        if key not in cache:
            scenario = BUILTIN[name].with_overrides(**overrides)
            label = "-".join([name, *(f"{k}{v}" for k, v in sorted(overrides.items()))])
            path = folder / f"{label}.mcap"
            summary = run_scenario(scenario, path)
            cache[key] = (read_recording(path), summary, path, scenario.duration_s)
        rec, summary, path, duration_s = cache[key]
        assert_run_ended(summary, duration_s, expect_fault)
        return rec, summary, path

    return run


def assert_run_ended(summary, duration_s: float, expect_fault: FaultCode | None = None) -> None:  # noqa: ANN001
    """How a recorded run ended: at its duration without a fault, or on the expected one
    (by its code, not its wording)."""
    if expect_fault is None:
        assert summary.fault is None, f"{summary.scenario} ended on a fault: {summary.fault!r}"
        assert summary.sim_s >= duration_s - 1e-6, (
            f"{summary.scenario} stopped at {summary.sim_s} s of {duration_s}"
        )
    else:
        assert summary.fault is not None and summary.fault.code is expect_fault, (
            f"{summary.scenario}: expected a {expect_fault.name} fault, got {summary.fault!r}"
        )
