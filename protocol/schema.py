"""The JSON Schema of a record kind, written for the programs that read it.

Foxglove and Lichtblick turn a channel's JSON Schema into message datatypes with one reader
(``parseJsonSchema`` in their ``packages/mcap-support``). It takes a root ``"type": "object"`` whose
properties are typed boolean, string (base64 bytes with ``contentEncoding``), number, integer, object or
array, where an array's ``items`` is one schema of a scalar type or an object; ``oneOf`` only of number
constants. It refuses tuples, arrays of arrays, untyped ``enum``, ``anyOf`` (so nullable fields) and a
root without a type. Validators read a schema by its draft, and ajv (the most used) reads draft 7, where
``items: false`` means "no elements" and ``prefixItems`` means nothing.

So the schemas are generated here from the records' own definitions, in the subset of JSON Schema that
the apps' reader takes and that means the same under drafts 7 and 2020-12 (no ``$schema``, no
``$ref``, no tuple forms). A field whose default is None is left out of the message when unknown, and
its schema is its type, not required. A tagged union of records (a robot's events) is one object schema
with the tag ``kind`` and every member's fields; which fields each kind requires and allows is said with
``if``/``then``, which the apps' reader ignores and validators apply. A type this cannot write in that
subset is a TypeError when the schema is made, so a record that the apps could not read cannot be defined.
"""

from __future__ import annotations

import functools
from typing import Any

import msgspec
import msgspec.inspect as mi

SCALARS = ("boolean", "string", "number", "integer")
TAG = "kind"  # the tag field of a union of records
_BOUNDS = (("ge", "minimum"), ("gt", "exclusiveMinimum"), ("le", "maximum"), ("lt", "exclusiveMaximum"))
_KEPT_EXTRA = ("description", "title", "examples")


class _Unreadable(TypeError):
    """A type with no schema the apps' reader takes."""


@functools.cache
def json_schema(kind: Any, title: str) -> dict[str, Any]:
    """The JSON Schema of a record class, or of a tagged union of them, titled ``title`` (its schema name)."""
    try:
        node = _node(mi.type_info(kind), "$")
    except _Unreadable as exc:
        raise TypeError(f"{title}: {exc}") from None
    if node.get("type") != "object":
        raise TypeError(f"{title}: a channel's schema must be an object, got {node.get('type')!r}")
    return {"title": title, **node}


def _node(t: Any, where: str) -> dict[str, Any]:
    if isinstance(t, mi.Metadata):
        out = _node(t.type, where)
        extra = t.extra_json_schema or {}
        return {**out, **{k: v for k, v in extra.items() if k in _KEPT_EXTRA}}
    if isinstance(t, mi.BoolType):
        return {"type": "boolean"}
    if isinstance(t, mi.IntType | mi.FloatType):
        out: dict[str, Any] = {"type": "integer" if isinstance(t, mi.IntType) else "number"}
        for attr, keyword in _BOUNDS:
            value = getattr(t, attr)
            if value is not None:
                out[keyword] = value
        if t.multiple_of is not None:
            out["multipleOf"] = t.multiple_of
        return out
    if isinstance(t, mi.StrType):
        out = {"type": "string"}
        for attr, keyword in (("min_length", "minLength"), ("max_length", "maxLength"), ("pattern", "pattern")):
            if getattr(t, attr) is not None:
                out[keyword] = getattr(t, attr)
        return out
    if isinstance(t, mi.BytesType):
        return {"type": "string", "contentEncoding": "base64"}
    if isinstance(t, mi.LiteralType):
        return _literal(t.values, where)
    if isinstance(t, mi.StructType):
        return _struct(t, where)
    if isinstance(t, mi.VarTupleType | mi.ListType):
        return _array(_node(t.item_type, f"{where}[]"), where, t.min_length, t.max_length)
    if isinstance(t, mi.TupleType):
        items = [_node(i, f"{where}[]") for i in t.item_types]
        if not items or any(i != items[0] for i in items) or items[0]["type"] not in SCALARS:
            raise _Unreadable(f"{where}: a tuple of mixed or non-scalar items (write it as an object)")
        return _array(items[0], where, len(items), len(items))
    if isinstance(t, mi.DictType):
        if not isinstance(t.key_type, mi.StrType):
            raise _Unreadable(f"{where}: a mapping's keys must be strings")
        return {"type": "object", "properties": {}, "additionalProperties": _node(t.value_type, f"{where}.*")}
    if isinstance(t, mi.UnionType):
        if any(isinstance(m, mi.NoneType) for m in t.types):
            raise _Unreadable(f"{where}: a nullable type (give the field a default of None: left out when unknown)")
        if all(isinstance(m, mi.StructType) and m.tag is not None for m in t.types):
            return _tagged_union(t.types, where)
        raise _Unreadable(f"{where}: a union of {len(t.types)} types")
    raise _Unreadable(f"{where}: {type(t).__name__} has no schema the apps read")


def _literal(values: tuple[Any, ...], where: str) -> dict[str, Any]:
    if all(isinstance(v, str) for v in values):
        return {"type": "string", "enum": list(values)}
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return {"type": "integer", "enum": list(values)}
    raise _Unreadable(f"{where}: a literal of mixed types")


def _array(items: dict[str, Any], where: str, low: int | None, high: int | None) -> dict[str, Any]:
    if items.get("type") not in (*SCALARS, "object"):
        raise _Unreadable(f"{where}: an array of {items.get('type')}s (the apps read arrays of scalars or objects)")
    if items["type"] == "string" and "contentEncoding" in items:
        raise _Unreadable(f"{where}: an array of base64 strings")
    out: dict[str, Any] = {"type": "array", "items": items}
    if low:
        out["minItems"] = low
    if high is not None:
        out["maxItems"] = high
    return out


def _fields(t: mi.StructType, where: str) -> tuple[dict[str, Any], list[str]]:
    if t.array_like:
        raise _Unreadable(f"{where}: {t.cls.__name__} is encoded as an array (write it as an object)")
    properties = {f.encode_name: _node(f.type, f"{where}.{f.encode_name}") for f in t.fields}
    return properties, [f.encode_name for f in t.fields if f.required]


def _struct(t: mi.StructType, where: str) -> dict[str, Any]:
    properties, required = _fields(t, where)
    out: dict[str, Any] = {"type": "object", "properties": properties}
    if required:
        out["required"] = required
    if t.forbid_unknown_fields:
        out["additionalProperties"] = False
    return out


def _tagged_union(members: tuple[mi.StructType, ...], where: str) -> dict[str, Any]:
    """One object: the tag, then every member's fields (a name two members share must mean one thing)."""
    if {m.tag_field for m in members} != {TAG}:
        raise _Unreadable(f"{where}: a union of records must be tagged by {TAG!r}")
    properties: dict[str, Any] = {TAG: {"type": "string", "enum": [m.tag for m in members]}}
    cases, everywhere = [], None
    for m in members:
        own, required = _fields(m, where)
        for name, schema in own.items():
            if properties.setdefault(name, schema) != schema:
                raise _Unreadable(f"{where}.{name}: two kinds give it different types")
        everywhere = set(required) if everywhere is None else everywhere & set(required)
        cases.append(
            {
                "if": {"properties": {TAG: {"const": m.tag}}, "required": [TAG]},
                "then": {"required": [TAG, *required], "propertyNames": {"enum": [TAG, *own]}},
            }
        )
    common = [name for name in properties if name in (everywhere or set())]
    return {
        "type": "object",
        "properties": properties,
        "required": [TAG, *common],
        "additionalProperties": False,
        "allOf": cases,
    }


def schema_bytes(kind: Any, title: str) -> bytes:
    """``json_schema`` as the compact JSON a log or a live view registers."""
    return msgspec.json.encode(json_schema(kind, title))
