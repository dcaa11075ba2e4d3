"""Dense box-constrained QP: min 1/2 x^T H x + g^T x  s.t.  lo <= x <= hi.

A primal active-set method on the bounds (Nocedal & Wright, Algorithm 16.3, for a box),
warm-started from the previous active set and solution, its iterate always feasible:
solve the free variables with the bounded ones fixed (Cholesky) and step towards that
solution as far as the box allows, the first bound in the way becoming active; at the
free block's minimiser, release the bound whose multiplier has the wrong sign; repeat.
The cost falls at every step, so the method cannot cycle — adding every violated bound
at once could, and spent its 50-pass budget 205 times in a 10 s walk. This is where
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
    """Solve into ``x``; ``active`` (int8, FREE/AT_LOWER/AT_UPPER) is read and updated, and
    ``x`` holds the warm start on entry (clipped into the box: the iterate stays feasible).

    Returns the number of passes; ``BUDGET_SPENT`` when the pass budget ran out (``x`` is
    then the last feasible iterate: ``lo <= x <= hi`` always holds); ``NUMERICAL_TROUBLE``
    when a block could not be factored even with extra damping (``x`` is then 0).
    """
    g_max = float(np.abs(g).max()) if g.size else 0.0
    x[:] = np.where(active == AT_LOWER, lo, np.where(active == AT_UPPER, hi, np.clip(x, lo, hi)))
    for passes in range(1, max_passes + 1):
        fixed = active != FREE
        free = ~fixed
        if free.any():
            index = np.flatnonzero(free)
            rhs = -g[free] - h[np.ix_(free, fixed)] @ x[fixed]
            target = _solve_spd(h[np.ix_(free, free)], rhs)
            if target is None:
                x[:] = 0.0
                return NUMERICAL_TROUBLE
            # towards the free block's minimiser as far as the box allows: the first bound in
            # the way becomes active (one at a time, so the cost falls every pass)
            alpha, blocking, side = 1.0, -1, FREE
            for k, i in enumerate(index):  # the same order and tests as boxqp.c
                step = target[k] - x[i]
                if step < 0.0 and x[i] + step < lo[i]:
                    t = (lo[i] - x[i]) / step
                    if t < alpha:
                        alpha, blocking, side = max(t, 0.0), int(i), AT_LOWER
                elif step > 0.0 and x[i] + step > hi[i]:
                    t = (hi[i] - x[i]) / step
                    if t < alpha:
                        alpha, blocking, side = max(t, 0.0), int(i), AT_UPPER
            if blocking < 0:
                x[index] = target
            else:
                x[index] += alpha * (target - x[index])
                active[blocking] = side
                x[blocking] = lo[blocking] if side == AT_LOWER else hi[blocking]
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
