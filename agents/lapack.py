"""The LAPACK and BLAS routines the estimator calls, taken from scipy's own f2py extension modules.

``scipy.linalg`` is the usual way in, but importing it builds the whole package, and its array-API layer
loads numpy.testing, numpy.f2py and numpy.ma: about 0.2 CPU s in every robot process, some 40% of a robot's
imports, and 20 s of CPU when 100 robots start at once. The modules that ``scipy.linalg.lapack`` and
``scipy.linalg.blas`` re-export, ``_flapack`` and ``_fblas``, need only numpy. They are loaded here from
scipy's folder under their own full names, so that a process which also imports scipy.linalg shares
one initialised copy. Where that fails (another scipy layout), scipy.linalg is imported as usual.

``flapack`` and ``fblas`` give the same functions as ``scipy.linalg.lapack`` and ``scipy.linalg.blas``.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
from pathlib import Path
from types import ModuleType


def _extension(package: str, name: str) -> ModuleType:
    """The compiled module ``package.name``, loaded without running ``package``'s ``__init__``."""
    parent = importlib.util.find_spec(package.split(".")[0])
    if parent is None or parent.origin is None:
        raise ImportError(f"{package} is not installed")
    folder = Path(parent.origin).parent.joinpath(*package.split(".")[1:])
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = folder / f"{name}{suffix}"
        if path.is_file():
            spec = importlib.util.spec_from_file_location(f"{package}.{name}", path)
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            return module
    raise ImportError(f"no compiled {package}.{name} in {folder}")


def _load() -> tuple[ModuleType, ModuleType, str]:
    try:
        lapack, blas = _extension("scipy.linalg", "_flapack"), _extension("scipy.linalg", "_fblas")
        return lapack, blas, "scipy.linalg._flapack"
    except (ImportError, OSError):
        from scipy.linalg import blas as scipy_blas
        from scipy.linalg import lapack as scipy_lapack

        return scipy_lapack, scipy_blas, "scipy.linalg.lapack"


flapack, fblas, source = _load()
