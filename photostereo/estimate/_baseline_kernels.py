"""Compiled (numba) pass of the official Lambertian baseline over its observations.

Once ``G = pinv(L) I`` is known, the residual of the linear model and the
per-channel albedo under ``max(0, n . l)`` both need every observation once more.
NumPy needs several passes for them (the prediction, the residual, the shading,
each channel's product, the channel planes' copy); this kernel reads each
observation of a block of pixels once. It runs on one thread: the block is small
enough to stay in cache, and on a loaded machine waking a second thread for every
block cost more than it saved (11 ms a block of 2048 pixels against 1.1 ms on one
thread, at load 4.7 on 2 cores).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# What the package uses: photostereo.estimate.lambertian calls the pass.
__all__ = ["residual_and_albedo_sums"]


@njit(cache=True, error_model="numpy")
def residual_and_albedo_sums(lights, g, obs, colour, inverse_albedo, squared, numerator, denominator):
    """Per pixel, the sums over the K lights that the baseline's residual and albedo need.

    Parameters
    ----------
    lights : (K, 3) float32
    g : (3, P) float32
        ``pinv(L) I``: albedo times normal.
    obs : (K, P) float32
        The grey observations fitted.
    colour : (K, P, C) float32, C-contiguous
        Per-channel observations (C may be 0: no albedo sums).
    inverse_albedo : (P,) float32
        ``1 / |g|``, 0 where the fit is invalid.
    squared, denominator : (P,) float32
        Written: ``sum_k (l_k . g - I_k)^2`` and ``sum_k s_k^2``, ``s_k = max(0, l_k . g) / |g|``.
    numerator : (P, C) float32
        Written: ``sum_k s_k I_kc``.
    """
    k, p = obs.shape
    channels = colour.shape[2]
    zero = np.float32(0.0)
    squared[:] = zero
    denominator[:] = zero
    numerator[:] = zero
    g0, g1, g2 = g[0], g[1], g[2]
    for j in range(k):  # light by light: each row of obs and colour read once, in memory order
        l0, l1, l2 = lights[j, 0], lights[j, 1], lights[j, 2]
        grey, planes = obs[j], colour[j]
        if channels == 3:  # spelt out, out of the pixel loop: a loop over a short channel axis does not vectorise
            for i in range(p):
                prediction = l0 * g0[i] + l1 * g1[i] + l2 * g2[i]  # the linear model (no clamp)
                residual = prediction - grey[i]
                squared[i] += residual * residual
                shading = max(prediction, zero) * inverse_albedo[i]
                denominator[i] += shading * shading
                numerator[i, 0] += shading * planes[i, 0]
                numerator[i, 1] += shading * planes[i, 1]
                numerator[i, 2] += shading * planes[i, 2]
        else:
            for i in range(p):
                prediction = l0 * g0[i] + l1 * g1[i] + l2 * g2[i]
                residual = prediction - grey[i]
                squared[i] += residual * residual
                shading = max(prediction, zero) * inverse_albedo[i]
                denominator[i] += shading * shading
                for c in range(channels):
                    numerator[i, c] += shading * planes[i, c]
