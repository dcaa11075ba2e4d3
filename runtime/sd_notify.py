"""systemd's notify protocol, without a dependency: a datagram to ``$NOTIFY_SOCKET``.

Under ``Type=notify`` the daemon says ``READY=1`` once every servo has answered (configure
done), ``WATCHDOG=1`` from its fixed-rate waits at half the unit's ``WatchdogSec`` (a
loop that stops cycling is killed and logged by systemd), ``STOPPING=1`` when it begins
its safe stop, and ``STATUS=…`` lines a person reads in ``systemctl status``. Outside
systemd (no ``$NOTIFY_SOCKET``) every call does nothing. A send never blocks: a full or
missing socket drops the datagram (counted in ``failed``).
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping


class Notifier:
    """The service manager's socket, and when the watchdog is next due."""

    def __init__(self, address: str | None, watchdog_usec: int | None = None) -> None:
        self.address = address
        # systemd asks for a keep-alive at least every WatchdogSec; half of it leaves margin
        self.watchdog_interval_ns = watchdog_usec * 500 if watchdog_usec else None
        self._next_watchdog_ns = 0
        self.sent = self.failed = 0
        self._socket: socket.socket | None = None
        if address:
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._socket.setblocking(False)
            # '@name': Linux's abstract namespace (a leading NUL byte)
            self._target = "\0" + address[1:] if address.startswith("@") else address

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> Notifier:
        """From ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` (the watchdog is
        this process's only when the pid is unset or ours), as ``sd_watchdog_enabled``."""
        address = environ.get("NOTIFY_SOCKET") or None
        usec: int | None = None
        try:
            usec = int(environ.get("WATCHDOG_USEC", "")) or None
            pid = environ.get("WATCHDOG_PID")
            if pid is not None and int(pid) != os.getpid():
                usec = None
        except ValueError:
            usec = None
        return cls(address, usec)

    @property
    def enabled(self) -> bool:
        return self._socket is not None

    def send(self, *fields: str) -> bool:
        """``KEY=VALUE`` fields in one datagram; False when it could not be sent."""
        if self._socket is None:
            return False
        try:
            self._socket.sendto("\n".join(fields).encode("utf-8", "replace"), self._target)
        except OSError:
            self.failed += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> None:
        self.send("READY=1", f"STATUS={status}")

    def stopping(self, status: str) -> None:
        self.send("STOPPING=1", f"STATUS={status}")

    def status(self, status: str) -> None:
        self.send(f"STATUS={status}")

    def feed_watchdog(self) -> None:
        """``WATCHDOG=1`` when due (a monotonic clock read and a compare otherwise)."""
        interval = self.watchdog_interval_ns
        if interval is None:
            return
        now_ns = time.monotonic_ns()
        if now_ns >= self._next_watchdog_ns:
            self._next_watchdog_ns = now_ns + interval
            self.send("WATCHDOG=1")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
