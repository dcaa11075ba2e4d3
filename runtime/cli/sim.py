"""``minihumanoid sim``: run a scenario in lockstep and record it to MCAP."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import stat
import sys
from pathlib import Path

from minihumanoid.controllers.params import COUPLING_MODES, PRESETS
from minihumanoid.runtime.cli import finite_float, parent_problem, positive_float, robot_name
from minihumanoid.runtime.controller_overrides import OverrideError, apply_overrides, parse_assignment
from minihumanoid.runtime.telemetry.types import DEFAULT_ROBOT_NAME, DEFAULT_SCENE_RATE_HZ
from minihumanoid.sim.faults import InjectedFault, parse_fault, targets_problem, times_problem
from minihumanoid.sim.scenarios import BUILTIN, DYNAMICS, ScenarioError, resolve_scenario

EXIT_FAULT = 3  # the run stopped early on a fault (e.g. coupling none at the limit)


# what ends a run early (at a cycle's edge), with its exit code
STOP_SIGNALS = {signal.SIGTERM: ("terminated", 143), signal.SIGINT: ("interrupted", 130)}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="run a scenario (built-in or TOML) and record it to MCAP")
    p.add_argument("scenario", nargs="?", help="a built-in name (see --list) or a scenario .toml file")
    p.add_argument("--list", action="store_true", help="list the built-in scenarios")
    p.add_argument("--dynamics", choices=DYNAMICS, default=None, help="simulation (default: the scenario's)")
    p.add_argument("--coupling", choices=COUPLING_MODES, default=None, help="model-robot coupling")
    p.add_argument("--K", nargs=3, type=finite_float, metavar=("KX", "KY", "KZ"), help="VLF stiffness (s^-2)")
    p.add_argument("--C", nargs=3, type=finite_float, metavar=("CX", "CY", "CZ"), help="VLF damping (s^-1)")
    p.add_argument(
        "--friction", type=positive_float, metavar="MU", help="whole body: the soles' friction coefficient"
    )
    p.add_argument("--rate", type=positive_float, metavar="HZ", help="control rate (default: the scenario's)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="simulated seconds")
    p.add_argument("--robot", type=robot_name, default=DEFAULT_ROBOT_NAME, help="robot name in topics")
    p.add_argument("--out", metavar="RUN.mcap", help="recording to write")
    add_inject_argument(p, "pybullet only: inject a fault S seconds into the walk")
    p.add_argument(
        "--compute-delay-ms",
        type=finite_float,
        default=0.0,
        metavar="MS",
        help="pybullet only: the robot moves on MS between the controller's read and write, as "
        "while a real-time loop computes (default 0: the plant waits)",
    )
    p.add_argument(
        "--compensation-ms",
        type=finite_float,
        default=None,
        metavar="MS",
        help="how far ahead the model predicts the robot's COM (default: the compute delay)",
    )
    p.add_argument(
        "--can-log",
        metavar="FILE.log",
        help="pybullet only: every CAN frame to this log (candump -l format for .log; also .asc, "
        ".blf, .csv, .trc), on the simulation's clock, for canplayer or python -m can.player",
    )
    p.add_argument(
        "--scene-rate",
        type=scene_rate,
        default=DEFAULT_SCENE_RATE_HZ,
        metavar="HZ",
        help=f"the recording's 3D scene for Foxglove (default {DEFAULT_SCENE_RATE_HZ:g} Hz; 0: none)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        type=assignment,
        metavar="KEY=VALUE",
        help="a key of the controller's parameter tree for this run, e.g. pole_factors=[0.3,0.3], "
        "gait.double_support_s=0.3, ankle_damping=on (controllers/params.py); repeatable",
    )
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default=None,
        help="the controller's values under the scenario's and --set's: paper (the paper's simplified "
        "dynamics) or whole_body (default: the dynamics' own, paper kinematic and whole_body pybullet)",
    )
    p.set_defaults(handler=run)


def scene_rate(text: str) -> float:
    """argparse type: a scene rate in [0, 1000] Hz."""
    value = finite_float(text)
    if not 0.0 <= value <= 1000.0:
        raise argparse.ArgumentTypeError(f"must be within [0, 1000] Hz, got {text!r}")
    return value


def assignment(text: str) -> tuple[str, object]:
    try:
        return parse_assignment(text)
    except OverrideError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_inject_argument(p: argparse.ArgumentParser, when: str) -> None:
    """``--inject KIND[:TARGET]@S`` (repeatable), as ``sim`` and ``hil`` take it."""
    p.add_argument(
        "--inject",
        action="append",
        default=[],
        type=fault_spec,
        metavar="KIND[:TARGET]@S",
        help=f"{when} (servo_silent:JOINT, servo_error:JOINT, bus_flood:BUS, imu_silent); repeatable",
    )


def fault_spec(text: str) -> InjectedFault:
    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def print_list() -> None:
    width = max(len(n) for n in BUILTIN)
    for name, scenario in BUILTIN.items():
        print(
            f"{name:<{width}}  {scenario.duration_s:>5.1f} s  {scenario.coupling:<5}  {scenario.description}"
        )


def run(args: argparse.Namespace) -> int:
    if args.list:
        print_list()
        return 0
    prog = "minihumanoid sim"
    if not args.scenario:
        sys.stderr.write(f"{prog}: error: give a SCENARIO (or --list)\n")
        return 2
    if not args.out:
        sys.stderr.write(f"{prog}: error: the argument --out RUN.mcap is required\n")
        return 2
    try:
        scenario = resolve_scenario(args.scenario)
        preset = None if args.preset is None else {**scenario.controller, "preset": args.preset}
        scenario = scenario.with_overrides(
            dynamics=args.dynamics,
            coupling=args.coupling,
            K=args.K,
            C=args.C,
            rate_hz=args.rate,
            duration_s=args.duration,
            friction=args.friction,
            controller=preset,
        )
    except ScenarioError as exc:
        sys.stderr.write(f"{prog}: error: {exc}\n")
        return 2
    from minihumanoid.runtime.lockstep import controller_config
    from minihumanoid.schema import SchemaError, shown_path

    # the controller resolved as the run resolves it, before anything runs: the scenario's
    # [controller] table (with its cross-checks), then the --set options over it
    try:
        controller = controller_config(scenario)
    except SchemaError as exc:
        sys.stderr.write(f"{prog}: error: {shown_path(scenario.source)}: controller: {exc}\n")
        return 2
    try:
        apply_overrides(controller, args.set)
    except OverrideError as exc:
        sys.stderr.write(f"{prog}: error: --set {exc}\n")
        return 2
    if args.inject and scenario.dynamics != "pybullet":
        sys.stderr.write(f"{prog}: error: --inject needs --dynamics pybullet (faults live in CAN robot)\n")
        return 2
    period_ms = 1e3 / scenario.rate_hz
    if args.can_log is not None:
        from minihumanoid.sim.can_tap import CAN_LOG_SUFFIXES

        if scenario.dynamics != "pybullet":
            sys.stderr.write(
                f"{prog}: error: --can-log needs --dynamics pybullet (the kinematic run has no CAN)\n"
            )
            return 2
        if Path(args.can_log).suffix.lower() not in CAN_LOG_SUFFIXES:
            sys.stderr.write(
                f"{prog}: error: --can-log {args.can_log}: a CAN log is {', '.join(CAN_LOG_SUFFIXES)}\n"
            )
            return 2
    if args.compute_delay_ms and scenario.dynamics != "pybullet":
        sys.stderr.write(f"{prog}: error: --compute-delay-ms needs --dynamics pybullet\n")
        return 2
    if args.compensation_ms is not None and not 0.0 <= args.compensation_ms <= 50.0:
        sys.stderr.write(
            f"{prog}: error: --compensation-ms: must be within [0, 50], got {args.compensation_ms:g}\n"
        )
        return 2
    if not 0.0 <= args.compute_delay_ms < period_ms:
        sys.stderr.write(
            f"{prog}: error: --compute-delay-ms: must be within [0, {period_ms:g}) (the period), "
            f"got {args.compute_delay_ms:g}\n"
        )
        return 2
    from minihumanoid.controllers.robot_model import default_robot_model
    from minihumanoid.drivers.bus_load import BusBudgetError
    from minihumanoid.runtime.lockstep import check_scenario_buses, run_scenario, terminal_progress

    robot = default_robot_model()
    try:  # before the output file is made
        check_scenario_buses(scenario, robot)
    except BusBudgetError as exc:
        sys.stderr.write(f"{prog}: error: --rate {scenario.rate_hz:g}: {exc}\n")
        return 2
    if args.inject:  # each fault's joint or bus is the robot's, before anything runs
        from minihumanoid.drivers.actuators import load_actuator_table

        if problem := targets_problem(args.inject, robot.joint_names, load_actuator_table(None).bus_names):
            sys.stderr.write(f"{prog}: error: --inject: {problem}\n")
            return 2
    if problem := times_problem(args.inject, scenario.duration_s):
        sys.stderr.write(f"{prog}: error: --inject: {problem}\n")
        return 2
    out = Path(args.out)
    # an output that is an input, or both outputs one file: refused before either is opened
    # (a symlink or a hard link is the same file: the scenario would be overwritten, the
    # recording and the CAN log interleaved in one file)
    outputs = [("--out", out)] + ([] if args.can_log is None else [("--can-log", Path(args.can_log))])
    if scenario.source != "built-in":
        for option, path in outputs:
            if same_file(path, Path(scenario.source)):
                sys.stderr.write(f"{prog}: error: {option} {path}: is the scenario file itself\n")
                return 2
    if args.can_log is not None and same_file(out, Path(args.can_log)):
        sys.stderr.write(f"{prog}: error: --can-log {args.can_log}: is the --out file itself\n")
        return 2
    can_log_existed = args.can_log is not None and os.path.lexists(args.can_log)
    if args.can_log is not None and (problem := writable_output(Path(args.can_log))):
        sys.stderr.write(f"{prog}: error: --can-log {args.can_log}: {problem}\n")
        return 2
    problem = writable_output(out)
    if problem:
        if args.can_log is not None and not can_log_existed:  # (made by its check above)
            with contextlib.suppress(OSError):
                os.unlink(args.can_log)
        sys.stderr.write(f"{prog}: error: --out {args.out}: {problem}\n")
        return 2
    # SIGTERM and Ctrl-C end the run at the next cycle's edge: raised inside a write, they
    # could leave a chunk half written in the middle of the file
    signals: list[int] = []
    previous = {n: signal.signal(n, lambda signum, frame: signals.append(signum)) for n in STOP_SIGNALS}
    try:
        summary = run_scenario(
            scenario,
            out,
            robot_name=args.robot,
            progress=terminal_progress(scenario.name),
            faults=tuple(args.inject),
            compute_delay_s=args.compute_delay_ms * 1e-3,
            latency_compensation_s=None if args.compensation_ms is None else args.compensation_ms * 1e-3,
            controller_overrides=tuple(args.set),
            should_stop=lambda: bool(signals),
            scene_rate_hz=args.scene_rate,
            can_log=args.can_log,
        )
    except OSError as exc:  # e.g. the disk filled up while recording
        sys.stderr.write(f"{prog}: error: --out {args.out}: {exc.strerror or exc}\n")
        return 2
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
    print_summary(summary)
    if signals:
        word, code = STOP_SIGNALS[signals[0]]
        sys.stderr.write(f"{prog}: {word} at {summary.sim_s:.2f} s; the recording is finished\n")
        return code
    return EXIT_FAULT if summary.fault else 0


def same_file(a: Path, b: Path) -> bool:
    """Whether paths ``a`` and ``b`` are one file: ``os.path.samefile`` when both exist (a
    symlink or a hard link to it too), else the same resolved path. A character device
    (/dev/null) is never "the same file": writing it twice harms nothing."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b) and not stat.S_ISCHR(a.stat().st_mode)
        return a.resolve() == b.resolve()
    except (OSError, RuntimeError):  # (a name too long, a symlink loop: writable_output says so)
        return False


def writable_output(path: Path) -> str | None:
    """Why ``path`` cannot be written as a recording, or None. Checked by creating it (and
    its folders) before anything runs, so a bad path costs nothing."""
    try:
        if path.is_dir():
            return "is a directory"
        if path.is_fifo():  # its open would wait for a reader (a device, e.g. /dev/null, is fine)
            return "is a FIFO, not a file a recording can be written to"
        if problem := parent_problem(path):
            return problem
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("ab"):
            pass
    except OSError as exc:  # (ENAMETOOLONG from the first look already)
        return exc.strerror or str(exc)
    return None


def print_summary(summary) -> None:  # noqa: ANN001 (a lockstep.RunSummary)
    print(
        f"{summary.scenario}: {summary.sim_s:.2f} s simulated in {summary.wall_s:.2f} s "
        f"({summary.real_time_factor:.1f}x real time; setup {summary.setup_s:.2f} s before), "
        f"{summary.cycles} cycles, {summary.messages} messages"
    )
    if summary.fault:
        print(f"stopped early: {summary.fault}")
    print(f"recording: {summary.out}")
