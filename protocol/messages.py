"""What crosses the wire: message types, their JSON codec, and strict validation on decode.

Every message carries its sender, a per-sender, per-kind sequence number and the sender's own clock
stamp. Decoding never trusts the payload: sizes, types, ranges and finiteness are checked, and any
violation raises :class:`WireError` with a message saying what was wrong.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from protocol.errors import WireError

WORLD = -1
"""Sender id of the world process."""


def _dumps(obj: dict[str, Any]) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except ValueError as exc:  # NaN or infinity in an outgoing message is our bug, but say so plainly
        raise WireError(f"refusing to send a non-finite number: {exc}") from None


@dataclass(frozen=True)
class Limits:
    """What a receiver accepts: robot ids in [0, n), parameter vectors of length m."""

    n: int
    m: int

    @property
    def max_bytes(self) -> int:
        return 8192 + 40 * (self.m + 4 * self.n)


class _Reader:
    """Field access with checks that name the field and what was expected."""

    def __init__(self, kind: str, obj: Any) -> None:
        if not isinstance(obj, dict):
            raise WireError(f"{kind}: expected a JSON object, got {type(obj).__name__}")
        self.kind = kind
        self.obj = obj

    def _get(self, key: str) -> Any:
        if key not in self.obj:
            raise WireError(f"{self.kind}.{key}: missing")
        return self.obj[key]

    def int(self, key: str, lo: int | None = None, hi: int | None = None) -> int:
        v = self._get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            raise WireError(f"{self.kind}.{key}: expected an integer, got {type(v).__name__}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise WireError(f"{self.kind}.{key}: expected an integer in [{lo}, {hi}], got {v}")
        return v

    def float(self, key: str) -> float:
        return _finite(self._get(key), f"{self.kind}.{key}")

    def str(self, key: str, choices: tuple[str, ...] | None = None) -> str:
        v = self._get(key)
        if not isinstance(v, str) or len(v) > 64:
            raise WireError(f"{self.kind}.{key}: expected a short string, got {type(v).__name__}")
        if choices is not None and v not in choices:
            raise WireError(f"{self.kind}.{key}: expected one of {', '.join(choices)}, got {v!r}")
        return v

    def vector(self, key: str, length: int) -> np.ndarray:
        v = self._get(key)
        if not isinstance(v, list) or len(v) != length:
            got = f"a list of {len(v)}" if isinstance(v, list) else type(v).__name__
            raise WireError(f"{self.kind}.{key}: expected a list of {length} numbers, got {got}")
        return np.array([_finite(x, f"{self.kind}.{key}[{i}]") for i, x in enumerate(v)], dtype=float)

    def f64(self, key: str, length: int) -> np.ndarray:
        """A float64 vector sent as base64 of its little-endian bytes (exact, and 10x cheaper than a list)."""
        v = self._get(key)
        if not isinstance(v, str):
            raise WireError(f"{self.kind}.{key}: expected a base64 string of {length} float64, got {type(v).__name__}")
        try:
            raw = base64.b64decode(v, validate=True)
        except (binascii.Error, ValueError):
            raise WireError(f"{self.kind}.{key}: not valid base64") from None
        if len(raw) != 8 * length:
            raise WireError(f"{self.kind}.{key}: expected {length} float64 ({8 * length} bytes), got {len(raw)} bytes")
        out = np.frombuffer(raw, dtype="<f8").astype(float)
        if not np.all(np.isfinite(out)):
            raise WireError(f"{self.kind}.{key}: expected finite numbers, got {int(np.sum(~np.isfinite(out)))} "
                            "NaN or infinite")
        return out

    def ids(self, key: str, n: int) -> tuple[int, ...]:
        v = self._get(key)
        if not isinstance(v, list) or len(v) > n:
            raise WireError(f"{self.kind}.{key}: expected a list of at most {n} robot ids")
        out = []
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int) or not 0 <= x < n:
                raise WireError(f"{self.kind}.{key}[{i}]: expected a robot id in [0, {n}), got {x!r}")
            out.append(x)
        return tuple(out)


def _finite(x: Any, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise WireError(f"{where}: expected a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise WireError(f"{where}: expected a finite number, got {x}")
    return x


def encode_f64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f8").tobytes()).decode("ascii")


def _load(kind: str, payload: bytes, limits: Limits) -> _Reader:
    if len(payload) > limits.max_bytes:
        raise WireError(f"{kind}: message of {len(payload)} bytes exceeds the limit of {limits.max_bytes}")
    try:
        obj = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"{kind}: not valid JSON ({exc})") from None
    except RecursionError:
        raise WireError(f"{kind}: JSON nested too deeply") from None
    return _Reader(kind, obj)


@dataclass(frozen=True, eq=False)
class Observation:
    """World -> robot: where the robot is, what its sensor read along the way, who its neighbours are."""

    KIND: ClassVar[str] = "observation"
    robot: int
    seq: int
    stamp: float  # world (true) time of the tick
    tick: int
    position: np.ndarray  # (2,)
    samples: np.ndarray  # (k, 3) x, y, phi along the path of the last tick, ending at ``position``
    neighbours: tuple[int, ...]

    def encode(self) -> bytes:
        return _dumps({"robot": self.robot, "seq": self.seq, "stamp": self.stamp, "tick": self.tick,
                       "position": self.position.tolist(), "samples": self.samples.tolist(),
                       "neighbours": list(self.neighbours)})

    @classmethod
    def decode(cls, payload: bytes, limits: Limits) -> Observation:
        r = _load(cls.KIND, payload, limits)
        raw = r._get("samples")
        if not isinstance(raw, list) or not 1 <= len(raw) <= 64:
            raise WireError("observation.samples: expected a list of 1 to 64 [x, y, phi] readings")
        samples = np.array([_Reader("observation", {"s": s}).vector("s", 3) for s in raw])
        return cls(robot=r.int("robot", 0, limits.n - 1), seq=r.int("seq", 0), stamp=r.float("stamp"),
                   tick=r.int("tick", 0), position=r.vector("position", 2), samples=samples,
                   neighbours=r.ids("neighbours", limits.n))


@dataclass(frozen=True, eq=False)
class RobotStateMsg:
    """Robot -> its neighbours and the world: position, parameters and diagnostics."""

    KIND: ClassVar[str] = "state"
    robot: int
    seq: int
    stamp: float  # the robot's own clock
    tick: int  # the observation this state answers
    position: np.ndarray  # (2,)
    a_hat: np.ndarray  # (m,), on the wire as base64 of little-endian float64
    mode: int
    phase: str
    used: tuple[int, ...]  # neighbours whose states entered this step
    centroid: np.ndarray  # (2,) C_hat_i
    lam_max: float  # extreme eigenvalues of Lambda_i and |Lambda_i^-1/2 beta_i|, for bound (17)
    lam_min: float
    beta_norm: float
    mass: float

    def encode(self) -> bytes:
        return _dumps({"robot": self.robot, "seq": self.seq, "stamp": self.stamp, "tick": self.tick,
                       "position": self.position.tolist(), "a_hat": encode_f64(self.a_hat),
                       "mode": self.mode, "phase": self.phase, "used": list(self.used),
                       "centroid": self.centroid.tolist(), "lam_max": self.lam_max,
                       "lam_min": self.lam_min, "beta_norm": self.beta_norm, "mass": self.mass})

    @classmethod
    def decode(cls, payload: bytes, limits: Limits) -> RobotStateMsg:
        r = _load(cls.KIND, payload, limits)
        return cls(robot=r.int("robot", 0, limits.n - 1), seq=r.int("seq", 0), stamp=r.float("stamp"),
                   tick=r.int("tick", 0), position=r.vector("position", 2), a_hat=r.f64("a_hat", limits.m),
                   mode=r.int("mode", 0, 2), phase=r.str("phase", PHASES), used=r.ids("used", limits.n),
                   centroid=r.vector("centroid", 2), lam_max=r.float("lam_max"), lam_min=r.float("lam_min"),
                   beta_norm=r.float("beta_norm"), mass=r.float("mass"))


PHASES = ("partition", "stopped", "wait", "tour", "cover")


@dataclass(frozen=True)
class FloodMsg:
    """Robot -> neighbours, in its TDMA slot: its mode-estimate tuple (Algorithm 2)."""

    KIND: ClassVar[str] = "flood"
    robot: int
    seq: int
    stamp: float
    modes: tuple[int, ...]

    def encode(self) -> bytes:
        return _dumps({"robot": self.robot, "seq": self.seq, "stamp": self.stamp, "modes": list(self.modes)})

    @classmethod
    def decode(cls, payload: bytes, limits: Limits) -> FloodMsg:
        r = _load(cls.KIND, payload, limits)
        raw = r._get("modes")
        if not isinstance(raw, list) or len(raw) != limits.n:
            raise WireError(f"flood.modes: expected a list of {limits.n} modes")
        modes = tuple(_Reader("flood", {"m": v}).int("m", 0, 2) for v in raw)
        return cls(robot=r.int("robot", 0, limits.n - 1), seq=r.int("seq", 0), stamp=r.float("stamp"),
                   modes=modes)


@dataclass(frozen=True, eq=False)
class CommandMsg:
    """Robot -> world: the velocity to hold from now on."""

    KIND: ClassVar[str] = "command"
    robot: int
    seq: int
    stamp: float
    tick: int
    velocity: np.ndarray  # (2,)

    def encode(self) -> bytes:
        return _dumps({"robot": self.robot, "seq": self.seq, "stamp": self.stamp, "tick": self.tick,
                       "velocity": self.velocity.tolist()})

    @classmethod
    def decode(cls, payload: bytes, limits: Limits) -> CommandMsg:
        r = _load(cls.KIND, payload, limits)
        return cls(robot=r.int("robot", 0, limits.n - 1), seq=r.int("seq", 0), stamp=r.float("stamp"),
                   tick=r.int("tick", 0), velocity=r.vector("velocity", 2))


@dataclass(frozen=True)
class EventMsg:
    """Robot -> log: something worth a line in the record (mode change, tour planned, message rejected)."""

    KIND: ClassVar[str] = "event"
    robot: int
    seq: int
    stamp: float
    event: str
    data: dict[str, Any] = field(default_factory=dict)

    def encode(self) -> bytes:
        return _dumps({"robot": self.robot, "seq": self.seq, "stamp": self.stamp, "event": self.event,
                       "data": self.data})

    @classmethod
    def decode(cls, payload: bytes, limits: Limits) -> EventMsg:
        r = _load(cls.KIND, payload, limits)
        data = r._get("data")
        if not isinstance(data, dict):
            raise WireError("event.data: expected a JSON object")
        return cls(robot=r.int("robot", 0, limits.n - 1), seq=r.int("seq", 0), stamp=r.float("stamp"),
                   event=r.str("event"), data=data)


ROBOT_MESSAGES = (RobotStateMsg, FloodMsg, CommandMsg, EventMsg)
