"""``native.bind``: a compiled function called through ``mh_call`` (native_call.c), not
ctypes, returns and writes what the same function called through ctypes does, for every
kind the per-cycle C uses; the ctypes fallback (no Python headers) the same; a wrong
binding or call is refused, never called."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

from minihumanoid import native
from minihumanoid.native import CallKind

SOURCE = r"""
#include <stdint.h>
void void_p(double *a) { a[0] += 1.0; }
int64_t int_p(double *a) { a[1] += 2.0; return (int64_t)a[1] * 3 - 7; }
int int_pp(double *a, int32_t *b) { b[0] = (int32_t)a[0] + 5; b[3] = -2; return b[0] + b[3]; }
int casadi(const double **arg, double **res, long long *iw, double *w, int mem) {
    res[0][0] = arg[0][0] * 2.0 + arg[0][1] + (double)mem;
    iw[0] = 11; w[0] = 0.5;
    return 4;
}
void void_pd(double *a, double x) { a[2] = x * 3.0; }
int64_t int_pdld(double *a, double x, int64_t n, double y) {
    a[3] = x - y; return n * 10 + (x > y);
}
"""


@pytest.fixture(scope="module")
def lib() -> ctypes.CDLL:
    library = native.build([("bind_check.c", SOURCE)], "bind_check", "bind check")
    p = ctypes.c_void_p
    for name, args, result in (
        ("void_p", [p], None),
        ("int_p", [p], ctypes.c_int64),
        ("int_pp", [p, p], ctypes.c_int),
        ("casadi", [p, p, p, p, ctypes.c_int], ctypes.c_int),
        ("void_pd", [p, ctypes.c_double], None),
        ("int_pdld", [p, ctypes.c_double, ctypes.c_int64, ctypes.c_double], ctypes.c_int64),
    ):
        getattr(library, name).argtypes, getattr(library, name).restype = args, result
    return library


def _calls(lib: ctypes.CDLL) -> tuple[dict, dict]:
    """Every kind bound on its own buffers, and the buffers."""
    a, b = np.zeros(4), np.zeros(4, dtype=np.int32)
    arg_in, res_out = np.array([1.5, 0.25]), np.zeros(1)
    iw, w = np.zeros(1, dtype=np.int64), np.zeros(1)
    arg, res = (ctypes.c_void_p * 1)(arg_in.ctypes.data), (ctypes.c_void_p * 1)(res_out.ctypes.data)
    buffers = {"a": a, "b": b, "res": res_out, "iw": iw, "w": w, "keep": (arg, res, arg_in)}
    addresses = (ctypes.addressof(arg), ctypes.addressof(res), iw.ctypes.data, w.ctypes.data)
    calls = {
        "void_p": (native.bind(lib.void_p, CallKind.VOID_P, a.ctypes.data), ()),
        "int_p": (native.bind(lib.int_p, CallKind.INT_P, a.ctypes.data), ()),
        "int_pp": (native.bind(lib.int_pp, CallKind.INT_PP, a.ctypes.data, b.ctypes.data), ()),
        "casadi": (native.bind(lib.casadi, CallKind.CASADI, *addresses), ()),
        "void_pd": (native.bind(lib.void_pd, CallKind.VOID_PD, a.ctypes.data), (1.25,)),
        "int_pdld": (native.bind(lib.int_pdld, CallKind.INT_PDLD, a.ctypes.data), (2.5, 4, 1.0)),
    }
    return calls, buffers


def _run(calls: dict, buffers: dict) -> list:
    out = [call(*args) for call, args in calls.values()]
    return out + [buffers[k].tolist() for k in ("a", "b", "res", "iw", "w")]


def test_each_kind_returns_and_writes_what_ctypes_does(lib: ctypes.CDLL, monkeypatch) -> None:
    calls, buffers = _calls(lib)
    assert all(type(call).__name__ == "Call" for call, _ in calls.values())  # (mh_call built here)
    got = _run(calls, buffers)
    assert got[:6] == [None, -1, 4, 4, None, 41]
    assert got[6:] == [[1.0, 2.0, 3.75, 1.5], [6, 0, 0, -2], [3.25], [11], [0.5]]
    monkeypatch.setattr(native, "_call_module", lambda: None)  # no headers: ctypes itself
    calls, buffers = _calls(lib)
    assert not any(type(call).__name__ == "Call" for call, _ in calls.values())
    assert _run(calls, buffers) == got


def test_a_wrong_binding_or_call_is_refused(lib: ctypes.CDLL) -> None:
    a = np.zeros(4)
    with pytest.raises(ValueError, match="INT_PP binds 2 non-null pointers"):
        native.bind(lib.int_pp, CallKind.INT_PP, a.ctypes.data)
    with pytest.raises(ValueError, match="VOID_P binds 1 non-null pointers"):
        native.bind(lib.void_p, CallKind.VOID_P, 0)
    call = native.bind(lib.int_pdld, CallKind.INT_PDLD, a.ctypes.data)
    with pytest.raises(TypeError, match="takes 3 positional arguments, got 1"):
        call(1.0)
    with pytest.raises(TypeError):
        call("x", 1, 2.0)  # not a number: refused before the call
    with pytest.raises(TypeError):
        call(1.0, 1.5, 2.0)  # a count must be an integer
    assert a.tolist() == [0.0] * 4  # nothing was called


def test_without_the_python_headers_the_calls_go_through_ctypes_and_say_so(monkeypatch) -> None:
    def no_headers(*_args: object) -> None:
        raise native.NoCompiler("no Python.h")

    monkeypatch.setattr(native, "build_module", no_headers)
    native._call_module.cache_clear()
    try:
        with pytest.warns(native.CallFallbackWarning, match="no Python.h; compiled functions are called"):
            assert native._call_module() is None
    finally:
        monkeypatch.undo()
        native._call_module.cache_clear()  # (built again, from the cache, for what follows)
    assert native._call_module() is not None
