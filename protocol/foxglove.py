"""Foxglove messages as JSON (``foxglove.SceneUpdate``, ``foxglove.Grid``, ``foxglove.Log``).

Foxglove recognises a JSON channel by its schema name; the messages follow the official schemas of
the npm package ``@foxglove/schemas`` (the tests validate them against those).
"""

from __future__ import annotations

import base64
from collections.abc import Sequence

import numpy as np

FRAME = "world"
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
MODE_COLOURS = {0: (0.55, 0.55, 0.55), 1: (0.95, 0.6, 0.1), 2: (0.15, 0.7, 0.3), -1: (0.3, 0.3, 0.9)}


def timestamp(unix_ns: int) -> dict[str, int]:
    return {"sec": int(unix_ns // 1_000_000_000), "nsec": int(unix_ns % 1_000_000_000)}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> dict:
    return {"position": {"x": float(x), "y": float(y), "z": float(z)},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _colour(rgb: tuple[float, float, float], a: float = 1.0) -> dict:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _entity(stamp: dict, entity_id: str, **primitives: list) -> dict:
    out = {"timestamp": stamp, "frame_id": FRAME, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[kind] = primitives.get(kind, [])
    return out


def _line(points: np.ndarray, rgb: tuple[float, float, float], *, loop: bool, thickness: float) -> dict:
    return {"type": 1 if loop else 0, "pose": _pose(), "thickness": thickness, "scale_invariant": False,
            "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in points],
            "color": _colour(rgb), "colors": [], "indices": []}


def scene_update(unix_ns: int, positions: np.ndarray, modes: Sequence[int], cells: Sequence[np.ndarray],
                 trails: Sequence[np.ndarray], alive: Sequence[bool], region: np.ndarray) -> dict:
    """Robots (spheres coloured by mode, with labels), their Voronoi cells, trails and the outline of Q."""
    stamp = timestamp(unix_ns)
    size = 0.03
    entities = [_entity(stamp, "region", lines=[_line(region, (0.1, 0.1, 0.1), loop=True, thickness=0.006)])]
    for i, p in enumerate(positions):
        if not alive[i]:
            entities.append(_entity(stamp, f"robot/{i}", cubes=[{
                "pose": _pose(p[0], p[1]), "size": {"x": size, "y": size, "z": size}, "color": _colour((0.8, 0.1, 0.1))}]))
            continue
        rgb = MODE_COLOURS.get(int(modes[i]), MODE_COLOURS[-1])
        entities.append(_entity(
            stamp, f"robot/{i}",
            spheres=[{"pose": _pose(p[0], p[1]), "size": {"x": size, "y": size, "z": size}, "color": _colour(rgb)}],
            texts=[{"pose": _pose(p[0], p[1], 0.03), "billboard": True, "font_size": 12.0, "scale_invariant": True,
                    "color": _colour((0.0, 0.0, 0.0)), "text": str(i)}]))
    entities.append(_entity(stamp, "cells", lines=[_line(c, (0.4, 0.4, 0.45), loop=True, thickness=0.003)
                                                  for c in cells if len(c) >= 3]))
    entities.append(_entity(stamp, "trails", lines=[
        _line(t, MODE_COLOURS[-1], loop=False, thickness=0.002) for t in trails if len(t) >= 2]))
    return {"deletions": [], "entities": entities}


def grid(unix_ns: int, values: np.ndarray, *, origin: tuple[float, float], cell_size: tuple[float, float],
         name: str = "phi") -> dict:
    """A float32 heat map (rows = y) as foxglove.Grid, data base64-encoded."""
    data = np.ascontiguousarray(values, dtype="<f4")
    rows, cols = data.shape
    return {"timestamp": timestamp(unix_ns), "frame_id": FRAME, "pose": _pose(origin[0], origin[1]),
            "column_count": cols, "cell_size": {"x": float(cell_size[0]), "y": float(cell_size[1])},
            "row_stride": 4 * cols, "cell_stride": 4, "fields": [{"name": name, "offset": 0, "type": 7}],
            "data": base64.b64encode(data.tobytes()).decode("ascii")}


def log_line(unix_ns: int, level: str, message: str, *, name: str) -> dict:
    return {"timestamp": timestamp(unix_ns), "level": LOG_LEVELS[level], "message": message, "name": name,
            "file": "", "line": 0}
