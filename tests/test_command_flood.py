"""Commands under abuse, on real Zenoh sessions (loopback): the daemon's per-cycle drain is
bounded, a stop is honoured on the cycle it arrives whatever floods the other keys, and
rejections are logged a few a second with a summary, not one line per command."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from minihumanoid.runtime.bench.loop_bench import SCENARIO, bench_config
from minihumanoid.runtime.commands import RateLimiter, RejectionTally, RejectReason
from minihumanoid.runtime.daemon import COMMAND_CHANNEL_CAPACITY, Daemon
from minihumanoid.runtime.zenoh_link import command_key, open_session


def test_rejections_are_logged_in_full_up_to_a_burst_then_summed_up_per_reason() -> None:
    tally = RejectionTally(interval_s=1.0, burst=3)
    logged = [tally.add(RejectReason.NOT_JSON, f"bad {k}", 10.0 + 0.01 * k) for k in range(5)]
    assert logged == [True, True, True, False, False] and tally.total == 5
    assert tally.add(RejectReason.OUT_OF_RANGE, "vx: 9 m/s is outside [-0.3, 0.3]", 10.2) is False
    assert tally.summary(10.5) is None  # the window is not over
    assert tally.summary(11.0) == (
        "3 more command(s) rejected in 1.0 s: 2 not_json, 1 out_of_range "
        "(the last: vx: 9 m/s is outside [-0.3, 0.3])"
    )
    assert tally.summary(12.5) is None  # nothing more to say
    assert tally.add(RejectReason.NOT_JSON, "bad again", 12.6) is True  # a new window, a new burst


@pytest.fixture
def daemon(tmp_path):
    """The daemon with its Zenoh session and command subscriber open (virtual buses, no
    memory locking), and a second session that connects to it as a local process would."""
    path = tmp_path / "walk.toml"
    path.write_text(SCENARIO.format(duration=1.0))
    config = bench_config(250.0, False, path)
    config["commands"]["source"] = "zenoh"
    config["realtime"]["lock_memory"] = False
    d = Daemon(config)
    d.open()
    sender = open_session((), config["telemetry"]["listen"])
    # the sessions meet: the daemon's command subscription known to the sender (a fixed
    # wait is a guess on a loaded machine)
    prefix, robot = config["telemetry"]["key_prefix"], config.robot_name
    probe, deadline = (
        sender.declare_publisher(command_key(prefix, robot, "velocity")),
        time.monotonic() + 30.0,
    )
    while not probe.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.05)
    probe.undeclare()
    assert time.monotonic() < deadline, "the daemon's command subscription never reached the sender"
    yield d, sender
    sender.close()
    d.close()


def _put_until_queued(daemon: Daemon, sender, puts: list[tuple[str, bytes]]) -> None:  # noqa: ANN001
    """The puts, then a marker on another key the daemon's session also subscribes to: Zenoh
    delivers one link's puts in order, so once the marker is in, so is every command."""
    prefix, robot = daemon.config["telemetry"]["key_prefix"], daemon.config.robot_name
    arrived = threading.Event()
    probe = daemon.session.declare_subscriber("test-probe/done", lambda sample: arrived.set())
    try:
        for key, payload in puts:
            sender.put(command_key(prefix, robot, key), payload)
        deadline = time.monotonic() + 30.0
        while not arrived.is_set() and time.monotonic() < deadline:
            sender.put("test-probe/done", b"")  # again until the probe's subscription is known
            arrived.wait(0.1)
        assert arrived.is_set(), "the commands never arrived"
    finally:
        probe.undeclare()


def test_a_flood_is_drained_within_its_budget_and_a_stop_still_comes_through(daemon, caplog) -> None:
    d, sender = daemon
    budget = d.config["commands"]["max_per_cycle"]
    flood = [("velocity", b'{"vx": 9e999}'), ("height", b"not json"), ("bogus", b"{}")] * 30
    queued = COMMAND_CHANNEL_CAPACITY - 2
    _put_until_queued(d, sender, [*flood[:queued], ("mode", b'{"mode": "stop"}')])
    with caplog.at_level(logging.WARNING, logger="minihumanoid.daemon"):
        d._drain_commands()
        # the stop, last behind the flood, is honoured in this very cycle (its own channel)
        assert d.stop_reason == "stop command"
        # of the others at most the budget taken this cycle; the rest wait, none is lost
        assert 1 <= d.rejections.total <= budget
        drains = 1
        while d.rejections.total < queued and drains < 10 * queued:
            taken = d.rejections.total
            d._drain_commands()
            drains += 1
            assert d.rejections.total - taken <= budget  # (0: only the stop's copy, skipped)
    assert d.rejections.total == queued and drains >= queued / budget
    totals = d.rejections.totals
    assert totals[RejectReason.OUT_OF_RANGE] == totals[RejectReason.NOT_JSON] == queued // 3 + 1
    assert totals[RejectReason.UNKNOWN_COMMAND] == queued // 3
    logged = [r.getMessage() for r in caplog.records if "command_rejected" in r.getMessage()]
    assert len(logged) == d.rejections.burst  # a few lines, not sixty
    left = []  # what the general channel still holds: at most the stop's copy (cmd/* matches
    while (sample := d._subscriber.try_recv()) is not None:  # mode too; taken from its own channel)
        left.append(str(sample.key_expr).rsplit("/", 1)[-1])
    assert set(left) <= {"mode"}, left
    rest = queued - d.rejections.burst  # the window's summary names them
    assert d.rejections.summary(d.t_s() + 1.0).startswith(f"{rest} more command(s) rejected in 1.")


def test_an_oversized_command_is_refused_before_it_is_copied(daemon) -> None:
    d, sender = daemon
    _put_until_queued(d, sender, [("velocity", b"x" * 1_000_000), ("height", b'{"d_z": 0.26}')])
    d._drain_commands()
    assert d.rejections.total == d.rejections.totals[RejectReason.TOO_LARGE] == 1
    assert d._last_rejection.startswith("velocity: payload of 1000000 bytes is over the 4096-byte cap")
    assert d.command.height_m == pytest.approx(0.26)  # the next command, taken as usual


def test_a_safer_command_is_never_rate_limited(daemon) -> None:
    d, _ = daemon
    limit = d.limits.max_rate_hz
    d.rate_limiter = RateLimiter(0.1)  # (wall time: 10 s between two commands of a key, however slow)
    assert d.apply_command("height", b'{"d_z": 0.27}')
    assert not d.apply_command("height", b'{"d_z": 0.28}')  # faster than max_rate_hz: rejected
    assert d.command.height_m == pytest.approx(0.27)  # and it changed nothing
    assert d.apply_command("mode", b'{"mode": "walk"}')
    assert d.apply_command("mode", b'{"mode": "stand"}')  # at once after: stand is safer
    assert d.apply_command("mode", b'{"mode": "stop"}')
    assert d.stop_reason == "stop command" and limit > 0


def test_a_scenario_run_refuses_commands_but_takes_a_stop(tmp_path) -> None:
    path = tmp_path / "walk.toml"
    path.write_text(SCENARIO.format(duration=1.0))
    d = Daemon(bench_config(250.0, False, path))  # commands.source = scenario
    before = d.command
    assert not d.apply_command("velocity", b'{"vx": 0.1}')
    assert not d.apply_command("mode", b'{"mode": "walk"}')
    assert d.command == before and d.stop_reason is None
    assert d.rejections.totals[RejectReason.SCENARIO_PLAYS] == 2
    assert "plays a scenario" in d._last_rejection
    assert d.apply_command("mode", b'{"mode": "stop"}')
    assert d.stop_reason == "stop command"


def test_at_a_cycle_s_start_a_stop_is_taken_and_other_mode_commands_wait_in_order_for_its_slack(
    daemon,
) -> None:
    """The walking loop parses a mode command at the cycle's start only when it may stop or
    stand the robot; a walk (or a flood's garbage) waits, in order, for the slack's drain."""
    d, sender = daemon
    _put_until_queued(d, sender, [("mode", b'{"mode": "walk"}'), ("mode", b'{"mode": "dance"}')])
    before = d.command
    d._drain_mode()  # a cycle's start
    assert d.command == before and d.rejections.total == 0 and len(d._mode_taken) == 2  # not parsed
    d._drain_others(time.perf_counter_ns() + 10**9)  # its slack
    assert d.command.mode == "walk" and d.rejections.totals[RejectReason.BAD_MODE] == 1
    assert not d._mode_taken
    _put_until_queued(d, sender, [("mode", b'{"mode": "walk"}'), ("mode", b'{"mode": "stop"}')])
    d._drain_mode()  # the stop is honoured on this cycle, the walk before it taken in order
    assert d.stop_reason == "stop command" and not d._mode_taken
    _put_until_queued(d, sender, [("mode", b'{"mode": "\\u0073tand"}')])  # an escape spells stand
    d._drain_mode()
    assert not d._mode_taken  # parsed at once (and refused: the daemon is stopping)


def test_once_stopping_only_a_stop_is_taken(daemon) -> None:
    """After a stop (command, signal, the scenario's end) nothing can set the robot walking
    again while it settles and disables."""
    d, _ = daemon
    assert d.apply_command("mode", b'{"mode": "walk"}')
    assert d.apply_command("mode", b'{"mode": "stop"}')
    before = d.command
    assert not d.apply_command("mode", b'{"mode": "walk"}')
    assert not d.apply_command("velocity", b'{"vx": 0.1}')
    assert d.command == before and d.rejections.totals[RejectReason.STOPPING] == 2
    assert "is stopping (stop command)" in d._last_rejection
    assert d.apply_command("mode", b'{"mode": "stop"}')  # a stop again: taken


def test_a_cycle_without_slack_still_takes_one_command(daemon) -> None:
    """However long the cycles run, the drain takes at least one command each: nothing waits
    forever behind a cycle that leaves no slack."""
    d, sender = daemon
    _put_until_queued(d, sender, [("height", b'{"d_z": 0.27}'), ("height", b'{"d_z": 0.28}')])
    d._drain_others(time.perf_counter_ns() - 10**9, at_least=1)  # a deadline long past
    assert d.command.height_m == pytest.approx(0.27) and d.rejections.total == 0
    d._drain_others(time.perf_counter_ns() - 10**9)  # without at_least: none
    assert d.command.height_m == pytest.approx(0.27)


def test_a_stop_taken_ahead_of_the_deadline_is_honoured_and_the_cycle_start_keeps_it(daemon) -> None:
    # realtime.prewarm_us's wake-up takes the mode commands queued, as the cycle's start
    # does: the stop honoured from there, the cycle start then finding nothing new
    d, sender = daemon
    assert d.config["realtime"]["prewarm_us"] > 0  # (robot.toml's: the bench's configuration)
    _put_until_queued(d, sender, [("mode", b'{"mode": "stop"}')])
    d._take_ahead()
    assert d.stop_reason == "stop command"
    d._drain_mode()  # the cycle's start: nothing new, the stop stands
    assert d.stop_reason == "stop command" and d.rejections.total == 0
