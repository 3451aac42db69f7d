"""agents/lapack.py: scipy's compiled LAPACK and BLAS without the scipy.linalg package, and the fallback."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import blas, lapack

from agents import lapack as fast


def test_the_functions_are_scipys_own():
    assert fast.source == "scipy.linalg._flapack"
    assert fast.flapack.dpotrf is lapack.dpotrf and fast.fblas.dtrsv is blas.dtrsv  # one initialised copy
    a = np.array([[4.0, 2.0], [2.0, 3.0]])
    chol, status = fast.flapack.dpotrf(a, lower=1, clean=1)
    assert status == 0 and np.allclose(chol @ chol.T, a)


def test_a_module_that_is_not_there_is_an_import_error():
    with pytest.raises(ImportError, match="no compiled scipy.linalg._no_such_module"):
        fast._extension("scipy.linalg", "_no_such_module")
    with pytest.raises(ImportError, match="not installed"):
        fast._extension("no_such_package_here.linalg", "_flapack")


def test_another_layout_falls_back_to_scipy_linalg(monkeypatch):
    def missing(package: str, name: str):
        raise ImportError(f"no compiled {package}.{name}")

    monkeypatch.setattr(fast, "_extension", missing)
    got_lapack, got_blas, source = fast._load()
    assert (got_lapack, got_blas, source) == (lapack, blas, "scipy.linalg.lapack")
