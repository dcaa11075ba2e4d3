"""The daemon's lifecycle state machine (runtime/lifecycle.py): the paths a run takes, and
a transition it does not allow refused."""

from __future__ import annotations

import pytest

from minihumanoid.runtime.lifecycle import Lifecycle, LifecycleError, LifecycleState

S = LifecycleState


def walk(*states: LifecycleState) -> Lifecycle:
    lifecycle = Lifecycle()
    for state in states:
        lifecycle.to(state)
    return lifecycle


def test_a_walk_then_a_stop_ends_finalized_with_the_servos_disabled() -> None:
    lifecycle = walk(S.INACTIVE, S.ACTIVE)
    assert lifecycle.enabled
    lifecycle.to(S.INACTIVE)  # the safe stop
    lifecycle.to(S.FINALIZED)
    assert lifecycle.state is S.FINALIZED and not lifecycle.enabled


def test_a_fault_while_active_keeps_the_safe_stop_due_until_it_is_done() -> None:
    lifecycle = walk(S.INACTIVE, S.ACTIVE, S.ERROR)
    assert lifecycle.enabled  # the servos still have gains: the safe stop must follow
    lifecycle.to(S.INACTIVE)
    assert not lifecycle.enabled
    lifecycle.to(S.FINALIZED)


def test_a_fault_before_enable_needs_no_safe_stop() -> None:
    for before in ((), (S.INACTIVE,)):
        lifecycle = walk(*before, S.ERROR)
        assert not lifecycle.enabled
        lifecycle.to(S.FINALIZED)


@pytest.mark.parametrize(
    ("path", "bad"),
    [
        ((S.INACTIVE, S.ACTIVE), S.FINALIZED),  # never closed with the servos enabled
        ((), S.ACTIVE),  # never enabled before every servo answered
        ((S.INACTIVE, S.FINALIZED), S.INACTIVE),  # nothing after the end
    ],
)
def test_a_transition_outside_the_table_is_refused(path, bad) -> None:
    lifecycle = walk(*path)
    with pytest.raises(LifecycleError, match=f"lifecycle: {lifecycle.state} -> {bad} is not a transition"):
        lifecycle.to(bad)
    assert lifecycle.state is (path[-1] if path else S.UNCONFIGURED)  # unchanged
