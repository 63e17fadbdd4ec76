"""Compiled (numba) per-pixel Lambertian least squares over the usable observations.

The NumPy code of :func:`photostereo.estimate.lambertian.fit_lambertian` (with ``valid``)
and :func:`~photostereo.estimate.lambertian.fit_lambertian_robust` is the reference
(tests check that they agree to rounding): here each pixel's 3x3 normal equations, their
condition number, the solve, the residual and the re-fit without the self-shadowed
observations are one pass over its observations, in parallel over pixels, without the
(K, P) float64 temporaries.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["robust_lambertian", "channel_sums", "gather_pixels", "gather_flags", "column_counts"]


@njit(cache=True, inline="always")
def _eigen_extremes(a00, a01, a02, a11, a12, a22):
    """Smallest and largest eigenvalue of a symmetric 3x3 matrix (closed form, Smith 1961)."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    if p == 0.0:
        return q, q
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = min(max(det / (2.0 * p * p * p), -1.0), 1.0)
    phi = math.acos(r) / 3.0
    return q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0), q + 2.0 * p * math.cos(phi)


_CLEARLY = 0.5
"""A pixel whose normal equations A (positive semi-definite 3x3) have ``trace^3 < 0.5 x
MAX_CONDITION x det`` is well conditioned without its eigenvalues: ``lambda_max <= trace`` and
``lambda_min >= det / lambda_max^2``, so its condition number is at most ``trace^3 / det``, half
the limit, far outside the closed-form eigenvalues' rounding (1e-8 relative at worst, where
two coincide). The decision is the eigenvalues' own; the acos and two cos it skips were a
third of the robust fit's time."""


@njit(cache=True, inline="always")
def _uses(lights, valid, k, p, lit_only, nx, ny, nz, threshold):
    """Observation k of pixel p is valid (and, with ``lit_only``, lit above ``threshold`` by (nx, ny, nz))."""
    if not valid[k, p]:
        return False
    return not lit_only or lights[k, 0] * nx + lights[k, 1] * ny + lights[k, 2] * nz > threshold


@njit(cache=True, inline="always")
def _fit_pixel(intensities, lights, valid, p, lit_only, nx, ny, nz, threshold, max_condition, out, last):
    """One pixel's fit over its valid observations (and, with ``lit_only``, only those that
    (nx, ny, nz) predicts lit above ``threshold``); writes normal, albedo, RMS residual (only
    for the ``last`` fit, else 0), the used count and ok to ``out[p]``."""
    num_lights = lights.shape[0]
    a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
    count = 0
    for k in range(num_lights):
        if not _uses(lights, valid, k, p, lit_only, nx, ny, nz, threshold):
            continue
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        y = np.float64(intensities[k, p])
        count += 1
        a00 += lx * lx
        a01 += lx * ly
        a02 += lx * lz
        a11 += ly * ly
        a12 += ly * lz
        a22 += lz * lz
        b0 += y * lx
        b1 += y * ly
        b2 += y * lz
    # the symmetric adjugate, and the determinant
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    trace = a00 + a11 + a22
    if count >= 3 and det > 0.0 and trace * trace * trace < _CLEARLY * max_condition * det:
        ok = True  # well conditioned by a bound: most pixels need no eigenvalues (an acos, two cos)
    else:
        low, high = _eigen_extremes(a00, a01, a02, a11, a12, a22)
        ok = count >= 3 and low > 0.0 and high / low < max_condition
    g0 = g1 = g2 = 0.0
    if ok:
        inv_det = 1.0 / det
        g0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv_det
        g1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv_det
        g2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv_det
    albedo = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
    ok = ok and math.isfinite(albedo) and albedo > 0.0
    squared = 0.0
    if ok and last:
        for k in range(num_lights):
            if _uses(lights, valid, k, p, lit_only, nx, ny, nz, threshold):
                resid = lights[k, 0] * g0 + lights[k, 1] * g1 + lights[k, 2] * g2 - np.float64(intensities[k, p])
                squared += resid * resid
    if ok:
        out[p, 0], out[p, 1], out[p, 2] = g0 / albedo, g1 / albedo, g2 / albedo
        out[p, 3] = albedo
        out[p, 4] = math.sqrt(squared / max(count, 1))
    else:
        for i in range(5):
            out[p, i] = np.nan
    out[p, 5] = count
    out[p, 6] = 1.0 if ok else 0.0


@njit(cache=True, parallel=True)
def robust_lambertian(intensities, lights, valid, threshold, iterations, max_condition, out):
    """Fill ``out`` (P, 7) float64 with each pixel's normal (3), albedo, RMS residual, used
    count and ok (1 or 0) of the Lambertian fit over its ``valid`` observations, re-fitted
    ``iterations`` times without those the last fit predicts in attached shadow
    (``n . l <= threshold``) where at least 3 are left (see
    :func:`photostereo.estimate.lambertian.fit_lambertian_robust`).

    Parameters
    ----------
    intensities : (K, P) float32 or float64
    lights : (K, 3) float64
    valid : (K, P) bool
    threshold : float
    iterations : int
    max_condition : float
        Pixels whose normal equations are worse conditioned are left invalid.
    out : (P, 7) float64
    """
    num_pixels = intensities.shape[1]
    for p in prange(num_pixels):
        _fit_pixel(intensities, lights, valid, p, False, 0.0, 0.0, 0.0, threshold, max_condition, out,
                   iterations == 0)
        for fit in range(iterations):
            nx, ny, nz = out[p, 0], out[p, 1], out[p, 2]
            if not out[p, 6]:  # NaN normals: nothing is predicted lit, so the set stays
                nx = ny = nz = 0.0
            lit = 0
            for k in range(lights.shape[0]):
                lit += _uses(lights, valid, k, p, True, nx, ny, nz, threshold)
            _fit_pixel(intensities, lights, valid, p, lit >= 3, nx, ny, nz, threshold, max_condition, out,
                       fit == iterations - 1)


@njit(cache=True, parallel=True)
def channel_sums(colour, shading, used, offset, numerator, denominator):
    """Fill ``numerator`` (B, C) with ``sum_k w s I_c`` and ``denominator`` (B,) with
    ``sum_k w s^2`` (``s`` the shading, ``w`` the weight) of the B pixels from ``offset`` on, for
    :func:`photostereo.estimate.channel_albedo`, without a float64 copy of ``colour``.

    Parameters
    ----------
    colour : (K, P, C) float32 or float64
    shading : (K, B) float64, any strides
        Of pixels ``offset`` to ``offset + B`` of ``colour``.
    used : (K, P) bool or float64
        The observations used, or their weights.
    offset : int
    numerator : (B, C) float64, denominator : (B,) float64
        Outputs.
    """
    num_lights, channels = colour.shape[0], colour.shape[2]
    num_pixels = shading.shape[1]
    block = 256
    for b in prange((num_pixels + block - 1) // block):
        first, stop = b * block, min(num_pixels, (b + 1) * block)
        for p in range(first, stop):
            denominator[p] = 0.0
            for c in range(channels):
                numerator[p, c] = 0.0
        for k in range(num_lights):
            for p in range(first, stop):
                s = shading[k, p] * np.float64(used[k, offset + p])
                denominator[p] += s * shading[k, p]
                for c in range(channels):
                    numerator[p, c] += s * np.float64(colour[k, offset + p, c])


@njit(cache=True, parallel=True)
def gather_pixels(images, pixels, out):
    """Copy the pixels ``pixels`` ((P,) int64 ascending) of each light's (H W, C) float32 plane of
    ``images`` (K, H W, C) into ``out`` (K, P, C) float32, in parallel over the lights (NumPy's
    ``take`` along that axis copies them one thread at a time, twice as long on two cores)."""
    channels = images.shape[2]
    for k in prange(images.shape[0]):
        source, target = images[k], out[k]
        for j in range(pixels.size):
            p = pixels[j]
            for c in range(channels):
                target[j, c] = source[p, c]


@njit(cache=True, parallel=True)
def column_counts(flags, out):
    """Fill ``out`` (P,) int64 with how many of each column of ``flags`` (K, P) bool, C-contiguous,
    are set, in parallel over blocks of columns, each summed as bytes into an int32 block that
    stays in cache (NumPy's ``sum(axis=0)`` of bools runs on one thread and widens every flag
    to int64 first: 2.8 against 0.24 ms on the DiLiGenT cat's 96 x 45,200)."""
    num_rows, num_columns = flags.shape
    block = 1024
    for b in prange((num_columns + block - 1) // block):
        first, stop = b * block, min(num_columns, (b + 1) * block)
        counts = np.zeros(stop - first, dtype=np.int32)
        for k in range(num_rows):
            row = flags[k, first:stop].view(np.uint8)
            for j in range(stop - first):
                counts[j] += row[j]
        for j in range(stop - first):
            out[first + j] = counts[j]


@njit(cache=True, parallel=True)
def gather_flags(flags, pixels, out):
    """Copy the pixels ``pixels`` ((P,) int64 ascending) of each light's row of ``flags`` (K, H W)
    bool into ``out`` (K, P) bool, in parallel over the lights (NumPy's ``take`` copies them on
    one thread)."""
    for k in prange(flags.shape[0]):
        source, target = flags[k], out[k]
        for j in range(pixels.size):
            target[j] = source[pixels[j]]

