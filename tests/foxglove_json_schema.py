"""What Foxglove makes of a JSON Schema channel: the rules of its ``parseJsonSchema``
(Lichtblick's and Foxglove's ``packages/mcap-support/src/parseJsonSchema.ts``), as a
checker for the tests. A schema it rejects leaves the channel undecodable in Foxglove (seen
in Foxglove 1.48 in headless Chromium: "Unsupported type undefined for base" for an
``anyOf`` field, "Cannot convert undefined or null to object" for a map without
properties; docs/telemetry.md)."""

from __future__ import annotations


class FoxgloveRejects(ValueError):
    """A schema Foxglove's reader throws on (the message says where)."""


SCALARS = {"boolean": "bool", "number": "float64", "integer": "float64"}


def foxglove_datatypes(schema: dict, type_name: str, path: tuple[str, ...] = ()) -> dict[str, dict]:
    """Every datatype Foxglove derives from ``schema``: type name -> {field: type}."""
    if schema.get("type") != "object":
        raise FoxgloveRejects(f'expected "type": "object" for {type_name}, got {schema.get("type")!r}')
    if not isinstance(schema.get("properties"), dict):
        raise FoxgloveRejects(f"{type_name}: an object without properties")
    fields: dict[str, str] = {}
    datatypes = {type_name: fields}
    for name, field in schema["properties"].items():
        where = ".".join((*path, name))
        if isinstance(field.get("oneOf"), list):
            if not all(isinstance(a.get("const"), int | float) for a in field["oneOf"]):
                raise FoxgloveRejects(f"{where}: oneOf alternatives must have number values")
            fields[name] = "uint32"
            continue
        kind = field.get("type")
        if kind in SCALARS:
            fields[name] = SCALARS[kind]
        elif kind == "string":
            if field.get("contentEncoding") not in (None, "base64"):
                raise FoxgloveRejects(f"{where}: unsupported contentEncoding")
            fields[name] = "string" if field.get("contentEncoding") is None else "uint8[]"
        elif kind == "object":
            nested = f"{type_name}.{name}"
            datatypes |= foxglove_datatypes(field, nested, (*path, name))
            fields[name] = nested
        elif kind == "array":
            items = field.get("items") or {}
            item = items.get("type")
            if item in SCALARS or (item == "string" and items.get("contentEncoding") is None):
                fields[name] = f"{SCALARS.get(item, item)}[]"
            elif item == "object":
                nested = f"{type_name}.{name}"
                datatypes |= foxglove_datatypes(items, nested, (*path, name))
                fields[name] = f"{nested}[]"
            else:
                raise FoxgloveRejects(f"unsupported type {item!r} for array item {where}")
        else:
            raise FoxgloveRejects(f"unsupported type {kind!r} for {where}")
    return datatypes
