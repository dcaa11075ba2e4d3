"""The loop's clock and its timing statistics (DESIGN §10).

``LoopClock`` waits for absolute deadlines ``start + k * period`` (``time.sleep`` is
``clock_nanosleep`` on CLOCK_MONOTONIC); a cycle that ends past the next deadline is an
overrun, and the deadlines it missed are skipped rather than run back to back.
``TimingStats`` keeps the last N cycles in preallocated arrays (no per-cycle allocation):
lateness (cycle start after its deadline), period (start to start), execution time of each
phase, with percentiles on demand.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

# the prewarm's lead beyond its cost's running 98th percentile: room for the wake-up's own
# lateness (p99 ~60 us here without SCHED_FIFO) and the cost's scatter, so that it seldom
# ends past the deadline; the running percentile's step: up 49 us a prewarm that cost more,
# down 1 us one that cost less (a dearer prewarm is followed within a few periods, a
# cheaper one by 250 us a second at 250 Hz; one slow prewarm moves it one step, not to it)
PREWARM_MARGIN_NS = 150_000
PREWARM_STEP_NS = 50_000


class LoopClock:
    """Absolute deadlines at ``rate_hz``. ``catch_up``: run up to that many missed deadlines
    back to back before skipping the rest (a simulation keeping up with the wall clock
    without taking every CPU it can when it cannot). ``now_ns`` and ``sleep_s`` are the
    clock and the sleep (CLOCK_MONOTONIC by default); a test passes its own to drive time.
    ``spin_ns``: the last this long before each deadline is spent polling the clock instead
    of asleep (for a loop with a CPU of its own: it wakes on time and with its caches warm,
    rather than a scheduler's wake-up latency late); 0: sleep all the way. ``prewarm_ns``:
    ``prewarm`` (set by the loop) is called at most this long before each deadline, then
    the wait goes on — a throwaway run of the cycle's work that brings its code and data
    back into the caches (docs/realtime.md, "Prewarming the caches"); 0: never. Its lead
    follows what it costs (``prewarm_lead_ns``: its recent 98th percentile and
    PREWARM_MARGIN_NS), so that it ends shortly before the deadline: the other processes of
    the machine evict the caches again in the time left between the two."""

    def __init__(
        self,
        rate_hz: float,
        catch_up: int = 0,
        now_ns: Callable[[], int] = time.monotonic_ns,
        sleep_s: Callable[[float], None] = time.sleep,
        spin_ns: int = 0,
        prewarm_ns: int = 0,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"loop rate must be positive, got {rate_hz} Hz")
        self.catch_up = catch_up
        self.period_ns = int(round(1e9 / rate_hz))
        if not 0 <= spin_ns < self.period_ns:
            raise ValueError(f"spin {spin_ns * 1e-3:g} us must be within [0, {self.period_ns * 1e-3:g}) us")
        self.spin_ns = spin_ns
        if not 0 <= prewarm_ns < self.period_ns:
            period_us = self.period_ns * 1e-3
            raise ValueError(f"prewarm {prewarm_ns * 1e-3:g} us must be within [0, {period_us:g}) us")
        self.prewarm_ns = prewarm_ns
        # the prewarm's cost, a running 98th percentile (from the most lead down: the first
        # prewarms take all of it)
        self._prewarm_cost_ns = max(prewarm_ns - PREWARM_MARGIN_NS, 0)
        self.prewarm: Callable[[], None] | None = None
        self.prewarms = 0  # prewarm calls made
        self.prewarms_skipped = 0  # wake-ups too late for one (less than half its lead left)
        self.prewarms_late = 0  # ones that ended past their deadline
        self.prewarm_error: Exception | None = None  # what stopped the prewarm, once
        self.prewarm_spent_ns = 0  # their time, all together
        self._now_ns = now_ns
        self._sleep_s = sleep_s
        self.deadline_ns = now_ns()
        self.overruns = 0
        self.consecutive_overruns = 0
        self.skipped = 0  # deadlines skipped after overruns

    def restart(self) -> None:
        """Deadlines from now on (after set-up work that was not part of the loop)."""
        self.deadline_ns = self._now_ns()
        self.consecutive_overruns = 0

    def wait(self, idle: Callable[[float], None] | None = None) -> int:
        """Sleep until the next deadline; returns the lateness of the wake-up in ns.
        ``idle(timeout_s)``, when given, is called instead of sleeping until the deadline
        has come: it waits for something to do (at most ``timeout_s``) and does it."""
        self.deadline_ns += self.period_ns
        now = self._now_ns()
        if now < self.deadline_ns:
            if idle is None:
                if self.prewarm is not None and self.prewarm_ns:
                    now = self._prewarm(now)
                if (asleep_ns := self.deadline_ns - now - self.spin_ns) > 0:
                    self._sleep_s(asleep_ns * 1e-9)
                while self.spin_ns and self._now_ns() < self.deadline_ns:
                    pass
            else:
                while (left_ns := self.deadline_ns - self._now_ns()) > 0:
                    idle(left_ns * 1e-9)
            self.consecutive_overruns = 0
        else:  # the last cycle ran past this deadline
            self.overruns += 1
            self.consecutive_overruns += 1
            missed = int((now - self.deadline_ns) // self.period_ns) - self.catch_up
            if missed > 0:  # never run (more than catch_up) missed cycles back to back
                self.skipped += missed
                self.deadline_ns += missed * self.period_ns
        return self._now_ns() - self.deadline_ns

    @property
    def prewarm_lead_ns(self) -> int:
        """How long before the deadline the prewarm is called: its cost's running 98th
        percentile and PREWARM_MARGIN_NS, at most ``prewarm_ns``."""
        return min(self.prewarm_ns, self._prewarm_cost_ns + PREWARM_MARGIN_NS)

    def _prewarm(self, now: int) -> int:
        """Sleep until ``prewarm_lead_ns`` before the deadline and call ``prewarm``; skipped
        when less than half of that lead is left, before the sleep or after it (a late
        wake-up: it would delay the cycle it is for). One that ends past the deadline is
        counted (``prewarms_late``; the cycle's lateness says by how much). One that raises
        is not the loop's end: the prewarm stops, its error kept in ``prewarm_error`` for
        the loop to report. Returns the clock after it."""
        lead_ns = self.prewarm_lead_ns
        if (left_ns := self.deadline_ns - now) > lead_ns:
            self._sleep_s((left_ns - lead_ns) * 1e-9)
            now = self._now_ns()
        if self.deadline_ns - now < lead_ns // 2:
            self.prewarms_skipped += 1
            return now
        prewarm, started = self.prewarm, now
        try:
            prewarm()
        except Exception as exc:  # noqa: BLE001 (a throwaway computation: never the walk's end)
            self.prewarm, self.prewarm_error = None, exc
        now = self._now_ns()
        self.prewarms += 1
        self.prewarm_spent_ns += now - started
        self.prewarms_late += now > self.deadline_ns
        # the running quantile (frugal streaming): up by most of a step when it cost more,
        # down by the rest when less, so it settles where 2 % cost more
        if now - started > self._prewarm_cost_ns:  # (never past the most lead: a run of
            # prewarms dearer than it would take as long to come back down)
            ceiling_ns = max(self.prewarm_ns - PREWARM_MARGIN_NS, 0)
            self._prewarm_cost_ns = min(self._prewarm_cost_ns + PREWARM_STEP_NS * 98 // 100, ceiling_ns)
        else:
            self._prewarm_cost_ns = max(self._prewarm_cost_ns - PREWARM_STEP_NS * 2 // 100, 0)
        return now

    def remaining_ns(self) -> int:
        """Time left until the next deadline."""
        return self.deadline_ns + self.period_ns - self._now_ns()


@dataclass(frozen=True)
class Percentiles:
    p50: float
    p99: float
    max: float

    def as_dict(self) -> dict[str, float]:
        return {"p50": self.p50, "p99": self.p99, "max": self.max}


class TimingStats:
    """Ring buffers of the last ``capacity`` cycles."""

    def __init__(self, phases: Sequence[str], capacity: int) -> None:
        self.phases = tuple(phases)
        self.capacity = capacity
        self.lateness_us = np.zeros(capacity)
        self.period_us = np.zeros(capacity)
        self.phase_us = np.zeros((capacity, len(self.phases)))
        self.total_us = np.zeros(capacity)
        self.can_us = np.zeros(capacity)  # of the total, inside python-can's send and recv
        self.slack_us = np.zeros(capacity)  # after the cycle's work, in its slack (not in total)
        self.count = 0
        self._last_start_ns: int | None = None

    def add(
        self, start_ns: int, lateness_ns: int, phase_ns: Sequence[int], can_ns: int = 0, slack_ns: int = 0
    ) -> None:
        """One cycle: its start (monotonic ns), wake-up lateness, per-phase durations, the
        time of them spent inside python-can's send and recv, and the work done after the
        cycle in its slack (the previous cycle's, as the loop measures it)."""
        i = self.count % self.capacity
        self.lateness_us[i] = lateness_ns * 1e-3
        self.period_us[i] = 0.0 if self._last_start_ns is None else (start_ns - self._last_start_ns) * 1e-3
        row = self.phase_us[i]
        row[:] = phase_ns
        row *= 1e-3
        self.total_us[i] = row.sum()
        self.can_us[i] = can_ns * 1e-3
        self.slack_us[i] = slack_ns * 1e-3
        self._last_start_ns = start_ns
        self.count += 1

    def _window(self, values: np.ndarray) -> np.ndarray:
        return values[: min(self.count, self.capacity)]

    @staticmethod
    def percentiles(values: np.ndarray) -> Percentiles:
        """p50, p99 and max of ``values`` (zeros when empty)."""
        if len(values) == 0:
            return Percentiles(0.0, 0.0, 0.0)
        p50, p99 = np.percentile(values, [50, 99])
        return Percentiles(float(p50), float(p99), float(values.max()))

    def summary(self) -> dict[str, dict[str, float]]:
        """Percentiles (µs) of lateness, period (after the first cycle), each phase, total;
        and the first cycle's total and compute (µs: 0 once the ring has wrapped)."""
        periods = self._window(self.period_us)
        out = {
            # the first cycle, which pays whatever first-use cost is left (DESIGN §10: none)
            "first_cycle_us": {
                "total": float(self.total_us[0]) if 0 < self.count <= self.capacity else 0.0,
                "compute": float(self.total_us[0] - self.can_us[0])
                if 0 < self.count <= self.capacity
                else 0.0,
            },
            "lateness_us": self.percentiles(self._window(self.lateness_us)).as_dict(),
            "period_us": self.percentiles(periods[periods > 0]).as_dict(),
            "total_us": self.percentiles(self._window(self.total_us)).as_dict(),
            "python_can_us": self.percentiles(self._window(self.can_us)).as_dict(),
            "slack_us": self.percentiles(self._window(self.slack_us)).as_dict(),
            # the compute targets' measure: the whole cycle but python-can's own calls
            "compute_us": self.percentiles(self._window(self.total_us) - self._window(self.can_us)).as_dict(),
        }
        window = self._window(self.phase_us)
        for k, name in enumerate(self.phases):
            out[f"{name}_us"] = self.percentiles(window[:, k]).as_dict()
        return out
