"""Lambertian photometric stereo (Woodham 1980): plain and robust least squares.

Model: ``I_k = albedo * max(0, n . l_k)`` for each light k.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from photostereo.conventions import check_array, to_grey
from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.estimate._result import PixelFit
from photostereo.scratch import scratch_scope

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "MIN_OBSERVATIONS", "MAX_CONDITION", "light_condition_number", "fit_lambertian", "fit_lambertian_robust",
    "observation_noise", "official_baseline", "BLOCK_PIXELS", "CLIPPED_SHARE_WARNED", "warn_clipped_at_one"
]


MIN_OBSERVATIONS = 3
"""A normal has three unknowns: fewer usable lights leave a pixel invalid."""

MAX_CONDITION = 1e6
"""Per-pixel normal equations worse conditioned than this are left invalid."""


def light_condition_number(lights: np.ndarray) -> float:
    """Condition number of a (K, 3) light matrix (inf when rank-deficient).

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import light_condition_number
    >>> round(light_condition_number(synthetic.ring_lights(8, polar_deg=40.0)), 2)
    1.69
    >>> light_condition_number([[0.0, 0.0, 1.0]] * 3)
    inf
    """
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
        observations used, ``valid`` (P,); float32 for the baseline (which
        :func:`official_baseline` computes with the per-channel albedo), float64
        with ``valid``.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian
    >>> from photostereo.reflectance import radiance
    >>> lights = synthetic.ring_lights(6, polar_deg=30.0)
    >>> normals = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> fit = fit_lambertian(radiance("lambertian", normals, lights, 0.5, 0.0), lights)
    >>> (np.round(fit.normals.astype(float), 3) + 0.0).tolist(), np.round(fit.albedo.astype(float), 3).tolist()
    ([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], [0.5, 0.5])
    """
    dims: dict = {}
    intensities = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    lights = check_array("lights", lights, ("K", 3), dtype_kind="f", finite=True, dims=dims)
    start = time.perf_counter()
    if valid is None:
        return _official_baseline(intensities, lights, start)
    used = check_array("valid", valid, ("K", "P"), dtype_kind="b", dims=dims)
    if _kernels is not None:
        return _compiled_fit(intensities, lights, used, 0.0, 0, start)[0]
    obs = intensities.astype(np.float64, copy=False)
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
        info={"model": "lambertian-robust", "seconds": time.perf_counter() - start, "invalid_pixels": int((~ok).sum())},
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

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian, fit_lambertian_robust
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.grid_lights(4, 3), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> grey = stack.grey()[:, stack.mask]
    >>> plain = fit_lambertian(grey, stack.light_directions)
    >>> robust = fit_lambertian_robust(grey, stack.light_directions, stack.valid_observations()[:, stack.mask])
    >>> truth = scene.normals[stack.mask]
    >>> def mean_error(fit):
    ...     return float(np.degrees(np.arccos(np.clip((fit.normals * truth).sum(1), -1, 1))).mean())
    >>> round(mean_error(plain), 1), round(mean_error(robust), 1)
    (2.2, 0.0)
    """
    return _counted_robust_fit(intensities, lights, valid, shadow_threshold, iterations)[0]


def _counted_robust_fit(intensities, lights, valid=None, shadow_threshold=0.0, iterations=1):
    """:func:`fit_lambertian_robust` and, from the compiled fit, the (P,) float64 count of the
    observations each pixel's last fit used (None from the NumPy fallback): what a fit of some
    of the pixels needs to be merged into it (:func:`_refit`)."""
    dims: dict = {}
    intensities = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    lights = check_array("lights", lights, ("K", 3), dtype_kind="f", finite=True, dims=dims)
    start = time.perf_counter()
    base = np.ones(intensities.shape, dtype=bool) if valid is None else check_array(
        "valid", valid, ("K", "P"), dtype_kind="b", dims=dims)
    if _kernels is not None:
        fit, counts = _compiled_fit(intensities, lights, base, shadow_threshold, iterations, start)
        fit.info.update(used_observations=float(counts.mean()) if counts.size else 0.0)
        return fit, counts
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
    return fit, None


try:  # the compiled fit; the NumPy code above is its reference and fallback
    from photostereo.estimate import _lambertian_kernels as _kernels
except ImportError:  # numba missing
    _kernels = None


def _compiled_fit(intensities, lights, valid, shadow_threshold, iterations, start) -> tuple[PixelFit, np.ndarray]:
    """:func:`fit_lambertian_robust` (``iterations`` 0: :func:`fit_lambertian` with ``valid``) by
    the compiled kernel; also the (P,) count of observations each pixel's last fit used."""
    values = intensities if intensities.dtype in (np.float32, np.float64) else intensities.astype(np.float64)
    out = np.empty((values.shape[1], 7))
    _kernels.robust_lambertian(np.ascontiguousarray(values), np.ascontiguousarray(lights, dtype=np.float64),
                               np.ascontiguousarray(valid), float(shadow_threshold), int(iterations),
                               MAX_CONDITION, out)
    ok = out[:, 6] > 0
    fit = PixelFit(normals=out[:, :3].copy(), albedo=out[:, 3].copy(), valid=ok, residual=out[:, 4].copy(),
                   info={"model": "lambertian-robust", "seconds": time.perf_counter() - start,
                         "invalid_pixels": int((~ok).sum())})
    return fit, out[:, 5]


NOISE_REFINEMENTS = 6
"""Most refits of :func:`observation_noise`'s refinement."""

NOISE_SETTLED = 0.05
"""The refinement stops once a refit would lower the dark threshold by less than this share."""

NOISE_KEPT = 0.25
"""A refit whose noise estimate rests on fewer than this share of the first one's
differences left too few lit observations: the threshold is relaxed instead."""


def observation_noise(intensities: np.ndarray, lights: np.ndarray, valid: np.ndarray, mask: np.ndarray):
    """The stack's noise model, from the residuals of a robust Lambertian fit, refined.

    The first estimate comes from a fit of the loader's flags. Observations that
    those flags count as lit but that are in shadow at the noise level inflate it
    (their residuals are the fit's whole prediction, and they spoil the fit of
    their pixel's other observations): where a random 40% of the lit observations
    are such shadows at 1% noise, the first estimate's sd is 0.11. So the model is
    refined: refit the observations it calls lit (above its dark threshold) and
    estimate again, while that lowers the threshold by more than
    :data:`NOISE_SETTLED`; a refit with too few lit observations left
    (:data:`NOISE_KEPT`) halves the sd instead. In that scene the refinement takes
    the sd to 0.0104 in one refit, and Oren-Nayar from 1.75 to 0.86 deg (with
    the true noise: 0.89); at 50% shadows, from 13.97 to 0.99 deg. A clean stack
    stops after one refit with the first estimate, and where the threshold lies below
    the loader's (every DiLiGenT and UW stack) there is nothing to refit.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations of the P pixels of ``mask``.
    lights : (K, 3) float
    valid : (K, P) bool
        The loader's usable flags (not dark, not saturated) for the first fit.
    mask : (H, W) bool

    Returns
    -------
    noise : photostereo.noise.NoiseModel
        (:func:`photostereo.noise.estimate_noise`).

    References
    ----------
    .. [1] Foi, A., Trimeche, M., Katkovnik, V., & Egiazarian, K. (2008). Practical
           Poissonian-Gaussian noise modeling and fitting for single-image raw-data. IEEE
           Transactions on Image Processing, 17(10), 1737-1754.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import observation_noise
    >>> scene = synthetic.render(synthetic.sphere((32, 32)), synthetic.grid_lights(4, 3), noise=0.01, seed=1)
    >>> stack = scene.to_stack()
    >>> noise = observation_noise(stack.grey()[:, stack.mask], stack.light_directions,
    ...                           stack.valid_observations()[:, stack.mask], stack.mask)
    >>> round(noise.offset ** 0.5, 3)
    0.01
    """
    return _refined_noise(intensities, lights, valid, mask)[0]


def _refined_noise(intensities, lights, valid, mask):
    """:func:`observation_noise`'s model, and the last robust Lambertian fit its refinement
    made, of the loader's flags or of an observation set it called lit.

    Returns
    -------
    noise : photostereo.noise.NoiseModel
    fit : PixelFit
        ``fit_lambertian_robust(intensities, lights, fitted)``.
    counts : (P,) float64 or None
        The observations each pixel's fit used (None from the NumPy fallback).
    fitted : (K, P) bool
        The observations ``fit`` was given: a fit of another set refits only the pixels
        whose set differs (:func:`_refit`).
    """
    # Flags of the masked pixels may come pixel-major ((P, K) in memory, as flags[:, mask] gives
    # them): the kernels below would each copy them to light-major, 5 ms a copy on the DiLiGenT
    # cat. The NumPy fallback's matrix products are not promised the same bits in another layout.
    valid = valid if _kernels is None else np.ascontiguousarray(valid)
    with scratch_scope():  # the estimates' residuals, each written over the last's
        return _refinement(intensities, lights, valid, mask)


def _refinement(intensities, lights, valid, mask):
    """:func:`_refined_noise`'s loop."""
    from photostereo.noise import NoiseModel, _estimate_noise

    first_fit, first_counts = _counted_robust_fit(intensities, lights, valid)
    work: dict = {}  # the estimates' work arrays, written over by the next
    noise = _estimate_noise(intensities, valid, lights, first_fit.normals, first_fit.albedo, mask, work=work)
    last = (first_fit, first_counts, valid)
    first = noise.observations
    for _ in range(NOISE_REFINEMENTS):
        lit = valid & (intensities > noise.dark_threshold())
        if np.array_equal(lit, valid):  # the threshold is below the loader's: the same fit again
            break
        fit, counts = _refit(first_fit, first_counts, valid, intensities, lights, lit)
        last = (fit, counts, lit)
        refined = _estimate_noise(intensities, lit, lights, fit.normals, fit.albedo, mask, work=work)
        if refined.observations < NOISE_KEPT * first:  # too strict: too few lit observations left
            noise = NoiseModel(noise.offset / 4.0, noise.gain / 4.0, noise.black_level, noise.observations)
            continue
        if refined.dark_threshold() >= (1.0 - NOISE_SETTLED) * noise.dark_threshold():
            break
        noise = refined
    return (noise,) + last


def _refit(fit: PixelFit, counts, fitted: np.ndarray, intensities: np.ndarray, lights: np.ndarray,
           used: np.ndarray) -> tuple[PixelFit, np.ndarray | None]:
    """:func:`fit_lambertian_robust` of ``used`` and its counts (as :func:`_counted_robust_fit`),
    given ``fit``, its fit of ``fitted`` ((K, P) bool both), and that fit's (P,) ``counts``:
    only the pixels whose set changed are fitted again. The compiled fit of a pixel reads its
    own column alone, so the others' are the same bits (its info's mean count too, the mean of
    the same counts); the NumPy fallback's matrix products are not promised to be, so it fits
    them all."""
    if _kernels is None or counts is None:
        return _counted_robust_fit(intensities, lights, used)
    start = time.perf_counter()
    changed = np.flatnonzero(np.any(used != fitted, axis=0))
    # take, not [:, changed]: that gives the columns pixel-major, which the kernel copies back
    part, part_counts = _counted_robust_fit(np.take(intensities, changed, axis=1), lights,
                                            np.take(used, changed, axis=1))
    normals, albedo, valid, residual = fit.normals.copy(), fit.albedo.copy(), fit.valid.copy(), fit.residual.copy()
    counts = counts.copy()
    normals[changed], albedo[changed], valid[changed], residual[changed] = (part.normals, part.albedo, part.valid,
                                                                            part.residual)
    counts[changed] = part_counts
    merged = PixelFit(normals=normals, albedo=albedo, valid=valid, residual=residual,
                      info={"model": "lambertian-robust", "seconds": time.perf_counter() - start,
                            "invalid_pixels": int((~valid).sum()),
                            "used_observations": float(counts.mean()) if counts.size else 0.0})
    return merged, counts


BLOCK_PIXELS = 2048
"""Pixels per block of the baseline: a block's (K, 2048) grey values and (K, 2048, C) colours stay in
cache from their grey conversion through ``pinv(L) I`` to the residual and albedo sums."""


CLIPPED_SHARE_WARNED = 0.01
"""The share of a stack's observations above 1 from which the official baseline, which clips
them at 1, warns (:func:`warn_clipped_at_one`). DiLiGenT's own intensity-divided stacks pass 1
in at most 0.082% of their observations (reading; harvest 0.028%, the 16-bit ball 0.018%,
goblet 0.004%, the other six none); the bundled example as float images x2 passes it in 11%
(6.60 -> 7.14 deg), x100 in 94% (6.60 -> 32.9 deg)."""


def warn_clipped_at_one(clipped: int, total: int) -> None:
    """Warn, in one line, when the official baseline's clip at 1 took more than
    :data:`CLIPPED_SHARE_WARNED` of ``total`` observations (``clipped`` of them).

    The clip is DiLiGenT's definition of the baseline (MATLAB's ``rgb2gray`` of float
    images), kept as it is; on images whose values pass 1 (float images in another
    scale, or dim light intensities divided out) it flattens the shading, and the
    normals with it, without a word but this one.

    References
    ----------
    .. [1] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import warnings
    >>> from photostereo.estimate.lambertian import warn_clipped_at_one
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     warn_clipped_at_one(5, 1000)  # 0.5%: no warning
    ...     warn_clipped_at_one(300, 1000)
    >>> len(caught), str(caught[0].message)[:62]
    (1, 'lambertian: 300 of 1000 observations (30.0%) are above 1 and w')
    """
    if total > 0 and clipped > CLIPPED_SHARE_WARNED * total:
        warnings.warn(f"lambertian: {clipped} of {total} observations ({clipped / total:.1%}) are above 1 and were "
                      "clipped at 1, as the DiLiGenT baseline defines it, which bends the normals; fit them with "
                      "lambertian-robust, or scale the images (or the light intensities divided out) to at most 1",
                      PhotostereoWarning, stacklevel=3)


def _official_baseline(intensities, lights: np.ndarray, start: float, colour=None):
    """The DiLiGenT baseline ``G = pinv(L) I`` in float32, a block of pixels at a time: the grey
    values (when not given), the product, then one compiled pass for the residual (and the
    per-channel albedo) over the block while it is in cache.

    Parameters
    ----------
    intensities : (K, P) float or None
        The grey observations; None: those of ``colour`` by BT.601, clipped at 1.
    lights : (K, 3) float64
    start : float
        ``time.perf_counter()`` when the fit began, for ``info["seconds"]``.
    colour : (K, P, C) float, optional
        Per-channel observations: their least-squares albedo under the fitted
        shading ``max(0, n . l)`` is returned too.

    Returns
    -------
    fit : PixelFit
        As :func:`fit_lambertian`, its arrays float32; converting ``colour`` (``intensities``
        None), ``info["clipped_observations"]`` counts the grey values the clip took.
    albedo : (P, C) float32
        Only with ``colour``; NaN where the fit is invalid or the shading is zero.
    """
    from photostereo.estimate._baseline_kernels import residual_and_albedo_sums

    k, p = lights.shape[0], (colour if intensities is None else intensities).shape[1]
    # Singular values of L are the square roots of the eigenvalues of its 3x3 normal matrix L^T L.
    eig = np.linalg.eigvalsh(lights.T @ lights)
    condition = float(np.sqrt(eig[2] / eig[0])) if eig[0] > 0 else float("inf")
    if condition > MAX_CONDITION or k < MIN_OBSERVATIONS:
        raise PhotostereoError(f"lights: the light set is rank-deficient (condition number {condition:.3g})")
    pinv, lights32 = np.linalg.pinv(lights).astype(np.float32), lights.astype(np.float32)
    channels = 0 if colour is None else colour.shape[2]
    g = np.empty((3, p), dtype=np.float32)
    squared, denominator = np.empty(p, dtype=np.float32), np.empty(p, dtype=np.float32)
    numerator = np.empty((p, channels), dtype=np.float32)
    clipped = 0
    for first in range(0, p, BLOCK_PIXELS):
        block = slice(first, min(p, first + BLOCK_PIXELS))
        planes = (np.empty((k, block.stop - first, 0), dtype=np.float32) if colour is None
                  else np.ascontiguousarray(colour[:, block], dtype=np.float32))
        if intensities is None:  # to_grey's clip, counted: the same bits as to_grey(planes, clip=True)
            obs = to_grey(planes, clip=False)
            clipped += int(np.count_nonzero(obs > 1.0))
            np.minimum(obs, 1.0, out=obs)
        else:
            obs = intensities[:, block]
        obs = np.ascontiguousarray(obs, dtype=np.float32)
        g_block = pinv @ obs  # the same bits as the product over every pixel at once: each column on its own
        g[:, block] = g_block
        with np.errstate(invalid="ignore", divide="ignore"):
            inverse = np.float32(1.0) / np.sqrt(np.einsum("ip,ip->p", g_block, g_block))
        inverse[~np.isfinite(inverse)] = 0.0  # no albedo: no shading
        residual_and_albedo_sums(lights32, g_block, obs, planes, inverse, squared[block], numerator[block],
                                 denominator[block])
    albedo = np.sqrt(np.einsum("ip,ip->p", g, g))
    ok = np.isfinite(albedo) & (albedo > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        inverse_albedo = np.where(ok, np.float32(1.0) / albedo, np.float32(0.0))
        normals = np.where(ok[:, None], g.T * inverse_albedo[:, None], np.float32(np.nan))
    nan = np.float32(np.nan)
    fit = PixelFit(
        normals=normals, albedo=np.where(ok, albedo, nan), valid=ok,
        residual=np.where(ok, np.sqrt(squared / np.float32(k)), nan),
        info={"model": "lambertian", "seconds": time.perf_counter() - start, "invalid_pixels": int((~ok).sum())},
    )
    if intensities is None:
        fit.info["clipped_observations"] = clipped
    if colour is None:
        return fit
    with np.errstate(invalid="ignore", divide="ignore"):
        albedo_c = np.where((ok & (denominator > 0))[:, None], numerator / denominator[:, None], nan)
    return fit, albedo_c


def official_baseline(intensities: np.ndarray | None, colour: np.ndarray, lights: np.ndarray):
    """The official DiLiGenT baseline with its per-channel albedo, in one pass over the data.

    Parameters
    ----------
    intensities : (K, P) float32 or None
        Grey observations, clipped at 1 as the official code does; None: those of
        ``colour`` by BT.601 (:func:`~photostereo.conventions.to_grey`), clipped
        at 1, converted a block of pixels at a time (the same values, without a
        pass over every observation of its own).
    colour : (K, P, C) float32
        Per-channel observations.
    lights : (K, 3) float64
        Unit light directions.

    Returns
    -------
    fit : PixelFit
        As :func:`fit_lambertian` without ``valid``; float32 arrays.
    albedo : (P, C) float32
        ``sum_k I_c s / sum_k s^2`` with ``s = max(0, n . l_k)``, NaN where invalid.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import masked_colour
    >>> from photostereo.estimate.lambertian import official_baseline
    >>> albedo = np.array([0.2, 0.4, 0.8]) * np.ones((16, 16, 3))
    >>> stack = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), albedo=albedo).to_stack()
    >>> colour = masked_colour(stack)
    >>> fit, albedo_c = official_baseline(np.minimum(colour.mean(axis=2), 1.0), colour, stack.light_directions)
    >>> fit.normals.dtype.name, np.round(np.nanmedian(albedo_c, axis=0).astype(float), 3).tolist()
    ('float32', [0.2, 0.4, 0.8])
    >>> from photostereo.conventions import to_grey
    >>> converted, _ = official_baseline(None, colour, stack.light_directions)  # the grey of colour, clipped
    >>> bool(np.array_equal(converted.normals, official_baseline(to_grey(colour, clip=True), colour,
    ...                                                          stack.light_directions)[0].normals))
    True
    """
    dims: dict = {}
    if intensities is not None:
        intensities = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    colour = check_array("colour", colour, ("K", "P", "C"), dtype_kind="f", dims=dims)
    lights = check_array("lights", lights, ("K", 3), dtype_kind="f", finite=True, dims=dims)
    return _official_baseline(intensities, lights, time.perf_counter(), colour)
