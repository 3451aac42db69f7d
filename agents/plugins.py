"""Finding a scenario's algorithm: the built-ins, then the entry points of the group ``rac.algorithms``.

A plugin is a distribution that declares, in its pyproject.toml,

    [project.entry-points."rac.algorithms"]
    lloyd = "rac_lloyd:ALGORITHM"

where ``ALGORITHM`` is an ``agents.algorithm.Algorithm`` (an instance, or a class made without arguments).
``algorithm.kind = "lloyd"`` then chooses it and ``algorithm.params`` is checked against its ``Params``.
Only the entry point asked for is imported, so a broken plugin breaks only the runs that ask for it, and a
plugin that takes a built-in's name is ignored, with a warning. Every
refusal is a ConfigError naming the key: one line and exit status 2 at the command line.
"""

from __future__ import annotations

import functools
import logging
import sys
import typing
from importlib import metadata
from typing import Any

import msgspec

from agents.algorithm import BOUND_FIELDS, NEEDS_BASIS_PARAMETERS, PROPERTIES, Algorithm
from protocol.config import scenario_from_dict, scenario_to_dict, section_from_dict
from protocol.errors import ConfigError, Described
from protocol.keys import TOPICS, Topic, topics_for
from protocol.records import STATE_FIELDS, CommandMsg, EventMsg, FloodMsg, RobotStateMsg, StateReport
from protocol.scenario import Scenario, Section
from protocol.schema import json_schema
from protocol.wire import Record

GROUP = "rac.algorithms"
RESERVED_PREFIXES = ("rac.", "foxglove.")  # the schemas a log's other channels carry
OWN_RECORD_MODULES = ("protocol.records", "agents.gp.records")
RESERVED_SCHEMAS = {"rac.RobotState", "rac.Flood", "rac.Command", "rac.Event", "rac.Observation", "rac.Truth"}


@functools.cache
def builtins() -> dict[str, Algorithm]:
    """The algorithms this package brings: the paper's three and the Gaussian-process baseline, held to
    the same rules as a plugin."""
    from agents.gp import ALGORITHM as GP
    from agents.paper import CLAIRVOYANT, ROBUST, STANDARD

    return {a.name: check_algorithm(a, a.name) for a in (ROBUST, STANDARD, CLAIRVOYANT, GP)}


BUILTIN_NAMES = ("robust", "standard", "clairvoyant", "gp")
log = logging.getLogger(__name__)


@functools.cache
def entry_points() -> dict[str, list[metadata.EntryPoint]]:
    """The installed entry points of ``rac.algorithms``, by name (more than one: a conflict). Read once per
    process (a scan of every installed distribution takes some 20 ms); ``forget`` reads them again."""
    found: dict[str, list[metadata.EntryPoint]] = {}
    for ep in metadata.entry_points(group=GROUP):
        found.setdefault(ep.name, []).append(ep)
    return found


def forget() -> None:
    """Forget the entry points and plugins loaded so far (after a plugin is installed in this process)."""
    entry_points.cache_clear()
    _load_cached.cache_clear()


def names() -> list[str]:
    """Every algorithm a scenario can name here: the built-ins, then the installed plugins, sorted."""
    return [*BUILTIN_NAMES, *sorted(set(entry_points()) - set(BUILTIN_NAMES))]


def find(kind: str, *, key: str = "algorithm.kind") -> Algorithm:
    """The algorithm ``kind`` names, checked; ConfigError (naming ``key``) if there is none or it is unusable."""
    installed = entry_points()
    if kind in BUILTIN_NAMES:
        if kind in installed:
            _warn_shadow(kind, ", ".join(_owner(ep) for ep in installed[kind]))
        return builtins()[kind]
    eps = installed.get(kind)
    if not eps:
        listed = ", ".join(names())
        raise ConfigError(key, f"one of {listed} (plugins: entry-point group {GROUP})", kind)
    if len(eps) > 1:
        raise ConfigError(key, "one installed plugin of that name", Described(", ".join(_owner(ep) for ep in eps)))
    return _load(eps[0], key)


@functools.cache
def _warn_shadow(kind: str, owners: str) -> None:
    """Said once a process: a built-in's name is never taken by a plugin (the built-in is run)."""
    log.warning("the plugin %s names itself %r, a built-in algorithm's name: it is ignored", owners, kind)


@functools.cache
def _load_cached(name: str, value: str) -> Algorithm:
    ep = metadata.EntryPoint(name=name, value=value, group=GROUP)
    where = f"plugin {name}"
    try:
        loaded = ep.load()
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 (a plugin's import may raise anything, SystemExit too: one line)
        raise ConfigError(where, f"{value} to import", Described(f"{type(exc).__name__}: {exc}")) from None
    if isinstance(loaded, type) and issubclass(loaded, Algorithm):
        try:
            loaded = loaded()
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001
            raise ConfigError(where, f"{value} to be made without arguments", Described(str(exc))) from None
    return check_algorithm(loaded, name)


def _load(ep: metadata.EntryPoint, key: str) -> Algorithm:
    try:
        return _load_cached(ep.name, ep.value)
    except ConfigError as exc:
        oneline = " ".join(str(exc).split())
        raise ConfigError(key, "an installed plugin that works (docs/algorithms.md)", Described(oneline)) from None


def _owner(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return f"{ep.value} ({dist.name if dist is not None else 'unknown distribution'})"


# ----------------------------------------------------------------------------- what a plugin must be


def check_algorithm(obj: Any, name: str) -> Algorithm:
    """``obj`` if it is a usable algorithm named ``name``; else ConfigError saying what is wrong with it."""
    where = f"plugin {name}"
    if not isinstance(obj, Algorithm):
        raise ConfigError(where, "an agents.algorithm.Algorithm", Described(type(obj).__name__))
    if obj.name != name:
        raise ConfigError(where, f"an algorithm whose name is its entry point's ({name!r})", obj.name)
    if not (isinstance(obj.Params, type) and issubclass(obj.Params, Section)):
        raise ConfigError(f"{where}: Params", "a protocol.scenario.Section", Described(repr(obj.Params)))
    if not (isinstance(obj.properties, frozenset | set) and all(isinstance(p, str) for p in obj.properties)):
        raise ConfigError(f"{where}: properties", "a frozenset of property names", Described(repr(obj.properties)))
    _check_params(obj.Params, where)
    unknown = sorted(set(obj.properties) - set(PROPERTIES))
    if unknown:
        raise ConfigError(f"{where}: properties", "names among " + ", ".join(PROPERTIES), Described(", ".join(unknown)))
    _check_state_record(obj.state, where)
    if obj.flood is not None:
        _check_record(obj.flood, f"{where}: flood")
    needs = obj.properties & NEEDS_BASIS_PARAMETERS
    if needs and type(obj).basis_parameters is Algorithm.basis_parameters:
        raise ConfigError(
            f"{where}: properties", "basis_parameters() for " + ", ".join(sorted(needs)), Described("none")
        )
    if "bound-17" in obj.properties:
        missing = [f for f in BOUND_FIELDS if f not in obj.state.__struct_fields__]
        if missing:
            raise ConfigError(f"{where}: state", "the fields bound (17) reads", Described(f"no {', '.join(missing)}"))
    return obj


def _check_params(params: type, where: str) -> None:
    """Every parameter has a TOML value: a scenario cannot say None, and ``rac config`` cannot write it."""
    for f in msgspec.structs.fields(params):
        tp = typing.get_args(f.type)[0] if typing.get_origin(f.type) is typing.Annotated else f.type
        if f.default is None or tp is type(None) or type(None) in typing.get_args(tp):
            raise ConfigError(f"{where}: Params.{f.name}", "a parameter with a TOML value (never None)", f.default)


def _ours(cls: type) -> bool:
    """A record this package defines: in one of its record modules, under its own name there."""
    module = sys.modules.get(cls.__module__)
    return cls.__module__ in OWN_RECORD_MODULES and getattr(module, cls.__qualname__, None) is cls


def _check_record(cls: Any, where: str) -> None:
    if not (isinstance(cls, type) and issubclass(cls, Record)) or cls in (CommandMsg,) or issubclass(cls, EventMsg):
        raise ConfigError(where, "a protocol.wire.Record of its own", Described(repr(cls)))
    if not cls.SCHEMA:
        raise ConfigError(where, "a record with a SCHEMA name (e.g. 'mine.State')", Described(cls.__name__))
    if (cls.SCHEMA in RESERVED_SCHEMAS and cls is not _RESERVED_OWNER.get(cls.SCHEMA)) or (
        cls.SCHEMA.startswith(RESERVED_PREFIXES) and not _ours(cls)
    ):
        raise ConfigError(
            where, "a schema name of its own (rac.* and foxglove.* names are this package's and Foxglove's)", cls.SCHEMA
        )
    try:
        json_schema(cls, cls.SCHEMA)
    except TypeError as exc:
        raise ConfigError(where, "a record whose JSON Schema Foxglove reads", Described(str(exc))) from None


def _check_state_record(cls: Any, where: str) -> None:
    _check_record(cls, f"{where}: state")
    want = typing.get_type_hints(StateReport, include_extras=True)
    have = typing.get_type_hints(cls, include_extras=True)
    wrong = [f for f in STATE_FIELDS if have.get(f) != want[f]]
    if wrong:
        raise ConfigError(
            f"{where}: state", "the fields of protocol.records.StateReport, typed as there", Described(", ".join(wrong))
        )


_RESERVED_OWNER: dict[str, type] = {"rac.RobotState": RobotStateMsg, "rac.Flood": FloodMsg}  # these may be reused


# ----------------------------------------------------------------------------- a scenario's algorithm


def algorithm_of(scenario: Scenario) -> Algorithm:
    """The scenario's algorithm (ConfigError if it names none installed here)."""
    return find(scenario.run.algorithm, key=_kind_key(scenario))


def _kind_key(scenario: Scenario) -> str:
    return "algorithm.kind" if scenario.algorithm.kind else "run.algorithm"


def params_of(scenario: Scenario, algorithm: Algorithm | None = None) -> Any:
    """The scenario's ``algorithm.params``, checked against its algorithm's ``Params``."""
    algorithm = algorithm or algorithm_of(scenario)
    return section_from_dict(dict(scenario.algorithm.params), algorithm.Params, key="algorithm.params")


def checked(scenario: Scenario) -> Scenario:
    """The scenario with its algorithm found and its parameters checked and written out in full (their
    defaults filled in), as a log records them. ConfigError for an unknown kind or a bad parameter."""
    algorithm = algorithm_of(scenario)
    params = msgspec.to_builtins(params_of(scenario, algorithm))
    if params == scenario.algorithm.params:
        return scenario
    table = scenario_to_dict(scenario)
    table["algorithm"] = {"kind": scenario.algorithm.kind, "params": params}
    return scenario_from_dict(table)


def param_docs(scenario: Scenario) -> dict[str, str]:
    """One line per parameter of the scenario's algorithm, for ``rac config``."""
    from protocol.config import describe

    return describe(algorithm_of(scenario).Params)


def topics(algorithm: Algorithm) -> tuple[Topic, ...]:
    """The topics of a run of ``algorithm`` and the record each carries."""
    if algorithm.state is RobotStateMsg and algorithm.flood is not None and algorithm.flood.SCHEMA == "rac.Flood":
        return TOPICS
    return topics_for(algorithm.state, algorithm.flood)


def topics_of(scenario: Scenario | None) -> tuple[Topic, ...]:
    """The topics of a scenario's run (the paper's when there is no scenario)."""
    return TOPICS if scenario is None else topics(algorithm_of(scenario))
