"""The busiest records as the log tools read them: every field but the ones no tool reads, decoded and
checked as strictly as the full record's, without building a numpy array per record.

A run's log is, message for message, mostly robot states, observations and commands (one each per robot
per tick). Decoding them whole is what made reading a log slow: a state's a_hat is base64 of m float64,
and every array field becomes a checked numpy array. The log tools read none of a_hat (but each robot's
first and last, which are decoded whole at the end) and none of an observation's samples, so their lean
records skip those two fields: the field must be there and be well-formed JSON, and nothing more is
asked of it. Every other field has the full record's type (msgspec checks it, in C: ranges, literals,
lengths of fixed arrays), no unknown field is accepted, and ``check`` asks what the record's own check
asks of the fields kept (robot ids, points in Q's box, distinct neighbours, the eigenvalue bounds).
tests/world/analysis/test_lean.py holds the two to each other.

``read_run(path, strict=True)`` (``rac inspect --strict``, ``rac check --strict``) decodes every record
whole instead.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec

from protocol.errors import WireError
from protocol.records import CommandMsg, Observation, RobotStateMsg
from protocol.wire import Limits, kind_name


def lean_struct(record: type, skipped: tuple[str, ...]) -> type[msgspec.Struct]:
    """A struct with ``record``'s fields, where those in ``skipped`` are only required to be JSON values."""
    hints = typing.get_type_hints(record, include_extras=True)
    names = record.__struct_fields__
    defaults = dict(zip(names[len(names) - len(record.__struct_defaults__) :], record.__struct_defaults__))
    fields: list[tuple[Any, ...]] = []
    for name in names:
        if name in skipped and name in defaults:
            raise ValueError(f"{record.__name__}.{name}: a field with a default cannot be skipped")
        tp = msgspec.Raw if name in skipped else hints[name]
        fields.append((name, tp, defaults[name]) if name in defaults else (name, tp))
    return msgspec.defstruct(f"Lean{record.__name__}", fields, kw_only=True, frozen=True, forbid_unknown_fields=True)


def _finite_at_most(v: tuple[float, float], bound: float, where: str) -> None:
    if not all(math.isfinite(x) and abs(x) <= bound for x in v):
        raise WireError(f"{where}: expected components of at most {bound:g}, got {list(v)}")


def _robots(values: tuple[int, ...], limits: Limits, where: str) -> None:
    """``limits.robots``, with the common case (few distinct ids, all in range) first."""
    n = limits.n
    if len(values) <= n and all(0 <= v < n for v in values) and len(set(values)) == len(values):
        return
    limits.robots(values, where)


def _point(p: tuple[float, float], limits: Limits, where: str) -> None:
    """``limits.point`` (JSON holds no NaN: msgspec refuses non-finite numbers)."""
    xmin, xmax, ymin, ymax = limits.bounds
    if xmin <= p[0] <= xmax and ymin <= p[1] <= ymax:
        return
    limits.point(p, where)  # outside the box, or within its slack


def _check_state(r: Any, limits: Limits) -> None:
    limits.robot(r.robot, "state.robot")
    _point(r.position, limits, "state.position")
    _point(r.centroid, limits, "state.centroid")
    _robots(r.used, limits, "state.used")
    if r.lam_min <= 0 or r.lam_max < r.lam_min:
        raise WireError(f"state.lam_min: expected 0 < lam_min <= lam_max, got {r.lam_min:g} and {r.lam_max:g}")


def _check_observation(r: Any, limits: Limits) -> None:
    limits.robot(r.robot, "observation.robot")
    _point(r.position, limits, "observation.position")
    _robots(r.neighbours, limits, "observation.neighbours")


def _check_command(r: Any, limits: Limits) -> None:
    limits.robot(r.robot, "command.robot")
    _finite_at_most(r.velocity, 1e6, "command.velocity")


@dataclass(frozen=True)
class Lean:
    """How one record kind is read leanly: the fields skipped, its decoder and the checks of the rest."""

    kind: type
    skipped: tuple[str, ...]
    check: Callable[[Any, Limits], None]
    name: str = ""
    decoder: msgspec.json.Decoder | None = None

    @classmethod
    def of(cls, kind: type, skipped: tuple[str, ...], check: Callable[[Any, Limits], None]) -> Lean:
        return cls(kind, skipped, check, kind_name(kind), msgspec.json.Decoder(lean_struct(kind, skipped)))


LEAN: dict[type, Lean] = {
    RobotStateMsg: Lean.of(RobotStateMsg, ("a_hat",), _check_state),
    Observation: Lean.of(Observation, ("samples",), _check_observation),
    CommandMsg: Lean.of(CommandMsg, (), _check_command),
}


def decode_lean(kind: type, payload: bytes, limits: Limits) -> Any:
    """The lean record of ``kind`` in ``payload``, checked against ``limits``. Raises WireError, and nothing
    else, for anything the full decoder would refuse on account of the fields kept."""
    lean = LEAN[kind]
    what = lean.name
    if len(payload) > 16384 and len(payload) > limits.max_bytes(kind):  # the least max_bytes allows
        raise WireError(f"{what}: message of {len(payload)} bytes exceeds the limit of {limits.max_bytes(kind)}")
    try:
        record = lean.decoder.decode(payload)  # type: ignore[union-attr]
    except msgspec.DecodeError as exc:
        text = str(exc)
        raise WireError(f"{what}: {text[:1].lower() + text[1:] if text[1:2].islower() else text}") from None
    except RecursionError:
        raise WireError(f"{what}: JSON nested too deeply") from None
    lean.check(record, limits)
    return record
