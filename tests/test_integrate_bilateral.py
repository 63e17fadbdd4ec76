"""Tests of photostereo.integrate.bilateral: the dense reference, steps, weights, stopping, bad options."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from photostereo.conventions import gradients_to_normals
from photostereo.errors import PhotostereoError
from photostereo.integrate import BILATERAL_TOL, integrate_bilateral, integrate_lsq
from photostereo.synthetic import stepped_planes

sys.path.insert(0, str(Path(__file__).resolve().parent))
from integrate_helpers import grid_xy, irregular_mask, reference_bilateral  # noqa: E402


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
