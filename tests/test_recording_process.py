"""A lockstep run's recording written by a child process (runtime/telemetry/recording_process.py):
the same file as in-process, errors raised where the run sees them, a file left whole
whatever becomes of the run's process."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader

from minihumanoid.controllers.robot_model import default_robot_model
from minihumanoid.runtime.lockstep import run_scenario
from minihumanoid.runtime.telemetry.mcap_recorder import McapRecorder
from minihumanoid.runtime.telemetry.recording import read_recording
from minihumanoid.runtime.telemetry.recording_process import BATCH_MESSAGES, RecordingProcess
from minihumanoid.runtime.telemetry.scene import Scene
from minihumanoid.runtime.telemetry.types import TOPICS, Timing
from minihumanoid.sim import SIM_EPOCH_NS
from minihumanoid.sim.scenarios import BUILTIN

# fields measured on the wall clock: the only ones two runs of a scenario may differ in
WALL_CLOCK_FIELDS = {"compute_us", "solve_us"}


def telemetry_in_file_order(path: Path) -> list[tuple[msgspec.Struct, int]]:
    decoders = {name: msgspec.json.Decoder(struct) for name, struct in TOPICS.items()}
    out = []
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            topic = channel.topic.rpartition("/")[2]
            if "/telemetry/" in channel.topic and topic in decoders:
                out.append((decoders[topic].decode(message.data), message.log_time))
    return out


def write_all(recorder, messages: list[tuple[msgspec.Struct, int]]) -> None:
    with recorder:
        recorder.add_metadata("scenario", {"name": "fig6"})
        recorder.add_attachment("minihumanoid.urdf", "application/xml", b"<robot/>")
        for message, log_time_ns in messages:
            recorder.write(message, log_time_ns)


@pytest.fixture(scope="module")
def fig6(tmp_path_factory) -> Path:
    """A 2 s fig6 recorded in-process."""
    path = tmp_path_factory.mktemp("fig6") / "in_process.mcap"
    run_scenario(BUILTIN["fig6"].with_overrides(duration_s=2.0), path, recording_process=False)
    return path


def test_the_child_writes_the_same_bytes_as_the_recorder_in_process(fig6, tmp_path) -> None:
    messages = telemetry_in_file_order(fig6)
    assert len(messages) > 10 * BATCH_MESSAGES
    robot = default_robot_model()
    here, there = tmp_path / "here.mcap", tmp_path / "there.mcap"
    write_all(McapRecorder(here, "robot", scene=Scene(robot, "robot"), start_ns=SIM_EPOCH_NS), messages)
    child = RecordingProcess(there, "robot", scene=Scene(robot, "robot"), start_ns=SIM_EPOCH_NS)
    write_all(child, messages)
    assert here.read_bytes() == there.read_bytes()
    in_process = McapRecorder(tmp_path / "count.mcap", "robot", scene=Scene(robot, "robot"))
    write_all(in_process, messages)
    assert child.message_count == in_process.message_count > len(messages)  # with the scene's


def test_a_run_records_the_same_through_the_child_but_for_the_wall_clock(fig6, tmp_path) -> None:
    path = tmp_path / "child.mcap"
    summary = run_scenario(BUILTIN["fig6"].with_overrides(duration_s=2.0), path)
    a, b = read_recording(fig6), read_recording(path)
    assert summary.messages == sum(1 for _ in make_reader(path.open("rb")).iter_messages())
    assert a.metadata.keys() == b.metadata.keys() and a.attachments == b.attachments
    assert a.log_times_ns == b.log_times_ns
    for topic, messages in a.messages.items():
        assert len(messages) == len(b.messages[topic]), topic
        for x, y in zip(messages, b.messages[topic], strict=True):
            fields = set(x.__struct_fields__) - WALL_CLOCK_FIELDS
            assert {f: getattr(x, f) for f in fields} == {f: getattr(y, f) for f in fields}, topic


def test_a_full_disk_is_raised_in_the_run_s_process_with_its_errno() -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full here")
    recorder = RecordingProcess("/dev/full", "robot")
    with pytest.raises(OSError) as caught, recorder:
        for i in range(200 * BATCH_MESSAGES):
            recorder.write(Timing(t=i * 0.004, cycle=i, compute_us=100.0), i)
    assert caught.value.errno == errno.ENOSPC
    assert not recorder._process.is_alive()


def test_a_killed_child_is_named_at_the_next_hand_over(tmp_path) -> None:
    recorder = RecordingProcess(tmp_path / "run.mcap", "robot")
    recorder.write(Timing(t=0.0, cycle=0, compute_us=1.0), 0)
    os.kill(recorder.pid, signal.SIGKILL)
    with pytest.raises(OSError, match="recording process exited with code -9"):
        for i in range(100 * BATCH_MESSAGES):
            recorder.write(Timing(t=i * 0.004, cycle=i, compute_us=1.0), i)
        recorder.close()
    recorder.close()  # once raised, closed: nothing more to say


WRITER = """
import os, signal, sys
from minihumanoid.runtime.telemetry.recording_process import RecordingProcess
from minihumanoid.runtime.telemetry.types import Timing
kill = sys.argv[3] == "kill"
recorder = RecordingProcess(sys.argv[1], "robot")  # forked with Python's default SIGINT handler
if kill:  # Ctrl-C at the terminal, to the whole group, the moment the child exists
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # this process dies of the SIGKILL below
    os.killpg(0, signal.SIGINT)
for i in range(int(sys.argv[2])):
    recorder.write(Timing(t=i * 0.004, cycle=i, compute_us=1.0), i)
print(recorder.pid, flush=True)
if kill:
    os.kill(os.getpid(), signal.SIGKILL)
# "exit": the interpreter ends without close()
"""


def finished_messages(path: Path, child_pid: int) -> list[int]:
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:  # the child finishes the file after its parent is gone
        try:
            os.kill(child_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, "the file has no summary: not finished"
        return [m.log_time for _s, _c, m in reader.iter_messages(log_time_order=False)]


@pytest.mark.parametrize("end", ["kill", "exit"])
def test_the_file_is_finished_whatever_becomes_of_the_run_s_process(tmp_path, end: str) -> None:
    path = tmp_path / "run.mcap"
    count = 10 * BATCH_MESSAGES + 5
    done = subprocess.run(
        [sys.executable, "-c", WRITER, str(path), str(count), end],
        capture_output=True,
        text=True,
        timeout=120,
        start_new_session=True,  # its own process group, for the Ctrl-C
    )
    assert done.returncode == (-signal.SIGKILL if end == "kill" else 0), done.stderr
    log_times = finished_messages(path, int(done.stdout.split()[0]))
    if end == "kill":  # what was handed over; the last batch was still in the killed process
        assert log_times == list(range(count - count % BATCH_MESSAGES))
    else:
        assert log_times == list(range(count))


def signal_set(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1], 16)
    raise AssertionError(f"no {field} in /proc/{pid}/status")


def test_the_child_never_has_a_moment_with_the_default_sigint_or_sigterm(tmp_path) -> None:
    """Blocked across the fork, then ignored: a Ctrl-C the moment the run starts (CI, once:
    the child killed before it ignored it, no file) cannot end the file early."""
    wanted = (1 << (signal.SIGINT - 1)) | (1 << (signal.SIGTERM - 1))
    handler = signal.getsignal(signal.SIGINT)  # whatever the tests before left
    for _ in range(5):
        with RecordingProcess(tmp_path / "run.mcap", "robot") as recorder:
            # at once: whatever the child has reached, each is blocked or ignored
            held = signal_set(recorder.pid, "SigBlk") | signal_set(recorder.pid, "SigIgn")
            assert held & wanted == wanted
        assert signal.getsignal(signal.SIGINT) is handler  # the run's own, as it was
        assert not signal.pthread_sigmask(signal.SIG_BLOCK, set()) & {signal.SIGINT, signal.SIGTERM}


def test_on_one_cpu_a_run_writes_its_recording_itself(tmp_path, monkeypatch) -> None:
    import minihumanoid.runtime.lockstep as lockstep

    opened = []  # which of the two real recorders each run opened

    def opening(real: type):
        def open_(*args, **kwargs):
            opened.append(real)
            return real(*args, **kwargs)

        return open_

    for name in ("McapRecorder", "RecordingProcess"):
        monkeypatch.setattr(lockstep, name, opening(getattr(lockstep, name)))
    scenario = BUILTIN["fig6"].with_overrides(duration_s=0.1)
    for cpus, expected in (({0}, McapRecorder), ({0, 1}, RecordingProcess)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, _cpus=cpus: _cpus)
        run_scenario(scenario, tmp_path / "run.mcap")
        assert opened.pop() is expected
        assert read_recording(tmp_path / "run.mcap").messages["joints"]


def test_a_non_finite_value_reaches_the_scene_as_it_was_and_the_file_is_the_same(tmp_path) -> None:
    """NaN encodes as null, which does not decode into a float: the child must still draw
    the cycle (as in-process) instead of failing (a fault's cycle has NaN in its telemetry)."""
    from minihumanoid.runtime.telemetry.types import Ik

    robot = default_robot_model()
    nan = float("nan")
    messages = [
        (Ik(t=i * 0.004, status="converged", iterations=1, solve_us=nan if i % 7 == 0 else 9.0,
            errors={"com": nan}), SIM_EPOCH_NS + i * 4_000_000)
        for i in range(3 * BATCH_MESSAGES)
    ]  # fmt: skip
    here, there = tmp_path / "here.mcap", tmp_path / "there.mcap"
    write_all(McapRecorder(here, "robot", scene=Scene(robot, "robot"), start_ns=SIM_EPOCH_NS), messages)
    write_all(RecordingProcess(there, "robot", scene=Scene(robot, "robot"), start_ns=SIM_EPOCH_NS), messages)
    assert here.read_bytes() == there.read_bytes()


def test_two_open_at_once_each_ends_when_closed(tmp_path) -> None:
    """A child forked while another recording is open closes its copy of that one's pipe:
    else the first would wait for an end of file that never comes."""
    first = RecordingProcess(tmp_path / "first.mcap", "robot")
    second = RecordingProcess(tmp_path / "second.mcap", "robot")
    for i in range(2 * BATCH_MESSAGES):
        first.write(Timing(t=i * 0.004, cycle=i, compute_us=1.0), i)
        second.write(Timing(t=i * 0.004, cycle=i, compute_us=1.0), i)
    started = time.monotonic()
    first.close()
    assert time.monotonic() - started < 10.0
    second.close()
    for recorder in (first, second):
        assert finished_messages(recorder.path, recorder.pid) == list(range(2 * BATCH_MESSAGES))


def test_a_child_that_does_not_finish_in_time_is_an_error_not_a_silence(tmp_path, monkeypatch) -> None:
    import minihumanoid.runtime.telemetry.recording_process as module

    monkeypatch.setattr(module, "CLOSE_TIMEOUT_S", 1.0)
    recorder = RecordingProcess(tmp_path / "run.mcap", "robot")
    recorder.write(Timing(t=0.0, cycle=0, compute_us=1.0), 0)
    os.kill(recorder.pid, signal.SIGSTOP)
    try:
        with pytest.raises(TimeoutError, match="did not finish"):
            recorder.close()
    finally:
        os.kill(recorder.pid, signal.SIGCONT)
    recorder._process.join(60.0)  # (a zombie until reaped)
    assert finished_messages(recorder.path, recorder.pid) == [0]  # it still finishes, later
