"""The walking pattern generator: footsteps, ZMP, a dynamically consistent COM, swing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from minihumanoid.controllers.gait import (
    GaitCommand,
    GaitParams,
    GaitPhase,
    Pose2,
    gait_advance,
    gait_reference,
    initial_state,
)
from minihumanoid.controllers.support import Support

DT = 0.004
PARAMS = GaitParams()


def _run(commands, seconds: float):  # noqa: ANN001, ANN202
    state = initial_state(PARAMS, 0.26)
    refs, states = [], []
    for k in range(round(seconds / DT)):
        cmd = commands(k * DT)
        ref = gait_reference(state, cmd, PARAMS, DT)
        refs.append(ref)
        states.append(state)
        state = gait_advance(state, ref, cmd, PARAMS, DT)
    return refs, states, state


def test_forward_walk_footsteps_speed_and_swing() -> None:
    refs, states, _ = _run(lambda t: GaitCommand(vx_m_s=0.1), 6.0)
    com = np.array([r.desired.position_m for r in refs])
    t = np.arange(len(refs)) * DT
    steady = (t > 2.0) & (t < 5.0)
    speed = (com[steady][-1, 0] - com[steady][0, 0]) / (t[steady][-1] - t[steady][0])
    assert speed == pytest.approx(0.1, rel=0.03)
    landed = sorted({round(s.left.x, 6) for s in states} | {round(s.right.x, 6) for s in states})
    steps = np.diff(landed)
    np.testing.assert_allclose(steps[steps > 1e-9], 0.05, atol=1e-9)  # vx T per step, alternating soles
    lift = np.array([max(r.left_sole_m[2], r.right_sole_m[2]) for r in refs])
    assert lift.max() == pytest.approx(PARAMS.swing_height_m, rel=1e-3)
    for r in refs:  # one sole on the ground at any time, both in double support
        assert min(r.left_sole_m[2], r.right_sole_m[2]) == 0.0
        if r.support == "double":
            assert r.left_sole_m[2] == r.right_sole_m[2] == 0.0


def test_reference_com_is_dynamically_consistent() -> None:
    """d ddx = zeta^2 (d x - d_x) at every cycle — walk start and command changes included —
    and the desired velocity never jumps (a re-plan moves the ZMP, not the COM)."""

    def commands(t: float) -> GaitCommand:
        return GaitCommand(vx_m_s=0.1 if t < 3.0 else -0.05, vy_m_s=0.0 if t < 2.0 else 0.03)

    refs, _, _ = _run(commands, 5.0)
    x = np.array([r.desired.position_m[:2] for r in refs])
    v = np.array([r.desired.velocity_m_s[:2] for r in refs])
    zmp = np.array([r.desired.zmp_m for r in refs])
    zeta = refs[0].desired.zeta_rad_s
    accel = np.diff(v, axis=0) / DT
    predicted = zeta * zeta * (x[:-1] - zmp[:-1])
    assert np.abs(accel - predicted).max() < 0.05 * np.abs(predicted).max()
    assert np.abs(accel).max() < 2.5  # m/s^2: no velocity step anywhere
    # and the velocity is the derivative of the position
    np.testing.assert_allclose(np.diff(x, axis=0) / DT, 0.5 * (v[1:] + v[:-1]), atol=2e-3)


def test_stopping_closes_the_stance_over_the_centre() -> None:
    refs, _, final = _run(lambda t: GaitCommand(vx_m_s=0.1) if t < 2.0 else GaitCommand(mode="stand"), 5.0)
    assert final.phase == "stand"
    assert final.left.x == pytest.approx(final.right.x) and final.left.y - final.right.y == pytest.approx(
        0.08
    )
    np.testing.assert_allclose(final.com_m[:2], [final.left.x, 0.0], atol=1e-3)
    assert not refs[-1].walking


def test_turning_and_sideward() -> None:
    _, _, turned = _run(lambda t: GaitCommand(yaw_rate_rad_s=0.2), 5.25)
    assert turned.left.yaw == pytest.approx(turned.right.yaw, abs=0.11)  # at most one step apart
    assert 0.5 * (turned.left.yaw + turned.right.yaw) == pytest.approx(0.2 * 4.75, abs=0.12)
    refs, _, _ = _run(lambda t: GaitCommand(vy_m_s=0.05), 5.0)
    for r in refs:  # the soles never cross or touch
        assert r.left_sole_m[1] - r.right_sole_m[1] > 0.06 - 1e-9


def test_swing_knee_bend_request_schedule() -> None:
    """The swing leg is asked to bend before lift-off, during the swing, and let go to land."""
    refs, states, _ = _run(lambda t: GaitCommand(vx_m_s=0.1), 3.0)
    release_from = 1.0 - PARAMS.swing_release
    for ref, state in zip(refs, states, strict=True):
        left, right = ref.knee_bend
        assert 0.0 <= left <= 1.0 and 0.0 <= right <= 1.0
        if state.phase == "single":
            swing, stance = (left, right) if state.support == "right" else (right, left)
            progress = state.cycle_in_phase / state.cycles_in_phase
            assert stance == 0.0
            assert swing == 1.0 if progress <= release_from else swing < 1.0
    bends = np.array([r.knee_bend for r in refs])
    ends = [i for i, st in enumerate(states[:-1]) if st.phase == "single" and states[i + 1].phase == "double"]
    assert ends and all(bends[i].max() < 0.01 for i in ends)  # let go by touchdown
    # continuous: no request appears or vanishes from one cycle to the next
    assert np.abs(np.diff(bends, axis=0)).max() <= 1.5 * DT / PARAMS.double_support_s + 1e-9


def test_stop_during_the_first_weight_shift_takes_no_step() -> None:
    refs, states, final = _run(
        lambda t: GaitCommand(vx_m_s=0.1) if t < 0.2 else GaitCommand(mode="stand"), 2.0
    )
    assert any(s.phase == "shift" for s in states) and final.phase == "stand"
    assert all(s.phase != "single" for s in states)  # no step in place
    assert max(max(r.left_sole_m[2], r.right_sole_m[2]) for r in refs) == 0.0  # no sole ever lifted
    np.testing.assert_allclose(final.com_m[:2], [0.0, 0.0], atol=2e-3)  # back over the centre


@pytest.mark.parametrize("bad", [{"mode": "run"}, {"height_m": -0.1}, {"vx_m_s": math.nan}])
def test_bad_commands_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        GaitCommand(**bad)


def test_a_command_beyond_the_step_limits_is_named_with_the_fraction_the_walk_keeps() -> None:
    """Sideways the leading sole's step carries 2 vy T: at T = 0.7 s (the whole-body
    preset's 0.3 s of double support) a 0.05 m/s command needs 0.07 m, beyond the 0.06 m
    limit. The generator clamps it and says so, and the walk keeps exactly that fraction."""
    from msgspec.structs import replace

    from minihumanoid.controllers.gait import step_limited

    slow = replace(PARAMS, double_support_s=0.3)
    cmd = GaitCommand(vy_m_s=0.05)
    assert step_limited(cmd, PARAMS) is None  # T = 0.5 s: 0.05 m, within
    message = step_limited(cmd, slow)
    assert message == "vy +0.050 needs 0.070 m a step, beyond gait.max_step_m[1] = 0.06: 86% of it"
    assert step_limited(GaitCommand(vy_m_s=0.05, mode="stand"), slow) is None
    state = initial_state(slow, 0.26)
    for k in range(round(12.0 / DT)):
        ref = gait_reference(state, cmd, slow, DT)
        state = gait_advance(state, ref, cmd, slow, DT)
        if k == round(4.0 / DT):
            y0 = state.frame.y
    walked = (state.frame.y - y0) / 8.0
    assert walked == pytest.approx(0.05 * 0.06 / 0.07, rel=0.1)  # the clamped speed, not the command
    assert step_limited(GaitCommand(vx_m_s=0.2, yaw_rate_rad_s=1.0), slow).count("; ") == 1  # both named


def _plan_afresh(state, cmd, params):  # noqa: ANN001, ANN202
    """The reference with the generator's memos and caches emptied first."""
    from minihumanoid.controllers import gait

    gait._preview.cache_clear()  # the memo in front of the cache too
    gait._preview_dcm.cache_clear()
    return gait_reference(state, cmd, params, DT)


def _assert_same_reference(ref, afresh, what: str) -> None:  # noqa: ANN001
    for name in ("left_sole_m", "right_sole_m"):
        np.testing.assert_array_equal(getattr(ref, name), getattr(afresh, name), err_msg=f"{what} {name}")
    for name in ("position_m", "velocity_m_s", "zmp_m"):
        got, want = getattr(ref.desired, name), getattr(afresh.desired, name)
        np.testing.assert_array_equal(got, want, err_msg=f"{what} {name}")


def test_the_per_phase_memos_give_what_planning_afresh_gives() -> None:
    """The preview and its DCM are remembered through a phase (the last call's arguments,
    compared): every reference of two walks stepped in turn (the second with a shorter
    preview), with command, height and phase changes, is the one planned afresh; and a
    state that differs from the last planned in any one of the preview's arguments is
    planned for itself."""
    from dataclasses import replace

    def commands(t: float) -> GaitCommand:
        if t < 1.5:
            return GaitCommand(vx_m_s=0.1)
        if t < 3.0:
            return GaitCommand(vx_m_s=0.05, vy_m_s=0.02, yaw_rate_rad_s=0.2, height_m=0.25)
        return GaitCommand(height_m=0.25) if t < 4.0 else GaitCommand(mode="stand", height_m=0.25)

    walkers = [GaitParams(height_rate_m_s=0.05), GaitParams(height_rate_m_s=0.05, preview_steps=2)]
    states = [initial_state(params, 0.26) for params in walkers]
    phases, zetas, probed = set(), set(), 0
    for k in range(round(5.0 / DT)):
        cmd = commands(k * DT)
        for w, params in enumerate(walkers):  # each call follows the other walker's
            state = states[w]
            ref = gait_reference(state, cmd, params, DT)
            _assert_same_reference(ref, _plan_afresh(state, cmd, params), f"walker {w} cycle {k}")
            phases.add(state.phase)
            zetas.add(ref.desired.zeta_rad_s)
            states[w] = gait_advance(state, ref, cmd, params, DT)
        state, params = states[0], walkers[0]
        if k % 50 == 25 and state.phase in (GaitPhase.SINGLE, GaitPhase.DOUBLE, GaitPhase.SHIFT):
            moved = Pose2(state.left.x + 0.01, state.left.y, state.left.yaw)
            single_or_not = {True: GaitPhase.DOUBLE, False: GaitPhase.SINGLE}
            other_side = {Support.LEFT: Support.RIGHT, Support.RIGHT: Support.LEFT}
            variants = {  # each one argument of the preview apart from the state just planned
                "single": replace(state, phase=single_or_not[state.phase == GaitPhase.SINGLE]),
                "support": replace(state, support=other_side[state.support]),
                "left": replace(state, left=moved),
                "right": replace(state, right=moved),
                "frame": replace(state, frame=moved),
                "closing": replace(state, closing=not state.closing),
                "swing_target": replace(state, swing_target=moved),
            }
            for name, variant in variants.items():
                gait_reference(state, cmd, params, DT)  # the memo holds this state's plan
                got = gait_reference(variant, cmd, params, DT)
                _assert_same_reference(got, _plan_afresh(variant, cmd, params), f"{name} at cycle {k}")
                probed += 1
            gait_reference(state, cmd, params, DT)
            faster = replace(cmd, vx_m_s=cmd.vx_m_s + 0.02)
            _assert_same_reference(
                gait_reference(state, faster, params, DT), _plan_afresh(state, faster, params), "cmd"
            )
    assert len(phases) == 5 and len(zetas) > 10 and probed > 50  # every phase, the pendulum moving


def _assert_identical(ref, compiled, what: str) -> None:  # noqa: ANN001
    """Every field of two references the same, to the bit (arrays by their bytes)."""
    for name in ("left_sole_m", "right_sole_m"):
        assert getattr(ref, name).tobytes() == getattr(compiled, name).tobytes(), f"{what} {name}"
    for name in ("position_m", "velocity_m_s", "zmp_m"):
        assert getattr(ref.desired, name).tobytes() == getattr(compiled.desired, name).tobytes(), (
            f"{what} {name}"
        )
    for name in (
        "left_yaw_rad",
        "right_yaw_rad",
        "support",
        "torso_yaw_rad",
        "walking",
        "knee_bend",
        "footstep",
    ):
        got, want = getattr(compiled, name), getattr(ref, name)
        assert type(got) is type(want) and got == want, f"{what} {name}: {got!r} against {want!r}"
    assert compiled.desired.zeta_rad_s == ref.desired.zeta_rad_s, what


@pytest.mark.parametrize(
    "params",
    [
        GaitParams(),
        GaitParams(height_rate_m_s=0.05, height_ceiling_m=0.27, preview_steps=1),
        GaitParams(swing_release=0.1, dcm_gain=0.0, preview_steps=7, planning_height_m=(0.22, 0.28)),
    ],
    ids=["default", "rate-ceiling-short-preview", "release-no-dcm-gain-long-preview"],
)
def test_the_compiled_evaluation_is_gait_reference_to_the_bit(params: GaitParams) -> None:
    """``gait_compiled`` (the per-cycle evaluation in C over a per-phase plan) against
    ``gait_reference``: every reference of a walk through every phase — a start, turns,
    sideways steps, height changes beyond reach, a stop that closes, a restart — the same
    to the bit; and a state one plan argument apart from the last planned is evaluated for
    itself (the compiled plan is rewritten, not reused); the next state's pendulum, as
    ``gait_advance`` integrates it, also to the bit."""
    from dataclasses import replace

    from minihumanoid.controllers.gait_compiled import gait_evaluator

    evaluator = gait_evaluator(params)
    assert evaluator is not None  # (CI has a compiler)

    def commands(t: float) -> GaitCommand:
        if t < 1.5:
            return GaitCommand(vx_m_s=0.1, height_m=0.3)
        if t < 3.0:
            return GaitCommand(vx_m_s=-0.05, vy_m_s=-0.02, yaw_rate_rad_s=-0.3, height_m=0.24)
        if t < 4.5:
            return GaitCommand(mode="stand", height_m=0.26)
        return GaitCommand(vy_m_s=0.03, yaw_rate_rad_s=0.2, height_m=0.5)

    state = initial_state(params, 0.26)
    phases, probed = set(), 0
    for k in range(round(6.5 / DT)):
        cmd = commands(k * DT)
        ref = gait_reference(state, cmd, params, DT)
        _assert_identical(ref, evaluator.reference(state, cmd, DT), f"cycle {k} ({state.phase})")
        phases.add(state.phase)
        if k % 40 == 20:
            moved = Pose2(state.left.x + 0.01, state.left.y - 0.002, state.left.yaw + 0.05)
            variants = [
                replace(state, left=moved),
                replace(state, right=moved),
                replace(state, swing_target=moved if state.swing_target is None else None),
                replace(state, cycles_in_phase=state.cycles_in_phase + 3),
                replace(state, closing=not state.closing),
            ]
            if state.support != Support.DOUBLE:
                other = Support.LEFT if state.support == Support.RIGHT else Support.RIGHT
                variants.append(replace(state, support=other))
            for variant in variants:
                evaluator.reference(state, cmd, DT)  # the plan of this state, written
                want = gait_reference(variant, cmd, params, DT)
                _assert_identical(want, evaluator.reference(variant, cmd, DT), f"variant at cycle {k}")
                probed += 1
        compiled = evaluator.reference(state, cmd, DT)
        pendulum = evaluator.pendulum(state, compiled, DT)
        assert pendulum is not None and evaluator.pendulum(state, ref, DT) is None  # (not its own)
        moved, moved_compiled = (
            gait_advance(state, ref, cmd, params, DT),
            gait_advance(state, compiled, cmd, params, DT, pendulum),
        )
        for name in ("com_m", "xi_m"):
            assert getattr(moved, name).tobytes() == getattr(moved_compiled, name).tobytes(), (
                f"cycle {k} {name}"
            )
        assert moved.__dict__.keys() == moved_compiled.__dict__.keys()
        state = moved
    assert phases == set(GaitPhase) and probed > 100


def test_without_a_compiler_the_generator_evaluates_in_python(monkeypatch, tmp_path) -> None:  # noqa: ANN001
    """No compiler: a warning says so once and the controller plans with ``gait_reference``."""
    from minihumanoid.controllers import gait_compiled

    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    gait_compiled.library.cache_clear()
    try:
        with pytest.warns(gait_compiled.GaitFallbackWarning, match="no C compiler"):
            assert gait_compiled.gait_evaluator(PARAMS) is None
    finally:
        monkeypatch.undo()
        gait_compiled.library.cache_clear()
    assert gait_compiled.gait_evaluator(PARAMS) is not None


def test_a_walk_records_the_same_with_the_compiled_generator_or_without(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    """fig6's walk at the limit and fig10's whole body, each run with the compiled
    evaluation and with ``gait.py`` alone: every recorded message the same, bit for bit."""
    from dataclasses import replace

    from minihumanoid.controllers import controller
    from minihumanoid.runtime.lockstep import run_scenario
    from minihumanoid.runtime.telemetry.recording import read_recording
    from minihumanoid.sim.scenarios import BUILTIN

    for name, seconds in (("fig6", 4.0), ("fig10", 2.0)):
        scenario = replace(BUILTIN[name], duration_s=seconds)
        compiled = run_scenario(scenario, tmp_path / f"{name}-compiled.mcap")
        with monkeypatch.context() as patch:
            patch.setattr(controller, "gait_evaluator", lambda params: None)
            python = run_scenario(scenario, tmp_path / f"{name}-python.mcap")
        assert compiled.fault is None and python.fault is None
        recordings = [read_recording(tmp_path / f"{name}-{kind}.mcap") for kind in ("compiled", "python")]
        for topic in ("joints", "com", "feet", "command"):  # (not "ik": it says how long a solve took)
            assert recordings[0].raw[topic] == recordings[1].raw[topic], (name, topic)
        assert len(recordings[0].raw["joints"]) == compiled.cycles > 100
