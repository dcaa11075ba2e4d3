"""``controllers/frozen.py``'s quick ``__init__`` builds exactly what ``dataclasses``' own
would, and leaves the class frozen."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pkgutil

import numpy as np
import pytest

import minihumanoid.controllers as controllers_package
from minihumanoid.controllers.controller import ControllerState
from minihumanoid.controllers.frozen import quick_init


def _quick_classes() -> list[type]:
    found = []
    for info in pkgutil.walk_packages(controllers_package.__path__, "minihumanoid.controllers."):
        module = importlib.import_module(info.name)
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if cls.__module__ == module.__name__ and hasattr(cls.__init__, "__wrapped_dataclass_init__"):
                found.append(cls)
    return found


QUICK = _quick_classes()


def test_the_cycle_records_are_the_ones_built_quickly():
    names = {cls.__name__ for cls in QUICK}
    assert {"CycleRecord", "ControllerState", "GaitReference", "StateEstimate", "ComZmpStep"} <= names


@pytest.mark.parametrize("cls", QUICK, ids=lambda cls: cls.__name__)
def test_quick_init_builds_what_the_dataclass_init_builds(cls):
    fields = dataclasses.fields(cls)
    values = [object() for _ in fields]
    quick = cls(*values)
    reference = object.__new__(cls)
    cls.__init__.__wrapped_dataclass_init__(reference, *values)
    assert quick.__dict__ == reference.__dict__
    assert list(quick.__dict__) == [f.name for f in fields]
    by_name = cls(**{f.name: v for f, v in zip(fields, values, strict=True)})
    assert by_name.__dict__ == quick.__dict__
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(quick, fields[0].name, 1.0)
    with pytest.raises(TypeError):
        cls(*values, object())  # one too many
    missing = dataclasses.MISSING
    required = [f for f in fields if f.default is missing and f.default_factory is missing]
    with pytest.raises(TypeError):
        cls(*values[: len(required) - 1])
    changed = dataclasses.replace(quick, **{fields[0].name: "new"})
    assert getattr(changed, fields[0].name) == "new" and getattr(quick, fields[0].name) is values[0]
    assert inspect.signature(cls).parameters.keys() == {f.name: 0 for f in fields}.keys()


def test_defaults_and_default_factories_are_kept():
    a = ControllerState(None, None, None, np.zeros(3))
    b = ControllerState(None, None, None, np.zeros(3))
    assert np.array_equal(a.ankle_offsets, np.zeros(4)) and a.ankle_offsets is not b.ankle_offsets
    given = np.ones(4)
    assert ControllerState(None, None, None, np.zeros(3), given).ankle_offsets is given

    @quick_init
    @dataclasses.dataclass(frozen=True)
    class WithDefault:
        a: int
        b: str = "b"

    assert WithDefault(1).__dict__ == {"a": 1, "b": "b"} and WithDefault(1, "c").b == "c"

    @quick_init
    @dataclasses.dataclass(frozen=True)
    class Shadowing:  # fields named like the instance, its dict or a builtin
        self: int
        state: int
        object: int = 3

    assert Shadowing(1, 2).__dict__ == {"self": 1, "state": 2, "object": 3}


def test_a_class_it_cannot_serve_exactly_is_refused():
    @dataclasses.dataclass
    class Mutable:
        a: int

    @dataclasses.dataclass(frozen=True)
    class Checked:
        a: int

        def __post_init__(self) -> None:
            pass

    @dataclasses.dataclass(frozen=True)
    class KeywordOnly:
        a: int = dataclasses.field(kw_only=True)

    @dataclasses.dataclass(frozen=True)
    class Clashing:  # a field named like the generated code's own locals
        _qi_state: int

    for cls in (Mutable, Checked, KeywordOnly, Clashing, int):
        with pytest.raises(TypeError, match="quick_init"):
            quick_init(cls)
