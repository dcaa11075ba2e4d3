"""``minihumanoid study``: a whole-body scenario run over a grid of VLF gains and sole
friction, in parallel processes — the map the paper leaves to future work (its Sec. V:
"feet friction and the influence of asymmetric viscoelastic parameters").

Each grid point is one lockstep run of the scenario (PyBullet behind CAN, deterministic),
read back with ``run_report``; a row of the table holds, at the height limit (the phase
with the highest commanded d_z): whether the robot walked to the end, the fraction of the
commanded velocity walked by the model, by the estimated robot and by the true robot (so
the speed lost to the virtual force, to tracking and to slip read apart), how far each
stance sole slid, the stance knees, the true COM height against the robot's reach and the
model's height above the robot.

Axes: ``K_xy``, ``K_z`` (VLF stiffness, s^-2; the paper's eq. (14)), ``C_xy``, ``C_z``
(damping, s^-1), ``friction`` (the soles' Coulomb coefficient), ``vlf_z_above`` (the
vertical virtual force's factor while the model is above the robot, 0..1: the asymmetric
VLF, controllers/com_zmp.py), and beyond the paper's conditions ``push_x_ns``, ``push_y_ns``
(an impulse on the pelvis PUSH_AT_S into the walk), ``mass_scale``, ``floor_slope_rad``,
``floor_step_m`` (the plant unlike the controller's model of it). A damping not given follows the stiffness as
the paper's two pairs do (K 10 / C 4, K 300 / C 40): C = 4 (K / 10)^0.677.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path

from minihumanoid.sim.scenarios import Scenario, ScenarioError

AXES = (
    "K_xy",
    "K_z",
    "C_xy",
    "C_z",
    "friction",
    "vlf_z_above",
    "push_x_ns",
    "push_y_ns",
    "mass_scale",
    "floor_slope_rad",
    "floor_step_m",
)
SIGNED_AXES = ("push_x_ns", "push_y_ns", "floor_slope_rad")  # may be negative
# a push axis: an impulse on the pelvis this long after the walk's start, over PUSH_S — in
# fig8/fig10 4 s into the walk at the limit (d_z 0.30 from 2 s)
PUSH_AT_S = 6.0
PUSH_S = 0.1
MAX_POINTS = 1000  # a grid beyond this is a typo, not a study (each point is a whole-body run)
# the paper's pairs, K 10 / C 4 (Fig. 9-10) and K 300 / C 40 (Fig. 8), joined by a power law
PAPER_DAMPING_EXPONENT = math.log(10.0) / math.log(30.0)


class StudyError(ValueError):
    """A grid that cannot be run; the message names the axis or value."""


def paper_damping(stiffness: float) -> float:
    """The damping C the paper would pair with the stiffness K (both per axis)."""
    return 4.0 * (stiffness / 10.0) ** PAPER_DAMPING_EXPONENT if stiffness > 0 else 0.0


def parse_grid(items: Sequence[str]) -> dict[str, tuple[float, ...]]:
    """``["K_xy=10,30", "friction=0.6"]`` -> {axis: values}; ``StudyError`` names what is wrong."""
    grid: dict[str, tuple[float, ...]] = {}
    for item in items:
        axis, sep, raw = item.partition("=")
        axis = axis.strip()
        if not sep or axis not in AXES:
            raise StudyError(f"--grid {item!r}: expected AXIS=V1,V2,... with AXIS one of {', '.join(AXES)}")
        if axis in grid:
            raise StudyError(f"--grid {axis}: given twice")
        try:
            values = tuple(float(v) for v in raw.split(","))
        except ValueError:
            raise StudyError(f"--grid {axis}: {raw!r} is not a comma-separated list of numbers") from None
        if not all(math.isfinite(v) and (v >= 0.0 or axis in SIGNED_AXES) for v in values):
            sign = "" if axis in SIGNED_AXES else " and >= 0"
            raise StudyError(f"--grid {axis}: every value must be finite{sign}, got {raw!r}")
        if len(set(values)) != len(values):
            raise StudyError(f"--grid {axis}: {raw!r} repeats a value")
        if axis == "vlf_z_above" and max(values) > 1.0:
            raise StudyError(f"--grid vlf_z_above: vlf_z_above_scale must be within [0, 1], got {raw!r}")
        grid[axis] = values
    size = math.prod(len(v) for v in grid.values())
    if size > MAX_POINTS:
        raise StudyError(f"--grid: {size} points; at most {MAX_POINTS}")
    return grid


@dataclass(frozen=True)
class StudyPoint:
    K_xy: float
    K_z: float
    C_xy: float
    C_z: float
    friction: float
    vlf_z_above: float = 1.0
    push_x_ns: float = 0.0
    push_y_ns: float = 0.0
    mass_scale: float = 1.0
    floor_slope_rad: float = 0.0
    floor_step_m: float = 0.0

    @property
    def label(self) -> str:
        return " ".join(f"{k}={v:g}" for k, v in asdict(self).items())

    @property
    def file_stem(self) -> str:
        return "_".join(f"{k}{v:g}" for k, v in asdict(self).items())


def grid_points(base: Scenario, grid: dict[str, tuple[float, ...]]) -> list[StudyPoint]:
    """Every combination of the grid's values, the base scenario's where an axis is not given
    (its x gain for the xy axes); each checked as a scenario file would be (the VLF's
    stability test among them) so a bad point is refused before anything runs."""
    given = {
        "K_xy": (base.K[0],),
        "K_z": (base.K[2],),
        "friction": (base.friction,),
        "vlf_z_above": (1.0,),
        "push_x_ns": (0.0,),
        "push_y_ns": (0.0,),
        "mass_scale": (base.mass_scale,),
        "floor_slope_rad": (base.floor_slope_rad,),
        "floor_step_m": (base.floor_step_m,),
    } | {k: v for k, v in grid.items() if k not in ("C_xy", "C_z")}
    rest = [a for a in AXES if a not in ("K_xy", "K_z", "C_xy", "C_z")]
    points = []
    for k_xy, k_z in itertools.product(given["K_xy"], given["K_z"]):
        c_xys = grid.get("C_xy", (paper_damping(k_xy) if "K_xy" in grid else base.C[0],))
        c_zs = grid.get("C_z", (paper_damping(k_z) if "K_z" in grid else base.C[2],))
        for c_xy, c_z, *others in itertools.product(c_xys, c_zs, *[given[a] for a in rest]):
            point = StudyPoint(
                k_xy, k_z, round(c_xy, 3), round(c_z, 3), **dict(zip(rest, others, strict=True))
            )
            try:
                scenario_at(base, point)
            except ScenarioError as exc:
                raise StudyError(f"{point.label}: {exc}") from None
            points.append(point)
    return points


def scenario_at(base: Scenario, point: StudyPoint) -> Scenario:
    """The base scenario with the point's gains and friction (validated)."""
    pushes = [dict(p) for p in base.to_dict()["pushes"]]
    if point.push_x_ns or point.push_y_ns:
        pushes.append(
            {"t": PUSH_AT_S, "impulse_ns": [point.push_x_ns, point.push_y_ns], "duration_s": PUSH_S}
        )
    return base.with_overrides(
        K=[point.K_xy, point.K_xy, point.K_z],
        C=[point.C_xy, point.C_xy, point.C_z],
        friction=point.friction,
        mass_scale=point.mass_scale,
        floor_slope_rad=point.floor_slope_rad,
        floor_step_m=point.floor_step_m,
        pushes=pushes,
    )


def limit_phase(report: dict) -> dict | None:
    """The longest phase at the highest commanded height: the walk at the limit."""
    phases = report["phases"]
    if not phases:
        return None
    top = max(p["d_z_m"] for p in phases)
    return max((p for p in phases if p["d_z_m"] == top), key=lambda p: p["t_s"][1] - p["t_s"][0])


def figures(report: dict, duration_s: float, reach_m: float) -> dict:
    """One row of the table from a run's report (``None`` where the run has no such figure)."""
    body = report["whole_body"] or {}
    phase = limit_phase(report) or {}
    knees = phase.get("stance_knee_min_rad")
    true_z = phase.get("true_com_z_mean_m")
    model_z, robot_z = phase.get("com_z_ref_mean_m"), phase.get("com_z_actual_mean_m")
    fell = report["faults"][0] if report["faults"] else ""
    slip = body.get("stance_slip_mean_m")
    return {
        "survived": not fell and report["duration_s"] >= duration_s - 1e-6,
        "walked_s": report["duration_s"],
        "fault": fell,
        "d_z_limit_m": phase.get("d_z_m"),
        "model_speed_fraction": phase.get("model_speed_fraction"),
        "estimate_speed_fraction": phase.get("estimate_speed_fraction"),
        "true_speed_fraction": phase.get("true_speed_fraction"),
        "stance_slip_mean_mm": None if slip is None else slip * 1e3,
        "stance_knee_median_rad": None if not knees else knees[1],
        "true_com_z_mean_m": true_z,
        "reach_m": reach_m,
        "true_com_z_below_reach_m": None if true_z is None else reach_m - true_z,
        "model_above_robot_m": None if model_z is None else model_z - robot_z,
        "cop_near_edge_fraction": body.get("cop_near_edge_fraction"),
    }


def run_point(base: Scenario, point: StudyPoint, recordings: str | None) -> dict:
    """One grid point's run and its row (in a worker process). The recording is kept in
    ``recordings`` when given, else written to a temporary file and removed."""
    import warnings

    from minihumanoid import native
    from minihumanoid.controllers.robot_model import default_robot_model
    from minihumanoid.controllers.whole_body_ik import com_height_range_m
    from minihumanoid.runtime.lockstep import run_scenario
    from minihumanoid.runtime.run_report import run_report
    from minihumanoid.runtime.telemetry.recording import read_recording

    warnings.simplefilter("ignore")
    with native.silenced(2):  # PyBullet's banner, printed on stderr as it is imported (once a worker)
        import pybullet  # noqa: F401
    scenario = scenario_at(base, point)
    robot = default_robot_model()
    directory = recordings or tempfile.mkdtemp(prefix="minihumanoid-study-")
    out = Path(directory) / f"{point.file_stem}.mcap"
    overrides = (("vlf_z_above_scale", point.vlf_z_above),) if point.vlf_z_above != 1.0 else ()
    started = time.monotonic()
    try:
        summary = run_scenario(  # in this worker: the pool's other workers have the other cores
            scenario,
            out,
            robot=robot,
            scene_rate_hz=0.0,
            controller_overrides=overrides,
            recording_process=False,
        )
        report = run_report(read_recording(out))
    finally:
        if recordings is None:  # the run's file goes, whatever became of the run
            out.unlink(missing_ok=True)
            os.rmdir(directory)
    row = asdict(point) | figures(report, scenario.duration_s, com_height_range_m(robot)[1])
    row["wall_s"] = time.monotonic() - started
    row["fault"] = row["fault"] or (summary.fault.message if summary.fault else "")
    return row


def failed_row(point: StudyPoint, why: str) -> dict:
    """The row of a point whose run did not finish: no figures, the reason as its fault."""
    return (
        asdict(point)
        | {column: None for column in COLUMNS if column not in AXES}
        | {
            "survived": False,
            "walked_s": 0.0,
            "fault": why,
        }
    )


def run_study(
    base: Scenario,
    points: Sequence[StudyPoint],
    jobs: int,
    recordings: str | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
) -> Iterator[dict]:
    """The rows of every point, as their runs finish (``jobs`` processes in parallel)."""
    context = multiprocessing.get_context("spawn")  # PyBullet and BLAS start clean in each
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        of: dict[Future, StudyPoint] = {pool.submit(run_point, base, p, recordings): p for p in points}
        pending = set(of)
        done_count = 0
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    try:
                        row = future.result()
                    except Exception as exc:  # one run's failure is that row's, not the study's
                        row = failed_row(of[future], f"the run failed: {type(exc).__name__}: {exc}")
                    done_count += 1
                    if progress:
                        progress(done_count, len(points), row)
                    yield row
        except BaseException:
            for future in pending:
                future.cancel()
            raise


COLUMNS = (
    *AXES,
    "survived",
    "walked_s",
    "d_z_limit_m",
    "model_speed_fraction",
    "estimate_speed_fraction",
    "true_speed_fraction",
    "stance_slip_mean_mm",
    "stance_knee_median_rad",
    "true_com_z_mean_m",
    "reach_m",
    "true_com_z_below_reach_m",
    "model_above_robot_m",
    "cop_near_edge_fraction",
    "wall_s",
    "fault",
)


def write_table(rows: Sequence[dict], out_dir: Path, meta: dict) -> tuple[Path, Path]:
    """``study.csv`` (one row a point, in grid order) and ``study.json`` (the rows and how
    they were made)."""
    ordered = sorted(rows, key=lambda r: tuple(r[a] for a in AXES))
    csv_path, json_path = out_dir / "study.csv", out_dir / "study.json"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(ordered)
    json_path.write_text(json.dumps(meta | {"rows": ordered}, indent=1) + "\n")
    return csv_path, json_path
