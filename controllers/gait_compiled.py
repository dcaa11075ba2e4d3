"""The pattern generator's per-cycle evaluation compiled (``gait_eval.c``), behind the same
call as ``gait.gait_reference``.

What a phase plans stays Python (``gait.py``: the state machine, the footsteps, the ZMP
preview, memoised per phase and command); what each cycle computes from that plan — the
desired height and pendulum, the ZMP now, the plan's DCM over the preview, the DCM tracking,
the swing sole, the knee-bend requests — is one C call over preallocated buffers, the plan
written into them only when the phase, the command or the period changes. ``gait.py``'s
``gait_reference`` is the fallback without a compiler and the reference: the tests hold the
two equal bit for bit on whole walks (``tests/test_gait.py``).
"""

from __future__ import annotations

import ctypes
import functools
import warnings
from importlib import resources

import numpy as np

from minihumanoid import native
from minihumanoid.controllers.com_zmp import ComDesired
from minihumanoid.controllers.gait import (
    GaitCommand,
    GaitPhase,
    GaitReference,
    GaitState,
    phase_preview,
)
from minihumanoid.controllers.params import GaitParams
from minihumanoid.controllers.support import Support

# gait_eval.c's layouts: its enums P_*, C_*, O_* (the index of each value in its buffer)
PHASE_INPUTS = 26
CYCLE_INPUTS = 7
OUTPUTS = 26
PREVIEW_FIELDS = 5  # a segment: duration, start x, y, end x, y
PHASE_CODES = {
    GaitPhase.STAND: 0,
    GaitPhase.SHIFT: 1,
    GaitPhase.SINGLE: 2,
    GaitPhase.DOUBLE: 3,
    GaitPhase.CLOSE: 4,
}
SUPPORT_CODES = {Support.LEFT: 0, Support.RIGHT: 1, Support.DOUBLE: 2}
SUPPORTS = (Support.LEFT, Support.RIGHT, Support.DOUBLE)


class GaitFallbackWarning(UserWarning):
    """No C compiler: the generator's per-cycle evaluation runs in Python (same result)."""


class _Gait(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in ("phase", "preview", "cycle", "out")]  # noqa: RUF012


@functools.cache
def library() -> ctypes.CDLL | None:
    """The compiled evaluation (built once per machine, cached), or None without a compiler."""
    source = (resources.files("minihumanoid.controllers") / "gait_eval.c").read_text()
    try:
        lib = native.build([("gait_eval.c", source), native.layout_header()], "gait", "pattern generator")
    except native.NoCompiler as exc:
        warnings.warn(f"{exc}; the generator runs in Python (slower)", GaitFallbackWarning, stacklevel=2)
        return None
    native.check_layout(lib, "mh_gait", _Gait)
    sizes, ours = (ctypes.c_int64 * 3)(), (PHASE_INPUTS, CYCLE_INPUTS, OUTPUTS)
    lib.mh_gait_sizes(sizes)
    if tuple(sizes) != ours:  # an index added or moved on one side only
        raise native.LayoutMismatch(f"gait_eval.c's buffers are {tuple(sizes)}, gait_compiled.py's {ours}")
    lib.mh_gait_reference.argtypes = [ctypes.c_void_p]
    lib.mh_gait_reference.restype = None
    return lib


class GaitEvaluator:
    """``gait_reference`` for one generator's parameters, compiled; ``reference`` takes
    and returns what ``gait_reference`` does."""

    def __init__(self, lib: ctypes.CDLL, params: GaitParams) -> None:
        self.params = params
        self.phase = np.zeros(PHASE_INPUTS)
        self.preview = np.zeros((2 * params.preview_steps + 1, PREVIEW_FIELDS))
        self.cycle = np.zeros(CYCLE_INPUTS)
        self.out = np.zeros(OUTPUTS)
        s = self._struct = _Gait()
        s.phase, s.preview = self.phase.ctypes.data, self.preview.ctypes.data
        s.cycle, s.out = self.cycle.ctypes.data, self.out.ctypes.data
        self._call = native.bind(lib.mh_gait_reference, native.CallKind.VOID_P, ctypes.addressof(s))
        self._planned: tuple | None = None  # what the buffers' plan was written for
        # the last reference made, for what it was made (its next COM and DCM: ``pendulum``)
        self._last: tuple | None = None

    def _write_plan(self, state: GaitState, cmd: GaitCommand, dt_s: float) -> None:
        """The phase's part of the inputs (in gait_eval.c's P_* order) and its preview."""
        p = self.params
        preview = phase_preview(state, cmd, p)
        target = state.swing_target
        left, right = state.left, state.right
        ceiling, rate = p.height_ceiling_m, p.height_rate_m_s
        low, high = p.planning_height_m
        self.phase[:] = (
            PHASE_CODES[state.phase], state.cycles_in_phase, SUPPORT_CODES[state.support], state.closing,
            target is not None, left.x, left.y, left.yaw, right.x, right.y, right.yaw,
            *((target.x, target.y, target.yaw) if target is not None else (0.0, 0.0, 0.0)),
            cmd.height_m, ceiling is not None, ceiling or 0.0, rate is not None, rate or 0.0, low, high,
            p.dcm_gain, dt_s, p.swing_height_m, p.swing_release, len(preview),
        )  # fmt: skip
        for k, segment in enumerate(preview):
            self.preview[k] = (segment.duration_s, *segment.start, *segment.end)

    def reference(self, state: GaitState, cmd: GaitCommand, dt_s: float) -> GaitReference:
        """This cycle's references for ``state`` (before it advances), as ``gait_reference``."""
        # through a phase these are the same objects (an equal command): compared, not hashed
        plan = (state.phase, state.cycles_in_phase, state.support, state.closing, state.left,
                state.right, state.swing_target, state.frame, cmd, dt_s)  # fmt: skip
        if plan != self._planned:
            self._write_plan(state, cmd, dt_s)
            self._planned = plan
        cycle = self.cycle
        cycle[0] = state.cycle_in_phase
        cycle[1:4] = state.com_m
        cycle[4:6] = state.xi_m
        cycle[6] = state.zeta_rad_s
        self._call()
        y = self.out.copy()  # (the record keeps views of it)
        v = y.tolist()
        support = SUPPORTS[int(v[20])]
        reference = GaitReference(
            left_sole_m=y[0:3],
            left_yaw_rad=v[3],
            right_sole_m=y[4:7],
            right_yaw_rad=v[7],
            support=support,
            desired=ComDesired(position_m=y[8:11], velocity_m_s=y[11:14], zmp_m=y[14:16], zeta_rad_s=v[16]),
            torso_yaw_rad=v[17],
            walking=state.phase != GaitPhase.STAND,
            knee_bend=(v[18], v[19]),
            footstep=state.swing_target if support != Support.DOUBLE else None,
        )
        self._last = (state, reference, dt_s, y)
        return reference

    def pendulum(
        self, state: GaitState, reference: GaitReference, dt_s: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The next COM and DCM ``gait_advance`` integrates, computed with ``reference`` if
        it is the last this made for ``state`` and ``dt_s`` (else None: it integrates)."""
        last = self._last
        if last is None or last[0] is not state or last[1] is not reference or last[2] != dt_s:
            return None
        y = last[3]
        return y[21:24], y[24:26]


def gait_evaluator(params: GaitParams) -> GaitEvaluator | None:
    """The compiled evaluation for ``params``, or None (no compiler: ``gait_reference``)."""
    lib = library()
    return None if lib is None else GaitEvaluator(lib, params)
