"""Tests of photostereo.integrate: signs, exactness, references, accuracy, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from photostereo.conventions import gradients_to_normals, pixel_to_camera_xy
from photostereo.errors import PhotostereoError
from photostereo.integrate import (
    IntegrationResult,
    integrate,
    integrate_gradients_lsq,
    integrate_lsq,
)

# ----------------------------------------------------------------------------- helpers


def grid_xy(h, w):
    """Camera-frame x, y (H, W) float64 of every pixel (y up)."""
    rows, cols = np.mgrid[0:h, 0:w]
    return pixel_to_camera_xy(rows, cols, h)


def component_offsets_removed(a, b, mask):
    """a - b after removing the mean difference on each 4-connected component of the mask."""
    from scipy.ndimage import label

    labels, count = label(mask)
    diff = np.where(mask, a.astype(np.float64) - b, 0.0)
    for k in range(1, count + 1):
        part = labels == k
        diff[part] -= diff[part].mean()
    return diff[mask]


def rmse_best_offset(height, truth, mask):
    return float(np.sqrt(np.mean(component_offsets_removed(height, truth, mask) ** 2)))


def reference_lsq(p, q, mask):
    """Slow, obviously correct masked least squares: a dense lstsq over explicit pairs."""
    h, w = mask.shape
    index = -np.ones((h, w), int)
    index[mask] = np.arange(mask.sum())
    rows, rhs = [], []
    for r in range(h):
        for c in range(w):
            if not mask[r, c]:
                continue
            if c + 1 < w and mask[r, c + 1]:
                row = np.zeros(mask.sum())
                row[index[r, c + 1]], row[index[r, c]] = 1.0, -1.0
                rows.append(row)
                rhs.append(0.5 * (p[r, c] + p[r, c + 1]))
            if r + 1 < h and mask[r + 1, c]:
                row = np.zeros(mask.sum())
                row[index[r + 1, c]], row[index[r, c]] = 1.0, -1.0
                rows.append(row)
                rhs.append(-0.5 * (q[r, c] + q[r + 1, c]))
    z = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    out = np.full((h, w), np.nan)
    out[mask] = z
    return out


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


def irregular_mask(h, w, seed=0):
    """A disc with a hole plus a separate blob: two components, a non-convex boundary."""
    y, x = np.mgrid[0:h, 0:w]
    disc = (x - 0.4 * w) ** 2 + (y - 0.5 * h) ** 2 < (0.35 * min(h, w)) ** 2
    hole = (x - 0.4 * w) ** 2 + (y - 0.5 * h) ** 2 < (0.08 * min(h, w)) ** 2
    blob = (x - 0.88 * w) ** 2 + (y - 0.2 * h) ** 2 < (0.08 * min(h, w)) ** 2
    return (disc & ~hole) | blob


# ------------------------------------------------------------------------------ signs


@pytest.mark.parametrize("method", ["lsq"])
class TestSigns:
    def test_plane_with_positive_p_rises_to_the_right(self, method):
        n = np.broadcast_to(gradients_to_normals(np.array(0.3), np.array(0.0)), (20, 30, 3))
        height, _ = integrate(n, np.ones((20, 30), bool), method=method)
        assert np.all(np.diff(height, axis=1) > 0.29)
        np.testing.assert_allclose(np.diff(height, axis=1), 0.3, atol=1e-4)

    def test_plane_with_positive_q_rises_toward_row_zero(self, method):
        n = np.broadcast_to(gradients_to_normals(np.array(0.0), np.array(0.2)), (20, 30, 3))
        height, _ = integrate(n, np.ones((20, 30), bool), method=method)
        np.testing.assert_allclose(np.diff(height, axis=0), -0.2, atol=1e-4)

    def test_sphere_cap_is_highest_in_the_middle(self, method):
        h = w = 41
        x, y = grid_xy(h, w)
        r2 = (x - 20) ** 2 + (y - 20) ** 2
        mask = r2 < 15**2
        z = np.sqrt(np.maximum(30.0**2 - r2, 0))
        n = gradients_to_normals(-(x - 20) / z, -(y - 20) / z)
        height, _ = integrate(n, mask, method=method)
        assert height[20, 20] == pytest.approx(np.nanmax(height), abs=1e-3)
        assert height[20, 20] - height[20, 6] > 3.0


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
