"""Build C sources into a shared library once per machine, cache it, load it (ctypes).

Used by the IK and the cycle math (CasADi-generated C plus ``solve.c``) and by the CAN
drivers' per-cycle pass (``drivers/servo_pass.c``) and frame loops (``drivers/can_io.c``,
an extension module: ``build_module``); it knows nothing of either. ``bind`` calls a
compiled function without ctypes (``native_call.c``). A library
is cached under a hash of its sources, the compiler (path, version, machine) and the
flags, so it is built once and a changed source is rebuilt. Without a working compiler
(``$CC``, else ``cc``/``gcc`` on PATH) ``build`` raises ``NoCompiler`` and the caller
takes its own fallback.
"""

from __future__ import annotations

import contextlib
import ctypes
import enum
import functools
import hashlib
import importlib.machinery
import importlib.util
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import ModuleType
from typing import TypeVar

log = logging.getLogger("minihumanoid.native")
# -ffp-contract=off: no fused multiply-add, so the float32 maths the CAN codec shares with
# the servos' firmware (and every double expression) rounds the same on x86 and ARM
CFLAGS = ("-O3", "-fPIC", "-shared", "-std=c99", "-ffp-contract=off")
_LOADED: dict[Path, object] = {}  # a library (or module) once loaded, by its file
T = TypeVar("T")
LAYOUT_HEADER = "mh_layout.h"  # beside this module


class NoCompiler(RuntimeError):
    """No working C compiler, or the build failed; the message says which."""


def cache_dir() -> Path:
    """Where compiled libraries live: $MINIHUMANOID_CACHE_DIR, else ~/.cache/minihumanoid."""
    env = os.environ.get("MINIHUMANOID_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "minihumanoid"


def find_compiler() -> list[str] | None:
    """The C compiler command to use, or None. ``$CC`` wins when set (even if it does not
    exist); it may carry arguments, e.g. ``ccache gcc``."""
    cc = os.environ.get("CC")
    if cc:
        words = shlex.split(cc)
        found = shutil.which(words[0]) if words else None
        return [found, *words[1:]] if found else None
    found = shutil.which("cc") or shutil.which("gcc")
    return [found] if found else None


@functools.cache
def _compiler_identity(compiler: tuple[str, ...]) -> str:
    """What the cached library depends on besides the code: machine and compiler version."""
    try:
        version = subprocess.run([*compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        version = ""
    return " ".join(
        [platform.machine(), platform.system(), *compiler, version.splitlines()[0] if version else ""]
    )


def _library_path(
    prefix: str, sources: Sequence[tuple[str, str]], compiler: list[str], flags: Sequence[str] = ()
) -> Path:
    digest = hashlib.sha256()
    for part in (_compiler_identity(tuple(compiler)), *CFLAGS, *flags, *(text for _, text in sources)):
        digest.update(part.encode())
        digest.update(b"\0")
    return cache_dir() / f"{prefix}_{digest.hexdigest()[:24]}.so"


def _compile(
    sources: Sequence[tuple[str, str]],
    target: Path,
    compiler: list[str],
    label: str,
    flags: Sequence[str] = (),
) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".build-") as tmp:
        files = []
        for name, text in sources:
            files.append(Path(tmp) / name)
            files[-1].write_text(text)
        partial = Path(tmp) / target.name
        started = time.monotonic()
        log.info("compiling the %s to C (once; cached at %s)...", label, target)
        units = [str(f) for f in files if f.suffix == ".c"]  # headers are included, not compiled
        proc = subprocess.run(
            [*compiler, *CFLAGS, *flags, f"-I{tmp}", "-o", str(partial), *units, "-lm"],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            raise NoCompiler(f"{' '.join(compiler)} failed: {proc.stderr.strip()[-2000:]}")
        os.replace(partial, target)  # atomic: a concurrent loader sees all or nothing
        log.info("compiled in %.1f s", time.monotonic() - started)


def layout_header() -> tuple[str, str]:
    """``mh_layout.h`` as a (file name, text) source: the macros with which a C file
    reports its structs' layouts to ``check_layout``."""
    return LAYOUT_HEADER, (Path(__file__).with_name(LAYOUT_HEADER)).read_text()


def _built(
    sources: Sequence[tuple[str, str]],
    prefix: str,
    label: str,
    load: Callable[[Path], T],
    flags: Sequence[str] = (),
) -> T:
    """``load`` of the library of ``sources``, compiled on first use and cached (a cached
    file that does not load is built again, once)."""
    compiler = find_compiler()
    if compiler is None:
        raise NoCompiler(f"no C compiler found (CC={os.environ.get('CC', '')!r}; cc and gcc not on PATH)")
    target = _library_path(prefix, sources, compiler, flags)
    loaded = _LOADED.get(target)
    if loaded is not None:
        return loaded
    try:
        if not target.exists():
            _compile(sources, target, compiler, label, flags)
        try:
            loaded = load(target)
        except (OSError, ImportError) as exc:  # a damaged cache entry: build it again, once
            log.warning("cached %s library %s does not load (%s); rebuilding it", label, target, exc)
            _compile(sources, target, compiler, label, flags)
            loaded = load(target)
    except (OSError, ImportError, subprocess.SubprocessError) as exc:
        raise NoCompiler(f"compiling the {label} failed: {exc}") from exc
    _LOADED[target] = loaded
    return loaded


def build(sources: Sequence[tuple[str, str]], prefix: str, label: str) -> ctypes.CDLL:
    """The loaded library of ``sources`` ((file name, C text) pairs; ``.h`` ones are
    headers the others include), compiled on first use
    and cached as ``<cache_dir>/<prefix>_<hash>.so``. ``label`` names it in the log and the
    errors. Raises ``NoCompiler`` when there is no working compiler or the build fails."""
    return _built(sources, prefix, label, lambda path: ctypes.CDLL(str(path)))


def build_module(sources: Sequence[tuple[str, str]], name: str, label: str) -> tuple[ModuleType, ctypes.CDLL]:
    """A CPython extension module ``name`` (its C defines ``PyInit_<name>``) built from
    ``sources`` as ``build`` builds a library, against this interpreter's headers (the
    cache is per interpreter), and the same file through ctypes (its layouts for
    ``check_layout``). For loops that call Python objects from C: the CAN receive.
    Raises ``NoCompiler`` as ``build`` does (no compiler, no headers, a failed build)."""
    include = sysconfig.get_paths()["include"]
    flags = (f"-I{include}", f"-DMH_PYTHON={sys.hexversion}")

    def load(path: Path) -> tuple[ModuleType, ctypes.CDLL]:
        loader = importlib.machinery.ExtensionFileLoader(name, str(path))
        spec = importlib.util.spec_from_file_location(name, path, loader=loader)
        if spec is None:
            raise ImportError(f"no module spec for {path}")
        module = importlib.util.module_from_spec(spec)
        loader.exec_module(module)
        return module, ctypes.CDLL(str(path))

    return _built(sources, name, label, load, flags)


class LayoutMismatch(RuntimeError):
    """A C struct and its ctypes mirror disagree (a field moved, added or retyped on one
    side only): a programming error, refused before anything is called."""


def check_layout(lib: ctypes.CDLL, c_name: str, mirror: type[ctypes.Structure]) -> None:
    """Compare C's ``c_name`` with its ctypes ``mirror``: the library's ``<c_name>_layout``
    reports the struct's size and each field's name, offset and size (offsetof, sizeof);
    a field missing on one side, at another offset or of another size, or another total
    size raises ``LayoutMismatch`` naming it."""
    report = getattr(lib, f"{c_name}_layout")
    report.argtypes = [ctypes.POINTER(ctypes.c_int64), ctypes.c_int64, ctypes.POINTER(ctypes.c_char_p)]
    report.restype = ctypes.c_int64
    out, names = (ctypes.c_int64 * 1024)(), ctypes.c_char_p()
    count = min(report(out, len(out), ctypes.byref(names)), len(out))
    c_names = (names.value or b"").decode().rstrip(",").split(",")
    in_c = {name: (out[1 + 2 * k], out[2 + 2 * k]) for k, name in enumerate(c_names) if 2 + 2 * k < count}
    in_mirror = {
        name: (getattr(mirror, name).offset, getattr(mirror, name).size) for name, *_ in mirror._fields_
    }
    problems = [f"field {name!r} only in C" for name in in_c if name not in in_mirror]
    problems += [f"field {name!r} only in the mirror" for name in in_mirror if name not in in_c]
    for name, (offset, size) in in_mirror.items():
        if name in in_c and in_c[name] != (offset, size):
            c_offset, c_size = in_c[name]
            problems.append(
                f"field {name!r} at offset {c_offset} in C, {offset} in the mirror"
                if c_offset != offset
                else f"field {name!r} of size {c_size} in C, {size} in the mirror"
            )
    if not problems and out[0] != ctypes.sizeof(mirror):
        problems.append(f"size {out[0]} bytes in C, {ctypes.sizeof(mirror)} in the mirror")
    if problems:
        raise LayoutMismatch(
            f"C struct {c_name} and its ctypes mirror {mirror.__name__} disagree: {problems[0]}"
            + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")
        )


@contextlib.contextmanager
def silenced(fd: int) -> Iterator[None]:
    """File descriptor ``fd`` (1: stdout, 2: stderr) to /dev/null for a native library's
    own prints (PyBullet's banner and importer, urdfdom's parse errors: what matters comes
    back as a value or an exception); left as it is where it cannot be duplicated."""
    if fd in (1, 2):  # what Python has buffered goes out first, not into /dev/null
        (sys.stdout if fd == 1 else sys.stderr).flush()
    try:
        saved = os.dup(fd)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), fd)
        yield
    finally:
        with contextlib.suppress(OSError, AttributeError):  # C stdio's buffer, printed while silenced
            ctypes.CDLL(None).fflush(None)
        os.dup2(saved, fd)
        os.close(saved)


class CallKind(enum.IntEnum):
    """The signatures ``bind`` calls (``native_call.c``'s kinds): the bound pointers first,
    then what each call passes."""

    VOID_P = 0  # void f(void *a); () -> None
    INT_P = 1  # int64_t f(void *a); () -> int
    INT_PP = 2  # int f(void *a, void *b); () -> int
    CASADI = 3  # int f(arg, res, iw, w, mem 0), CasADi's generated signature; () -> int
    VOID_PD = 4  # void f(void *a, double x); (x) -> None
    INT_PDLD = 5  # int64_t f(void *a, double x, int64_t n, double y); (x, n, y) -> int


_POINTERS = {CallKind.INT_PP: 2, CallKind.CASADI: 4}  # the bound pointers of each kind (else 1)


class CallFallbackWarning(UserWarning):
    """The compiled calls go through ctypes (no Python headers to build ``mh_call``)."""


@functools.cache
def _call_module() -> ModuleType | None:
    """``mh_call`` built and loaded once, or None without the headers (``bind`` then
    returns ctypes' own calls)."""
    try:
        source = ("native_call.c", Path(__file__).with_name("native_call.c").read_text())
        return build_module([source], "mh_call", "compiled calls")[0]
    except NoCompiler as exc:
        warnings.warn(f"{exc}; compiled functions are called through ctypes (slower)", CallFallbackWarning, 2)
        return None


def bind(function: ctypes._CFuncPtr, kind: CallKind, *pointers: int) -> Callable[..., int | None]:
    """``function`` (of a loaded library, of ``kind``'s signature: its ctypes argtypes and
    restype set for the fallback) bound to its first ``pointers`` (addresses the caller
    keeps alive). The result is called with the rest of the arguments and returns what the
    function does (None for void). It calls through ``mh_call`` (native_call.c), ~0.1 us
    where ctypes costs ~1 (and ~8 us, not ~3, the first call after the caches went cold);
    without the Python headers, through ctypes (a ``CallFallbackWarning`` says so once)."""
    if len(pointers) != _POINTERS.get(kind, 1) or not all(pointers):
        raise ValueError(f"{kind.name} binds {_POINTERS.get(kind, 1)} non-null pointers, got {pointers}")
    module = _call_module()
    if module is None:
        return functools.partial(function, *pointers, *((0,) if kind is CallKind.CASADI else ()))
    return module.Call(ctypes.cast(function, ctypes.c_void_p).value, int(kind), *pointers)
