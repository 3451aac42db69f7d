"""The cache of ground truth (LP solutions, k-means references) on disk: one ``.npz`` per entry, named by a
hash of everything it depends on, written atomically. An entry is untrusted input: anything that is not a
regular file of ours that reads whole, with the shapes and values asked for, is computed again (with a
warning), never blamed on the scenario."""

from __future__ import annotations

import hashlib
import logging
import math
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from protocol.files import open_regular

log = logging.getLogger(__name__)

_CACHE_VERSION = b"rac-truth-v1"


def cache_dir(configured: str = "") -> Path:
    if configured:
        return Path(configured)
    env = os.environ.get("RAC_CACHE_DIR")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rac"


def entry_key(*parts: bytes | np.ndarray) -> str:
    h = hashlib.sha256(_CACHE_VERSION)
    for part in parts:
        h.update(part if isinstance(part, bytes) else np.ascontiguousarray(part, dtype=float).tobytes())
    return h.hexdigest()[:20]


CACHE_ENTRY_MAX = 256 << 20  # bytes: our entries are kilobytes; a larger one is not ours


def load_entry(path: Path) -> dict[str, np.ndarray] | None:
    """A cache entry's arrays; None when it is missing, or anything but a regular file of ours that reads
    (a FIFO, a folder, a truncated or foreign file): it is then computed again, with a warning."""
    try:
        with open_regular(path) as f:  # never blocks on a FIFO; our handle, closed on any error
            if os.fstat(f.fileno()).st_size > CACHE_ENTRY_MAX:
                raise ValueError(f"{os.fstat(f.fileno()).st_size} bytes, more than an entry holds")
            with np.load(f, allow_pickle=False) as data:
                return {k: data[k] for k in data}
    except FileNotFoundError:
        return None
    except (OSError, ValueError, TypeError, EOFError, zipfile.BadZipFile, zlib.error) as exc:  # TypeError: a .npy
        log.warning("the cache entry %s is unusable (%s): computing it again", path, exc)
        return None


def lp_entry(
    cached: dict[str, np.ndarray] | None, m: int, a_min: float, a_max: float
) -> tuple[np.ndarray, float] | None:
    """A cached LP solution, if it is one for this basis: m finite parameters within the bounds, and a
    finite error; None (computed again, with a warning) otherwise."""
    if cached is None:
        return None
    try:
        a, eps = np.asarray(cached["a"], dtype=float), float(cached["eps"])
    except (KeyError, TypeError, ValueError):
        a, eps = np.zeros(0), math.nan
    slack = 1e-9 * max(1.0, a_max)
    if a.shape != (m,) or not np.isfinite(a).all() or not math.isfinite(eps) or eps < 0:
        ok = False
    else:
        ok = bool(a.min() >= a_min - slack and a.max() <= a_max + slack)
    if not ok:
        log.warning("a cached LP solution is not one for this basis (shape %s): computing it again", a.shape)
        return None
    return a, eps


def save_entry(path: Path, **arrays: np.ndarray) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except OSError as exc:
        log.warning("could not cache %s: %s", path, exc)
