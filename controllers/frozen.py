"""Frozen dataclasses built at about the cost of plain ones: the records a control cycle
makes (about a dozen, sixty fields, every 4 ms).

``dataclasses``' own ``__init__`` of a frozen class sets each field through
``object.__setattr__`` (it must step around the class's own ``__setattr__``, which
refuses): ~0.12 us a field here, 0.6 us for a class of four fields against 0.13 for a plain
one. ``quick_init`` gives such a class an ``__init__`` that writes the new instance's dict
directly, the same parameters, defaults and default factories, generated from the fields
as ``dataclasses`` generates its own. The class stays frozen: after ``__init__`` an
assignment still raises ``FrozenInstanceError``, and ``dataclasses.replace`` goes through
the new ``__init__``.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

T = TypeVar("T")


class _Missing:
    """A default factory's parameter when the caller gave none."""

    def __repr__(self) -> str:
        return "<factory>"


_FACTORY = _Missing()


def quick_init(cls: type[T]) -> type[T]:
    """Replace the ``__init__`` of the frozen dataclass ``cls`` by one that writes its
    instance dict (see the module docstring). TypeError for a class it cannot serve
    exactly: not a frozen dataclass, with ``__post_init__``, slots, keyword-only or
    non-init fields."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen:
        raise TypeError(f"quick_init: {cls.__name__} is not a frozen dataclass")
    if hasattr(cls, "__post_init__") or "__slots__" in cls.__dict__:
        raise TypeError(f"quick_init: {cls.__name__} has __post_init__ or slots")
    # the generated code's own names start with _qi_ (a field of that name is refused)
    names: dict[str, object] = {"_qi_FACTORY": _FACTORY}
    arguments, body = ["_qi_self"], ["    _qi_state = _qi_self.__dict__"]
    for f in dataclasses.fields(cls):
        if not f.init or f.kw_only or f.name.startswith("_qi_"):
            raise TypeError(f"quick_init: {cls.__name__}.{f.name} is keyword-only, not in __init__ or _qi_")
        value = f.name
        if f.default_factory is not dataclasses.MISSING:
            names[f"_qi_factory_{f.name}"] = f.default_factory
            arguments.append(f"{f.name}=_qi_FACTORY")
            value = f"_qi_factory_{f.name}() if {f.name} is _qi_FACTORY else {f.name}"
        elif f.default is not dataclasses.MISSING:
            names[f"_qi_default_{f.name}"] = f.default
            arguments.append(f"{f.name}=_qi_default_{f.name}")
        else:
            arguments.append(f.name)
        body.append(f"    _qi_state[{f.name!r}] = {value}")
    source = f"def __init__({', '.join(arguments)}):\n" + "\n".join(body) + "\n"
    exec(source, names)  # noqa: S102 (the fields' own names, as dataclasses itself does)
    init = names["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    init.__wrapped_dataclass_init__ = cls.__init__  # the original, for the tests' comparison
    cls.__init__ = init
    return cls
