"""The recorder's files without a daemon: rotation by size, the reconciliation of what was
recorded against the publisher's sequence numbers, salvage of an unfinished file."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
from mcap.reader import make_reader

from minihumanoid.runtime.recorder import Recorder, RecorderOptions
from minihumanoid.runtime.telemetry.salvage import is_finished, salvage
from minihumanoid.runtime.telemetry.types import Publisher, Timing
from minihumanoid.runtime.zenoh_link import ATTACHMENT, telemetry_key
from tests.helpers import mcap_js_check


def key(topic: str) -> str:
    return telemetry_key("minihumanoid", "minihumanoid", topic)


def timing(sequence: int) -> tuple[str, bytes, bytes]:
    payload = msgspec.json.encode(Timing(t=sequence * 0.004, cycle=sequence, compute_us=100.0))
    return key("timing"), payload, ATTACHMENT.pack(sequence, 1_000_000_000 + sequence * 4_000_000)


def metadata(path: Path) -> dict[str, dict[str, str]]:
    with path.open("rb") as f:
        return {record.name: record.metadata for record in make_reader(f).iter_metadata()}


def test_rotation_by_size_and_reconciliation_of_gaps(tmp_path) -> None:
    options = RecorderOptions(out_dir=tmp_path, split_size_bytes=40_000, config_text="# a config\n")
    recorder = Recorder(options)
    recorder._open()
    for sequence in range(1, 3001):
        if sequence % 100 == 7:
            continue  # lost between publisher and recorder: a gap in the sequence
        recorder.write(*timing(sequence))
        if recorder._due_rotation():
            recorder._close()
            recorder._open()
    recorder.write(key("publisher"), msgspec.json.encode(Publisher(12.0, 3100, 3090, 10, 0)), None)
    recorder._close()
    assert len(recorder.files) >= 3  # ~3000 messages of ~130 bytes, 40 kB per file
    recorded = gaps = 0
    for path in recorder.files:
        assert is_finished(path)
        tally = json.loads(metadata(path)["reconciliation"]["topics"])["timing"]
        recorded, gaps = recorded + tally["recorded"], gaps + tally["gaps"]
        assert metadata(path)["config"]["toml"] == "# a config\n"
    assert recorded == 3000 - 30
    # each file counts the gaps inside it (one that straddles a rotation is not seen)
    assert 30 - len(recorder.files) <= gaps <= 30
    last = metadata(recorder.files[-1])["reconciliation"]
    assert (last["daemon_offered"], last["daemon_published"], last["daemon_dropped"]) == (
        "3100",
        "3090",
        "10",
    )


def test_a_recorder_killed_mid_file_is_salvaged_at_its_next_start(tmp_path) -> None:
    """A writer killed with SIGKILL after its last flush: everything flushed is recovered."""
    writer = """
import sys, time, msgspec
from pathlib import Path
from minihumanoid.runtime.telemetry.mcap_recorder import McapRecorder
from minihumanoid.runtime.telemetry.types import Timing
rec = McapRecorder(Path(sys.argv[1]), "minihumanoid")
for k in range(1, 100000):
    rec.write(Timing(t=k * 0.004, cycle=k, compute_us=1.0), k * 4_000_000)
    if k % 500 == 0:
        rec.flush()
        print(k, flush=True)
    if k == 2000:
        time.sleep(60)  # killed here
"""
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", writer, str(path)], stdout=subprocess.PIPE, text=True)
    flushed = 0
    while flushed < 2000:
        flushed = int(proc.stdout.readline())
    time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not is_finished(path)
    result = salvage(path)
    assert result.messages == 2000 and result.last_log_time_ns == 2000 * 4_000_000
    assert is_finished(path)
    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 2000
    report = mcap_js_check(path)  # Foxglove's indexed reader opens the salvaged file
    assert report["messages"] == 2000 and report["firstError"] is None
