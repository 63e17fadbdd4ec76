"""Per-light intensity scales fitted from the object itself, jointly with its normals.

Model: ``I_kp = s_k m_kp``, where ``m_kp`` is the pixel fit's prediction (albedo
times the model's unit shading) under light k at its given intensity and ``s_k``
a correction per light, the reference light's fixed at 1. Alternation: the pixels
are fitted at fixed scales; then each ``s_k`` in closed form, Cauchy-weighted,
over the pixels the light clearly lights; to a fixed point.

What the images tell: ``s_k`` and a pixel's ``b_p = albedo_p n_p`` enter as
``s_k l_k . b_p``, so a common factor of the scales goes into the albedo (hence
the reference light), and with 3 lights any scales fit. With 4 or more, two more
combinations are nearly free: scales that vary linearly with the light's
direction across the view, ``s_k = 1 + a . l_k`` (a perpendicular to the view),
which a tilt of every normal with a change of albedo nearly reproduces. On a
plane they are exactly free, on a sphere under a ring of lights they keep about
0.045 of their information, on UW gray under its 12 lights 0.014 and 0.022; every
other combination keeps 0.7 or more, also on a plane. Fitted, those two absorb
whatever the model misses (on UW gray the free fit takes Lambertian from 4.54 to
8.28 deg), so combinations that keep less than :data:`MIN_IDENTIFIABILITY` are
held at the given intensities (:func:`scale_identifiability` gives the shares).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from photostereo.conventions import MAD_TO_SD, check_array, check_int, check_option
from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.estimate._result import PixelFit
from photostereo.estimate.observations import robust_weights

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["IntensityFit", "refine_intensities", "scale_identifiability", "MIN_IDENTIFIABILITY",
           "MIN_SHADING", "REFINE_MODELS", "NULL_SHARE"]

REFINE_MODELS = ("lambertian-robust", "oren-nayar", "oren-nayar-full", "fujii", "eon")
"""The pixel models :func:`refine_intensities` fits between its scale updates."""

MIN_SHADING = 0.2
"""A light clearly lights a pixel whose fitted ``n . l`` is at least this (as
:func:`photostereo.calibration.fit_matte`): away from the shadow line, where
ambient light and the clamp matter most."""

MIN_IDENTIFIABILITY = 0.1
"""Combinations of scales that keep less than this share of their information once the
pixels' normals and albedo are fitted too are held at the given intensities (see the
module's docstring). On UW gray two combinations keep 0.014 and 0.022 and the other nine
0.94 or more; fitted, the weak two took Lambertian from 4.54 to 8.28 deg (lights from
``calibrate``)."""

NULL_SHARE = 1e-6
"""Combinations keeping at most this share are never fitted, whatever ``min_identifiability``
says: the images do not tell them at all (a plane's two tilt combinations)."""

MIN_LIT_PIXELS = 10
"""A light must clearly light at least this many usable pixels to have a scale."""


@dataclass
class IntensityFit:
    """Per-light scales fitted jointly with the pixels.

    Attributes
    ----------
    scales : (K,) float64
        Multiplies each light's intensity; ``scales[reference] == 1``. Divide the
        images by it before fitting.
    reference : int
        The light whose scale is fixed at 1.
    fit : PixelFit
        The pixel fit at the final scales (P pixels).
    information_shares : (K - 1,) float64
        :func:`scale_identifiability` at the first fit (the given intensities), ascending.
    fitted_combinations : int
        Of the K - 1 combinations of scales, those fitted (share above
        ``min_identifiability``); the others keep their given value.
    lit_pixels : (K,) int64
        Pixels each light's scale was fitted over.
    iterations : int
    converged : bool
    info : dict
        Settings and the last change of the log-scales.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import masked_observations, refine_intensities
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, 40.0)).to_stack()
    >>> result = refine_intensities(*masked_observations(stack), stack.light_directions)
    >>> result.scales.round(3).tolist(), result.reference, result.fitted_combinations
    ([1.0, 1.0, 1.0, 1.0, 1.0, 1.0], 1, 3)
    """

    scales: np.ndarray
    reference: int
    fit: PixelFit
    information_shares: np.ndarray
    fitted_combinations: int
    lit_pixels: np.ndarray
    iterations: int
    converged: bool
    info: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """The JSON-ready summary ``report.json`` records (no per-pixel arrays)."""
        return {"scales": self.scales.tolist(), "reference": self.reference,
                "information_shares": np.round(self.information_shares, 4).tolist(),
                "fitted_combinations": self.fitted_combinations,
                "lit_pixels": self.lit_pixels.tolist(), "iterations": self.iterations,
                "converged": self.converged, **self.info}


def refine_intensities(
    intensities: np.ndarray,
    usable: np.ndarray,
    lights: np.ndarray,
    model: str = "lambertian-robust",
    *,
    reference: int | None = None,
    loss: str = "cauchy",
    min_shading: float = MIN_SHADING,
    max_iter: int = 100,
    tolerance: float = 1e-6,
    min_identifiability: float | None = None,
) -> IntensityFit:
    """Fit a scale per light and the pixels' normals and albedo by alternation.

    Each round fits every pixel at the current scales (``model``: robust
    Lambertian least squares with the lights scaled, which is the joint least
    squares' own pixel step; a rough model fits the images divided by the scales),
    then each light's scale in closed form,
    ``s_k = sum_p w I_kp m_kp / sum_p w m_kp^2``, over the usable pixels it
    clearly lights (fitted ``n . l >= min_shading``), with Cauchy IRLS weights
    ``w`` of the residuals (``loss="cauchy"``) or none (``"l2"``). The change of
    the log-scales is kept only along the combinations the images identify
    (information share above ``min_identifiability``,
    :func:`scale_identifiability` at the given intensities), and the scales are
    divided by the reference's. The rounds are Anderson-accelerated; they stop
    when no log-scale moves by more than ``tolerance``. A warning says when no
    combination is identifiable (the scales stay 1).

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations, the known intensities already divided out.
    usable : (K, P) bool
        Observations neither dark nor saturated.
    lights : (K, 3) float
        Unit light directions.
    model : str
        One of :data:`REFINE_MODELS`.
    reference : int, optional
        The light whose scale stays 1; default the light with the brightest
        median over its usable observations.
    loss : {"cauchy", "l2"}
        Of the scale step (the pixel step is the model's own least squares).
    min_shading : float
        In (0, 1).
    max_iter : int
        Most rounds.
    tolerance : float
        Largest change of a log-scale at the fixed point.
    min_identifiability : float, optional
        Combinations keeping at most this share of their information are held;
        default :data:`MIN_IDENTIFIABILITY`; 0 fits all but those at most
        :data:`NULL_SHARE` (the joint least squares, exact when the model is).

    Returns
    -------
    result : IntensityFit

    Raises
    ------
    PhotostereoError
        Naming the argument that is wrong: fewer than 4 lights (with 3 any scales
        fit the images equally), or a light that clearly lights fewer than
        :data:`MIN_LIT_PIXELS` usable pixels.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] Holland, P. W., & Welsch, R. E. (1977). Robust regression using iteratively
           reweighted least-squares. Communications in Statistics - Theory and Methods,
           6(9), 813-827.
    .. [3] Belhumeur, P. N., Kriegman, D. J., & Yuille, A. L. (1999). The bas-relief
           ambiguity. International Journal of Computer Vision, 35(1), 33-44 (what
           the images cannot tell without the lights).

    Examples
    --------
    A sphere under 8 lights, the third 30% brighter and the sixth 20% dimmer than
    the lights file says. The default holds the two tilt combinations, so the scales
    found differ from the truth by one of them; the joint fit of all finds the truth:

    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import masked_observations, refine_intensities
    >>> true = np.array([1.0, 1.0, 1.3, 1.0, 1.0, 0.8, 1.0, 1.0])
    >>> scene = synthetic.render(synthetic.sphere((32, 32)), synthetic.ring_lights(8, 40.0),
    ...                          intensities=true[:, None])
    >>> from photostereo.stack import ImageStack
    >>> stack = ImageStack.from_arrays(scene.raw_images, scene.light_directions, scene.mask)  # told: all 1
    >>> intensities, usable = masked_observations(stack)
    >>> held = refine_intensities(intensities, usable, stack.light_directions, reference=0)
    >>> held.scales.round(2).tolist(), held.fitted_combinations, held.information_shares[:3].round(3).tolist()
    ([1.0, 0.94, 1.21, 0.98, 1.07, 0.92, 1.16, 1.09], 5, [0.044, 0.047, 0.745])
    >>> joint = refine_intensities(intensities, usable, stack.light_directions, reference=0, min_identifiability=0)
    >>> joint.scales.round(3).tolist(), joint.converged
    ([1.0, 1.0, 1.3, 1.0, 1.0, 0.8, 1.0, 1.0], True)
    """
    dims: dict = {}
    values = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims).astype(np.float64)
    usable = check_array("usable", usable, ("K", "P"), dtype_kind="b", dims=dims)
    lights = check_array("lights", lights, ("K", 3), dtype_kind="f", finite=True, dims=dims).astype(np.float64)
    check_option("model", model, REFINE_MODELS)
    check_option("loss", loss, ("cauchy", "l2"))
    check_int("max_iter", max_iter, 1)
    min_identifiability = MIN_IDENTIFIABILITY if min_identifiability is None else float(min_identifiability)
    if not 0.0 <= min_identifiability < 1.0:
        raise PhotostereoError(f"min_identifiability: expected a share in [0, 1), got {min_identifiability!r}")
    if not 0.0 < float(min_shading) < 1.0:
        raise PhotostereoError(f"min_shading: expected a cosine in (0, 1), got {min_shading!r}")
    k_count = dims["K"]
    if k_count < 4:
        raise PhotostereoError(f"lights: refining intensities needs at least 4 lights, got {k_count} "
                               "(with 3 any scales fit the images equally)")
    if reference is None:
        reference = _brightest_median(values, usable)
    check_int("reference", reference, 0)
    if reference >= k_count:
        raise PhotostereoError(f"reference: a light index below {k_count}, got {reference}")

    fit, predicted = _fit_pixels(values, usable, lights, np.ones(k_count), model)
    lit = _clearly_lit(fit, usable, lights, min_shading)
    _check_lit(lit)
    held = max(min_identifiability, NULL_SHARE)
    project, shares = _identified_projection(predicted, lit, lights, held)
    fitted = int((shares > held).sum())
    if fitted == 0:
        warnings.warn(f"refine_intensities: no combination of the scales is identifiable (the best keeps "
                      f"{shares[-1]:.3g} of its information, at most {held:g}): the normals "
                      "take them up (a near-planar object, or few lights); the scales are left at 1",
                      PhotostereoWarning, stacklevel=2)

    def step(log_scales):
        fit, predicted = _fit_pixels(values, usable, lights, np.exp(log_scales), model)
        new = np.log(_scale_step(values, predicted, _clearly_lit(fit, usable, lights, min_shading), loss))
        moved = log_scales + project @ (new - log_scales)
        return moved - moved[reference]

    log_scales, iteration, converged, change = ((np.zeros(k_count), 0, True, 0.0) if fitted == 0 else
                                                _anderson(step, np.zeros(k_count), max_iter, tolerance))
    scales = np.exp(log_scales)
    fit, predicted = _fit_pixels(values, usable, lights, scales, model)
    lit = _clearly_lit(fit, usable, lights, min_shading)
    return IntensityFit(scales=scales, reference=int(reference), fit=fit,
                        information_shares=shares, fitted_combinations=fitted,
                        lit_pixels=lit.sum(axis=1).astype(np.int64), iterations=iteration, converged=converged,
                        info={"model": model, "loss": loss, "min_shading": float(min_shading),
                              "min_identifiability": min_identifiability, "last_change": change})


def _check_lit(lit: np.ndarray) -> None:
    few = np.flatnonzero(lit.sum(axis=1) < MIN_LIT_PIXELS)
    if few.size:
        k = int(few[0])
        raise PhotostereoError(f"lights: light {k} clearly lights only {int(lit[k].sum())} usable pixels "
                               f"(at least {MIN_LIT_PIXELS} are needed to fit its intensity)")


def _identified_projection(predicted, lit, lights, held: float) -> tuple[np.ndarray, np.ndarray]:
    """The combinations of log-scales the images identify, at unit scales.

    Returns
    -------
    project : (K, K) float64
        Projects a change of log-scales, in the metric of the scales' own
        information, onto the eigenvectors of :func:`_normalised_information`
        whose share is above ``held`` (the smallest, the common factor, never).
    shares : (K - 1,) float64
        As :func:`scale_identifiability`.
    """
    diagonal = (np.where(lit, predicted, 0.0) ** 2).sum(axis=1)
    eigenvalues, vectors = np.linalg.eigh(_normalised_information(predicted, lit, lights, np.ones(len(lights))))
    strong = vectors[:, 1:][:, eigenvalues[1:] > held]
    root = np.sqrt(diagonal)
    return (strong / root[:, None]) @ (strong.T * root[None, :]), np.clip(eigenvalues[1:], 0.0, 1.0)


ANDERSON_DEPTH = 5
"""Past rounds the accelerated alternation combines: plain alternation moves the slowest
combination of scales by a tenth of its distance a round (113 rounds to 1e-6 on a sphere
under 8 lights), the accelerated one takes 11."""


def _anderson(step, x, max_iter: int, tolerance: float):
    """The fixed point of ``step`` by Anderson acceleration, restarted when a round does worse.

    Returns
    -------
    x : (K,) float64
    rounds : int
    converged : bool
    change : float
        The last round's largest ``|step(x) - x|``.
    """
    xs, fs = [], []
    best = np.inf
    for rounds in range(1, max_iter + 1):
        f = step(x) - x
        change = float(np.max(np.abs(f)))
        if change <= tolerance:
            return x + f, rounds, True, change
        if change > 2.0 * best:  # the combination overshot: start again from here
            xs, fs = [], []
        best = min(best, change)
        xs.append(x.copy())
        fs.append(f)
        xs, fs = xs[-ANDERSON_DEPTH - 1:], fs[-ANDERSON_DEPTH - 1:]
        if len(xs) > 1:
            dx = np.diff(np.array(xs), axis=0).T
            df = np.diff(np.array(fs), axis=0).T
            gamma = np.linalg.lstsq(df, f, rcond=None)[0]
            x = x + f - (dx + df) @ gamma
        else:
            x = x + f
    return x, max_iter, False, change


def _brightest_median(values: np.ndarray, usable: np.ndarray) -> int:
    """The light whose usable observations have the highest median (0 when none has any)."""
    medians = [np.median(v[u]) if u.any() else -np.inf for v, u in zip(values, usable)]
    return int(np.argmax(medians))


def _fit_pixels(values, usable, lights, scales, model) -> tuple[PixelFit, np.ndarray]:
    """The pixel step: the fit at fixed scales and its (K, P) prediction at unit scale."""
    from photostereo.estimate import fit_observations, predict
    from photostereo.estimate.lambertian import fit_lambertian_robust

    if model == "lambertian-robust":
        # The lights scaled: each pixel's least squares of the joint objective sum (I - s m)^2.
        fit = fit_lambertian_robust(values, lights * scales[:, None], usable)
    else:
        divided = (values / scales[:, None]).astype(np.float32)
        fit, _, _ = fit_observations(divided, usable, divided[..., None], lights, model)
    predicted = predict(model, np.where(fit.valid[:, None], fit.normals, np.nan),
                        np.where(fit.valid, fit.albedo, 0.0), lights, fit.roughness, exposure=fit.info.get("exposure"))
    return fit, predicted


def _clearly_lit(fit: PixelFit, usable: np.ndarray, lights: np.ndarray, min_shading: float) -> np.ndarray:
    """(K, P) bool: usable observations of valid pixels with fitted ``n . l >= min_shading``."""
    return usable & fit.valid[None, :] & (lights @ np.nan_to_num(fit.normals).T >= min_shading)


def _scale_step(values, predicted, lit, loss, rounds: int = 5) -> np.ndarray:
    """Each light's scale in closed form over its lit set, Cauchy-reweighted ``rounds`` times.

    All lights at once on (K, P) arrays, the unlit observations weighted 0: a loop over
    the lights took 13.7 s a step on the DiLiGenT ball crop, this 1.0 s (2 cores, load 5).
    """
    _check_lit(lit)
    w = lit.astype(np.float64)
    for _ in range(rounds if loss == "cauchy" else 1):
        scales = (w * values * predicted).sum(axis=1) / (w * predicted * predicted).sum(axis=1)
        residual = values - scales[:, None] * predicted
        sigma = np.maximum(MAD_TO_SD * np.nanmedian(np.where(lit, np.abs(residual), np.nan), axis=1), 1e-12)
        w = lit * robust_weights(residual / sigma[:, None], "cauchy")
    return scales


def scale_identifiability(model_values: np.ndarray, used: np.ndarray, lights: np.ndarray,
                          scales: np.ndarray) -> np.ndarray:
    """How well the images tell per-light scales from the pixels' normals and albedo.

    With ``r_kp = I_kp - s_k l_k . b_p`` over the ``used`` observations, the
    Gauss-Newton information of the log-scales with every pixel's ``b_p``
    eliminated is the Schur complement ``D - sum_p G_p H_p^+ G_p^T`` (``D`` the
    diagonal of the scales' own information, ``G_p`` their coupling to ``b_p``,
    ``H_p`` the pixel's 3x3 information; the Lambertian linearisation, also for
    a rough model's prediction). Scaled to a unit diagonal its eigenvalues lie in
    [0, 1]: the share of a combination of scales' information that fitting the
    pixels too leaves. The smallest, 0, is the common factor that goes into the
    albedo; the K - 1 others are returned. The next two are the tilt
    combinations of the module's docstring.

    Parameters
    ----------
    model_values : (K, P) float
        The model's prediction ``s_k m_kp`` of each observation.
    used : (K, P) bool
    lights : (K, 3) float
    scales : (K,) float

    Returns
    -------
    shares : (K - 1,) float64
        Ascending, in [0, 1]; all 0 where a light has no used observation.

    References
    ----------
    .. [1] Triggs, B., McLauchlan, P. F., Hartley, R. I., & Fitzgibbon, A. W. (2000).
           Bundle adjustment - a modern synthesis. Vision Algorithms: Theory and
           Practice, LNCS 1883, 298-372 (the Schur complement of the point blocks).

    Examples
    --------
    A sphere and a plane under 6 lights: the two tilt combinations keep 4% of their
    information on the sphere and nothing on the plane; the other three are told well
    on both.

    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import scale_identifiability
    >>> lights = synthetic.ring_lights(6, 40.0)
    >>> sphere = synthetic.sphere((32, 32)).normals.reshape(-1, 3)
    >>> sphere = sphere[np.isfinite(sphere[:, 0])]
    >>> plane = np.tile([0.0, 0.0, 1.0], (50, 1))
    >>> for normals in (sphere, plane):
    ...     values = lights @ normals.T
    ...     print(scale_identifiability(values, values > 0.2, lights, np.ones(6)).round(3).tolist())
    [0.041, 0.041, 0.71, 0.712, 0.866]
    [0.0, 0.0, 1.0, 1.0, 1.0]
    """
    normalised = _normalised_information(model_values, used, lights, np.asarray(scales, np.float64))
    if normalised is None:
        return np.zeros(len(lights) - 1)
    return np.clip(np.linalg.eigvalsh(normalised)[1:], 0.0, 1.0)


def _normalised_information(model_values, used, lights, scales, block: int = 4096):
    """(K, K) float64: the log-scales' information with the pixels eliminated, unit diagonal
    (:func:`scale_identifiability`); None where a light has no used observation."""
    k_count = len(lights)
    s_l = lights * scales[:, None]
    weights = used.astype(np.float64)
    m = np.where(used, model_values, 0.0)
    diagonal = (weights * m * m).sum(axis=1)
    if np.any(diagonal <= 0):
        return None
    coupled = np.zeros((k_count, k_count))
    for first in range(0, m.shape[1], block):
        sl = slice(first, first + block)
        g = (weights[:, sl] * m[:, sl]).T[:, :, None] * s_l[None]  # (p, K, 3)
        h = np.einsum("kp,ki,kj->pij", weights[:, sl], s_l, s_l)
        solved = np.einsum("pki,pij->pkj", g, np.linalg.pinv(h, hermitian=True))
        coupled += np.tensordot(solved, g, axes=([0, 2], [0, 2]))
    root = 1.0 / np.sqrt(diagonal)
    return root[:, None] * (np.diag(diagonal) - coupled) * root[None, :]
