"""Diffuse + specular photometric stereo: a diffuse model plus fixed GGX lobes, robustly.

Per pixel, the observations are fitted by

    I_k = albedo * D(n, l_k) + sum_j w_j S_j(n, l_k),   albedo >= 0, w_j >= 0,

with ``D`` a diffuse model of :mod:`photostereo.reflectance` that is linear in
albedo (Lambertian, QON, Fujii) at a fixed scene roughness and ``S_j`` the
unit-weight GGX lobes of a small fixed dictionary of widths
(:func:`photostereo.reflectance.ggx_lobe_and_jacobian`). The linear coefficients
are eliminated exactly (non-negative least squares over every subset of the few
columns) at each evaluation, so Levenberg-Marquardt only moves the normal. The
loss is Cauchy, by iterative reweighting: scale ``CAUCHY_SCALE * max(1.4826
median|r|, floor)``, the floor the pixel's noise, so that a clean pixel is not
reweighted on its noise alone. Cast shadows and interreflections get small
weights; highlights are fitted by the lobes.

For a rough diffuse model the roughness is fitted on the light that is diffuse:
a first pass with a Lambertian diffuse term, then the scene roughness fitted
(:func:`photostereo.estimate.oren_nayar.fit_oren_nayar`) on its inliers with
the fitted lobes subtracted, then the second pass at that roughness.

Unsupported pixels: ``1 / (4 n.v)`` makes a broad lobe large and smooth enough
to mimic diffuse shading, and the fit can trade the normal for lobe light
(grazing pixels, and on matte parts a normal flipped toward the camera). A
pixel keeps the lobe fit where its normal stays within :data:`MAX_TURN_DEG` of
the robust Lambertian fit, or where the lobes lower the RMS residual below
:data:`MIN_RESIDUAL_GAIN` of robust Lambertian's; elsewhere it falls back to the
robust Lambertian fit (counted in ``info["specular"]``).
"""

from __future__ import annotations

import warnings

import numpy as np

from photostereo.conventions import MAD_TO_SD, check_array
from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.estimate._result import PixelFit
from photostereo.reflectance import (
    LINEAR_IN_ALBEDO,
    MODELS,
    ggx_lobe,
    ggx_lobe_and_jacobian,
    half_vectors,
    radiance_and_jacobian,
    retract,
)

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "LOBE_ALPHAS", "CAUCHY_SCALE", "MIN_OBSERVATIONS", "DIFFUSE_MODELS", "SPECULAR_MODELS", "ROUGH_SPECULAR_MODELS",
    "MAX_TURN_DEG", "MIN_RESIDUAL_GAIN",
    "fit_specular", "fit_specular_reference", "lobe_light", "fit_diffuse_specular", "unsupported_pixels",
    "specular_starts", "clamp_diffuse_albedo", "NEGATIVE_ALBEDO_SHARE_WARNED",
]

LOBE_ALPHAS = (0.05, 0.2)
"""GGX widths of the lobe dictionary, chosen with :data:`CAUCHY_SCALE` and the fallback
rule leave-one-object-out on the ten DiLiGenT crops (benchmarks/bench_specular.py; grid:
these or (0.1, 0.3), Cauchy scale 1.5 or 2.385): all ten held-out choices took these
widths and the scale 2.385. Rerun after a fix to the kernel's skipped starts, every fold
chose these widths with scale 1.5 and no fallback (T 180, t 0.6): 9.49 deg held out
against 9.59 for the defaults (9.60 and 9.72 before the fallback's unlit rule took the
light intensities' units), which are kept, the fallback being the grazing pixels' rule."""

CAUCHY_SCALE = 2.385
"""Cauchy scale in robust residual standard deviations (95% efficiency at Gaussian noise)."""

MAX_ITER = 40
"""Iteration limit of each pixel's fit (probes of its starts included)."""
MIN_OBSERVATIONS = 3 + len(LOBE_ALPHAS)
"""The normal's two steps, the albedo and the lobe weights: fewer usable lights leave a pixel invalid."""

DIFFUSE_MODELS = {"lambertian+specular": "lambertian", "oren-nayar+specular": "oren-nayar",
                  "fujii+specular": "fujii"}
"""The diffuse + specular models by name, and the diffuse model of each."""
SPECULAR_MODELS = tuple(DIFFUSE_MODELS)
ROUGH_SPECULAR_MODELS = tuple(name for name, diffuse in DIFFUSE_MODELS.items() if diffuse != "lambertian")
"""The diffuse + specular models whose diffuse part has a roughness (fitted on the diffuse light)."""


def _checked(intensities, lights, usable, init_normals, floor, diffuse, roughness, alphas):
    dims: dict = {}
    obs = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    lights = np.asarray(check_array("lights", lights, ("K", 3), dtype_kind="f", finite=True, dims=dims), np.float64)
    usable = check_array("usable", usable, ("K", "P"), dtype_kind="b", dims=dims)
    init = np.asarray(init_normals, dtype=np.float64)
    init = check_array("init_normals", init[None] if init.ndim == 2 else init, ("S", "P", 3), dtype_kind="f", dims=dims)
    if diffuse not in MODELS or not LINEAR_IN_ALBEDO[diffuse]:
        linear = [m for m in MODELS if LINEAR_IN_ALBEDO[m]]
        raise PhotostereoError(f"diffuse: must be one of {', '.join(linear)} (linear in albedo), got {diffuse!r}")
    alphas = np.asarray(alphas, dtype=np.float64).ravel()
    if not (1 <= alphas.size <= 4 and np.all(np.isfinite(alphas)) and np.all(alphas > 0)):
        raise PhotostereoError(f"alphas: one to four positive GGX widths, got {alphas.tolist()}")
    floor = np.broadcast_to(np.asarray(floor, dtype=np.float64), (dims["P"],)).copy()
    obs = np.asarray(obs, dtype=np.float64)
    use = usable & np.isfinite(obs)
    # Start where the normal faces the camera (the view axis for missing starts).
    start = np.where(np.isfinite(init).all(axis=2, keepdims=True) & (init[..., 2:3] > 0), init, [0.0, 0.0, 1.0])
    return obs, lights, use, start, floor, float(roughness), alphas


def fit_specular(intensities, lights, usable, init_normals, *, floor=1.0 / 255.0, diffuse="lambertian",
                 roughness=0.0, alphas=LOBE_ALPHAS, scale=CAUCHY_SCALE, max_iter=MAX_ITER) -> tuple[PixelFit, np.ndarray, np.ndarray]:
    """Fit normal, albedo and non-negative lobe weights per pixel, by Cauchy IRLS (compiled).

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations (light intensities divided out).
    lights : (K, 3) float
        Unit light directions.
    usable : (K, P) bool
        Observations to fit (neither dark nor saturated).
    init_normals : (P, 3) or (S, P, 3) float
        Start normals, e.g. robust Lambertian; NaN rows or rows facing away
        start at the view axis. With S starts each pixel keeps the fit of least
        Cauchy loss at the smallest of their final scales.
    floor : float or (P,) float
        Lowest Cauchy scale (before ``scale``), the noise sd of each pixel.
    diffuse : str
        The diffuse model, one linear in albedo (``lambertian``, ``oren-nayar``, ``fujii``).
    roughness : float
        Its fixed roughness (sigma in radians or r).
    alphas : sequence of float
        GGX widths, one to four.
    scale : float
        Cauchy scale in robust residual standard deviations.
    max_iter : int

    Returns
    -------
    fit : PixelFit
        ``normals`` (P, 3), ``albedo`` (P,), ``residual`` (P,) RMS over the used
        observations, ``iterations``; ``valid`` where at least
        :data:`MIN_OBSERVATIONS` observations were usable.
    lobes : (P, J) float64
        The lobe weights (NaN where invalid).
    cauchy : (P,) float64
        The final Cauchy scale of each pixel (an observation whose residual is
        within it has weight above 1/2).

    References
    ----------
    .. [1] Walter, B., Marschner, S. R., Li, H., & Torrance, K. E. (2007). Microfacet
           models for refraction through rough surfaces. Eurographics Symposium on
           Rendering (EGSR 2007), 195-206.
    .. [2] Lawson, C. L., & Hanson, R. J. (1974). Solving Least Squares Problems.
           Prentice-Hall (non-negative least squares).
    .. [3] Holland, P. W., & Welsch, R. E. (1977). Robust regression using iteratively
           reweighted least-squares. Communications in Statistics - Theory and Methods,
           6(9), 813-827.
    .. [4] Kaufman, L. (1975). A variable projection method for solving separable
           nonlinear least squares problems. BIT Numerical Mathematics, 15(1), 49-57.

    Examples
    --------
    Three pixels of albedo 0.5 under 20 lights, two with GGX highlights, 0.2% noise:
    robust Lambertian leans toward the highlights; the lobe fit recovers the normals,
    the albedo and the lobe weights.

    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian_robust
    >>> from photostereo.estimate.specular import lobe_light
    >>> lights = synthetic.cone_lights(20, 45.0, seed=3)
    >>> truth = np.array([[0.2, 0.1, 0.97], [0.3, -0.1, 0.95], [-0.4, 0.2, 0.89]])
    >>> truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    >>> weights = np.array([[0.0, 0.03], [0.003, 0.0], [0.0, 0.0]])  # a broad, a narrow, no highlight
    >>> values = 0.5 * np.maximum(lights @ truth.T, 0.0) + lobe_light(truth, lights, weights)
    >>> values += np.random.default_rng(0).normal(0.0, 0.002, values.shape)
    >>> usable = np.ones(values.shape, bool)
    >>> start = fit_lambertian_robust(values, lights, usable)
    >>> def error_deg(normals):
    ...     return np.round(np.degrees(np.arccos(np.clip((normals * truth).sum(axis=1), -1, 1))), 2).tolist()
    >>> from photostereo.estimate.specular import fit_specular
    >>> fit, lobes, cauchy = fit_specular(values, lights, usable, start.normals, floor=0.002)
    >>> error_deg(start.normals), error_deg(fit.normals)
    ([2.88, 0.59, 0.11], [0.16, 0.14, 0.12])
    >>> np.round(fit.albedo, 3).tolist(), np.round(lobes, 3).tolist()
    ([0.5, 0.5, 0.5], [[0.0, 0.031], [0.003, 0.0], [0.0, 0.0]])
    """
    from photostereo.estimate import _specular_kernels as kernels
    from photostereo.estimate._kernels import MODEL_CODES

    obs, lights, use, start, floor, rough, alphas = _checked(intensities, lights, usable, init_normals, floor,
                                                            diffuse, roughness, alphas)
    num_pixels = obs.shape[1]
    normals = np.empty((num_pixels, 3))
    coef = np.empty((num_pixels, 1 + alphas.size))
    residual, cauchy, inliers, iterations = (np.empty(num_pixels), np.empty(num_pixels),
                                             np.empty(num_pixels, np.int64), np.empty(num_pixels, np.int64))
    kernels.fit_pixels(MODEL_CODES[diffuse], rough, np.ascontiguousarray(np.nan_to_num(obs.T)),
                       np.ascontiguousarray(use.T), lights, half_vectors(lights), alphas, start, floor,
                       float(scale), int(max_iter), normals, coef, residual, cauchy, inliers, iterations)
    return _pixel_fit(use, normals, coef, residual, iterations, inliers, diffuse, alphas, cauchy)


def _pixel_fit(use, normals, coef, residual, iterations, inliers, diffuse, alphas, cauchy):
    valid = use.sum(axis=0) >= MIN_OBSERVATIONS
    valid &= np.isfinite(normals).all(axis=1) & (coef[:, 0] > 0)
    nan = np.where(valid, 0.0, np.nan)
    fit = PixelFit(normals=normals + nan[:, None], albedo=coef[:, 0] + nan, valid=valid,
                   residual=residual + nan, iterations=iterations.astype(np.int32),
                   info={"model": f"{diffuse}+specular", "lobe_alphas": [float(a) for a in alphas],
                         "inliers_mean": float(inliers[valid].mean()) if valid.any() else 0.0})
    return fit, coef[:, 1:] + nan[:, None], cauchy + nan


def _columns_reference(diffuse, rough, normal, lights, alphas):
    """(K, C) model columns and (K, C, 2) tangent derivatives of one pixel, from reflectance."""
    shading = radiance_and_jacobian(diffuse, normal[None], lights, 1.0, rough)
    cols, dcols = [shading.value[:, 0]], [shading.d_normal[:, 0]]
    for alpha in alphas:
        value, d_normal = ggx_lobe_and_jacobian(normal[None], lights, alpha)
        cols.append(value[:, 0])
        dcols.append(d_normal[:, 0])
    return np.stack(cols, axis=1), np.stack(dcols, axis=1)


def _nnls_reference(cols, y, w):
    from scipy.optimize import nnls

    root = np.sqrt(w)
    coef, _ = nnls(cols * root[:, None], y * root)
    resid = cols @ coef - y
    return coef, float(np.sum(w * resid * resid))


def fit_specular_reference(intensities, lights, usable, init_normals, *, floor=1.0 / 255.0, diffuse="lambertian",
                           roughness=0.0, alphas=LOBE_ALPHAS, scale=CAUCHY_SCALE,
                           max_iter=MAX_ITER) -> tuple[PixelFit, np.ndarray, np.ndarray]:
    """:func:`fit_specular` pixel by pixel on the NumPy reflectance functions: slow, for the tests.

    The same iteration (Cauchy weights from the current residuals, one damped
    Kaufman Gauss-Newton step that must lower the weighted cost; three
    iterations from each distinct start, then on from the best) with SciPy's NNLS for
    the coefficients.

    Parameters
    ----------
    intensities, lights, usable, init_normals, floor, diffuse, roughness, alphas, scale, max_iter
        As :func:`fit_specular`.

    Returns
    -------
    fit : PixelFit
    lobes : (P, J) float64
    cauchy : (P,) float64
        As :func:`fit_specular`.

    References
    ----------
    .. [1] Walter, B., Marschner, S. R., Li, H., & Torrance, K. E. (2007). Microfacet
           models for refraction through rough surfaces. Eurographics Symposium on
           Rendering (EGSR 2007), 195-206.
    .. [2] Lawson, C. L., & Hanson, R. J. (1974). Solving Least Squares Problems.
           Prentice-Hall (non-negative least squares).
    .. [3] Holland, P. W., & Welsch, R. E. (1977). Robust regression using iteratively
           reweighted least-squares. Communications in Statistics - Theory and Methods,
           6(9), 813-827.
    .. [4] Kaufman, L. (1975). A variable projection method for solving separable
           nonlinear least squares problems. BIT Numerical Mathematics, 15(1), 49-57.

    Examples
    --------
    Two pixels with a narrow and a broad highlight, fitted by both from robust
    Lambertian (whose second normal is 2.5 degrees off):

    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian_robust
    >>> from photostereo.estimate.specular import fit_specular, fit_specular_reference, lobe_light
    >>> lights = synthetic.cone_lights(16, 45.0, seed=5)
    >>> truth = np.array([[0.3, -0.1, 0.95], [0.1, 0.2, 0.97]])
    >>> truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    >>> values = 0.5 * np.maximum(lights @ truth.T, 0.0) + lobe_light(truth, lights, np.array([[0.003, 0.0], [0.0, 0.03]]))
    >>> values += np.random.default_rng(1).normal(0.0, 0.002, values.shape)
    >>> usable = np.ones(values.shape, bool)
    >>> start = fit_lambertian_robust(values, lights, usable).normals
    >>> reference, lobes, _ = fit_specular_reference(values, lights, usable, start, floor=0.002)
    >>> compiled = fit_specular(values, lights, usable, start, floor=0.002)[0]
    >>> def error_deg(normals):
    ...     return np.round(np.degrees(np.arccos(np.clip((normals * truth).sum(axis=1), -1, 1))), 2).tolist()
    >>> error_deg(start), error_deg(reference.normals), error_deg(compiled.normals)
    ([0.09, 2.48], [0.27, 0.29], [0.27, 0.29])
    >>> np.round(lobes, 3).tolist()
    [[0.006, 0.0], [0.001, 0.027]]
    """
    obs, lights, use, start, floor, rough, alphas = _checked(intensities, lights, usable, init_normals, floor,
                                                            diffuse, roughness, alphas)
    num_pixels = obs.shape[1]
    normals = np.empty((num_pixels, 3))
    coef_all = np.empty((num_pixels, 1 + alphas.size))
    residual, cauchy = np.empty(num_pixels), np.empty(num_pixels)
    inliers, iterations = np.empty(num_pixels, np.int64), np.empty(num_pixels, np.int64)
    for p in range(num_pixels):
        y, light = obs[use[:, p], p], lights[use[:, p]]
        if y.size < 3:
            normals[p], coef_all[p], residual[p], cauchy[p], inliers[p], iterations[p] = np.nan, np.nan, np.nan, np.nan, 0, 0
            continue

        def residuals(cols, coef):
            r = cols @ coef - y
            return r, scale * max(MAD_TO_SD * np.median(np.abs(r)), floor[p])

        def iterate(n, cols, dcols, coef, lam, num_iter):
            for it in range(1, num_iter + 1):
                r, c = residuals(cols, coef)
                w = 1.0 / (1.0 + (r / c) ** 2)
                coef, cost = _nnls_reference(cols, y, w)
                r = cols @ coef - y
                jac = np.einsum("c,kcd->kd", coef, dcols)
                active = cols[:, coef > 0]
                wa = active * w[:, None]
                # Kaufman: the part of the Jacobian in the active columns' span is projected out.
                proj = jac - active @ np.linalg.solve(wa.T @ active, wa.T @ jac) if active.shape[1] else jac
                hess = proj.T @ (w[:, None] * proj)
                grad = jac.T @ (w * r)
                accepted, step = False, 0.0
                for _ in range(8):
                    damped = hess + np.diag(np.diag(hess) * lam + 1e-12)
                    delta = -np.linalg.solve(damped, grad)
                    step = float(np.linalg.norm(delta))
                    moved = retract(n[None], delta[None])[0]
                    trial_cols, trial_dcols = _columns_reference(diffuse, rough, moved, light, alphas)
                    trial_coef, trial = _nnls_reference(trial_cols, y, w)
                    if trial < cost and moved[2] > 0:
                        n, cols, dcols, coef = moved, trial_cols, trial_dcols, trial_coef
                        lam, accepted = max(lam / 3.0, 1e-9), True
                        break
                    lam = min(lam * 4.0, 1e9)
                if not accepted or step < 1e-5:
                    return [n, cols, dcols, coef, lam, it, True]
            return [n, cols, dcols, coef, lam, num_iter, False]

        fits, tried = [], []
        for n in start[:, p]:
            if any(n @ m > np.cos(np.radians(1.0)) for m in tried):
                continue
            tried.append(n)
            cols, dcols = _columns_reference(diffuse, rough, n, light, alphas)
            coef, _ = _nnls_reference(cols, y, np.ones(y.size))
            fits.append(iterate(n, cols, dcols, coef, 1e-3, max_iter if len(start) == 1 else min(3, max_iter)))
        # Continue from the start of least Cauchy loss at the smallest of the starts' scales.
        common = min(residuals(f[1], f[3])[1] for f in fits)
        best = min(fits, key=lambda f: np.sum(np.log1p((residuals(f[1], f[3])[0] / common) ** 2)))
        if not best[6]:
            done = best[5]
            best = iterate(*best[:5], max_iter - done)
            best[5] += done
        n, cols, _, coef, _, it, _ = best
        r, c = residuals(cols, coef)
        normals[p], coef_all[p], cauchy[p] = n, coef, c
        residual[p] = np.sqrt(np.mean(r * r))
        inliers[p], iterations[p] = int((1.0 / (1.0 + (r / c) ** 2) > 0.5).sum()), it
    return _pixel_fit(use, normals, coef_all, residual, iterations, inliers, diffuse, alphas, cauchy)


MAX_TURN_DEG = 20.0
"""A lobe fit that turns a pixel's normal further than this from its robust Lambertian
fit must also explain the light clearly better (:data:`MIN_RESIDUAL_GAIN`), or the pixel
falls back to the robust Lambertian fit."""

MIN_RESIDUAL_GAIN = 0.8
"""A turned pixel keeps its lobe fit only where its RMS residual is below this fraction
of the robust Lambertian's. Where the lobes fit little more than diffuse shading seen
through ``1 / (4 n.v)`` (the normal flipped toward the camera, the broad lobe mimicking
the cosine), the residual barely drops: on the DiLiGenT crops, with lobes of width 0.1
and 0.3, such pixels had a median ratio of 0.81-0.86 and errors 5 deg above robust
Lambertian, the well-fitted highlights 0.30-0.37. (T, t) = (20 deg, 0.8) was the
choice of 7 of the 10 leave-one-object-out folds (benchmarks/bench_specular.py); after the
kernel fix of :data:`LOBE_ALPHAS`'s note, the folds chose no fallback (0.12 deg better on
the crops' mean), but the rule is what keeps grazing pixels as good as robust Lambertian."""


def lobe_light(normals, lights, lobes, alphas=LOBE_ALPHAS) -> np.ndarray:
    """(K, P) float64 specular light ``sum_j w_j S_j`` of P pixels' (P, J) lobe weights.

    Parameters
    ----------
    normals : (P, 3) float
        NaN rows give 0.
    lights : (K, 3) float
    lobes : (P, J) float
        Lobe weights (NaN counts as 0).
    alphas : sequence of J floats
        The lobes' GGX widths (:data:`LOBE_ALPHAS` by default).

    Returns
    -------
    light : (K, P) float64

    References
    ----------
    .. [1] Walter, B., Marschner, S. R., Li, H., & Torrance, K. E. (2007). Microfacet
           models for refraction through rough surfaces. Eurographics Symposium on
           Rendering (EGSR 2007), 195-206.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.specular import lobe_light
    >>> normal = np.array([[0.0, 0.0, 1.0]])
    >>> lights = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> np.round(lobe_light(normal, lights, np.array([[0.0, 0.03]])), 4).tolist()
    [[0.0597], [0.0052]]
    """
    n = np.nan_to_num(normals)
    w = np.nan_to_num(lobes)
    return sum(w[:, j][None, :] * ggx_lobe(n, lights, alpha) for j, alpha in enumerate(alphas))


MIN_FLOOR = 1.0 / (65535.0 * np.sqrt(12.0))
"""Lowest Cauchy scale floor: the quantisation noise of a 16-bit image (no recorded
image has less), so that a noise-free fit is not reweighted on rounding alone."""


def noise_floor(intensities, usable, noise) -> np.ndarray:
    """(P,) float64 noise sd of each pixel: the noise model's mean variance over its usable observations.

    At least :data:`MIN_FLOOR`; 1/255 (8-bit quantisation) without a noise model.
    """
    if noise is None:
        return np.full(intensities.shape[1], 1.0 / 255.0)
    variance = np.where(usable, noise.variance(np.nan_to_num(intensities)), 0.0)
    return np.maximum(np.sqrt(variance.sum(axis=0) / np.maximum(usable.sum(axis=0), 1)), MIN_FLOOR)


def specular_starts(intensities, usable, lights, start: PixelFit) -> np.ndarray:
    """(3, P, 3) float64 start normals of the lobe fit.

    The robust Lambertian fit; the same on the rank-trimmed observations
    (:func:`photostereo.estimate.observations.rank_trim`, highlights and cast
    shadows mostly left out); and the half vector of each pixel's brightest usable
    observation, where a mirror-like highlight puts the normal. The Cauchy fit
    has local minima where a broad highlight covers many lights (DiLiGenT cow:
    from the robust Lambertian start alone its error was 31.5 deg, from the true
    normals 9.9 deg).

    References
    ----------
    .. [1] Blinn, J. F. (1977). Models of light reflection for computer synthesized
           pictures. SIGGRAPH '77, 192-198 (the half vector).
    .. [2] The observation trimming of the README, section "Using it" (``--trim``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian_robust
    >>> from photostereo.estimate.specular import specular_starts
    >>> lights = synthetic.cone_lights(20, 45.0, seed=3)
    >>> y = 0.5 * np.maximum(lights @ np.array([[0.0, 0.0, 1.0]]).T, 0.0)
    >>> usable = np.ones(y.shape, bool)
    >>> starts = specular_starts(y, usable, lights, fit_lambertian_robust(y, lights, usable))
    >>> starts.shape, (np.round(starts[0, 0], 3) + 0.0).tolist()  # + 0.0: no sign on a rounded 0
    ((3, 1, 3), [0.0, 0.0, 1.0])
    """
    from photostereo.estimate.lambertian import fit_lambertian_robust
    from photostereo.estimate.observations import DEFAULT_TRIM, rank_trim

    trimmed = fit_lambertian_robust(intensities, lights, rank_trim(intensities, usable, DEFAULT_TRIM))
    brightest = np.argmax(np.where(usable, np.nan_to_num(intensities, nan=-1.0), -1.0), axis=0)
    return np.stack([start.normals, trimmed.normals, half_vectors(lights)[brightest]])


def fit_diffuse_specular(intensities, usable, lights, start: PixelFit, model: str, *, noise=None,
                         alphas=LOBE_ALPHAS, scale=CAUCHY_SCALE, max_iter=MAX_ITER, max_turn_deg=MAX_TURN_DEG,
                         min_gain=MIN_RESIDUAL_GAIN, roughness_evidence: bool = True,
                         brightest_intensity: float = 1.0) -> PixelFit:
    """The diffuse + specular model ``model`` over P pixels, from a robust Lambertian fit.

    Parameters
    ----------
    intensities : (K, P) float
    usable : (K, P) bool
    lights : (K, 3) float
    start : PixelFit
        The robust Lambertian fit: the start, and the fallback of unsupported pixels.
    model : str
        One of :data:`SPECULAR_MODELS`.
    noise : photostereo.noise.NoiseModel, optional
        Sets each pixel's Cauchy scale floor (1/255 without it).
    alphas, scale, max_iter :
        As :func:`fit_specular`.
    max_turn_deg, min_gain, brightest_intensity : float
        The fallback rule (:func:`unsupported_pixels`).
    roughness_evidence : bool
        The rough diffuse models, given ``noise``: keep the roughness fitted on
        the diffuse light only where it is evidence of roughness against the
        Lambertian diffuse part on the same light
        (:func:`photostereo.estimate.select.scene_roughness_evidence`); else the
        roughness is 0 and the fit is the Lambertian + specular one, its limit
        (``info["roughness_evidence"]`` says which and why).

    Returns
    -------
    fit : PixelFit
        ``specular`` (P, J) the lobe weights; ``roughness`` the diffuse model's
        scene roughness (rough models); ``info["specular"]`` the lobe widths,
        the Cauchy scale and the pixels that fell back to the start.

    References
    ----------
    .. [1] Walter, B., Marschner, S. R., Li, H., & Torrance, K. E. (2007). Microfacet
           models for refraction through rough surfaces. Eurographics Symposium on
           Rendering (EGSR 2007), 195-206.
    .. [2] Lawson, C. L., & Hanson, R. J. (1974). Solving Least Squares Problems.
           Prentice-Hall (non-negative least squares).
    .. [3] Holland, P. W., & Welsch, R. E. (1977). Robust regression using iteratively
           reweighted least-squares. Communications in Statistics - Theory and Methods,
           6(9), 813-827.
    .. [4] Kaufman, L. (1975). A variable projection method for solving separable
           nonlinear least squares problems. BIT Numerical Mathematics, 15(1), 49-57.
    .. [5] The diffuse + specular models of the README, section "Using it"
           (``--model lambertian+specular``).

    Examples
    --------
    The pixels of :func:`fit_specular`'s example (the two with highlights shown):

    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian_robust
    >>> from photostereo.estimate.specular import lobe_light
    >>> lights = synthetic.cone_lights(20, 45.0, seed=3)
    >>> truth = np.array([[0.2, 0.1, 0.97], [0.3, -0.1, 0.95], [-0.4, 0.2, 0.89]])
    >>> truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    >>> weights = np.array([[0.0, 0.03], [0.003, 0.0], [0.0, 0.0]])  # a broad, a narrow, no highlight
    >>> values = 0.5 * np.maximum(lights @ truth.T, 0.0) + lobe_light(truth, lights, weights)
    >>> values += np.random.default_rng(0).normal(0.0, 0.002, values.shape)
    >>> usable = np.ones(values.shape, bool)
    >>> start = fit_lambertian_robust(values, lights, usable)
    >>> def error_deg(normals):
    ...     return np.round(np.degrees(np.arccos(np.clip((normals * truth).sum(axis=1), -1, 1))), 2).tolist()
    >>> from photostereo.estimate.specular import fit_diffuse_specular
    >>> from photostereo.noise import NoiseModel
    >>> fit = fit_diffuse_specular(values, usable, lights, start, "lambertian+specular",
    ...                            noise=NoiseModel(0.002 ** 2, 0.0))
    >>> error_deg(fit.normals)[:2], np.round(fit.specular[:2], 3).tolist(), fit.info["model"]
    ([0.16, 0.14], [[0.0, 0.031], [0.003, 0.0]], 'lambertian+specular')
    """
    if model not in DIFFUSE_MODELS:
        raise PhotostereoError(f"model: {model!r} is not one of {', '.join(SPECULAR_MODELS)}")
    if len(lights) < MIN_OBSERVATIONS:
        raise PhotostereoError(f"lights: {model} needs at least {MIN_OBSERVATIONS} lights (normal, albedo and "
                               f"{len(LOBE_ALPHAS)} lobe weights), got {len(lights)}")
    diffuse = DIFFUSE_MODELS[model]
    floor = noise_floor(intensities, usable, noise)
    options = {"floor": floor, "alphas": alphas, "scale": scale, "max_iter": max_iter}
    starts = specular_starts(intensities, usable, lights, start)
    fit, lobes, cauchy = fit_specular(intensities, lights, usable, starts, **options)
    roughness = None
    if diffuse != "lambertian":
        from photostereo.estimate.oren_nayar import fit_oren_nayar

        # The roughness from the light that is diffuse: the lobes taken off, the outliers left out.
        diffuse_light = np.asarray(intensities, np.float64) - lobe_light(fit.normals, lights, lobes, alphas)
        predicted = fit.albedo[None, :] * np.maximum(lights @ np.nan_to_num(fit.normals).T, 0.0)
        inliers = usable & fit.valid[None, :] & (np.abs(diffuse_light - predicted) < cauchy[None, :])
        rough = fit_oren_nayar(diffuse_light, lights, inliers, np.nan_to_num(fit.normals),
                               np.nan_to_num(fit.albedo), model=diffuse, roughness_mode="scene")
        roughness = float(rough.info["roughness"])
        evidence = None
        if roughness_evidence and noise is not None and roughness > 0.0:
            from photostereo.estimate.select import scene_roughness_evidence

            evidence = scene_roughness_evidence(diffuse_light, inliers, lights, fit, rough, diffuse, noise)
            if not evidence["admitted"]:
                roughness = 0.0
        if roughness > 0.0:
            fit, lobes, cauchy = fit_specular(intensities, lights, usable,
                                              np.where(fit.valid[:, None], fit.normals, start.normals),
                                              diffuse=diffuse, roughness=roughness, **options)
        if evidence is not None:
            fit.info["roughness_evidence"] = evidence
    fallback = unsupported_pixels(fit, start, max_turn_deg, min_gain, brightest_intensity)
    fit.normals[fallback] = start.normals[fallback]
    fit.albedo[fallback] = start.albedo[fallback]
    fit.residual[fallback] = start.residual[fallback]
    lobes[fallback] = 0.0
    fit.valid = (fit.valid | fallback) & start.valid
    fit.specular = lobes
    if roughness is not None:
        fit.roughness = np.where(fit.valid, roughness, np.nan)
        fit.info.update(roughness=roughness, roughness_unit="sigma_rad" if diffuse == "oren-nayar" else "r")
    fit.info.update(model=model, specular={
        "lobe_alphas": [float(a) for a in alphas], "cauchy_scale": float(scale),
        "scale_floor_median": float(np.median(floor)) if floor.size else 0.0,
        "fallback_pixels": int(fallback.sum()),
        "lobe_pixels": int((fit.valid & (np.nansum(lobes, axis=1) > 0)).sum())})
    return fit


NEGATIVE_ALBEDO_SHARE_WARNED = 0.01
"""The share of the valid pixels with a channel clamped by :func:`clamp_diffuse_albedo` from
which it warns. Default-model runs on the DiLiGenT crops: cow 12,967 of 26,260 (49%, blue),
harvest 14,103 of 54,105 (26%), goblet 2.3%, reading 1.7%, cat 10 pixels, ball none."""


def clamp_diffuse_albedo(albedo: np.ndarray, model: str) -> dict:
    """Set to 0, in place, the per-channel diffuse albedos below 0, and count them.

    The lobes are fitted on the grey observations and their light, the light's
    colour, is taken off every channel before its diffuse albedo is fitted. Where
    the highlights are coloured (a metal, metallic paint: the DiLiGenT cow's
    highlights are about (1.16, 0.95, 0.52) of the light's colour per channel), a
    channel darker than the grey lobe light is left with less than nothing, and
    its least-squares albedo comes out below 0; 0 is the non-negative least-squares
    albedo of that channel, what it can be. The normals are not affected.

    Parameters
    ----------
    albedo : (P, C) float
        Per-channel diffuse albedo (NaN where invalid), modified in place.
    model : str
        The diffuse + specular model, for the warning.

    Returns
    -------
    record : dict
        ``pixels``: how many have a channel clamped, ``channels``: how many per
        channel (C ints), ``valid_pixels``: of how many with a finite albedo.

    Warns
    -----
    PhotostereoWarning
        Where more than :data:`NEGATIVE_ALBEDO_SHARE_WARNED` of the valid pixels are clamped.

    References
    ----------
    .. [1] Shafer, S. A. (1985). Using color to separate reflection components. Color
           Research & Application, 10(4), 210-218 (the dichromatic model: a dielectric's
           highlights are the light's colour, a metal's are not).
    .. [2] Lawson, C. L., & Hanson, R. J. (1974). Solving Least Squares Problems.
           Prentice-Hall (non-negative least squares).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.specular import clamp_diffuse_albedo
    >>> albedo = np.full((200, 3), 0.3)
    >>> albedo[0] = 0.5, 0.4, -0.01
    >>> albedo[1] = np.nan
    >>> record = clamp_diffuse_albedo(albedo, "lambertian+specular")  # 1 of 199: no warning
    >>> albedo[0].tolist(), record
    ([0.5, 0.4, 0.0], {'pixels': 1, 'channels': [0, 0, 1], 'valid_pixels': 199})
    """
    below = albedo < 0.0  # NaN compares False
    pixels, valid = int(below.any(axis=1).sum()), int(np.isfinite(albedo).all(axis=1).sum())
    albedo[below] = 0.0
    if pixels > NEGATIVE_ALBEDO_SHARE_WARNED * max(valid, 1):
        warnings.warn(f"{model}: {pixels} of {valid} pixels ({pixels / max(valid, 1):.1%}) have a channel whose "
                      "diffuse albedo came out below 0 once the highlights, taken to be the light's colour, were "
                      "taken off; it is set to 0. Their highlights are coloured (a metal or metallic paint?): "
                      "those albedos are too low, the normals are not affected", PhotostereoWarning, stacklevel=4)
    return {"pixels": pixels, "channels": below.sum(axis=0).tolist(), "valid_pixels": valid}


def unsupported_pixels(fit: PixelFit, start: PixelFit, max_turn_deg=MAX_TURN_DEG,
                       min_gain=MIN_RESIDUAL_GAIN, brightest_intensity: float = 1.0) -> np.ndarray:
    """Pixels whose lobe fit the data do not support: they fall back to robust Lambertian.

    Parameters
    ----------
    fit : PixelFit
        The lobe fit of P pixels.
    start : PixelFit
        Their robust Lambertian fit.
    max_turn_deg, min_gain : float
        A pixel whose normal turned further than ``max_turn_deg`` from ``start``
        is unsupported unless its RMS residual is below ``min_gain`` times
        ``start``'s (:data:`MAX_TURN_DEG`, :data:`MIN_RESIDUAL_GAIN`); so is a
        pixel valid in ``start`` but not in ``fit``, or whose diffuse albedo
        times ``brightest_intensity`` the lobes left below
        :data:`photostereo.estimate.LOW_SIGNAL_ALBEDO`.
    brightest_intensity : float
        The largest light intensity divided out of the images
        (``stack.light_intensities.max()``): times it the albedo is the raw diffuse
        reading, in full scale's units, whatever units the intensities are given in
        (the albedo alone against 1/255 made intensities of 10 for 1 send every
        pixel under diffuse albedo 0.04 back to robust Lambertian).

    Returns
    -------
    unsupported : (P,) bool

    References
    ----------
    .. [1] The diffuse + specular models of the README, section "Using it", and
           benchmarks/bench_specular.py (the leave-one-object-out choice of
           :data:`MAX_TURN_DEG` and :data:`MIN_RESIDUAL_GAIN`).

    Examples
    --------
    Three lobe fits against their robust Lambertian fits: one turned 30 degrees whose
    residual barely fell, one turned as far whose residual halved, one not turned.

    >>> import numpy as np
    >>> from photostereo.estimate._result import PixelFit
    >>> from photostereo.estimate.specular import unsupported_pixels
    >>> tilted = [np.sin(np.radians(30.0)), 0.0, np.cos(np.radians(30.0))]
    >>> start = PixelFit(normals=np.array([[0.0, 0.0, 1.0]] * 3), albedo=np.full(3, 0.5),
    ...                  valid=np.ones(3, bool), residual=np.full(3, 0.01))
    >>> fit = PixelFit(normals=np.array([tilted, tilted, [0.0, 0.0, 1.0]]), albedo=np.full(3, 0.5),
    ...                valid=np.ones(3, bool), residual=np.array([0.009, 0.005, 0.009]))
    >>> unsupported_pixels(fit, start).tolist()
    [True, False, False]
    """
    cos = np.einsum("pc,pc->p", np.nan_to_num(fit.normals), np.nan_to_num(start.normals))
    turned = cos < np.cos(np.radians(max_turn_deg))
    from photostereo.estimate import LOW_SIGNAL_ALBEDO

    with np.errstate(invalid="ignore"):
        gained = fit.residual < min_gain * start.residual
        # the lobes took all the light: no diffuse shading left
        unlit = ~(fit.albedo * brightest_intensity >= LOW_SIGNAL_ALBEDO)
    return start.valid & (~fit.valid | unlit | (turned & ~gained))
