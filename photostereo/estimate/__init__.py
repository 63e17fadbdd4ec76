"""Normal estimation: from an :class:`~photostereo.stack.ImageStack` to normal maps.

The pixel-level solvers (:func:`fit_lambertian`, :func:`fit_lambertian_robust`,
and the Oren-Nayar solver) work on (K, P) observation arrays; this module maps
a stack's masked pixels to them, tile by tile, and back to (H, W) maps.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from photostereo.conventions import check_array, check_int, check_option, check_type
from photostereo.errors import PhotostereoError
from photostereo.estimate._result import NormalEstimate, PixelFit
from photostereo.estimate.lambertian import (
    MIN_OBSERVATIONS,
    fit_lambertian,
    fit_lambertian_robust,
    light_condition_number,
    observation_noise,
)
from photostereo.estimate.specular import SPECULAR_MODELS
from photostereo.stack import ImageStack

LAMBERTIAN_MODELS = ("lambertian", "lambertian-robust")
ROUGH_MODELS = ("oren-nayar", "oren-nayar-full", "fujii", "eon")
AUTO = "auto"
"""Choose the model and the roughness granularity from the data (:mod:`photostereo.estimate.select`)."""
MODELS = LAMBERTIAN_MODELS + ROUGH_MODELS + SPECULAR_MODELS + (AUTO,)

__all__ = [
    "MODELS", "NormalEstimate", "PixelFit", "estimate_normals", "fit_lambertian",
    "fit_lambertian_robust", "fit_observations", "distrust_unseen_and_unlit", "light_condition_number", "masked_observations",
    "channel_albedo", "to_maps",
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
    """
    grey = stack.grey(clip=clip)
    return grey[:, stack.mask], stack.valid_observations()[:, stack.mask]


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
    """
    w = np.ones(shading.shape) if used is None else used.astype(np.float64)
    s = shading * w
    den = (s * shading).sum(axis=0)
    num = np.einsum("kp,kpc->pc", s, colour.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den[:, None] > 0, num / den[:, None], np.nan)


def _unit_shading(model: str, normals: np.ndarray, lights: np.ndarray, roughness) -> np.ndarray:
    """(K, P) radiance with albedo 1; NaN normals give 0."""
    n = np.nan_to_num(normals)
    if model in LAMBERTIAN_MODELS:
        return np.maximum(lights @ n.T, 0.0)
    from photostereo.reflectance import radiance

    if model in SPECULAR_MODELS:  # the diffuse part: the albedo is the diffuse reflectance
        from photostereo.estimate.specular import DIFFUSE_MODELS

        model = DIFFUSE_MODELS[model]
        if roughness is None:  # a Lambertian diffuse part
            return np.maximum(lights @ n.T, 0.0)
    return radiance(model, n, lights, 1.0, np.nan_to_num(roughness))


ROUGHNESS_MODES = ("scene", "region", "pixel")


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

    Returns
    -------
    estimate : NormalEstimate

    Raises
    ------
    PhotostereoError
        Naming the argument that is wrong.
    """
    check_type("stack", stack, ImageStack, "an ImageStack (photostereo.load_stack or ImageStack.from_arrays)")
    check_option("model", model, MODELS)
    check_option("roughness_mode", roughness_mode, ROUGHNESS_MODES)
    if regions is not None:
        regions = check_array("regions", regions, stack.shape, dtype_kind="iub")
    check_int("max_iter", max_iter, 1, optional=True)
    check_int("tile_pixels", tile_pixels, 1, optional=True)
    check_type("progress", progress, Callable, "a callable progress(done, total)", optional=True)
    start = time.perf_counter()
    intensities, usable = masked_observations(stack)
    if trim is not None and model == "lambertian":
        raise PhotostereoError("trim: the official 'lambertian' baseline uses every observation; "
                               "trim with 'lambertian-robust' or another model")
    colour = stack.images[:, stack.mask, :]
    if usable.sum(axis=0).max(initial=0) < 3 and model != "lambertian":
        raise PhotostereoError("images: no pixel has three usable (neither dark nor saturated) observations")
    region_labels = None
    if model in ROUGH_MODELS and roughness_mode == "region":
        if regions is None:
            raise PhotostereoError("regions: roughness_mode='region' needs a region map")
        region_labels = np.asarray(regions)[stack.mask]
    noise = None
    if model in ROUGH_MODELS + SPECULAR_MODELS + (AUTO,):  # the noise, not the exposure, says which observations are dark
        noise = observation_noise(intensities, stack.light_directions, usable, stack.mask)
    saturated = stack.saturated[:, stack.mask]
    if noise is not None and (model != AUTO or trim is not None):
        usable = noise.usable(intensities, saturated)  # auto untrimmed takes this itself, from saturated
    if trim is not None:
        from photostereo.estimate.observations import rank_trim

        # Trim the set the fit would use; auto then decides on the trimmed set too.
        usable = rank_trim(intensities, usable, trim)
        saturated = None
    if model == AUTO:  # decides the model and the roughness mode itself
        from photostereo.estimate.select import fit_auto

        fit, albedo_c, timings, model = fit_auto(intensities, usable, colour, stack.light_directions, stack.mask,
                                                 max_iter=max_iter, tile_pixels=tile_pixels, progress=progress,
                                                 noise=noise, saturated=saturated)
    else:
        fit, albedo_c, timings = fit_observations(
            intensities, usable, colour, stack.light_directions, model, roughness_mode=roughness_mode,
            region_labels=region_labels, max_iter=max_iter, tile_pixels=tile_pixels, progress=progress, noise=noise)
    distrust_unseen_and_unlit(fit, albedo_c, model)
    timings["total"] = time.perf_counter() - start
    estimate = to_maps(stack.mask, stack.num_lights, fit, albedo_c, model, timings)
    if trim is not None:
        estimate.info["observations"] = {"rule": "rank_trim", "darkest": float(trim[0]),
                                         "brightest": float(trim[1]),
                                         "mean_kept": float(usable.sum(axis=0).mean())}
    return estimate


FACING_AWAY_NZ = 0.0
"""A normal with ``n_z`` at or below this faces away from the camera (orthographic view
along +z): no visible surface has it, so its pixel is invalid."""

LOW_SIGNAL_ALBEDO = 1.0 / 255.0
"""A pixel whose fitted grey albedo is below this (the dark level of
:data:`photostereo.io.DARK_FRACTION`) is invalid: even a light along its normal would
read no brighter than a shadow, so the observations it was fitted on are noise."""


def distrust_unseen_and_unlit(fit: PixelFit, albedo: np.ndarray, model: str) -> tuple[np.ndarray, np.ndarray]:
    """Mark invalid, in place, the pixels whose estimate cannot be a visible, lit surface.

    The rule: a pixel is invalid when its normal faces away, ``n_z <=``
    :data:`FACING_AWAY_NZ` (0), or its grey albedo is below :data:`LOW_SIGNAL_ALBEDO`
    (1/255 of full scale). On the UW owl the first rule takes 12 pixels of its glossy
    dark pupils (robust Lambertian), whose normals, integrated, made needles from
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

    Returns
    -------
    facing_away, unlit : (P,) bool
        The pixels made invalid by each rule.
    """
    checked = fit.valid & (model != "lambertian")
    with np.errstate(invalid="ignore"):
        facing_away = checked & ~(fit.normals[:, 2] > FACING_AWAY_NZ)
        unlit = checked & ~facing_away & ~(fit.albedo >= LOW_SIGNAL_ALBEDO)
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
    noise=None,
):
    """The pixel-level core of :func:`estimate_normals`, on P pixels' observations.

    Each pixel is fitted on its own (the rough models share one roughness, fitted
    here on a subsample unless ``scene_roughness`` gives it), so tiles of an image
    can be fitted apart (:mod:`photostereo.tiles`).

    Parameters
    ----------
    intensities : (K, P) float32
        Grey observations (:func:`masked_observations`); ``"lambertian"``, the
        DiLiGenT baseline, clips them at 1 as the official code does.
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
    noise : photostereo.noise.NoiseModel, optional
        The noise model that decided ``usable``; recorded as ``info["noise"]``.

    Returns
    -------
    fit : PixelFit
        ``info["invalid_reasons"]`` counts the invalid pixels by cause.
    albedo : (P, C) float64
        Per-channel albedo, NaN where invalid.
    timings : dict
        Seconds of each stage.
    """
    timings: dict[str, float] = {}
    start = time.perf_counter()
    if model == "lambertian":
        intensities = np.minimum(intensities, np.float32(1.0))
    p = intensities.shape[1]
    tile = tile_pixels or max(p, 1)
    parts = []
    for first in range(0, p, tile):
        sl = slice(first, min(p, first + tile))
        if model == "lambertian":
            parts.append(fit_lambertian(intensities[:, sl], lights))
        else:
            parts.append(fit_lambertian_robust(intensities[:, sl], lights, usable[:, sl]))
        if progress is not None and tile_pixels is not None:
            progress(sl.stop, p)
    fit = _concatenate(parts) if parts else fit_lambertian(intensities, lights, usable)
    timings["lambertian"] = time.perf_counter() - start
    used = None if model == "lambertian" else usable
    if model in ROUGH_MODELS:
        from photostereo.estimate.oren_nayar import fit_oren_nayar

        t0 = time.perf_counter()
        kwargs = {} if max_iter is None else {"max_iter": max_iter}
        if scene_roughness is not None:
            kwargs.update(roughness_init=scene_roughness, roughness_fixed=True)
        if noise is not None and roughness_mode == "pixel":
            variance = np.where(usable, noise.variance(np.nan_to_num(intensities)), 0.0)
            kwargs["noise_variance"] = variance.sum(axis=0) / np.maximum(usable.sum(axis=0), 1)
        good = fit.valid
        init = np.where(good[:, None], fit.normals, np.array([0.0, 0.0, 1.0]))
        rough = fit_oren_nayar(intensities, lights, usable, init, np.nan_to_num(fit.albedo, nan=0.0),
                               model=model, roughness_mode=roughness_mode, regions=region_labels,
                               progress=progress, **kwargs)
        rough.valid &= good
        rough.info.setdefault("model", model)
        fit = rough
        timings["rough_fit"] = time.perf_counter() - t0
    if model in SPECULAR_MODELS:
        from photostereo.estimate.specular import fit_diffuse_specular, lobe_light

        t0 = time.perf_counter()
        fit = fit_diffuse_specular(intensities, usable, lights, fit, model, noise=noise)
        # Highlights are the light's colour: off each channel before its diffuse albedo.
        colour = colour - lobe_light(fit.normals, lights, fit.specular,
                                     fit.info["specular"]["lobe_alphas"])[..., None].astype(np.float32)
        timings["specular_fit"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    shading = _unit_shading(model, fit.normals, lights, fit.roughness)
    albedo_c = channel_albedo(colour, shading, used)
    albedo_c[~fit.valid] = np.nan
    few = (usable.sum(axis=0) < MIN_OBSERVATIONS) if model != "lambertian" else np.zeros(p, dtype=bool)
    if noise is not None:
        fit.info["noise"] = noise.as_dict()
    fit.info["invalid_reasons"] = {
        "fewer_than_3_usable_observations": int((~fit.valid & few).sum()),
        "degenerate_or_ill_conditioned": int((~fit.valid & ~few).sum()),
    }
    timings["albedo"] = time.perf_counter() - t0
    return fit, albedo_c, timings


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

    def scatter(values, fill, dtype, trailing=()):
        out = np.full((h, w) + trailing, fill, dtype=dtype)
        out[mask] = values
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
