"""systemd's notify protocol: real datagram sockets, as systemd listens on them, and the
daemon's READY / WATCHDOG / STOPPING over a walk."""

from __future__ import annotations

import os
import socket
import threading
import uuid

import pytest

from minihumanoid.runtime.sd_notify import Notifier


def _listener(address: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + address[1:] if address.startswith("@") else address)
    sock.settimeout(5.0)
    return sock


@pytest.mark.parametrize("abstract", [False, True])
def test_the_notifier_speaks_to_a_path_or_an_abstract_socket(tmp_path, abstract: bool) -> None:
    address = f"@minihumanoid-test-{uuid.uuid4().hex}" if abstract else str(tmp_path / "notify")
    listener = _listener(address)
    # (a 20 s watchdog: the second feed below is not due however slow the machine)
    notifier = Notifier.from_env({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "20000000"})
    assert notifier.enabled and notifier.watchdog_interval_ns == 10_000_000_000  # half of WatchdogSec
    notifier.ready("configured")
    assert listener.recv(4096) == b"READY=1\nSTATUS=configured"
    notifier.feed_watchdog()
    notifier.feed_watchdog()  # not due again yet: one datagram
    assert listener.recv(4096) == b"WATCHDOG=1"
    listener.settimeout(0.05)
    with pytest.raises(TimeoutError):
        listener.recv(4096)
    listener.close()
    notifier.stopping("gone")  # nobody listening: dropped, counted, never raised or blocked
    assert notifier.failed == 1
    notifier.close()


def test_outside_systemd_or_for_another_pid_nothing_is_sent() -> None:
    assert not Notifier.from_env({}).enabled
    other = Notifier.from_env(
        {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid() + 1)}
    )
    assert other.watchdog_interval_ns is None  # the watchdog is another process's
    assert Notifier.from_env({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "junk"}).watchdog_interval_ns is None


def test_the_daemon_is_ready_after_configure_feeds_the_watchdog_and_says_it_stops(
    tmp_path, monkeypatch
) -> None:
    """A 2 s walk against the in-process robot (the loop benchmark's): READY=1 once every
    servo answered, WATCHDOG=1 all along at half of WatchdogSec, STOPPING=1 at the end."""
    from minihumanoid.runtime.bench.loop_bench import run_loop_bench

    address = str(tmp_path / "notify")
    listener = _listener(address)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    got: list[bytes] = []

    def receive() -> None:
        listener.settimeout(0.5)
        while True:
            try:
                got.append(listener.recv(4096))
            except TimeoutError:
                if stop.is_set():
                    return
            except OSError:
                return

    stop = threading.Event()
    thread = threading.Thread(target=receive, daemon=True)
    thread.start()
    result = run_loop_bench(250.0, 2.0, False, tmp_path)
    stop.set()
    thread.join(timeout=5.0)
    listener.close()
    assert result.reason == "scenario finished", result.reason
    kinds = [message.split(b"\n", 1)[0] for message in got]
    assert kinds.count(b"READY=1") == 1 and kinds.index(b"READY=1") < kinds.index(b"WATCHDOG=1") + 2
    ready = got[kinds.index(b"READY=1")].decode()
    assert "STATUS=configured: 18 servos answer" in ready
    # the walk (2 s) and its lifecycle (enable, stand-up, stop): at least one every 0.1 s of the walk
    assert kinds.count(b"WATCHDOG=1") >= 20, kinds.count(b"WATCHDOG=1")
    stopping = [m for m in got if m.startswith(b"STOPPING=1")]
    assert stopping and b"scenario finished" in stopping[-1]  # (the safe stop's waits still feed it)
    assert kinds.index(b"STOPPING=1") > kinds.index(b"READY=1")


def test_log_lines_carry_their_priority_when_stderr_is_the_journal(tmp_path) -> None:
    """systemd sets JOURNAL_STREAM to stderr's device:inode; then each log line starts with
    its syslog priority, so `journalctl -p warning` filters. Elsewhere the lines are plain."""
    import subprocess
    import sys

    err = tmp_path / "stderr.txt"
    script = (
        "import logging\n"
        "from minihumanoid.runtime.cli import setup_logging\n"
        "setup_logging()\n"
        "log = logging.getLogger('minihumanoid.test')\n"
        "log.warning('a warning'); log.error('an error'); log.info('news')\n"
    )
    for journal in (True, False):
        with err.open("w") as stream:
            info = os.fstat(stream.fileno())
            env = dict(os.environ)
            env.pop("JOURNAL_STREAM", None)
            if journal:
                env["JOURNAL_STREAM"] = f"{info.st_dev}:{info.st_ino}"
            proc = subprocess.run([sys.executable, "-c", script], stderr=stream, env=env, timeout=60)
        assert proc.returncode == 0
        lines = err.read_text().splitlines()
        if journal:
            expected = ["<4>WARNING", "<3>ERROR", "<6>INFO"]
            assert [line.split(" ", 1)[0] for line in lines] == expected, lines
        else:
            assert lines[0] == "WARNING minihumanoid.test: a warning", lines
