"""Which observations a fit uses: robust Lambertian's shadow rule, per-pixel rank trimming.

On real captures the observations that break a diffuse model sit at the two ends
of each pixel's intensity ranking: the brightest carry specular highlights and
interreflections, the darkest cast shadows and the noise floor. Dropping a fixed
fraction of each end, per pixel, removes most of them without any model of them;
what is left is fitted by whichever diffuse model was asked for.
"""

from __future__ import annotations

import numpy as np

from photostereo.conventions import check_array, check_option
from photostereo.errors import PhotostereoError

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "DARK_OF_BRIGHTEST", "DEFAULT_TRIM", "MIN_KEPT", "LOSSES", "LOSS_TUNING", "quantisation_dark",
    "unshadowed", "MIN_MEASURED_LIGHTS", "stack_unshadowed", "check_trim", "rank_trim", "rank_trim_reference",
    "robust_weights", "fit_robust", "observation_counts",
]

DARK_OF_BRIGHTEST = 1.0 / 512.0
"""Robust Lambertian calls an observation dark (shadowed, or lost in the noise floor) when
it is at most this fraction of its pixel's brightest unsaturated observation, or within one
quantisation step of black (:func:`unshadowed`). Relative to the pixel, not to full scale, so
that the exposure does not decide it: on a noise-free 16-bit render scaled by 0.5 and 0.25 the
worst pixel moved 5.1 deg under the old rule (1/255 of full scale) and 0.007 deg under this one.
On the ten DiLiGenT crops (8-bit, where one step is the old 1/255) the fractions 0, 1/1024,
1/512, 1/255, 1/128 and 1/32 moved reading from 19.42 deg to 19.42, 19.42, 19.44, 19.47,
19.57 and 20.48 deg and every other crop by at most 0.001 deg up to 1/128: 1/512 is the
largest of these that keeps every crop within 0.02 deg of the old rule. (The 16-bit ball goes from
2.74 to 2.86 deg at any fraction: its floor is now one step, not 1/255 of full scale.)"""

DEFAULT_TRIM = (0.1, 0.5)
"""(darkest, brightest) fractions dropped per pixel, chosen by leave-one-object-out
over the ten DiLiGenT crops (benchmarks/bench_trimming.py; grid darkest 0-0.3,
brightest 0-0.6): nine of the ten held-out choices were (0.1, 0.5) and one
(0.1, 0.4); robust Lambertian's crop mean went from 15.27 deg to 11.39 deg held
out (11.20 deg when tuned on all ten), better on every crop."""

MIN_KEPT = 3
"""A pixel keeps at least this many observations (a normal has three unknowns):
where trimming would leave fewer, the pixel keeps all its usable observations."""


try:  # the compiled count; NumPy's sum is its reference and fallback
    from photostereo.estimate import _lambertian_kernels as _kernels
except ImportError:  # numba missing
    _kernels = None


def observation_counts(flags: np.ndarray) -> np.ndarray:
    """How many observations of each pixel are flagged: ``flags.sum(axis=0)``, compiled and in
    parallel where numba is present and the flags are C-contiguous (0.24 against 2.8 ms on the
    DiLiGenT cat's 96 x 45,200).

    Parameters
    ----------
    flags : (K, P) bool, or weights (any dtype: then NumPy's sum)

    Returns
    -------
    counts : (P,) int64 (the sum's dtype for weights)

    References
    ----------
    .. [1] The shapes of the README, section "Notation and conventions" (K lights, P
           masked pixels).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.observations import observation_counts
    >>> observation_counts(np.array([[True, False, True], [True, True, False]])).tolist()
    [2, 1, 1]
    """
    if _kernels is None or flags.dtype != np.bool_ or flags.ndim != 2 or not flags.flags.c_contiguous:
        return flags.sum(axis=0)
    counts = np.empty(flags.shape[1], dtype=np.int64)
    _kernels.column_counts(flags, counts)
    return counts


def quantisation_dark(stack) -> np.ndarray:
    """(K, P) bool over the mask: the stack's dark flags, less those that only the loader's
    full-scale rule set (brightest raw channel at most :data:`photostereo.io.DARK_FRACTION`
    of full scale but more than one quantisation step above black).

    For 8-bit images the two rules are one (1/255 of full scale is one step), so the
    flags are kept as they are; 16-bit and float values are recovered from the images and
    the light intensities divided out (float images have no step: only 0 stays dark).

    Parameters
    ----------
    stack : ImageStack
        Or a band of one (its ``dark``, ``mask``, ``images``, ``bit_depth`` and
        ``light_intensities``).

    Returns
    -------
    quantised_dark : (K, P) bool
        P = the mask's pixel count.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] The robust Lambertian model of the README, section "Using it" (``lambertian-robust``
           leaves out dark, saturated and self-shadowed observations).

    Examples
    --------
    A 16-bit sphere lit from 60 degrees: of the loader's dark flags, the few more than
    one step above black are dropped.

    >>> from photostereo import synthetic
    >>> from photostereo.estimate.observations import quantisation_dark
    >>> stack = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6, polar_deg=60.0)).to_stack()
    >>> dark = quantisation_dark(stack)
    >>> dark.shape, int(stack.dark[:, stack.mask].sum()), int(dark.sum())
    ((6, 164), 252, 248)
    """
    from photostereo.io import DARK_FRACTION

    dark = stack.dark[:, stack.mask]
    if stack.bit_depth <= 8:
        return dark
    step = 1.0 / (2.0 ** stack.bit_depth - 1.0) if stack.bit_depth <= 16 else 0.0
    raw = (stack.images[:, stack.mask, :] * stack.light_intensities[:, None, :].astype(np.float32)).max(axis=2)
    # slack of half a step (or a part in 1e6): the division by the intensities is rounded in float32
    only_full_scale = (raw > 1.5 * step) & (raw <= DARK_FRACTION * (1.0 + 1e-6))
    return dark & ~only_full_scale


def unshadowed(intensities: np.ndarray, saturated: np.ndarray, quantised_dark: np.ndarray,
               fraction: float = DARK_OF_BRIGHTEST) -> np.ndarray:
    """Robust Lambertian's usable observations: finite, unsaturated, and lit.

    An observation is dark when it is at most ``fraction`` of the brightest finite,
    unsaturated observation of its pixel, or ``quantised_dark``. Scaling the
    images scales both sides, so the set does not depend on the exposure.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations.
    saturated : (K, P) bool
        Observations at the sensor's maximum.
    quantised_dark : (K, P) bool
        The stack's dark flags within one quantisation step of black (:func:`quantisation_dark`).
    fraction : float
        :data:`DARK_OF_BRIGHTEST` by default.

    Returns
    -------
    usable : (K, P) bool

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] The robust Lambertian model of the README, section "Using it" (``lambertian-robust``
           leaves out dark, saturated and self-shadowed observations).

    Examples
    --------
    Two pixels of four lights; the first pixel's last observation is saturated, so its
    brightest is 0.5 and 0.001 is above 0.5 / 512; the second pixel's 0.001 is not above
    0.8 / 512.

    >>> import numpy as np
    >>> from photostereo.estimate.observations import unshadowed
    >>> values = np.array([[0.0, 0.8], [0.001, 0.4], [0.5, 0.001], [1.0, 0.2]])
    >>> saturated = np.array([[False, False], [False, False], [False, False], [True, False]])
    >>> unshadowed(values, saturated, np.zeros((4, 2), bool)).astype(int).tolist()
    [[0, 1], [1, 1], [1, 0], [0, 1]]
    """
    dims: dict = {}
    values = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    saturated = check_array("saturated", saturated, ("K", "P"), dtype_kind="b", dims=dims)
    quantised_dark = check_array("quantised_dark", quantised_dark, ("K", "P"), dtype_kind="b", dims=dims)
    candidate = np.isfinite(values) & ~saturated
    brightest = np.where(candidate, values, -np.inf).max(axis=0, initial=-np.inf)
    return candidate & ~quantised_dark & (values > fraction * brightest[None, :])


MIN_MEASURED_LIGHTS = 4
"""Fewer lights than this (3, the normal's unknowns) leave every fit exact: no residual can tell
a shadow's noise from light, so :func:`stack_unshadowed` keeps the loader's fixed dark rule."""


def stack_unshadowed(stack, intensities: np.ndarray) -> np.ndarray:
    """:func:`unshadowed` for a stack (or a band of one) whose masked grey values are
    ``intensities`` (K, P): the set robust Lambertian fits.

    Under fewer than :data:`MIN_MEASURED_LIGHTS` lights the stack's own dark flags stay
    whole (1/255 of full scale, as the rough models fall back on them,
    :meth:`photostereo.noise.NoiseModel.usable`), not only those within a quantisation step:
    with 3 observations the fit reproduces each exactly, so a shadow's noise above
    1/512 of the pixel's brightest was fitted as light. On a 48x48 sphere under 3 lights
    at 45 deg (noise 0.001) that kept 104 pixels lit by only 1 or 2 lights, 13.3 deg off
    on average (35.6 at worst); now none, for 9 of the 878 pixels lit by all three (grazing
    light read under 1/255; 45 at a quarter of the exposure), which are left invalid. Noise
    above the fixed level still passes (sd 0.01: 173 such pixels, as the rough models keep).

    Parameters
    ----------
    stack : ImageStack
        Or a band of one.
    intensities : (K, P) float
        Grey observations over the mask.

    Returns
    -------
    usable : (K, P) bool

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] The robust Lambertian model of the README, section "Using it" (``lambertian-robust``
           leaves out dark, saturated and self-shadowed observations).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.observations import stack_unshadowed
    >>> stack = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6, polar_deg=60.0)).to_stack()
    >>> grey = stack.images[:, stack.mask, :].mean(axis=2)
    >>> usable = stack_unshadowed(stack, grey)
    >>> int(usable.sum()), usable.size
    (736, 984)
    """
    dark = stack.dark[:, stack.mask] if stack.num_lights < MIN_MEASURED_LIGHTS else quantisation_dark(stack)
    return unshadowed(intensities, stack.saturated[:, stack.mask], dark)


def check_trim(trim) -> tuple[float, float]:
    """Validate ``(darkest, brightest)`` fractions: each in [0, 1), together below 1.

    References
    ----------
    .. [1] The observation trimming of the README, section "Using it" (``--trim``), and
           BENCHMARKS.md (``bench_trimming``).

    Examples
    --------
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.estimate.observations import check_trim
    >>> check_trim((0.1, 0.5))
    (0.1, 0.5)
    >>> try:
    ...     check_trim((0.6, 0.5))
    ... except PhotostereoError as error:
    ...     print(error)
    trim: fractions must lie in [0, 1) and sum below 1, got 0.6 and 0.5
    """
    try:
        dark, bright = (float(v) for v in trim)
    except (TypeError, ValueError):
        raise PhotostereoError(f"trim: expected two fractions (darkest, brightest), got {trim!r}") from None
    if not (0.0 <= dark < 1.0 and 0.0 <= bright < 1.0 and dark + bright < 1.0):
        raise PhotostereoError(f"trim: fractions must lie in [0, 1) and sum below 1, got {dark:g} and {bright:g}")
    return dark, bright


def rank_trim(intensities: np.ndarray, usable: np.ndarray, trim=DEFAULT_TRIM) -> np.ndarray:
    """Drop each pixel's darkest and brightest usable observations.

    Of the n usable observations of a pixel, the ``floor(darkest * n)`` darkest
    and the ``floor(brightest * n)`` brightest are dropped (ties broken by light
    order). A pixel left with fewer than :data:`MIN_KEPT` keeps all n.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations.
    usable : (K, P) bool
        Observations neither dark nor saturated.
    trim : (float, float)
        Fractions of the darkest and brightest usable observations to drop;
        :data:`DEFAULT_TRIM` by default.

    Returns
    -------
    kept : (K, P) bool
        A subset of ``usable``.

    References
    ----------
    .. [1] The observation trimming of the README, section "Using it" (``--trim``), and
           BENCHMARKS.md (``bench_trimming``).

    Examples
    --------
    >>> import numpy as np
    >>> values = np.array([[0.1], [0.5], [0.9], [0.3], [0.7], [0.2], [0.6], [0.8], [0.4], [1.0]])
    >>> rank_trim(values, np.ones_like(values, bool), (0.1, 0.5))[:, 0].astype(int)
    array([0, 1, 0, 1, 0, 1, 0, 0, 1, 0])
    """
    dims: dict = {}
    values = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    usable = check_array("usable", usable, ("K", "P"), dtype_kind="b", dims=dims)
    dark, bright = check_trim(trim)
    # Rank of each observation among its pixel's usable ones (unusable sort last).
    order = np.argsort(np.where(usable, values, np.inf), axis=0, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.broadcast_to(np.arange(values.shape[0])[:, None], order.shape), axis=0)
    count = usable.sum(axis=0)
    low = np.floor(dark * count).astype(np.int64)
    high = count - np.floor(bright * count).astype(np.int64)
    kept = usable & (rank >= low) & (rank < high)
    too_few = high - low < MIN_KEPT
    kept[:, too_few] = usable[:, too_few]
    return kept


def rank_trim_reference(intensities: np.ndarray, usable: np.ndarray, trim=DEFAULT_TRIM) -> np.ndarray:
    """:func:`rank_trim` pixel by pixel in plain Python: slow, for the tests.

    References
    ----------
    .. [1] The observation trimming of the README, section "Using it" (``--trim``), and
           BENCHMARKS.md (``bench_trimming``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.observations import rank_trim, rank_trim_reference
    >>> rng = np.random.default_rng(0)
    >>> intensities, usable = rng.random((20, 50)), rng.random((20, 50)) > 0.2
    >>> bool((rank_trim_reference(intensities, usable, (0.1, 0.5)) == rank_trim(intensities, usable, (0.1, 0.5))).all())
    True
    """
    dark, bright = check_trim(trim)
    kept = np.zeros(usable.shape, dtype=bool)
    for pixel in range(usable.shape[1]):
        lights = [k for k in range(usable.shape[0]) if usable[k, pixel]]
        lights.sort(key=lambda k: intensities[k, pixel])  # stable: ties stay in light order
        n = len(lights)
        low, high = int(np.floor(dark * n)), n - int(np.floor(bright * n))
        for k in (lights if high - low < MIN_KEPT else lights[low:high]):
            kept[k, pixel] = True
    return kept


LOSSES = ("l2", "cauchy", "tukey")
"""Losses of the per-pixel fits: least squares, or a robust loss by iteratively
reweighted least squares (:func:`fit_robust`). The default everywhere is ``"l2"``.
Robust Lambertian's mean over the ten DiLiGenT crops is 15.35 deg with l2, 14.67 with
Cauchy and 14.95 with Tukey (Cauchy better on 8 of 10, but cow 29.55 -> 31.61 and pot2
15.88 -> 15.98 deg); UW gray 4.65, 4.14 and 5.05 deg; at 3-10x the time of the l2 fit. On a
sigma = 0.4 Oren-Nayar sphere with 10% of observations +0.3 (24 lights, 0.5% noise) the
Oren-Nayar fit gets 17.0, 9.3 and 3.3 deg. Since the loss costs accuracy on some real
objects and several times the time, it is an option (``--loss``), not the default."""

LOSS_TUNING = {"cauchy": 2.3849, "tukey": 4.6851}
"""Tuning constants ``c`` in noise standard deviations: each loss's 95% asymptotic
efficiency under Gaussian noise (Holland and Welsch 1977)."""

ROBUST_ITERATIONS = 5
"""At most this many reweighted fits; they stop earlier once no weight moves by more
than :data:`WEIGHT_TOLERANCE`."""

WEIGHT_TOLERANCE = 0.01


def robust_weights(standardised: np.ndarray, loss: str) -> np.ndarray:
    """IRLS weights ``psi(u) / u`` of residuals in units of their noise standard deviation.

    ``cauchy``: ``1 / (1 + (u / c)^2)``; ``tukey``: ``(1 - (u / c)^2)^2`` inside ``|u| < c``,
    0 outside; ``l2``: 1. ``c`` is :data:`LOSS_TUNING`.

    Parameters
    ----------
    standardised : (K, P) float
        Residuals divided by the noise standard deviation.
    loss : str
        One of :data:`LOSSES`.

    Returns
    -------
    weights : (K, P) float64 in [0, 1]

    References
    ----------
    .. [1] Holland, P. W., & Welsch, R. E. (1977). Robust regression using iteratively
           reweighted least-squares. Communications in Statistics - Theory and Methods,
           6(9), 813-827.
    .. [2] Huber, P. J. (1981). Robust Statistics. Wiley (the Cauchy and Tukey losses and
           their tuning constants).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.observations import robust_weights
    >>> residuals = np.array([[0.0, 2.0, 5.0]])  # noise standard deviations
    >>> np.round(robust_weights(residuals, "cauchy"), 3).tolist(), np.round(robust_weights(residuals, "tukey"), 3).tolist()
    ([[1.0, 0.587, 0.185]], [[1.0, 0.669, 0.0]])
    """
    check_option("loss", loss, LOSSES)
    u = np.asarray(standardised, dtype=np.float64)
    if loss == "l2":
        return np.ones(u.shape)
    ratio2 = (u / LOSS_TUNING[loss]) ** 2
    if loss == "cauchy":
        return 1.0 / (1.0 + ratio2)
    return np.where(ratio2 < 1.0, (1.0 - ratio2) ** 2, 0.0)


def fit_robust(intensities, lights, usable, start, model: str, noise, loss: str, **fit_options):
    """A robust fit of ``model`` by iteratively reweighted least squares from a least-squares one.

    Each round takes the residuals of the current fit in units of the noise model's
    standard deviation at the predicted value, ``u = (I - f) / sd(f)``, weights the
    observations by :func:`robust_weights` and fits again by Levenberg-Marquardt
    (:func:`photostereo.estimate.oren_nayar.fit_oren_nayar`, its ``"lambertian"``
    model for robust Lambertian; a shared roughness is fitted again from its current
    value). A pixel left with fewer than 3 observations of non-zero weight keeps
    them all at weight 1.

    Parameters
    ----------
    intensities : (K, P) float
    lights : (K, 3) float
    usable : (K, P) bool
        The observations the least-squares fit used.
    start : PixelFit
        The least-squares fit (normals, albedo, roughness).
    model : str
        ``"lambertian-robust"`` or a rough model.
    noise : photostereo.noise.NoiseModel
        The stack's noise model: the scale of the residuals.
    loss : str
        One of :data:`LOSSES` other than ``"l2"``.
    **fit_options
        ``roughness_mode``, ``regions``, ``roughness_init``, ``roughness_fixed``,
        ``noise_variance``, ``max_iter`` as for ``fit_oren_nayar``.

    Returns
    -------
    fit : PixelFit
        ``residual`` is the unweighted RMS over the usable observations;
        ``info["loss"]`` holds the loss, its ``c``, the rounds and the mean weight.
    weights : (K, P) float64
        The weights of the last round (0 where not usable).

    References
    ----------
    .. [1] Holland, P. W., & Welsch, R. E. (1977). Robust regression using iteratively
           reweighted least-squares. Communications in Statistics - Theory and Methods,
           6(9), 813-827.
    .. [2] Huber, P. J. (1981). Robust Statistics. Wiley (the Cauchy and Tukey losses and
           their tuning constants).

    Examples
    --------
    Two matte pixels of albedo 0.5 under 12 lights, each with a +0.3 highlight on the
    first light: least squares leans 8-9 degrees toward it, the Cauchy loss gives it
    almost no weight and recovers the normals.

    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian_robust
    >>> from photostereo.estimate.observations import fit_robust
    >>> from photostereo.noise import NoiseModel
    >>> lights = synthetic.cone_lights(12, 40.0, seed=1)
    >>> truth = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> values = 0.5 * np.maximum(lights @ truth.T, 0.0)
    >>> values[0] += 0.3
    >>> usable = np.ones(values.shape, bool)
    >>> start = fit_lambertian_robust(values, lights, usable)
    >>> fit, weights = fit_robust(values, lights, usable, start, "lambertian-robust",
    ...                           NoiseModel(0.004 ** 2, 0.0), "cauchy")
    >>> def error_deg(normals):
    ...     return np.round(np.degrees(np.arccos(np.clip((normals * truth).sum(axis=1), -1, 1))), 2).tolist()
    >>> error_deg(start.normals), error_deg(fit.normals), np.round(weights[0], 3).tolist()
    ([8.39, 8.78], [0.01, 0.01], [0.001, 0.001])
    """
    from photostereo.estimate.oren_nayar import fit_oren_nayar
    from photostereo.reflectance import radiance

    if noise is None:
        raise PhotostereoError(f"noise: the {loss!r} loss scales the residuals by the stack's noise model; none given")
    y = np.asarray(intensities, dtype=np.float64)
    solver_model = "lambertian" if model == "lambertian-robust" else model
    fit, weights, rounds = start, None, 0
    # the smallest positive noise sd: a noise-free render's residuals stay finite
    floor = max(float(noise.std(noise.black_level)), 1e-6 * float(np.nanmax(np.abs(y), initial=1.0)))
    for rounds in range(1, ROBUST_ITERATIONS + 1):
        ok = fit.valid & np.all(np.isfinite(fit.normals), axis=1)
        rough = 0.0 if fit.roughness is None else np.nan_to_num(fit.roughness[ok])
        predicted = np.zeros(y.shape)
        predicted[:, ok] = radiance(solver_model, fit.normals[ok], lights, fit.albedo[ok], rough)
        scale = np.maximum(noise.std(predicted), floor)
        new = np.where(usable, robust_weights(np.nan_to_num(y - predicted) / scale, loss), 0.0)
        few = np.count_nonzero(new, axis=0) < MIN_KEPT
        new[:, few] = usable[:, few]
        if weights is not None and np.max(np.abs(new - weights), initial=0.0) < WEIGHT_TOLERANCE:
            break
        weights = new
        options = dict(fit_options)
        if fit.roughness is not None and not options.get("roughness_fixed"):
            options["roughness_init"] = float(fit.info["roughness"]) if np.isscalar(fit.info["roughness"]) \
                else options.get("roughness_init")
        init = np.where(ok[:, None], fit.normals, np.array([0.0, 0.0, 1.0]))
        refit = fit_oren_nayar(y, lights, usable, init, np.nan_to_num(fit.albedo), model=solver_model,
                               weights=weights, **options)
        refit.valid &= start.valid
        fit = refit
    ok = fit.valid & np.all(np.isfinite(fit.normals), axis=1)
    rough = 0.0 if fit.roughness is None else np.nan_to_num(fit.roughness[ok])
    predicted = np.zeros(y.shape)
    predicted[:, ok] = radiance(solver_model, fit.normals[ok], lights, fit.albedo[ok], rough)
    squared = np.where(usable, (y - predicted) ** 2, 0.0).sum(axis=0)
    fit.residual = np.where(ok, np.sqrt(squared / np.maximum(usable.sum(axis=0), 1)), np.nan)
    if solver_model == "lambertian":  # no roughness to report
        fit.info = {key: value for key, value in fit.info.items() if not key.startswith("roughness")}
    fit.info.update(model=model, loss={"loss": loss, "c": LOSS_TUNING[loss], "rounds": rounds,
                                       "mean_weight": float(weights[usable].mean()) if usable.any() else 1.0})
    return fit, weights
