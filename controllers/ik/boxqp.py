"""Dense box-constrained QP: min 1/2 x^T H x + g^T x  s.t.  lo <= x <= hi.

A primal active-set method on the bounds, warm-started from the previous active set:
solve the free variables with the bounded ones fixed (Cholesky); add every violated
bound; release the bound whose multiplier has the wrong sign; repeat. This is where
joint limits and the per-tick step bound act, so a knee held at its bound stays exactly
there and the other joints get the best step that remains (rather than a clipped step
that breaks the feet). ``H`` must be symmetric positive definite (the IK's damping makes
it so); a numerically indefinite block gets extra damping instead of failing.

``boxqp.c`` is the compiled twin of ``solve_box_qp`` (same algorithm; a numpy pass costs
~10x the whole C solve in call overhead). ``BoxQp`` uses the C kernel when the IK's
library was compiled and this module otherwise.
"""

from __future__ import annotations

import ctypes
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.linalg.lapack import dposv

FREE, AT_LOWER, AT_UPPER = 0, -1, 1
MAX_PASSES = 50
BUDGET_SPENT, NUMERICAL_TROUBLE = -1, -2  # return codes besides the pass count
_BOUND_TOLERANCE = 1e-12
_BOOSTS = (1e-10, 1e-6, 1e-2)


def c_source() -> Path:
    """Path of the C kernel, compiled into the IK's library."""
    return Path(str(resources.files("minihumanoid.controllers.ik") / "boxqp.c"))


def _solve_spd(h: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """Cholesky solve; extra damping if H is numerically indefinite; None if hopeless."""
    _, x, info = dposv(h, rhs)
    if info == 0:
        return x
    scale = max(float(np.abs(np.diag(h)).max()), 1.0)
    for boost in _BOOSTS:
        _, x, info = dposv(h + boost * scale * np.eye(h.shape[0]), rhs)
        if info == 0:
            return x
    return None


def solve_box_qp(
    h: np.ndarray,
    g: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    active: np.ndarray,
    x: np.ndarray,
    max_passes: int = MAX_PASSES,
) -> int:
    """Solve into ``x``; ``active`` (int8, FREE/AT_LOWER/AT_UPPER) is read and updated.

    Returns the number of passes; ``BUDGET_SPENT`` when the pass budget ran out (``x`` is
    then clipped into the box, so ``lo <= x <= hi`` always holds); ``NUMERICAL_TROUBLE``
    when a block could not be factored even with extra damping (``x`` is then 0).
    """
    g_max = float(np.abs(g).max()) if g.size else 0.0
    for passes in range(1, max_passes + 1):
        fixed = active != FREE
        free = ~fixed
        x[fixed] = np.where(active[fixed] == AT_LOWER, lo[fixed], hi[fixed])
        if free.any():
            rhs = -g[free] - h[np.ix_(free, fixed)] @ x[fixed]
            solution = _solve_spd(h[np.ix_(free, free)], rhs)
            if solution is None:
                x[:] = 0.0
                return NUMERICAL_TROUBLE
            x[free] = solution
        below = free & (x < lo - _BOUND_TOLERANCE)
        above = free & (x > hi + _BOUND_TOLERANCE)
        if below.any() or above.any():
            active[below] = AT_LOWER
            active[above] = AT_UPPER
            continue
        if not fixed.any():
            return passes
        gradient = h @ x + g  # = mu_lower - mu_upper at the optimum, mu >= 0
        wrong = np.where(active == AT_LOWER, -gradient, gradient)
        wrong[~fixed] = -np.inf
        worst = int(np.argmax(wrong))
        if wrong[worst] <= 1e-12 * (1.0 + g_max):
            return passes
        active[worst] = FREE
    np.clip(x, lo, hi, out=x)
    return BUDGET_SPENT


class BoxQp:
    """Box-QP workspace bound to fixed buffers: ``h``, ``g``, ``lo``, ``hi`` in, ``x`` out.

    The caller fills the input buffers in place and calls ``solve()``; the active set
    persists between calls (the warm start).
    """

    def __init__(self, h: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, lib: ctypes.CDLL | None):
        n = g.size
        for name, buf in (("h", h), ("g", g), ("lo", lo), ("hi", hi)):
            if buf.dtype != np.float64 or not buf.flags.c_contiguous:
                raise ValueError(f"box QP buffer {name} must be contiguous float64")
        self.h, self.g, self.lo, self.hi = h, g, lo, hi
        self.x = np.zeros(n)
        self.active = np.full(n, FREE, dtype=np.int8)
        self.compiled = lib is not None
        if lib is not None:
            self.work = np.zeros(n * n + 2 * n)
            self.iwork = np.zeros(n, dtype=np.intc)
            fun = lib.mh_box_qp
            fun.restype = ctypes.c_int
            fun.argtypes = [ctypes.c_int] + [ctypes.c_void_p] * 8 + [ctypes.c_int]
            self._fun = fun
            self._args = (
                n,
                *(a.ctypes.data for a in (h, g, lo, hi, self.active, self.x, self.work, self.iwork)),
                MAX_PASSES,
            )

    def reset(self) -> None:
        self.active[:] = FREE

    def solve(self) -> int:
        """Solve the QP in the buffers into ``self.x``; returns what ``solve_box_qp`` does."""
        if self.compiled:
            return self._fun(*self._args)
        return solve_box_qp(self.h, self.g, self.lo, self.hi, self.active, self.x)
