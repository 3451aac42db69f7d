"""Loading, validating and writing scenarios (``protocol.scenario`` defines them).

msgspec converts the TOML tables to the scenario's structs, refusing unknown keys and wrong types; when
it refuses, the error is said again in the scenario's own words: the key, what its type and bounds
expect, and the value given. Checks that involve more than one key are in ``protocol.scenario_checks``.

>>> s = load_scenario(None, overrides=["robots.count=4"])
>>> s.robots.count
4
"""

import functools
import json
import math
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from protocol.errors import ConfigError, Described, WireError, one_line
from protocol.files import open_regular
from protocol.scenario import Scenario, Section
from protocol.scenario_checks import validate_relations

# ----------------------------------------------------------------------------- loading


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _bounds(tp: Any) -> tuple[Any, dict[str, float], str]:
    """(the bare type, its numeric bounds, its description) of a field's annotated type."""
    bounds: dict[str, float] = {}
    text = ""
    if typing.get_origin(tp) is Annotated:
        tp, *extras = typing.get_args(tp)
        for meta in extras:
            if isinstance(meta, msgspec.Meta):
                text = meta.description or text
                bounds.update({k: getattr(meta, k) for k in ("ge", "gt", "le", "lt") if getattr(meta, k) is not None})
    return tp, bounds, text


def _type_name(tp: Any) -> str:
    tp, _, _ = _bounds(tp)
    origin = typing.get_origin(tp)
    if tp is bool:
        return "a boolean"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0]).removeprefix('a ').removeprefix('an ')}s"
        return f"a list of {len(args)} " + "/".join(_type_name(a).split(" ", 1)[-1] for a in args)
    if (isinstance(tp, type) and issubclass(tp, Section)) or origin is dict:
        return "a table"
    return str(tp)


_WORDS = {"ge": "at least", "gt": "above", "le": "at most", "lt": "below"}
_TESTS = {"ge": lambda v, b: v >= b, "gt": lambda v, b: v > b, "le": lambda v, b: v <= b, "lt": lambda v, b: v < b}


def _explain(tp: Any, value: Any) -> str:
    """What ``tp`` expects of ``value``, when ``value`` is not one."""
    bare, bounds, _ = _bounds(tp)
    if isinstance(value, float) and not math.isfinite(value) and bare in (float, int):
        return "a finite number"
    if bounds and isinstance(value, (int, float)) and not isinstance(value, bool):
        for name, bound in bounds.items():
            if not _TESTS[name](value, bound):
                return f"a value {_WORDS[name]} {bound}"
    if typing.get_origin(bare) in (typing.Union, types.UnionType) and isinstance(value, (int, float)):
        for member in typing.get_args(bare):  # a number refused by the numeric member's bounds
            if _bounds(member)[0] in (float, int) and _bounds(member)[1]:
                return (
                    _explain(member, value)
                    + " or "
                    + " or ".join(_type_name(m) for m in typing.get_args(bare) if m is not member)
                )
    return _type_name(tp)


def _leaf(path: list[str | int], table: Any, root: type = Scenario) -> tuple[Any, Any, bool]:
    """(the annotated type at ``path`` below ``root``, the value given there, whether it exists)."""
    tp: Any = root
    value = table
    for part in path:
        bare, _, _ = _bounds(tp)
        if typing.get_origin(bare) is tuple:
            args = typing.get_args(bare)
            tp = args[0] if len(args) == 2 and args[1] is Ellipsis else args[min(int(part), len(args) - 1)]
        elif isinstance(bare, type) and issubclass(bare, Section):
            tp = _hints(bare).get(str(part))
        else:
            return tp, value, False
        try:
            value = value[part]
        except (KeyError, IndexError, TypeError):
            return tp, None, False
    return tp, value, True


_PATH = re.compile(r" - at `\$((?:\.[A-Za-z_][A-Za-z0-9_]*|\[\d+\])*)`$")
_UNKNOWN = re.compile(r"Object contains unknown field `([^`]*)`")


def _key(path: list[str | int]) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def _config_error(
    exc: msgspec.ValidationError, table: dict[str, Any], root: type = Scenario, prefix: str = ""
) -> ConfigError:
    """msgspec's refusal of ``table`` as ``root``, said in the scenario's words; keys are named below ``prefix``."""
    message = str(exc)
    m = _PATH.search(message)
    path: list[str | int] = []
    if m:
        for part in re.findall(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]", m.group(1)):
            path.append(part[0] if part[0] else int(part[1]))
        message = message[: m.start()]
    unknown = _UNKNOWN.match(message)
    tp, value, _ = _leaf(path, table, root)
    named = (lambda p: _key([prefix, *p])) if prefix else _key
    if unknown:
        bare, _, _ = _bounds(tp)
        keys = sorted(bare.__struct_fields__) if isinstance(bare, type) and issubclass(bare, Section) else []
        expected = "one of the keys " + ", ".join(keys) if keys else "no keys (this table takes none)"
        return ConfigError(named([*path, unknown.group(1)]), expected, Described("an unknown key"))
    if m is None:  # not about one key: say what msgspec said
        return ConfigError(prefix or "scenario", f"a valid {'table' if prefix else 'scenario'}", Described(message))
    return ConfigError(named(path), _explain(tp, value), value)


def _check_finite(obj: Any, key: str) -> None:
    """TOML has nan and inf; msgspec lets them through unbounded floats."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ConfigError(key, "a finite number", obj)
    if isinstance(obj, Section):
        for name in obj.__struct_fields__:
            _check_finite(getattr(obj, name), f"{key}.{name}" if key else name)
    elif isinstance(obj, tuple):
        for i, v in enumerate(obj):
            _check_finite(v, f"{key}[{i}]")


SCENARIO_BYTES_MAX = 1 << 20  # a scenario file, and a served scenario on the wire


def _set_path(table: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = table
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(dotted, "a key inside a table", part)
        node = child
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``key.sub=value``: the value is read as TOML, or taken as a bare string if it is not TOML."""
    if "=" not in text:
        raise ConfigError(text, "an override of the form key.sub=value", text)
    key, raw = (part.strip() for part in text.split("=", 1))
    if not key:
        raise ConfigError(text, "an override of the form key.sub=value", text)
    if len(raw) > SCENARIO_BYTES_MAX:
        raise ConfigError(key, "a value of at most 1 MiB", Described(f"{len(raw)} bytes"))
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except RecursionError:
        raise ConfigError(key, "a value nested at most a few hundred deep", Described("one nested deeper")) from None
    return key, value


def _one_algorithm(table: dict[str, Any]) -> dict[str, Any]:
    """``table`` with run.algorithm set from algorithm.kind when the latter is given (they may not disagree)."""
    algorithm, run = table.get("algorithm"), table.get("run")
    kind = algorithm.get("kind") if isinstance(algorithm, dict) else None
    if not isinstance(kind, str) or not kind:
        return table
    if not isinstance(run, dict | None):
        return table  # msgspec refuses it, naming the key
    given = (run or {}).get("algorithm")
    if given is not None and given != kind:
        raise ConfigError(
            "algorithm.kind", f"the algorithm run.algorithm names ({given!r}), or run.algorithm left out", kind
        )
    return {**table, "run": {**(run or {}), "algorithm": kind}}


def section_from_dict(table: Any, cls: type, *, key: str) -> Any:
    """A table of its own type ``cls`` (a Section), validated like the scenario's, its keys named below ``key``:
    an algorithm's parameters (``agents.plugins``)."""
    if not isinstance(table, dict):
        raise ConfigError(key, "a table", table)
    try:
        section = msgspec.convert(table, cls)
    except msgspec.ValidationError as exc:
        raise _config_error(exc, table, cls, key) from None
    _check_finite(section, key)
    return section


NESTING_MAX = 64  # tables and arrays within one another: far more than any scenario or parameter table needs


def _check_nesting(table: dict[str, Any]) -> None:
    """ConfigError for tables or arrays nested deeper than NESTING_MAX (a dotted key 2000 parts long makes
    2000 tables in a 4 KB file), found without recursion."""
    stack: list[tuple[Any, int]] = [(table, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > NESTING_MAX:
            raise ConfigError("scenario", f"tables and arrays nested at most {NESTING_MAX} deep", Described("deeper"))
        children = node.values() if isinstance(node, dict) else node
        stack += [(child, depth + 1) for child in children if isinstance(child, dict | list)]


def scenario_from_dict(table: dict[str, Any]) -> Scenario:
    """A validated scenario from nested tables (TOML's types); ConfigError names what is wrong."""
    if not isinstance(table, dict):
        raise ConfigError("scenario", "a table", table)
    _check_nesting(table)
    table = _one_algorithm(table)
    try:
        scenario = msgspec.convert(table, Scenario)
    except msgspec.ValidationError as exc:
        raise _config_error(exc, table) from None
    _check_finite(scenario, "")
    validate_relations(scenario)
    return scenario


def decode_scenario(payload: bytes) -> Scenario:
    """The resolved scenario a world serves (TOML text), from untrusted bytes; raises WireError."""
    if len(payload) > SCENARIO_BYTES_MAX:
        raise WireError(f"scenario: {len(payload)} bytes exceeds the limit of 1 MiB")
    try:
        return scenario_from_dict(tomllib.loads(payload.decode("utf-8")))
    except UnicodeDecodeError:
        raise WireError("scenario: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise WireError(f"scenario: not valid TOML ({exc})") from None
    except ConfigError as exc:
        raise WireError(f"scenario: {exc}") from None
    except RecursionError:
        raise WireError("scenario: TOML nested too deeply") from None


def load_scenario(path: str | Path | None, overrides: typing.Sequence[str] = ()) -> Scenario:
    """Read a scenario file (or the defaults when path is None) and apply ``key=value`` overrides."""
    table: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            with open_regular(p) as f:  # a FIFO in its place would block a plain open
                raw = f.read(SCENARIO_BYTES_MAX + 1)
        except OSError as exc:
            raise ConfigError(str(p), "a readable scenario file", Described(exc.strerror or str(exc))) from None
        if len(raw) > SCENARIO_BYTES_MAX:
            raise ConfigError(str(p), "a scenario file of at most 1 MiB (what a world can serve)", Described("more"))
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(str(p), "a UTF-8 TOML file", Described(f"byte {exc.start} is not UTF-8")) from None
        try:
            table = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(str(p), "valid TOML", Described(one_line(str(exc)))) from None
        except RecursionError:
            raise ConfigError(
                str(p), "TOML nested at most a few hundred deep", Described("a file nested deeper")
            ) from None
    for text in overrides:
        key, value = parse_override(text)
        _set_path(table, key, value)
    return scenario_from_dict(table)


def with_algorithm(scenario: Scenario, kind: str, params: dict[str, Any] | None = None) -> Scenario:
    """The scenario run by another algorithm: ``kind`` in run.algorithm (and in algorithm.kind, if that was
    given), with ``params``, else the scenario's own if it already ran ``kind``, else the algorithm's defaults."""
    table = scenario_to_dict(scenario)
    own = scenario.run.algorithm == kind
    table["run"]["algorithm"] = kind
    section = {"kind": kind if scenario.algorithm.kind else ""}
    chosen = params if params is not None else (dict(scenario.algorithm.params) if own else {})
    if chosen:
        section["params"] = chosen
    table["algorithm"] = section
    return scenario_from_dict(table)


def replace_in(scenario: Scenario, **changes: Any) -> Scenario:
    """A copy with dotted keys changed, validated: ``replace_in(s, **{"run.seed": 3})``."""
    table = scenario_to_dict(scenario)
    for key, value in changes.items():
        _set_path(table, key, value)
    return scenario_from_dict(table)


# ----------------------------------------------------------------------------- writing


def scenario_to_dict(obj: Any) -> Any:
    """Nested tables and lists of plain values (TOML's and JSON's types), without the opt-in keys that keep
    their defaults (``protocol.scenario.doc``)."""
    return _without_unset(obj, msgspec.to_builtins(obj))


@functools.cache
def _opt_in_fields(cls: type) -> tuple[str, ...]:
    out = []
    for name, tp in _hints(cls).items():
        if typing.get_origin(tp) is Annotated:
            metas = [m for m in typing.get_args(tp)[1:] if isinstance(m, msgspec.Meta)]
            if any((m.extra or {}).get("opt_in") for m in metas):
                out.append(name)
    return tuple(out)


def _without_unset(obj: Any, table: Any) -> Any:
    """``table`` (the builtins of ``obj``) with each opt-in key at its default removed, at any depth."""
    if isinstance(obj, Section):
        default = None
        for name in _opt_in_fields(type(obj)):
            default = default or type(obj)()
            if getattr(obj, name) == getattr(default, name):
                table.pop(name, None)
        for name in obj.__struct_fields__:
            if name in table:
                table[name] = _without_unset(getattr(obj, name), table[name])
    elif isinstance(obj, (list, tuple)) and isinstance(table, list):
        return [_without_unset(o, t) for o, t in zip(obj, table)]
    return table


def scenario_to_json(scenario: Scenario) -> str:
    return json.dumps(scenario_to_dict(scenario), sort_keys=True)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def describe(cls: type) -> dict[str, str]:
    """Each field's one-line description."""
    return {name: _bounds(tp)[2] for name, tp in _hints(cls).items() if name in cls.__struct_fields__}


def scenario_to_toml(scenario: Scenario, *, with_docs: bool = True, param_docs: dict[str, str] | None = None) -> str:
    """The resolved scenario as TOML, each key with its one-line description (``param_docs``: those of the
    algorithm's own parameters, which the scenario's types do not know)."""
    lines: list[str] = []

    def emit(obj: Section, prefix: str) -> None:
        docs = describe(type(obj))
        scalars, tables, free = [], [], []
        for name in obj.__struct_fields__:
            value = getattr(obj, name)
            (tables if isinstance(value, Section) else free if isinstance(value, dict) else scalars).append(
                (name, value)
            )
        if prefix:
            lines.append(f"\n[{prefix}]")
        for name, value in scalars:
            if with_docs:
                lines.append(f"# {docs[name]}")
            lines.append(f"{name} = {_toml_value(scenario_to_dict(value))}")
        for name, value in free:  # a table of free keys: the algorithm's parameters
            if with_docs:
                lines.append(f"# {docs[name]}")
            lines.append(f"[{prefix}.{name}]" if prefix else f"[{name}]")
            for key, item in value.items():
                if with_docs and param_docs and key in param_docs:
                    lines.append(f"# {param_docs[key]}")
                lines.append(f"{key} = {_toml_value(item)}")
        for name, value in tables:
            emit(value, f"{prefix}.{name}" if prefix else name)

    emit(scenario, "")
    return "\n".join(lines).lstrip("\n") + "\n"
