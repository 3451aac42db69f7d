"""The wire format's machinery: array-valued field types, the run's limits, the record base, and the one
strict decoder and encoder every process uses (``protocol.records`` defines the records themselves).

Records are msgspec structs whose fields are typed, so decoding rejects a wrong type, a missing or
unknown field, malformed or non-UTF-8 JSON and out-of-range numbers with a path-qualified message
(``$.a_hat``); a record's ``check(limits)`` then rejects what only the run's size can tell (robot ids,
the length of a_hat, positions outside Q's box). ``decode`` raises :class:`WireError` and nothing else,
whatever the bytes. The JSON Schemas written into the MCAP log come from the same definitions
(``protocol.schema``), in the forms Foxglove and Lichtblick read.

Numeric arrays are numpy arrays in memory. On the wire a parameter vector is base64 of its
little-endian float64 bytes (exact, and ten times cheaper than a list of numbers); a point is
``{"x", "y"}``; sample rows are parallel columns. Every number must be finite, and a record refuses to be
built with one that is not. A value that may be unknown is a field whose default is None: it is left out
of the message when unknown (never null, which no schema reader takes for a number).
"""

from __future__ import annotations

import functools
import json
import math
import threading
import typing
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgspec
import numpy as np
from msgspec.structs import force_setattr

from protocol.errors import WireError

# ----------------------------------------------------------------------------- array field types
# An array field is declared with its JSON shape (a type msgspec validates natively, in C) and an
# ``ArraySpec`` in its Annotated metadata; a record's ``__post_init__`` turns the decoded value, or
# whatever it was built with, into a checked numpy array of the spec's class, and that class says how the
# array goes back on the wire (``to_wire``). The JSON shapes are the ones Foxglove's and Lichtblick's
# schema reader accepts (``protocol.schema``): a point is ``{"x", "y"}`` as Foxglove's Point2 is, a list
# of points is a list of those, samples are parallel columns, and a parameter vector is base64.


class WireArray(np.ndarray):
    """An array a record holds, encoded as its class says. What is computed from one is a plain ndarray
    (``__array_wrap__``), so a derived array never goes on the wire in a shape it does not have."""

    def __array_wrap__(self, obj: np.ndarray, context: Any = None, return_scalar: bool = False) -> Any:
        plain = obj.view(np.ndarray)
        return plain[()] if return_scalar else plain

    def to_wire(self) -> Any:
        return self.tolist()


class F64Array(WireArray):
    """A decoded or checked ``F64`` field: (k,) float64, finite; encoded as base64 of its little-endian bytes."""

    def to_wire(self) -> Any:
        return np.ascontiguousarray(self, dtype="<f8").tobytes()  # msgspec writes bytes as base64


class XYArray(WireArray):
    """A ``Vec2`` field: (2,) float64; ``{"x": .., "y": ..}`` on the wire."""

    def to_wire(self) -> Any:
        if self.shape != (2,):
            return self.tolist()
        x, y = self.tolist()
        return {"x": x, "y": y}


class PointsArray(WireArray):
    """A ``Points`` field: (k, 2) float64; ``[{"x", "y"}, ...]`` on the wire."""

    def to_wire(self) -> Any:
        if self.ndim != 2 or self.shape[1] != 2:
            return self.tolist()
        return [{"x": x, "y": y} for x, y in self.tolist()]


class SamplesArray(WireArray):
    """A ``Samples`` field: (k, 3) float64 rows of x, y, reading; parallel columns on the wire."""

    def to_wire(self) -> Any:
        if self.ndim != 2 or self.shape[1] != len(SAMPLE_COLUMNS):
            return self.tolist()
        return dict(zip(SAMPLE_COLUMNS, self.T.tolist()))


@dataclass(frozen=True)
class ArraySpec:
    """What an array field holds in memory: dtype, shape (-1: any length), its class (how it is encoded)
    and whether every value must be finite."""

    dtype: str
    shape: tuple[int, ...]
    finite: bool = False
    cls: type[np.ndarray] = WireArray


Finite = Annotated[float, msgspec.Meta(ge=-1.0e308, le=1.0e308)]  # msgspec refuses an overflow (1e999) itself
SAMPLE_COLUMNS = ("x", "y", "phi")


class Point2(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A point or vector of the plane on the wire, as Foxglove's Point2 and Vector2 are. It is also the
    pair (x, y), so the log tools' lean records (``world.analysis.lean``) read it as they read a tuple."""

    x: Finite
    y: Finite

    def __iter__(self) -> Any:
        return iter((self.x, self.y))

    def __getitem__(self, k: int) -> float:
        return (self.x, self.y)[k]

    def __len__(self) -> int:
        return 2


class SampleColumns(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Sensor readings along a path on the wire: x, y and the reading phi, one column each, of one length."""

    x: tuple[Finite, ...]
    y: tuple[Finite, ...]
    phi: tuple[Finite, ...]


FLOAT64 = ArraySpec("f8", (-1,), finite=True, cls=F64Array)
F64 = Annotated[bytes, FLOAT64, msgspec.Meta(description="little-endian float64 array, base64")]
"""A parameter vector: base64 of little-endian float64 on the wire, an ``F64Array`` in memory."""
VEC2 = ArraySpec("f8", (2,), finite=True, cls=XYArray)
POINTS = ArraySpec("f8", (-1, 2), finite=True, cls=PointsArray)
SAMPLES = ArraySpec("f8", (-1, 3), finite=True, cls=SamplesArray)

Vec2 = Annotated[Point2, VEC2]  # {"x", "y"}
Points = Annotated[tuple[Point2, ...], POINTS]  # [{"x", "y"}, ...]
Samples = Annotated[SampleColumns, SAMPLES]  # {"x": [...], "y": [...], "phi": [...]}


def _sample_rows(value: SampleColumns) -> np.ndarray:
    """(k, 3) rows of decoded columns (a transposed view: the columns are what JSON held)."""
    x, y, phi = value.x, value.y, value.phi
    if not len(x) == len(y) == len(phi):
        raise WireError(
            f"samples: expected columns x, y and phi of one length, got lengths {len(x)}, {len(y)}, {len(phi)}"
        )
    return np.array((x, y, phi), dtype=float).T if x else np.zeros((0, 3))


def _struct_rows(value: Any) -> Any:
    """A wire struct (or a tuple of them) as the rows numpy takes; anything else as it is."""
    if isinstance(value, Point2):
        return (value.x, value.y)
    if isinstance(value, SampleColumns):
        return _sample_rows(value)
    if isinstance(value, tuple | list) and value and isinstance(value[0], Point2):
        return [(p.x, p.y) for p in value]
    return value


def as_array(spec: ArraySpec, value: Any, where: str) -> np.ndarray:
    """``value`` as an array of ``spec``'s dtype, shape and class, or WireError."""
    try:
        a = np.asarray(_struct_rows(value), dtype=spec.dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"{where}: expected an array of {spec.dtype}, got {type(value).__name__} ({exc})") from None
    if a.size == 0 and len(spec.shape) == 2:
        a = a.reshape(0, spec.shape[1])
    if a.ndim != len(spec.shape) or any(want not in (-1, got) for want, got in zip(spec.shape, a.shape)):
        want = " x ".join("k" if s == -1 else str(s) for s in spec.shape)
        raise WireError(f"{where}: expected an array of shape {want}, got shape {a.shape}")
    if spec.finite and a.size and not np.isfinite(a).all():
        raise WireError(
            f"{where}: expected finite numbers, got {int(np.count_nonzero(~np.isfinite(a)))} NaN or infinite"
        )
    return a.view(spec.cls)


def f64_from_bytes(raw: bytes, where: str) -> F64Array:
    """The float64 array in ``raw`` (little-endian), or WireError if it is not whole or not finite."""
    if len(raw) % 8:
        raise WireError(f"{where}: expected a whole number of float64, got {len(raw)} bytes")
    a = np.frombuffer(raw, dtype="<f8")
    if not np.isfinite(a).all():
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise WireError(f"{where}: expected finite numbers, got {bad} NaN or infinite")
    return a.view(F64Array)


def _from_wire(spec: ArraySpec, value: Any) -> np.ndarray:
    """A decoded field as an array: msgspec has already checked its types and finiteness."""
    cls = spec.cls
    if cls is XYArray:
        return np.array((value.x, value.y)).view(XYArray)
    if cls is SamplesArray:
        return _sample_rows(value).view(SamplesArray)
    a = np.asarray(_struct_rows(value), dtype=spec.dtype)
    if a.size == 0 and len(spec.shape) == 2:
        a = a.reshape(0, spec.shape[1])
    return a.view(cls)


_decoding = threading.local()  # set while ``decode`` runs: values come from msgspec, already validated


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, WireArray):
        return obj.to_wire()
    if isinstance(obj, np.ndarray):
        return obj.tolist()  # NaN is written as null (only ``to_builtins`` meets one: records refuse them)
    if isinstance(obj, np.generic):
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


# ----------------------------------------------------------------------------- scalar field types

RobotId = Annotated[int, msgspec.Meta(ge=0, le=10_000)]
Seq = Annotated[int, msgspec.Meta(ge=0, lt=2**53)]
Tick = Annotated[int, msgspec.Meta(ge=0, lt=2**40)]
Seconds = Annotated[float, msgspec.Meta(ge=-1e9, le=1e9)]
UnixNs = Annotated[int, msgspec.Meta(gt=0, le=2**63 - 1)]
Magnitude = Annotated[float, msgspec.Meta(ge=0, le=1e15)]
ModeValue = Annotated[int, msgspec.Meta(ge=0, le=2)]
Phase = Literal["partition", "stopped", "wait", "tour", "cover"]
ModeName = Literal["partition", "explore", "cover"]
ShortText = Annotated[str, msgspec.Meta(max_length=400)]

PHASES: tuple[str, ...] = ("partition", "stopped", "wait", "tour", "cover")
MODE_NAMES: tuple[str, ...] = ("partition", "explore", "cover")  # protocol.flooding.Mode, by value


@dataclass(frozen=True)
class Limits:
    """What a receiver accepts of a run: robot ids in [0, n), parameter vectors of length m with entries
    in [a_min, a_max], positions in Q's bounding box."""

    n: int
    m: int
    a_min: float = -math.inf
    a_max: float = math.inf
    bounds: tuple[float, float, float, float] = (-math.inf, math.inf, -math.inf, math.inf)  # xmin, xmax, ymin, ymax

    @classmethod
    def of(cls, scenario: Any) -> Limits:
        """The limits of a run (a ``protocol.config.Scenario``)."""
        xs = [v[0] for v in scenario.region.vertices]
        ys = [v[1] for v in scenario.region.vertices]
        return cls(
            n=scenario.robots.count,
            m=scenario.basis.per_side**2,
            a_min=scenario.estimator.a_min,
            a_max=scenario.estimator.a_max,
            bounds=(min(xs), max(xs), min(ys), max(ys)),
        )

    def max_bytes(self, kind: Any) -> int:
        """Payloads of ``kind`` larger than this are refused before parsing: a robot's messages scale with
        m and n; the world's pictures for Foxglove (``LARGE``) may be megabytes."""
        members = typing.get_args(kind) or (kind,)
        if getattr(members[0], "LARGE", False):
            return 16 << 20
        return 16384 + 48 * (max(self.m, 0) + 4 * self.n)

    def robot(self, value: int, where: str) -> None:
        if not 0 <= value < self.n:
            raise WireError(f"{where}: expected a robot id in [0, {self.n}), got {value}")

    def robots(self, values: tuple[int, ...], where: str, *, unique: bool = True) -> None:
        if len(values) > self.n:
            raise WireError(f"{where}: expected at most {self.n} robot ids, got {len(values)}")
        if values and (min(values) < 0 or max(values) >= self.n):
            for k, v in enumerate(values):
                self.robot(v, f"{where}[{k}]")
        if unique and len(set(values)) != len(values):
            raise WireError(f"{where}: expected distinct robot ids, got {list(values)}")

    @functools.cached_property
    def _box(self) -> tuple[float, float, float, float]:
        """Q's box widened by a millionth of its width (a point on the boundary, rounded, is inside)."""
        xmin, xmax, ymin, ymax = self.bounds
        slack = 1e-6 * max(1.0, xmax - xmin if math.isfinite(xmax - xmin) else 1.0)
        return xmin - slack, xmax + slack, ymin - slack, ymax + slack

    @functools.cached_property
    def _parameter_range(self) -> tuple[float, float]:
        slack = 1e-9 * max(1.0, abs(self.a_max) if math.isfinite(self.a_max) else 1.0)
        return self.a_min - slack, self.a_max + slack

    def point(self, p: np.ndarray, where: str) -> None:
        x, y = float(p[0]), float(p[1])
        lox, hix, loy, hiy = self._box
        if lox <= x <= hix and loy <= y <= hiy:
            return
        if math.isnan(x) or math.isnan(y):
            return  # an unknown point (Maybe types); the finite types refused NaN already
        xmin, xmax, ymin, ymax = self.bounds
        raise WireError(
            f"{where}: expected a point in Q's box [{xmin:g}, {xmax:g}] x [{ymin:g}, {ymax:g}], got ({x:g}, {y:g})"
        )

    def points(self, ps: np.ndarray, where: str) -> None:
        """Every row of (k, 2) in Q's box (rows with NaN are unknown points). A loop: the rows are an
        observation's few samples or a tour's waypoints, fewer than numpy's set-up would pay for."""
        lox, hix, loy, hiy = self._box
        for k, (x, y) in enumerate(ps.tolist()):
            if not (lox <= x <= hix and loy <= y <= hiy):
                self.point(ps[k], f"{where}[{k}]")  # refuses it, unless it is unknown (NaN)

    def parameters(self, a: np.ndarray, where: str) -> None:
        size = a.size
        if self.m >= 0 and size != self.m:  # m < 0: a reader that does not know the run's m
            raise WireError(f"{where}: expected {self.m} float64 ({8 * self.m} bytes), got {size}")
        if not size:
            return
        lo, hi = self._parameter_range
        smallest, largest = float(np.minimum.reduce(a)), float(np.maximum.reduce(a))
        if smallest < lo or largest > hi:
            raise WireError(
                f"{where}: expected parameters in [{self.a_min:g}, {self.a_max:g}], got values in "
                f"[{smallest:g}, {largest:g}]"
            )

    def count(self, values: np.ndarray | tuple, where: str) -> None:
        if len(values) != self.n:
            raise WireError(f"{where}: expected {self.n} entries (one per robot), got {len(values)}")


# ----------------------------------------------------------------------------- the base


class Record(msgspec.Struct, frozen=True, forbid_unknown_fields=True, eq=False, kw_only=True, omit_defaults=True):
    """A payload kind. Built with arrays or anything array-like; checked and converted on construction
    and on decoding, so a record in hand is always well-formed. A field whose default is None is unknown
    when None, and then left out of the message (decoding refuses an explicit null)."""

    SCHEMA: ClassVar[str] = ""  # the schema name in the log: rac.<Name> or a foxglove.* type
    LARGE: ClassVar[bool] = False  # may be megabytes (pictures): see Limits.max_bytes
    KIND: ClassVar[str] = ""  # its name in error messages

    def __post_init__(self) -> None:
        arrays, floats = _field_kinds(type(self))
        if getattr(_decoding, "active", False):  # msgspec has checked the types and shapes
            for name, spec, optional in arrays:
                value = getattr(self, name)
                if value is None and optional:
                    continue
                if spec is FLOAT64:
                    value = f64_from_bytes(value, f"{self.KIND or type(self).__name__}.{name}")
                else:
                    value = _from_wire(spec, value)
                force_setattr(self, name, value)
            return  # JSON has no NaN or infinity, and msgspec refuses a number that overflows
        for name, spec, optional in arrays:
            value = getattr(self, name)
            if value is None and optional:
                continue
            force_setattr(self, name, as_array(spec, value, f"{type(self).__name__}.{name}"))
        for name, optional in floats:
            value = getattr(self, name)
            if value is None or math.isfinite(value):
                continue
            if not optional:
                raise WireError(f"{type(self).__name__}.{name}: refusing a non-finite number ({value})")
            force_setattr(self, name, None)  # unknown: left out on the wire

    def check(self, limits: Limits) -> None:
        """What only the run's size can tell; raises WireError."""


_FIELD_CACHE: dict[type, tuple[tuple[tuple[str, ArraySpec, bool], ...], tuple[tuple[str, bool], ...]]] = {}


def _field_kinds(cls: type) -> tuple[tuple[tuple[str, ArraySpec, bool], ...], tuple[tuple[str, bool], ...]]:
    """(name, array spec, optional) of a record's array fields and (name, optional) of its float fields;
    optional: its default is None (unknown)."""
    cached = _FIELD_CACHE.get(cls)
    if cached is None:
        arrays, floats = [], []
        hints = typing.get_type_hints(cls, include_extras=True)
        for info in msgspec.structs.fields(cls):
            name, tp = info.name, hints[info.name]
            optional = info.default is None
            spec = array_spec(tp)
            if spec is not None:
                arrays.append((name, spec, optional))
            elif tp is float or (typing.get_origin(tp) is Annotated and typing.get_args(tp)[0] is float):
                floats.append((name, optional))
        cached = (tuple(arrays), tuple(floats))
        _FIELD_CACHE[cls] = cached
    return cached


def array_spec(tp: Any) -> ArraySpec | None:
    """The ArraySpec of an array field's type, else None."""
    if typing.get_origin(tp) is Annotated:
        return next((m for m in typing.get_args(tp)[1:] if isinstance(m, ArraySpec)), None)
    return None


# ----------------------------------------------------------------------------- codec

_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)
_DECODERS: dict[Any, msgspec.json.Decoder] = {}

R = TypeVar("R")


def encode(record: msgspec.Struct) -> bytes:
    """JSON bytes of a record (compact)."""
    return _ENCODER.encode(record)


def _decoder(kind: Any) -> msgspec.json.Decoder:
    decoder = _DECODERS.get(kind)
    if decoder is None:
        decoder = _DECODERS[kind] = msgspec.json.Decoder(kind)
    return decoder


def kind_name(kind: Any) -> str:
    """A short name for error messages: ``robotstate``, ``observation``, ``event`` (a union: its first)."""
    members = typing.get_args(kind) or (kind,)
    return getattr(members[0], "KIND", "") or getattr(members[0], "__name__", str(kind)).lower()


def decode(kind: type[R] | Any, payload: bytes | bytearray | memoryview, limits: Limits | None = None) -> R:
    """The record ``kind`` (a Record class or a union of them) in ``payload``, checked against ``limits``.

    Raises :class:`WireError`, and nothing else, for anything that is not one.
    """
    what = kind_name(kind)
    if limits is not None and len(payload) > limits.max_bytes(kind):
        raise WireError(f"{what}: message of {len(payload)} bytes exceeds the limit of {limits.max_bytes(kind)}")
    _decoding.active = True
    try:
        record = _decoder(kind).decode(payload)
    except msgspec.DecodeError as exc:  # ValidationError included
        raise WireError(_prefixed(what, str(exc))) from None
    except RecursionError:
        raise WireError(f"{what}: JSON nested too deeply") from None
    except (WireError, ValueError, TypeError, OverflowError) as exc:  # from a record's own checks
        raise WireError(_prefixed(what, str(exc))) from None
    finally:
        _decoding.active = False
    if limits is not None:
        record.check(limits)
    return record


def _prefixed(what: str, text: str) -> str:
    """An error as ``what: message``: msgspec's "Expected `int`..." as "expected `int`..." (but "JSON is
    malformed" stays), a bytes field as the base64 string it is on the wire, and a message that already
    names its field (``state.a_hat: ...``) as it is."""
    if text[1:2].islower():
        text = text[:1].lower() + text[1:]
    text = text.replace("expected `bytes`", "expected a base64 string")
    return text if text.startswith(f"{what}.") else f"{what}: {text}"


def to_builtins(obj: Any) -> Any:
    """Plain JSON types of anything we write to a file: records, numpy arrays and scalars; NaN and
    infinities become None. The one strict-JSON helper of the project."""
    return _finite_only(msgspec.to_builtins(obj, enc_hook=_enc_hook, str_keys=True))


def _finite_only(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_only(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_only(v) for v in obj]
    return obj


def dumps(obj: Any, *, indent: int | None = None) -> str:
    """Strict JSON text of ``obj`` (see ``to_builtins``), laid out as ``json.dumps`` lays it out."""
    return json.dumps(to_builtins(obj), indent=indent, allow_nan=False)
