"""``minihumanoid bench ik``: our IK against the Python IK libraries people use today.

All libraries run in one process on our URDF, on the same cases (``ik_cases``), from
the same nominal stance: ``--ticks`` warm-started ticks of 1 ms, each one solve plus the
integration of the configuration, the way those libraries run in a control loop (ours
with ``loop_ik_options``). Only
``tick()`` is timed; errors are measured afterwards with Pinocchio on each library's
configuration, the same way for all. The garbage collector is off while timing, for all.

placo, which cannot load beside our Pinocchio, runs in an environment of its own
(``placo_venv``: made once under ``<sys.prefix>/bench-placo``) on the same URDF, start and
targets; its errors are measured here like everyone's.

The ``walk`` case replays the IK targets of a recorded walk (fig6 at the limit, recorded
first, or ``--walk RUN.mcap``) at its 250 Hz, ours with the loop's acceleration limit: the
benchmark then times what the loop asks of the IK.

Figures per library and case: per-tick median, p99 and max time (ours: also the
iterations a tick); ticks to converge (the first
tick from which the COM error stays within 0.1 mm of its final value and both soles
within 0.1 mm of their targets; null if never); the worst sole position error after tick
10; the final COM error; the number of ticks with a sole error above 1 um; and the ratio
of each library's median time to ours.
"""

from __future__ import annotations

import gc
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from minihumanoid.controllers.robot_model import RobotModel, default_robot_model
from minihumanoid.controllers.whole_body_ik import (
    LEFT_SOLE,
    RIGHT_SOLE,
    WholeBodyIk,
    arm_joint_names,
    com_height_range_m,
    loop_ik_options,
    nominal_stance_q,
)
from minihumanoid.runtime.bench.ik_cases import IkCase, ik_cases, recorded_walk_case

OURS = "minihumanoid"
TICK_S = 0.001
CONVERGED_M = 1e-4
SOLE_EXACT_M = 1e-6


class MinihumanoidAdapter:
    """Our IK behind the benchmark's adapter interface (see ``competitors``), with the
    loop's options for ticks of ``dt_s`` (and its acceleration limit, when given)."""

    name = OURS

    def __init__(
        self, robot: RobotModel, dt_s: float = TICK_S, acceleration_limit_rad_s2: float | None = None
    ) -> None:
        self.robot = robot
        self.ik = WholeBodyIk(robot, loop_ik_options(dt_s, acceleration_limit_rad_s2))
        self.iterations: list[int] = []  # per tick, for the figures (not timed)

    def reset(self, q0: np.ndarray) -> None:
        self.ik.data.set_configuration(q0)
        self.ik.data.reset_multipliers()

    def set_targets(self, left_sole, right_sole, com, torso_rotation, arm_posture) -> None:  # noqa: ANN001
        self.ik.set_sole_pose(LEFT_SOLE, *left_sole)
        self.ik.set_sole_pose(RIGHT_SOLE, *right_sole)
        self.ik.set_com(com)
        self.ik.data.set_rotation("torso", torso_rotation)
        self.ik.data.set_posture("arms", np.array([arm_posture[j] for j in arm_joint_names()]))

    def tick(self, dt: float) -> None:
        self.last = self.ik.solve()

    def configuration(self) -> np.ndarray:
        return self.ik.q.copy()


def _adapters(robot: RobotModel) -> tuple[list, dict[str, str]]:
    adapters: list = [MinihumanoidAdapter(robot)]
    try:
        from minihumanoid.runtime.bench.competitors import available_adapters
    except ImportError as exc:  # the bench extra is not installed
        return adapters, {"competitors": f"not importable: {exc}"}
    theirs, skipped = available_adapters(robot)
    return adapters + list(theirs), dict(skipped)


def run_case(adapter, robot: RobotModel, case: IkCase, q0: np.ndarray, ticks: int) -> dict:  # noqa: ANN001
    """Run one case on one library; returns its figures."""
    eye = np.eye(3)
    arms = {name: 0.0 for name in arm_joint_names()}
    adapter.reset(q0)
    targets = [case.targets(k * case.tick_s) for k in range(ticks)]
    times_ns = np.empty(ticks)
    configurations = np.empty((ticks, robot.nq))
    iterations = np.zeros(ticks, dtype=int) if adapter.name == OURS else None
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for k, target in enumerate(targets):
            left = (target.left_sole_m, yaw_rotation(target.left_yaw_rad))
            right = (target.right_sole_m, yaw_rotation(target.right_yaw_rad))
            adapter.set_targets(left, right, target.com_m, eye, arms)
            started = time.perf_counter_ns()
            adapter.tick(case.tick_s)
            times_ns[k] = time.perf_counter_ns() - started
            if iterations is not None:
                iterations[k] = adapter.last.iterations
            configurations[k] = adapter.configuration()
    finally:
        if gc_was_enabled:
            gc.enable()
    return case_figures(robot, targets, times_ns, configurations, iterations)


def case_figures(
    robot: RobotModel,
    targets: list,
    times_ns: np.ndarray,
    configurations: np.ndarray,
    iterations: np.ndarray | None = None,
) -> dict:
    """A library's figures on a case from its tick times and configurations: the errors
    measured with our Pinocchio, the same way for every library."""
    model = robot.pin_model
    data = model.createData()
    left_id, right_id = robot.frame_ids["left_sole"], robot.frame_ids["right_sole"]
    ticks = len(targets)
    sole_error = np.empty(ticks)
    com_error = np.empty(ticks)
    for k, (target, q) in enumerate(zip(targets, configurations, strict=True)):
        pin.framesForwardKinematics(model, data, q)
        sole_error[k] = max(
            np.linalg.norm(data.oMf[left_id].translation - target.left_sole_m),
            np.linalg.norm(data.oMf[right_id].translation - target.right_sole_m),
        )
        com_error[k] = np.linalg.norm(pin.centerOfMass(model, data, q, False) - target.com_m)
    settled = (np.abs(com_error - com_error[-1]) < CONVERGED_M) & (sole_error < CONVERGED_M)
    unsettled = np.flatnonzero(~settled)
    if unsettled.size == 0:
        ticks_to_converge: int | None = 0
    elif unsettled[-1] == ticks - 1:
        ticks_to_converge = None
    else:
        ticks_to_converge = int(unsettled[-1] + 1)
    times_us = times_ns * 1e-3
    figures = {
        "median_us": float(np.median(times_us)),
        "p99_us": float(np.percentile(times_us, 99)),
        "max_us": float(times_us.max()),
        "ticks_to_converge": ticks_to_converge,
        "worst_sole_error_m": float(sole_error[10:].max()) if ticks > 10 else float(sole_error.max()),
        "final_com_error_m": float(com_error[-1]),
        "ticks_sole_error_over_1um": int((sole_error > SOLE_EXACT_M).sum()),
    }
    if iterations is not None:  # iterations a tick: what bounds the time (a solve's budget)
        figures["iterations"] = {
            "mean": float(iterations.mean()),
            "p99": float(np.percentile(iterations, 99)),
            "max": int(iterations.max()),
        }
    return figures


def yaw_rotation(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def recorded_walk(seconds: float, workdir: Path) -> Path:
    """The paper's fig6 walk at the limit, recorded by the kinematic lockstep: the
    ``walk`` case's targets, when no recording is given."""
    from minihumanoid.runtime.lockstep import run_scenario
    from minihumanoid.sim.scenarios import BUILTIN

    path = workdir / "fig6-walk.mcap"
    summary = run_scenario(BUILTIN["fig6"].with_overrides(duration_s=seconds), path)
    if summary.fault is not None:
        raise RuntimeError(f"the fig6 walk for the walk case stopped: {summary.fault}")
    return path


def run_benchmark(
    ticks: int = 2000,
    repeat: int = 3,
    progress: bool = False,
    walk=None,  # noqa: ANN001
    placo_venv: Path | None = None,
) -> dict:
    """Every case on every available library, ``repeat`` times; for each library and case
    the run with the lowest median is kept (shared machines are noisy: the fastest run is
    the least disturbed one, for every library alike). ``walk``: the recording whose
    targets the ``walk`` case replays (default: fig6 recorded first, as long as the ticks).
    ``placo_venv``: where placo runs when it cannot beside us (made if missing; None: not
    at all). Returns what ``--json`` prints."""
    robot = default_robot_model()
    low_m, high_m = com_height_range_m(robot)
    adapters, skipped = _adapters(robot)
    placo_python = None
    versions = _versions([a.name for a in adapters])
    if "placo" in skipped and placo_venv is not None:
        from minihumanoid.runtime.bench import placo_venv as venv

        try:
            placo_python, versions["placo"] = venv.ensure_venv(placo_venv, progress)
            reason = skipped.pop("placo")
            versions["placo_environment"] = f"{placo_venv} (beside us: {reason})"
        except venv.PlacoVenvError as exc:
            skipped["placo"] += f"; in its own environment: {exc}"
    q0 = nominal_stance_q(WholeBodyIk(robot))
    cases = ik_cases(robot, high_m, low_m)
    if walk is None:  # a Recording
        from minihumanoid.runtime.telemetry.recording import read_recording

        if progress:
            sys.stderr.write("\r  recording the fig6 walk for the walk case")
            sys.stderr.flush()
        with tempfile.TemporaryDirectory(prefix="minihumanoid-bench-ik-") as workdir:
            walk = read_recording(recorded_walk(ticks / 250.0 + 0.1, Path(workdir)))
            label = "fig6, recorded by the kinematic lockstep"
    else:
        label = walk.metadata.get("scenario", {}).get("name", "a recording")
    cases.append(recorded_walk_case(walk, label))
    results: dict[str, dict[str, dict]] = {}
    for case in cases:
        results[case.name] = {}
        case_adapters = adapters
        if case.tick_s != TICK_S or case.acceleration_limit_rad_s2 is not None:  # ours as the loop runs it
            ours = MinihumanoidAdapter(robot, case.tick_s, case.acceleration_limit_rad_s2)
            case_adapters = [ours, *(a for a in adapters if a.name != OURS)]
        for adapter in case_adapters:
            if progress:
                sys.stderr.write(f"\r  {case.name:<12} {adapter.name:<13}")
                sys.stderr.flush()
            runs = [run_case(adapter, robot, case, q0, ticks) for _ in range(repeat)]
            results[case.name][adapter.name] = min(runs, key=lambda r: r["median_us"])
        if placo_python is not None:
            from minihumanoid.runtime.bench import placo_venv as venv

            if progress:
                sys.stderr.write(f"\r  {case.name:<12} {'placo':<13}")
                sys.stderr.flush()
            targets, times_ns, configurations = venv.run_case(placo_python, robot, case, q0, ticks, repeat)
            runs = [case_figures(robot, targets, t, q) for t, q in zip(times_ns, configurations, strict=True)]
            results[case.name]["placo"] = min(runs, key=lambda r: r["median_us"])
        ours = results[case.name][OURS]["median_us"]
        for figures in results[case.name].values():
            figures["time_ratio_to_ours"] = figures["median_us"] / ours
    if progress:
        sys.stderr.write("\r" + " " * 40 + "\r")
    return {
        "ticks": ticks,
        "repeat": repeat,
        "tick_s": TICK_S,
        "case_tick_s": {c.name: c.tick_s for c in cases},
        "cases": results,
        "case_descriptions": {c.name: c.description for c in cases},
        "com_height_range_m": [low_m, high_m],
        "skipped": skipped,
        "versions": versions,
    }


def _versions(names: list[str]) -> dict[str, str]:
    from importlib import metadata

    packages = {"pink": "pin-pink", "placo": "placo", "mink": "mink"}
    out = {"pin": metadata.version("pin"), "casadi": metadata.version("casadi")}
    for name in names:
        if name in packages:
            out[packages[name]] = metadata.version(packages[name])
    return out


def format_table(report: dict) -> str:
    lines = [
        f"IK benchmark: {report['ticks']} ticks of {report['tick_s'] * 1e3:.0f} ms per case, one process, "
        f"best of {report['repeat']} runs",
        f"{'case':<12} {'library':<13} {'median us':>10} {'p99 us':>9} {'ticks to conv':>14} "
        f"{'worst sole m':>13} {'final COM m':>12} {'sole>1um':>9} {'time x ours':>12}",
    ]
    for case, libraries in report["cases"].items():
        for name, f in libraries.items():
            conv = "never" if f["ticks_to_converge"] is None else str(f["ticks_to_converge"])
            lines.append(
                f"{case:<12} {name:<13} {f['median_us']:>10.1f} {f['p99_us']:>9.1f} {conv:>14} "
                f"{f['worst_sole_error_m']:>13.2e} {f['final_com_error_m']:>12.2e} "
                f"{f['ticks_sole_error_over_1um']:>9d} {f['time_ratio_to_ours']:>12.2f}"
            )
    for name, reason in report["skipped"].items():
        lines.append(f"skipped {name}: {reason}")
    return "\n".join(lines)
