"""The schemas the log and the live view carry, read the way Foxglove and Lichtblick read them
(``foxglove_reader``), and validated the way validators do, under draft 7 (ajv's default) and 2020-12."""

from __future__ import annotations

import json
from typing import Annotated

import jsonschema
import msgspec
import pytest
from foxglove_reader import Refused, datatypes, field_type
from hypothesis import given
from hypothesis import strategies as st
from test_records import every_record

from agents.plugins import builtins, topics
from protocol.errors import WireError
from protocol.keys import schema_name, topics_for
from protocol.recording import topic_schema
from protocol.records import CoverageStateMsg, RobotEvent
from protocol.schema import json_schema
from protocol.wire import decode, encode

DRAFTS = (jsonschema.Draft7Validator, jsonschema.Draft202012Validator)
RUN_TOPICS = [  # every built-in algorithm's topics (the plugins' state records among them), and the common state's
    *(t for a in builtins().values() for t in topics(a)),
    *topics_for(CoverageStateMsg, None)[:1],
]
KINDS = sorted({t.kind for t in RUN_TOPICS}, key=schema_name)


def _walk(node):
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _walk(value)
    elif isinstance(node, list):
        for value in node:
            yield from _walk(value)


@pytest.mark.parametrize("kind", KINDS, ids=schema_name)
def test_every_topics_schema_is_one_both_apps_read_and_every_draft_reads_alike(kind):
    name, data = topic_schema(kind)
    schema = json.loads(data)
    types = datatypes(schema, name)  # raises Refused where either app would show an error
    assert schema["title"] == name and types[name]
    for draft in DRAFTS:
        draft.check_schema(schema)
    keywords = {k for node in _walk(schema) for k in node}
    assert not keywords & {"$schema", "$ref", "$defs", "prefixItems", "anyOf", "discriminator", "nullable"}
    assert all(node.get("items") is not False for node in _walk(schema))  # a tuple to draft 2020-12 only
    assert not any(node.get("type") == "null" or isinstance(node.get("type"), list) for node in _walk(schema))


def test_the_events_are_one_object_with_a_kind_and_each_kind_requires_its_own_fields():
    schema = json_schema(RobotEvent, "rac.Event")
    assert schema["properties"]["kind"] == {"type": "string", "enum": ["mode", "phase", "tour", "rejected", "runtime"]}
    mode = {"kind": "mode", "robot": 0, "seq": 0, "stamp": 1.0, "tick": 2, "mode": "explore", "phase": "stopped"}
    for draft in DRAFTS:
        v = draft(schema)
        assert v.is_valid(mode)
        assert not v.is_valid({k: x for k, x in mode.items() if k != "tick"})  # a mode event names its tick
        assert not v.is_valid({**mode, "count": 3})  # a field of another kind
        assert not v.is_valid({**mode, "kind": "dance"})


# ----------------------------------------------------------------------------- the reader's rules, planted

OBJECT = {"type": "object", "properties": {}}


def _with(prop: dict) -> dict:
    return {"type": "object", "properties": {"p": prop}}


@pytest.mark.parametrize(
    "schema, message",
    [
        ({"properties": {}}, 'expected "type": "object"'),  # a tagged union's root: anyOf, no type
        ({"anyOf": [OBJECT, OBJECT]}, 'expected "type": "object"'),
        ({"type": "object"}, "without properties"),  # Foxglove iterates them unguarded
        (_with({"type": "array", "prefixItems": [{"type": "number"}] * 2, "items": False}), "array items"),
        (_with({"type": "array", "items": [{"type": "number"}, {"type": "number"}]}), "array items"),
        (_with({"type": "array"}), "array items"),
        (_with({"type": "array", "items": {"type": "array", "items": {"type": "number"}}}), "array item p"),
        (_with({"enum": ["a", "b"]}), "unsupported type None for p"),
        (_with({"anyOf": [{"type": "number"}, {"type": "null"}]}), "unsupported type None"),
        (_with({"type": ["number", "null"]}), "unsupported type"),
        (_with({"type": "null"}), "unsupported type 'null'"),
        (_with({"type": "string", "contentEncoding": "base16"}), "contentEncoding"),
        (_with({"type": "array", "items": {"type": "string", "contentEncoding": "base64"}}), "contentEncoding"),
        (_with({"oneOf": [{"const": "a"}, {"const": "b"}]}), "oneOf alternatives must have number values"),
        (_with({"type": "object"}), "without properties"),
    ],
)
def test_the_reader_refuses_what_the_apps_refuse(schema, message):
    with pytest.raises(Refused, match=message):
        datatypes(schema, "t")


def test_the_reader_takes_what_the_apps_take_and_resolves_message_paths():
    schema = {
        "type": "object",
        "properties": {
            "position": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}},
            "robots": {"type": "array", "items": {"type": "object", "properties": {"cost": {"type": "number"}}}},
            "tick": {"type": "integer", "minimum": 0},
            "data": {"type": "string", "contentEncoding": "base64"},
            "level": {"oneOf": [{"title": "INFO", "const": 2}, {"title": "WARN", "const": 3}]},
            "ids": {"type": "array", "items": {"type": "integer"}},
        },
    }
    types = datatypes(schema, "t")
    assert field_type(types, "t", "position.x") == ("float64", False)
    assert field_type(types, "t", "robots[3].cost") == ("float64", False)
    assert field_type(types, "t", "tick") == ("uint32", False)
    assert field_type(types, "t", "data") == ("uint8", True)
    assert field_type(types, "t", "ids") == ("int32", True)
    assert ("INFO", "uint32", False) in types["t"]
    with pytest.raises(KeyError):
        field_type(types, "t", "position.z")


def test_msgspecs_own_schemas_of_tuples_and_nullables_are_refused():
    """What the log carried before it had schemas of its own (rac 0.1): msgspec's, for tuple points,
    rows of samples and nullable numbers. The reader refuses each, as Foxglove did."""

    class Old(msgspec.Struct):
        position: tuple[float, float]
        samples: tuple[tuple[float, float, float], ...]
        cost: float | None

    _, components = msgspec.json.schema_components([Old])
    for field in ("position", "samples", "cost"):
        schema = {"type": "object", "properties": {field: components["Old"]["properties"][field]}}
        with pytest.raises(Refused):
            datatypes(schema, "rac.Old")
        if field == "position":  # and under draft 7, items: false refuses every real point
            assert not jsonschema.Draft7Validator(schema).is_valid({"position": [0.1, 0.2]})
            assert jsonschema.Draft202012Validator(schema).is_valid({"position": [0.1, 0.2]})


class _Nullable(msgspec.Struct):
    cost: float | None


class _Tuple(msgspec.Struct):
    pair: tuple[float, str]


class _Rows(msgspec.Struct):
    rows: tuple[tuple[float, ...], ...]


class _ArrayLike(msgspec.Struct, array_like=True):
    x: float


class _HasArrayLike(msgspec.Struct):
    inner: _ArrayLike


class _Bytes(msgspec.Struct):
    chunks: tuple[bytes, ...]


class _IntKeys(msgspec.Struct):
    counts: dict[int, int]


@pytest.mark.parametrize(
    "kind, message",
    [
        (_Nullable, "a nullable type"),
        (_Tuple, "a tuple of mixed"),
        (_Rows, "an array of arrays"),
        (_HasArrayLike, "encoded as an array"),
        (_Bytes, "an array of base64 strings"),
        (_IntKeys, "keys must be strings"),
        (int | str, "a union of 2 types"),
        (Annotated[float, msgspec.Meta(ge=0)], "a channel's schema must be an object"),
    ],
)
def test_a_record_the_apps_could_not_read_cannot_get_a_schema(kind, message):
    with pytest.raises(TypeError, match=message):
        json_schema(kind, "rac.Bad")


# ----------------------------------------------------------------------------- decoder and schema agree


def _variants(wire: dict) -> list[dict]:
    """Each field of a real message left out, nulled, retyped and nested; and a field added."""
    out = [wire, {**wire, "extra": 1}]
    for key, value in wire.items():
        out.append({k: v for k, v in wire.items() if k != key})
        for other in (None, "x", 1, 1.5, True, [], {}, [value], {"x": value}):
            out.append({**wire, key: other})
        if isinstance(value, dict) and value:
            first = next(iter(value))
            out.append({**wire, key: {**value, first: None}})
            out.append({**wire, key: {k: v for k, v in value.items() if k != first}})
        if isinstance(value, list) and value and isinstance(value[0], dict):
            first = next(iter(value[0]))
            out.append({**wire, key: [{**value[0], first: None}, *value[1:]]})
    return out


def _kind_of(record):
    return RobotEvent if type(record).__name__.endswith("Event") else type(record)


@pytest.mark.parametrize("record", every_record(), ids=lambda r: type(r).__name__)
def test_what_the_decoder_accepts_validates_under_both_drafts_and_the_drafts_agree(record):
    kind = _kind_of(record)
    schema = json_schema(kind, schema_name(kind))
    validators = [draft(schema) for draft in DRAFTS]
    accepted = 0
    for variant in _variants(json.loads(encode(record))):
        verdicts = {v.is_valid(variant) for v in validators}
        assert len(verdicts) == 1, f"draft 7 and 2020-12 disagree on {variant}"
        try:
            decode(kind, json.dumps(variant).encode())
        except WireError:
            continue
        accepted += 1
        assert verdicts == {True}, f"decoded, yet its schema refuses it: {variant}"
    assert accepted >= 1  # the record itself, at least


def _paths(node, path=()):
    yield path
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _paths(value, (*path, key))
    elif isinstance(node, list):
        for k, value in enumerate(node[:3]):
            yield from _paths(value, (*path, k))


def _set(node, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(node, dict):
        return {**node, head: _set(node[head], rest, value)}
    return [*node[:head], _set(node[head], rest, value), *node[head + 1 :]]


json_leaf = st.none() | st.booleans() | st.integers(-3, 10**20) | st.floats() | st.text(max_size=3)
json_value = st.recursive(
    json_leaf, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=2), c, max_size=3)
)


@given(record=st.sampled_from(every_record()), pick=st.integers(0, 10**6), value=json_value)
def test_any_value_anywhere_that_the_decoder_takes_is_one_the_schema_takes(record, pick, value):
    kind = _kind_of(record)
    wire = json.loads(encode(record))
    paths = list(_paths(wire))
    variant = _set(wire, paths[pick % len(paths)], value)
    validators = [draft(json_schema(kind, schema_name(kind))) for draft in DRAFTS]
    verdicts = {v.is_valid(variant) for v in validators}
    assert len(verdicts) == 1
    try:
        decode(kind, json.dumps(variant).encode())
    except (WireError, ValueError):  # ValueError: json.dumps of a float out of JSON's range never happens here
        return
    assert verdicts == {True}, f"decoded, yet its schema refuses it: {variant}"


def test_the_log_format_page_names_every_topic_schema_and_field():
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "docs" / "log-format.md").read_text()
    for topic in RUN_TOPICS:
        name = schema_name(topic.kind)
        assert f"`{name}`" in page, name
        shown = "/" + "/".join("<i>" if c == "{id}" else c for c in topic.pattern)
        assert f"`{shown}" in page, shown
        if name.startswith("foxglove."):
            continue
        schema = json_schema(topic.kind, name)
        nested = [p.get("items", p).get("properties", {}) for p in schema["properties"].values()]
        for field in [*schema["properties"], *(f for props in nested for f in props if f not in ("x", "y"))]:
            assert f"`{field}`" in page, f"{name}.{field} is not described in docs/log-format.md"
