"""Who owns a CAN bus: an advisory lock per channel, held while a process commands it.

The daemon takes one for each bus it opens and keeps it until it exits; ``minihumanoid
servo`` takes it for the time of one action. A second owner is refused, naming the bus and
the holder's pid, so a bring-up tool never sends ENABLE or a move into a bus a running
daemon is walking the robot on (and two daemons never share one). The lock is ``flock`` on
a file per (interface, channel) in ``lock_dir()``: the kernel drops it when the holder
dies, so a killed daemon leaves no stale lock. A simulator (``hil``) is the robot's side of
the bus and takes none.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import tempfile
from pathlib import Path

LOCK_DIR_ENV = "MINIHUMANOID_LOCK_DIR"
# python-can's default port of a udp_multicast bus (opened only inside a private
# network namespace with only loopback: runtime/config.py refuses it elsewhere)
UDP_MULTICAST_PORT = 43113


class BusOwnedError(RuntimeError):
    """Another process holds the bus; the message names the bus and the holder."""


def lock_dir() -> Path:
    """``$MINIHUMANOID_LOCK_DIR``, else ``/run/lock`` when writable, else the temp dir."""
    chosen = os.environ.get(LOCK_DIR_ENV)
    if chosen:
        return Path(chosen)
    run_lock = Path("/run/lock")
    if run_lock.is_dir() and os.access(run_lock, os.W_OK):
        return run_lock
    return Path(tempfile.gettempdir())


def lock_path(interface: str, channel: object, port: object = None) -> Path:
    """The lock file of one bus (the channel, and a udp_multicast bus's port, made a name)."""
    where = f"{interface}-{channel}" if port is None else f"{interface}-{channel}-{port}"
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", where)[:120]
    return lock_dir() / f"minihumanoid-bus-{name}.lock"


class BusLock:
    """The lock of one bus, held from ``acquire`` to ``release`` (or the process's end)."""

    def __init__(self, name: str, interface: str, channel: object, port: object = None) -> None:
        self.name, self.interface, self.channel = name, interface, channel
        self.path = lock_path(interface, channel, port)
        self._fd: int | None = None

    @classmethod
    def of(cls, name: str, settings: dict) -> BusLock:
        """The lock of a bus given by its python-can settings (a udp_multicast bus is its
        group and its port: two groups on two ports are two buses)."""
        port = settings.get("port", UDP_MULTICAST_PORT) if settings["interface"] == "udp_multicast" else None
        return cls(name, settings["interface"], settings["channel"], port)

    def describe(self) -> str:
        return f"bus {self.name} ({self.interface} {self.channel})"

    def acquire(self, owner: str) -> None:
        """Take the lock for ``owner`` (e.g. "daemon"); ``BusOwnedError`` when held."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except PermissionError:  # another user's lock file: flock works on a read-only one
            try:
                fd = os.open(self.path, os.O_RDONLY | os.O_CLOEXEC)
            except OSError as exc:
                raise BusOwnedError(
                    f"{self.describe()}: its lock {self.path} cannot be opened: {exc.strerror}"
                ) from None
        except OSError as exc:
            raise BusOwnedError(
                f"{self.describe()}: its lock {self.path} cannot be made: {exc.strerror}"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "another process"
            os.close(fd)
            raise BusOwnedError(f"{self.describe()} is owned by {holder}") from None
        with contextlib.suppress(OSError):  # (read-only: the holder is not written down)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{owner} (pid {os.getpid()})\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> BusLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
