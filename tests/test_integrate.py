"""Tests of photostereo.integrate: signs, exactness, references, accuracy, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from photostereo.conventions import gradients_to_normals, pixel_to_camera_xy
from photostereo.errors import PhotostereoError
from photostereo.integrate import (
    BILATERAL_TOL,
    METHODS,
    IntegrationResult,
    backproject,
    check_camera_matrix,
    frankot_chellappa,
    integrate,
    integrate_bilateral,
    integrate_dct,
    integrate_fc,
    integrate_gradients_lsq,
    integrate_lsq,
    integrate_perspective,
    log_depth_gradients,
    poisson_dct,
)
from photostereo.synthetic import stepped_planes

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


@pytest.mark.parametrize("method", METHODS)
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


# --------------------------------------------------------------- analytic accuracy

SURFACE_SHAPE = (64, 80)


def _centred_grid():
    h, w = SURFACE_SHAPE
    x, y = grid_xy(h, w)
    return x, y, x - (w - 1) / 2, y - (h - 1) / 2


def sphere_cap(rectangle):
    """Cap of a sphere (R 30 px) over a disc of radius 21 px; on a rectangle, set in a plane."""
    _, _, X, Y = _centred_grid()
    radius, rim = 30.0, 21.0
    r2 = X**2 + Y**2
    inside = r2 < rim**2
    dome = np.sqrt(np.maximum(radius**2 - r2, 1e-9))
    z = np.where(inside, dome - np.sqrt(radius**2 - rim**2), 0.0)
    p = np.where(inside, -X / dome, 0.0)
    q = np.where(inside, -Y / dome, 0.0)
    return z, p, q, np.ones(SURFACE_SHAPE, bool) if rectangle else inside


def gaussian_bumps(rectangle):
    """Three Gaussian bumps and dips; on an ellipse, or the whole (nearly periodic) box."""
    _, _, X, Y = _centred_grid()
    z, p, q = (np.zeros(SURFACE_SHAPE) for _ in range(3))
    for bx, by, s, amplitude in [(-12, 5, 7, 8.0), (15, -8, 9, -6.0), (5, 14, 5, 4.0)]:
        g = amplitude * np.exp(-((X - bx) ** 2 + (Y - by) ** 2) / (2 * s * s))
        z, p, q = z + g, p - g * (X - bx) / s**2, q - g * (Y - by) / s**2
    mask = np.ones(SURFACE_SHAPE, bool) if rectangle else (X / 38) ** 2 + (Y / 30) ** 2 < 1
    return z, p, q, mask


def tilted_plane(rectangle):
    x, y, X, Y = _centred_grid()
    mask = np.ones(SURFACE_SHAPE, bool) if rectangle else X**2 + Y**2 < 28**2
    return 0.4 * x - 0.25 * y, np.full(SURFACE_SHAPE, 0.4), np.full(SURFACE_SHAPE, -0.25), mask


def vase(rectangle):
    """A surface of revolution about the y axis, radius 18 + 5 sin(y / 9) px.

    The mask stops at 90% of the radius (the slope there is about 2); on a rectangle
    it is a box inside the narrowest part.
    """
    _, _, X, Y = _centred_grid()
    radius = 18 + 5 * np.sin(Y / 9.0)
    slope = 5 / 9.0 * np.cos(Y / 9.0)
    inside = np.abs(X) < 0.9 * radius
    body = np.sqrt(np.maximum(radius**2 - X**2, 1e-9))
    z = np.where(inside, body, 0.0)
    p = np.where(inside, -X / body, 0.0)
    q = np.where(inside, radius * slope / body, 0.0)
    mask = (np.abs(X) < 11) & (np.abs(Y) < 28) if rectangle else inside
    return z, p, q, mask


SURFACES = {"sphere cap": sphere_cap, "gaussian bumps": gaussian_bumps,
            "tilted plane": tilted_plane, "vase": vase}


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("surface", SURFACES)
def test_analytic_surface_within_half_a_percent_of_its_range(surface, method):
    # FC and DCT work on rectangles; lsq and bilateral on the surface's own mask.
    z, p, q, mask = SURFACES[surface](rectangle=method in ("dct", "fc"))
    height, result = integrate(gradients_to_normals(p, q), mask, method=method)
    assert result.method == method
    assert rmse_best_offset(height, z, mask) <= 0.005 * np.ptp(z[mask])


# ------------------------------------------------------------------ DCT and FC


class TestRectangles:
    def test_dct_equals_masked_least_squares_on_a_full_rectangle(self):
        rng = np.random.default_rng(5)
        p, q = rng.normal(size=(2, 30, 41))
        expected, _ = integrate_gradients_lsq(p, q, np.ones((30, 41), bool), rtol=1e-12)
        np.testing.assert_allclose(poisson_dct(p, q), expected, atol=1e-5)

    def test_dct_agrees_with_the_dense_reference(self):
        rng = np.random.default_rng(6)
        p, q = rng.normal(size=(2, 9, 13))
        expected = reference_lsq(p, q, np.ones((9, 13), bool))
        np.testing.assert_allclose(poisson_dct(p, q), expected - expected.mean(), atol=1e-9)

    def test_fc_is_exact_on_a_periodic_surface_plus_a_plane(self):
        h, w = 32, 48
        x, y = grid_xy(h, w)
        ax, ay = 2 * np.pi * 3 / w, 2 * np.pi * 2 / h
        z = np.sin(ax * x) * np.cos(ay * y) + 0.1 * x - 0.2 * y
        p = ax * np.cos(ax * x) * np.cos(ay * y) + 0.1
        q = -ay * np.sin(ax * x) * np.sin(ay * y) - 0.2
        np.testing.assert_allclose(frankot_chellappa(p, q), z - z.mean(), atol=1e-10)

    @pytest.mark.parametrize("shape", [(8, 10), (7, 9)])
    def test_fc_agrees_with_explicit_fourier_sums(self, shape):
        # Reference: the same least-squares projection written with explicit DFT matrices.
        rng = np.random.default_rng(7)
        p, q = rng.normal(size=(2, *shape))
        h, w = shape
        fh = np.exp(-2j * np.pi * np.outer(np.arange(h), np.arange(h)) / h)
        fw = np.exp(-2j * np.pi * np.outer(np.arange(w), np.arange(w)) / w)
        P, R = fh @ p @ fw.T, fh @ (-q) @ fw.T
        z_spectrum = np.zeros((h, w), complex)
        for kr in range(h):
            for kc in range(w):
                if (kr, kc) == (0, 0) or 2 * kr == h or 2 * kc == w:
                    continue  # the mean and the Nyquist modes carry no slope
                wr = 2 * np.pi * (kr if kr < h / 2 else kr - h) / h
                wc = 2 * np.pi * (kc if kc < w / 2 else kc - w) / w
                z_spectrum[kr, kc] = -1j * (wc * P[kr, kc] + wr * R[kr, kc]) / (wc**2 + wr**2)
        periodic = (np.conj(fh) @ z_spectrum @ np.conj(fw).T).real / (h * w)
        rows, cols = np.mgrid[0:h, 0:w]
        plane = p.mean() * cols - q.mean() * rows
        np.testing.assert_allclose(frankot_chellappa(p, q), periodic + plane - plane.mean(), atol=1e-10)

    @pytest.mark.parametrize("function", [integrate_dct, integrate_fc])
    def test_masked_input_uses_the_bounding_box(self, function):
        mask = np.zeros((20, 30), bool)
        mask[4:15, 6:25] = True
        n = np.broadcast_to(gradients_to_normals(np.array(0.3), np.array(0.1)), (20, 30, 3)).copy()
        n[~mask] = np.nan  # outside the mask nothing is read
        height, result = function(n, mask)
        assert np.all(np.isnan(height[~mask]))
        np.testing.assert_allclose(np.diff(height[4:15, 6:25], axis=1), 0.3, atol=1e-6)
        assert result.residual < 1e-6 and result.iterations == 0


# ------------------------------------------------------------------------ bilateral


def step_scene():
    """Three planes side by side, each edge a jump whose size varies along it.

    Returns the height, the normals, the mask and the (H, W) int segment of each pixel.
    """
    planes = [(0.3, 0.1, 0.0), (-0.3, 1.1, 30.0), (0.2, -0.4, -10.0)]
    surface, segment = stepped_planes((48, 72), planes, [24, 48])
    return surface.height, surface.normals, surface.mask, segment, planes


def per_segment_rmse(height, z, segment):
    out = []
    for k in np.unique(segment):
        d = (height - z)[segment == k]
        out.append(float(np.sqrt(np.mean((d - d.mean()) ** 2))))
    return np.array(out)


def reference_bilateral(p, q, mask, k, steps, scale=None, from_differences=False):
    """Slow, obviously correct IRLS of the one-sided equations: dense weighted lstsq.

    ``scale``: (H, W) extra weight of each pixel's four equations (default 1);
    ``from_differences``: the sigmoid compares the one-sided height differences
    times ``sqrt(scale)`` instead of the misfits.
    """
    h, w = mask.shape
    index = -np.ones((h, w), int)
    index[mask] = np.arange(mask.sum())
    n = int(mask.sum())
    # (pixel, neighbour, target, side) for the right, left, up and down equations.
    sides = {"x+": (0, 1), "x-": (0, -1), "y+": (-1, 0), "y-": (1, 0)}
    equations = []
    for r, c in zip(*np.nonzero(mask)):
        for side, (dr, dc) in sides.items():
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and mask[rr, cc]:
                # "+" sides: z[nb] - z[i] = g; "-" sides: z[i] - z[nb] = g.
                sign = 1.0 if side.endswith("+") else -1.0
                target = p[r, c] if side.startswith("x") else q[r, c]
                equations.append((index[r, c], index[rr, cc], sign, target, side))

    def residuals(z):
        res = {s: np.zeros(n) for s in sides}
        for i, j, sign, target, side in equations:
            if from_differences:
                res[side][i] = np.sqrt(pixel_scale[i]) * sign * (z[j] - z[i])
            else:
                res[side][i] = sign * (z[j] - z[i]) - target
        return res

    pixel_scale = np.ones(n) if scale is None else scale[mask]
    w_plus = {"x": np.full(n, 0.5), "y": np.full(n, 0.5)}
    z = np.zeros(n)
    for _ in range(steps + 1):
        rows, rhs = [], []
        for i, j, sign, target, side in equations:
            weight = w_plus[side[0]][i] if side.endswith("+") else 1 - w_plus[side[0]][i]
            weight *= pixel_scale[i]
            row = np.zeros(n)
            row[j], row[i] = sign, -sign
            rows.append(np.sqrt(weight) * row)
            rhs.append(np.sqrt(weight) * target)
        z = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
        res = residuals(z)
        w_plus = {"x": 1 / (1 + np.exp(-k * (res["x-"] ** 2 - res["x+"] ** 2))),
                  "y": 1 / (1 + np.exp(-k * (res["y-"] ** 2 - res["y+"] ** 2)))}
    out = np.full((h, w), np.nan)
    out[mask] = z - z.mean()
    return out, w_plus


class TestBilateral:
    def test_agrees_with_the_dense_reference(self):
        rng = np.random.default_rng(8)
        mask = irregular_mask(11, 13)
        mask[:, -3:] = False  # one component keeps the comparison offset-free
        x, y = grid_xy(11, 13)
        p = 0.3 * np.sin(x / 3) + 0.05 * rng.normal(size=x.shape)
        q = 0.2 * np.cos(y / 4) + 0.05 * rng.normal(size=x.shape)
        expected, w_plus = reference_bilateral(p, q, mask, k=2.0, steps=3)
        height, result = integrate_bilateral(gradients_to_normals(p, q), mask, k=2.0, max_iter=3,
                                             tol=1e-30, cg_rtol=1e-12, cg_maxiter=None, grazing_nz=0.0)
        assert result.iterations == 3
        np.testing.assert_allclose(height[mask], expected[mask], atol=1e-5)
        np.testing.assert_allclose(result.weights["x+"][mask], w_plus["x"], atol=1e-5)
        np.testing.assert_allclose(result.weights["y+"][mask], w_plus["y"], atol=1e-5)

    def test_grazing_pixels_weigh_as_the_dense_reference_says(self):
        # Steep slopes, so that many pixels have n_z below grazing_nz = 0.6.
        rng = np.random.default_rng(9)
        mask = irregular_mask(11, 13, seed=2)
        mask[:, -3:] = False
        x, y = grid_xy(11, 13)
        p = 2.5 * np.sin(x / 3) + 0.05 * rng.normal(size=x.shape)
        q = 1.5 * np.cos(y / 4) + 0.05 * rng.normal(size=x.shape)
        normals = gradients_to_normals(p, q)
        nz = normals[..., 2]
        assert 0.2 < np.mean(nz[mask] < 0.6) < 0.9
        scale = np.minimum(nz / 0.6, 1.0) ** 2
        expected, w_plus = reference_bilateral(p, q, mask, k=2.0, steps=3, scale=scale)
        unscaled, _ = reference_bilateral(p, q, mask, k=2.0, steps=3)
        height, result = integrate_bilateral(normals, mask, k=2.0, max_iter=3, tol=1e-30,
                                             cg_rtol=1e-12, cg_maxiter=None, grazing_nz=0.6)
        np.testing.assert_allclose(height[mask], expected[mask], atol=1e-5)
        np.testing.assert_allclose(result.weights["x+"][mask], w_plus["x"], atol=1e-5)
        # The weighting matters here: the unscaled solution is measurably different.
        assert np.max(np.abs(unscaled[mask] - expected[mask])) > 1e-2

    def test_steps_beat_least_squares_three_times_on_every_segment(self):
        z, n, mask, segment, _ = step_scene()
        lsq_height, _ = integrate_lsq(n, mask)
        height, result = integrate_bilateral(n, mask)
        lsq_error = per_segment_rmse(lsq_height, z, segment)
        error = per_segment_rmse(height, z, segment)
        assert np.all(error <= lsq_error / 3), (error, lsq_error)
        assert result.converged

    def test_the_varying_part_of_each_jump_is_reproduced(self):
        z, n, mask, segment, planes = step_scene()
        height, _ = integrate_bilateral(n, mask)
        x, y = grid_xy(*mask.shape)
        for edge, (left, right) in zip((24, 48), zip(planes, planes[1:])):
            jump = height[:, edge] - height[:, edge - 1]
            slope = np.polyfit(y[:, edge], jump, 1)[0]
            true_slope = right[1] - left[1]
            assert slope == pytest.approx(true_slope, rel=0.05)

    def test_weight_maps_mark_the_edges(self):
        z, n, mask, segment, _ = step_scene()
        _, result = integrate_bilateral(n, mask)
        w = result.weights
        assert set(w) == {"x+", "x-", "y+", "y-"}
        np.testing.assert_allclose(w["x+"] + w["x-"], 1.0, atol=1e-6)
        # Left of each edge the right-hand equation is dropped, right of it the left one.
        for edge in (24, 48):
            assert np.median(w["x+"][:, edge - 1]) < 0.05
            assert np.median(w["x-"][:, edge]) < 0.05
        assert np.median(w["x+"][:, 10]) == pytest.approx(0.5, abs=0.05)

    def test_a_small_first_step_does_not_stop_the_reweighting(self):
        # From equal weights the first step moves the height by 0.26% of its range
        # here, the following ones by up to 2.4%: stopping on the first change
        # below tol would return the least-squares height.
        z, n, mask, segment, _ = step_scene()
        height, result = integrate_bilateral(n, mask, tol=5e-3)
        changes = result.extras["height_changes"]
        assert changes[0] < 5e-3 and result.iterations > 2 and result.converged
        assert changes[-1] <= 5e-3 and changes[-1] <= changes[-2]
        lsq, _ = integrate_lsq(n, mask)
        assert np.all(per_segment_rmse(height, z, segment) < per_segment_rmse(lsq, z, segment) / 3)

    def test_warm_start_from_its_own_result_stops_soon(self):
        z, n, mask, segment, _ = step_scene()
        height, first = integrate_bilateral(n, mask)
        again, second = integrate_bilateral(n, mask, x0=height)
        # Not at once: from the float32 result the tail of the reweighting still
        # moves the jumps' unobservable constants by about tol per step.
        assert second.iterations < first.iterations / 2
        # Beyond the unobservable constant parts of the jumps, the shapes may move by
        # less than the stopping rule's RMS step (tol of the range), and not away
        # from the truth.
        tol_step = BILATERAL_TOL * np.ptp(height[mask])
        assert np.all(per_segment_rmse(again, height, segment) < tol_step)
        assert np.all(per_segment_rmse(again, z, segment) <= per_segment_rmse(height, z, segment) + 1e-3)

    @pytest.mark.parametrize("option", [{"k": 0.0}, {"tol": -1.0}, {"max_iter": 0},
                                        {"cg_maxiter": 0}, {"cg_rtol": np.nan},
                                        {"final_rtol": 0.0}, {"grazing_nz": 1.5},
                                        {"grazing_nz": -0.1}])
    def test_bad_options(self, option):
        n = np.dstack([np.zeros((4, 4, 2)), np.ones((4, 4))])
        with pytest.raises(PhotostereoError, match=next(iter(option))):
            integrate_bilateral(n, np.ones((4, 4), bool), **option)


# ---------------------------------------------------------------------- perspective


def sphere_in_front_of_a_camera(h=96, w=128, f=160.0, distance=10.0, radius=2.0):
    """Depth, normals and points of a sphere on the optical axis, seen by a pinhole camera."""
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([cols, rows, np.ones((h, w))], axis=-1) @ np.linalg.inv(K).T
    centre = np.array([0.0, 0.0, distance])
    a, b = np.sum(rays**2, axis=-1), -2 * rays @ centre
    disc = b * b - 4 * a * (centre @ centre - radius**2)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    points_cv = rays * t[..., None]
    normals = (points_cv - centre) / radius * np.array([1.0, -1.0, -1.0])
    mask = (disc > 0) & (normals[..., 2] > 0.5)
    return K, points_cv[..., 2], normals, mask, points_cv * np.array([1.0, -1.0, -1.0])


class TestPerspective:
    def test_sphere_depth(self):
        K, depth_true, normals, mask, _ = sphere_in_front_of_a_camera()
        depth, result = integrate_perspective(normals, mask, K, mean_depth=depth_true[mask].mean())
        assert result.method == "perspective"
        error = (depth - depth_true)[mask]
        assert np.sqrt(np.mean(error**2)) <= 0.005 * np.ptp(depth_true[mask])
        assert np.all(np.isnan(depth[~mask]))

    def test_log_depth_gradients_match_finite_differences(self):
        K, depth_true, normals, mask, _ = sphere_in_front_of_a_camera()
        g_col, g_row = log_depth_gradients(normals, K)
        log_depth = np.log(np.where(mask, depth_true, np.nan))
        fd_col = (log_depth[:, 2:] - log_depth[:, :-2]) / 2
        fd_row = (log_depth[2:] - log_depth[:-2]) / 2
        # Central differences are second order: compare where the curvature is mild.
        inner = (mask & (normals[..., 2] > 0.8))[1:-1, 1:-1]
        assert np.abs(g_col).max() > 0.01
        np.testing.assert_allclose(fd_col[1:-1][inner], g_col[1:-1, 1:-1][inner], atol=5e-5)
        np.testing.assert_allclose(fd_row[:, 1:-1][inner], g_row[1:-1, 1:-1][inner], atol=5e-5)

    def test_fronto_parallel_normals_give_constant_depth_fx_by_default(self):
        K = np.array([[300.0, 0, 20], [0, 300.0, 15], [0, 0, 1]])
        n = np.dstack([np.zeros((30, 40, 2)), np.ones((30, 40))])
        depth, _ = integrate_perspective(n, np.ones((30, 40), bool), K)
        np.testing.assert_allclose(depth, 300.0, rtol=1e-5)

    def test_backprojection_of_the_sphere(self):
        K, depth_true, _, mask, points_true = sphere_in_front_of_a_camera()
        points = backproject(depth_true, K)
        np.testing.assert_allclose(points[mask], points_true[mask], rtol=1e-5, atol=1e-5)
        # Camera frame: right of the centre x > 0, above it (smaller row) y > 0, z = -depth.
        centre_row, centre_col = 48, 64
        assert points[centre_row, centre_col + 5, 0] > 0
        assert points[centre_row - 5, centre_col, 1] > 0
        np.testing.assert_allclose(points[..., 2][mask], -depth_true[mask], rtol=1e-6)

    @pytest.mark.parametrize(
        "K, message",
        [
            (np.eye(2), "K"),
            (np.array([[100.0, 0, 10], [0, 100, 10], [0, 0, 2]]), "K: expected"),
            (np.array([[-100.0, 0, 10], [0, 100, 10], [0, 0, 1]]), "K: focal"),
            (np.array([[100.0, 0, 306], [0, 100, 256], [0, 0, 1]]), "principal point"),
        ],
    )
    def test_bad_camera_matrix(self, K, message):
        with pytest.raises(PhotostereoError, match=message):
            check_camera_matrix(K, (20, 30))


# ------------------------------------------------------------------------------ CLI


def cap_normals_files(folder):
    """normals.npy (NaN outside) and mask.png of a sphere cap; returns their paths and the height."""
    import cv2

    z, p, q, mask = sphere_cap(rectangle=False)
    normals = gradients_to_normals(p, q).astype(np.float32)
    normals[~mask] = np.nan
    np.save(folder / "normals.npy", normals)
    cv2.imwrite(str(folder / "mask.png"), (mask * 255).astype(np.uint8))
    return folder / "normals.npy", folder / "mask.png", z, mask


class TestCli:
    def run(self, *argv):
        from photostereo.cli.main import main

        return main([str(a) for a in argv])

    @pytest.mark.parametrize("method", METHODS)
    def test_writes_height_mesh_and_report(self, tmp_path, method):
        import json

        from photostereo.mesh import load_mesh

        normals, mask_path, z, mask = cap_normals_files(tmp_path)
        out = tmp_path / "out"
        assert self.run("integrate", normals, "--mask", mask_path, "--method", method, "-o", out, "--quiet") == 0
        height = np.load(out / "height.npy")
        assert height.dtype == np.float32 and np.all(np.isnan(height[~mask]))
        assert rmse_best_offset(height, z, mask) <= 0.005 * np.ptp(z[mask])
        mesh = load_mesh(out / "mesh.ply")
        assert len(mesh.vertices) == mask.sum()
        report = json.loads((out / "report.json").read_text())
        assert report["method"] == method and report["pixels"] == int(mask.sum())
        assert (out / "weights.npy").exists() == (method == "bilateral")

    def test_mask_defaults_to_the_finite_normals(self, tmp_path):
        normals, _, z, mask = cap_normals_files(tmp_path)
        assert self.run("integrate", normals, "-o", tmp_path / "out", "--quiet") == 0
        height = np.load(tmp_path / "out" / "height.npy")
        np.testing.assert_array_equal(np.isfinite(height), mask)

    def test_perspective_camera(self, tmp_path):
        K, depth_true, normals, mask, _ = sphere_in_front_of_a_camera()
        normals = np.where(mask[..., None], normals, np.nan)
        np.save(tmp_path / "normals.npy", normals)
        np.save(tmp_path / "mask.npy", mask)
        np.savetxt(tmp_path / "K.txt", K)
        out = tmp_path / "out"
        assert self.run("integrate", tmp_path / "normals.npy", "--mask", tmp_path / "mask.npy",
                        "--K", tmp_path / "K.txt", "--mean-depth", depth_true[mask].mean(),
                        "-o", out, "--quiet") == 0
        depth = np.load(out / "depth.npy")
        assert np.sqrt(np.nanmean((depth - depth_true)[mask] ** 2)) <= 0.005 * np.ptp(depth_true[mask])
        np.testing.assert_allclose(np.load(out / "height.npy")[mask], -depth[mask], rtol=1e-6)

    @pytest.mark.parametrize("case", ["missing normals", "bad K", "K with fc", "mask size", "not empty"])
    def test_bad_input_exits_2_naming_the_problem(self, tmp_path, capsys, case):
        normals, mask_path, _, _ = cap_normals_files(tmp_path)
        np.savetxt(tmp_path / "K.txt", [[100.0, 0, 500], [0, 100, 30], [0, 0, 1]])
        np.save(tmp_path / "small.npy", np.ones((3, 3), bool))
        (tmp_path / "full").mkdir()
        (tmp_path / "full" / "x").write_text("x")
        argv, expected = {
            "missing normals": ((tmp_path / "none.npy",), "none.npy"),
            "bad K": ((normals, "--K", tmp_path / "K.txt"), "K.txt: principal point"),
            "K with fc": ((normals, "--K", tmp_path / "K.txt", "--method", "fc"), "--method fc"),
            "mask size": ((normals, "--mask", tmp_path / "small.npy"), "small.npy"),
            "not empty": ((normals,), "not empty"),
        }[case]
        out = tmp_path / "full" if case == "not empty" else tmp_path / "out"
        assert self.run("integrate", *argv, "-o", out, "--quiet") == 2
        assert expected in capsys.readouterr().err
        assert not (tmp_path / "out").exists()
