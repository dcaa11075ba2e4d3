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
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader

from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.runtime.cli.demo import playing_scenario
from minihumanoid.runtime.netns import in_loopback_namespace, namespace_available
from minihumanoid.runtime.telemetry.recording import read_recording
from tests.helpers import read_scene, run_cli, world_poses

ROOT = Path(__file__).resolve().parents[1]
HIL_CONFIG = tomllib.loads((ROOT / "configs" / "hil-udp.toml").read_text())
RATE_HZ, SAFETY = HIL_CONFIG["loop"]["rate_hz"], HIL_CONFIG["safety"]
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
    ][-8:]
    if hil is not None:  # its summary, whatever else it said
        told = (hil["stdout"] + hil["stderr"]).splitlines()
        said += [line for line in told if "stopped" in line or "fell" in line or "watchdog:" in line][-8:]
        said += [line for line in told if line.startswith("hil:")]
    return "\n".join(said)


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
                # (alive until killed below, however long the daemon takes to start)
                [sys.executable, "-c", SUBSCRIBER, ENDPOINT, "minihumanoid/*/telemetry/com", "600"],
            ],
            ["sleep", 1.0],
            ["start", "run", cli("run", "--json", "--config", config)],
            # frozen once the daemon walks (it may take long to start on a slow machine)
            ["await", "minihumanoid/robot/telemetry/com", ENDPOINT, 60.0],
            ["sleep", 1.0],
            ["signal", "frozen", "SIGSTOP"],
            ["mark", "frozen"],
            ["sleep", 15.0],
            ["signal", "frozen", "SIGCONT"],
            ["mark", "thawed"],
            ["wait", "run", 40.0],
            ["signal", "frozen", "SIGKILL"],
            *STOP_HIL_AND_RECORDER,
        ],
        timeout_s=240,
    )
    run, hil = result["processes"]["run"], result["processes"]["hil"]
    assert run["rc"] == 0, why(run, hil)
    print("\n" + hil["stdout"].strip().splitlines()[-1])  # the simulator's account: its CPU, its skips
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
    tree = json.loads(meta["config"]["json"])  # the controller's parameter tree the daemon resolved
    assert tree["rate_hz"] == 125.0 and tree["gait"]["double_support_s"] == 0.3 and tree["C"] == [40.0] * 3

    # the frozen subscriber did not stall the loop (with congestion control BLOCK the publisher
    # thread would block on its put, the queue fill and drop, and the loop stall in seconds)
    # (the loop's own cycle numbers, not the count recorded: a recorder starved on a slow
    # machine loses messages in transport, counted as gaps above, and that is no stall)
    frozen, thawed = result["marks"]["frozen"], result["marks"]["thawed"]
    during = [
        (t, m.cycle) for t, m in zip(timing_t, rec.messages["timing"], strict=True) if frozen <= t <= thawed
    ]
    window_t, window_cycle = np.array([t for t, _ in during]), np.array([c for _, c in during])
    ran = window_cycle[-1] - window_cycle[0]
    assert ran > 0.5 * (thawed - frozen) * 1e-9 * RATE_HZ, ran
    next_cycle = np.diff(window_cycle) == 1
    gaps = np.diff(window_t)[next_cycle]
    assert next_cycle.sum() > 0.5 * len(during) and gaps.max() < 100e6, (
        gaps.max()
    )  # never 0.1 s between cycles
    assert rec.messages["publisher"][-1].dropped == 0
    # the servos' own reports, 10 a second: every one enabled while it walked, at the
    # emulated MOSFET temperature; disabled at the end
    # (published: recorded or lost in transport, which a starved recorder may)
    servos = rec.messages["servos"]
    published = tally["servos"]["recorded"] + tally["servos"]["gaps"]
    assert len(servos) == tally["servos"]["recorded"]
    assert abs(published - cycles / round(RATE_HZ / 10)) <= 2, (published, cycles)
    walking = servos[len(servos) // 2]
    assert len(walking.name) == 18 and set(walking.name) == set(rec.messages["joints"][0].name)
    assert walking.state == ["enabled"] * 18 and min(walking.t_mos_c) > 0
    # the 3D scene, derived in the recorder process: log times on the wall clock, each link
    # where Pinocchio's kinematics puts the joints the daemon published, every event logged
    scene = read_scene(only_file(rec_dir))
    robot = default_robot_model()
    assert scene["robot_description"] == [robot.urdf_text]
    assert abs(scene["tf"][0][0] * 1e-9 - time.time()) < 300  # the wall clock, not 1970
    per_scene = RATE_HZ / 10  # the recorder's scene: 10 Hz of the loop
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
    key = "minihumanoid/robot/cmd/"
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
            ["wait", "cmd", 60.0],
            ["start", "cmd_bad", cli("cmd", "--timeout", "15", "height", "0.9")],
            ["wait", "cmd_bad", 60.0],
            # the daemon stopped for 60 ms (within the servos' 100 ms watchdog): a stall of the
            # loop, said as one, not a servo fault
            ["signal", "run", "SIGSTOP"],
            ["sleep", 0.06],
            ["signal", "run", "SIGCONT"],
            ["alive", "minihumanoid/robot/alive", ENDPOINT, "alive while running", 30.0],
            ["sleep", 1.0],
            # the simulated robot stopped for 65 ms: every servo and the IMU quiet at once, past
            # their silence thresholds (5 commands over 40 ms: at 125 Hz the 6th command's
            # deadline comes up to 48.6 ms into a stop, so 50 ms left a bus on the edge, and a
            # loaded machine's late cycle saw one bus answer first) and within the servos'
            # 100 ms watchdog: a stall of each bus, said as one, not the IMU's or a servo's fault
            ["signal", "hil", "SIGSTOP"],
            ["sleep", 0.065],
            ["signal", "hil", "SIGCONT"],
            ["sleep", 0.5],
            ["signal", "killed", "SIGKILL"],
            ["mark", "killed"],
            ["wait", "killed", 5.0],
            ["sleep", 1.0],
            ["signal", "run", "SIGTERM"],
            ["wait", "run", 15.0],
            ["alive", "minihumanoid/robot/alive", ENDPOINT, "alive after exit"],
            ["sleep", 0.5],
            *STOP_HIL_AND_RECORDER,
        ],
        timeout_s=240,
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
    stalls = [re.match(r"the loop: (\d+) ms between two cycles .*its thread ran ([\d.]+) ms of it: (.*)", m)
              for m in events(rec, "stall")]  # fmt: skip
    stalls = [m for m in stalls if m]
    assert stalls, events(rec, "stall")
    # the 60 ms stop among them, said as a stop (other stalls of a loaded machine may be there
    # too, each said for what it was: a busy CPU, the host's steal)
    stopped = [
        m for m in stalls if int(m[1]) >= 55 and m[3].startswith("the thread was stopped, kept off its CPU")
    ]
    assert stopped, [m[0] for m in stalls]
    print(f"\nthe daemon stopped 60 ms: {stopped[0][0]}")
    bus_stalls = [re.match(r"bus (\w+): no servo answered for (\d+) ms, then all answered again", m)
                  for m in events(rec, "stall")]  # fmt: skip
    stalled = {m[1] for m in bus_stalls if m and int(m[2]) >= 40}
    assert stalled == {"left_leg", "right_leg", "arms"}, f"{events(rec, 'stall')}\n{why(run, hil)}"
    hil_stops = re.findall(
        r"the simulator was stopped ([\d.]+) ms: .* and ([\d.]+) ms none of these", hil["stderr"]
    )
    assert any(float(stop) >= 45 and float(rest) >= 35 for stop, rest in hil_stops), hil["stderr"][-3000:]
    print(f"the simulator stopped 65 ms: buses quiet {[int(m[2]) for m in bus_stalls if m]} ms")
    # meanwhile the plan held (no servo of a bus answering: the servos were not following),
    # the IK unsolved, and the hold was said
    held = "".join("h" if s == "held" else "." for s in rec.strings("ik", "status"))
    assert max(map(len, held.split("."))) >= 5, held.count("h")
    assert any(m.startswith("the robot did not answer for ") for m in events(rec, "stall")), events(
        rec, "stall"
    )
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
            # standing, released from the gantry (however long a slow machine takes to get there)
            ["await", "minihumanoid/robot/telemetry/com", ENDPOINT, 60.0],
            ["sleep", 2.0],
            ["signal", "run", "SIGKILL"],
            ["wait", "run", 5.0],
            ["sleep", 1.0],
            ["signal", "hil", "SIGTERM"],
            ["wait", "hil", 10.0],
        ],
        timeout_s=180,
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
            ["wait", "run", 90.0],  # (start-up on a slow machine took over 20 s)
            ["sleep", 0.5],
            *STOP_HIL_AND_RECORDER,
        ],
        timeout_s=180,
    )
    run, hil = result["processes"]["run"], result["processes"]["hil"]
    assert run["rc"] == 1, run["stderr"][-2000:]
    rec = read_recording(only_file(rec_dir))
    (fault,) = events(rec, "fault")
    codes = [e.code for e in rec.messages["events"] if e.kind == "fault"]
    assert codes == ["servo_silent"], f"{fault}\n{why(run, hil)}"
    silent = re.fullmatch(
        r"servo left_knee \(bus left_leg, id 4\) silent: no reply to (\d+) commands over (\d+) ms", fault
    )
    assert silent, fault
    # the configured rule (N commands over T ms), met within a few periods of it
    commands, waited_ms = int(silent.group(1)), int(silent.group(2))
    n, t_ms, period_ms = SAFETY["silent_fault_commands"], SAFETY["silent_fault_ms"], 1e3 / RATE_HZ
    assert n <= commands <= max(n, t_ms / period_ms + 1) + 3, fault
    # (wall time: a loop that overran sent its commands later; a few periods more)
    assert t_ms <= waited_ms <= max(t_ms, (n - 1) * period_ms) + 6 * period_ms, fault
    # one servo silent is that servo's fault, never a stall of its bus: a bus stall here can
    # only be the simulator stopping (a slow machine's), every bus quiet at once
    stalls = [(e.t, e.message.split(":")[0]) for e in rec.messages.get("events", []) if e.kind == "stall"]
    for t, bus in stalls:
        if bus.startswith("bus "):
            near = {b for u, b in stalls if abs(u - t) < 0.05}
            assert near >= {"bus left_leg", "bus right_leg", "bus arms"}, (t, bus, stalls)
    final = events(rec, "lifecycle")[-1]
    assert final.startswith(f"fault: {fault}: gains ramped out"), final
    assert final.endswith("(17 of 18 confirm disabled)"), final
    assert "17 servos disabled" in hil["stdout"]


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
