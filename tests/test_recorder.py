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
import pytest
import zenoh
from mcap.reader import make_reader

from minihumanoid.runtime.recorder import Recorder, RecorderOptions
from minihumanoid.runtime.telemetry.mcap_recorder import McapRecorder
from minihumanoid.runtime.telemetry.salvage import is_finished, salvage
from minihumanoid.runtime.telemetry.types import Publisher, Timing
from minihumanoid.runtime.zenoh_link import ATTACHMENT, telemetry_key
from tests.helpers import mcap_js_check, run_cli


def key(topic: str) -> str:
    return telemetry_key("minihumanoid", "robot", topic)


def timing(sequence: int) -> tuple[str, bytes, bytes]:
    payload = msgspec.json.encode(Timing(t=sequence * 0.004, cycle=sequence, compute_us=100.0))
    return key("timing"), payload, ATTACHMENT.pack(sequence, 1_000_000_000 + sequence * 4_000_000)


def metadata(path: Path) -> dict[str, dict[str, str]]:
    with path.open("rb") as f:
        return {record.name: record.metadata for record in make_reader(f).iter_metadata()}


def test_rotation_by_size_and_reconciliation_of_gaps(tmp_path) -> None:
    options = RecorderOptions(out_dir=tmp_path, split_size_bytes=20_000, config_text="# a config\n")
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
    assert len(recorder.files) >= 3  # ~3000 messages of ~50 bytes (and their records), 20 kB per file
    recorded = gaps = 0
    for path in recorder.files:
        assert is_finished(path)
        topics = json.loads(metadata(path)["reconciliation"]["topics"])
        tally = topics.get("timing", {"recorded": 0, "gaps": 0})  # (the last may hold the publisher's only)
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
rec = McapRecorder(Path(sys.argv[1]), "robot")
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
    original = path.read_bytes()
    result = salvage(path)
    assert result.messages == 2000 and result.last_log_time_ns == 2000 * 4_000_000
    recovered = Path(result.path)
    assert recovered == tmp_path / "killed.recovered.mcap" and is_finished(recovered)
    assert path.read_bytes() == original  # the original, never touched
    with recovered.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 2000
    report = mcap_js_check(recovered)  # Foxglove's indexed reader opens the salvaged file
    assert report["messages"] == 2000 and report["firstError"] is None


def _recording(path: Path, messages: int, chunk_bytes: int = 4096) -> None:
    rec = McapRecorder(path, "robot", chunk_size=chunk_bytes)
    for k in range(1, messages + 1):
        rec.write(Timing(t=k * 0.004, cycle=k, compute_us=1.0), k * 4_000_000)
    rec.close()


def _chunk_offsets(path: Path) -> list[int]:
    with path.open("rb") as f:
        return sorted(index.chunk_start_offset for index in make_reader(f).get_summary().chunk_indexes)


@pytest.mark.parametrize("where", ["compressed data", "record length"])
def test_one_damaged_chunk_loses_that_chunk_only_and_the_original_is_kept(tmp_path, where: str) -> None:
    path = tmp_path / "run.mcap"
    _recording(path, 6400)
    chunks = _chunk_offsets(path)
    assert len(chunks) >= 20, len(chunks)
    data = bytearray(path.read_bytes())
    # one flipped byte in the second chunk: in its zstd data, or in its record's length field
    data[chunks[1] + (200 if where == "compressed data" else 5)] ^= 0x40
    path.write_bytes(bytes(data))
    result = salvage(path)
    assert result.damaged_chunks == 1, result
    per_chunk = 6400 / len(chunks)
    assert 6400 - 2 * per_chunk <= result.messages < 6400  # the one chunk lost, the rest kept
    assert path.read_bytes() == bytes(data)
    with Path(result.path).open("rb") as f:
        cycles = [msgspec.json.decode(m.data)["cycle"] for _, _, m in make_reader(f).iter_messages()]
    assert cycles[-1] == 6400 and cycles == sorted(cycles)  # chunks after the damage are there


def test_salvage_refuses_a_file_that_is_not_mcap_and_leaves_it(tmp_path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_bytes(b"these are not the bytes of a recording\n" * 100)
    proc = run_cli("record", "--salvage", str(path))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "not an MCAP file" in proc.stderr
    assert path.read_bytes() == b"these are not the bytes of a recording\n" * 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.mcap"]  # nothing written


def test_a_recorder_salvages_beside_each_unfinished_file_once_and_keeps_them(tmp_path) -> None:
    cut = tmp_path / "minihumanoid-cut.mcap"
    _recording(cut, 3000)
    cut.write_bytes(cut.read_bytes()[:-2000])  # the writer stopped mid-file
    alien = tmp_path / "alien.mcap"
    alien.write_bytes(b"not mcap")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    recorder = Recorder(RecorderOptions(out_dir=tmp_path))
    assert recorder.salvage_unfinished() == [str(tmp_path / "minihumanoid-cut.recovered.mcap")]
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.name in before} == before  # kept
    assert is_finished(tmp_path / "minihumanoid-cut.recovered.mcap")
    assert recorder.salvage_unfinished() == []  # once: the recovered file is there


def test_two_recorders_on_one_folder_keep_each_other_s_files_whole(tmp_path) -> None:
    """Each holds its open file locked: the other never salvages it at its start, nor opens
    a file of the same name in the same second; closed, both files are whole."""
    first, second = (Recorder(RecorderOptions(out_dir=tmp_path)) for _ in range(2))
    first._open()  # recording: its file is unfinished while it writes
    assert not is_finished(first.files[0])
    assert second.salvage_unfinished() == []  # a live recorder's file: left to it
    second._open()
    assert second.files[0] != first.files[0]  # its own name, even within the same second
    for recorder in (first, second):
        recorder._close()
    assert all(is_finished(p) for p in (*first.files, *second.files))
    assert not list(tmp_path.glob("*.recovered.mcap"))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


HOSTILE = [  # (topic, payload): each is counted and skipped, never recorded, never fatal
    ("timing", b"not json at all"),
    ("timing", b"[" * 100_000 + b"]" * 100_000),  # nested past any stack
    ("timing", b'{"t": "soon", "cycle": 1, "compute_us": 1.0}'),  # a field of the wrong type
    ("timing", b'{"t": 1e999, "cycle": 1, "compute_us": 1.0}'),  # beyond float range
    ("timing", b'{"t": null, "cycle": 1, "compute_us": 1.0}'),  # a NaN, as JSON encodes it
    ("timing", b'{"t": 1.0, "cycle": 1, "compute_us": 1.0, "pad": "' + b"x" * (2 << 20) + b'"}'),  # 2 MiB
    ("publisher", b'{"t": 1.0}'),  # the reconciliation's source, missing its counts
    ("evil", b'{"t": 1.0}'),  # not a telemetry topic
    ("com", b"\xff\xfe\x00\x01"),
]


def test_malformed_or_hostile_telemetry_is_counted_and_skipped_and_the_file_stays_whole(tmp_path) -> None:
    """Over a real Zenoh session: hostile messages between valid ones. The recorder keeps
    running, records exactly the valid ones (as their schema: an extra key is not carried),
    counts the rest by reason in the reconciliation, and finishes its file."""
    import threading

    from minihumanoid.runtime.zenoh_link import open_session

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    publisher_session = open_session([endpoint], ())
    recorder = Recorder(RecorderOptions(out_dir=tmp_path, connect=(endpoint,)))
    stop = threading.Event()
    thread = threading.Thread(target=recorder.run, args=(stop.is_set,), daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30.0
        while not recorder.files and time.monotonic() < deadline:
            time.sleep(0.05)
        # sent once the recorder's subscription has reached this session (a fixed second
        # lost the first dozen puts on a loaded machine)
        probe = publisher_session.declare_publisher(key("timing"))
        while not probe.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        probe.undeclare()
        assert time.monotonic() < deadline, "the recorder's subscription never reached the publisher"
        deadline = time.monotonic() + 30.0
        extra = msgspec.json.encode({"t": 0.5, "cycle": 0, "compute_us": 1.0, "smuggled": [1, 2, 3]})
        # put's default congestion control is DROP: on a loaded machine a valid message behind
        # the hostile megabyte could be dropped in Zenoh's own queue (it was: 27 of 28 beside a
        # CPU-bound process), which says nothing of the recorder; BLOCK delivers every one
        block = zenoh.CongestionControl.BLOCK
        sent = 0
        for _ in range(3):
            for topic, payload in HOSTILE:
                publisher_session.put(key(topic), payload, congestion_control=block)
                valid_key, valid, attachment = timing(sent + 1)
                publisher_session.put(valid_key, valid, attachment=attachment, congestion_control=block)
                sent += 1
        publisher_session.put(key("timing"), extra, congestion_control=block)
        sent += 1
        while time.monotonic() < deadline:
            tally = recorder._tally.get("timing")
            if (
                tally is not None
                and tally.recorded >= sent
                and sum(recorder.rejected.values()) >= 3 * len(HOSTILE)
            ):
                break
            time.sleep(0.05)
        assert thread.is_alive()  # nothing it received stopped it
    finally:
        stop.set()
        thread.join(timeout=30.0)
        publisher_session.close()
    assert not thread.is_alive()
    (path,) = recorder.files
    assert is_finished(path)
    with path.open("rb") as f:
        reader = make_reader(f)
        decoded = [
            msgspec.json.Decoder(Timing).decode(message.data)
            for _, channel, message in reader.iter_messages()
            if channel.topic.endswith("/telemetry/timing")
        ]
        topics = {channel.topic for _, channel, _ in make_reader(path.open("rb")).iter_messages()}
    # what was published: the valid timing messages only; beside them, the recorder's own
    # robot description (the scene: nothing else of it, no joints or feet were sent)
    expected = {"/minihumanoid/robot/telemetry/timing", "/robot_description"}
    assert len(decoded) == sent and topics == expected, (len(decoded), sent, recorder.rejected)
    assert b"smuggled" not in path.read_bytes()  # re-encoded as its schema
    rejected = json.loads(metadata(path)["reconciliation"]["rejected"])
    assert rejected.get("timing: does not match its schema", 0) >= 5
    assert rejected.get("timing: over 1048576 bytes", 0) >= 1
    assert rejected.get("(unknown topics): not a telemetry topic", 0) >= 1
    assert rejected.get("publisher: does not match its schema", 0) >= 1
    assert rejected.get("com: does not match its schema", 0) >= 1
    assert "daemon_offered" not in metadata(path)["reconciliation"]  # the bad publisher message: unused
