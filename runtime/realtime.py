"""Real-time options of the loop process: SCHED_FIFO, mlockall, CPU affinity (DESIGN §10).

Each is applied when the configuration asks for it and the process is permitted; when it
is not (no CAP_SYS_NICE, RLIMIT_MEMLOCK too small, a CPU that does not exist), the loop
runs anyway and the caller gets a warning that says what was refused and how to allow it.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RealtimeStatus:
    """What was applied, and the warnings for what was not."""

    sched_fifo: bool = False
    memory_locked: bool = False
    cpus: tuple[int, ...] = ()
    warnings: list[str] = field(default_factory=list)

    def describe(self) -> str:
        parts = [
            f"SCHED_FIFO {'on' if self.sched_fifo else 'off'}",
            f"mlockall {'on' if self.memory_locked else 'off'}",
            f"CPUs {','.join(map(str, self.cpus)) if self.cpus else 'any'}",
        ]
        return ", ".join(parts)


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


def apply_realtime(
    sched_fifo: bool, priority: int, lock_memory: bool, cpu_affinity: Sequence[int]
) -> RealtimeStatus:
    """Apply what is asked and permitted; never raises for a refusal."""
    status = RealtimeStatus()
    if cpu_affinity:
        try:
            os.sched_setaffinity(0, set(cpu_affinity))
            status.cpus = tuple(sorted(os.sched_getaffinity(0)))
        except OSError as exc:
            status.warnings.append(
                f"CPU affinity {list(cpu_affinity)} refused ({exc.strerror}); running on any CPU"
            )
    if lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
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
    """Put this thread's scheduling policy, priority and CPU affinity back as they were on
    exit (a benchmark runs the loop with and without SCHED_FIFO in one process)."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    cpus = os.sched_getaffinity(0)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, param)
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, cpus)
