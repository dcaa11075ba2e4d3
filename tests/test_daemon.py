"""The daemon end to end, across processes: ``hil`` (PyBullet robot on CAN), ``run`` (the
daemon), ``record`` and ``cmd``, on python-can udp_multicast inside a private network
namespace that only has loopback (skipped, with the reason, where one cannot be made)."""

from __future__ import annotations

import bisect
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader

from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.runtime.cmd_demo import playing_scenario
from minihumanoid.runtime.netns import in_loopback_namespace, namespace_available
from minihumanoid.runtime.telemetry.recording import read_recording
from tests.helpers import read_scene, run_cli, world_poses

ROOT = Path(__file__).resolve().parents[1]
DRIVER = Path(__file__).with_name("hil_driver.py")
NAMESPACE_PROBLEM = namespace_available()
pytestmark = pytest.mark.skipif(
    NAMESPACE_PROBLEM is not None,
    reason=f"no private network namespace for udp_multicast: {NAMESPACE_PROBLEM}",
)
ENDPOINT = "tcp/127.0.0.1:7447"
# the end of a plan: the simulated robot and the recorder stopped as a user would
STOP_HIL_AND_RECORDER = [
    ["signal", "hil", "SIGTERM"],
    ["signal", "rec", "SIGTERM"],
    ["wait", "hil", 10.0],
    ["wait", "rec", 10.0],
]
WALK = """
name = "hil-walk"
duration_s = {duration}
[[timeline]]
t = 0.0
d_z = 0.26
mode = "stand"
[[timeline]]
t = 1.0
vx = 0.1
[[timeline]]
t = {stop}
vx = 0.0
mode = "stand"
"""


# a Zenoh subscriber that only counts: the one the test freezes with SIGSTOP
SUBSCRIBER = """
import sys, time
from minihumanoid.runtime.zenoh_link import open_session
session = open_session((), [sys.argv[1]])
count = [0]
subscriber = session.declare_subscriber(sys.argv[2], lambda sample: count.__setitem__(0, count[0] + 1))
time.sleep(float(sys.argv[3]))
print(count[0])
"""


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "minihumanoid.runtime.cli", *args]


def hil_config(tmp_path: Path, walk_s: float | None = None) -> str:
    """configs/hil-udp.toml; with ``walk_s`` the daemon plays a forward walk of that length."""
    base, path = ROOT / "configs" / "hil-udp.toml", tmp_path / "hil.toml"
    if walk_s is None:
        path.write_text(base.read_text())
        return str(path)
    scenario = tmp_path / "walk.toml"
    scenario.write_text(WALK.format(duration=walk_s, stop=walk_s - 2.0))
    return str(playing_scenario(base, scenario, path))


def run_plan(plan: list, timeout_s: float) -> dict:
    done = subprocess.run(
        in_loopback_namespace([sys.executable, str(DRIVER), json.dumps(plan)]),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def why(process: dict, hil: dict | None = None) -> str:
    """The lines of a process's log that say what went wrong (and the simulated robot's own
    account of itself: its CPU share, its stalls, whether it was throttled)."""
    lines = process["stderr"].splitlines()
    said = [
        line for line in lines if "fault" in line or "ERROR" in line or "Error" in line or "stall" in line
    ]
    if hil is not None:
        said += [
            line
            for line in (hil["stdout"] + hil["stderr"]).splitlines()
            if "hil:" in line or "stopped" in line
        ]
    return "\n".join(said[-14:])


def only_file(directory: Path) -> Path:
    files = sorted(directory.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def events(rec, kind: str) -> list[str]:
    return [e.message for e in rec.messages.get("events", []) if e.kind == kind]


def test_hil_walk_recorded_reconciled_and_a_frozen_subscriber_does_not_delay_the_loop(tmp_path) -> None:
    config = hil_config(tmp_path, walk_s=20.0)
    rec_dir = tmp_path / "rec"
    result = run_plan(
        [
            ["start", "hil", cli("hil", "--config", config)],
            ["start", "rec", cli("record", "--config", config, "--out", str(rec_dir))],
            [
                "start",
                "frozen",
                [sys.executable, "-c", SUBSCRIBER, ENDPOINT, "minihumanoid/*/telemetry/com", "45"],
            ],
            ["sleep", 1.0],
            ["start", "run", cli("run", "--json", "--config", config)],
            ["sleep", 8.0],
            ["signal", "frozen", "SIGSTOP"],
            ["mark", "frozen"],
            ["sleep", 15.0],
            ["signal", "frozen", "SIGCONT"],
            ["mark", "thawed"],
            ["wait", "run", 40.0],
            ["signal", "frozen", "SIGKILL"],
            *STOP_HIL_AND_RECORDER,
        ],
        timeout_s=120,
    )
    run, hil = result["processes"]["run"], result["processes"]["hil"]
    assert run["rc"] == 0, why(run, hil)
    summary = json.loads(run["stdout"].strip().splitlines()[-1])
    assert summary["reason"] == "scenario finished"
    assert "no fall" in hil["stdout"], hil["stdout"] + hil["stderr"][-2000:]
    assert "18 servos disabled" in hil["stdout"]
    recorder = result["processes"]["rec"]
    assert recorder["rc"] == 0, recorder["stderr"][-2000:]

    rec = read_recording(only_file(rec_dir))
    x = rec.column("com", "actual")[:, 0]
    assert x[-1] - x[0] > 1.0, x[-1] - x[0]  # 0.1 m/s for 17 s (the estimate; slip unobserved)
    cycles = summary["cycles"]
    timing_t = rec.log_times_ns["timing"]
    overruns = rec.messages["timing"][-1].overruns
    print(
        f"\nHIL walk: {cycles} cycles, {overruns} overruns ({overruns / cycles:.2%}), "
        f"timing {summary['timing']}"
    )
    # overruns are reported, not asserted (a timing figure of a shared machine): without
    # competition they stay below 1 %, under load they reach 30 %; docs/daemon-measurements.md has the figures
    # every published cycle recorded or counted as lost in transport; none lost at the queue
    with only_file(rec_dir).open("rb") as f:
        meta = {record.name: record.metadata for record in make_reader(f).iter_metadata()}
    tally = json.loads(meta["reconciliation"]["topics"])
    assert tally["timing"]["recorded"] + tally["timing"]["gaps"] == cycles
    assert meta["reconciliation"]["daemon_dropped"] == "0"
    assert meta["config"]["toml"].startswith("# Hardware in the loop on python-can udp_multicast")

    # the frozen subscriber did not stall the loop (with congestion control BLOCK the publisher
    # thread would block on its put, the queue fill and drop, and the loop stall in seconds)
    frozen, thawed = result["marks"]["frozen"], result["marks"]["thawed"]
    window = np.array([t for t in timing_t if frozen <= t <= thawed])
    assert len(window) > 0.5 * (thawed - frozen) * 1e-9 * 250.0, len(window)
    assert np.diff(window).max() < 100e6, np.diff(window).max()  # never 0.1 s without a cycle
    assert rec.messages["publisher"][-1].dropped == 0
    # the servos' own reports, 10 a second: every one enabled while it walked, at the
    # emulated MOSFET temperature; disabled at the end
    servos = rec.messages["servos"]
    assert abs(len(servos) - cycles / 25) <= 2, (len(servos), cycles)
    walking = servos[len(servos) // 2]
    assert len(walking.name) == 18 and set(walking.name) == set(rec.messages["joints"][0].name)
    assert walking.state == ["enabled"] * 18 and min(walking.t_mos_c) > 0
    # the 3D scene, derived in the recorder process: log times on the wall clock, each link
    # where Pinocchio's kinematics puts the joints the daemon published, every event logged
    scene = read_scene(only_file(rec_dir))
    robot = default_robot_model()
    assert scene["robot_description"] == [robot.urdf_text]
    assert abs(scene["tf"][0][0] * 1e-9 - time.time()) < 300  # the wall clock, not 1970
    per_scene = 250 / 10  # the recorder's scene: 10 Hz of the 250 Hz loop
    assert abs(len(scene["tf"]) - cycles / per_scene) <= 0.05 * cycles / per_scene, (len(scene["tf"]), cycles)
    joints_t = rec.log_times_ns["joints"]
    data = robot.pin_model.createData()
    for log_ns, message in scene["tf"][::5]:
        drawn_from = bisect.bisect_right(joints_t, log_ns) - 1  # the cycle's joints, published before
        joints = rec.messages["joints"][drawn_from]
        pin.framesForwardKinematics(robot.pin_model, data, np.concatenate([joints.base, joints.q]))
        poses = world_poses(message.transforms)
        for name in ("left_sole", "right_sole", "head"):
            expected = data.oMf[robot.pin_model.getFrameId(name)]
            assert np.abs((poses[name].inverse() * expected).homogeneous - np.eye(4)).max() < 1e-9, name
    assert [m.message for _, m in scene["log"]] == [e.message for e in rec.messages["events"]]
    # the daemon's recording reads as a run: `report` names what the daemon played
    done = subprocess.run(cli("report", str(only_file(rec_dir))), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("daemon (walk): "), done.stdout


def test_sigterm_damps_then_disables_bad_commands_rejected_killed_recorder_salvaged(
    tmp_path,
) -> None:
    config = hil_config(tmp_path)
    killed_dir, rec_dir = tmp_path / "killed", tmp_path / "rec"
    key = "minihumanoid/minihumanoid/cmd/"
    result = run_plan(
        [
            ["start", "hil", cli("hil", "--config", config)],
            ["start", "killed", cli("record", "--config", config, "--out", str(killed_dir))],
            ["start", "rec", cli("record", "--config", config, "--out", str(rec_dir))],
            ["sleep", 1.0],
            ["start", "run", cli("run", "--config", config)],
            ["sleep", 7.0],
            ["put", key + "velocity", '{"vx": NaN}', ENDPOINT],
            ["put", key + "velocity", '{"vx": 0.9}', ENDPOINT],
            ["put", key + "height", '{"d_z": "high"}', ENDPOINT],
            ["put", key + "mode", '{"mode": "run"}', ENDPOINT],
            # (a generous --timeout: cmd runs at nice 0 beside two SCHED_FIFO processes and two
            # recorders at nice -5 on two CPUs, so it may wait long for a CPU)
            ["start", "cmd", cli("cmd", "--timeout", "15", "height", "0.27")],
            ["wait", "cmd", 20.0],
            ["start", "cmd_bad", cli("cmd", "--timeout", "15", "height", "0.9")],
            ["wait", "cmd_bad", 20.0],
            ["alive", "minihumanoid/minihumanoid/alive", ENDPOINT, "alive while running"],
            ["sleep", 1.5],
            ["signal", "killed", "SIGKILL"],
            ["mark", "killed"],
            ["wait", "killed", 5.0],
            ["sleep", 1.0],
            ["signal", "run", "SIGTERM"],
            ["wait", "run", 15.0],
            ["alive", "minihumanoid/minihumanoid/alive", ENDPOINT, "alive after exit"],
            ["sleep", 0.5],
            *STOP_HIL_AND_RECORDER,
        ],
        timeout_s=90,
    )
    run, hil = result["processes"]["run"], result["processes"]["hil"]
    assert run["rc"] == 0, why(run, hil)
    assert "18 servos disabled" in hil["stdout"] and "no fall" in hil["stdout"], hil["stdout"]

    # cmd tells the truth: 0 and "accepted" for the good one, 1 and the daemon's reason for the bad
    good, bad = result["processes"]["cmd"], result["processes"]["cmd_bad"]
    assert good["rc"] == 0 and good["stdout"].strip().endswith(": accepted"), good
    assert bad["rc"] == 1, bad
    assert bad["stderr"].strip() == (
        "minihumanoid cmd: error: rejected by the daemon: d_z: 0.9 m is outside [0.15, 0.4] "
        "(payload '{\"d_z\": 0.9}'); nothing changed"
    ), bad["stderr"]
    recorder = result["processes"]["rec"]
    assert recorder["rc"] == 0, recorder["stderr"][-2000:]
    rec = read_recording(only_file(rec_dir))
    rejected = events(rec, "command_rejected")
    for reason in (
        "vx: must be finite",
        "vx: 0.9 m/s is outside [-0.3, 0.3]",
        "d_z: expected a number, got 'high'",
        "mode: 'run' is not one of walk, stand, stop",
    ):
        assert any(reason in m for m in rejected), (reason, rejected)
    assert any("d_z 0.270 m" in m for m in events(rec, "command")), events(rec, "command")
    replies = rec.messages["command_reply"]
    assert [(r.key, r.accepted) for r in replies] == [("height", True), ("height", False)]
    assert rec.messages["command"][-1].d_z == pytest.approx(0.27)  # the good one took effect
    lifecycle = events(rec, "lifecycle")
    stop = [i for i, m in enumerate(lifecycle) if m.startswith("stopping (SIGTERM)")]
    disabled = [i for i, m in enumerate(lifecycle) if m.startswith("SIGTERM: gains ramped out to damping")]
    assert stop and disabled and stop[0] < disabled[0], lifecycle
    assert "(18 of 18 confirm disabled)" in lifecycle[disabled[0]]
    # the liveliness token: there while the daemon runs, gone when it has exited
    assert result["marks"]["alive while running"] == 1 and result["marks"]["alive after exit"] == 0

    # the recorder killed with SIGKILL: salvaged, readable by an indexed reader, up to 1 s lost
    broken = only_file(killed_dir)
    original = broken.read_bytes()
    done = subprocess.run(cli("record", "--salvage", str(broken)), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert broken.read_bytes() == original  # kept as it was; the salvage is a new file beside it
    recovered = broken.with_name(broken.name.removesuffix(".mcap") + ".recovered.mcap")
    with recovered.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # indexed
        last_ns = max(message.log_time for _, _, message in reader.iter_messages())
    lost_s = (result["marks"]["killed"] - last_ns) * 1e-9
    print(f"\nrecorder SIGKILL: the salvaged file ends {lost_s:.2f} s before the kill")
    assert lost_s < 1.0 + 0.3  # the flush interval, and the kill's own latency


def test_sigkill_of_the_daemon_leaves_the_servos_to_their_watchdog(tmp_path) -> None:
    config = hil_config(tmp_path)
    result = run_plan(
        [
            ["start", "hil", cli("hil", "--config", config)],
            ["sleep", 1.0],
            ["start", "run", cli("run", "--config", config)],
            ["sleep", 7.0],
            ["signal", "run", "SIGKILL"],
            ["wait", "run", 5.0],
            ["sleep", 1.0],
            ["signal", "hil", "SIGTERM"],
            ["wait", "hil", 10.0],
        ],
        timeout_s=60,
    )
    hil = result["processes"]["hil"]["stdout"]
    match = re.search(r"watchdog: every servo at zero gains (\d+) ms after the last command", hil)
    assert match, hil
    assert 100 <= int(match.group(1)) <= 110  # the emulated servos' 100 ms timeout


def test_a_servo_that_stops_replying_mid_walk_is_a_fault_then_damping_and_disable(tmp_path) -> None:
    config = hil_config(tmp_path, walk_s=10.0)
    rec_dir = tmp_path / "rec"
    result = run_plan(
        [
            ["start", "hil", cli("hil", "--config", config, "--inject", "servo_silent:left_knee@3")],
            ["start", "rec", cli("record", "--config", config, "--out", str(rec_dir))],
            ["sleep", 1.0],
            ["start", "run", cli("run", "--config", config)],
            ["wait", "run", 30.0],
            ["sleep", 0.5],
            *STOP_HIL_AND_RECORDER,
        ],
        timeout_s=60,
    )
    run = result["processes"]["run"]
    assert run["rc"] == 1, run["stderr"][-2000:]
    rec = read_recording(only_file(rec_dir))
    (fault,) = events(rec, "fault")
    assert [e.code for e in rec.messages["events"] if e.kind == "fault"] == ["servo_silent"]
    silent = re.fullmatch(
        r"servo left_knee \(bus left_leg, id 4\) silent: no reply to (\d+) commands over (\d+) ms", fault
    )
    assert silent, fault
    # the configured rule (10 commands over 40 ms), met within a few periods of it
    commands, waited_ms = int(silent.group(1)), int(silent.group(2))
    assert 10 <= commands <= 13 and 40 <= waited_ms <= 52, fault
    assert events(rec, "stall") == []  # one servo silent is that servo's fault, not a stall
    final = events(rec, "lifecycle")[-1]
    assert final.startswith(f"fault: {fault}: gains ramped out"), final
    assert final.endswith("(17 of 18 confirm disabled)"), final
    assert "17 servos disabled" in result["processes"]["hil"]["stdout"]


def test_udp_multicast_is_refused_outside_a_loopback_only_namespace() -> None:
    """Validated here, in the test's own network namespace (nothing is opened or sent): the
    udp_multicast layout would reach every network of the host, so it is refused."""
    from minihumanoid.runtime.config import ConfigError, load_config, loopback_only_namespace

    if loopback_only_namespace():
        pytest.skip("this process already runs in a loopback-only namespace")
    with pytest.raises(ConfigError, match=r"^buses.left_leg.interface: udp_multicast sends"):
        load_config(ROOT / "configs" / "hil-udp.toml")


def test_udp_multicast_layout_checked_inside_the_private_namespace(tmp_path) -> None:
    """Inside the namespace the shipped layout validates; buses sharing a port do not."""
    ok = subprocess.run(
        in_loopback_namespace(cli("check-config", str(ROOT / "configs" / "hil-udp.toml"))),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    shared = tmp_path / "shared-port.toml"
    shared.write_text(
        re.sub(r"^port = 4311[45]$", "port = 43113", Path(hil_config(tmp_path)).read_text(), flags=re.M)
    )
    bad = subprocess.run(
        in_loopback_namespace(cli("check-config", str(shared))), capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 2
    assert "buses.right_leg.port: 43113 is also the port of bus left_leg" in bad.stderr, bad.stderr


def test_the_demo_walks_records_and_plots(tmp_path) -> None:
    """``minihumanoid demo`` as a new user runs it (shorter): hil, record and run as three
    processes in a private network namespace, the walk recorded, the figures drawn."""
    out = tmp_path / "demo"
    proc = run_cli("demo", "--duration", "5", "--out", str(out), timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    run_line = next(line for line in proc.stdout.splitlines() if line.startswith("run: "))
    assert run_line.startswith("run: scenario finished:"), proc.stdout  # no fault on the way
    assert "no fall" in proc.stdout and "ended on a fault" not in proc.stdout, proc.stdout
    recording = only_file(out / "recordings")
    rec = read_recording(recording)
    assert rec.column("com", "t")[-1] - rec.column("com", "t")[0] > 5.0  # the walk, recorded
    figures = sorted(out.glob("*.png"))
    assert figures and all(
        f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 10_000 for f in figures
    )
