"""Walking pattern generator (DESIGN §7): commands -> footsteps, reference ZMP, a
dynamically consistent reference COM and swing-sole trajectories.

Commands are ``vx``, ``vy`` (m/s, in the walking frame), ``yaw_rate`` (rad/s) and the COM
height ``d_z``; ``mode`` is ``walk`` or ``stand``. Walking is a sequence of steps, each a
single-support phase (one sole swings to its next footstep) and a double-support phase
(the ZMP moves from the old support sole to the new one); it starts with a weight shift
and ends with a closing step that puts the soles side by side again.

Footsteps: a walking frame ``F`` advances by ``(vx T, yaw_rate T)`` per step (T = one
step's duration, composed in F's own axes) and sideways by ``2 vy T`` on the steps of the
leading sole; the swing sole of step k lands at ``F_k (+) (0, +-W/2)``. The ZMP reference
is piecewise linear: constant at the support sole's centre in single support, linear
between the soles in double support.

The COM reference is the linear inverted pendulum's at height ``d_z`` (clamped to the
reachable range; zeta = sqrt(g/d_z)) through its divergent component of motion
``xi = x + dx / zeta`` (Englsberger et al.): the plan's ``xi`` is found by backward
recursion over the planned ZMP segments (a few steps ahead, ending at rest); the
generator's own ``xi`` tracks it through the reference ZMP and the COM follows
``dx = zeta (xi - x)``, both integrated exactly over each cycle with the ZMP held, so
``ddx = zeta^2 (x - p_Z)`` holds at every cycle, plan changes included — the reference
is dynamically consistent. Everything is advanced in whole
control cycles (durations are integer cycle counts), so it is deterministic.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from minihumanoid.controllers.com_zmp import ComDesired, pendulum_zeta
from minihumanoid.controllers.frozen import quick_init
from minihumanoid.controllers.params import GaitParams
from minihumanoid.controllers.support import Support

MODES = ("walk", "stand")


class GaitPhase(StrEnum):
    """The generator's phases, in walking order (a str: recorded as its value)."""

    STAND = "stand"  # both soles down, the COM at the stance centre
    SHIFT = "shift"  # the first weight transfer onto the first support sole
    SINGLE = "single"  # one sole swings to its next footstep
    DOUBLE = "double"  # both down, the ZMP crossing to the new support sole
    CLOSE = "close"  # the last step closed: back to the stance centre


@dataclass(frozen=True)
class GaitCommand:
    """What the walk should do now."""

    vx_m_s: float = 0.0
    vy_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    height_m: float = 0.26  # d_z
    mode: str = "walk"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be 'walk' or 'stand', got {self.mode!r}")
        for name in ("vx_m_s", "vy_m_s", "yaw_rate_rad_s", "height_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"command {name} must be finite")
        if not self.height_m > 0.0:
            raise ValueError(f"command height must be > 0, got {self.height_m}")


@dataclass(frozen=True)
class Pose2:
    """A planar pose on the ground: x, y (m) and yaw (rad)."""

    x: float
    y: float
    yaw: float

    def compose(self, dx: float, dy: float, dyaw: float = 0.0) -> Pose2:
        """This pose moved by (dx, dy) in its own axes, then turned by dyaw."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2(self.x + c * dx - s * dy, self.y + s * dx + c * dy, self.yaw + dyaw)


@dataclass(frozen=True)
class GaitState:
    """The generator's state between cycles (explicit, immutable)."""

    phase: GaitPhase
    cycle_in_phase: int
    cycles_in_phase: int
    frame: Pose2  # walking frame of the latest planned footstep
    left: Pose2  # sole poses (planted, or the swing's start)
    right: Pose2
    support: Support  # single support: the stance side; shift/double: the side the load moves
    # to; close: the side it leaves; stand: 'double'
    swing_target: Pose2 | None
    com_m: np.ndarray  # desired COM position
    xi_m: np.ndarray  # the generator's DCM xi = x + dx / zeta (x, y)
    zeta_rad_s: float  # the pendulum xi_m belongs to
    closing: bool  # the step in progress is the closing one


@quick_init
@dataclass(frozen=True)
class GaitReference:
    """The generator's output for one cycle."""

    left_sole_m: np.ndarray
    left_yaw_rad: float
    right_sole_m: np.ndarray
    right_yaw_rad: float
    support: Support
    desired: ComDesired
    torso_yaw_rad: float
    walking: bool
    knee_bend: tuple[float, float]  # (left, right) in [0, 1]: how strongly a bent knee is asked
    footstep: Pose2 | None = None  # where the swing sole of the step in progress lands (planned)


def initial_state(params: GaitParams, height_m: float, center: Pose2 | None = None) -> GaitState:
    """Standing at the stance centre, soles at +-W/2, COM above the centre."""
    center = center or Pose2(0.0, 0.0, 0.0)
    half = params.stance_width_m / 2
    return GaitState(
        phase=GaitPhase.STAND,
        cycle_in_phase=0,
        cycles_in_phase=1,
        frame=center,
        left=center.compose(0.0, half),
        right=center.compose(0.0, -half),
        support=Support.DOUBLE,
        swing_target=None,
        com_m=np.array([center.x, center.y, height_m]),
        xi_m=np.array([center.x, center.y]),
        zeta_rad_s=pendulum_zeta(height_m),
        closing=False,
    )


def _cycles(duration_s: float, dt_s: float) -> int:
    return max(1, round(duration_s / dt_s))


def _enter(
    state: GaitState, phase: GaitPhase, duration_s: float, dt_s: float, **changes: object
) -> GaitState:
    """The state at the first cycle of ``phase`` (lasting ``duration_s``)."""
    return replace(state, phase=phase, cycle_in_phase=0, cycles_in_phase=_cycles(duration_s, dt_s), **changes)


def _walking(cmd: GaitCommand) -> bool:
    return cmd.mode == "walk"


def _first_support(cmd: GaitCommand) -> Support:
    """The sole that carries the first step: the one away from where the walk goes first."""
    if cmd.vy_m_s < 0.0 or (cmd.vy_m_s == 0.0 and cmd.yaw_rate_rad_s < 0.0):
        return Support.LEFT  # the right sole moves first
    return Support.RIGHT


def _other(side: Support) -> Support:
    return Support.RIGHT if side == Support.LEFT else Support.LEFT


def _clamp(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)


def step_limited(cmd: GaitCommand, params: GaitParams) -> str | None:
    """Why a walk of ``cmd`` goes slower than it asks — the step it needs on an axis beyond
    ``max_step_m`` / ``max_step_yaw_rad`` (``_advance_frame`` clamps it), with the fraction of
    the command left — or None. Sideways the leading sole's step carries two steps' worth."""
    if not _walking(cmd):
        return None
    t = params.step_s
    max_x, max_y = params.max_step_m
    axes = (
        ("vx", cmd.vx_m_s, abs(cmd.vx_m_s) * t, max_x, "m", "gait.max_step_m[0]"),
        ("vy", cmd.vy_m_s, 2.0 * abs(cmd.vy_m_s) * t, max_y, "m", "gait.max_step_m[1]"),
        (
            "yaw rate",
            cmd.yaw_rate_rad_s,
            abs(cmd.yaw_rate_rad_s) * t,
            params.max_step_yaw_rad,
            "rad",
            "gait.max_step_yaw_rad",
        ),
    )
    limited = [
        f"{name} {value:+.3f} needs {needed:.3f} {unit} a step, beyond {key} = {limit:g}: "
        f"{limit / needed:.0%} of it"
        for name, value, needed, limit, unit, key in axes
        if needed > limit + 1e-12
    ]
    return "; ".join(limited) if limited else None


def _advance_frame(frame: Pose2, cmd: GaitCommand, params: GaitParams, swing: str) -> Pose2:
    """The walking frame after the step of ``swing``. Sideways, only the leading sole's
    steps move the frame (by two steps' worth): the trailing sole then closes to the
    nominal width, so the soles never come closer than W."""
    t = params.step_s
    max_x, max_y = params.max_step_m
    dx = _clamp(cmd.vx_m_s * t, max_x)
    leading = Support.LEFT if cmd.vy_m_s > 0 else Support.RIGHT
    dy = _clamp(2.0 * cmd.vy_m_s * t, max_y) if swing == leading else 0.0
    dyaw = _clamp(cmd.yaw_rate_rad_s * t, params.max_step_yaw_rad)
    # translate at the middle of the turn, so a turning walk stays on its arc
    return frame.compose(0.0, 0.0, dyaw / 2).compose(dx, dy, dyaw / 2)


def _footstep(frame: Pose2, side: Support, params: GaitParams) -> Pose2:
    half = params.stance_width_m / 2
    return frame.compose(0.0, half if side == Support.LEFT else -half)


def _sole(state: GaitState, side: Support) -> Pose2:
    return state.left if side == Support.LEFT else state.right


def _centre(a: Pose2, b: Pose2) -> tuple[float, float]:
    return (0.5 * (a.x + b.x), 0.5 * (a.y + b.y))


@quick_init
@dataclass(frozen=True)
class _Segment:
    """A piece of the ZMP plan: from ``start`` to ``end`` (x, y) linearly over ``duration_s``."""

    duration_s: float
    start: tuple[float, float]
    end: tuple[float, float]


def _plan_step(
    frame: Pose2,
    swing: str,
    closing: bool,
    cmd: GaitCommand,
    params: GaitParams,
    swing_from: Pose2 | None = None,
) -> tuple[Pose2, Pose2, bool] | None:
    """What follows a weight transfer: the next step as (frame, swing target, closing), or
    None when the step that just landed closed the walk. Shared by the state machine and
    the ZMP planner, so the plan is what will happen."""
    if closing:
        return None
    if _walking(cmd):
        frame = _advance_frame(frame, cmd, params, swing)
        return frame, _footstep(frame, swing, params), False
    target = _footstep(frame, swing, params)
    if swing_from is not None and math.dist((target.x, target.y), (swing_from.x, swing_from.y)) < 1e-9:
        return None  # already side by side (e.g. stopped during the first weight shift)
    return frame, target, True  # closing step: soles side by side


def _xy(pose: Pose2) -> tuple[float, float]:
    return (pose.x, pose.y)


def _zmp_plan(
    state: GaitState, cmd: GaitCommand, params: GaitParams, dt_s: float
) -> tuple[tuple[float, float], _Segment | None, tuple[_Segment, ...]]:
    """The ZMP now (x, y), the rest of the current phase's segment, and the preview after it."""
    if state.phase == GaitPhase.STAND:
        return _centre(state.left, state.right), None, ()
    progress = state.cycle_in_phase / state.cycles_in_phase
    remaining_s = (state.cycles_in_phase - state.cycle_in_phase) * dt_s
    sole = _sole(state, state.support)
    if state.phase == GaitPhase.CLOSE:
        start, end = _xy(sole), _centre(state.left, state.right)
    elif state.phase == GaitPhase.SINGLE:
        start = end = _xy(sole)
    else:  # shift or double: the load moves onto sole[support]
        start = (
            _centre(state.left, state.right)
            if state.phase == GaitPhase.SHIFT
            else _xy(_sole(state, _other(state.support)))
        )
        end = _xy(sole)
    now = (start[0] + (end[0] - start[0]) * progress, start[1] + (end[1] - start[1]) * progress)
    return now, _Segment(remaining_s, now, end), phase_preview(state, cmd, params)


def phase_preview(state: GaitState, cmd: GaitCommand, params: GaitParams) -> tuple[_Segment, ...]:
    """The ZMP segments planned after the current phase's (none standing or closing): the
    same objects all through a phase (memoised), shared with the compiled evaluation."""
    if state.phase in (GaitPhase.STAND, GaitPhase.CLOSE):
        return ()
    return _preview(
        state.phase == GaitPhase.SINGLE, state.support, state.left, state.right, state.frame, state.closing,
        state.swing_target, cmd, params,
    )  # fmt: skip


def _remember_last(cached: Callable) -> Callable:
    """``cached`` (an ``lru_cache``d pure function) behind a one-entry memo of its last call,
    found by comparing the arguments with the last ones (``==`` on their tuple: identity
    first, as the cache's own lookup after the hash). Through a phase the plan's arguments
    are the same objects (an equal command), so this skips hashing them all every cycle
    (~2 us: three poses, the command, the parameters, the preview's segments); the cache
    stays for what a phase change brings back. The memo is read and replaced whole, so
    threads cannot mix two; ``cache_clear`` forgets it too."""
    last: list[tuple | None] = [None]

    @functools.wraps(cached)
    def remembered(*args: object) -> object:
        memo = last[0]
        if memo is not None and memo[0] == args:
            return memo[1]
        result = cached(*args)
        last[0] = (args, result)
        return result

    def cache_clear() -> None:
        last[0] = None
        cached.cache_clear()

    remembered.cache_clear = cache_clear
    remembered.cache_info = cached.cache_info
    return remembered


@_remember_last
@functools.lru_cache(maxsize=16)
def _preview(
    single: bool,
    support: str,
    left: Pose2,
    right: Pose2,
    frame: Pose2,
    closing: bool,
    swing_target: Pose2 | None,
    cmd: GaitCommand,
    params: GaitParams,
) -> tuple[_Segment, ...]:
    """The ZMP segments after the current phase's: a pure function of what stays constant
    through a phase, so it is planned once per phase (and command), not every cycle."""
    sole = {Support.LEFT: left, Support.RIGHT: right}
    pending = swing_target if single else None  # single support: lands when the phase ends
    segments: list[_Segment] = []
    for _ in range(params.preview_steps):
        if pending is None:  # a transfer has just ended
            step = _plan_step(frame, _other(support), closing, cmd, params, sole[_other(support)])
            if step is None:
                centre = _centre(sole[Support.LEFT], sole[Support.RIGHT])
                segments.append(_Segment(params.close_s, _xy(sole[support]), centre))
                break
            frame, pending, closing = step
            segments.append(_Segment(params.single_support_s, _xy(sole[support]), _xy(sole[support])))
        swing = _other(support)  # lands on `pending` and takes the load
        segments.append(_Segment(params.double_support_s, _xy(sole[support]), _xy(pending)))
        sole[swing], support, pending = pending, swing, None
    return tuple(segments)


def _dcm_step(xi: tuple[float, float], seg: _Segment, zeta: float) -> tuple[float, float]:
    """One step of the backward recursion of xi over a ZMP segment."""
    (start_x, start_y), (end_x, end_y), duration = seg.start, seg.end, seg.duration_s
    slope_x = (end_x - start_x) / duration if duration > 0 else 0.0
    slope_y = (end_y - start_y) / duration if duration > 0 else 0.0
    decay = math.exp(-zeta * duration)
    return (
        start_x + slope_x / zeta + decay * (xi[0] - end_x - slope_x / zeta),
        start_y + slope_y / zeta + decay * (xi[1] - end_y - slope_y / zeta),
    )


@_remember_last
@functools.lru_cache(maxsize=16)
def _preview_dcm(preview: tuple[_Segment, ...], zeta: float) -> tuple[float, float]:
    """xi where the preview starts, ending at rest on its last ZMP (once per phase and height)."""
    xi = preview[-1].end
    for seg in reversed(preview):
        xi = _dcm_step(xi, seg, zeta)
    return xi


def _dcm_now(first: _Segment, preview: tuple[_Segment, ...], zeta: float) -> tuple[float, float]:
    """Backward recursion of xi over the ZMP segments, ending at rest on the last ZMP."""
    xi = _preview_dcm(preview, zeta) if preview else first.end
    return _dcm_step(xi, first, zeta)


def _swing_pose(start: Pose2, target: Pose2, tau: float, params: GaitParams) -> tuple[np.ndarray, float]:
    """Swing-sole position and yaw at phase ``tau`` in [0, 1] (zero velocity at both ends)."""
    s = tau * tau * tau * (10 - 15 * tau + 6 * tau * tau)  # quintic smoothstep
    x = start.x + (target.x - start.x) * s
    y = start.y + (target.y - start.y) * s
    z = params.swing_height_m * 0.5 * (1 - math.cos(2 * math.pi * tau))
    return np.array([x, y, z]), start.yaw + (target.yaw - start.yaw) * s


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _knee_bends(state: GaitState, params: GaitParams) -> tuple[float, float]:
    """(left, right) knee-bend request of this cycle, each in [0, 1], continuous in time
    (see ``GaitParams.swing_knee_bend_rad``)."""
    progress = state.cycle_in_phase / state.cycles_in_phase
    bend = {Support.LEFT: 0.0, Support.RIGHT: 0.0}
    swing = _other(state.support) if state.support != Support.DOUBLE else None
    if state.phase == GaitPhase.SHIFT and swing is not None:
        bend[swing] = _smoothstep(progress)  # the first swing leg gets ready
    elif state.phase == GaitPhase.SINGLE and swing is not None:
        release_start = 1.0 - params.swing_release
        bend[swing] = 1.0 - _smoothstep((progress - release_start) / params.swing_release)
    elif state.phase == GaitPhase.DOUBLE and swing is not None and not state.closing:
        bend[swing] = _smoothstep(progress)  # the trailing leg gets ready for its swing
    return bend[Support.LEFT], bend[Support.RIGHT]


def desired_height(state: GaitState, cmd: GaitCommand, params: GaitParams, dt_s: float) -> float:
    """This cycle's desired COM height: the command under ``height_ceiling_m``, reached
    from the last one at ``height_rate_m_s``."""
    height = cmd.height_m
    if params.height_ceiling_m is not None:
        height = min(height, params.height_ceiling_m)
    if params.height_rate_m_s is not None:
        last, step = float(state.com_m[2]), params.height_rate_m_s * dt_s
        height = last + min(max(height - last, -step), step)
    return height


def gait_reference(state: GaitState, cmd: GaitCommand, params: GaitParams, dt_s: float) -> GaitReference:
    """The references of this cycle for ``state`` (before it advances)."""
    # in Python floats, x and y apart: numpy's per-call cost on 2-vectors is ~20x the
    # arithmetic (each line computes what the vector form does, in the same order)
    low, high = params.planning_height_m
    height = desired_height(state, cmd, params, dt_s)
    zeta = pendulum_zeta(min(max(height, low), high))
    zmp_plan, first, preview = _zmp_plan(state, cmd, params, dt_s)
    plan_x, plan_y = _dcm_now(first, preview, zeta) if first is not None else zmp_plan
    com_x, com_y, _ = state.com_m.tolist()
    xi_x, xi_y = state.xi_m.tolist()
    if zeta != state.zeta_rad_s:  # a new height: same COM velocity, on the new pendulum
        ratio = state.zeta_rad_s / zeta
        xi_x, xi_y = com_x + ratio * (xi_x - com_x), com_y + ratio * (xi_y - com_y)
    # DCM tracking: with the ZMP held over a cycle, xi - p grows by E = e^{zeta dt}; this
    # ZMP makes the error xi - xi_plan shrink by exactly e^{-k zeta dt} per cycle (the
    # discrete form of p = p_plan + (1 + k)(xi - xi_plan), stable at any rate)
    grow, shrink = math.exp(zeta * dt_s), math.exp(-params.dcm_gain * zeta * dt_s)
    gain, denominator = grow - shrink, grow - 1.0
    zmp = (
        zmp_plan[0] + (xi_x - plan_x) * gain / denominator,
        zmp_plan[1] + (xi_y - plan_y) * gain / denominator,
    )
    left = np.array([state.left.x, state.left.y, 0.0])
    right = np.array([state.right.x, state.right.y, 0.0])
    left_yaw, right_yaw = state.left.yaw, state.right.yaw
    support = Support.DOUBLE
    if state.phase == GaitPhase.SINGLE and state.swing_target is not None:
        support = state.support
        tau = state.cycle_in_phase / state.cycles_in_phase
        swing_start = _sole(state, _other(support))
        position, yaw = _swing_pose(swing_start, state.swing_target, tau, params)
        if support == Support.LEFT:
            right, right_yaw = position, yaw
        else:
            left, left_yaw = position, yaw
    desired = ComDesired(
        position_m=np.array([com_x, com_y, height]),
        velocity_m_s=np.array([zeta * (xi_x - com_x), zeta * (xi_y - com_y), 0.0]),
        zmp_m=np.array(zmp),
        zeta_rad_s=zeta,
    )
    return GaitReference(
        left_sole_m=left,
        left_yaw_rad=left_yaw,
        right_sole_m=right,
        right_yaw_rad=right_yaw,
        support=support,
        desired=desired,
        torso_yaw_rad=0.5 * (left_yaw + right_yaw),
        walking=state.phase != GaitPhase.STAND,
        knee_bend=_knee_bends(state, params),
        footstep=state.swing_target if support != Support.DOUBLE else None,
    )


def _moved_on(state: GaitState, **changes: object) -> GaitState:
    """``dataclasses.replace`` for the one call every cycle makes, without its per-field
    work (4 us against 1.5): the fields copied, then ``changes`` (fields of GaitState)."""
    moved = object.__new__(GaitState)
    moved.__dict__.update(state.__dict__, **changes)
    return moved


def gait_advance(
    state: GaitState,
    reference: GaitReference,
    cmd: GaitCommand,
    params: GaitParams,
    dt_s: float,
    pendulum: tuple[np.ndarray, np.ndarray] | None = None,
) -> GaitState:
    """The state one cycle later: the desired COM integrated, phases switched on time.
    ``pendulum``: the next COM and DCM already integrated from ``reference`` over ``dt_s``
    (the compiled evaluation's, ``gait_compiled``: the same numbers), else here."""
    zeta = reference.desired.zeta_rad_s
    com_m, xi_m = _pendulum_moved(state, reference, dt_s) if pendulum is None else pendulum
    state = _moved_on(state, com_m=com_m, xi_m=xi_m, zeta_rad_s=zeta, cycle_in_phase=state.cycle_in_phase + 1)
    if state.phase == GaitPhase.STAND:
        if _walking(cmd):
            return _enter(state, GaitPhase.SHIFT, params.shift_s, dt_s, support=_first_support(cmd))
        return replace(state, cycle_in_phase=0)
    if state.cycle_in_phase < state.cycles_in_phase:
        return state
    if state.phase in (GaitPhase.SHIFT, GaitPhase.DOUBLE):
        return _start_step(state, cmd, params, dt_s)
    if state.phase == GaitPhase.SINGLE:  # the swing sole lands and carries the next step
        landed = state.swing_target
        assert landed is not None
        swing = _other(state.support)
        state = (
            replace(state, left=landed, swing_target=None)
            if swing == Support.LEFT
            else replace(state, right=landed, swing_target=None)
        )
        return _enter(state, GaitPhase.DOUBLE, params.double_support_s, dt_s, support=swing)
    # close done: standing
    return _enter(state, GaitPhase.STAND, dt_s, dt_s, support=Support.DOUBLE, closing=False)


def _pendulum_moved(state: GaitState, reference: GaitReference, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The desired COM and DCM one cycle on, from this cycle's reference."""
    desired = reference.desired
    zeta = desired.zeta_rad_s
    zmp_x, zmp_y = desired.zmp_m.tolist()
    x, y, height = desired.position_m.tolist()
    vx, vy, _ = desired.velocity_m_s.tolist()
    xi_x, xi_y = x + vx / zeta, y + vy / zeta  # this cycle's
    com_x, com_y, _ = state.com_m.tolist()
    # the pendulum over one cycle with the ZMP held: xi - p grows as e^{zeta t}, and
    # x - p = (xi0 - p) sinh(zeta t) + (x0 - p) e^{-zeta t} (exact, not an Euler step)
    grow, sinh, decay = math.exp(zeta * dt_s), math.sinh(zeta * dt_s), math.exp(-zeta * dt_s)
    com_m = np.array(
        [
            zmp_x + (xi_x - zmp_x) * sinh + (com_x - zmp_x) * decay,
            zmp_y + (xi_y - zmp_y) * sinh + (com_y - zmp_y) * decay,
            height,
        ]
    )
    return com_m, np.array([zmp_x + (xi_x - zmp_x) * grow, zmp_y + (xi_y - zmp_y) * grow])


def _start_step(state: GaitState, cmd: GaitCommand, params: GaitParams, dt_s: float) -> GaitState:
    """After a weight transfer: swing the unloaded sole, or close the walk."""
    swing = _other(state.support)
    step = _plan_step(state.frame, swing, state.closing, cmd, params, _sole(state, swing))
    if step is None:  # the closing step has landed: back to the centre, then stand
        return _enter(state, GaitPhase.CLOSE, params.close_s, dt_s)
    frame, target, closing = step
    single_s = params.single_support_s
    return _enter(state, GaitPhase.SINGLE, single_s, dt_s, frame=frame, swing_target=target, closing=closing)


def sole_load_weights(state: GaitState) -> tuple[float, float]:
    """How the plan shares the robot's weight between the (left, right) soles at ``state``:
    all on the stance sole in single support, moving linearly with the phase during
    transfers, half each standing. Continuous through every phase change, so a state
    estimate anchored on the loaded soles with these weights never jumps."""
    progress = min(state.cycle_in_phase / max(state.cycles_in_phase, 1), 1.0)
    if state.phase == GaitPhase.STAND or state.support == Support.DOUBLE:
        on_support = 0.5
    elif state.phase == GaitPhase.SINGLE:
        on_support = 1.0
    elif state.phase == GaitPhase.SHIFT:
        on_support = 0.5 + 0.5 * progress
    elif state.phase == GaitPhase.DOUBLE:
        on_support = progress
    else:  # close: back to the stance centre
        on_support = 1.0 - 0.5 * progress
    if state.support == Support.RIGHT:
        return 1.0 - on_support, on_support
    return on_support, 1.0 - on_support
