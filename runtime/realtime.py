"""Real-time options of the loop process: SCHED_FIFO, mlockall, CPU affinity, the CPUs'
wake-up latency (DESIGN §10).

Each is applied when the configuration asks for it and the process is permitted; when it
is not (no CAP_SYS_NICE, RLIMIT_MEMLOCK too small, a CPU that does not exist), the loop
runs anyway and the caller gets a warning that says what was refused and how to allow it.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import struct
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE = 1, 2
CPU_LATENCY_QOS = "/dev/cpu_dma_latency"  # the kernel's CPU latency PM QoS (cyclictest's)


class CpuLatencyRequest:
    """A PM QoS request on every CPU's wake-up latency, held while this object is open: no
    CPU enters an idle state slower than ``latency_us`` to leave, and at 0 an idle CPU polls
    instead of halting. Why: on this project's CI kind of machine (a KVM guest, cpuidle
    ``haltpoll``) a controller step that follows a 3.7 ms sleep cost ~2x the same step run
    back to back (fig6's step 120-130 against 60-70 µs p50; 80-95 µs holding 0 — docs/realtime.md),
    since a halted vCPU goes back to the host and comes back to cold caches. It is what
    ``cyclictest`` holds. The request lives in the open file: the kernel drops it when the
    file is closed, or the process ends however it ends (SIGKILL too), so nothing is left
    changed on the machine. Raises OSError where refused (root only, or no such device)."""

    def __init__(self, latency_us: int) -> None:
        self.latency_us = latency_us
        self._fd: int | None = os.open(CPU_LATENCY_QOS, os.O_WRONLY | os.O_CLOEXEC)
        try:
            os.write(self._fd, struct.pack("i", latency_us))  # the binary form: a native s32
        except OSError:
            self.close()
            raise

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        """Drop the request (the machine's idle states are its own again); idempotent."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


@dataclass
class RealtimeStatus:
    """What was applied, and the warnings for what was not."""

    sched_fifo: bool = False
    memory_locked: bool = False
    cpus: tuple[int, ...] = ()
    cpu_latency_us: int = -1  # the wake-up latency requested and granted (-1: none)
    cpu_latency: CpuLatencyRequest | None = None  # that request, held until ``release``
    warnings: list[str] = field(default_factory=list)

    def describe(self) -> str:
        latency = "the machine's" if self.cpu_latency_us < 0 else f"<= {self.cpu_latency_us} us"
        parts = [
            f"SCHED_FIFO {'on' if self.sched_fifo else 'off'}",
            f"mlockall {'on' if self.memory_locked else 'off'}",
            f"CPUs {','.join(map(str, self.cpus)) if self.cpus else 'any'}",
            f"CPU wake-up latency {latency}",
        ]
        return ", ".join(parts)

    def release(self) -> None:
        """Give back what outlives the loop's thread: the CPU latency request."""
        if self.cpu_latency is not None:
            self.cpu_latency.close()
            self.cpu_latency = None


def host_steal_ms() -> float | None:
    """The CPU time the machine's host (the hypervisor) has taken from this virtual machine's
    CPUs since boot, in ms (``/proc/stat``'s steal column, all CPUs); None where unknown. A
    vCPU descheduled by the host stops every thread on it, real-time or not: only this says
    a stall came from outside the machine."""
    try:
        with open("/proc/stat", "rb") as f:
            fields = f.readline().split()
        return int(fields[8]) * 1e3 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class ThreadSchedStat:
    """This thread's time on a CPU and waiting on a run queue for one (ns, since it started),
    from ``/proc/thread-self/schedstat``, read with one ``pread`` of a file kept open (a few
    µs). Between two readings they say where a stop went: computing, runnable but kept off
    its CPU (a higher-priority task, the kernel's RT throttle), or neither (asleep, blocked,
    or its vCPU taken by the host, which ``host_steal_ms`` tells). ``read`` gives (0, 0)
    where the file is missing."""

    def __init__(self) -> None:
        try:
            self._fd: int | None = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        except OSError:
            self._fd = None

    def read(self) -> tuple[int, int]:
        """(run_ns, wait_ns) of the calling thread so far (the thread that opened it)."""
        if self._fd is None:
            return 0, 0
        fields = os.pread(self._fd, 96, 0).split()
        return int(fields[0]), int(fields[1])

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def keep_off_loop_cpus(loop_cpus: Sequence[int]) -> tuple[int, ...]:
    """Move this process (a simulator, a recorder) off the CPUs the loop is pinned to, when
    others are left; returns the CPUs it now runs on (unchanged if none would be left)."""
    mine = os.sched_getaffinity(0)
    rest = mine - set(loop_cpus)
    if loop_cpus and rest:
        os.sched_setaffinity(0, rest)
    return tuple(sorted(os.sched_getaffinity(0)))


def raise_priority(nice: int, who: str) -> int:
    """This process's nice value raised to ``nice`` where permitted (a warning on stderr
    where not); returns the one in force."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as exc:
        print(f"minihumanoid {who}: warning: nice {nice} refused ({exc.strerror})", file=sys.stderr)
    return os.getpriority(os.PRIO_PROCESS, 0)


PR_SET_TIMERSLACK, PR_GET_TIMERSLACK = 29, 30  # prctl(2)


@functools.cache
def _libc() -> ctypes.CDLL:
    """libc through the process's own symbols: ``ctypes.util.find_library`` would run
    ldconfig, a child forked from a thread that may already be SCHED_FIFO."""
    return ctypes.CDLL(None, use_errno=True)


def tighten_timer_slack() -> bool:
    """This thread's timer slack set to 1 ns (prctl PR_SET_TIMERSLACK): a normal thread's
    sleeps may otherwise end up to 50 µs late, the kernel's default slack, to batch wake-ups
    (a SCHED_FIFO thread has none). Threads started after this inherit it. False where
    refused."""
    return _libc().prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0) == 0


def apply_realtime(
    sched_fifo: bool,
    priority: int,
    lock_memory: bool,
    cpu_affinity: Sequence[int],
    cpu_latency_us: int = -1,
) -> RealtimeStatus:
    """Apply what is asked and permitted; never raises for a refusal. ``cpu_latency_us`` >= 0:
    hold a ``CpuLatencyRequest`` (the caller ``release``s the status); -1: leave the
    machine's idle states alone."""
    status = RealtimeStatus()
    if cpu_latency_us >= 0:
        try:
            status.cpu_latency = CpuLatencyRequest(cpu_latency_us)
            status.cpu_latency_us = cpu_latency_us
        except OSError as exc:
            status.warnings.append(
                f"CPU wake-up latency {cpu_latency_us} us refused ({CPU_LATENCY_QOS}: "
                f"{exc.strerror or exc}): idle CPUs may halt, and the loop wake to cold caches; "
                "run as root or grant write access to it (a udev rule)"
            )
    if cpu_affinity:
        try:
            os.sched_setaffinity(0, set(cpu_affinity))
            status.cpus = tuple(sorted(os.sched_getaffinity(0)))
        except OSError as exc:
            status.warnings.append(
                f"CPU affinity {list(cpu_affinity)} refused ({exc.strerror}); running on any CPU"
            )
    if lock_memory:
        if _libc().mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            status.memory_locked = True
        else:
            error = os.strerror(ctypes.get_errno())
            status.warnings.append(
                f"mlockall refused ({error}): pages may fault in the loop; raise RLIMIT_MEMLOCK "
                "(LimitMEMLOCK=infinity in the systemd unit)"
            )
    if sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            status.sched_fifo = True
        except (OSError, AttributeError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc)
            status.warnings.append(
                f"SCHED_FIFO priority {priority} refused ({reason}): the loop runs under the normal "
                "scheduler; grant CAP_SYS_NICE or LimitRTPRIO (see minihumanoid.service)"
            )
    return status


@contextlib.contextmanager
def scheduling_restored() -> Iterator[None]:
    """Put this thread's scheduling policy, priority, CPU affinity and timer slack back as
    they were on exit (a benchmark runs the loop with and without SCHED_FIFO in one process)."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    cpus = os.sched_getaffinity(0)
    libc = _libc()
    slack_ns = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, param)
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, cpus)
        if slack_ns > 0:
            libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)
