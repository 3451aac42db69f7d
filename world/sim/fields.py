"""Weighting functions phi over Q: modelled (lamps, Gaussian mixture), measured (raster, samples) and
generated (rough: a seeded fractal surface whose detail is finer than any basis a robot can afford).

Every field is normalised the same way, phi = floor + (1 - floor) * max(v, 0) / max v, so its peak is
1 and it stays strictly positive, as the paper requires.
"""

from __future__ import annotations

import csv
import io
import os
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.geometry import Region
from protocol.errors import FieldDataError, one_line
from protocol.files import open_regular
from protocol.scenario import FieldConfig

_NORMALISE_RESOLUTION = 400


@dataclass(frozen=True, eq=False)
class Field:
    """phi: (k, 2) points -> (k,) values, normalised to peak 1 with a positive floor."""

    description: str
    raw: Callable[[np.ndarray], np.ndarray]
    floor: float
    peak: float  # max of ``raw`` over Q

    def __call__(self, points: np.ndarray) -> np.ndarray:
        v = np.maximum(self.raw(np.atleast_2d(points)), 0.0)
        return self.floor + (1.0 - self.floor) * v / self.peak

    def on_grid(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """phi on the tensor grid (len(ys), len(xs))."""
        gx, gy = np.meshgrid(xs, ys)
        return self(np.column_stack([gx.ravel(), gy.ravel()])).reshape(gx.shape)


def lamp_irradiance(points: np.ndarray, lamps: np.ndarray, powers: np.ndarray, height: float) -> np.ndarray:
    """Sum over lamps of P h / (d^2 + h^2)^1.5: inverse-square falloff times the incidence cosine."""
    d2 = ((points[:, None, :] - lamps[None, :, :]) ** 2).sum(axis=2)
    return (powers[None, :] * height / (d2 + height**2) ** 1.5).sum(axis=1)


def gaussian_mixture(points: np.ndarray, means: np.ndarray, sigmas: np.ndarray, weights: np.ndarray) -> np.ndarray:
    d2 = ((points[:, None, :] - means[None, :, :]) ** 2).sum(axis=2)
    return (weights[None, :] * np.exp(-d2 / (2 * sigmas[None, :] ** 2))).sum(axis=1)


def fractal_surface(resolution: int, hurst: float, seed: int) -> np.ndarray:
    """A periodic fractional-Brownian surface (resolution, resolution) by spectral synthesis, shifted to min 0.

    Each Fourier mode k != 0 gets a Gaussian random coefficient of amplitude |k|^-(hurst + 1) (so the power
    spectrum falls as |k|^-(2 hurst + 2), the spectrum of fBm in two dimensions); the constant mode is 0.
    Every scale carries detail: however fine a basis, some of the surface stays beyond it.
    """
    rng = np.random.default_rng([seed, 0x520F])
    k = np.fft.fftfreq(resolution) * resolution
    kk = np.hypot(k[:, None], k[None, :])
    amplitude = np.zeros_like(kk)
    amplitude[kk > 0] = kk[kk > 0] ** -(hurst + 1.0)
    coefficients = amplitude * (rng.standard_normal(kk.shape) + 1j * rng.standard_normal(kk.shape))
    surface = np.fft.ifft2(coefficients).real
    return surface - surface.min()


def _rough(config: FieldConfig, region: Region) -> Callable[[np.ndarray], np.ndarray]:
    r = config.rough
    surface = fractal_surface(r.resolution, r.hurst, r.seed)  # rows = y, columns = x, over Q's box
    xmin, xmax, ymin, ymax = region.bounds
    xs, ys = np.linspace(xmin, xmax, r.resolution), np.linspace(ymin, ymax, r.resolution)
    from scipy.interpolate import RegularGridInterpolator  # imported when used: it costs a process 0.4 s

    interp = RegularGridInterpolator((ys, xs), surface, method="linear", bounds_error=False, fill_value=None)
    return lambda q: interp(q[:, ::-1])


def check_field(scenario, *, base_dir: Path | None = None) -> None:
    """The scenario's field built once, before any work: a field file that does not load, a field that is
    nowhere positive over Q, is a FieldDataError (exit 2) then, not minutes into a run."""
    from agents.geometry import make_region

    build_field(scenario.field, make_region(scenario.region.vertices), base_dir=base_dir)


def build_field(config: FieldConfig, region: Region, *, base_dir: Path | None = None) -> Field:
    """The scenario's field. Relative file paths resolve against ``base_dir`` (the scenario's folder)."""
    if config.kind == "lamps":
        lamps = np.array([lamp.position for lamp in config.lamps], dtype=float)
        powers = np.array([lamp.power for lamp in config.lamps], dtype=float)
        raw = lambda q: lamp_irradiance(q, lamps, powers, config.lamp_height)  # noqa: E731
        extra = lamps
        text = f"{len(lamps)} lamps at height {config.lamp_height}"
    elif config.kind == "mixture":
        means = np.array([c.mean for c in config.components], dtype=float)
        sigmas = np.array([c.sigma for c in config.components], dtype=float)
        weights = np.array([c.weight for c in config.components], dtype=float)
        raw = lambda q: gaussian_mixture(q, means, sigmas, weights)  # noqa: E731
        extra = means
        text = f"mixture of {len(means)} Gaussians"
    elif config.kind == "rough":
        raw = _rough(config, region)
        extra = np.zeros((0, 2))
        text = f"rough fractal surface (Hurst {config.rough.hurst}, seed {config.rough.seed})"
    else:
        path = Path(config.path)
        if base_dir is not None and not path.is_absolute():
            path = base_dir / path
        raw = _raster(config, path, region) if config.kind == "raster" else _samples(config, path, region)
        extra = np.zeros((0, 2))
        text = f"{config.kind} from {path.name}"
    peak = _peak(raw, region, extra)
    if not np.isfinite(peak) or peak <= 0:
        raise FieldDataError(f"field: expected some positive values over Q, got a maximum of {peak}")
    return Field(description=text, raw=raw, floor=config.floor, peak=peak)


def _peak(raw: Callable[[np.ndarray], np.ndarray], region: Region, extra: np.ndarray) -> float:
    xmin, xmax, ymin, ymax = region.bounds
    xs = np.linspace(xmin, xmax, _NORMALISE_RESOLUTION)
    ys = np.linspace(ymin, ymax, _NORMALISE_RESOLUTION)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    if len(extra):
        pts = np.vstack([pts, extra])
    pts = pts[region.contains(pts)]
    return float(np.max(raw(pts)))


def _to_data(points: np.ndarray, region: Region, extent: tuple[float, float, float, float]) -> np.ndarray:
    """Map points of Q's bounding box linearly onto the data's extent."""
    xmin, xmax, ymin, ymax = region.bounds
    ex0, ex1, ey0, ey1 = extent
    u = (points[:, 0] - xmin) / (xmax - xmin)
    v = (points[:, 1] - ymin) / (ymax - ymin)
    return np.column_stack([ex0 + u * (ex1 - ex0), ey0 + v * (ey1 - ey0)])


def _check_values(values: np.ndarray, where: str) -> np.ndarray:
    if values.size == 0:
        raise FieldDataError(f"{where}: expected values, got none")
    if not np.all(np.isfinite(values)):
        bad = int(np.sum(~np.isfinite(values)))
        raise FieldDataError(f"{where}: expected finite values, got {bad} NaN or infinite")
    return values


FILE_BYTES_MAX = 1 << 30  # a field file larger than this is refused (a measured map is megabytes)
GRID_CELLS_MAX = 64 << 20  # a raster of more cells than this is refused
COORD_MAX = 1e12  # |coordinate| of a field file's points, and its span's least share of its magnitude
SPAN_MIN = 1e-9


def _opened(path: Path):
    """The field file, opened only if it is a regular file of a readable size (FieldDataError, else)."""
    try:
        handle = open_regular(path)
    except OSError as exc:
        raise FieldDataError(
            f"field.path: expected a readable file, got {str(path)!r} ({exc.strerror or exc})"
        ) from None
    size = os.fstat(handle.fileno()).st_size
    if size > FILE_BYTES_MAX:
        handle.close()
        raise FieldDataError(f"field.path: expected a file of at most {FILE_BYTES_MAX >> 20} MB, got {size >> 20} MB")
    return handle


def _numeric(array: np.ndarray, where: str) -> np.ndarray:
    """``array`` as float64, if it holds plain numbers (not strings, objects, records or booleans)."""
    dtype = np.asarray(array).dtype
    if dtype.names is not None or dtype.kind not in "iuf":
        raise FieldDataError(f"{where}: expected numbers, got an array of {dtype}")
    if np.asarray(array).size > GRID_CELLS_MAX:
        raise FieldDataError(f"{where}: expected at most {GRID_CELLS_MAX} values, got {np.asarray(array).size}")
    return np.asarray(array, dtype=float)


def _check_span(values: np.ndarray, where: str) -> None:
    """Coordinates that are finite, within +-COORD_MAX, and spread (not a point or a line of zero width)."""
    if not np.isfinite(values).all() or np.abs(values).max(initial=0) > COORD_MAX:
        raise FieldDataError(f"{where}: expected finite coordinates within +-{COORD_MAX:g}")
    span = float(values.max() - values.min()) if values.size else 0.0
    if span <= SPAN_MIN * max(1.0, float(np.abs(values).max(initial=0))):
        raise FieldDataError(f"{where}: expected coordinates that span some distance, got a span of {span:g}")


def load_raster(config: FieldConfig, path: Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A grid (rows = y ascending, columns = x ascending) and, from an .npz, its coordinates if named."""
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".npz", ".csv", ".txt"):
        raise FieldDataError(f"field.path: expected a .csv, .npy or .npz grid, got {path.name!r}")
    xs = ys = None
    try:
        handle = _opened(path)
        if suffix == ".npy":
            with handle:
                grid = _numeric(np.load(handle, allow_pickle=False), f"field.path {path.name}")
        elif suffix == ".npz":
            with handle, np.load(handle, allow_pickle=False) as data:
                if config.npz_key not in data:
                    raise FieldDataError(
                        f"field.npz_key: expected one of {', '.join(sorted(data))}, got {config.npz_key!r}"
                    )
                grid = _numeric(data[config.npz_key], f"field.npz_key {config.npz_key}")
                for key, name in ((config.npz_x_key, "npz_x_key"), (config.npz_y_key, "npz_y_key")):
                    if key and key not in data:
                        raise FieldDataError(f"field.{name}: expected one of {', '.join(sorted(data))}, got {key!r}")
                xs = _numeric(data[config.npz_x_key], "field.npz_x_key") if config.npz_x_key else None
                ys = _numeric(data[config.npz_y_key], "field.npz_y_key") if config.npz_y_key else None
        else:
            with handle:
                grid = np.loadtxt(handle, delimiter=",", ndmin=2)
    except FieldDataError:
        raise
    except (ValueError, OSError, EOFError, TypeError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        raise FieldDataError(
            f"field.path: could not read {path.name} as a numeric grid ({one_line(str(exc))[:200]})"
        ) from None
    if grid.ndim != 2 or min(grid.shape) < 2:
        raise FieldDataError(f"field.path: expected a 2-D grid of at least 2 x 2, got shape {grid.shape}")
    _check_values(grid, f"field.path {path.name}")
    for coords, size, axis in ((xs, grid.shape[1], "x"), (ys, grid.shape[0], "y")):
        if coords is None:
            continue
        if coords.shape != (size,) or not np.isfinite(coords).all() or np.any(np.diff(coords) <= 0):
            raise FieldDataError(
                f"field.npz_{axis}_key: expected {size} finite increasing coordinates, got shape {coords.shape}"
            )
        _check_span(coords, f"field.npz_{axis}_key")
    return grid, xs, ys


def _raster(config: FieldConfig, path: Path, region: Region) -> Callable[[np.ndarray], np.ndarray]:
    grid, xs, ys = load_raster(config, path)
    if config.extent:
        ex = config.extent
    elif xs is not None and ys is not None:
        ex = (float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1]))
    else:
        ex = region.bounds
    xs = np.linspace(ex[0], ex[1], grid.shape[1]) if xs is None else xs
    ys = np.linspace(ex[2], ex[3], grid.shape[0]) if ys is None else ys
    from scipy.interpolate import RegularGridInterpolator

    interp = RegularGridInterpolator((ys, xs), grid, method="linear", bounds_error=False, fill_value=None)
    extent = (ex[0], ex[1], ex[2], ex[3])
    return lambda q: interp(_to_data(q, region, extent)[:, ::-1])


def load_samples(config: FieldConfig, path: Path) -> np.ndarray:
    """(k, 3) x, y, value rows of a sample CSV with a header, after the ``select`` filters: at least 3
    distinct points that span an area (samples at one point or on one line interpolate nothing); rows at
    the same point are averaged."""
    filters = [item.split("=", 1) for item in config.select]
    rows = []
    try:
        with _opened(path) as binary, io.TextIOWrapper(binary, newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            header = reader.fieldnames or []
            for name in [*config.columns, *(f[0] for f in filters)]:
                if name not in header:
                    raise FieldDataError(
                        f"field.columns: expected a column {name!r} in {path.name}, "
                        f"got columns {', '.join(header) or 'none'}"
                    )
            for line, row in enumerate(reader, start=2):
                if not all(_matches(row[col], want) for col, want in filters):
                    continue
                try:
                    rows.append([float(row[c]) for c in config.columns])
                except (TypeError, ValueError):
                    got = [row[c] for c in config.columns]
                    raise FieldDataError(
                        f"{path.name} line {line}: expected numbers in {', '.join(config.columns)}, got {got}"
                    ) from None
    except UnicodeDecodeError as exc:
        raise FieldDataError(f"field.path: {path.name} is not UTF-8 text ({exc.reason})") from None
    except csv.Error as exc:
        raise FieldDataError(
            f"field.path: {path.name} is not a CSV file this reads ({one_line(str(exc))[:200]})"
        ) from None
    data = np.array(rows, dtype=float).reshape(-1, 3)
    if len(data):
        _check_values(data, f"field.path {path.name}")
    points, where = np.unique(data[:, :2], axis=0, return_inverse=True)
    if len(points) < len(data):  # rows at one point: their mean
        values = np.bincount(where.ravel(), weights=data[:, 2]) / np.bincount(where.ravel())
        data = np.column_stack([points, values])
    if len(data) < 3:
        raise FieldDataError(
            f"field.select: expected at least 3 distinct sample points in {path.name}, got {len(data)}"
        )
    for axis, name in ((0, config.columns[0]), (1, config.columns[1])):
        _check_span(data[:, axis], f"field.columns {name} in {path.name}")
    centred = data[:, :2] - data[:, :2].mean(axis=0)
    scale = np.abs(centred).max(axis=0)
    if np.linalg.matrix_rank(centred / scale, tol=1e-9 * len(data)) < 2:
        raise FieldDataError(f"field.path: the samples in {path.name} lie on one line: they span no area")
    return data


def _matches(cell: str, want: str) -> bool:
    if cell == want:
        return True
    try:
        return float(cell) == float(want)
    except ValueError:
        return False


def _samples(config: FieldConfig, path: Path, region: Region) -> Callable[[np.ndarray], np.ndarray]:
    data = load_samples(config, path)
    xy, v = data[:, :2], data[:, 2]
    ex = config.extent or (float(xy[:, 0].min()), float(xy[:, 0].max()), float(xy[:, 1].min()), float(xy[:, 1].max()))
    if ex[0] >= ex[1] or ex[2] >= ex[3]:
        raise FieldDataError(f"field.path: samples in {path.name} span no area (extent {ex})")
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    try:
        linear = LinearNDInterpolator(xy, v)
        nearest = NearestNDInterpolator(xy, v)
    except (ValueError, RuntimeError) as exc:  # QhullError: points too close to tell apart
        raise FieldDataError(
            f"field.path: the samples in {path.name} cannot be triangulated ({one_line(str(exc))[:120]})"
        ) from None
    extent = (ex[0], ex[1], ex[2], ex[3])

    def evaluate(q: np.ndarray) -> np.ndarray:
        d = _to_data(q, region, extent)
        out = linear(d)
        missing = ~np.isfinite(out)
        if np.any(missing):
            out[missing] = nearest(d[missing])
        return out

    return evaluate
