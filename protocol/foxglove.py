"""Foxglove messages as typed records: ``foxglove.SceneUpdate``, ``foxglove.Grid`` and ``foxglove.Log``.

Foxglove recognises a JSON channel by its schema name; the records follow the official schemas of the
npm package ``@foxglove/schemas`` field for field (the tests validate them against those), and the
schemas the log carries are generated from these definitions like every other record's
(``protocol.schema``), titled with the schema name.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, ClassVar

import msgspec
import numpy as np

from protocol.wire import Record

FRAME = "world"
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
MODE_COLOURS = {0: (0.55, 0.55, 0.55), 1: (0.95, 0.6, 0.1), 2: (0.15, 0.7, 0.3), -1: (0.3, 0.3, 0.9)}


class _Part(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    pass


class Timestamp(_Part):
    sec: Annotated[int, msgspec.Meta(ge=0, lt=2**32)]
    nsec: Annotated[int, msgspec.Meta(ge=0, lt=1_000_000_000)]


class Duration(_Part):
    sec: int
    nsec: Annotated[int, msgspec.Meta(ge=0, lt=1_000_000_000)]


class Vector3(_Part):
    x: float
    y: float
    z: float


class Vector2(_Part):
    x: float
    y: float


class Quaternion(_Part):
    x: float
    y: float
    z: float
    w: float


class Pose(_Part):
    position: Vector3
    orientation: Quaternion


class Color(_Part):
    r: float
    g: float
    b: float
    a: float


class KeyValuePair(_Part):
    key: str
    value: str


class CubePrimitive(_Part):
    pose: Pose
    size: Vector3
    color: Color


class SpherePrimitive(_Part):
    pose: Pose
    size: Vector3
    color: Color


class LinePrimitive(_Part):
    type: Annotated[int, msgspec.Meta(ge=0, le=2)]  # 0 strip, 1 loop, 2 list
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: tuple[Vector3, ...]
    color: Color
    colors: tuple[Color, ...]
    indices: tuple[Annotated[int, msgspec.Meta(ge=0)], ...]


class ArrowPrimitive(_Part):
    pose: Pose
    shaft_length: float
    shaft_diameter: float
    head_length: float
    head_diameter: float
    color: Color


class CylinderPrimitive(_Part):
    pose: Pose
    size: Vector3
    bottom_scale: float
    top_scale: float
    color: Color


class TriangleListPrimitive(_Part):
    pose: Pose
    points: tuple[Vector3, ...]
    color: Color
    colors: tuple[Color, ...]
    indices: tuple[Annotated[int, msgspec.Meta(ge=0)], ...]


class ModelPrimitive(_Part):
    pose: Pose
    scale: Vector3
    color: Color
    override_color: bool
    url: str
    media_type: str
    data: bytes  # base64 on the wire


class TextPrimitive(_Part):
    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


class SceneEntityDeletion(_Part):
    timestamp: Timestamp
    type: Annotated[int, msgspec.Meta(ge=0, le=1)]
    id: str


class SceneEntity(_Part):
    timestamp: Timestamp
    frame_id: str
    id: str
    lifetime: Duration
    frame_locked: bool
    metadata: tuple[KeyValuePair, ...]
    arrows: tuple[ArrowPrimitive, ...]  # we send none of these (their schema is whole all the same)
    cubes: tuple[CubePrimitive, ...]
    spheres: tuple[SpherePrimitive, ...]
    cylinders: tuple[CylinderPrimitive, ...]  # none
    lines: tuple[LinePrimitive, ...]
    triangles: tuple[TriangleListPrimitive, ...]  # none
    texts: tuple[TextPrimitive, ...]
    models: tuple[ModelPrimitive, ...]  # none


class SceneUpdate(Record):
    SCHEMA: ClassVar[str] = "foxglove.SceneUpdate"
    KIND: ClassVar[str] = "scene"
    LARGE: ClassVar[bool] = True
    deletions: tuple[SceneEntityDeletion, ...]
    entities: tuple[SceneEntity, ...]


class PackedElementField(_Part):
    name: str
    offset: Annotated[int, msgspec.Meta(ge=0)]
    type: Annotated[int, msgspec.Meta(ge=0, le=8)]


class Grid(Record):
    SCHEMA: ClassVar[str] = "foxglove.Grid"
    KIND: ClassVar[str] = "grid"
    LARGE: ClassVar[bool] = True
    timestamp: Timestamp
    frame_id: str
    pose: Pose
    column_count: Annotated[int, msgspec.Meta(ge=0)]
    cell_size: Vector2
    row_stride: Annotated[int, msgspec.Meta(ge=0)]
    cell_stride: Annotated[int, msgspec.Meta(ge=0)]
    fields: tuple[PackedElementField, ...]
    data: bytes  # base64 on the wire

    def values(self) -> np.ndarray:
        """The first field as float32 (rows, columns), when it is packed as we pack it."""
        rows = len(self.data) // self.row_stride if self.row_stride else 0
        return np.frombuffer(self.data[: rows * self.row_stride], dtype="<f4").reshape(rows, self.column_count)


class LogLine(Record):
    SCHEMA: ClassVar[str] = "foxglove.Log"
    KIND: ClassVar[str] = "log"
    timestamp: Timestamp
    level: Annotated[int, msgspec.Meta(ge=0, le=5)]
    message: Annotated[str, msgspec.Meta(max_length=4000)]
    name: Annotated[str, msgspec.Meta(max_length=200)]
    file: Annotated[str, msgspec.Meta(max_length=200)]
    line: Annotated[int, msgspec.Meta(ge=0)]


# ----------------------------------------------------------------------------- building them


def timestamp(unix_ns: int) -> Timestamp:
    return Timestamp(sec=int(unix_ns // 1_000_000_000), nsec=int(unix_ns % 1_000_000_000))


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(float(x), float(y), float(z)), orientation=Quaternion(0.0, 0.0, 0.0, 1.0))


def _colour(rgb: tuple[float, float, float], a: float = 1.0) -> Color:
    return Color(rgb[0], rgb[1], rgb[2], a)


def _entity(
    stamp: Timestamp,
    entity_id: str,
    *,
    cubes: Sequence[CubePrimitive] = (),
    spheres: Sequence[SpherePrimitive] = (),
    lines: Sequence[LinePrimitive] = (),
    texts: Sequence[TextPrimitive] = (),
) -> SceneEntity:
    return SceneEntity(
        timestamp=stamp,
        frame_id=FRAME,
        id=entity_id,
        lifetime=Duration(0, 0),
        frame_locked=False,
        metadata=(),
        arrows=(),
        cubes=tuple(cubes),
        spheres=tuple(spheres),
        cylinders=(),
        lines=tuple(lines),
        triangles=(),
        texts=tuple(texts),
        models=(),
    )


def _line(points: np.ndarray, rgb: tuple[float, float, float], *, loop: bool, thickness: float) -> LinePrimitive:
    return LinePrimitive(
        type=1 if loop else 0,
        pose=_pose(),
        thickness=thickness,
        scale_invariant=False,
        points=tuple(Vector3(float(x), float(y), 0.0) for x, y in points),
        color=_colour(rgb),
        colors=(),
        indices=(),
    )


def scene_update(
    unix_ns: int,
    positions: np.ndarray,
    modes: Sequence[int],
    cells: Sequence[np.ndarray],
    trails: Sequence[np.ndarray],
    alive: Sequence[bool],
    region: np.ndarray,
) -> SceneUpdate:
    """Robots (spheres coloured by mode, with labels), their Voronoi cells, trails and the outline of Q."""
    stamp = timestamp(unix_ns)
    size = Vector3(0.03, 0.03, 0.03)
    entities = [_entity(stamp, "region", lines=[_line(region, (0.1, 0.1, 0.1), loop=True, thickness=0.006)])]
    for i, p in enumerate(positions):
        if not alive[i]:
            entities.append(
                _entity(
                    stamp,
                    f"robot/{i}",
                    cubes=[CubePrimitive(pose=_pose(p[0], p[1]), size=size, color=_colour((0.8, 0.1, 0.1)))],
                )
            )
            continue
        rgb = MODE_COLOURS.get(int(modes[i]), MODE_COLOURS[-1])
        entities.append(
            _entity(
                stamp,
                f"robot/{i}",
                spheres=[SpherePrimitive(pose=_pose(p[0], p[1]), size=size, color=_colour(rgb))],
                texts=[
                    TextPrimitive(
                        pose=_pose(p[0], p[1], 0.03),
                        billboard=True,
                        font_size=12.0,
                        scale_invariant=True,
                        color=_colour((0.0, 0.0, 0.0)),
                        text=str(i),
                    )
                ],
            )
        )
    entities.append(
        _entity(
            stamp, "cells", lines=[_line(c, (0.4, 0.4, 0.45), loop=True, thickness=0.003) for c in cells if len(c) >= 3]
        )
    )
    entities.append(
        _entity(
            stamp,
            "trails",
            lines=[_line(t, MODE_COLOURS[-1], loop=False, thickness=0.002) for t in trails if len(t) >= 2],
        )
    )
    return SceneUpdate(deletions=(), entities=tuple(entities))


def grid(
    unix_ns: int, values: np.ndarray, *, origin: tuple[float, float], cell_size: tuple[float, float], name: str = "phi"
) -> Grid:
    """A float32 heat map (rows = y) as foxglove.Grid."""
    data = np.ascontiguousarray(values, dtype="<f4")
    rows, cols = data.shape
    return Grid(
        timestamp=timestamp(unix_ns),
        frame_id=FRAME,
        pose=_pose(origin[0], origin[1]),
        column_count=cols,
        cell_size=Vector2(float(cell_size[0]), float(cell_size[1])),
        row_stride=4 * cols,
        cell_stride=4,
        fields=(PackedElementField(name=name, offset=0, type=7),),
        data=data.tobytes(),
    )


def log_line(unix_ns: int, level: str, message: str, *, name: str) -> LogLine:
    return LogLine(
        timestamp=timestamp(unix_ns), level=LOG_LEVELS[level], message=message[:4000], name=name, file="", line=0
    )
