"""Normal estimation: from an :class:`~photostereo.stack.ImageStack` to normal maps.

The pixel-level solvers (:func:`fit_lambertian`, :func:`fit_lambertian_robust`,
and the Oren-Nayar solver) work on (K, P) observation arrays; this module maps
a stack's masked pixels to them, tile by tile, and back to (H, W) maps.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable

import numpy as np

from photostereo.conventions import (
    check_array,
    check_int,
    check_keywords,
    check_number,
    check_option,
    check_type,
    to_grey,
)
from photostereo.errors import PhotostereoError
from photostereo.estimate._result import NormalEstimate, PixelFit
from photostereo.estimate.intensities import IntensityFit, refine_intensities, scale_identifiability
from photostereo.estimate.lambertian import (
    MIN_OBSERVATIONS,
    fit_lambertian,
    fit_lambertian_robust,
    light_condition_number,
    official_baseline,
    warn_clipped_at_one,
)
from photostereo.estimate.observations import observation_counts
from photostereo.estimate.specular import ROUGH_SPECULAR_MODELS, SPECULAR_MODELS
from photostereo.reflectance import LINEAR_IN_ALBEDO
from photostereo.scratch import scratch_scope
from photostereo.stack import ImageStack
from photostereo.threads import solver_threads

LAMBERTIAN_MODELS = ("lambertian", "lambertian-robust")
ROUGH_MODELS = ("oren-nayar", "oren-nayar-full", "fujii", "eon")
AUTO = "auto"
"""Choose the model and the roughness granularity from the data (:mod:`photostereo.estimate.select`)."""
MODELS = LAMBERTIAN_MODELS + ROUGH_MODELS + SPECULAR_MODELS + (AUTO,)

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "MODELS", "LAMBERTIAN_MODELS", "ROUGH_MODELS", "AUTO", "NormalEstimate", "PixelFit", "estimate_normals",
    "fit_lambertian", "fit_lambertian_robust", "fit_observations", "distrust_unseen_and_unlit",
    "LOW_SIGNAL_ALBEDO", "light_condition_number", "masked_observations", "masked_colour", "channel_albedo",
    "predict", "IntensityFit", "refine_intensities", "scale_identifiability", "check_estimate_options",
    "ROUGHNESS_JUDGED_MODELS", "options_used", "check_model_options", "check_model_keywords", "model_options",
]


def masked_observations(stack: ImageStack, clip: bool = False):
    """The grey observations and their usability flags over the mask.

    Saturation is a property of the raw pixel, flagged before the light
    intensities were divided out (``usable``); after the division a value above
    1 is a real observation of a dimmer light, so the values are not clipped
    unless asked. The DiLiGenT baseline ``"lambertian"`` clips at 1 in
    :func:`fit_observations`.

    Parameters
    ----------
    stack : ImageStack
    clip : bool
        Clip the grey values at 1, as MATLAB's ``rgb2gray`` does.

    Returns
    -------
    intensities : (K, P) float32
        Grey values (BT.601).
    usable : (K, P) bool
        Neither dark nor saturated.

    References
    ----------
    .. [1] ITU-R Recommendation BT.601, Studio encoding parameters of digital television
           (luma weights).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.grid_lights(4, 3), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> from photostereo.estimate import masked_observations
    >>> intensities, usable = masked_observations(stack)
    >>> intensities.shape == (stack.num_lights, int(stack.mask.sum())), round(float(usable.mean()), 3)
    (True, 0.915)
    """
    return to_grey(masked_colour(stack), clip=clip), stack.valid_observations()[:, stack.mask]


def masked_colour(stack: ImageStack) -> np.ndarray:
    """(K, P, C) float32, C-contiguous: the observations of the P pixels of the mask.

    ``images[:, mask]`` holds the same values in a (P, K, C) memory order, on which
    the grey conversion's product runs ten times slower.

    Parameters
    ----------
    stack : ImageStack

    Returns
    -------
    colour : (K, P, C) float32
        P = the mask's pixel count, in row-major order.

    References
    ----------
    .. [1] The shapes of the README, section "Notation and conventions" (K lights, P
           masked pixels, C channels).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import masked_colour
    >>> stack = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), channels=3).to_stack()
    >>> colour = masked_colour(stack)
    >>> colour.shape, colour.flags["C_CONTIGUOUS"], bool(np.array_equal(colour, stack.images[:, stack.mask]))
    ((6, 164, 3), True, True)
    """
    from photostereo.estimate.lambertian import _kernels

    k, h, w, c = stack.images.shape
    planes, pixels = stack.images.reshape(k, h * w, c), np.flatnonzero(stack.mask)
    if _kernels is None or planes.dtype != np.float32 or not planes.flags.c_contiguous:
        return np.take(planes, pixels, axis=1)
    colour = np.empty((k, pixels.size, c), dtype=np.float32)
    _kernels.gather_pixels(planes, pixels, colour)  # the same copy, over every core
    return colour


def _masked_flags(stack: ImageStack, flags: np.ndarray) -> np.ndarray:
    """(K, P) bool, C-contiguous: ``flags`` (K, H, W) bool of the P pixels of the mask.

    ``flags[:, mask]`` holds the same values pixel-major ((P, K) in memory), which the noise
    model's and the fits' kernels each copy (5 ms a copy on the DiLiGenT cat) and on which an
    operation with a light-major array, such as :meth:`~photostereo.noise.NoiseModel.usable`,
    takes twice as long (14.9 against 6.9 ms on the cat). Without numba, ``flags[:, mask]`` itself: the NumPy fallback's
    matrix products are not promised the same bits in another memory layout.
    """
    from photostereo.estimate.lambertian import _kernels

    if _kernels is None:
        return flags[:, stack.mask]
    planes, pixels = flags.reshape(flags.shape[0], -1), np.flatnonzero(stack.mask)
    if not planes.flags.c_contiguous or planes.dtype != np.bool_:
        return np.take(planes, pixels, axis=1)
    masked = np.empty((planes.shape[0], pixels.size), dtype=bool)
    _kernels.gather_flags(planes, pixels, masked)  # np.take's copy, over every core
    return masked


def channel_albedo(colour: np.ndarray, shading: np.ndarray, used: np.ndarray | None = None) -> np.ndarray:
    """Least-squares per-channel albedo given the unit-albedo shading.

    Parameters
    ----------
    colour : (K, P, C) float
        Observations per channel.
    shading : (K, P) float
        Model radiance of each pixel with albedo 1.
    used : (K, P) bool, optional

    Returns
    -------
    albedo : (P, C) float64
        ``sum_k I_c s / sum_k s^2`` over the used observations.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate import channel_albedo
    >>> shading = np.array([[1.0], [0.5], [0.25]])
    >>> colour = shading[:, :, None] * np.array([0.2, 0.4, 0.8])
    >>> np.round(channel_albedo(colour, shading), 3).tolist()
    [[0.2, 0.4, 0.8]]
    """
    from photostereo.estimate.lambertian import _kernels

    if _kernels is not None and colour.dtype in (np.float32, np.float64):
        den, num = np.empty(shading.shape[1]), np.empty(colour.shape[1:])
        _kernels.channel_sums(colour, np.asarray(shading, dtype=np.float64), _channel_flags(used, shading.shape), 0,
                              num, den)
    else:
        w = np.ones(shading.shape) if used is None else used.astype(np.float64)
        s = shading * w
        den = (s * shading).sum(axis=0)
        num = np.einsum("kp,kpc->pc", s, colour.astype(np.float64))
    return _albedo_of_sums(num, den)


def _albedo_of_sums(numerator, denominator) -> np.ndarray:
    """(P, C) ``numerator / denominator`` ((P, C) and (P,)) where the denominator is positive, NaN elsewhere."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denominator[:, None] > 0, numerator / denominator[:, None], np.nan)


def _channel_flags(used, shape) -> np.ndarray:
    """The (K, P) flags or weights the compiled channel sums read: C order (a transposed
    (Fortran-order) mask would compile a variant of its own on the first run after install,
    1.5 s of the bundled example's, and read across the cache lines), all set when None."""
    flags = np.ones(shape, dtype=bool) if used is None else used
    return np.ascontiguousarray(flags, dtype=bool if flags.dtype == bool else np.float64)


SHADING_BLOCK = 4096
"""Pixels whose shading :func:`_shaded_channel_albedo` computes at a time: (K, 4096) float64
is 3 MB on 96 lights, which stays in cache; the whole (K, P) shading of the DiLiGenT cat was
35 MB of fresh memory, which the system zeroes before the first write."""


def _shaded_channel_albedo(colour, model: str, normals, lights, roughness, used) -> np.ndarray:
    """``channel_albedo(colour, _unit_shading(model, normals, lights, roughness), used)``: for the
    compiled rough models :data:`SHADING_BLOCK` pixels at a time, with the same bits (each
    pixel's shading and sums are its own), else at once."""
    from photostereo.estimate.lambertian import _kernels

    if (_kernels is None or colour.dtype not in (np.float32, np.float64) or roughness is None
            or model in LAMBERTIAN_MODELS or normals.shape[0] <= SHADING_BLOCK):
        return channel_albedo(colour, _unit_shading(model, normals, lights, roughness), used)
    num_pixels = normals.shape[0]
    rough = np.broadcast_to(roughness, (num_pixels,))
    flags = _channel_flags(used, (lights.shape[0], num_pixels))
    den, num = np.empty(num_pixels), np.empty(colour.shape[1:])
    for first in range(0, num_pixels, SHADING_BLOCK):
        block = slice(first, first + SHADING_BLOCK)
        shading = _unit_shading(model, normals[block], lights, rough[block])
        _kernels.channel_sums(colour, shading, flags, first, num[block], den[block])
    return _albedo_of_sums(num, den)


def _unit_shading(model: str, normals: np.ndarray, lights: np.ndarray, roughness, albedo=None) -> np.ndarray:
    """(K, P) radiance with albedo 1 (per unit albedo at ``albedo`` (P,), positive, where given:
    the models not linear in albedo depend on it); NaN normals give 0."""
    n = np.nan_to_num(normals)
    if model in LAMBERTIAN_MODELS:
        return np.maximum(lights @ n.T, 0.0)
    if model in SPECULAR_MODELS:  # the diffuse part: the albedo is the diffuse reflectance
        from photostereo.estimate.specular import DIFFUSE_MODELS

        model = DIFFUSE_MODELS[model]
        if roughness is None:  # a Lambertian diffuse part
            return np.maximum(lights @ n.T, 0.0)
    from photostereo.estimate.oren_nayar import unit_shading

    return unit_shading(model, n, lights, np.nan_to_num(roughness), albedo)


def predict(model: str, normals: np.ndarray, albedo: np.ndarray, lights: np.ndarray, roughness=None,
            lobes: np.ndarray | None = None, lobe_alphas=None, exposure: float | None = None) -> np.ndarray:
    """The observations a fit predicts for K lights: its shading times its albedo, plus its lobes.

    Parameters
    ----------
    model : str
        One of :data:`MODELS` but ``"auto"`` (the model an estimate was fitted
        with is ``info["model"]``).
    normals : (P, 3) float
        NaN rows predict the lobes' 0 and a NaN-free 0 shading.
    albedo : (P,) or (P, C) float
        Grey or per-channel albedo (the diffuse albedo of the diffuse + specular models).
    lights : (K, 3) float
    roughness : (P,) float, scalar or None
        The rough models' roughness (None for the Lambertian ones).
    lobes : (P, J) float, optional
        The diffuse + specular models' lobe weights (an estimate's ``specular``):
        their light, the light's colour, is added to every channel.
    lobe_alphas : sequence of J floats, optional
        Their GGX widths (:data:`photostereo.estimate.specular.LOBE_ALPHAS` by default).
    exposure : float, optional
        The fit's ``info["exposure"]``, for the models not linear in albedo
        (``oren-nayar-full``, ``eon``): they predict ``exposure * radiance(albedo / exposure)``,
        whose multiple scattering is that of the reflectance ``albedo / exposure``. Without
        it, as for every other model, the shading at albedo 1 is scaled by the albedo.

    Returns
    -------
    prediction : (K, P) or (K, P, C) float64
        As ``albedo`` has a channel axis or not.

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate import predict
    >>> normal, lights = np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> np.round(predict("lambertian-robust", normal, np.array([0.5]), lights), 4).tolist()
    [[0.5], [0.4]]
    >>> np.round(predict("lambertian+specular", normal, np.array([0.5]), lights,
    ...                  lobes=np.array([[0.0, 0.03]])), 4).tolist()
    [[0.5597], [0.4052]]
    """
    from photostereo.estimate.specular import LOBE_ALPHAS, lobe_light

    check_option("model", model, tuple(m for m in MODELS if m != AUTO))
    normals = np.asarray(normals, np.float64)
    albedo = np.nan_to_num(np.asarray(albedo, np.float64))
    rough = None if model in LAMBERTIAN_MODELS or roughness is None else np.asarray(roughness, np.float64)
    lights = np.asarray(lights, np.float64)
    if exposure is not None and rough is not None and model in ROUGH_MODELS and not LINEAR_IN_ALBEDO[model]:
        exposure = check_number("exposure", exposure)
        channels = albedo if albedo.ndim == 2 else albedo[:, None]
        # each channel's shading per unit albedo at its own reflectance (0 albedo: any shading, times 0)
        prediction = np.stack([_unit_shading(model, normals, lights, rough,
                                             np.where(a > 0, a, 1.0) / exposure) * a[None] for a in channels.T],
                              axis=-1)
        prediction = prediction if albedo.ndim == 2 else prediction[..., 0]
    else:
        shading = _unit_shading(model, normals, lights, rough)
        prediction = shading * albedo[None] if albedo.ndim == 1 else shading[..., None] * albedo[None]
    if model in SPECULAR_MODELS and lobes is not None:
        light = lobe_light(normals, lights, lobes, LOBE_ALPHAS if lobe_alphas is None else lobe_alphas)
        prediction = prediction + (light if albedo.ndim == 1 else light[..., None])
    return prediction


ROUGHNESS_MODES = ("scene", "region", "pixel")


@solver_threads()
def estimate_normals(
    stack: ImageStack,
    model: str = AUTO,
    *,
    roughness_mode: str = "scene",
    regions: np.ndarray | None = None,
    max_iter: int | None = None,
    tile_pixels: int | None = None,
    progress=None,
    trim=None,
    loss: str = "l2",
    exclude: np.ndarray | None = None,
    decision_progress=None,
    roughness_evidence: bool = True,
) -> NormalEstimate:
    """Estimate normals, albedo (and roughness) over a stack's mask.

    Parameters
    ----------
    stack : ImageStack
    model : str
        One of :data:`MODELS`, default ``"auto"`` (as the CLI's). ``"lambertian"`` is the official DiLiGenT baseline
        (all observations, ``N = I pinv(L)``); ``"lambertian-robust"`` leaves out
        dark, saturated and self-shadowed observations; the rough models fit
        Oren-Nayar-type shading by Levenberg-Marquardt from the robust estimate;
        ``"auto"`` decides from the data which model, and which roughness mode,
        the scene needs (:func:`photostereo.estimate.select.select_model`; the
        evidence is ``info["selection"]``). The diffuse + specular models
        (``"lambertian+specular"``, ``"oren-nayar+specular"``, ``"fujii+specular"``)
        add fixed GGX lobes with non-negative weights and a Cauchy loss
        (:mod:`photostereo.estimate.specular`; the lobe weights are the
        estimate's ``specular`` map).
    roughness_mode : {"scene", "region", "pixel"}
        For the rough models: one roughness for the scene, one per region of
        ``regions``, or one per pixel (``"auto"`` chooses its own).
    regions : (H, W) int, optional
        Region labels for ``roughness_mode="region"``.
    max_iter : int, optional
        Iteration limit of the rough solvers.
    tile_pixels : int, optional
        Process the Lambertian stage in tiles of this many pixels (bounded memory).
    progress : callable, optional
        Called as ``progress(done, total)`` after each tile of ``tile_pixels``
        and, for the rough models, as pixels finish their fit (``total`` the
        pixels of the mask).
    trim : (float, float), optional
        Fit only the middle of each pixel's usable observations: drop these
        fractions of its darkest and brightest (specular highlights, cast
        shadows; :func:`photostereo.estimate.observations.rank_trim`,
        e.g. :data:`~photostereo.estimate.observations.DEFAULT_TRIM`). Not for
        the official ``"lambertian"`` baseline, which uses every observation.
        Without it ``"auto"`` decides itself whether trimming pays
        (:func:`photostereo.estimate.select.trimming_pays`).
    loss : {"l2", "cauchy", "tukey"}
        ``"l2"`` least squares; ``"cauchy"`` or ``"tukey"`` a robust loss by
        iteratively reweighted least squares, with the residuals scaled by the
        stack's noise model (:func:`photostereo.estimate.observations.fit_robust`).
        Not for the official ``"lambertian"`` baseline, nor (yet) ``"auto"``.
    exclude : (K, H, W) bool, optional
        Observations to treat as shadowed besides the stack's own flags (e.g.
        cast shadows from the recovered shape, :mod:`photostereo.visibility`).
        Not for the official ``"lambertian"`` baseline.
    decision_progress : callable, optional
        ``"auto"`` only: called as ``decision_progress(done, total)`` after each
        step of the model decision (:func:`photostereo.estimate.select.select_model`).
    roughness_evidence : bool
        The rough models with one roughness for the scene: keep the fitted
        roughness only where the data are evidence of it, by ``auto``'s rules
        (:func:`photostereo.estimate.select.scene_roughness_evidence`: clear of 0,
        a gain most pixels share, at least a fifth of Lambertian's misfit beyond
        the noise explained); else the model is fitted at roughness 0 and
        ``info["roughness_evidence"]`` says why. False keeps the fitted value.

    Returns
    -------
    estimate : NormalEstimate

    Raises
    ------
    PhotostereoError
        Naming the argument that is wrong.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import estimate_normals
    >>> from photostereo.evaluate import evaluate_normals
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(12, polar_deg=45.0),
    ...                          model="oren-nayar", roughness=0.5).to_stack()
    >>> for model in ("lambertian-robust", "oren-nayar"):
    ...     est = estimate_normals(stack, model)
    ...     print(model, round(evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"], 1))
    lambertian-robust 5.7
    oren-nayar 0.0
    """
    _check_arguments(stack, model, roughness_mode, regions, max_iter, tile_pixels, progress, trim, loss, exclude,
                     decision_progress, roughness_evidence)
    with scratch_scope():  # the stages hand their big temporaries on (photostereo.scratch)
        return _estimate(stack, model, roughness_mode, regions, max_iter, tile_pixels, progress, trim, loss,
                         exclude, decision_progress, roughness_evidence)


def _estimate(stack, model, roughness_mode, regions, max_iter, tile_pixels, progress, trim, loss, exclude,
              decision_progress, roughness_evidence) -> NormalEstimate:
    """:func:`estimate_normals` of checked arguments."""
    start = time.perf_counter()
    colour = masked_colour(stack)
    # As masked_observations, from the one gather of the mask; the baseline converts a block at a time.
    intensities = None if model == "lambertian" else to_grey(colour, clip=False)
    # The baseline uses every observation: it needs no usability flags.
    usable = None if model == "lambertian" else _masked_flags(stack, stack.valid_observations())
    if model != "lambertian" and observation_counts(usable).max(initial=0) < 3:
        raise PhotostereoError("images: no pixel has three usable (neither dark nor saturated) observations")
    usable, saturated, noise, lambertian = _observations_to_fit(stack, model, intensities, usable, trim, loss,
                                                                exclude, tile_pixels)
    fit, albedo_c, timings, model = _fit_model(stack, model, intensities, usable, colour, noise, saturated,
                                               roughness_mode=roughness_mode, regions=regions, max_iter=max_iter,
                                               tile_pixels=tile_pixels, progress=progress, loss=loss,
                                               trim=trim, decision_progress=decision_progress, lambertian=lambertian,
                                               roughness_evidence=bool(roughness_evidence))
    distrust_unseen_and_unlit(fit, albedo_c, model, float(np.max(stack.light_intensities)))
    if model == "lambertian":
        warn_clipped_at_one(fit.info["clipped_observations"], stack.num_lights * fit.valid.size)
    timings["total"] = time.perf_counter() - start
    estimate = to_maps(stack.mask, stack.num_lights, fit, albedo_c, model, timings)
    if trim is not None:
        estimate.info["observations"] = {"rule": "rank_trim", "darkest": float(trim[0]),
                                         "brightest": float(trim[1]),
                                         "mean_kept": float(usable.sum(axis=0).mean())}
    return estimate


def check_estimate_options(stack: ImageStack, model: str = AUTO, options: dict | None = None) -> None:
    """Check the arguments of ``estimate_normals(stack, model, **options)`` without running it.

    For a caller with work to do before the estimate (:func:`photostereo.pipeline.reconstruct`'s
    intensity refinement), so that a wrong option is named before that work.

    Parameters
    ----------
    stack : ImageStack
    model : str
    options : dict, optional
        Keyword arguments of :func:`estimate_normals`.

    Raises
    ------
    PhotostereoError
        Naming the first wrong argument, as :func:`estimate_normals` would.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.estimate import check_estimate_options
    >>> stack = synthetic.render(synthetic.sphere((8, 8)), synthetic.ring_lights(6)).to_stack()
    >>> check_estimate_options(stack, "lambertian-robust", {"loss": "cauchy"})
    >>> try:
    ...     check_estimate_options(stack, "lambertian-robust", {"loss": "huber"})
    ... except PhotostereoError as error:
    ...     print(error)
    loss: 'huber' is not one of l2, cauchy, tukey
    """
    check_keywords(options or {}, estimate_normals, "estimate_normals")
    bound = inspect.signature(estimate_normals).bind(stack, model, **(options or {}))
    bound.apply_defaults()
    _check_arguments(**bound.arguments)


def _check_arguments(stack, model, roughness_mode, regions, max_iter, tile_pixels, progress, trim, loss,
                     exclude, decision_progress, roughness_evidence) -> None:
    """Raise a :class:`PhotostereoError` naming the first wrong argument of :func:`estimate_normals`."""
    check_type("stack", stack, ImageStack, "an ImageStack (photostereo.load_stack or ImageStack.from_arrays)")
    check_option("model", model, MODELS)
    check_option("roughness_mode", roughness_mode, ROUGHNESS_MODES)
    if regions is not None:
        check_array("regions", regions, stack.shape, dtype_kind="iub")
    check_int("max_iter", max_iter, 1, optional=True)
    check_int("tile_pixels", tile_pixels, 1, optional=True)
    check_type("progress", progress, Callable, "a callable progress(done, total)", optional=True)
    check_type("decision_progress", decision_progress, Callable, "a callable decision_progress(done, total)",
               optional=True)
    from photostereo.estimate.observations import LOSSES

    check_option("loss", loss, LOSSES)
    if loss != "l2" and model in ("lambertian", AUTO):
        raise PhotostereoError(f"loss: {loss!r} is for the fitted models, not {model!r} (it takes 'l2')")
    if loss != "l2" and model in SPECULAR_MODELS:
        raise PhotostereoError(f"loss: {model!r} fits with its own Cauchy loss (it takes 'l2')")
    if exclude is not None:
        if model == "lambertian":
            raise PhotostereoError("exclude: the official 'lambertian' baseline uses every observation; "
                                   "exclude with 'lambertian-robust' or another model")
        check_array("exclude", exclude, (stack.num_lights,) + stack.shape, dtype_kind="b")
    if trim is not None and model == "lambertian":
        raise PhotostereoError("trim: the official 'lambertian' baseline uses every observation; "
                               "trim with 'lambertian-robust' or another model")
    if model in ROUGH_MODELS and roughness_mode == "region" and regions is None:
        raise PhotostereoError("regions: roughness_mode='region' needs a region map")
    if trim is not None:
        from photostereo.estimate.observations import check_trim

        check_trim(trim)
    check_type("roughness_evidence", roughness_evidence, (bool, np.bool_), "True or False")
    check_model_keywords(model, {"roughness_mode": roughness_mode, "roughness_evidence": roughness_evidence,
                                 "max_iter": max_iter, "loss": loss})


ROUGHNESS_JUDGED_MODELS = ROUGH_MODELS + ROUGH_SPECULAR_MODELS
"""The models whose one roughness for the scene ``roughness_evidence`` judges."""


def options_used(model: str, roughness_mode: str = "scene", loss: str = "l2") -> dict:
    """Which of the options that only some models take ``model`` uses.

    Parameters
    ----------
    model : str
        One of :data:`MODELS`.
    roughness_mode : str
        The roughness mode it is fitted in (``"scene"`` by default).
    loss : str
        Its loss (``"l2"`` by default; a robust loss iterates).

    Returns
    -------
    used : dict
        ``roughness_mode`` (the rough models), ``roughness_evidence`` (one roughness
        for the scene, of the models in :data:`ROUGHNESS_JUDGED_MODELS`), ``max_iter``
        (the rough models, auto and a robust loss): True where the model uses the
        option, False where it ignores it.

    References
    ----------
    .. [1] The options of the README, section "Python API" (:func:`estimate_normals`).

    Examples
    --------
    >>> from photostereo.estimate import options_used
    >>> options_used("lambertian-robust")
    {'roughness_mode': False, 'roughness_evidence': False, 'max_iter': False}
    >>> options_used("oren-nayar", "pixel")
    {'roughness_mode': True, 'roughness_evidence': False, 'max_iter': True}
    >>> options_used("lambertian-robust", loss="cauchy")["max_iter"]
    True
    """
    one_for_the_scene = model in ROUGH_SPECULAR_MODELS or (model in ROUGH_MODELS and roughness_mode == "scene")
    return {"roughness_mode": model in ROUGH_MODELS, "roughness_evidence": one_for_the_scene,
            "max_iter": model in ROUGH_MODELS + (AUTO,) or loss != "l2"}


def check_model_options(model: str, *, roughness_mode: str | None = None, roughness_evidence: bool | None = None,
                        max_iter: int | None = None, loss: str = "l2", flags: bool = False) -> None:
    """Refuse an option that ``model`` would ignore; the one rule of :func:`estimate_normals` and the CLI.

    Parameters
    ----------
    model : str
        One of :data:`MODELS`.
    roughness_mode : str or None
        A roughness mode asked for; None where it is not (:func:`estimate_normals`
        passes its default ``"scene"`` as None: the CLI gives ``"scene"`` to every model).
    roughness_evidence : bool or None
        Whether the evidence rule was asked for or against; None where it is not
        (:func:`estimate_normals` passes its default True as None).
    max_iter : int or None
        An iteration limit asked for; None where it is not (the default).
    loss : str
        The loss the model is fitted with (a robust one iterates).
    flags : bool
        Name the options as the command line does (``--roughness-mode``, ``--model
        lambertian``) rather than as keywords (``roughness_mode``, ``model='lambertian'``).

    Raises
    ------
    PhotostereoError
        Naming the option and why the model would ignore it.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.estimate import check_model_options
    >>> check_model_options("oren-nayar", roughness_mode="pixel")
    >>> try:
    ...     check_model_options("lambertian", roughness_mode="pixel", flags=True)
    ... except PhotostereoError as error:
    ...     print(str(error).split("; ")[1])
    --model lambertian fits none
    """
    ignored = _ignored_model_option(model, roughness_mode, roughness_evidence, max_iter, loss, flags)
    if ignored is not None:
        raise PhotostereoError(ignored[1])


def check_model_keywords(model: str, options: dict) -> None:
    """:func:`check_model_options` of :func:`estimate_normals`' keywords, whose defaults are taken anywhere.

    For the estimators that take its options (:func:`estimate_normals`,
    :func:`photostereo.tiles.estimate_in_tiles`, :func:`photostereo.distributed.estimate_on_dask`):
    ``roughness_mode="scene"``, ``roughness_evidence=True`` and ``max_iter=None`` are not asked
    for, as the CLI's options left out.

    Parameters
    ----------
    model : str
        One of :data:`MODELS`.
    options : dict
        Keyword arguments of :func:`estimate_normals` (others are not looked at).

    Raises
    ------
    PhotostereoError
        Naming the keyword that ``model`` would ignore.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.estimate import check_model_keywords
    >>> check_model_keywords("lambertian", {"roughness_mode": "scene", "max_iter": None})
    >>> try:
    ...     check_model_keywords("lambertian", {"max_iter": 5})
    ... except PhotostereoError as error:
    ...     print(str(error).split(";")[0])
    max_iter: model='lambertian' takes no iteration limit
    """
    check_model_options(model, **_given_model_options(**options))


def model_options(model: str, options: dict) -> dict:
    """The :func:`estimate_normals` options that ``model`` takes: ``options`` less those it would ignore.

    For running several models with one set of options (:func:`photostereo.comparison.compare_models`),
    where :func:`estimate_normals` refuses, by :func:`check_model_options`, an option its model ignores.

    Parameters
    ----------
    model : str
        One of :data:`MODELS`.
    options : dict
        Keyword arguments of :func:`estimate_normals`.

    Returns
    -------
    options : dict
        A copy, without the options ``model`` would ignore (which leaves it their defaults).

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> from photostereo.estimate import model_options
    >>> model_options("lambertian", {"roughness_mode": "pixel", "tile_pixels": 512})
    {'tile_pixels': 512}
    >>> model_options("oren-nayar", {"roughness_mode": "pixel"})
    {'roughness_mode': 'pixel'}
    """
    kept = dict(options)
    while (ignored := _ignored_model_option(model, **_given_model_options(**kept))) is not None:
        del kept[ignored[0]]
    return kept


def _given_model_options(*, roughness_mode: str = "scene", roughness_evidence: bool = True, max_iter=None,
                         loss: str = "l2", **_) -> dict:
    """:func:`check_model_options`' arguments from :func:`estimate_normals`' keywords: a default
    (``"scene"``, True, None) is not asked for, as the CLI's options left out."""
    return {"roughness_mode": None if roughness_mode == "scene" else roughness_mode,
            "roughness_evidence": None if roughness_evidence else False, "max_iter": max_iter, "loss": loss}


def _spelled(name: str, value=None, flags: bool = False) -> str:
    """An option (with its value) as a keyword, ``model='lambertian'``, or as a flag, ``--model lambertian``."""
    if flags:
        return f"--{name.replace('_', '-')}" + ("" if value is None else f" {value}")
    return name if value is None else f"{name}={value!r}"


def _ignored_model_option(model: str, roughness_mode, roughness_evidence, max_iter, loss: str = "l2",
                          flags: bool = False):
    """(name, message) of the first option given (not None) that ``model`` would ignore, or None."""
    named = _spelled("model", model, flags)
    used = options_used(model, roughness_mode or "scene", loss)
    if roughness_mode is not None and not used["roughness_mode"]:
        chosen = ("auto chooses its own" if model == AUTO
                  else f"{named} always fits one for the scene" if model in ROUGH_SPECULAR_MODELS
                  else f"{named} fits none")
        return "roughness_mode", (f"{_spelled('roughness_mode', flags=flags)}: sets the roughness of the rough "
                                  f"models ({', '.join(ROUGH_MODELS)}); {chosen}")
    if roughness_evidence is not None and not used["roughness_evidence"]:
        chosen = ("auto decides by the same rules" if model == AUTO
                  else f"{_spelled('roughness_mode', roughness_mode, flags)} fits one per {roughness_mode}"
                  if model in ROUGH_MODELS else f"{named} fits none")
        return "roughness_evidence", (f"{_spelled('roughness_evidence', flags=flags)}: judges the one roughness "
                                      f"for the scene of the rough models ({', '.join(ROUGHNESS_JUDGED_MODELS)}); "
                                      f"{chosen}")
    if max_iter is not None and not used["max_iter"]:
        return "max_iter", (f"{_spelled('max_iter', flags=flags)}: {named} takes no iteration limit; it is for "
                            f"the rough models, auto and a robust {_spelled('loss', flags=flags)}")
    return None


def _observations_to_fit(stack: ImageStack, model: str, intensities: np.ndarray, usable: np.ndarray, trim, loss,
                         exclude, tile_pixels):
    """Which of the (K, P) observations the fit uses, the saturation flags and the noise model.

    Returns
    -------
    usable : (K, P) bool
        The observations to fit: neither dark nor saturated by the exposure
        (Lambertian models) or by the noise model (rough models, ``"auto"``
        when trimmed), less ``exclude``, then rank-trimmed when ``trim`` is given.
    saturated : (K, P) bool or None
        The raw saturation flags, from which untrimmed ``"auto"`` derives its
        own usable set; None once trimmed.
    noise : photostereo.noise.NoiseModel or None
        The stack's noise model, for the rough models and ``"auto"``.
    lambertian : PixelFit or None
        Untiled, given a noise model (untrimmed for ``"auto"``): the robust Lambertian fit
        of ``usable``, which the rough and specular models' fit and auto's decision start
        from. It is the noise refinement's last fit with the pixels whose observation set
        differs fitted again (the same bits as a fit of them all, half the pixels on the
        DiLiGenT cat, 2% for auto's set).
    """
    from photostereo.estimate.lambertian import _refined_noise, _refit
    from photostereo.estimate.observations import stack_unshadowed

    lights = stack.light_directions
    exclude = None if exclude is None else np.asarray(exclude)[:, stack.mask]
    noise = lambertian = noise_fit = None
    if model in ROUGH_MODELS + SPECULAR_MODELS + (AUTO,) or loss != "l2":  # the noise decides what is dark
        # From the loader's flags (dark at a fixed fraction of full scale), not from the
        # per-pixel rule below: that one keeps observations blacked out to the noise level,
        # and where they are many (60% of the lit ones) the fit's residuals and the noise
        # estimated from them grow until everything is dark (sd 0.18 for a true 0.002).
        noise, *noise_fit = _refined_noise(intensities, lights, usable, stack.mask)
    saturated = None if model == "lambertian" else _masked_flags(stack, stack.saturated)
    if model in ROUGH_MODELS + SPECULAR_MODELS or (model == AUTO and trim is not None):
        # auto untrimmed takes this itself, from saturated
        usable = noise.usable(intensities, saturated, unmeasured=usable)
    elif model in ("lambertian-robust", AUTO):  # dark relative to each pixel's brightest, not to full scale
        usable = stack_unshadowed(stack, intensities)
    if exclude is not None:
        usable = usable & ~exclude
        saturated = saturated | exclude  # the set auto derives from saturated leaves them out too
    if trim is not None:
        from photostereo.estimate.observations import rank_trim

        # Trim the set the fit would use; auto then decides on the trimmed set too.
        usable = rank_trim(intensities, usable, trim)
        saturated = None
    if noise_fit is not None and tile_pixels is None and model != "lambertian" and (model != AUTO or trim is None):
        lambertian = _refit(*noise_fit, intensities, lights, usable)[0]  # the fit (auto's decision) starts from it
    return usable, saturated, noise, lambertian


def _fit_model(stack: ImageStack, model: str, intensities, usable, colour, noise, saturated, *, roughness_mode,
               regions, max_iter, tile_pixels, progress, loss, trim, decision_progress, lambertian,
               roughness_evidence=True):
    """Fit the P masked pixels: ``"auto"`` decides the model and the roughness mode itself.

    Returns :func:`fit_observations`'s fit, albedo and timings, and the model fitted.
    """
    brightest = float(np.max(stack.light_intensities))
    if model == AUTO:
        from photostereo.estimate.select import fit_auto

        return fit_auto(intensities, usable, colour, stack.light_directions, stack.mask, max_iter=max_iter,
                        tile_pixels=tile_pixels, progress=progress, noise=noise, saturated=saturated,
                        consider_trim=trim is None, decision_progress=decision_progress, lambertian=lambertian,
                        brightest_intensity=brightest)
    region_labels = None
    if model in ROUGH_MODELS and roughness_mode == "region":
        region_labels = np.asarray(regions)[stack.mask]
    fit, albedo_c, timings = fit_observations(
        intensities, usable, colour, stack.light_directions, model, roughness_mode=roughness_mode,
        region_labels=region_labels, max_iter=max_iter, tile_pixels=tile_pixels, progress=progress, noise=noise,
        loss=loss, lambertian=lambertian, roughness_evidence=roughness_evidence, brightest_intensity=brightest)
    return fit, albedo_c, timings, model


FACING_AWAY_NZ = 0.0
"""A normal with ``n_z`` at or below this faces away from the camera (orthographic view
along +z): no visible surface has it, so its pixel is invalid."""

LOW_SIGNAL_ALBEDO = 1.0 / 255.0
"""A pixel whose fitted grey albedo times the brightest light's intensity is below this
(the dark level of :data:`photostereo.io.DARK_FRACTION`, a fraction of full scale) is
invalid: even the brightest light along its normal would read no brighter than a shadow,
so the observations it was fitted on are noise. The albedo is in units of full scale per
unit intensity (the images have the intensities divided out): times the intensity it is
the raw reading, in the dark level's units, whatever units the intensities are given in."""


def distrust_unseen_and_unlit(fit: PixelFit, albedo: np.ndarray, model: str,
                              brightest_intensity: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Mark invalid, in place, the pixels whose estimate cannot be a visible, lit surface.

    The rule: a pixel is invalid when its normal faces away, ``n_z <=``
    :data:`FACING_AWAY_NZ` (0), or its grey albedo times ``brightest_intensity`` is
    below :data:`LOW_SIGNAL_ALBEDO` (1/255 of full scale), or a channel of ``albedo`` is
    not finite (a robust loss can leave weight only on observations the normal does not
    see: one pixel of the bundled example under Tukey's). On the UW owl the first rule
    takes 12 pixels of its glossy dark pupils (robust Lambertian), whose normals, integrated, made needles from
    -714 to +762 px against a 1-99% height range of -132 to 110; on the DiLiGenT
    crops it takes none on six objects and up to 1226 of harvest's 57k pixels. The
    official baseline ``"lambertian"`` (every pixel, ``N = I pinv(L)``) is left as
    DiLiGenT defines it; the integrators leave its facing-away pixels out anyway.

    Parameters
    ----------
    fit : PixelFit
        Its ``valid`` (P,) bool and ``normals`` (P, 3) are updated, and
        ``info["invalid_reasons"]`` gains ``"facing_away_nz_at_most_0"`` and
        ``"albedo_below_1/255"`` (counts of pixels newly invalid for each).
    albedo : (P, C) float64
        Per-channel albedo; set to NaN where a pixel becomes invalid.
    model : str
        The model fitted.
    brightest_intensity : float
        The largest light intensity divided out of the images (any light, any channel:
        ``stack.light_intensities.max()``), which turns the albedo into the raw reading
        of that light along the normal. With the albedo measured against 1/255 alone,
        intensities given as 10 for 1 made every pixel under albedo 0.04 invalid.

    Returns
    -------
    facing_away, unlit : (P,) bool
        The pixels made invalid by each rule.

    References
    ----------
    .. [1] The "valid.npy" rule of the README, section "What OUTDIR holds".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate import PixelFit, distrust_unseen_and_unlit
    >>> fit = PixelFit(normals=np.array([[0.0, 0.0, 1.0], [0.0, 0.6, -0.8], [0.0, 0.0, 1.0]]),
    ...                albedo=np.array([0.5, 0.5, 0.001]), valid=np.ones(3, bool), residual=np.zeros(3))
    >>> albedo = np.full((3, 1), 0.5)
    >>> facing_away, unlit = distrust_unseen_and_unlit(fit, albedo, "lambertian-robust")
    >>> fit.valid.tolist(), fit.info["invalid_reasons"]
    ([True, False, False], {'facing_away_nz_at_most_0': 1, 'albedo_below_1/255': 1})
    """
    checked = fit.valid & (model != "lambertian")
    with np.errstate(invalid="ignore"):
        facing_away = checked & ~(fit.normals[:, 2] > FACING_AWAY_NZ)
        unlit = checked & ~facing_away & ~(fit.albedo * brightest_intensity >= LOW_SIGNAL_ALBEDO)
        # a NaN channel albedo (no weighted observation the normal sees) is not at least 1/255 either
        unlit |= checked & ~facing_away & ~np.isfinite(albedo).all(axis=1)
    distrusted = facing_away | unlit
    fit.valid = fit.valid & ~distrusted
    fit.normals = np.where(distrusted[:, None], np.nan, fit.normals)
    albedo[distrusted] = np.nan
    reasons = fit.info.setdefault("invalid_reasons", {})
    reasons["facing_away_nz_at_most_0"] = int(facing_away.sum())
    reasons["albedo_below_1/255"] = int(unlit.sum())
    return facing_away, unlit


def fit_observations(
    intensities: np.ndarray,
    usable: np.ndarray,
    colour: np.ndarray,
    lights: np.ndarray,
    model: str = "lambertian-robust",
    *,
    roughness_mode: str = "scene",
    region_labels: np.ndarray | None = None,
    max_iter: int | None = None,
    tile_pixels: int | None = None,
    progress=None,
    scene_roughness: float | None = None,
    scene_exposure: float | None = None,
    noise=None,
    loss: str = "l2",
    lambertian: PixelFit | None = None,
    roughness_evidence: bool = True,
    brightest_intensity: float = 1.0,
):
    """The pixel-level core of :func:`estimate_normals`, on P pixels' observations.

    Each pixel is fitted on its own (the rough models share one roughness, fitted
    here on a subsample unless ``scene_roughness`` gives it), so tiles of an image
    can be fitted apart (:mod:`photostereo.tiles`).

    Parameters
    ----------
    intensities : (K, P) float32 or None
        Grey observations (:func:`masked_observations`); ``"lambertian"``, the
        DiLiGenT baseline, clips them at 1 as the official code does, and takes
        None for those of ``colour``, clipped, converted a block at a time
        (:func:`~photostereo.estimate.lambertian.official_baseline`); its
        ``info["clipped_observations"]`` counts the values the clip took.
    usable : (K, P) bool
        Observations neither dark nor saturated.
    colour : (K, P, C) float32
        Per-channel observations, for the albedo.
    lights : (K, 3) float64
        Unit light directions.
    model, roughness_mode, max_iter, tile_pixels, progress :
        As :func:`estimate_normals`.
    region_labels : (P,) int, optional
        For ``roughness_mode="region"``.
    scene_roughness : float, optional
        Rough models: the shared roughness, fitted beforehand (scene mode: used as
        it is; pixel mode: the prior centre), instead of fitting it here.
    scene_exposure : float, optional
        The models not linear in albedo: their exposure, fitted beforehand
        (``info["exposure"]``), instead of fitting it here.
    noise : photostereo.noise.NoiseModel, optional
        The noise model that decided ``usable``; recorded as ``info["noise"]``.
    loss : str
        As :func:`estimate_normals`; a robust loss needs ``noise``.
    lambertian : PixelFit, optional
        ``fit_lambertian_robust(intensities, lights, usable)`` when the caller has
        it already (not for ``"lambertian"``); used instead of fitting it again.
    roughness_evidence : bool
        Rough models fitting one roughness for the scene here, given ``noise``:
        keep the fitted roughness only where it is evidence of roughness
        (:func:`~photostereo.estimate.select.scene_roughness_evidence`), else fit
        at roughness 0 (``info["roughness_evidence"]`` says which and why).
    brightest_intensity : float
        The specular models: the largest light intensity divided out of the images
        (``stack.light_intensities.max()``), for their fallback rule's unlit pixels
        (:func:`~photostereo.estimate.specular.unsupported_pixels`).

    Returns
    -------
    fit : PixelFit
        ``info["invalid_reasons"]`` counts the invalid pixels by cause.
    albedo : (P, C) float64
        Per-channel albedo, NaN where invalid.
    timings : dict
        Seconds of each stage.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.grid_lights(4, 3), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> import numpy as np
    >>> from photostereo.estimate import fit_observations, masked_observations
    >>> intensities, usable = masked_observations(stack)
    >>> fit, albedo, timings = fit_observations(intensities, usable, stack.images[:, stack.mask, :],
    ...                                         stack.light_directions, "lambertian-robust", tile_pixels=100)
    >>> int(fit.valid.sum()), round(float(np.nanmedian(albedo)), 3), fit.info["tiles"]
    (368, 0.6, 4)
    """
    timings: dict[str, float] = {}
    start = time.perf_counter()
    clipped = None
    if model == "lambertian" and intensities is not None:
        clipped = int(np.count_nonzero(intensities > 1.0))
        intensities = np.minimum(intensities, np.float32(1.0))
    if lambertian is not None and model != "lambertian":  # the caller fitted these very observations
        fit, baseline_albedo = lambertian, None
    else:
        fit, baseline_albedo = _fit_lambertian_tiles(intensities, colour, usable, lights, model, tile_pixels,
                                                     progress)
    if clipped is not None:
        fit.info["clipped_observations"] = clipped
    timings["lambertian"] = time.perf_counter() - start
    if model in ROUGH_MODELS:
        t0 = time.perf_counter()
        start_fit = fit
        fit = _fit_rough(start_fit, intensities, usable, lights, model, roughness_mode, region_labels, max_iter,
                         progress, scene_roughness, scene_exposure, noise)
        timings["rough_fit"] = time.perf_counter() - t0
        if (roughness_evidence and noise is not None and roughness_mode == "scene" and scene_roughness is None
                and float(fit.info["roughness"]) > 0.0):
            t0 = time.perf_counter()
            evidence = _roughness_evidence(intensities, usable, lights, start_fit, fit, model, noise)
            if not evidence["admitted"]:  # the model's zero-roughness limit, Lambert's shading
                scene_roughness = 0.0
                fit = _fit_rough(start_fit, intensities, usable, lights, model, roughness_mode, region_labels,
                                 max_iter, None, scene_roughness, scene_exposure, noise)
            fit.info["roughness_evidence"] = evidence
            timings["roughness_evidence"] = time.perf_counter() - t0
    if model in SPECULAR_MODELS:
        from photostereo.estimate.specular import fit_diffuse_specular, lobe_light

        t0 = time.perf_counter()
        fit = fit_diffuse_specular(intensities, usable, lights, fit, model, noise=noise,
                                   roughness_evidence=roughness_evidence, brightest_intensity=brightest_intensity)
        # Highlights are the light's colour: off each channel before its diffuse albedo.
        colour = colour - lobe_light(fit.normals, lights, fit.specular,
                                     fit.info["specular"]["lobe_alphas"])[..., None].astype(np.float32)
        timings["specular_fit"] = time.perf_counter() - t0
    used = None if model == "lambertian" else usable
    if loss != "l2":
        from photostereo.estimate.observations import fit_robust

        t0 = time.perf_counter()
        options = (_rough_options(intensities, usable, roughness_mode, max_iter, scene_roughness, scene_exposure,
                                  noise)
                   if model in ROUGH_MODELS else {} if max_iter is None else {"max_iter": max_iter})
        fit, used = fit_robust(intensities, lights, usable, fit, model, noise, loss, roughness_mode=roughness_mode,
                               regions=region_labels, **options)
        timings["robust_loss"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    albedo_c = _albedo_and_invalid_reasons(fit, colour, usable, used, lights, model, noise, baseline_albedo)
    if model in SPECULAR_MODELS:
        from photostereo.estimate.specular import clamp_diffuse_albedo

        fit.info["specular"]["negative_albedo_clamped"] = clamp_diffuse_albedo(albedo_c, model)
    timings["albedo"] = time.perf_counter() - t0
    return fit, albedo_c, timings


def _fit_lambertian_tiles(intensities, colour, usable, lights, model, tile_pixels,
                          progress) -> tuple[PixelFit, np.ndarray | None]:
    """The Lambertian stage of :func:`fit_observations`, ``tile_pixels`` pixels at a time.

    ``"lambertian"`` fits every observation (the DiLiGenT baseline,
    :func:`~photostereo.estimate.lambertian.official_baseline`, whose one pass over the
    data also gives the (P, C) albedo, returned second; None for the other models),
    any other model the usable ones; the result starts the rough models' fit.
    """
    p = colour.shape[1]
    tile = tile_pixels or max(p, 1)
    parts, baseline_albedo = [], []
    for first in range(0, p, tile):
        sl = slice(first, min(p, first + tile))
        if model == "lambertian":
            part, albedo_part = official_baseline(None if intensities is None else intensities[:, sl],
                                                  colour[:, sl], lights)
            parts.append(part)
            baseline_albedo.append(albedo_part)
        else:
            parts.append(fit_lambertian_robust(intensities[:, sl], lights, usable[:, sl]))
        if progress is not None and tile_pixels is not None:
            progress(sl.stop, p)
    if not parts:  # no pixel
        return official_baseline(intensities, colour, lights) if model == "lambertian" else (
            fit_lambertian(intensities, lights, usable), None)
    fit = _concatenate(parts)
    if model == "lambertian" and intensities is None:  # each tile counted what its conversion clipped
        fit.info["clipped_observations"] = sum(part.info["clipped_observations"] for part in parts)
    return fit, np.concatenate(baseline_albedo) if model == "lambertian" else None


def _roughness_evidence(intensities, usable, lights, lambertian, rough, model, noise) -> dict:
    """Whether ``rough``'s scene roughness is kept: its own evidence
    (:func:`~photostereo.estimate.select.scene_roughness_evidence`) or, where that declines it
    for a model other than the reference, the qualitative Oren-Nayar's on the same light
    (:func:`~photostereo.estimate.select.reference_roughness_evidence`), under ``reference``."""
    from photostereo.estimate.select import REFERENCE_ROUGH_MODEL, reference_roughness_evidence, \
        scene_roughness_evidence

    evidence = scene_roughness_evidence(intensities, usable, lights, lambertian, rough, model, noise)
    if evidence["admitted"] or model == REFERENCE_ROUGH_MODEL:
        return evidence
    reference = reference_roughness_evidence(intensities, usable, lights, lambertian, noise)
    if not (reference["admitted"] and reference["judged"]):
        return {**evidence, "reference": reference}
    return {**evidence, "admitted": True, "reference": reference,
            "summary": f"{model} roughness {evidence['fitted_roughness']:.3f} ({evidence['roughness_unit']}): "
                       f"{evidence['reason']}; kept, as {REFERENCE_ROUGH_MODEL}'s scene roughness "
                       f"{reference['fitted_roughness']:.3f} ({reference['roughness_unit']}) on the same light is "
                       f"evidence of roughness ({reference['reason']})"}


def _fit_rough(fit, intensities, usable, lights, model, roughness_mode, region_labels, max_iter, progress,
               scene_roughness, scene_exposure, noise) -> PixelFit:
    """The rough model's fit of :func:`fit_observations`, started from the Lambertian ``fit``.

    Pixels invalid in the Lambertian fit start from (0, 0, 1) and stay invalid.
    """
    from photostereo.estimate.oren_nayar import fit_oren_nayar

    kwargs = _rough_options(intensities, usable, roughness_mode, max_iter, scene_roughness, scene_exposure, noise)
    good = fit.valid
    init = np.where(good[:, None], fit.normals, np.array([0.0, 0.0, 1.0]))
    rough = fit_oren_nayar(intensities, lights, usable, init, np.nan_to_num(fit.albedo, nan=0.0),
                           model=model, roughness_mode=roughness_mode, regions=region_labels,
                           progress=progress, **kwargs)
    rough.valid &= good
    rough.info.setdefault("model", model)
    return rough


def _rough_options(intensities, usable, roughness_mode, max_iter, scene_roughness, scene_exposure, noise) -> dict:
    """The keyword arguments of :func:`~photostereo.estimate.oren_nayar.fit_oren_nayar` that
    :func:`fit_observations` passes on: the iteration limit, a given shared roughness and
    exposure, and in pixel mode each pixel's mean noise variance (for the prior)."""
    kwargs = {} if max_iter is None else {"max_iter": max_iter}
    if scene_roughness is not None:
        kwargs.update(roughness_init=scene_roughness, roughness_fixed=True)
    if scene_exposure is not None:
        kwargs["exposure"] = scene_exposure
    if noise is not None and roughness_mode == "pixel":
        variance = np.where(usable, noise.variance(np.nan_to_num(intensities)), 0.0)
        kwargs["noise_variance"] = variance.sum(axis=0) / np.maximum(usable.sum(axis=0), 1)
    return kwargs


def _albedo_and_invalid_reasons(fit: PixelFit, colour, usable, used, lights, model, noise,
                                baseline_albedo) -> np.ndarray:
    """The (P, C) per-channel albedo of ``fit`` (NaN where invalid), weighting the
    observations by ``used`` ((K, P) bool or weights; None: all), or the official
    baseline's own ``baseline_albedo``; records in ``fit.info`` the noise model and
    why pixels are invalid."""
    if baseline_albedo is not None:  # its albedo came out of the fit's own pass over the data
        albedo_c = baseline_albedo
    else:
        albedo_c = _shaded_channel_albedo(colour, model, fit.normals, lights, fit.roughness, used)
        if fit.info.get("exposure") is not None and fit.roughness is not None:
            albedo_c = _channel_albedo_not_linear(colour, model, fit, lights, used, albedo_c)
    albedo_c[~fit.valid] = np.nan
    p = fit.normals.shape[0]
    few = (observation_counts(usable) < MIN_OBSERVATIONS) if model != "lambertian" else np.zeros(p, dtype=bool)
    if noise is not None:
        fit.info["noise"] = noise.as_dict()
    fit.info["invalid_reasons"] = {
        "fewer_than_3_usable_observations": int((~fit.valid & few).sum()),
        "degenerate_or_ill_conditioned": int((~fit.valid & ~few).sum()),
    }
    return albedo_c


CHANNEL_ALBEDO_ROUNDS = 8
"""Most accelerated rounds (two fixed-point steps each) of :func:`_channel_albedo_not_linear`;
noise-free EON renders at albedo 0.3 to 0.9, r 0.3 to 0.8 settle to 1e-7 in 2 or 3."""


def _channel_albedo_not_linear(colour, model: str, fit: PixelFit, lights, used, start) -> np.ndarray:
    """(P, C) float64 per-channel albedo (image units) of a model not linear in albedo.

    Such a fit predicts ``y_c = g * radiance(a_c / g)`` (``g`` its exposure), whose
    multiple-scattering term grows with the reflectance ``a_c / g``: the scale of the
    shading at albedo 1 (``start``, from :func:`channel_albedo`) credits every channel
    with a white surface's interreflection and comes out low (EON at albedo 0.5, r 0.3:
    0.483). Each channel's albedo is the least-squares scale of the shading per unit
    albedo at its own reflectance, a fixed point ``a = T(a)`` reached from ``start`` by
    Aitken's extrapolation of two steps at a time (the shading changes little with the
    albedo, so each step alone shrinks the error only a few times).
    """
    from photostereo.estimate.oren_nayar import unit_shading

    exposure = float(fit.info["exposure"])
    normals = np.nan_to_num(fit.normals)
    roughness = np.broadcast_to(np.nan_to_num(np.asarray(fit.roughness, dtype=np.float64)), (normals.shape[0],))
    albedo = np.array(start, dtype=np.float64)
    for c in range(albedo.shape[1]):
        fitted = np.flatnonzero(np.isfinite(albedo[:, c]) & (albedo[:, c] > 0))
        pixel_normals, pixel_roughness = normals[fitted], roughness[fitted]
        observed, seen = colour[:, fitted, c:c + 1], None if used is None else used[:, fitted]

        def step(values):
            shading = unit_shading(model, pixel_normals, lights, pixel_roughness, values / exposure)
            return channel_albedo(observed, shading, seen)[:, 0]

        values = albedo[fitted, c]
        for _ in range(CHANNEL_ALBEDO_ROUNDS):
            once = step(values)
            twice = step(once)
            curvature = twice - 2.0 * once + values
            with np.errstate(invalid="ignore", divide="ignore"):
                extrapolated = values - (once - values) ** 2 / curvature
            # where the two steps do not shrink like a contraction, or leave the albedo's range, take the second
            values_next = np.where(np.isfinite(extrapolated) & (extrapolated > 0) & (np.abs(curvature) > 0),
                                   extrapolated, twice)
            settled = not np.any(np.abs(values_next - twice) > 1e-7 * np.abs(values_next))
            values = values_next
            if settled:
                break
        albedo[fitted, c] = values
    return albedo


def _concatenate(parts: list[PixelFit]) -> PixelFit:
    if len(parts) == 1:
        return parts[0]
    return PixelFit(
        normals=np.concatenate([f.normals for f in parts]),
        albedo=np.concatenate([f.albedo for f in parts]),
        valid=np.concatenate([f.valid for f in parts]),
        residual=np.concatenate([f.residual for f in parts]),
        info={**parts[0].info, "tiles": len(parts),
              "invalid_pixels": int(sum(f.info.get("invalid_pixels", 0) for f in parts))},
    )


def to_maps(mask: np.ndarray, num_lights: int, fit: PixelFit, albedo_c: np.ndarray, model: str,
            timings: dict) -> NormalEstimate:
    """Scatter P pixels' fit over the True pixels of an (H, W) bool ``mask``."""
    h, w = mask.shape
    inside = np.flatnonzero(mask)  # once: indexing by it is twice as fast as by the boolean mask, each time

    def scatter(values, fill, dtype, trailing=()):
        out = np.full((h, w) + trailing, fill, dtype=dtype)
        out.reshape((h * w,) + trailing)[inside] = values
        return out

    valid = scatter(fit.valid, False, bool)
    normals = scatter(np.where(fit.valid[:, None], fit.normals, np.nan), np.nan, np.float32, (3,))
    info = dict(fit.info)
    info.update(model=model, timings=timings, pixels=int(mask.sum()), lights=int(num_lights),
                invalid_pixels=int((mask & ~valid).sum()))
    return NormalEstimate(
        normals=normals,
        albedo=scatter(albedo_c, np.nan, np.float32, (albedo_c.shape[1],)),
        valid=valid,
        residual=scatter(fit.residual, np.nan, np.float32),
        roughness=None if fit.roughness is None else scatter(fit.roughness, np.nan, np.float32),
        uncertainty=None if fit.uncertainty is None else scatter(fit.uncertainty, np.nan, np.float32),
        iterations=None if fit.iterations is None else scatter(fit.iterations, 0, np.int32),
        converged=None if fit.converged is None else scatter(fit.converged, False, bool),
        specular=None if fit.specular is None else scatter(fit.specular, np.nan, np.float32,
                                                            (fit.specular.shape[1],)),
        info=info,
    )
