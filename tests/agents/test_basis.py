"""The Gaussian basis of eq 4 and its separable evaluation on grids."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.basis import make_basis


def test_normalisation_is_the_papers_one_over_two_pi_sigma():
    basis = make_basis((0, 1, 0, 1), 15, "auto")
    assert basis.sigma == pytest.approx(1 / 28)
    peak = basis.evaluate(basis.centres[:1])[0, 0]
    assert peak == pytest.approx(1 / (2 * math.pi * basis.sigma))


def test_centres_cover_the_box_boundary_included_in_row_major_order():
    basis = make_basis((0, 2, 0, 1), 5, 0.1)
    c = basis.centres
    assert c[0].tolist() == [0, 0] and c[-1].tolist() == [2, 1]
    assert c[1].tolist() == [0.5, 0]  # x varies fastest


def test_separable_grid_matches_direct_evaluation():
    basis = make_basis((0, 1, 0, 1), 7, "auto")
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, basis.m)
    xs, ys = np.linspace(0, 1, 23), np.linspace(0, 1, 19)
    gx, gy = basis.factor_x(xs), basis.factor_y(ys)
    mx, my = np.meshgrid(xs, ys)
    direct = basis.evaluate(np.column_stack([mx.ravel(), my.ravel()])) @ a
    assert np.allclose(basis.on_grid(a, gx, gy).ravel(), direct, rtol=1e-12)
    w = rng.uniform(0, 1, (19, 23))
    projected = basis.evaluate(np.column_stack([mx.ravel(), my.ravel()])).T @ w.ravel()
    assert np.allclose(basis.project_grid(w, gx, gy), projected, rtol=1e-12)
    assert np.allclose(basis.value(np.column_stack([mx.ravel(), my.ravel()]), a, chunk=50), direct, rtol=1e-12)


def test_far_factors_are_exactly_zero_not_subnormal():
    basis = make_basis((0, 1, 0, 1), 15, "auto")
    f = basis.factor_x(np.array([0.0]))
    assert f[0, -1] == 0.0
    assert np.all((f == 0) | (f >= np.finfo(float).tiny))
