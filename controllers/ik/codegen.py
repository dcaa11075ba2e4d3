"""Generate the IK's CasADi functions to C, compile them once, cache them, call them fast.

A compiled function is called through ctypes with *preallocated* numpy buffers: the
caller writes the inputs in place, calls, and reads the outputs in place (about 1-3 us
a call here; going through ``casadi.external`` and converting CasADi matrices costs
~20-80 us — DESIGN §6). The shared library is built and cached by ``minihumanoid.native``
under a hash of the generated code (so of the model, the tasks and the CasADi version),
the extra C sources and the compiler, so it is built once per machine.

Without a working C compiler (``$CC``, else ``cc``/``gcc`` on PATH) the same interface
falls back to CasADi's own evaluator, with a ``CompilerFallbackWarning``.
"""

from __future__ import annotations

import ctypes
import functools
import warnings
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np

from minihumanoid import native


class CompilerFallbackWarning(UserWarning):
    """No C compiler: the IK runs on CasADi's evaluator, several times slower."""


class FunctionBuffers:
    """Preallocated dense input/output buffers of a CasADi function, and the call."""

    def __init__(self, fn: ca.Function) -> None:
        self.function = fn
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise ValueError(f"{fn.name()}: input {fn.name_in(i)} must be dense")
        for i in range(fn.n_out()):
            if not fn.sparsity_out(i).is_dense():
                raise ValueError(f"{fn.name()}: output {fn.name_out(i)} must be dense")

    def bind_input(self, index: int, array: np.ndarray) -> None:
        """Read input ``index`` from ``array`` (shared with another function) from now on."""
        if array.dtype != np.float64 or not array.flags.c_contiguous or array.size != self.inputs[index].size:
            raise ValueError(f"{self.function.name()}: input {index} needs a contiguous float64 buffer")
        self.inputs[index] = array
        self._rebind()

    def _rebind(self) -> None:
        pass

    def __call__(self) -> None:
        raise NotImplementedError

    @property
    def compiled(self) -> bool:
        return False


class CompiledFunction(FunctionBuffers):
    """A generated C function called through ctypes on the buffers."""

    def __init__(self, fn: ca.Function, lib: ctypes.CDLL) -> None:
        super().__init__(fn)
        name = fn.name()
        work = getattr(lib, f"{name}_work")
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work.restype = ctypes.c_int
        if work(*(ctypes.byref(s) for s in sizes)) != 0:
            raise RuntimeError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        self._iw = (ctypes.c_longlong * max(n_iw, 1))()
        self._w_buffer = np.zeros(max(n_w, 1))
        self._arg = (ctypes.c_void_p * max(n_arg, 1))()
        self._res = (ctypes.c_void_p * max(n_res, 1))()
        self._rebind()
        for i, r in enumerate(self.outputs):
            self._res[i] = r.ctypes.data
        fun = getattr(lib, name)
        fun.restype = ctypes.c_int
        fun.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._fun = fun
        self._args = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            ctypes.addressof(self._iw),
            self._w_buffer.ctypes.data,
            0,
        )
        self.call = native.bind(fun, native.CallKind.CASADI, *self._args[:4])  # (no ctypes per call)

    def _rebind(self) -> None:
        for i, a in enumerate(self.inputs):
            self._arg[i] = a.ctypes.data

    def call_block(self) -> tuple[int, int, int, int, int]:
        """(function, arg, res, iw, w) addresses, for C code that calls this kernel itself."""
        fn = ctypes.cast(self._fun, ctypes.c_void_p).value
        return (fn, *self._args[:4])

    def __call__(self) -> None:
        self.call()

    @property
    def compiled(self) -> bool:
        return True


class EvaluatedFunction(FunctionBuffers):
    """The same buffers evaluated by CasADi's virtual machine (no compiler needed)."""

    def __call__(self) -> None:
        fn = self.function
        args = [a.reshape(fn.size_in(i), order="F") for i, a in enumerate(self.inputs)]
        for out, res in zip(self.outputs, fn.call(args), strict=True):
            out[:] = res.nonzeros()


def _generate(functions: list[ca.Function]) -> str:
    gen = ca.CodeGenerator("mh_ik.c", {"with_header": False})
    for fn in functions:
        gen.add(fn)
    return gen.dump()


FunctionFactory = Callable[[], FunctionBuffers]


def load_library(
    functions: list[ca.Function], extra_sources: list[Path] = (), label: str = "IK", prefix: str = "ik"
) -> ctypes.CDLL | None:
    """The compiled (cached) library of ``functions`` plus ``extra_sources``, or None —
    with a ``CompilerFallbackWarning`` — when there is no working C compiler. ``label``
    names the functions in the log and the warnings; ``prefix`` the cached file."""
    sources = [
        ("mh_ik.c", _generate(functions)),
        *((src.name, src.read_text()) for src in extra_sources),
        native.layout_header(),
    ]
    try:
        lib = native.build(sources, prefix, f"{label} functions")
        for fn in functions:
            CompiledFunction(fn, lib)  # fail here, not in the loop, if a symbol is missing
        return lib
    except (native.NoCompiler, AttributeError) as exc:
        reason = str(exc)
    warnings.warn(
        f"{reason}; falling back to CasADi's evaluator (slower: expect ~10x the solve time)",
        CompilerFallbackWarning,
        stacklevel=3,
    )
    return None


def function_factories(functions: list[ca.Function], lib: ctypes.CDLL | None) -> list[FunctionFactory]:
    """One factory per function: each call makes a callable with its own buffers."""
    if lib is None:
        return [functools.partial(EvaluatedFunction, fn) for fn in functions]
    return [functools.partial(CompiledFunction, fn, lib) for fn in functions]
