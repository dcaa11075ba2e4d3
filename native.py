"""Build C sources into a shared library once per machine, cache it, load it (ctypes).

Used by the IK and the cycle math (CasADi-generated C plus ``solve.c``) and by the CAN
drivers' per-cycle pass (``drivers/servo_pass.c``); it knows nothing of either. A library
is cached under a hash of its sources, the compiler (path, version, machine) and the
flags, so it is built once and a changed source is rebuilt. Without a working compiler
(``$CC``, else ``cc``/``gcc`` on PATH) ``build`` raises ``NoCompiler`` and the caller
takes its own fallback.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

log = logging.getLogger("minihumanoid.native")
# -ffp-contract=off: no fused multiply-add, so the float32 maths the CAN codec shares with
# the servos' firmware (and every double expression) rounds the same on x86 and ARM
CFLAGS = ("-O3", "-fPIC", "-shared", "-std=c99", "-ffp-contract=off")
_LOADED: dict[Path, ctypes.CDLL] = {}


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


def _library_path(prefix: str, sources: Sequence[tuple[str, str]], compiler: list[str]) -> Path:
    digest = hashlib.sha256()
    for part in (_compiler_identity(tuple(compiler)), *CFLAGS, *(text for _, text in sources)):
        digest.update(part.encode())
        digest.update(b"\0")
    return cache_dir() / f"{prefix}_{digest.hexdigest()[:24]}.so"


def _compile(sources: Sequence[tuple[str, str]], target: Path, compiler: list[str], label: str) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".build-") as tmp:
        files = []
        for name, text in sources:
            files.append(Path(tmp) / name)
            files[-1].write_text(text)
        partial = Path(tmp) / target.name
        started = time.monotonic()
        log.info("compiling the %s to C (once; cached at %s)...", label, target)
        proc = subprocess.run(
            [*compiler, *CFLAGS, "-o", str(partial), *(str(f) for f in files), "-lm"],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            raise NoCompiler(f"{' '.join(compiler)} failed: {proc.stderr.strip()[-2000:]}")
        os.replace(partial, target)  # atomic: a concurrent loader sees all or nothing
        log.info("compiled in %.1f s", time.monotonic() - started)


def build(sources: Sequence[tuple[str, str]], prefix: str, label: str) -> ctypes.CDLL:
    """The loaded library of ``sources`` ((file name, C text) pairs), compiled on first use
    and cached as ``<cache_dir>/<prefix>_<hash>.so``. ``label`` names it in the log and the
    errors. Raises ``NoCompiler`` when there is no working compiler or the build fails."""
    compiler = find_compiler()
    if compiler is None:
        raise NoCompiler(f"no C compiler found (CC={os.environ.get('CC', '')!r}; cc and gcc not on PATH)")
    target = _library_path(prefix, sources, compiler)
    lib = _LOADED.get(target)
    if lib is not None:
        return lib
    try:
        if not target.exists():
            _compile(sources, target, compiler, label)
        try:
            lib = ctypes.CDLL(str(target))
        except OSError as exc:  # a damaged cache entry: build it again, once
            log.warning("cached %s library %s does not load (%s); rebuilding it", label, target, exc)
            _compile(sources, target, compiler, label)
            lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError) as exc:
        raise NoCompiler(f"compiling the {label} failed: {exc}") from exc
    _LOADED[target] = lib
    return lib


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
