"""Tests of photostereo.integrate.fourier: DCT Poisson and Frankot-Chellappa against references."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from photostereo.conventions import gradients_to_normals
from photostereo.integrate import (
    frankot_chellappa, integrate_dct, integrate_fc, integrate_gradients_lsq, poisson_dct,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from integrate_helpers import grid_xy, reference_lsq  # noqa: E402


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
