"""Several reflectance models run on one stack, measured the same way.

For each model: the normal estimate, its angular error where the stack has
ground truth, the RMS residual of its prediction over one common set of
observations (so that models with different rejection rules are compared on
equal terms), the fitted roughness, and wall times. Optionally one light is
held out: each model is fitted without it and asked to predict its image; and
the rough models are re-run under a series of iteration budgets for a
speed-accuracy curve.

No files, no printing: :mod:`photostereo.cli.compare` and
:mod:`photostereo.figures` turn the result into files and pictures.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from photostereo.conventions import BT601_WEIGHTS
from photostereo.errors import PhotostereoError
from photostereo.stack import ImageStack

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "DEFAULT_MODELS", "DEFAULT_BUDGETS", "HELD_OUT_MIN_LIGHTS", "RANK_DIGITS", "RANK_RULE", "check_models",
    "check_budgets", "held_out_rms", "ModelRun", "HeldOutLight", "Comparison", "grey_albedo",
    "rms_prediction_error", "drop_light", "default_held_out_light", "compare_models"
]


DEFAULT_MODELS = ("lambertian", "lambertian-robust", "oren-nayar")
DEFAULT_BUDGETS = (1, 2, 5, 10)

RANK_DIGITS = 4
"""Models whose ranking figure agrees to this many significant digits (as the tables show
it) share a rank: on rock, robust Lambertian and the Oren-Nayar models that fit sigma = 0
leave the same RMS residual, 0.01789, and none of them is better."""

RANK_RULE = (f"models whose ranking figure agrees to {RANK_DIGITS} significant digits share a rank "
             "(the next rank skips as many places)")


def check_models(models) -> list[str]:
    """The model names, checked: at least one, each of :data:`photostereo.estimate.MODELS`, each once.

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> from photostereo.comparison import check_models
    >>> check_models(["lambertian", "oren-nayar"])
    ['lambertian', 'oren-nayar']
    """
    from photostereo.estimate import MODELS

    models = list(models)
    if not models:
        raise PhotostereoError("models: name at least one model")
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise PhotostereoError(f"models: unknown model {unknown[0]!r} (choose from {', '.join(MODELS)})")
    if len(set(models)) != len(models):
        raise PhotostereoError("models: each model may be named once")
    return models


def check_budgets(budgets) -> list[int]:
    """Iteration budgets, sorted and unique, each at least 1.

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> from photostereo.comparison import check_budgets
    >>> check_budgets([10, 2, 10])
    [2, 10]
    """
    budgets = sorted({int(b) for b in budgets})
    if budgets and budgets[0] < 1:
        raise PhotostereoError(f"budgets: iteration budgets must be at least 1, got {budgets[0]}")
    return budgets


def held_out_rms(real: np.ndarray, render: np.ndarray) -> float:
    """The held-out RMS: root mean square of ``render - real`` over the pixels where both are finite.

    The one definition behind ``comparison.md``'s column and ``held_out_light.png``'s
    titles; :func:`compare_models` leaves each render NaN off the scored pixels.

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.comparison import held_out_rms
    >>> round(held_out_rms(np.array([0.5, 0.5, np.nan]), np.array([0.4, 0.7, 0.1])), 4)
    0.1581
    """
    diff = np.asarray(render, dtype=np.float64) - np.asarray(real, dtype=np.float64)
    diff = diff[np.isfinite(diff)]
    return float(np.sqrt(np.mean(diff**2))) if diff.size else float("nan")


@dataclass
class ModelRun:
    """One model's result on the whole stack.

    Attributes
    ----------
    model : str
    estimate : photostereo.estimate.NormalEstimate
    error : (H, W) float64 or None
        Angular error, degrees, NaN outside the mask.
    error_stats : dict or None
        :func:`photostereo.evaluate.error_statistics` of ``error``.
    rms_residual : float
        RMS of (prediction - grey observation) over the common observations.
    roughness : float or None
        Median fitted roughness over valid pixels.
    roughness_unit : str or None
        ``"sigma_rad"`` or ``"r"``.
    timings : dict
        Seconds of each estimation stage (``total`` included).

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> from photostereo.comparison import compare_models
    >>> run = compare_models(stack, ["lambertian"], held_out=None, budgets=()).runs[0]
    >>> run.model, round(run.error_stats["mean"], 2), run.roughness
    ('lambertian', 4.93, None)
    """

    model: str
    estimate: object
    error: np.ndarray | None
    error_stats: dict | None
    rms_residual: float
    roughness: float | None
    roughness_unit: str | None
    timings: dict


@dataclass
class HeldOutLight:
    """Each model's prediction of an image it was not fitted on.

    Attributes
    ----------
    index : int
        0-based index of the held-out light in the stack.
    light_direction : (3,) float64
    real : (H, W) float64
        The observed grey image, NaN outside the mask.
    renders : dict of str to (H, W) float64
        Per model, the prediction from a fit on the other lights, on the scored
        pixels only (NaN elsewhere).
    rms : dict of str to float
        :func:`held_out_rms` of each render: over the scored pixels, the same for
        every model.
    scored_pixels : int
        Mask pixels valid in every model's fit without the light and whose
        observation under it is neither dark nor saturated.

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> from photostereo.comparison import compare_models
    >>> held_out = compare_models(stack, ["lambertian-robust"], held_out=0, budgets=()).held_out
    >>> held_out.index, round(held_out.rms["lambertian-robust"], 4)
    (0, 0.0)
    """

    index: int
    light_direction: np.ndarray
    real: np.ndarray
    renders: dict
    rms: dict
    scored_pixels: int = 0


@dataclass
class Comparison:
    """What :func:`compare_models` found.

    Attributes
    ----------
    runs : list of ModelRun
    held_out : HeldOutLight or None
    speed_accuracy : list of dict
        ``model``, ``max_iter`` (None: the solver's default), ``seconds``,
        ``value`` (the ranking metric).
    metric : str
        ``"mean_angular_error_deg"`` with ground truth, else ``"rms_residual"``.
    common_pixels : int
        Pixels valid in every model (where the residual is measured).

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).
    .. [2] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> from photostereo.comparison import compare_models
    >>> comparison = compare_models(stack, ["lambertian", "lambertian-robust"], held_out=None, budgets=())
    >>> comparison.metric, [round(comparison.score(run), 2) for run in comparison.runs]
    ('mean_angular_error_deg', [4.93, 0.0])
    """

    runs: list
    held_out: HeldOutLight | None
    speed_accuracy: list = field(default_factory=list)
    metric: str = "rms_residual"
    common_pixels: int = 0

    def score(self, run: ModelRun) -> float:
        """The ranking metric of a run (lower is better)."""
        if self.metric == "mean_angular_error_deg":
            return float(run.error_stats["mean"])
        return float(run.rms_residual)

    def _rank_key(self, run: ModelRun) -> float:
        """The score to :data:`RANK_DIGITS` significant digits; NaN last."""
        score = self.score(run)
        return float(f"{score:.{RANK_DIGITS}g}") if np.isfinite(score) else float("inf")

    def ranks(self) -> dict:
        """Model name to rank (1 is best): one more than the models with a lower
        score at :data:`RANK_DIGITS` digits, so ties share a rank (:data:`RANK_RULE`)."""
        keys = {run.model: self._rank_key(run) for run in self.runs}
        return {model: 1 + sum(other < key for other in keys.values()) for model, key in keys.items()}

    def ranking(self) -> list[str]:
        """Model names, best first (tied models in the order run)."""
        ranks = self.ranks()
        return sorted((run.model for run in self.runs), key=ranks.get)

    def rows(self) -> list[dict]:
        """One JSON-ready row per model, in the order run; ``tied_with`` names the models sharing its rank."""
        rows = []
        ranks = self.ranks()
        for run in self.runs:
            row = {"model": run.model, "rank": ranks[run.model],
                   "tied_with": [m for m in ranks if ranks[m] == ranks[run.model] and m != run.model],
                   "rms_residual": run.rms_residual,
                   "roughness": run.roughness, "roughness_unit": run.roughness_unit,
                   "valid_pixels": int(run.estimate.valid.sum()),
                   "timings_s": {k: float(v) for k, v in run.timings.items()}}
            if run.error_stats is not None:
                row.update({f"angular_error_{k}": v for k, v in run.error_stats.items() if k != "pixels"})
            if self.held_out is not None:
                row["held_out_rms"] = self.held_out.rms.get(run.model)
            rows.append(row)
        return rows


def grey_albedo(albedo: np.ndarray) -> np.ndarray:
    """(..., C) per-channel albedo to the albedo of the grey signal (BT.601, unclipped).

    References
    ----------
    .. [1] ITU-R Recommendation BT.601, Studio encoding parameters of digital television
           (luma weights).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.comparison import grey_albedo
    >>> round(float(grey_albedo(np.array([1.0, 1.0, 1.0]))), 4), round(float(grey_albedo(np.array([1.0, 0.0, 0.0]))), 4)
    (0.9999, 0.2989)
    """
    albedo = np.asarray(albedo, dtype=np.float64)
    if albedo.shape[-1] == 1:
        return albedo[..., 0]
    return albedo @ BT601_WEIGHTS


def _pixel_values(estimate, mask: np.ndarray, pixels: np.ndarray) -> dict:
    """``predict``'s per-pixel arguments at mask-relative ``pixels``: normals (P, 3), grey
    albedo (P,), roughness (P,) or None, the lobes (P, J) and their widths or None, and the
    exposure of the models not linear in albedo or None."""
    lobes = None if estimate.specular is None else estimate.specular[mask][pixels].astype(np.float64)
    return {"normals": estimate.normals[mask][pixels].astype(np.float64),
            "albedo": grey_albedo(estimate.albedo[mask][pixels]),
            "roughness": None if estimate.roughness is None else estimate.roughness[mask][pixels].astype(np.float64),
            "lobes": lobes, "lobe_alphas": estimate.lobe_alphas, "exposure": estimate.info.get("exposure")}


def rms_prediction_error(model: str, estimate, mask: np.ndarray, grey: np.ndarray, usable: np.ndarray,
                         lights: np.ndarray, pixels: np.ndarray) -> float:
    """RMS of prediction minus grey observation over the usable observations of ``pixels``.

    Parameters
    ----------
    model : str
    estimate : NormalEstimate
    mask : (H, W) bool
        The stack's mask; ``grey``, ``usable`` and ``pixels`` index its pixels.
    grey : (K, P) float
        Grey observations of the masked pixels.
    usable : (K, P) bool
        Observations neither dark nor saturated.
    lights : (K, 3) float
    pixels : (N,) int
        Indices into the masked pixels, valid in ``estimate``.

    Returns
    -------
    rms : float
        NaN when no observation is usable.

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> import numpy as np
    >>> from photostereo.comparison import rms_prediction_error
    >>> from photostereo.estimate import estimate_normals, masked_observations
    >>> grey, usable = masked_observations(stack)
    >>> est = estimate_normals(stack, "lambertian-robust")
    >>> pixels = np.flatnonzero(est.valid[stack.mask])
    >>> round(rms_prediction_error("lambertian-robust", est, stack.mask, grey, usable, stack.light_directions, pixels), 4)
    0.0
    """
    from photostereo.estimate import predict

    prediction = predict(model, lights=lights, **_pixel_values(estimate, mask, pixels))
    used = usable[:, pixels]
    if not used.any():
        return float("nan")
    return float(np.sqrt(np.mean((prediction - grey[:, pixels])[used] ** 2)))


def drop_light(stack: ImageStack, index: int) -> ImageStack:
    """The stack without light ``index`` (0-based).

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> from photostereo.comparison import drop_light
    >>> drop_light(stack, 0).num_lights, stack.num_lights
    (7, 8)
    """
    keep = np.arange(stack.num_lights) != index
    return ImageStack(
        images=stack.images[keep], light_directions=stack.light_directions[keep],
        light_intensities=stack.light_intensities[keep], mask=stack.mask,
        saturated=stack.saturated[keep], dark=stack.dark[keep], normals_gt=stack.normals_gt,
        bit_depth=stack.bit_depth, source={**stack.source, "held_out_light": int(index)},
    )


def default_held_out_light(light_directions: np.ndarray) -> int:
    """The most oblique light: where rough and Lambertian shading differ most.

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).

    Examples
    --------
    >>> from photostereo.comparison import default_held_out_light
    >>> default_held_out_light([[0.0, 0.0, 1.0], [0.8, 0.0, 0.6], [0.0, 0.6, 0.8]])
    1
    """
    return int(np.argmin(np.asarray(light_directions)[:, 2]))


def _median_roughness(estimate) -> float | None:
    if estimate.roughness is None:
        return None
    values = estimate.roughness[estimate.valid]
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else None


def compare_models(
    stack: ImageStack,
    models=DEFAULT_MODELS,
    *,
    held_out: int | None | str = "auto",
    budgets=DEFAULT_BUDGETS,
    estimate_options: dict | None = None,
    progress=None,
) -> Comparison:
    """Run several models on one stack and measure them alike.

    Parameters
    ----------
    stack : ImageStack
    models : sequence of str
        Models of :data:`photostereo.estimate.MODELS`, each once.
    held_out : int, "auto" or None
        0-based light to leave out and predict; "auto": the most oblique light;
        None: no held-out test. Needs at least 4 lights.
    budgets : sequence of int
        Iteration limits at which the models that iterate (the rough ones, auto unless
        it chose a Lambertian model) are re-run for the speed-accuracy curve (empty:
        only the default run of each model).
    estimate_options : dict, optional
        Passed to :func:`photostereo.estimate.estimate_normals` (e.g.
        ``roughness_mode``, ``max_iter``), to each model those it takes
        (:func:`photostereo.estimate.model_options`: ``roughness_mode="pixel"``
        reaches the rough models, not the Lambertian ones, which would refuse it).
    progress : callable, optional
        Called with a short text before each fit.

    Returns
    -------
    comparison : Comparison

    References
    ----------
    .. [1] The comparison of the README, section "Using it" (``photostereo compare``).
    .. [2] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> from photostereo.comparison import compare_models
    >>> comparison = compare_models(stack, ["lambertian", "oren-nayar"], held_out=None, budgets=())
    >>> [(run.model, round(run.error_stats["mean"], 2)) for run in comparison.runs]
    [('lambertian', 4.93), ('oren-nayar', 0.0)]
    """
    from photostereo.estimate import masked_observations
    from photostereo.pairing import check_stack_pairing

    models = check_models(models)
    budgets = check_budgets(budgets)
    held_out = _checked_held_out(stack, held_out)
    options = dict(estimate_options or {})
    say = progress or (lambda text: None)
    check_stack_pairing(stack)  # as reconstruct does: mis-paired lights make every figure wrong
    grey, usable = masked_observations(stack)
    grey = grey.astype(np.float64)

    estimates, seconds = {}, {}
    for model in models:
        say(f"fitting {model}")
        estimates[model], seconds[model] = _timed_fit(stack, model, options)
    valid_everywhere = np.logical_and.reduce([est.valid[stack.mask] for est in estimates.values()])
    if not valid_everywhere.any():
        raise PhotostereoError("models: no pixel is valid in every model's estimate")
    runs = _model_runs(stack, estimates, seconds, grey, usable, valid_everywhere)
    comparison = Comparison(runs=runs, held_out=None, common_pixels=int(valid_everywhere.sum()),
                            metric="mean_angular_error_deg" if stack.normals_gt is not None else "rms_residual")
    comparison.speed_accuracy = _speed_accuracy(stack, comparison, budgets, options, grey, usable,
                                                valid_everywhere, say)
    if held_out is not None:
        comparison.held_out = _held_out_light(stack, models, held_out, options, grey, usable, say)
    return comparison


HELD_OUT_MIN_LIGHTS = 4
"""Lights a stack needs for one to be held out: the fit without it needs three."""


def _checked_held_out(stack: ImageStack, held_out) -> int | None:
    """:func:`compare_models`'s ``held_out`` as a 0-based light index (or None), checked."""
    if held_out == "auto":
        held_out = default_held_out_light(stack.light_directions)
    if held_out is not None:
        if not 0 <= int(held_out) < stack.num_lights:
            raise PhotostereoError(f"held_out: light {held_out} is not in 0..{stack.num_lights - 1}")
        if stack.num_lights < HELD_OUT_MIN_LIGHTS:
            raise PhotostereoError(f"held_out: needs at least {HELD_OUT_MIN_LIGHTS} lights, the stack has "
                                   f"{stack.num_lights}")
        held_out = int(held_out)
    return held_out


def _timed_fit(target: ImageStack, model: str, options: dict, **extra):
    """One :func:`~photostereo.estimate.estimate_normals` run and its wall time in seconds, given
    those of the options shared by every model that ``model`` takes (it refuses the others)."""
    from photostereo.estimate import estimate_normals, model_options

    start = time.perf_counter()
    est = estimate_normals(target, model, **{**model_options(model, options), **extra})
    return est, time.perf_counter() - start


def _fitted_model(model: str, est) -> str:
    """The model an estimate was fitted with: ``"auto"`` predicts with the model it chose."""
    return est.info.get("model", model)


def _model_runs(stack: ImageStack, estimates: dict, seconds: dict, grey, usable, valid_everywhere) -> list[ModelRun]:
    """Each model's figures: angular error where the stack has truth, RMS residual over
    the pixels valid in every model (``valid_everywhere``, (P,) bool), roughness, times."""
    from photostereo.estimate import LAMBERTIAN_MODELS
    from photostereo.evaluate import angular_error, error_statistics

    common = np.flatnonzero(valid_everywhere)
    runs = []
    for model, est in estimates.items():
        fitted = _fitted_model(model, est)
        error = stats = None
        if stack.normals_gt is not None:
            error = angular_error(est.normals, stack.normals_gt, stack.mask)
            stats = error_statistics(error[stack.mask])
        timings = dict(est.info.get("timings", {}))
        timings["wall"] = seconds[model]
        runs.append(ModelRun(
            model=model, estimate=est, error=error, error_stats=stats,
            rms_residual=rms_prediction_error(fitted, est, stack.mask, grey, usable, stack.light_directions, common),
            roughness=_median_roughness(est),
            roughness_unit=est.info.get("roughness_unit") if fitted not in LAMBERTIAN_MODELS else None,
            timings=timings,
        ))
    return runs


def _speed_accuracy(stack: ImageStack, comparison: Comparison, budgets, options: dict, grey, usable,
                    valid_everywhere, say) -> list[dict]:
    """The speed-accuracy points: each model's default run, and each model that iterates (not
    auto's choice of a Lambertian one) re-run at every iteration budget (scored by angular error,
    or RMS residual without truth)."""
    from photostereo.estimate import LAMBERTIAN_MODELS, options_used
    from photostereo.evaluate import angular_error, error_statistics

    points = []
    for run in comparison.runs:
        points.append({"model": run.model, "max_iter": None,
                       "seconds": run.timings["wall"], "value": comparison.score(run)})
        iterates = options_used(run.model, loss=options.get("loss", "l2"))["max_iter"]
        if not iterates or _fitted_model(run.model, run.estimate) in LAMBERTIAN_MODELS:
            continue
        for budget in budgets:
            say(f"fitting {run.model} with at most {budget} iterations")
            est, wall = _timed_fit(stack, run.model, options, max_iter=budget)
            if stack.normals_gt is not None:
                value = error_statistics(angular_error(est.normals, stack.normals_gt, stack.mask)[stack.mask])["mean"]
            else:
                pixels = np.flatnonzero(valid_everywhere & est.valid[stack.mask])
                value = rms_prediction_error(_fitted_model(run.model, est), est, stack.mask, grey, usable,
                                             stack.light_directions, pixels)
            points.append({"model": run.model, "max_iter": budget, "seconds": wall, "value": float(value)})
    return points


def _held_out_light(stack: ImageStack, models, index: int, options: dict, grey, usable, say) -> HeldOutLight:
    """Each model fitted without light ``index`` and its render under that light, scored
    over one set of pixels: valid in every fit, with a usable observation there."""
    from photostereo.estimate import predict

    real = np.full(stack.shape, np.nan)
    real[stack.mask] = grey[index]
    reduced = drop_light(stack, index)
    predictions = {}
    for model in models:
        say(f"fitting {model} without light {index + 1}")
        est, _ = _timed_fit(reduced, model, options)
        pixels = np.flatnonzero(est.valid[stack.mask])
        flat = np.full(int(stack.mask.sum()), np.nan)
        flat[pixels] = predict(_fitted_model(model, est), lights=stack.light_directions[index : index + 1],
                               **_pixel_values(est, stack.mask, pixels))[0]
        predictions[model] = flat
    scored = usable[index] & np.logical_and.reduce([np.isfinite(f) for f in predictions.values()])
    renders = {}
    for model, flat in predictions.items():
        image = np.full(stack.shape, np.nan)
        image[stack.mask] = np.where(scored, flat, np.nan)
        renders[model] = image
    return HeldOutLight(index=index, light_direction=stack.light_directions[index].copy(),
                        real=real, renders=renders,
                        rms={m: held_out_rms(real, r) for m, r in renders.items()},
                        scored_pixels=int(scored.sum()))
