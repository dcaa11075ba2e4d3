"""``minihumanoid demo``: the product as a robot runs it, without a robot — ``hil`` (the
PyBullet robot on CAN), ``record`` and ``run`` (the daemon) as three processes on the same
CAN channels, walking the paper's forward scenario at the height limit (fig8's timeline:
0.1 m/s, d_z 0.26 -> 0.30 m at 2 s -> 0.26 m at 13 s), stopped gracefully, then the
recording and its figures (what ``make demo`` runs). A walk that ends on a fault (a fall)
still exits 0: the processes did their job — fault detected, robot damped and disabled,
all recorded — and the demo says so.

The channels are virtual SocketCAN when vcan0-vcan2 exist (configs/hil-vcan.toml);
otherwise python-can ``udp_multicast`` inside a private network namespace that has only
loopback (configs/hil-udp.toml; the demo re-runs itself inside one). It says which.
"""

from __future__ import annotations

import argparse
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from minihumanoid.runtime.cli import output_directory_problem, positive_float_up_to

CONFIGS = Path(__file__).resolve().parents[2] / "configs"  # the package's, beside runtime/
# fig8's command timeline: (t, vx, d_z); the walk then stands 1.5 s before it ends
FIG8_TIMELINE = ((0.0, 0.1, 0.26), (2.0, 0.1, 0.30), (13.0, 0.1, 0.26))


def demo_scenario(duration_s: float) -> str:
    """The demo's scenario file: fig8's command timeline cut to ``duration_s``, standing for
    its last 1.5 s (a walk shorter than that only stands)."""
    stand_s = max(duration_s - 1.5, 0.0)
    lines = [f"# written by minihumanoid demo: fig8's command timeline, {duration_s:g} s"]
    lines += ['name = "demo"', f"duration_s = {duration_s}"]
    for t, vx, d_z in FIG8_TIMELINE:
        if t < stand_s:
            lines += ["[[timeline]]", f"t = {t}", f"vx = {vx}", f"d_z = {d_z}"]
    lines += ["[[timeline]]", f"t = {stand_s}", "vx = 0.0", 'mode = "stand"']
    return "\n".join(lines) + "\n"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="hil + record + run as three processes: a walk at the height limit, recorded"
    )
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output directory (default out/demo)")
    p.add_argument(
        "--duration",
        type=positive_float_up_to(3600.0),
        default=16.0,
        metavar="S",
        help="walk length (default 16, at most an hour)",
    )
    p.add_argument("--inside-namespace", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(handler=run)


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "minihumanoid.runtime.cli", *args]


def playing_scenario(base: Path, scenario: Path, path: Path) -> Path:
    """Write to ``path`` the configuration ``base`` with ``scenario`` as the command source."""
    text = base.read_text()
    text = re.sub(r'^source = "zenoh".*$', 'source = "scenario"', text, flags=re.M)
    text = re.sub(r'^scenario = "".*$', f'scenario = "{scenario.resolve()}"', text, flags=re.M)
    path.write_text(text)
    return path


def demo_config(out: Path, base: Path, duration_s: float) -> Path:
    """``base`` with the demo's scenario as the command source."""
    scenario = out / "demo-scenario.toml"
    scenario.write_text(demo_scenario(duration_s))
    return playing_scenario(base, scenario, out / "demo.toml")


def run(args: argparse.Namespace) -> int:
    from minihumanoid.runtime.netns import in_loopback_namespace, namespace_available, vcan_available

    out = Path(args.out)
    if problem := output_directory_problem(out):  # (made here: a file, a path under one, /proc)
        sys.stderr.write(f"minihumanoid demo: error: --out {out}: {problem}\n")
        return 2
    if args.inside_namespace:
        print("CAN: python-can udp_multicast inside a private network namespace (loopback only)", flush=True)
        return run_processes(out, CONFIGS / "hil-udp.toml", args.duration)
    vcan_problem = vcan_available()
    if vcan_problem is None:
        print("CAN: virtual SocketCAN vcan0-vcan2", flush=True)
        return run_processes(out, CONFIGS / "hil-vcan.toml", args.duration)
    ns_problem = namespace_available()
    if ns_problem is not None:
        sys.stderr.write(
            f"minihumanoid demo: error: no CAN channel for the processes: {vcan_problem}, and {ns_problem}\n"
        )
        return 1
    print(f"vcan: {vcan_problem}", flush=True)
    inner = cli("demo", "--inside-namespace", "--out", str(out.resolve()), "--duration", str(args.duration))
    return subprocess.call(in_loopback_namespace(inner))


def run_processes(out: Path, base_config: Path, duration_s: float) -> int:
    from minihumanoid.runtime.plots import write_figures

    config = demo_config(out, base_config, duration_s)
    recordings = out / "recordings"
    for old in recordings.glob("*.mcap"):
        old.unlink()
    logs = {name: (out / f"{name}.log").open("w") for name in ("hil", "record", "run")}
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["hil"] = subprocess.Popen(
            cli("hil", "--config", str(config)), stdout=logs["hil"], stderr=subprocess.STDOUT
        )
        procs["record"] = subprocess.Popen(
            cli("record", "--config", str(config), "--out", str(recordings)),
            stdout=logs["record"],
            stderr=subprocess.STDOUT,
        )
        time.sleep(1.0)  # the robot on its gantry, the recorder subscribed
        print(f"hil, record and run started; walking {duration_s:g} s (logs in {out}/*.log)", flush=True)
        procs["run"] = subprocess.Popen(
            cli("run", "--config", str(config)), stdout=subprocess.PIPE, stderr=logs["run"], text=True
        )
        run_out, _ = procs["run"].communicate(timeout=duration_s + 120)
        print(f"run: {run_out.strip()}", flush=True)
    except KeyboardInterrupt:
        procs["run"].send_signal(signal.SIGINT)  # the daemon stops gracefully
        procs["run"].wait(30)
    finally:
        for name in ("record", "hil"):
            if name in procs:
                procs[name].send_signal(signal.SIGTERM)
                try:
                    procs[name].wait(20)
                except subprocess.TimeoutExpired:
                    procs[name].kill()
        for log in logs.values():
            log.close()
    hil_status = (out / "hil.log").read_text().strip().splitlines()
    print(
        next((line for line in reversed(hil_status) if line.startswith("hil:")), "hil: no status"), flush=True
    )
    files = sorted(recordings.glob("*.mcap"))
    if not files:
        sys.stderr.write("minihumanoid demo: error: nothing was recorded (see record.log)\n")
        return 1
    try:
        figures = write_figures(files[-1], out)
    except ValueError as exc:  # the daemon never walked: say why, in one line
        last = (out / "run.log").read_text().strip().splitlines()[-1:] or ["(empty)"]
        sys.stderr.write(f"minihumanoid demo: error: {exc} (run.log ends: {last[0]})\n")
        return 1
    print(f"recording: {files[-1].resolve()}")
    print("figures:")
    for figure in figures:
        print(f"  {figure.resolve()}")
    print(
        f"open {files[-1].resolve()} in Foxglove (File > Open local file) to browse every topic, "
        "with the robot in 3D: import the layout docs/foxglove-layout.json"
    )
    if procs["run"].returncode != 0:
        # the daemon did its job (fault detected, damped, disabled, recorded): say what the
        # robot did rather than fail the demo
        print(
            "the walk ended on a fault (above): on this simulated robot the real-time walk at the "
            "height limit is not robust yet — see docs/daemon-measurements.md",
            flush=True,
        )
    return 0
