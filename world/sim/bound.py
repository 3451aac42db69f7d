"""Theorem 1's bound (17) on the parameter error, and how to say whether it tells anything: pure arithmetic on
what the robots publish, so the log tools read it without the world's solvers."""

from __future__ import annotations

import math

import numpy as np


def theorem_bound(
    lam_max: np.ndarray,
    lam_min: np.ndarray,
    beta_norm: np.ndarray,
    min_eig_sum: float,
    *,
    phi_eps_max: float,
    lambda0: float,
    a_max: float,
) -> float:
    """Right side of (17) from each robot's |Lambda^1/2|^2, lambda_min and |Lambda^-1/2 beta| (n,)."""
    numer = np.sum(2.0 * np.sqrt(lam_max) * (beta_norm * phi_eps_max + lambda0 * a_max / np.sqrt(lam_min)))
    return float(numer / min_eig_sum) if min_eig_sum > 0 else math.inf


def largest_param_error(a: np.ndarray, *, a_min: float, a_max: float) -> float:
    """max |a_hat - a| over a_hat in [a_min, a_max]^m: |max(a - a_min, a_max - a)|, each coordinate as far
    as the box lets it go from a (m,). A bound (17) near it says little; at or above it, nothing."""
    a = np.asarray(a, dtype=float)
    return float(np.linalg.norm(np.maximum(a - a_min, a_max - a)))


def describe_bound(bound: float, error: float, largest: float, min_eig: float | None = None) -> str:
    """Bound (17) beside the true error, in words: how many times the error, how it compares with the largest
    error the box allows and, given min eig(sum_j Lambda_j), its numerator."""
    if not (math.isfinite(bound) and math.isfinite(error)):
        return f"bound (17) {bound:.4g}, true max |a_hat - a| {error:.4g}"
    ratio = f"{bound / error:.0f}x the true error" if error > 0 else "the true error is 0"
    text = f"bound (17) {bound:.4g} against the true max |a_hat - a| {error:.4g} ({ratio})"
    if min_eig is not None and math.isfinite(min_eig) and min_eig > 0:
        text += f"; = numerator {bound * min_eig:.4g} / min eig(sum_j Lambda_j) {min_eig:.4g}"
    return text + "; " + bound_verdict(bound, largest)


def bound_verdict(bound: float, largest: float) -> str:
    """Whether bound (17) is small, said plainly against ``largest_param_error``."""
    if bound >= largest:
        return (
            f"not small: above {largest:.4g}, the largest error any a_hat in [a_min, a_max]^m can have, "
            "so it certifies nothing"
        )
    if bound >= 0.1 * largest:
        return (
            f"not small: {bound / largest:.0%} of {largest:.4g}, the largest error any a_hat in "
            "[a_min, a_max]^m can have, so it says little"
        )
    return f"informative: {bound / largest:.1%} of {largest:.4g}, the largest error the box allows"
