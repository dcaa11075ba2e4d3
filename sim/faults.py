"""Faults the whole-body simulation can inject, to test the host's fault handling."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

FAULT_KINDS = ("servo_silent", "servo_error", "bus_flood", "imu_silent")
TARGETED_KINDS = ("servo_silent", "servo_error", "bus_flood")  # aimed at a joint or a bus (the IMU: none)
OVER_CURRENT = 0xA  # the Damiao state code servo_error reports by default


@dataclass(frozen=True)
class InjectedFault:
    """``kind`` from ``t_s`` on: a servo stops replying, a servo reports ``code``, a bus is
    flooded with malformed frames, the IMU stops. ``target``: the joint or the bus."""

    kind: str
    t_s: float
    target: str = ""
    code: int = OVER_CURRENT


def parse_fault(text: str) -> InjectedFault:
    """``KIND[:TARGET]@T`` (``servo_silent:left_knee@3``, ``imu_silent@2``) -> a fault."""
    spec, at, t_text = text.rpartition("@")
    if not at:
        raise ValueError(f"{text!r}: expected KIND[:TARGET]@SECONDS, e.g. servo_silent:left_knee@3")
    kind, _, target = spec.partition(":")
    if kind not in FAULT_KINDS:
        raise ValueError(f"{text!r}: unknown fault {kind!r}; known: {', '.join(FAULT_KINDS)}")
    try:
        t_s = float(t_text)
    except ValueError:
        raise ValueError(f"{text!r}: {t_text!r} is not a time in seconds") from None
    if not t_s >= 0.0 or t_s == float("inf"):
        raise ValueError(f"{text!r}: the time must be finite and >= 0")
    if kind in TARGETED_KINDS and not target:
        raise ValueError(f"{text!r}: {kind} needs a target ({'a joint' if kind != 'bus_flood' else 'a bus'})")
    if kind not in TARGETED_KINDS and (target or spec != kind):  # ('imu_silent:@1' too)
        raise ValueError(f"{text!r}: {kind} takes no target (give {kind}@SECONDS)")
    return InjectedFault(kind, t_s, target)


def target_problem(fault: InjectedFault, joint_names: Sequence[str], bus_names: Sequence[str]) -> str | None:
    """Why ``fault``'s target is none of the robot's (its joints, its buses), or None."""
    if fault.kind.startswith("servo") and fault.target not in joint_names:
        return f"fault {fault.kind}: unknown joint {fault.target!r}"
    if fault.kind == "bus_flood" and fault.target not in bus_names:
        return f"fault bus_flood: unknown bus {fault.target!r}; buses: {', '.join(bus_names)}"
    return None


def targets_problem(
    faults: Sequence[InjectedFault], joint_names: Sequence[str], bus_names: Sequence[str]
) -> str | None:
    """The first of ``faults`` whose target is none of the robot's, said (``target_problem``)."""
    return next((p for f in faults if (p := target_problem(f, joint_names, bus_names))), None)


def times_problem(faults: Sequence[InjectedFault], duration_s: float) -> str | None:
    """The first of ``faults`` injected after a run of ``duration_s`` ends, said (it would
    never fire), or None: as a scenario's pushes and stalls past its end are refused
    (``sim/scenarios.py``)."""
    for fault in faults:
        if fault.t_s > duration_s:
            return f"fault {fault.kind}: {fault.t_s:g} s is after the end (duration_s = {duration_s:g})"
    return None
