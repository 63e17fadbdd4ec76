"""Tests of photostereo.integrate.lsq: masked least squares, exactness, references, bad input."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from photostereo.conventions import gradients_to_normals
from photostereo.errors import PhotostereoError
from photostereo.integrate import IntegrationResult, integrate, integrate_gradients_lsq, integrate_lsq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from integrate_helpers import component_offsets_removed, grid_xy, irregular_mask, reference_lsq  # noqa: E402


def trapezoid_gradients(z, mask):
    """A gradient field whose trapezoid-rule pair equations are exactly satisfied by z.

    Along every run of mask pixels, p[start] is 0 and p[c+1] = 2 (z[c+1] - z[c]) - p[c]
    (likewise q along columns, with the sign of y up).
    """
    h, w = z.shape
    p = np.zeros((h, w))
    q = np.zeros((h, w))
    for r in range(h):
        for c in range(1, w):
            if mask[r, c] and mask[r, c - 1]:
                p[r, c] = 2.0 * (z[r, c] - z[r, c - 1]) - p[r, c - 1]
    for c in range(w):
        for r in range(1, h):
            if mask[r, c] and mask[r - 1, c]:
                q[r, c] = -2.0 * (z[r, c] - z[r - 1, c]) - q[r - 1, c]
    return p, q


# ----------------------------------------------------------------- masked least squares


class TestLsq:
    def test_exact_on_the_discrete_gradient_of_a_random_surface(self):
        rng = np.random.default_rng(1)
        mask = irregular_mask(40, 52)
        z = rng.normal(size=mask.shape).cumsum(axis=0).cumsum(axis=1)
        p, q = trapezoid_gradients(z, mask)
        height, result = integrate_gradients_lsq(p, q, mask)
        error = component_offsets_removed(height, z, mask)
        assert np.max(np.abs(error)) <= 1e-6 * np.ptp(z[mask])
        assert result.residual < 1e-6
        assert result.converged

    def test_exact_on_a_quadratic_through_normals(self):
        # The trapezoid rule is exact for the analytic gradient of any quadratic.
        mask = irregular_mask(48, 60)
        x, y = grid_xy(*mask.shape)
        z = 0.01 * (x - 20) ** 2 - 0.004 * (x - 20) * (y - 25) + 0.006 * (y - 25) ** 2 + 0.2 * x
        p = 0.02 * (x - 20) - 0.004 * (y - 25) + 0.2
        q = -0.004 * (x - 20) + 0.012 * (y - 25)
        height, _ = integrate_lsq(gradients_to_normals(p, q), mask)
        error = component_offsets_removed(height, z, mask)
        assert np.max(np.abs(error)) <= 1e-6 * np.ptp(z[mask])

    def test_agrees_with_the_dense_reference_on_a_non_integrable_field(self):
        rng = np.random.default_rng(2)
        mask = irregular_mask(14, 17)
        p, q = rng.normal(size=(2, 14, 17))
        height, result = integrate_gradients_lsq(p, q, mask)
        expected = reference_lsq(p, q, mask)
        np.testing.assert_allclose(component_offsets_removed(height, expected, mask), 0, atol=1e-5)
        assert result.residual > 0.1  # random fields are far from integrable

    def test_solution_is_stationary(self):
        # Finite-difference check: nudging any pixel raises the least-squares energy.
        rng = np.random.default_rng(3)
        mask = irregular_mask(12, 12)
        p, q = rng.normal(size=(2, 12, 12))

        def energy(z):
            e = 0.0
            hz = (z[:, 1:] - z[:, :-1] - 0.5 * (p[:, 1:] + p[:, :-1]))[mask[:, 1:] & mask[:, :-1]]
            vz = (z[1:] - z[:-1] + 0.5 * (q[1:] + q[:-1]))[mask[1:] & mask[:-1]]
            return e + np.sum(hz**2) + np.sum(vz**2)

        height, _ = integrate_gradients_lsq(p, q, mask, rtol=1e-12)
        z = np.nan_to_num(height.astype(np.float64))
        base = energy(z)
        for r, c in zip(*np.nonzero(mask)):
            for step in (1e-3, -1e-3):
                moved = z.copy()
                moved[r, c] += step
                assert energy(moved) >= base - 1e-9

    def test_each_component_has_zero_mean_and_nan_outside(self):
        mask = irregular_mask(30, 40)
        x, y = grid_xy(30, 40)
        height, _ = integrate_gradients_lsq(0.1 * x, 0.05 * y, mask)
        from scipy.ndimage import label

        labels, count = label(mask)
        assert count == 2
        for k in (1, 2):
            assert abs(height[labels == k].mean()) < 1e-4
        assert np.all(np.isnan(height[~mask]))
        assert height.dtype == np.float32 and height.shape == mask.shape

    def test_warm_start_from_the_solution_takes_fewer_iterations(self):
        rng = np.random.default_rng(4)
        mask = irregular_mask(60, 60)
        p, q = rng.normal(size=(2, 60, 60))
        cold, cold_result = integrate_gradients_lsq(p, q, mask)
        warm, warm_result = integrate_gradients_lsq(p, q, mask, x0=cold + 5.0)
        assert warm_result.iterations < cold_result.iterations
        np.testing.assert_allclose(warm, cold, atol=1e-4)

    @pytest.mark.parametrize("shape", [(1, 1), (1, 7), (6, 1), (2, 2)])
    def test_tiny_and_degenerate_masks(self, shape):
        mask = np.ones(shape, bool)
        p = np.full(shape, 0.5)
        q = np.zeros(shape)
        height, result = integrate_gradients_lsq(p, q, mask)
        assert height.shape == shape
        if shape[1] > 1:
            np.testing.assert_allclose(np.diff(height, axis=1), 0.5, atol=1e-6)
        else:
            np.testing.assert_allclose(height, 0.0, atol=1e-6)
        assert isinstance(result, IntegrationResult) and result.method == "lsq"

    def test_isolated_pixels_get_zero(self):
        mask = np.zeros((5, 5), bool)
        mask[0, 0] = mask[2, 2] = mask[4, 4] = True
        height, _ = integrate_gradients_lsq(np.ones((5, 5)), np.ones((5, 5)), mask)
        np.testing.assert_array_equal(height[mask], 0.0)


# -------------------------------------------------------------------------- bad input


class TestBadInput:
    def test_wrong_normal_shape(self):
        with pytest.raises(PhotostereoError, match="normals"):
            integrate_lsq(np.zeros((4, 4, 2)), np.ones((4, 4), bool))

    def test_mask_shape_mismatch(self):
        with pytest.raises(PhotostereoError, match="mask"):
            integrate_lsq(np.dstack([np.zeros((4, 4, 2)), np.ones((4, 4))]), np.ones((4, 5), bool))

    def test_mask_not_bool(self):
        with pytest.raises(PhotostereoError, match="mask"):
            integrate_lsq(np.dstack([np.zeros((4, 4, 2)), np.ones((4, 4))]), np.ones((4, 4)))

    def test_empty_mask(self):
        with pytest.raises(PhotostereoError, match="mask"):
            integrate_lsq(np.dstack([np.zeros((4, 4, 2)), np.ones((4, 4))]), np.zeros((4, 4), bool))

    def test_nan_normals_inside_mask(self):
        n = np.dstack([np.zeros((4, 4, 2)), np.ones((4, 4))])
        n[1, 1] = np.nan
        with pytest.raises(PhotostereoError, match="normals: 1 pixels"):
            integrate_lsq(n, np.ones((4, 4), bool))

    def test_nan_normals_outside_mask_are_fine(self):
        n = np.dstack([np.zeros((4, 4, 2)), np.ones((4, 4))])
        n[0, 0] = np.nan
        mask = np.ones((4, 4), bool)
        mask[0, 0] = False
        height, _ = integrate_lsq(n, mask)
        assert np.isnan(height[0, 0]) and np.all(np.isfinite(height[mask]))

    def test_unknown_method(self):
        with pytest.raises(PhotostereoError, match="method"):
            integrate(np.dstack([np.zeros((4, 4, 2)), np.ones((4, 4))]), np.ones((4, 4), bool),
                      method="poisson")

    def test_bad_tolerance(self):
        with pytest.raises(PhotostereoError, match="rtol"):
            integrate_gradients_lsq(np.zeros((3, 3)), np.zeros((3, 3)), np.ones((3, 3), bool),
                                    rtol=0.0)


def test_weighted_solve_with_weakly_weighted_specks_meets_its_tolerance():
    """A noisy sphere and four specks of a few pixels, some weights at 1e-4 (UW rock's
    confidence weights look like this): the cycle's output carried a large constant on a
    speck, CG lost its curvature to rounding and stopped after 21 iterations, reporting
    converged False. The components are independent, so the sphere's heights must be those
    of the sphere alone."""
    from photostereo import synthetic

    rng = np.random.default_rng(0)
    surface = synthetic.sphere((120, 120))
    normals, mask = surface.normals.copy(), surface.mask.copy()
    sphere = mask.copy()
    for r, c, size in ((2, 2, 2), (2, 110, 1), (110, 3, 3), (115, 115, 2)):
        mask[r:r + size, c:c + size + 1] = True
        normals[r:r + size, c:c + size + 1] = (0.0, 0.0, 1.0)
    normals = normals + rng.normal(0.0, 0.05, normals.shape)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    weights = np.zeros(mask.shape)
    weights[mask] = np.where(rng.random(int(mask.sum())) < 0.01, 1e-4, 1.0)
    weights[2:4, 2:5] = 1e-4
    height, result = integrate_lsq(normals, mask, weights=weights)
    alone, alone_result = integrate_lsq(normals, sphere, weights=np.where(sphere, weights, 0.0))
    assert result.converged and alone_result.converged
    difference = component_offsets_removed(height, alone, sphere)
    assert np.max(np.abs(difference)) <= 1e-6 * np.ptp(alone[sphere])
