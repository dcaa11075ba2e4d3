"""Where hardware-in-the-loop processes can share CAN channels without touching a network
(DESIGN §12): virtual SocketCAN when the kernel has it, otherwise python-can
``udp_multicast`` inside a private network namespace with only loopback (an unprivileged
user namespace as well when not root: ``unshare -n`` or ``-rn``), multicast routed on ``lo``."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

# run inside the new namespace before the command: loopback up, multicast on it
NAMESPACE_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
VCAN_CHANNELS = ("vcan0", "vcan1", "vcan2")


def in_loopback_namespace(argv: Sequence[str]) -> list[str]:
    """``argv`` run in a fresh network namespace whose only interface is ``lo``: as root a
    plain one (the processes keep CAP_SYS_NICE: SCHED_FIFO works), otherwise inside a new
    user namespace too (``unshare -rn``; no real-time scheduling there)."""
    flags = "-n" if os.geteuid() == 0 else "-rn"
    return ["unshare", flags, "sh", "-c", f'{NAMESPACE_SETUP} && exec "$@"', "sh", *argv]


def namespace_available() -> str | None:
    """None when a loopback-only namespace with multicast can be made, else why not."""
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed"
    try:
        done = subprocess.run(in_loopback_namespace(["true"]), capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare failed: {exc}"
    if done.returncode != 0:
        return f"cannot create a private network namespace: {done.stderr.strip() or done.returncode}"
    return None


def vcan_available(channels: Sequence[str] = VCAN_CHANNELS) -> str | None:
    """None when every vcan channel exists and is up, else why not (this never creates
    interfaces: that needs root; see configs/hil-vcan.toml)."""
    for channel in channels:
        try:
            state = Path(f"/sys/class/net/{channel}/operstate").read_text().strip()
        except OSError:
            return f"no {channel} (the kernel has no vcan, or it was not created)"
        if state not in ("up", "unknown"):
            return f"{channel} is {state}"
    return None
