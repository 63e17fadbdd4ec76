"""The whole job in memory: stack -> normals -> height -> mesh (no file I/O here)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from photostereo.conventions import check_option, check_type, shown
from photostereo.errors import PhotostereoError
from photostereo.estimate import AUTO, MODELS, NormalEstimate, check_estimate_options, estimate_normals, model_options
from photostereo.evaluate import angular_error, error_statistics
from photostereo.stack import ImageStack

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "Reconstruction", "albedo_colours", "integration_weights", "SHAPE_AWARE", "SHAPE_AWARE_AUTO",
    "SHAPE_AWARE_MIN_BOUNCED", "SHAPE_AWARE_SEEN_RANGE", "SHAPE_AWARE_GRID_PIXELS",
    "shape_aware_decision", "shape_aware_passes", "held_out_light_error", "refined_stack", "reconstruct",
]


@dataclass
class Reconstruction:
    """Everything a reconstruction produced.

    Attributes
    ----------
    estimate : NormalEstimate
    height : (H, W) float32
        Pixel units along +z, NaN outside the valid mask.
    integration : object
        The integrator's result object (method, iterations, residual, seconds).
    mesh : trimesh.Trimesh or None
    mesh_skipped : str or None
        Why no mesh was made although one was asked for (the mesher's message: the
        valid pixels hold no 2x2 block to triangulate); the rest is complete.
    error : (H, W) float64 or None
        Angular error in degrees where the stack has ground truth.
    error_stats : dict or None
    timings : dict
        Wall seconds of each stage.
    model, integrator : str
        As requested of :func:`reconstruct` (``estimate.info["model"]`` is the
        model ``"auto"`` chose).
    estimate_options : dict
        The options passed to the estimation.
    stack_info : dict
        The stack's size, bit depth, mask pixels, observation counts and source,
        as ``report.json`` gives them (:func:`photostereo.output.stack_summary`).

    :func:`photostereo.save` writes it to a folder as ``photostereo reconstruct`` does.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] Queau, Y., Durou, J.-D., & Aujol, J.-F. (2018). Normal integration: a survey.
           Journal of Mathematical Imaging and Vision, 60(4), 576-593.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> from photostereo.pipeline import reconstruct
    >>> result = reconstruct(stack, "lambertian-robust")
    >>> result.height.shape, round(result.error_stats["mean"], 2), len(result.mesh.faces) > 0
    ((24, 24), 0.0, True)
    """

    estimate: NormalEstimate
    height: np.ndarray
    integration: object
    mesh: object | None
    error: np.ndarray | None = None
    error_stats: dict | None = None
    timings: dict = field(default_factory=dict)
    model: str = AUTO
    integrator: str = "lsq"
    estimate_options: dict = field(default_factory=dict)
    stack_info: dict = field(default_factory=dict)
    mesh_skipped: str | None = None

    def __repr__(self) -> str:
        est = self.estimate
        h, w = self.height.shape
        heights = self.height[np.isfinite(self.height)]
        span = f"height {heights.min():.4g}..{heights.max():.4g} px" if heights.size else "no height"
        chosen = est.info.get("model", self.model)
        model = repr(self.model) + (f" (chose {chosen!r})" if chosen != self.model else "")
        mesh = (f"mesh {len(self.mesh.vertices)} vertices, {len(self.mesh.faces)} faces"
                if self.mesh is not None else "no mesh" + (f" ({self.mesh_skipped})" if self.mesh_skipped else ""))
        error = (f", angular error mean {self.error_stats['mean']:.3g} deg, median {self.error_stats['median']:.3g} deg"
                 if self.error_stats else "")
        return (f"Reconstruction(model {model}, {w}x{h} px, {int(est.valid.sum())} valid pixels, {span},\n"
                f"  {self.integration!r},\n"
                f"  {mesh}{error}, {sum(self.timings.values()):.3g} s)")


def albedo_colours(albedo: np.ndarray) -> np.ndarray:
    """(H, W, C) albedo scaled to [0, 1] by its 99.5th percentile, for display.

    One factor for all channels, so the colour balance is kept.

    References
    ----------
    .. [1] The OUTDIR layout of the README, section "What OUTDIR holds".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.pipeline import albedo_colours
    >>> albedo_colours(np.array([[[0.2, 0.4, 0.8]], [[np.nan, 0.1, 0.1]]])).round(3).tolist()
    [[[0.253, 0.505, 1.0]], [[0.0, 0.126, 0.126]]]
    """
    finite = albedo[np.isfinite(albedo)]
    top = float(np.percentile(finite, 99.5)) if finite.size else 1.0
    return np.clip(np.nan_to_num(albedo / max(top, 1e-12)), 0.0, 1.0)


GRAZING_NZ = 0.3
"""Normals with ``n_z`` below this (more than 72.5 degrees from the view) weigh less in
the least-squares integration (:func:`integration_weights`); the constant of
:data:`photostereo.integrate.BILATERAL_GRAZING_NZ`."""

WEIGHT_FLOOR = 1e-4
"""Smallest integration weight: keeps every pair of the mask in the system."""


def integration_weights(estimate: NormalEstimate) -> np.ndarray:
    """Per-pixel confidence of the normals, for :func:`photostereo.integrate.integrate_lsq`.

    An inverse variance of the slope, up to a factor. The slope ``-n_x / n_z`` of
    a normal with angular error ``e`` is off by about ``e / n_z^2``, so a pixel
    weighs ``min(1, n_z / GRAZING_NZ)^4``; where the estimate has an uncertainty
    map (the rough models' angular standard deviation ``u``), also
    ``min(1, u_median / u)^2``, so that pixels less certain than the typical one
    pull their neighbours less. Floored at :data:`WEIGHT_FLOOR`.

    Parameters
    ----------
    estimate : NormalEstimate

    Returns
    -------
    weights : (H, W) float64
        In [WEIGHT_FLOOR, 1] on the valid pixels, 0 elsewhere.

    References
    ----------
    .. [1] Queau, Y., Durou, J.-D., & Aujol, J.-F. (2018). Normal integration: a survey.
           Journal of Mathematical Imaging and Vision, 60(4), 576-593.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> import numpy as np
    >>> from photostereo.estimate import estimate_normals
    >>> from photostereo.pipeline import integration_weights
    >>> weights = integration_weights(estimate_normals(stack, "lambertian-robust"))
    >>> float(weights.max()), bool(weights[0, 0] == 0.0), round(float(weights[stack.mask].min()), 4)
    (1.0, True, 0.0415)
    """
    valid = estimate.valid
    nz = np.nan_to_num(estimate.normals[..., 2].astype(np.float64))
    weights = np.minimum(np.maximum(nz, 0.0) / GRAZING_NZ, 1.0) ** 4
    if estimate.uncertainty is not None:
        u = estimate.uncertainty.astype(np.float64)
        known = valid & np.isfinite(u) & (u > 0)
        if known.any():
            typical = float(np.median(u[known]))
            weights = np.where(known, weights * np.minimum(1.0, typical / np.where(known, u, 1.0)) ** 2, weights)
    return np.where(valid, np.maximum(weights, WEIGHT_FLOOR), 0.0)


SHAPE_AWARE = ("shadows", "shadows+interreflections")
"""What the shape-aware loop of :func:`reconstruct` takes from the recovered shape."""

SHAPE_AWARE_AUTO = "auto"
"""The default of :func:`reconstruct`: the passes with interreflections where the recovered
shape lights itself (:func:`shape_aware_decision`), none elsewhere. The decision costs one
integration and the one-bounce estimate on a grid of :data:`SHAPE_AWARE_GRID_PIXELS`
pixels; the passes, where they run, up to three integrations, shadow marches and estimates,
their one-bounce estimate being on that grid too."""

SHAPE_AWARE_PASSES = 3
"""Most re-estimations of the shape-aware loop after the first estimate."""

SHAPE_AWARE_TOLERANCE_DEG = 0.25
"""The loop stops once a pass moves the normals by less than this on average (degrees)."""


SHAPE_AWARE_MIN_BOUNCED = 0.03
"""``shape_aware="auto"`` runs the passes (with interreflections) where the first estimate's
shape reflects at least this share of the observed light onto itself
(:func:`shape_aware_decision`, after ``auto``). Our Cycles renders of rough concave objects
(bowl, egg crate, grooves): 7.6, 11.3 and 10.1%, where the passes took the pixels off by over
10 deg from 0.4 / 5.9 / 12.1% to 0.1 / 0.0 / 6.0%; the ten DiLiGenT crops at most 0.57%
(buddha), the DiLiGenT ball and UW gray 0."""

SHAPE_AWARE_SEEN_RANGE = (0.3, 3.0)
"""... and where the images show, in the cast shadows that shape predicts, between these
multiples of the bounced light it predicts there. Our Cycles renders show 0.63 / 0.69 /
0.73 of it. Below, the shadows are black: a render without interreflections (a bumps
render of our tests: 0.05, with 3.2% of its light predicted bounced, where the passes took
0.15 deg to 1.34). Above, direct light falls where the shape predicts shadow, so the
shape's shadows are not to be trusted (bench_memory's wavy bowl, rendered without cast
shadows: 4.05; the DiLiGenT crops 0.5-20)."""

SHAPE_AWARE_GRID_PIXELS = 4096
"""Mask pixels of the grid (every ``stride``-th row and column) between which the shape-aware
passes exchange light (:func:`photostereo.visibility.interreflection`, patches of 4 x 4 of its
pixels: about 256 emitters), and on which :func:`shape_aware_decision` estimates it, so that
the one-bounce estimate costs the same at any size (its cost grows with the square of the
grid's pixels): two passes took 9.6 s on a 400 x 400 RGB render under 48 lights, most of it
the two estimates. On our 128 x 128 Cycles renders (every 2nd row and column) the passes
took the mean error to 0.69, 1.36 and 2.53 deg (bowl, egg crate, grooves); with 16384 pixels
(all of them) to 0.70, 1.51 and 3.75, with 1024 to 0.64, 1.94 and 3.13. Chosen for the
cost, but with those figures seen."""


def shape_aware_decision(stack: ImageStack, est: NormalEstimate, integrator: str = "lsq",
                         integrate_options: dict | None = None) -> dict:
    """Whether the shape-aware passes pay: does the recovered shape light itself?

    The first estimate is integrated; on every ``stride``-th row and column (about
    :data:`SHAPE_AWARE_GRID_PIXELS` pixels, heights in that grid's pixel units) the
    cast shadows and the one-bounce interreflected light of that shape
    (:mod:`photostereo.visibility`) are computed, and the passes run where the
    interreflected share of the observed light reaches :data:`SHAPE_AWARE_MIN_BOUNCED`
    and the images show that light in the predicted cast shadows
    (:data:`SHAPE_AWARE_SEEN_RANGE`).
    A convex object neither shadows nor lights itself, and there the passes cost time
    for nothing.

    Parameters
    ----------
    stack : ImageStack
    est : NormalEstimate
        The first estimate.
    integrator : str
    integrate_options : dict, optional
        The orthographic integration of the passes.

    Returns
    -------
    decision : dict
        ``run`` (bool), ``interreflected_fraction`` (of the grid's observed light),
        ``seen_in_cast_shadows`` (the observed over the predicted light there; None
        where the shape predicts next to none),
        ``cast_shadowed_fraction`` (of its observations), ``threshold``, ``stride``.

    References
    ----------
    .. [1] Nayar, S. K., Ikeuchi, K., & Kanade, T. (1991). Shape from interreflections.
           International Journal of Computer Vision, 6(3), 173-195.
    .. [2] The shape-aware reconstruction of the README, section "Using it"
           (``--shape-aware``).

    Examples
    --------
    A sphere does not light itself:

    >>> from photostereo import synthetic
    >>> from photostereo.estimate import estimate_normals
    >>> from photostereo.pipeline import shape_aware_decision
    >>> stack = synthetic.render(synthetic.sphere((32, 32)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> decision = shape_aware_decision(stack, estimate_normals(stack, "lambertian-robust"))
    >>> decision["run"], decision["interreflected_fraction"]
    (False, 0.0)
    """
    return _decision_on(stack, est, _orthographic_height(est, integrator, integrate_options or {}))


def _grid_stride(valid: np.ndarray) -> int:
    """The stride of the shape-aware grid over the (H, W) bool ``valid`` pixels: about
    :data:`SHAPE_AWARE_GRID_PIXELS` of them (:func:`photostereo.visibility.grid_stride`)."""
    from photostereo.visibility import grid_stride

    return grid_stride(int(valid.sum()), SHAPE_AWARE_GRID_PIXELS)


def _decision_on(stack: ImageStack, est: NormalEstimate, height: np.ndarray) -> dict:
    """:func:`shape_aware_decision` on the first estimate's (H, W) ``height``, integrated already."""
    from photostereo.visibility import cast_shadow_masks, grid_slices, interreflection

    stride = _grid_stride(est.valid)
    slices = grid_slices(est.valid, stride)
    if slices is None:
        return {"run": False, "interreflected_fraction": 0.0, "seen_in_cast_shadows": None,
                "cast_shadowed_fraction": 0.0, "threshold": SHAPE_AWARE_MIN_BOUNCED, "stride": stride}
    grid = slices[1]
    valid = est.valid[grid]
    coarse = height[grid] / stride  # in the grid's pixels
    lights = stack.light_directions
    shadowed = cast_shadow_masks(coarse, lights, valid)
    bounced = interreflection(coarse, est.normals[grid], est.albedo[grid], lights, valid, shadowed)
    images = np.maximum(stack.images[(slice(None),) + grid][:, valid], 0.0)
    observed, predicted = images.sum(), bounced[:, valid]
    fraction = float(predicted.sum() / observed) if observed > 0 else 0.0
    # In the cast shadows the shape predicts, all the light there is bounced light: a capture
    # shows it, a render without interreflections is black there.
    in_shadow = shadowed[:, valid]
    expected = predicted[in_shadow].sum()
    seen = float(images[in_shadow].sum() / expected) if expected > 1e-6 * observed else None
    low, high = SHAPE_AWARE_SEEN_RANGE
    return {"run": fraction >= SHAPE_AWARE_MIN_BOUNCED and seen is not None and low <= seen <= high,
            "interreflected_fraction": round(fraction, 6),
            "seen_in_cast_shadows": None if seen is None else round(seen, 4),
            "cast_shadowed_fraction": float(in_shadow.mean()) if valid.any() else 0.0,
            "threshold": SHAPE_AWARE_MIN_BOUNCED, "stride": stride}


def _decide_shape_aware(stack, est, model, integrator, integrate_options, estimator):
    """``shape_aware="auto"``: the mode to run (None for none), the decision's record, and the
    first estimate's integration (:func:`_integrate_estimate`'s, which :func:`reconstruct`
    keeps where no pass runs; None where the passes are not possible)."""
    try:
        _check_shape_aware(model, integrator, estimator, integrate_options)
    except PhotostereoError as exc:  # the passes are not possible here: auto runs none
        return None, {"run": False, "why_not": str(exc).removeprefix("shape_aware: ")}, None
    first = _integrate_estimate(est, integrator, integrate_options)
    decision = _decision_on(stack, est, first[0])
    return ("shadows+interreflections" if decision["run"] else None), decision, first


def _check_shape_aware(model: str, integrator: str, estimator, integrate_options: dict) -> None:
    if model == "lambertian":
        raise PhotostereoError("shape_aware: the official 'lambertian' baseline uses every observation; "
                               "use 'lambertian-robust' or another model")
    if estimator is not None:
        raise PhotostereoError("shape_aware: needs the whole stack in memory (not a banded or custom estimator)")
    if integrate_options.get("K") is not None:
        raise PhotostereoError("shape_aware: needs an orthographic height field (no camera matrix K)")


def _orthographic_height(est: NormalEstimate, integrator: str, integrate_options: dict) -> np.ndarray:
    """(H, W) height of the estimate, as :func:`reconstruct` integrates it (no ``K`` here)."""
    return _integrate_estimate(est, integrator, integrate_options)[0]


def _first_choice(est: NormalEstimate, model: str, options: dict) -> tuple[str, dict]:
    """The model and options of the passes: ``"auto"``'s choice on the stack as given, kept.

    Decided again on the corrected images, auto flipped between passes: on our Cycles
    bowl it chose Fujii (1.12 deg), then, with the interreflections taken off, declined
    roughness and fitted lobes (5.09 deg after the passes, against 0.70 for Fujii kept).
    """
    if model != AUTO:
        return model, options
    selection = est.info.get("selection") or {}
    decision = selection.get("decision") or {}
    kept = dict(options)
    mode = decision.get("roughness_mode")
    if mode == "region" and selection.get("region_map") is not None:
        kept.update(roughness_mode="region", regions=selection["region_map"])
    elif mode is not None:
        kept["roughness_mode"] = "pixel" if mode == "region" else mode
    trimming = selection.get("trimming") or {}
    if est.info["model"] == "lambertian-robust" and trimming.get("richer_predicts_better"):
        kept["trim"] = tuple(trimming["trim"])
    # auto's own options (max_iter, a roughness mode) that the chosen model does not take
    return est.info["model"], model_options(est.info["model"], kept)


def shape_aware_passes(stack: ImageStack, est: NormalEstimate, model: str, estimate_options: dict,
                       integrator: str = "lsq", integrate_options: dict | None = None, *,
                       interreflections: bool = True) -> NormalEstimate:
    """Re-estimate with the cast shadows and interreflections of the recovered shape, to a fixed point.

    Each pass integrates the current normals, marks the observations the height
    field shadows itself (:func:`photostereo.visibility.cast_shadow_masks`) as
    excluded, optionally subtracts the one-bounce interreflected light of the
    current normals and albedo (:func:`photostereo.visibility.interreflection`)
    from the images, and estimates again from the original stack so corrected.

    Parameters
    ----------
    stack : ImageStack
    est : NormalEstimate
        The first estimate.
    model : str
        As given to the first estimate. For ``"auto"`` the passes keep the model
        (and roughness mode) it chose on the stack as given
        (:func:`_first_choice`).
    estimate_options : dict
        Passed to each estimate.
    integrator : str
        Orthographic integrator of the height between passes.
    integrate_options : dict, optional
    interreflections : bool
        Subtract the interreflected light too (a scene without any, such as a
        synthetic render with black cast shadows, only loses by it).

    Returns
    -------
    estimate : NormalEstimate
        The last pass's, with ``info["shape_aware"]``: one entry per pass
        (``cast_shadowed_fraction`` of the observations on valid pixels,
        ``interreflected_fraction`` of the light, mean ``normal_change_deg``,
        median ``residual``) and ``converged``; for ``"auto"``, the first estimate's
        ``selection`` (why it chose the model the passes fit).

    References
    ----------
    .. [1] The shape-aware reconstruction of the README, section "Using it"
           (``--shape-aware``), and its shadow-ray construction
           (:func:`photostereo.visibility.cast_shadow_masks`).
    .. [2] Nayar, S. K., Ikeuchi, K., & Kanade, T. (1991). Shape from interreflections.
           International Journal of Computer Vision, 6(3), 173-195.

    Examples
    --------
    Bumps whose cast shadows are filled to a third of the lit value (as light from the
    rest of a scene would fill them): one estimate leans into the shadows, the passes
    leave them out.

    >>> import numpy as np
    >>> from dataclasses import replace
    >>> from photostereo import synthetic
    >>> lights = np.concatenate([synthetic.ring_lights(8, 30.0), synthetic.ring_lights(8, 55.0, 22.5)])
    >>> surface = synthetic.bumps((24, 24), count=3, amplitude=8.0, width=4.0, seed=2)
    >>> lit = synthetic.render(surface, lights, albedo=0.7)
    >>> cast = synthetic.render(surface, lights, albedo=0.7, shadows="cast")
    >>> grey = np.round(cast.raw_images + (lit.raw_images - cast.raw_images.astype(float)) / 3)
    >>> stack = replace(cast, raw_images=grey.astype(np.uint16)).to_stack()
    >>> from photostereo.estimate import estimate_normals
    >>> from photostereo.evaluate import angular_error
    >>> from photostereo.pipeline import shape_aware_passes
    >>> first = estimate_normals(stack, "lambertian-robust")
    >>> aware = shape_aware_passes(stack, first, "lambertian-robust", {}, interreflections=False)
    >>> def mean_error_deg(estimate):
    ...     return round(float(angular_error(estimate.normals, stack.normals_gt, stack.mask)[stack.mask].mean()), 2)
    >>> mean_error_deg(first), mean_error_deg(aware), aware.info["shape_aware"]["converged"]
    (0.41, 0.02, True)
    """
    return _passes(stack, est, model, estimate_options, integrator, integrate_options or {}, interreflections)


def _passes(stack: ImageStack, est: NormalEstimate, model: str, estimate_options: dict, integrator: str,
            integrate_options: dict, interreflections: bool, first_height: np.ndarray | None = None):
    """:func:`shape_aware_passes`, given the first estimate's (H, W) height where it is integrated already."""
    from dataclasses import replace

    from photostereo.visibility import cast_shadow_masks, interreflection

    model, estimate_options = _first_choice(est, model, estimate_options)
    first = est
    stride = _grid_stride(est.valid)
    passes = [{"pass": 0, "residual": _median_residual(est)}]
    converged = False
    for number in range(1, SHAPE_AWARE_PASSES + 1):
        height = (first_height if number == 1 and first_height is not None
                  else _orthographic_height(est, integrator, integrate_options))
        shadowed = cast_shadow_masks(height, stack.light_directions, est.valid)
        corrected, interreflected = stack, 0.0
        if interreflections:
            bounced = interreflection(height, est.normals, est.albedo, stack.light_directions, est.valid,
                                      shadowed, stride=stride).reshape(stack.images.shape)
            lit = np.maximum(stack.images[:, est.valid], 1e-12).sum()
            interreflected = float(bounced[:, est.valid].sum() / lit)
            # the corrected images in the bounced light's float32 array: one array the size of the stack
            np.maximum(np.subtract(stack.images, bounced, out=bounced), 0.0, out=bounced)
            corrected = replace(stack, images=bounced)
        previous = est
        given = estimate_options.get("exclude")
        exclude = shadowed if given is None else shadowed | given
        est = estimate_normals(corrected, model, **{**estimate_options, "exclude": exclude})
        both = previous.valid & est.valid
        change = angular_error(est.normals, previous.normals, both)[both]
        passes.append({"pass": number, "cast_shadowed_fraction": float(shadowed[:, previous.valid].mean()),
                       "interreflected_fraction": interreflected,
                       "normal_change_deg": float(change.mean()) if change.size else 0.0,
                       "residual": _median_residual(est)})
        if passes[-1]["normal_change_deg"] < SHAPE_AWARE_TOLERANCE_DEG:
            converged = True
            break
    est.info["shape_aware"] = {"interreflections": interreflections, "passes": passes, "converged": converged}
    if "selection" in first.info:  # the passes fit auto's choice by name: why it was chosen is the first's
        est.info["selection"] = first.info["selection"]
    return est


def held_out_light_error(stack: ImageStack, model: str = AUTO, shape_aware: str | None = None, *,
                         folds: int = 4, estimate_options: dict | None = None) -> dict:
    """How well a fit predicts the images of lights it was not given: whether the shape-aware pass pays.

    The lights are dealt into ``folds`` groups (light k to group k mod folds);
    each group in turn is left out of the fit (``exclude``), the others are
    fitted (with the ``shape_aware`` passes if asked), and the group's images
    are predicted from the normals, albedo and roughness, dark where the
    recovered height (lsq) casts a shadow and, for
    ``"shadows+interreflections"``, plus its one-bounce interreflected light.

    Parameters
    ----------
    stack : ImageStack
    model : str
    shape_aware : {None, "shadows", "shadows+interreflections"}
    folds : int
        At least 2.
    estimate_options : dict, optional

    Returns
    -------
    figures : dict
        ``rms`` of the prediction error over the observations neither dark nor
        saturated of the pixels valid in the fit, ``relative`` (``rms`` over
        their mean), ``observations``, and the ``models`` each fold chose.

    References
    ----------
    .. [1] Stone, M. (1974). Cross-validatory choice and assessment of statistical
           predictions. Journal of the Royal Statistical Society, Series B, 36(2), 111-147.
    .. [2] The shape-aware reconstruction of the README, section "Using it"
           (``--shape-aware``: whether it pays on an object without truth).

    Examples
    --------
    The scene of :func:`shape_aware_passes`' example: leaving the cast shadows out
    halves the error of the held-out lights' images.

    >>> import numpy as np
    >>> from dataclasses import replace
    >>> from photostereo import synthetic
    >>> lights = np.concatenate([synthetic.ring_lights(8, 30.0), synthetic.ring_lights(8, 55.0, 22.5)])
    >>> surface = synthetic.bumps((24, 24), count=3, amplitude=8.0, width=4.0, seed=2)
    >>> lit = synthetic.render(surface, lights, albedo=0.7)
    >>> cast = synthetic.render(surface, lights, albedo=0.7, shadows="cast")
    >>> grey = np.round(cast.raw_images + (lit.raw_images - cast.raw_images.astype(float)) / 3)
    >>> stack = replace(cast, raw_images=grey.astype(np.uint16)).to_stack()
    >>> from photostereo.pipeline import held_out_light_error
    >>> for mode in (None, "shadows"):
    ...     figures = held_out_light_error(stack, "lambertian-robust", mode, folds=2)
    ...     print(mode, round(figures["rms"], 4), figures["observations"])
    None 0.0238 8929
    shadows 0.0119 8929
    """
    from photostereo.conventions import check_int
    from photostereo.estimate import predict
    from photostereo.visibility import cast_shadow_masks, interreflection

    check_int("folds", folds, 2)
    if shape_aware is not None:
        check_option("shape_aware", shape_aware, SHAPE_AWARE)
        _check_shape_aware(model, "lsq", None, {})
    options = dict(estimate_options or {})
    usable = stack.valid_observations()
    squared, observed, count, models = 0.0, 0.0, 0, []
    for fold in range(folds):
        held = np.arange(stack.num_lights) % folds == fold
        options["exclude"] = np.broadcast_to(held[:, None, None], usable.shape)
        est = estimate_normals(stack, model, **options)
        if shape_aware is not None:
            est = shape_aware_passes(stack, est, model, options,
                                     interreflections=shape_aware == "shadows+interreflections")
        chosen = est.info["model"]
        models.append(chosen)
        valid = est.valid
        lights = stack.light_directions[held]
        roughness = None if est.roughness is None else est.roughness[valid]
        lobes = None if est.specular is None else est.specular[valid]
        predicted = np.zeros((len(lights),) + stack.images.shape[1:])
        predicted[:, valid] = predict(chosen, est.normals[valid], est.albedo[valid], lights, roughness, lobes,
                                      est.lobe_alphas, est.info.get("exposure"))
        if shape_aware is not None:
            height = _orthographic_height(est, "lsq", {})
            shadowed = cast_shadow_masks(height, lights, valid)
            predicted[shadowed] = 0.0
            if shape_aware == "shadows+interreflections":
                predicted += interreflection(height, est.normals, est.albedo, lights, valid, shadowed,
                                             stride=_grid_stride(valid))
        used = usable[held] & valid
        squared += float(((predicted - stack.images[held]) ** 2)[used].sum())
        observed += float(stack.images[held][used].sum())
        count += int(used.sum()) * stack.num_channels
    rms = float(np.sqrt(squared / max(count, 1)))
    return {"rms": rms, "relative": rms / max(observed / max(count, 1), 1e-12), "observations": count,
            "models": models}


def refined_stack(stack: ImageStack, model: str = AUTO) -> tuple[ImageStack, dict]:
    """The stack with per-light intensity scales fitted from the object divided out.

    The scales are :func:`photostereo.estimate.refine_intensities`' over the
    mask's grey observations, with ``model``'s pixel fit where it is a rough
    model and robust Lambertian otherwise (auto, the Lambertian and the diffuse
    + specular models). They are applied unless no combination of them is
    identifiable. On real data it has not paid (``benchmarks/intensity_refinement.py``):
    UW gray's robust Lambertian 4.65 -> 4.68 deg, the DiLiGenT crops' 15.34 -> 16.02
    and auto's 9.72 -> 11.32 (cow 11.19 -> 25.79: on a shiny object the Lambertian
    misfit goes into the scales).

    Parameters
    ----------
    stack : ImageStack
    model : str
        The model the reconstruction fits.

    Returns
    -------
    stack : ImageStack
        ``light_intensities`` times the scales, ``images`` divided by them (the
        stack itself when not applied).
    record : dict
        :meth:`~photostereo.estimate.intensities.IntensityFit.as_dict` and
        ``applied``, for ``report.json``.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.pipeline import refined_stack
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, 40.0)).to_stack()
    >>> refined, record = refined_stack(stack)
    >>> record["applied"], record["reference"], np.round(record["scales"], 3).tolist()
    (True, 0, [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    """
    from photostereo.estimate import masked_observations
    from photostereo.estimate.intensities import REFINE_MODELS, refine_intensities

    intensities, usable = masked_observations(stack)
    fit = refine_intensities(intensities, usable, stack.light_directions,
                             model if model in REFINE_MODELS else "lambertian-robust")
    applied = fit.fitted_combinations > 0
    record = {**fit.as_dict(), "applied": applied}
    if not applied:
        return stack, record
    return stack.with_lights(stack.light_directions, stack.light_intensities * fit.scales[:, None]), record


def _median_residual(est: NormalEstimate) -> float:
    residual = est.residual[est.valid]
    return float(np.nanmedian(residual)) if residual.size else float("nan")


def reconstruct(
    stack: ImageStack,
    model: str = AUTO,
    integrator: str = "lsq",
    *,
    estimate_options: dict | None = None,
    integrate_options: dict | None = None,
    make_mesh: bool = True,
    progress=None,
    estimator=None,
    shape_aware: str | None = SHAPE_AWARE_AUTO,
    refine_intensities: bool = False,
) -> Reconstruction:
    """Run estimation, integration and meshing on a stack.

    Parameters
    ----------
    stack : ImageStack
    model : str
        See :func:`photostereo.estimate.estimate_normals`; default ``"auto"``, as
        the CLI's.
    integrator : str
        One of :data:`photostereo.integrate.METHODS` (:func:`photostereo.integrate.integrate`).
    estimate_options, integrate_options : dict, optional
        Passed on to the two stages; with ``"K"`` in ``integrate_options`` (a pinhole
        camera), the height is the camera-frame z of the back-projected depth, and
        the mesh its points.
    make_mesh : bool
        Whether to build the mesh; one the valid pixels cannot give (no 2x2 block) is
        left out and said in ``mesh_skipped``, not raised, so the estimate is not lost.
    progress : object, optional
        Something with a ``stage(name, what)`` context manager (the CLI's
        progress reporter); stages are timed either way.
    estimator : callable, optional
        ``estimator(stack, model, **estimate_options) -> NormalEstimate`` in place of
        :func:`~photostereo.estimate.estimate_normals` (e.g. the tiled estimation of
        :mod:`photostereo.tiles`, whose stack only needs ``mask`` and ``normals_gt``).
    shape_aware : {None, "auto", "shadows", "shadows+interreflections"}
        After the first estimate, integrate, find from the height the cast
        shadows (and the one-bounce interreflected light;
        :mod:`photostereo.visibility`), and estimate again with those
        observations left out (and that light subtracted), up to
        :data:`SHAPE_AWARE_PASSES` times or until the normals move less than
        :data:`SHAPE_AWARE_TOLERANCE_DEG` (:func:`shape_aware_passes`; each pass
        is ``estimate.info["shape_aware"]["passes"]``). Orthographic, in-memory
        estimation only, and not the official ``"lambertian"`` baseline.
        ``"auto"`` runs ``"shadows+interreflections"`` where the first
        estimate's shape lights itself (:func:`shape_aware_decision`, recorded as
        ``estimate.info["shape_aware"]["decision"]``) and where the passes are
        possible at all (:data:`SHAPE_AWARE_AUTO`; the default); None runs none.
    refine_intensities : bool
        Before the estimate, fit a scale per light from the object and divide it
        out of the images (:func:`refined_stack`; the scales, and whether they
        were applied, are ``estimate.info["intensity_refinement"]``). In-memory
        estimation only.

    Returns
    -------
    result : Reconstruction

    Raises
    ------
    PhotostereoError
        Naming the argument that is wrong (before any work).

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] Queau, Y., Durou, J.-D., & Aujol, J.-F. (2018). Normal integration: a survey.
           Journal of Mathematical Imaging and Vision, 60(4), 576-593.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> import numpy as np
    >>> import photostereo as ps
    >>> result = ps.reconstruct(stack, "lambertian-robust", "lsq")
    >>> round(result.error_stats["mean"], 2), round(float(np.nanmax(result.height) - np.nanmin(result.height)), 1)
    (0.0, 10.2)
    """
    from contextlib import nullcontext

    from photostereo.mesh import height_to_mesh
    from photostereo.output import stack_summary

    _check_arguments(stack, model, integrator, estimate_options, integrate_options, make_mesh, progress, estimator,
                     shape_aware, refine_intensities)
    timings: dict[str, float] = {}

    def stage(name, what):
        return progress.stage(name, what) if progress is not None else nullcontext()

    from photostereo.pairing import check_stack_pairing

    check_stack_pairing(stack)
    refinement = None
    if refine_intensities:
        t0 = time.perf_counter()
        with stage("intensities", "refining the per-light intensities from the object"):
            stack, refinement = refined_stack(stack, model)
        timings["intensities"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with stage("normals", f"estimating normals ({model})"):
        est = (estimator or estimate_normals)(stack, model, **(estimate_options or {}))
    timings["normals"] = time.perf_counter() - t0
    _check_some_pixel(est, stack)
    decision = integrated = None
    if shape_aware == SHAPE_AWARE_AUTO:
        t0 = time.perf_counter()
        with stage("shape_aware_decision", "deciding whether the recovered shape lights itself"):
            shape_aware, decision, integrated = _decide_shape_aware(stack, est, model, integrator,
                                                                    integrate_options or {}, estimator)
        timings["shape_aware_decision"] = time.perf_counter() - t0
    if shape_aware:
        t0 = time.perf_counter()
        with stage("shape_aware", "re-estimating with the shadows and interreflections of the recovered shape"):
            # the decision's height of the first estimate, where auto decided, starts the first pass
            est = _passes(stack, est, model, estimate_options or {}, integrator, integrate_options or {},
                          shape_aware == "shadows+interreflections", None if integrated is None else integrated[0])
        timings["shape_aware"] = time.perf_counter() - t0
        integrated = None  # of the first estimate, not of this one
    if decision is not None:
        est.info.setdefault("shape_aware", {})["decision"] = decision
    if refinement is not None:
        est.info["intensity_refinement"] = refinement

    t0 = time.perf_counter()
    kept = " (kept from the shape-aware decision)" if integrated else ""
    with stage("integrate", f"integrating normals ({integrator}){kept}"):
        # Where auto declined the passes, the decision integrated these very normals.
        height, integration, points = integrated or _integrate_estimate(est, integrator, integrate_options)
    timings["integrate"] = time.perf_counter() - t0

    mesh = mesh_skipped = None
    if make_mesh:
        t0 = time.perf_counter()
        with stage("mesh", "building the mesh"):
            try:
                mesh = height_to_mesh(height, est.valid, vertex_colors=albedo_colours(est.albedo), points=points)
            except PhotostereoError as exc:  # a mask too thin to triangulate: keep the normals and height
                mesh_skipped = str(exc)
        timings["mesh"] = time.perf_counter() - t0

    error = stats = None
    if stack.normals_gt is not None:
        error = angular_error(est.normals, stack.normals_gt, stack.mask)
        stats = error_statistics(error[stack.mask])
    return Reconstruction(estimate=est, height=height, integration=integration, mesh=mesh,
                          error=error, error_stats=stats, timings=timings, model=model, integrator=integrator,
                          estimate_options=dict(estimate_options or {}), stack_info=stack_summary(stack),
                          mesh_skipped=mesh_skipped)


def _check_some_pixel(est: NormalEstimate, stack: ImageStack) -> None:
    """Raise, naming why, when no pixel of the mask has a normal: there is nothing to integrate
    (the integrator would only say that its mask is empty)."""
    if est.valid.any():
        return
    from photostereo.estimate import LOW_SIGNAL_ALBEDO

    reasons = {name: count for name, count in (est.info.get("invalid_reasons") or {}).items() if count}
    said = ", ".join(f"{count} {name.replace('_', ' ')}" for name, count in reasons.items()) or "no reason recorded"
    hint = ""
    if reasons.get("albedo_below_1/255"):
        brightest = float(np.max(stack.light_intensities))
        hint = (f"; a pixel needs an albedo of {LOW_SIGNAL_ALBEDO / brightest:.3g} or more (the images over the light "
                f"intensities, which reach {brightest:.3g}): under that even the brightest light along its normal "
                f"reads under {LOW_SIGNAL_ALBEDO:.3g} of full scale, the dark level")
    raise PhotostereoError(f"images: no pixel of the mask could be estimated ({said}){hint}")


def _check_arguments(stack, model, integrator, estimate_options, integrate_options, make_mesh, progress,
                     estimator, shape_aware, refine_intensities) -> None:
    """Raise a :class:`PhotostereoError` naming the first wrong argument of :func:`reconstruct`."""
    from photostereo.integrate import METHODS, check_integrate_options

    if estimator is None:
        check_type("stack", stack, ImageStack, "an ImageStack (photostereo.load_stack or ImageStack.from_arrays)")
    else:
        check_type("estimator", estimator, Callable, "a callable estimator(stack, model, **options)")
    check_option("model", model, MODELS)
    check_option("integrator", integrator, METHODS)
    check_type("estimate_options", estimate_options, dict, "a dict of estimate_normals options", optional=True)
    if estimator is None:  # the options' values too, before the intensity refinement's work
        check_estimate_options(stack, model, estimate_options)
    check_type("integrate_options", integrate_options, dict, "a dict of integrate options", optional=True)
    check_integrate_options(integrator, integrate_options, None if estimator is not None else stack.shape)
    check_type("make_mesh", make_mesh, (bool, np.bool_), "True or False")
    check_type("refine_intensities", refine_intensities, (bool, np.bool_), "True or False")
    if refine_intensities and estimator is not None:
        raise PhotostereoError("refine_intensities: needs the whole stack in memory (not a banded or custom "
                               "estimator)")
    if shape_aware is not None and shape_aware != SHAPE_AWARE_AUTO:
        check_option("shape_aware", shape_aware, (SHAPE_AWARE_AUTO,) + SHAPE_AWARE)
        _check_shape_aware(model, integrator, estimator, integrate_options or {})
    if progress is not None and not callable(getattr(progress, "stage", None)):
        raise PhotostereoError(f"progress: expected an object with a stage(name, what) method, got {shown(progress)}")


def _integrate_estimate(est: NormalEstimate, integrator: str, integrate_options: dict | None):
    """Integrate an estimate's normals: the height, the integrator's result and the points.

    Returns
    -------
    height : (H, W) float32
        Pixel units along +z; with ``"K"`` in ``integrate_options``, the camera-frame z.
    integration : object
        The integrator's result object.
    points : (H, W, 3) float or None
        With ``"K"``: the back-projected points of the mesh.
    """
    from photostereo.integrate import camera_frame_height, integrate

    options = dict(integrate_options or {})
    K = options.get("K")
    if integrator == "lsq" and K is None:  # the perspective integrator takes no weights
        options.setdefault("weights", integration_weights(est))
    height, integration = integrate(est.normals, est.valid, method=integrator, **options)
    points = None
    if K is not None:
        # With a camera matrix the integrator returns depth: the mesh is back-projected,
        # the height is the camera-frame z.
        points, height, integration = camera_frame_height(height, K, integration)
    return height, integration, points
