"""Every frame of a simulation's CAN buses to a log python-can and can-utils replay: the
``candump -l`` format for ``.log`` (``canplayer -I FILE``, ``python -m can.player FILE``),
or any other python-can writes (``.asc``, ``.blf``, ``.csv``, ``.trc``), by suffix.

A listener of its own on each ``virtual`` channel (python-can delivers every frame to every
other bus on the channel: the host's commands and the robot's replies and IMU frames alike),
drained once a control period and stamped with the simulation's clock — so a replay runs
at the robot's pace, not the lockstep's — and named by bus (``left_leg``, ...).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can

CAN_LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc")


class CanTap:
    """Listens on each bus's channel; ``drain(t_s)`` writes what it heard."""

    def __init__(
        self, path: str | Path, settings: Mapping[str, Mapping[str, Any]], epoch_s: float = 0.0
    ) -> None:
        suffix = Path(path).suffix.lower()
        if suffix not in CAN_LOG_SUFFIXES:
            raise ValueError(f"{path}: a CAN log is {', '.join(CAN_LOG_SUFFIXES)} (python-can writes them)")
        self.epoch_s = epoch_s
        self.frames = 0
        self._buses = {
            name: can.Bus(interface="virtual", channel=s["channel"], receive_own_messages=False)
            for name, s in settings.items()
        }
        self._writer = can.Logger(str(path))

    def drain(self, t_s: float) -> None:
        """Write every frame heard since the last drain, at simulation time ``t_s``."""
        stamp = self.epoch_s + t_s
        for name, bus in self._buses.items():
            while (message := bus.recv(0.0)) is not None:
                message.timestamp, message.channel = stamp, name
                self._writer.on_message_received(message)
                self.frames += 1

    def close(self, t_s: float) -> None:
        self.drain(t_s)
        self._writer.stop()
        for bus in self._buses.values():
            bus.shutdown()
