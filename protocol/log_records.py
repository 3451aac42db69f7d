"""What the log keeps of its own: the run's context (the basis, the true field), payloads it could not
record, and the recorder's closing counts (``protocol.records`` has what the processes send)."""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import msgspec
import numpy as np
from msgspec.structs import force_setattr

from protocol.errors import WireError
from protocol.wire import F64, FLOAT64, Limits, Points, Record, ShortText, as_array, f64_from_bytes


class GridF64(msgspec.Struct, frozen=True, forbid_unknown_fields=True, eq=False):
    """A (rows, cols) float64 grid (rows = y), flattened row-major."""

    rows: Annotated[int, msgspec.Meta(ge=0, le=4096)]
    cols: Annotated[int, msgspec.Meta(ge=0, le=4096)]
    data: F64

    def __post_init__(self) -> None:
        data = self.data
        if isinstance(data, bytes):  # decoded: base64 on the wire
            force_setattr(self, "data", f64_from_bytes(data, "grid.data"))
        else:
            force_setattr(self, "data", as_array(FLOAT64, np.asarray(data, dtype=float).ravel(), "grid.data"))
        if self.data.size != self.rows * self.cols:
            raise WireError(f"grid.data: expected {self.rows} x {self.cols} values, got {self.data.size}")

    @classmethod
    def of(cls, array: np.ndarray) -> GridF64:
        a = np.asarray(array, dtype=float)
        return cls(rows=a.shape[0], cols=a.shape[1], data=a.ravel())

    @property
    def array(self) -> np.ndarray:
        return np.asarray(self.data).reshape(self.rows, self.cols)


class BasisInfo(Record):
    """The basis (eq 4), the integration grid, Q and the optimal reconstruction: ``basis.json`` in the log."""

    SCHEMA: ClassVar[str] = "rac.BasisInfo"
    KIND: ClassVar[str] = "basis"
    LARGE: ClassVar[bool] = True
    cx: F64
    cy: F64
    sigma: Annotated[float, msgspec.Meta(gt=0)]
    scale: float
    grid_x: F64
    grid_y: F64
    region: Points
    a_optimal: F64
    phi_eps_max: Annotated[float, msgspec.Meta(ge=0)]
    optimal_l2: Annotated[float, msgspec.Meta(ge=0)]
    kmeans_cost: float = None
    kmeans_restarts: Annotated[int, msgspec.Meta(ge=1)] = None  # done ...
    kmeans_restarts_asked: Annotated[int, msgspec.Meta(ge=1)] = None  # ... of truth.kmeans_restarts

    @property
    def m(self) -> int:
        return self.cx.size * self.cy.size

    def check(self, limits: Limits) -> None:
        if self.a_optimal.size != self.m:
            raise WireError(f"basis.a_optimal: expected {self.m} values, got {self.a_optimal.size}")
        if len(self.region) < 3:
            raise WireError("basis.region: expected a polygon of 3 or more vertices")


class RunContext(Record):
    """World -> recorder (a queryable): what the log attaches, the true field and the basis."""

    SCHEMA: ClassVar[str] = "rac.RunContext"
    KIND: ClassVar[str] = "context"
    LARGE: ClassVar[bool] = True
    basis: BasisInfo
    phi: GridF64  # true phi on the integration grid
    phi_optimal: GridF64  # K^T a with the optimal a

    def check(self, limits: Limits) -> None:
        self.basis.check(limits)
        want = (self.basis.grid_y.size, self.basis.grid_x.size)
        for name in ("phi", "phi_optimal"):
            grid = getattr(self, name)
            if (grid.rows, grid.cols) != want:
                raise WireError(f"context.{name}: expected a {want[0]} x {want[1]} grid, got {grid.rows} x {grid.cols}")


class RejectedPayload(Record):
    """Recorder -> log: a payload it could not record on its topic, kept whole with the reason."""

    SCHEMA: ClassVar[str] = "rac.Rejected"
    KIND: ClassVar[str] = "rejected"
    LARGE: ClassVar[bool] = True
    key: Annotated[str, msgspec.Meta(max_length=4096)]
    reason: Annotated[str, msgspec.Meta(max_length=1000)]
    payload: bytes  # base64 on the wire
    seq: int = None
    stamp_ns: int = None


class SequenceCounts(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Per-topic sequence bookkeeping of a log: missing numbers, duplicates, reorderings, restarts."""

    last: dict[str, int] = {}  # the last sequence number seen per topic
    gaps: dict[str, int] = {}
    total_gaps: int = 0
    before_join: dict[str, int] = {}  # sent before the recorder subscribed: not a loss
    duplicates: dict[str, int] = {}
    reordered: dict[str, int] = {}
    restarts: dict[str, int] = {}


class RecorderSummary(Record):
    """The recorder's closing counts, in the log's ``recorder`` metadata and on ``recorder/status``."""

    SCHEMA: ClassVar[str] = "rac.RecorderSummary"
    KIND: ClassVar[str] = "recorder summary"
    status: Literal["recording", "finished", "failed"]
    messages: Annotated[int, msgspec.Meta(ge=0)]
    bytes: Annotated[int, msgspec.Meta(ge=0)]
    rejected: Annotated[int, msgspec.Meta(ge=0)]
    per_topic: dict[str, int]
    sequences: SequenceCounts
    error: ShortText = None  # why it failed (a write error: ENOSPC, EIO, ...)
    flushed_until_ns: int = None  # log_time of the last message safely on disk
    path: Annotated[str, msgspec.Meta(max_length=4096)] = None

    @classmethod
    def failed(cls, error: str, path: str | None) -> RecorderSummary:
        """What a recorder that could not open its log says: nothing recorded, and why."""
        return cls(
            status="failed", messages=0, bytes=0, rejected=0, per_topic={}, sequences=SequenceCounts(), error=error,
            path=path,
        )  # fmt: skip
