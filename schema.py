"""Typed documents: one way to read a file and one validator for every schema (DESIGN §2).

The daemon's TOML configuration, scenario files and ``sim --set`` values are declared as
msgspec Structs (``runtime/config_schema.py``, ``sim/scenarios.py``) whose annotations carry
the ranges (``Meta(ge=…, le=…)``), the choices (``Literal``) and a description; this module
decodes into them and turns msgspec's error into one line that starts with the key::

    loop.rate_hz: 5000.0 is outside [1, 2000]
    timeline[1].mode: 'run' is not one of walk, stand
    controller.K: expected 3 values, got 2

``read_document`` reads the file first, refusing what is not a regular text file of a sane
size without blocking (a FIFO, ``/dev/zero``, a directory) and naming the path in at most
``SHOWN_PATH_CHARS`` characters; ``parse_toml`` refuses nesting too deep for the parser.
Every bound is finite, so NaN and infinities never pass a numeric field.
"""

from __future__ import annotations

import errno
import math
import os
import re
import stat
import tomllib
from typing import Annotated, Any, TypeVar

import msgspec
from msgspec import Meta

T = TypeVar("T")

DOCUMENT_LIMIT_BYTES = 64 * 1024 * 1024  # a 100k-point scenario is ~5 MB
SHOWN_PATH_CHARS = 120  # a path beyond this is shown by its ends


class DocumentError(ValueError):
    """A file that cannot be read as a document; the message starts with the path."""


class SchemaError(ValueError):
    """A value that does not fit its schema; the message starts with the key."""


def shown_path(path: object) -> str:
    """``path`` as one printable line of bounded length (an overlong path by its ends)."""
    text = os.fsdecode(path) if isinstance(path, bytes | os.PathLike) else str(path)
    text = text.encode("unicode_escape", "backslashreplace").decode("ascii").replace("\\\\", "\\")
    if len(text) > SHOWN_PATH_CHARS:
        half = SHOWN_PATH_CHARS // 2 - 2
        text = f"{text[:half]}...{text[-half:]} ({len(text)} characters)"
    return text


_KINDS = {
    stat.S_IFDIR: "is a directory",
    stat.S_IFIFO: "is a FIFO",
    stat.S_IFCHR: "is a character device",
    stat.S_IFBLK: "is a block device",
    stat.S_IFSOCK: "is a socket",
}


def not_a_regular_file(path: str | os.PathLike, what: str = "file") -> str | None:
    """Why ``path`` is not a regular file to read (one line naming it), or None. Never opens
    it, so a FIFO or a device is named, not waited on."""
    name = shown_path(path)
    if "\x00" in os.fsdecode(path):
        return f"{name}: the path holds a null byte"
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return f"{name}: no such file"
    except OSError as exc:
        return f"{name}: cannot read: {exc.strerror or exc}"
    if not stat.S_ISREG(mode):
        return f"{name}: {_KINDS.get(stat.S_IFMT(mode), 'is not a regular file')}, not a {what}"
    return None


def read_document(
    path: str | os.PathLike, what: str = "file", limit_bytes: int = DOCUMENT_LIMIT_BYTES
) -> str:
    """The UTF-8 text of the regular file ``path``; ``DocumentError`` names the path and
    what is wrong. Opened non-blocking, so a FIFO or a device is refused, never waited on."""
    name = shown_path(path)
    if "\x00" in os.fsdecode(path):
        raise DocumentError(f"{name}: the path holds a null byte")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        if exc.errno == errno.ENOENT:
            raise DocumentError(f"{name}: no such file") from None
        if exc.errno == errno.EISDIR:
            raise DocumentError(f"{name}: is a directory, not a {what}") from None
        raise DocumentError(f"{name}: cannot read: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            kind = _KINDS.get(stat.S_IFMT(info.st_mode), "is not a regular file")
            raise DocumentError(f"{name}: {kind}, not a {what}")
        if info.st_size > limit_bytes:
            raise DocumentError(f"{name}: {info.st_size} bytes, more than a {what} may hold ({limit_bytes})")
        with os.fdopen(fd, "rb", closefd=False) as stream:
            data = stream.read(limit_bytes + 1)
    except OSError as exc:
        raise DocumentError(f"{name}: cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > limit_bytes:  # grew while read
        raise DocumentError(f"{name}: more than a {what} may hold ({limit_bytes} bytes)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise DocumentError(f"{name}: not a text (UTF-8) file") from None


def parse_toml(text: str, where: str) -> dict[str, Any]:
    """``text`` parsed as TOML; ``DocumentError`` names ``where`` (tomllib recurses, so a
    value nested thousands deep is refused as such, not as a crash)."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DocumentError(f"{where}: not valid TOML: {exc}") from None
    except RecursionError:
        raise DocumentError(f"{where}: not valid TOML: values nested too deep") from None


# -- types with their ranges (every bound finite: NaN and infinities never pass) ---------------


def Number(low: float, high: float, description: str = "") -> object:  # noqa: N802 - a type
    """A float within [low, high]."""
    return (
        Annotated[float, Meta(ge=low, le=high, description=description)]
        if description
        else (Annotated[float, Meta(ge=low, le=high)])
    )


def Integer(low: int, high: int, description: str = "") -> object:  # noqa: N802 - a type
    """An int within [low, high]."""
    return (
        Annotated[int, Meta(ge=low, le=high, description=description)]
        if description
        else (Annotated[int, Meta(ge=low, le=high)])
    )


def Numbers(low: float, high: float, count: int, description: str) -> object:  # noqa: N802
    """``count`` floats, each within [low, high]."""
    return Annotated[
        list[Number(low, high)], Meta(min_length=count, max_length=count, description=description)
    ]


# -- decoding and its errors ---------------------------------------------------------------

_AT = re.compile(r"^(?P<message>.*?)(?: - at `\$(?P<path>.*)`)?$", re.DOTALL)
_SEGMENT = re.compile(r"\.([^.\[]+)|\[(\d+)\]|\[\.\.\.\]")
_WORDS = {
    "float": "a number",
    "int": "an integer",
    "bool": "true or false",
    "str": "a string",
    "array": "a list",
    "object": "a table",
    "null": "nothing",
}


def convert(data: object, type_: type[T], where: str = "") -> T:
    """``data`` (parsed TOML or JSON) decoded into ``type_``; ``SchemaError`` starts with
    the key (``where`` prefixes it) and says what was wrong with which value."""
    try:
        return msgspec.convert(data, type_, strict=True)
    except msgspec.ValidationError as exc:
        raise SchemaError(_explain(str(exc), data, type_, where)) from None
    except RecursionError:
        raise SchemaError(f"{where or 'value'}: nested too deep") from None


def json_schema(type_: type) -> dict[str, Any]:
    """The JSON Schema of ``type_`` (for editors: ranges, choices and descriptions)."""
    return msgspec.json.schema(type_)


def _segments(path: str) -> list[str | int | None]:
    out: list[str | int | None] = []
    for name, index in _SEGMENT.findall(path):
        out.append(name if name else int(index) if index else None)  # None: a dict key msgspec hides
    return out


def _key(where: str, segments: list[str | int | None]) -> str:
    key = where
    for s in segments:
        if isinstance(s, int):
            key += f"[{s}]"
        elif s is not None:
            key = f"{key}.{s}" if key else s
    return key


def _walk(data: object, info: Any, segments: list[str | int | None]) -> tuple[object, Any, dict]:
    """The value, the type information and its ``Meta(extra=…)`` at ``segments``."""
    for s in segments:
        info = _plain(info)
        if isinstance(s, str):
            data = data.get(s) if isinstance(data, dict) else None
            fields = getattr(info, "fields", ())
            info = next((f.type for f in fields if f.encode_name == s), None)
        elif isinstance(s, int):
            data = data[s] if isinstance(data, list | tuple) and s < len(data) else None
            items = getattr(info, "item_types", None)  # a tuple's, one per index
            info = items[s] if items is not None and s < len(items) else getattr(info, "item_type", None)
        else:
            data, info = None, getattr(info, "value_type", None)
    extra = getattr(info, "extra", None) or {}
    return data, _plain(info), extra


# what an optional field's union holds besides its type (msgspec names UNSET's type by version)
_ABSENT = tuple(
    t for t in (getattr(msgspec.inspect, n, None) for n in ("UnsetType", "NoneType")) if isinstance(t, type)
)


def _plain(info: Any) -> Any:
    """The type under its metadata; of a union with UNSET or None (an optional field), the
    other; of a table-or-boolean union (``ankle_damping``), the table."""
    if isinstance(info, msgspec.inspect.Metadata):
        info = info.type
    if isinstance(info, msgspec.inspect.UnionType):
        members = [t for t in info.types if not isinstance(t, _ABSENT)]
        nodes = [t for t in members if hasattr(t, "fields")]
        if len(members) == 1 or len(nodes) == 1:
            return _plain(members[0] if len(members) == 1 else nodes[0])
    return info


def _shown(value: object) -> str:
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        return f"a {len(str(abs(value)))}-digit integer"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _bounds(info: Any) -> str:
    low = getattr(info, "ge", None)
    low = getattr(info, "gt", None) if low is None else low
    high = getattr(info, "le", None)
    high = getattr(info, "lt", None) if high is None else high
    low = -math.inf if low is None else low
    high = math.inf if high is None else high
    return f"[{low:g}, {high:g}]"


def _explain(text: str, data: object, type_: type, where: str) -> str:
    match = _AT.match(text)
    message, path = match["message"], match["path"] or ""
    segments = _segments(path)
    key = _key(where, segments)
    root = msgspec.inspect.type_info(type_)
    value, info, extra = _walk(data, root, segments)
    if m := re.fullmatch(r"Object contains unknown field `(.*)`", message):
        allowed = ", ".join(f.encode_name for f in getattr(info, "fields", ()))
        return f"{_key(key, [m[1]])}: unknown key (allowed: {allowed})"
    if m := re.fullmatch(r"Object missing required field `(.*)`", message):
        return f"{_key(key, [m[1]])}: missing"
    prefix = f"{key}: " if key else ""
    if message == "Number out of range" or re.fullmatch(r"Expected `(float|int)` [<>]=? .*", message):
        unit = f" {extra['unit']}" if "unit" in extra else ""
        return f"{prefix}{_shown(value)} is outside {_bounds(info)}{unit}"
    if m := re.fullmatch(r"Expected `array` of length ([<>]=) (\d+)", message):
        low, high = getattr(info, "min_length", None), getattr(info, "max_length", None)
        if hasattr(info, "item_types"):  # a tuple
            low = high = len(info.item_types)
        count = len(value) if isinstance(value, list) else "?"
        wanted = (
            f"{low}" if low == high else f"{low or 0} to {high}" if high is not None else f"at least {low}"
        )
        return f"{prefix}expected {wanted} values, got {count}"
    if m := re.fullmatch(r"Expected `array` of length (\d+), got (\d+)", message):  # a tuple
        return f"{prefix}expected {m[1]} values, got {m[2]}"
    if m := re.fullmatch(r"Expected `str` matching regex .*", message):
        return f"{prefix}{_shown(value)} is not {extra.get('means', 'a valid value')}"
    if m := re.fullmatch(r"Invalid enum value (.*)", message):
        choices = ", ".join(str(v) for v in getattr(info, "values", ()))
        return f"{prefix}{m[1]} is not one of {choices}"
    if m := re.fullmatch(r"Expected `(.*)`, got `(.*)`", message):
        words = " or ".join(_WORDS.get(w.strip(), w.strip()) for w in m[1].split("|"))
        return f"{prefix}expected {words}, got {_shown(value)}"
    if m := re.fullmatch(r"([A-Za-z_][\w]*): (.*)", message, re.DOTALL):  # a rule of __post_init__
        return f"{_key(key, [m[1]])}: {m[2]}"
    return f"{prefix}{message}"
