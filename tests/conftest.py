"""Shared fixtures: the packaged robot and warm IK instances (built once per session)."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import pytest

from minihumanoid.controllers.robot_model import RobotModel, default_robot_model
from minihumanoid.controllers.whole_body_ik import (
    WholeBodyIk,
    com_height_range_m,
    loop_ik_options,
    nominal_stance_q,
)


def pytest_configure(config: pytest.Config) -> None:
    """Compiled IK libraries go to a test cache unless one is given (``make test`` gives
    .venv/cache), never to the user's ~/.cache; entries are keyed by their code, so the
    cache is safe to share between runs."""
    os.environ.setdefault(
        "MINIHUMANOID_CACHE_DIR", os.path.join(tempfile.gettempdir(), "minihumanoid-test-cache")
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

    def run(name: str, **overrides: object):  # noqa: ANN202
        key = (name, tuple(sorted(overrides.items())))
        if key not in cache:
            scenario = BUILTIN[name].with_overrides(**overrides)
            label = "-".join([name, *(f"{k}{v}" for k, v in sorted(overrides.items()))])
            path = folder / f"{label}.mcap"
            summary = run_scenario(scenario, path)
            cache[key] = (read_recording(path), summary, path)
        return cache[key]

    return run
