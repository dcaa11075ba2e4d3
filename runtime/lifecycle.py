"""The lifecycle as an explicit state machine — the daemon's around the CAN robot, the
lockstep's around its simulated robot — in the shape of ros2_control's
hardware-interface lifecycle (unconfigured -> inactive -> active, finalized at the end,
an error path from anywhere).

    UNCONFIGURED  the buses and Zenoh opened, the servos not yet heard from
    INACTIVE      every servo answers; disabled (after a safe stop: disabled again)
    ACTIVE        enabled with gains: standing up, walking, stopping
    ERROR         a fault: the safe stop follows if the servos were enabled
    FINALIZED     buses closed, nothing more is sent

A transition the table does not allow is a bug and raises.
"""

from __future__ import annotations

from enum import StrEnum


class LifecycleState(StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"
    FINALIZED = "finalized"


S = LifecycleState
TRANSITIONS: dict[LifecycleState, frozenset[LifecycleState]] = {
    S.UNCONFIGURED: frozenset({S.INACTIVE, S.ERROR, S.FINALIZED}),
    S.INACTIVE: frozenset({S.ACTIVE, S.ERROR, S.FINALIZED}),
    S.ACTIVE: frozenset({S.INACTIVE, S.ERROR}),  # (never finalized enabled: the safe stop first)
    S.ERROR: frozenset({S.INACTIVE, S.FINALIZED}),
    S.FINALIZED: frozenset(),
}


class LifecycleError(RuntimeError):
    """A transition the lifecycle does not allow (a bug, never the robot's fault)."""


class Lifecycle:
    """The current state, and whether the servos were enabled when a fault came (the safe
    stop is then due from ERROR)."""

    def __init__(self) -> None:
        self.state = LifecycleState.UNCONFIGURED
        self.enabled = False  # ACTIVE, or ERROR entered from ACTIVE: the servos have gains

    def to(self, new: LifecycleState) -> None:
        if new not in TRANSITIONS[self.state]:
            raise LifecycleError(f"lifecycle: {self.state} -> {new} is not a transition")
        if new is LifecycleState.ACTIVE:
            self.enabled = True
        elif new is not LifecycleState.ERROR:  # (an error keeps the servos as they were)
            self.enabled = False
        self.state = new
