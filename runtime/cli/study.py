"""``minihumanoid study SCENARIO --grid AXIS=V1,V2,... --out DIR``: a whole-body scenario
over a grid of VLF gains and sole friction, in parallel processes (runtime/study.py)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from minihumanoid.runtime.cli import positive_float, positive_int

PROG = "minihumanoid study"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "study",
        help="a whole-body scenario over a grid of VLF gains and friction: a table and heat maps",
        description=(
            "Run a whole-body scenario (dynamics pybullet) at every point of a grid, in parallel "
            "processes, and write DIR/study.csv, DIR/study.json and DIR/study-<figure>.png. "
            "Axes: K_xy, K_z (VLF stiffness), C_xy, C_z (damping; default: the paper's pairing "
            "C = 4 (K/10)^0.677), friction (the soles'), vlf_z_above (the vertical virtual "
            "force's factor while the model is above the robot, 0..1), push_x_ns, push_y_ns (an "
            "impulse on the pelvis 6 s into the walk, over 0.1 s), mass_scale, floor_slope_rad, "
            "floor_step_m (the plant unlike the controller's model)."
        ),
    )
    p.add_argument("scenario", help="a built-in whole-body scenario (fig8, fig10) or a .toml file")
    p.add_argument(
        "--grid", nargs="+", required=True, metavar="AXIS=V1,V2", help="e.g. K_xy=10,30 K_z=10,100"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the table and maps")
    p.add_argument(
        "--jobs", type=positive_int, default=os.cpu_count() or 1, help="runs in parallel (default: every CPU)"
    )
    p.add_argument("--duration", type=positive_float, metavar="S", help="simulated seconds of each run")
    p.add_argument("--keep-recordings", action="store_true", help="keep each run's MCAP in DIR/runs")
    p.set_defaults(handler=run)


def _fail(message: str) -> int:
    sys.stderr.write(f"{PROG}: error: {message}\n")
    return 2


def run(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.study import StudyError, grid_points, parse_grid
    from minihumanoid.sim.scenarios import ScenarioError, resolve_scenario

    try:
        base = resolve_scenario(args.scenario).with_overrides(duration_s=args.duration)
        grid = parse_grid(args.grid)
        if base.dynamics != "pybullet":
            return _fail(f'{args.scenario}: a study needs a whole-body scenario (dynamics = "pybullet")')
        points = grid_points(base, grid)
    except (ScenarioError, StudyError) as exc:
        return _fail(str(exc))
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return _fail(f"--out {args.out}: exists and is not a directory")
    recordings = out / "runs" if args.keep_recordings else None
    try:
        (recordings or out).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail(f"--out {args.out}: {exc.strerror or exc}")
    return _run(base, grid, points, args, out, recordings)


def _run(base, grid, points, args, out: Path, recordings: Path | None) -> int:  # noqa: ANN001
    from minihumanoid.runtime.study import run_study, write_table
    from minihumanoid.runtime.study_plots import heat_maps

    jobs = min(args.jobs, len(points))
    sys.stderr.write(
        f"{PROG}: {base.name}, {len(points)} runs of {base.duration_s:g} s in {jobs} processes\n"
    )
    started = time.monotonic()

    def progress(done: int, total: int, row: dict) -> None:
        elapsed = time.monotonic() - started
        left = elapsed / done * (total - done)
        bar = "#" * int(20 * done / total)
        outcome = "walked" if row["survived"] else f"fell at {row['walked_s']:.1f} s"
        speed = row["true_speed_fraction"]
        speed_text = f", {speed * 100:.0f} % of the command" if speed is not None else ""
        point = " ".join(f"{a}={row[a]:g}" for a in grid)
        sys.stderr.write(
            f"[{bar:<20}] {done}/{total}  {point}: {outcome}{speed_text}  "
            f"({elapsed:.0f} s, ~{left:.0f} s left)\n"
        )

    rows: list[dict] = []
    interrupted = False
    try:
        for row in run_study(base, points, jobs, str(recordings) if recordings else None, progress):
            rows.append(row)
    except KeyboardInterrupt:
        interrupted = True
    meta = {
        "scenario": base.to_dict(),
        "grid": {k: list(v) for k, v in grid.items()},
        "jobs": jobs,
        "wall_s": time.monotonic() - started,
        "complete": not interrupted,
    }
    if not rows:
        sys.stderr.write(f"{PROG}: interrupted before any run finished; nothing written\n")
        return 130
    csv_path, json_path = write_table(rows, out, meta)
    maps = heat_maps(rows, list(grid), out, f"{base.name} study")
    walked = sum(r["survived"] for r in rows)
    print(f"{len(rows)} of {len(points)} runs, {walked} walked to the end; {csv_path}, {json_path}")
    print(f"heat maps: {', '.join(str(p) for p in maps)}")
    if interrupted:
        sys.stderr.write(f"{PROG}: interrupted; the table holds the {len(rows)} runs that finished\n")
        return 130
    return 0
