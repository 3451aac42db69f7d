"""The rules by which Foxglove and Lichtblick turn a channel's JSON Schema into message datatypes.

Written from reading ``parseJsonSchema`` in ``packages/mcap-support/src/parseJsonSchema.ts`` of
foxglove/studio and lichtblick-suite/lichtblick (the apps run it on every ``jsonschema`` channel and show
an error for the channel when it throws). The rules, as the two readers apply them:

- every schema it visits, the root included, must say ``"type": "object"``; Foxglove's version also needs
  ``properties`` (it iterates ``schema.properties`` without a default), Lichtblick's takes none as empty;
- a property with ``oneOf`` must list alternatives that all have a number ``const`` (each becomes a
  constant named by its ``title``), else it throws;
- otherwise its ``type`` must be one of boolean, string, number, integer, object (visited the same way)
  or array; ``null``, a list of types or no type throws;
- a string's ``contentEncoding`` may only be absent or ``base64`` (then it is bytes);
- an array's ``items`` must be a schema whose ``type`` is boolean, string (without contentEncoding),
  number, integer or object (visited); anything else, a tuple (``items`` as a list or ``false``) or no
  ``items`` at all, throws.

``datatypes`` returns what the apps would build: type name -> [(field, type, is_array)], so message
paths (``/robot/3/state.position.x``) can be resolved the way the Plot panel resolves them.
"""

from __future__ import annotations

from typing import Any

Fields = list[tuple[str, str, bool]]


class Refused(ValueError):
    """The reader throws on this schema: the app shows an error for the channel instead of its data."""


def _integer_type(schema: dict[str, Any]) -> str:
    low = schema.get("minimum", schema.get("exclusiveMinimum"))
    return "uint32" if isinstance(low, int | float) and low >= 0 else "int32"


def _visit(schema: Any, name: str, path: list[str], out: dict[str, Fields], *, foxglove: bool) -> None:
    if not isinstance(schema, dict) or schema.get("type") != "object":
        got = schema.get("type") if isinstance(schema, dict) else schema
        raise Refused(f'expected "type": "object" for schema {name}, got {got!r}')
    properties = schema.get("properties")
    if properties is None:
        if foxglove:
            raise Refused(f"{name}: an object schema without properties (Foxglove iterates them unguarded)")
        properties = {}
    if not isinstance(properties, dict):
        raise Refused(f"{name}: properties must be an object")
    fields: Fields = []
    for field, sub in properties.items():
        where = ".".join([*path, field]) or field
        if not isinstance(sub, dict):
            raise Refused(f"{where}: a property schema must be an object, got {sub!r}")
        if isinstance(sub.get("oneOf"), list):
            alternatives = sub["oneOf"]
            if not all(isinstance(a, dict) and type(a.get("const")) in (int, float) for a in alternatives):
                raise Refused(f"unsupported type for {where}: oneOf alternatives must have number values")
            fields += [(str(a.get("title")), "uint32", False) for a in alternatives]
            fields.append((field, "uint32", False))
            continue
        kind = sub.get("type")
        if kind == "boolean":
            fields.append((field, "bool", False))
        elif kind == "string":
            encoding = sub.get("contentEncoding")
            if encoding is None:
                fields.append((field, "string", False))
            elif encoding == "base64":
                fields.append((field, "uint8", True))
            else:
                raise Refused(f"unsupported contentEncoding {encoding!r} in {where}")
        elif kind == "number":
            fields.append((field, "float64", False))
        elif kind == "integer":
            fields.append((field, _integer_type(sub), False))
        elif kind == "object":
            nested = f"{name}.{field}"
            _visit(sub, nested, [*path, field], out, foxglove=foxglove)
            fields.append((field, nested, False))
        elif kind == "array":
            items = sub.get("items")
            if not isinstance(items, dict):
                raise Refused(f"{where}: array items must be one schema, got {items!r}")
            item_kind = items.get("type")
            if item_kind == "boolean":
                fields.append((field, "bool", True))
            elif item_kind == "string":
                if items.get("contentEncoding") is not None:
                    raise Refused(f"unsupported contentEncoding for array item {where}")
                fields.append((field, "string", True))
            elif item_kind == "number":
                fields.append((field, "float64", True))
            elif item_kind == "integer":
                fields.append((field, _integer_type(items), True))
            elif item_kind == "object":
                nested = f"{name}.{field}"
                _visit(items, nested, [*path, field], out, foxglove=foxglove)
                fields.append((field, nested, True))
            else:
                raise Refused(f"unsupported type {item_kind!r} for array item {where}")
        else:
            raise Refused(f"unsupported type {kind!r} for {where}")
    out[name] = fields


def datatypes(schema: Any, name: str) -> dict[str, Fields]:
    """The datatypes both apps build from ``schema`` (a channel's schema named ``name``); Refused if either
    app's reader would throw."""
    out: dict[str, Fields] = {}
    _visit(schema, name, [], out, foxglove=False)  # Lichtblick's rules
    foxglove: dict[str, Fields] = {}
    _visit(schema, name, [], foxglove, foxglove=True)  # Foxglove's: the same, and properties required
    return out


def field_type(types: dict[str, Fields], root: str, path: str) -> tuple[str, bool]:
    """The (type, is_array) a message path inside a message resolves to: ``position.x``,
    ``robots[3].centroid_error``. KeyError when a step names no field."""
    current, is_array = root, False
    for step in path.split("."):
        name, _, index = step.partition("[")
        found = {f: (t, a) for f, t, a in types.get(current, [])}
        if name not in found:
            raise KeyError(f"{path}: {current} has no field {name!r} (fields: {sorted(found)})")
        current, is_array = found[name]
        if index:
            if not is_array:
                raise KeyError(f"{path}: {name} is not an array")
            is_array = False
    return current, is_array
