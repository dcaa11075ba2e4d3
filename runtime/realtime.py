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
