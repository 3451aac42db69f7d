"""The sparse GP's math against the exact Gaussian process and against itself: features and the explained
variance agree with the kernel written out, the posterior equals the exact one when the inducing points are
the data, statistics add up in any order and batching, and a sample never makes the posterior less sure."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agents.gp import kernel as gp

LENGTHS = st.floats(0.15, 0.6)
points = st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=1, max_size=12).map(np.array)


def direct(a: np.ndarray, b: np.ndarray, length: float, variance: float) -> np.ndarray:
    """k(a_i, b_j) written out: (len(a), len(b))."""
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
    return variance * np.exp(-d2 / (2 * length**2))


def kernel(per_side: int = 5, length: float = 0.3, variance: float = 0.09) -> gp.Kernel:
    return gp.grid_kernel((0.0, 1.0, 0.0, 1.0), per_side=per_side, length=length, variance=variance)


@given(q=points, length=LENGTHS)
def test_whitened_features_reproduce_the_kernel_and_what_it_explains(q, length):
    k = kernel(per_side=6, length=length)
    f = k.features(q)
    z = k.points
    kzz = direct(z, z, length, k.variance) + k.variance * gp.JITTER * (1 + gp.JITTER) * np.eye(k.m)  # ~jittered
    explained = np.einsum(
        "ij,ji->i", direct(q, z, length, k.variance), np.linalg.solve(kzz, direct(z, q, length, k.variance))
    )
    assert np.allclose(np.einsum("ij,ij->i", f, f), k.explained(q), rtol=1e-9, atol=1e-12)
    assert np.allclose(k.explained(q), explained, atol=1e-5)
    assert np.all(k.explained(q) <= k.variance * (1 + 1e-9)) and np.all(k.explained(q) >= 0)
    # phi_z(p)^T phi_z(q) = k_z(p)^T K_zz^-1 k_z(q): the Nystrom kernel, which equals k on the inducing points
    assert np.allclose(k.features(z) @ k.features(z).T, direct(z, z, length, k.variance), atol=1e-5)


@given(seed=st.integers(0, 2**32 - 1), noise=st.floats(0.02, 0.3))
def test_with_the_inducing_points_as_the_data_the_posterior_is_the_exact_one(seed, noise):
    k = kernel()
    rng = np.random.default_rng(seed)
    x, y, q = k.points, rng.uniform(0, 1, k.m), rng.uniform(0, 1, (6, 2))
    post = gp.add(k, gp.prior(k), x, y, mean=0.5, noise=noise)
    kxx, kqx = direct(x, x, k.length, k.variance), direct(q, x, k.length, k.variance)
    solve = np.linalg.solve(kxx + noise**2 * np.eye(k.m), np.column_stack([y - 0.5, kqx.T]))
    assert np.allclose(gp.mean_at(k, post, q, mean=0.5), 0.5 + kqx @ solve[:, 0], atol=1e-4)
    assert np.allclose(gp.variance_at(k, post, q), k.variance - np.einsum("ij,ji->i", kqx, solve[:, 1:]), atol=1e-5)


@given(q=points, seed=st.integers(0, 2**32 - 1), split=st.integers(0, 12))
def test_statistics_add_up_in_any_order_and_any_batches(q, seed, split):
    k = kernel(per_side=4)
    y = np.random.default_rng(seed).uniform(0, 1, len(q))
    one = gp.add(k, gp.prior(k), q, y, mean=0.5, noise=0.05)
    a, b = q[:split], q[split:]
    two = gp.add(k, gp.add(k, gp.prior(k), a, y[:split], mean=0.5, noise=0.05), b, y[split:], mean=0.5, noise=0.05)
    order = np.random.default_rng(seed + 1).permutation(len(q))
    mixed = gp.add(k, gp.prior(k), q[order], y[order], mean=0.5, noise=0.05)
    for other in (two, mixed):
        assert np.allclose(other.a, one.a) and np.allclose(other.b, one.b) and other.count == one.count == len(q)
        assert np.allclose(other.weights, one.weights, atol=1e-8)


@given(first=points, more=points)
def test_a_sample_never_makes_the_posterior_less_sure(first, more):
    k = kernel()
    grid = np.array([(x, y) for x in np.linspace(0, 1, 7) for y in np.linspace(0, 1, 7)])
    before = gp.add(k, gp.prior(k), first, np.full(len(first), 0.3), mean=0.5, noise=0.05)
    after = gp.add(k, before, more, np.full(len(more), 0.9), mean=0.5, noise=0.05)
    prior = gp.variance_at(k, gp.prior(k), grid)
    assert np.allclose(prior, k.variance)
    v0, v1 = gp.variance_at(k, before, grid), gp.variance_at(k, after, grid)
    assert np.all(v1 <= v0 + 1e-9) and np.all(v0 <= prior + 1e-9) and np.all(v1 >= 0)


def test_the_mean_on_a_tensor_grid_is_the_mean_at_its_points_and_interpolates_a_dense_sample():
    k = kernel(per_side=11, length=0.15)
    xs, ys = np.linspace(0, 1, 9), np.linspace(0, 1, 8)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    field = lambda p: 0.5 + 0.3 * np.sin(3 * p[:, 0]) * np.cos(2 * p[:, 1])  # noqa: E731
    post = gp.add(k, gp.prior(k), grid, field(grid), mean=0.5, noise=0.01)
    on_grid = gp.mean_on_grid(k, post.weights, k.wx(xs), k.wy(ys), mean=0.5)
    assert np.allclose(on_grid.ravel(), gp.mean_at(k, post, grid, mean=0.5), atol=1e-12)
    assert np.abs(on_grid.ravel() - field(grid)).max() < 0.01  # through its data, within the noise
    inside = np.random.default_rng(0).uniform(0.1, 0.9, (50, 2))
    assert np.abs(gp.mean_at(k, post, inside, mean=0.5) - field(inside)).max() < 0.02


def test_a_steps_cost_does_not_grow_with_the_samples_held():
    """What a step touches is M x M, however many samples the posterior holds."""
    k = kernel(per_side=6)
    rng = np.random.default_rng(1)
    post = gp.prior(k)
    for _ in range(20):
        post = gp.add(k, post, rng.uniform(0, 1, (50, 2)), rng.uniform(0, 1, 50), mean=0.5, noise=0.05)
    assert post.count == 1000
    assert post.a.shape == post.chol.shape == (k.m, k.m) and post.b.shape == post.weights.shape == (k.m,)


@pytest.mark.parametrize("length, per_side", [(0.1, 15), (0.15, 10), (0.3, 6)])
def test_inducing_points_are_spaced_so_they_explain_all_but_a_sliver(length, per_side):
    assert gp.inducing_per_side(length, 1.0, most=30) == per_side
    k = kernel(per_side=per_side, length=length, variance=1.0)
    g = np.linspace(0, 1, 121)
    gx, gy = np.meshgrid(g, g)
    assert 1.0 - k.explained(np.column_stack([gx.ravel(), gy.ravel()])).min() < 3e-3
    assert gp.inducing_per_side(0.001, 1.0, most=30) == 30 and gp.inducing_per_side(5.0, 1.0, most=30) == 2
