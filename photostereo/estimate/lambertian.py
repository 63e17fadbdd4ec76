"""Lambertian photometric stereo (Woodham 1980): plain and robust least squares.

Model: ``I_k = albedo * max(0, n . l_k)`` for each light k.
"""

from __future__ import annotations

import time

import numpy as np

from photostereo.conventions import check_array
from photostereo.errors import PhotostereoError
from photostereo.estimate._result import PixelFit

MIN_OBSERVATIONS = 3
"""A normal has three unknowns: fewer usable lights leave a pixel invalid."""

MAX_CONDITION = 1e6
"""Per-pixel normal equations worse conditioned than this are left invalid."""


def light_condition_number(lights: np.ndarray) -> float:
    """Condition number of a (K, 3) light matrix (inf when rank-deficient)."""
    s = np.linalg.svd(np.asarray(lights, dtype=np.float64), compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def fit_lambertian(intensities: np.ndarray, lights: np.ndarray, valid: np.ndarray | None = None) -> PixelFit:
    """Lambertian least squares over P pixels.

    Without ``valid`` this is the official DiLiGenT baseline: ``G = pinv(L) I``,
    ``albedo = |G|``, ``n = G / |G|``. With ``valid``, each pixel solves its own
    3x3 normal equations over the observations marked usable (the robust variant:
    shadowed and saturated observations left out).

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations, light intensities already divided out.
    lights : (K, 3) float
        Unit light directions.
    valid : (K, P) bool, optional
        Observations to use.

    Returns
    -------
    fit : PixelFit
        ``normals`` (P, 3), ``albedo`` (P,), ``residual`` (P,) RMS over the
        observations used, ``valid`` (P,).
    """
    dims: dict = {}
    intensities = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    lights = check_array("lights", lights, ("K", 3), dtype_kind="f", finite=True, dims=dims)
    start = time.perf_counter()
    obs = intensities.astype(np.float64, copy=False)
    if valid is None:
        if light_condition_number(lights) > MAX_CONDITION or lights.shape[0] < MIN_OBSERVATIONS:
            raise PhotostereoError(
                f"lights: the light set is rank-deficient (condition number {light_condition_number(lights):.3g})"
            )
        g = np.linalg.pinv(lights) @ obs  # (3, P)
        g = g.T
        used = np.ones(obs.shape, dtype=bool)
        ok = np.ones(obs.shape[1], dtype=bool)
    else:
        used = check_array("valid", valid, ("K", "P"), dtype_kind="b", dims=dims)
        w = used.astype(np.float64)
        # Normal equations A g = b per pixel, A = sum_k w l l^T (3x3), b = sum_k w I l.
        outer = (lights[:, :, None] * lights[:, None, :]).reshape(-1, 9)  # (K, 9)
        # Contiguous (small, K) @ (K, P) products: several times faster than (P, K) @ (K, small).
        a = np.ascontiguousarray((outer.T @ w).T).reshape(-1, 3, 3)
        b = (lights.T @ (w * obs)).T  # (P, 3)
        count = used.sum(axis=0)
        # A is symmetric positive semi-definite: its condition number is the ratio
        # of its extreme eigenvalues (eigvalsh is ~4x cheaper than np.linalg.cond).
        eig = np.linalg.eigvalsh(a) if a.shape[0] else np.ones((0, 3))
        with np.errstate(divide="ignore", invalid="ignore"):
            cond = np.where(eig[:, 0] > 0, eig[:, 2] / eig[:, 0], np.inf)
        ok = (count >= MIN_OBSERVATIONS) & (cond < MAX_CONDITION)
        g = np.full((obs.shape[1], 3), np.nan)
        if ok.any():
            g[ok] = np.linalg.solve(a[ok], b[ok][:, :, None])[:, :, 0]
    albedo = np.linalg.norm(g, axis=1)
    ok &= np.isfinite(albedo) & (albedo > 0)
    normals = np.full_like(g, np.nan)
    normals[ok] = g[ok] / albedo[ok, None]
    albedo = np.where(ok, albedo, np.nan)
    pred = np.where(ok, (lights @ np.nan_to_num(g).T), 0.0)  # (K, P), linear model (no clamp)
    resid = np.where(used, pred - obs, 0.0)
    n_used = np.maximum(used.sum(axis=0), 1)
    rms = np.sqrt((resid ** 2).sum(axis=0) / n_used)
    rms = np.where(ok, rms, np.nan)
    return PixelFit(
        normals=normals, albedo=albedo, valid=ok, residual=rms,
        info={"model": "lambertian" if valid is None else "lambertian-robust",
              "seconds": time.perf_counter() - start, "invalid_pixels": int((~ok).sum())},
    )


def fit_lambertian_robust(intensities: np.ndarray, lights: np.ndarray, valid: np.ndarray | None = None,
                          shadow_threshold: float = 0.0, iterations: int = 1) -> PixelFit:
    """Lambertian least squares that rejects shadowed and saturated observations.

    Starts from the observations marked ``valid`` (not dark, not saturated), then
    re-fits ``iterations`` times, dropping observations the current normal predicts
    to be in attached shadow (``n . l <= shadow_threshold``): those carry no
    information about the normal and bias the plain fit.

    Parameters
    ----------
    intensities : (K, P) float
    lights : (K, 3) float
    valid : (K, P) bool, optional
        Usable observations; all when absent.
    shadow_threshold : float
        Cosine below which an observation counts as self-shadowed.
    iterations : int
        Re-fits after the first.

    Returns
    -------
    fit : PixelFit
        As :func:`fit_lambertian`; ``info["used_observations"]`` is the mean count.
    """
    dims: dict = {}
    intensities = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    lights = check_array("lights", lights, ("K", 3), dtype_kind="f", finite=True, dims=dims)
    start = time.perf_counter()
    base = np.ones(intensities.shape, dtype=bool) if valid is None else check_array(
        "valid", valid, ("K", "P"), dtype_kind="b", dims=dims)
    fit = fit_lambertian(intensities, lights, base)
    used = base
    for _ in range(iterations):
        cos = lights @ np.nan_to_num(fit.normals).T  # (K, P)
        lit = cos > shadow_threshold
        refined = base & lit
        # Keep the previous set where dropping shadows would leave too few lights.
        enough = refined.sum(axis=0) >= MIN_OBSERVATIONS
        used = np.where(enough[None, :], refined, base)
        fit = fit_lambertian(intensities, lights, used)
    fit.info.update(model="lambertian-robust", seconds=time.perf_counter() - start,
                    used_observations=float(used.sum(axis=0).mean()) if used.size else 0.0)
    return fit


def observation_noise(intensities: np.ndarray, lights: np.ndarray, valid: np.ndarray, mask: np.ndarray,
                      fit: PixelFit | None = None):
    """The stack's noise model, from the residuals of a robust Lambertian fit.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations of the P pixels of ``mask``.
    lights : (K, 3) float
    valid : (K, P) bool
        The loader's usable flags (not dark, not saturated) for the first fit.
    mask : (H, W) bool
    fit : PixelFit, optional
        ``fit_lambertian_robust(intensities, lights, valid)`` when the caller has it already.

    Returns
    -------
    noise : photostereo.noise.NoiseModel
        (:func:`photostereo.noise.estimate_noise`).
    """
    from photostereo.noise import estimate_noise

    fit = fit_lambertian_robust(intensities, lights, valid) if fit is None else fit
    return estimate_noise(intensities, valid, lights, fit.normals, fit.albedo, mask)
