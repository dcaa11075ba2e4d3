"""The loop process's real-time options that reach outside it: the CPUs' wake-up latency
(a PM QoS request the kernel holds while the file is open) and the timer slack. Read back
from the kernel, not from our own bookkeeping."""

from __future__ import annotations

import ctypes
import json
import os
import signal
import struct
import subprocess
import sys
import threading

import pytest

from minihumanoid.runtime import realtime
from minihumanoid.runtime.cli import main
from minihumanoid.runtime.realtime import (
    CPU_LATENCY_QOS,
    PR_GET_TIMERSLACK,
    PR_SET_TIMERSLACK,
    CpuLatencyRequest,
    apply_realtime,
    scheduling_restored,
    tighten_timer_slack,
)


def kernel_cpu_latency_us() -> int:
    """The latency the kernel enforces now: the least of every request held (s32)."""
    fd = os.open(CPU_LATENCY_QOS, os.O_RDONLY)
    try:
        return struct.unpack("i", os.read(fd, 4))[0]
    finally:
        os.close(fd)


def _qos_writable() -> str | None:
    try:
        os.close(os.open(CPU_LATENCY_QOS, os.O_WRONLY))
    except OSError as exc:
        return f"{CPU_LATENCY_QOS} not writable here ({exc.strerror}): the request cannot be made"
    return None


needs_qos = pytest.mark.skipif(_qos_writable() is not None, reason=str(_qos_writable()))


@needs_qos
def test_a_latency_request_holds_while_open_and_is_dropped_on_close() -> None:
    before = kernel_cpu_latency_us()
    request = CpuLatencyRequest(0)
    try:
        assert request.held and kernel_cpu_latency_us() == 0
    finally:
        request.close()
    request.close()  # idempotent
    assert not request.held and kernel_cpu_latency_us() == before


@needs_qos
def test_a_killed_process_leaves_the_machine_as_it_was() -> None:
    before = kernel_cpu_latency_us()
    holder = subprocess.Popen(
        [sys.executable, "-c", "from minihumanoid.runtime.realtime import CpuLatencyRequest as R; "
         "r = R(3); print('held', flush=True); import time; time.sleep(60)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        assert kernel_cpu_latency_us() == min(3, before)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    assert kernel_cpu_latency_us() == before


def test_a_refused_request_is_a_warning_naming_the_device(monkeypatch, tmp_path) -> None:
    missing = tmp_path / "cpu_dma_latency"
    monkeypatch.setattr(realtime, "CPU_LATENCY_QOS", str(missing))
    status = apply_realtime(False, 80, False, (), cpu_latency_us=0)
    assert status.cpu_latency is None and status.cpu_latency_us == -1
    (warning,) = status.warnings
    assert warning.startswith(f"CPU wake-up latency 0 us refused ({missing}: No such file or directory)")
    assert "CPU wake-up latency the machine's" in status.describe()
    status.release()  # nothing held: nothing to do


@needs_qos
def test_apply_realtime_holds_the_request_until_release() -> None:
    before = kernel_cpu_latency_us()
    status = apply_realtime(False, 80, False, (), cpu_latency_us=0)
    assert status.cpu_latency_us == 0 and "CPU wake-up latency <= 0 us" in status.describe()
    assert kernel_cpu_latency_us() == 0
    status.release()
    assert kernel_cpu_latency_us() == before
    assert apply_realtime(False, 80, False, ()).cpu_latency is None  # -1, the default: none asked


def test_the_timer_slack_is_tightened_for_the_calling_thread_only() -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    mine = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)  # (a daemon opened in this process set it)
    seen: dict[str, int] = {}

    def loop_thread() -> None:
        seen["inherited"] = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
        assert tighten_timer_slack()
        seen["tight"] = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)

    assert libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(50_000), 0, 0, 0) == 0  # the kernel's default
    try:
        thread = threading.Thread(target=loop_thread)
        thread.start()
        thread.join()
        assert seen == {"inherited": 50_000, "tight": 1}, seen
        assert libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == 50_000  # this thread's untouched
    finally:
        libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(mine), 0, 0, 0)


@needs_qos
def test_bench_loop_pairs_runs_with_and_without_the_latency_request(capsys) -> None:
    before = kernel_cpu_latency_us()
    args = ["bench", "loop", "--rate", "250", "--seconds", "1", "--fifo", "off", "--json"]
    assert main([*args, "--cpu-latency-us", "-1", "--cpu-latency-us", "0"]) == 0
    report = json.loads(capsys.readouterr().out)
    # the daemon held what the run asked, and gave it back when it stopped
    assert [run["cpu_latency_us"] for run in report["runs"]] == [-1, 0]
    assert [machine["cpu_latency_us"] for machine in report["machine"]] == [-1, 0]
    assert all(run["reason"] == "scenario finished" for run in report["runs"])
    assert kernel_cpu_latency_us() == before


def test_a_latency_out_of_range_is_refused_by_the_bench(capsys) -> None:
    assert main(["bench", "loop", "--rate", "250", "--seconds", "1", "--cpu-latency-us", "-5"]) == 2
    err = capsys.readouterr().err
    assert err == "minihumanoid bench loop: error: --cpu-latency-us -5: not within [-1, 1000000]\n", err


def test_a_benchmark_gets_its_timer_slack_back() -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    mine = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    assert libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(50_000), 0, 0, 0) == 0
    try:
        with scheduling_restored():  # as bench loop runs a daemon in its own thread
            assert tighten_timer_slack()
            assert libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == 1
        assert libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == 50_000
    finally:
        libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(mine), 0, 0, 0)
