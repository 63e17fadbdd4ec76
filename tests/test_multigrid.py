"""Tests of photostereo.integrate._multigrid: the solvers against dense references, and their kernels."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from photostereo.integrate import _multigrid as mg


def random_weights(h, w, seed, floor_fraction=0.0, hole=True):
    """Pair weights (H, W) of a masked grid: uniform in [0.5, 2], some at 1e-4 (cut pairs)."""
    rng = np.random.default_rng(seed)
    mask = np.ones((h, w), bool)
    if hole:
        rows, cols = np.mgrid[0:h, 0:w]
        mask &= (rows - h / 2) ** 2 + (cols - w / 3) ** 2 > (min(h, w) / 5) ** 2
        mask[:, -2:] = False
    wx = np.zeros((h, w))
    wy = np.zeros((h, w))
    wx[:, :-1] = rng.uniform(0.5, 2.0, (h, w - 1)) * (mask[:, :-1] & mask[:, 1:])
    wy[:-1] = rng.uniform(0.5, 2.0, (h - 1, w)) * (mask[:-1] & mask[1:])
    for weights in (wx, wy):
        cut = (rng.random(weights.shape) < floor_fraction) & (weights > 0)
        weights[cut] = 1e-4
    return wx, wy


def reweighted_pairs(wx, wy, seed, low, high):
    """The same pairs with each weight multiplied by a random factor in [low, high]."""
    rng = np.random.default_rng(seed)
    return (np.where(wx > 0, wx * rng.uniform(low, high, wx.shape), 0.0),
            np.where(wy > 0, wy * rng.uniform(low, high, wy.shape), 0.0))


def dense_laplacian(wx, wy):
    """(H W, H W) scipy sparse Laplacian of the pair weights, the obvious way."""
    h, w = wx.shape
    index = np.arange(h * w).reshape(h, w)
    rows, cols, values = [], [], []
    for weights, head in ((wx, index[:, 1:]), (wy, index[1:])):
        tail = index[: head.shape[0], : head.shape[1]]
        wgt = weights[: head.shape[0], : head.shape[1]]
        rows += [tail.ravel(), head.ravel(), tail.ravel(), head.ravel()]
        cols += [head.ravel(), tail.ravel(), tail.ravel(), head.ravel()]
        values += [-wgt.ravel(), -wgt.ravel(), wgt.ravel(), wgt.ravel()]
    return sp.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(h * w, h * w))


def consistent_rhs(wx, wy, seed):
    """A right-hand side in the range of the Laplacian: A times a random vector."""
    rng = np.random.default_rng(seed)
    A = dense_laplacian(wx, wy)
    return (A @ rng.normal(size=A.shape[0])).reshape(wx.shape), A


def assert_same_up_to_constants(x, y, wx, wy, atol):
    """x - y is constant on each connected component of the pair graph."""
    from scipy.sparse.csgraph import connected_components

    A = dense_laplacian(wx, wy)
    active = np.asarray(abs(A).sum(axis=1)).ravel() > 0
    count, labels = connected_components(A[active][:, active] != 0, directed=False)
    d = (x - y).ravel()[active]
    means = np.bincount(labels, d, count) / np.bincount(labels)
    np.testing.assert_allclose(d - means[labels], 0.0, atol=atol)


@pytest.mark.parametrize("solver", [mg.GridLaplacian, mg.PairwiseLaplacian])
@pytest.mark.parametrize("floor_fraction", [0.0, 0.05])
def test_solves_a_masked_weighted_laplacian(solver, floor_fraction):
    wx, wy = random_weights(40, 57, seed=1, floor_fraction=floor_fraction)
    b, A = consistent_rhs(wx, wy, seed=2)
    x, iterations, converged = solver(wx, wy).solve_grid(b, None, 1e-10, 2000)
    assert converged
    residual = b.ravel() - A @ x.ravel()
    assert np.linalg.norm(residual) <= 1e-9 * np.linalg.norm(b)
    reference = np.linalg.lstsq(A.toarray(), b.ravel(), rcond=None)[0]
    assert_same_up_to_constants(x.ravel(), reference, wx, wy, atol=1e-6 * np.ptp(reference))


def test_pairwise_needs_few_iterations_across_cut_pairs():
    # Cut pairs (1e-4) along lines: fixed 2 x 2 blocks straddle them, matched pairs do not.
    wx, wy = random_weights(64, 64, seed=3, hole=False)
    wx[:, 20] = wx[:, 41] = 1e-4
    wy[30] = 1e-4
    b, _ = consistent_rhs(wx, wy, seed=4)
    _, grid_iterations, _ = mg.GridLaplacian(wx, wy).solve_grid(b, None, 1e-8, 2000)
    _, pair_iterations, converged = mg.PairwiseLaplacian(wx, wy).solve_grid(b, None, 1e-8, 2000)
    assert converged
    assert pair_iterations < grid_iterations


def test_compiled_k_cycle_matches_the_python_cycle():
    wx, wy = random_weights(50, 61, seed=5, floor_fraction=0.05)
    b, _ = consistent_rhs(wx, wy, seed=6)
    solver = mg.PairwiseLaplacian(wx, wy)
    solver.compiled_cycle = 2  # the compiled K-cycle, against its Python twin
    bb = b.ravel()[solver.cells]
    x, iterations, converged = solver.solve(bb, None, 1e-9, 500)
    x_ref, iterations_ref, converged_ref = solver.solve_reference(bb, None, 1e-9, 500)
    assert converged and converged_ref and iterations == iterations_ref
    np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=1e-9 * np.abs(x_ref).max())


def test_galerkin_operator_is_p_transpose_a_p():
    wx, wy = random_weights(12, 15, seed=7)
    indptr, indices, data, diag, cells, _ = mg._grid_to_csr(wx, wy)
    aggregate, count = mg._pairwise_aggregates(indptr, indices, data, mg.STRONG_COUPLING)
    c_indptr, c_indices, c_data, c_diag = mg._galerkin(indptr, indices, data, diag, aggregate, count)
    n = len(diag)
    A = sp.csr_matrix((data, indices, indptr), shape=(n, n)) + sp.diags(diag)
    P = sp.csr_matrix((np.ones(n), (np.arange(n), aggregate)), shape=(n, count))
    expected = (P.T @ A @ P).toarray()
    got = sp.csr_matrix((c_data, c_indices, c_indptr), shape=(count, count)).toarray() + np.diag(c_diag)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert count < n / 1.5  # pairs, mostly


def test_pattern_of_one_laplacian_builds_another_with_the_same_pairs():
    wx, wy = random_weights(30, 25, seed=21, floor_fraction=0.1)
    first = mg.PairwiseLaplacian(wx, wy)
    wx2, wy2 = reweighted_pairs(wx, wy, seed=22, low=0.01, high=3.0)
    fresh, reused = mg.PairwiseLaplacian(wx2, wy2), mg.PairwiseLaplacian(wx2, wy2, first.pattern)
    assert fresh.sizes == reused.sizes
    for a, b in zip(fresh.levels, reused.levels):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="pattern"):
        mg.PairwiseLaplacian(wx2[:, :-1], wy2[:, :-1], first.pattern)


def test_reweighted_laplacian_solves_the_new_weights_with_the_old_coarse_levels():
    wx, wy = random_weights(40, 57, seed=23, floor_fraction=0.05)
    old = mg.PairwiseLaplacian(wx, wy)
    wx2, wy2 = reweighted_pairs(wx, wy, seed=24, low=0.2, high=5.0)
    new = old.reweighted(wx2, wy2)
    fresh = mg.PairwiseLaplacian(wx2, wy2)
    # The finest level is the new operator, the coarse ones are the old weights'.
    for x, y in zip(new.levels[0], fresh.levels[0]):
        np.testing.assert_array_equal(x, y)
    assert all(a is b for a, b in zip(new.levels[1:], old.levels[1:]))
    b, A = consistent_rhs(wx2, wy2, seed=25)
    x, _, converged = new.solve_grid(b, None, 1e-10, 2000)
    assert converged
    assert np.linalg.norm(b.ravel() - A @ x.ravel()) <= 1e-9 * np.linalg.norm(b)
    with pytest.raises(ValueError, match="pattern"):
        old.reweighted(wx2[:, :-1], wy2[:, :-1])


def test_pairwise_matching_never_joins_across_a_cut_pair():
    wx, wy = random_weights(20, 20, seed=8, hole=False)
    wx[:, 9] = 1e-4  # cut between columns 9 and 10
    indptr, indices, data, diag, cells, _ = mg._grid_to_csr(wx, wy)
    aggregate, _ = mg._pairwise_aggregates(indptr, indices, data, mg.STRONG_COUPLING)
    column = cells % 20
    left = set(aggregate[column <= 9])
    right = set(aggregate[column >= 10])
    assert not left & right


def test_pinned_cholesky_solves_a_singular_laplacian_with_two_components():
    wx, wy = random_weights(6, 9, seed=9, hole=False)
    wx[:, 3] = 0.0  # two components: columns 0-3 and 4-8
    A = dense_laplacian(wx, wy).toarray()
    b = A @ np.random.default_rng(10).normal(size=len(A))
    off = sp.csr_matrix(A - np.diag(np.diag(A)))
    factor, first, order = mg._factorise_coarsest(off.indptr.astype(np.int64), off.indices.astype(np.int64),
                                                   off.data, np.diag(A).copy())
    assert np.isinf(np.diag(factor)).sum() == 2  # one unknown held per component
    assert sorted(order) == list(range(len(A)))
    x = np.zeros(len(A))
    mg._coarsest_solve(factor, first, order, b, x)
    np.testing.assert_allclose(A @ x, b, atol=1e-10)
    # The envelope version is the plain one: the same factor as a full-width one.
    permuted = A[np.ix_(order, order)]
    np.testing.assert_allclose(factor, mg._pinned_cholesky(permuted, np.zeros(len(A), np.int64)),
                               atol=1e-12)


def test_red_black_gauss_seidel_sweep_is_a_gauss_seidel_sweep():
    # Forward then backward: each cell ends at the value its equation asks for,
    # given its neighbours at the time it was visited.
    wx, wy = random_weights(7, 8, seed=11, hole=False)
    diag = mg._grid_diagonal(wx, wy)
    rng = np.random.default_rng(12)
    b = rng.normal(size=wx.size)
    x = rng.normal(size=wx.size)
    expected = x.reshape(wx.shape).copy()
    B = b.reshape(wx.shape)
    h, w = wx.shape
    for colour in (0, 1):
        for r in range(h):
            for c in range(w):
                if (r + c) % 2 != colour:
                    continue
                s = B[r, c]
                if c + 1 < w:
                    s += wx[r, c] * expected[r, c + 1]
                if c > 0:
                    s += wx[r, c - 1] * expected[r, c - 1]
                if r + 1 < h:
                    s += wy[r, c] * expected[r + 1, c]
                if r > 0:
                    s += wy[r - 1, c] * expected[r - 1, c]
                expected[r, c] = s / diag[r, c]
    mg._grid_gauss_seidel(wx, wy, diag, x, b, False)
    np.testing.assert_allclose(x.reshape(wx.shape), expected, rtol=1e-12)


def test_stalled_hierarchy_of_separate_pairs_is_solved():
    # 1800 separate pixel pairs: nothing to coarsen after the first level, and too
    # many unknowns left for a dense solve.
    h, w = 60, 90
    wx = np.zeros((h, w))
    wx[:, ::3] = 1.0
    wx[:, -1] = 0.0
    wy = np.zeros((h, w))
    solver = mg.PairwiseLaplacian(wx, wy)
    assert solver.sizes[-1] > mg.DENSE_AT_MOST
    g = np.random.default_rng(13).normal(size=(h, w)) * (wx > 0)
    b = np.zeros((h, w))
    b -= wx * g
    b[:, 1:] += (wx * g)[:, :-1]
    x, _, converged = solver.solve_grid(b, None, 1e-10, 100)
    assert converged
    np.testing.assert_allclose((x[:, 1::3] - x[:, ::3])[:, :30], g[:, ::3][:, :30], atol=1e-8)


def test_zero_right_hand_side_returns_zero_at_once():
    wx, wy = random_weights(10, 10, seed=14)
    for solver in (mg.GridLaplacian, mg.PairwiseLaplacian):
        x, iterations, converged = solver(wx, wy).solve_grid(np.zeros((10, 10)), None, 1e-8, 10)
        assert iterations == 0 and converged and not np.any(x)


def test_compiled_cycles_solve_the_same_system_in_ever_fewer_iterations():
    wx, wy = random_weights(60, 70, seed=11, floor_fraction=0.05)
    b, _ = consistent_rhs(wx, wy, seed=12)
    solver = mg.PairwiseLaplacian(wx, wy)
    bb = b.ravel()[solver.cells]
    results = {}
    for cycle in (0, 1, 2):  # plain V, scaled V, K-cycle
        solver.compiled_cycle = cycle
        solver._flat = None  # the choice is part of the flattened hierarchy
        results[cycle] = solver.solve(bb, None, 1e-8, 500)
    assert all(converged for _, _, converged in results.values())
    iterations = [results[cycle][1] for cycle in (0, 1, 2)]
    assert iterations[0] > iterations[1] > iterations[2], iterations
    x_plain = results[0][0]
    for cycle in (1, 2):
        x = results[cycle][0]
        np.testing.assert_allclose(x - x.mean(), x_plain - x_plain.mean(), atol=1e-6 * np.abs(x_plain).max())


def _first_appearance(labels):
    """Labels renumbered in the order each first appears (-1 kept): equal for equal partitions."""
    out = np.full(labels.shape, -1, dtype=np.int64)
    seen = {}
    for i, label in enumerate(labels.tolist()):
        if label >= 0:
            out[i] = seen.setdefault(label, len(seen))
    return out


@pytest.mark.parametrize("solver", [mg.GridLaplacian, mg.PairwiseLaplacian])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_components_are_scipys(solver, seed):
    rng = np.random.default_rng(seed)
    wx, wy = random_weights(23, 31, seed)
    for weights in (wx, wy):  # specks, cut lines and lone cells: many components
        weights[rng.random(weights.shape) < 0.35] = 0.0
    laplacian = solver(wx, wy)
    labels, sizes = laplacian.components()
    expected_labels, expected_sizes = mg._pair_components(laplacian.sizes[0], *laplacian._pairs())
    assert sizes.size > 3  # several components; the grid's cells outside the mask are in no pair
    assert (labels < 0).any() == (solver is mg.GridLaplacian)
    assert np.array_equal(labels, _first_appearance(expected_labels))
    assert np.array_equal(_first_appearance(labels), labels)  # numbered by first unknown
    assert np.array_equal(np.sort(sizes), np.sort(expected_sizes)) and sizes.sum() == (labels >= 0).sum()
