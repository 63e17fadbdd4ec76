"""Automatic model selection: no more reflectance model than the data can support.

After the robust Lambertian estimate, the candidates are fitted to a decision
subset of pixels (every ``stride``-th row and column of the mask, so that the
subset keeps the image's layout) and scored by the Bayesian information
criterion:

* ``lambertian``: the robust Lambertian estimate itself (no roughness parameter),
  which is what is returned when it wins;
* a rough model with one roughness for the scene (1 parameter);
* the same model with one roughness per region (R parameters), the regions
  segmented from its per-pixel roughness map (:func:`segment_roughness`);
* the same model with one roughness per pixel (P parameters). These two are
  fitted only when a per-pixel roughness on a probe of the grid
  (:data:`PROBE_PIXELS`) could count as evidence (the cheap test first).

Every candidate has the same three parameters per pixel (normal and albedo). The
noise is the stack's noise model (:mod:`photostereo.noise`, estimated once from
the data: ``v(I) = offset + gain I``) up to one scale ``c`` shared by every pixel
and fitted by each candidate (it absorbs what no candidate explains, such as
interreflections on real objects, so that a misfit much larger than the sensor
noise does not make every extra parameter look decisive). With ``chi2`` the sum
over used observations of ``r^2 / v(I)``, the maximised Gaussian log-likelihood is
``-N/2 (ln(2 pi chi2 / N) + 1)`` up to the same constant for every candidate, so

``BIC = N (ln(2 pi chi2 / N) + 1) + (k + 1) ln N``

with ``N`` the number of used observations and ``k`` the number of parameters.
No pixel needs residual degrees of freedom of its own, so every pixel with
``MIN_DECISION_OBSERVATIONS`` (4) usable observations takes part; a per-pixel
roughness is fitted where a pixel has 5, the others keep the scene value.
Every parameter pays ``ln N``, also a per-pixel roughness that only its pixel's
observations inform: conservative toward the per-pixel map, which the regions
are meant to replace where they suffice.
Among the candidates whose BIC is within ``margin`` (10: "very strong" evidence
on the Kass-Raftery scale) of the best, the one with the fewest parameters wins
(ties go to the earlier candidate): a richer model is adopted only when the data
tell it apart from every simpler one. The rough reflectance models (qualitative
and full Oren-Nayar, Fujii, EON) are compared the same way, on a smaller subset
at the granularity that won, and the first of ``models`` (the qualitative model)
keeps its place unless another beats it by the margin.

Evidence that is not evidence: a rough candidate counts only if most pixels share
its gain over Lambertian (:data:`MAX_GAIN_SHARE`) and it explains enough of
Lambertian's misfit beyond the noise model (:data:`MIN_EXPLAINED`); a shared
roughness that its standard error does not tell from 0 (within
:data:`ZERO_ROUGHNESS_SE` standard errors) is no roughness: Lambertian is chosen.
A rough winner must also predict held-out lights better than Lambertian
(:func:`held_out_error`, :data:`HOLDOUT_MARGIN`).

When Lambertian is chosen, :func:`fit_auto` also decides by held-out lights
whether each pixel's rank-trimmed observations serve it better than all of them
(:func:`trimming_pays`). Where they do, the light is not all diffuse (highlights,
cast shadows), and the fit returned is Lambertian + specular lobes with a Cauchy
loss (:mod:`photostereo.estimate.specular`), which keeps the robust Lambertian
fit wherever the lobes do not earn their keep.

The chosen rough candidate is then fitted to all pixels (reusing the decision fit
when the grid is every pixel; one roughness for the scene exactly as ``--model``
fits it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from photostereo.conventions import check_array
from photostereo.errors import PhotostereoError
from photostereo.estimate._result import PixelFit
from photostereo.estimate.lambertian import fit_lambertian_robust
from photostereo.estimate.observations import observation_counts
from photostereo.noise import NoiseModel
from photostereo.reflectance import ROUGHNESS_BOUNDS, ROUGHNESS_UNITS, radiance, radiance_and_jacobian

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "pixel_rss", "information_criterion", "gain_spread", "choose", "roughness_std",
    "roughness_levels", "segment_roughness", "upsample_labels", "refine_region_boundaries", "decision_grid",
    "select_model", "held_out_error", "compare_held_out", "trimming_pays", "fit_auto",
    "scene_roughness_evidence", "reference_roughness_evidence", "EVIDENCE_PIXELS", "REFERENCE_ROUGH_MODEL"
]


ROUGH_CANDIDATES = ("oren-nayar", "fujii")
"""Rough models compared by default; the first is the reference the others must beat.

Only the models linear in albedo: the full model's interreflection term and
EON's multiple-scattering lobe depend on the absolute albedo, which images with
lights of unknown absolute intensity do not determine (on DiLiGenT bear and pot1
they won on fit and lost on normals). They stay available by name (``--model``).
"""

DEFAULT_MARGIN = 10.0
"""BIC lead a richer candidate needs over a simpler one (Kass-Raftery: > 10 is very strong)."""

DEFAULT_DECISION_PIXELS = 1024
"""Most pixels in the decision grid; more only sharpens evidence that is already decisive."""

DEFAULT_COMPARE_PIXELS = 256
"""Most pixels on which the rough reflectance models are compared with each other."""

PROBE_PIXELS = 64
"""Pixels of the grid on which the per-pixel roughness is tried first: the per-pixel and
per-region candidates are fitted on the whole grid only if it could count there."""

REFERENCE_ROUGHNESS = 0.3
"""Least roughness at which a pixel's ability to tell roughness is judged (the qualitative
models' derivative vanishes at 0)."""

MIN_DECISION_OBSERVATIONS = 4
"""Usable observations a pixel needs to take part in the decision: one more than its normal
and albedo (the noise comes from the shared noise model, not from the pixel's residuals)."""

MIN_PIXEL_ROUGHNESS_OBSERVATIONS = 5
"""Usable observations a pixel needs for its own roughness in the per-pixel candidate."""

ZERO_ROUGHNESS_SE = 2.0
"""A shared roughness parameter within this many standard errors of 0 counts as none."""

MAX_GAIN_SHARE = 0.9
"""A rough candidate whose best 10% of pixels carry more of its gain over Lambertian than
this is not evidence of roughness (highlights, edges, interreflections): on renders the
share is 0.24-0.46 with 6 or more lights and 0.72 with 4; on DiLiGenT bear, where
Oren-Nayar is 1.5 degrees worse than Lambertian, 0.98."""

MIN_EXPLAINED = 0.2
"""Share of Lambertian's misfit beyond the noise model (its noise scale above 1) that a rough
candidate with one roughness for the scene or per region must explain: one that explains less
fits a surface whose misfit is mostly something else (gloss, interreflection), and its normals
follow that. On renders of rough surfaces the share is about 1, and 23-51% with 3-5 degree
errors in the light directions (where Oren-Nayar's normals are 3-4 times better than
Lambertian's); on DiLiGenT pot1 (Oren-Nayar 9.1 degrees against Lambertian's 8.7) Oren-Nayar
explains 7%, pot2 16%, cat 11%, ball 1%."""

MIN_EXPLAINED_PIXEL = 0.5
""":data:`MIN_EXPLAINED` of a roughness per pixel, which explains more of any misfit by its
many parameters: on DiLiGenT pot2 Fujii per pixel explains 26% and its normals are 0.8 degrees
worse than Lambertian's, on pot1 19%; with 3-5 degree errors in the light directions 25-53%."""

MIN_DECISION_PIXELS = 16
"""Fewer eligible pixels than this and nothing is decided: the Lambertian estimate stays."""

HOLDOUT_FOLDS = 4
"""Interleaved folds of the lights in the held-out-light checks (each fold's lights predicted from the rest)."""

HOLDOUT_MARGIN = 0.035
"""Relative lead in median held-out error a richer fit (trimmed observations, a roughness) needs
over the simpler one. Trimming on DiLiGenT pot1, which improved the normals, had 11%; a rough
model on a sphere with 3-5 degree errors in the light directions (it improved the normals
threefold) 7-22%; Fujii for the scene on our Cycles render of a rough bowl (1.12 degrees against
6.21) 4.1%; Fujii per region on pot1 and Oren-Nayar per region on ball (worse normals than
Lambertian) 2-3%. 3.5% lies between those that went with better normals and those that did not
(at 5% the bowl kept robust Lambertian; the ten DiLiGenT crops and UW gray decide alike at both)."""

MIN_HOLDOUT_LIGHTS = 8
"""Fewer lights than this and no held-out check is made: with :data:`HOLDOUT_FOLDS` folds a
pixel keeps at least 6 lights to fit, two more than a rough pixel's four parameters."""

MIN_HOLDOUT_OBSERVATIONS = 100
"""Fewer held-out observations predicted by both fits than this and the simpler fit stays."""

PIXEL_PRIOR = 1e-8
"""Weight of the solver's per-pixel roughness prior in the decision's per-pixel fit (nearly none)."""

GRANULARITY_WORDS = {
    "none": "no roughness term",
    "scene": "one roughness for the scene",
    "region": "one roughness per region",
    "pixel": "one roughness per pixel",
}


@dataclass
class Selection:
    """The outcome of :func:`select_model`.

    Attributes
    ----------
    model : str
        ``"lambertian-robust"`` or the chosen rough model (:func:`fit_auto` may
        make it ``"lambertian+specular"``).
    roughness_mode : str or None
        ``"scene"``, ``"region"`` or ``"pixel"``; None for the Lambertian choice.
    fit : PixelFit or None
        The chosen model fitted to all P pixels; ``fit.info["selection"]`` is
        ``info``. None when a rough model was chosen but only the decision was
        asked for.
    regions : (H, W) int32 or None
        Region labels (-1 outside the mask) when regions were chosen.
    info : dict
        ``decision`` (``model``, ``granularity``, ``roughness_mode``,
        ``roughness``), ``criterion``, ``margin``, ``candidates`` (each with
        ``model``, ``granularity``, ``roughness_parameters``, ``parameters``,
        ``rss``, ``bic``, ``delta_bic``, ``roughness``, ``seconds``, and for
        the rough ones :func:`gain_spread` over Lambertian),
        ``reflectance_models`` (the rough models compared on ``compare_pixels``
        pixels, or None), ``decision_pixels``, ``pixels``, ``stride``,
        ``observations``, ``noise_level`` (median per-pixel noise standard
        deviation of the chosen fit), ``regions`` (count and sizes),
        ``summary`` (one line), ``timings``, and ``region_map`` (the (H, W)
        labels) when regions were chosen.
    """

    model: str
    roughness_mode: str | None
    fit: PixelFit | None
    regions: np.ndarray | None
    info: dict


# ------------------------------------------------------------------ criterion


def pixel_rss(model, intensities, used, lights, normals, albedo, roughness, weights=None) -> np.ndarray:
    """Residual sum of squares of each pixel over its used observations.

    Parameters
    ----------
    model : str
        A reflectance model of :mod:`photostereo.reflectance`.
    intensities : (K, P) float
    used : (K, P) bool
    lights : (K, 3) float
    normals : (P, 3) float
        Finite unit normals.
    albedo : (P,) float
    roughness : (P,) float or scalar
    weights : (K, P) float, optional
        Each observation's weight, e.g. ``1 / v(I)`` of a noise model (then the
        sum is the pixel's chi-square).

    Returns
    -------
    rss : (P,) float64

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.
    .. [2] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.select import pixel_rss
    >>> from photostereo.reflectance import radiance
    >>> lights, normals = synthetic.ring_lights(8), np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> observed = radiance("lambertian", normals, lights, 0.5, 0.0) + 0.01
    >>> np.round(pixel_rss("lambertian", observed, np.ones(observed.shape, bool), lights, normals,
    ...                    np.array([0.5, 0.5]), 0.0), 6).tolist()
    [0.0008, 0.0008]
    """
    dims: dict = {}
    y = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    w = check_array("used", used, ("K", "P"), dtype_kind="b", dims=dims)
    pred = radiance(model, normals, lights, albedo, roughness)
    resid = np.where(w, pred - np.nan_to_num(y.astype(np.float64)), 0.0)
    if weights is not None:
        return np.einsum("kp,kp,kp->p", resid, resid, check_array("weights", weights, ("K", "P"), dims=dims))
    return np.einsum("kp,kp->p", resid, resid)


def information_criterion(chi2, counts, parameters: int, scale_floor: float = 1e-12) -> float:
    """BIC with the shared noise model, its scale fitted.

    Parameters
    ----------
    chi2 : (P,) float
        Each pixel's sum of squared residuals over the noise model's variance.
    counts : (P,) int
        Used observations of each pixel.
    parameters : int
        Model parameters, the noise scale excluded (every candidate has it).
    scale_floor : float
        Smallest noise scale ``chi2 / N`` believed (keeps an exact fit finite).

    Returns
    -------
    bic : float
        ``N (ln(2 pi max(chi2 / N, floor)) + 1) + (parameters + 1) ln N``, ``N = sum counts``.

    References
    ----------
    .. [1] Schwarz, G. (1978). Estimating the dimension of a model. The Annals of
           Statistics, 6(2), 461-464.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.select import information_criterion
    >>> chi2, counts = np.full(100, 12.0), np.full(100, 12)
    >>> simple = information_criterion(chi2, counts, parameters=300)
    >>> richer = information_criterion(0.99 * chi2, counts, parameters=301)  # 1% better fit, one more parameter
    >>> round(richer - simple, 2)
    -4.97
    """
    dims: dict = {}
    chi2 = np.asarray(check_array("chi2", chi2, ("P",), dtype_kind="fiu", dims=dims), dtype=np.float64)
    n = np.asarray(check_array("counts", counts, ("P",), dtype_kind="iu", dims=dims), dtype=np.float64)
    if np.any(n < 1):
        raise PhotostereoError("counts: every pixel needs at least one used observation")
    total = n.sum()
    scale = max(chi2.sum() / total, scale_floor)
    return float(total * (np.log(2.0 * np.pi * scale) + 1.0) + (parameters + 1) * np.log(total))


def gain_spread(chi2_simple, chi2_rich) -> dict:
    """How a richer candidate's fit gain over a simpler one is spread over the pixels.

    A gain that a few pixels carry (highlights, edges) is weaker evidence of a
    different reflectance than one that most pixels share.

    Parameters
    ----------
    chi2_simple, chi2_rich : (P,) float
        Each pixel's chi-square under the two candidates.

    Returns
    -------
    spread : dict
        ``pixels_improved`` (fraction whose chi-square fell; None for no pixel) and
        ``gain_share_top10`` (share of the total gain from the best 10% of the
        pixels, above 1 when other pixels lose; None when there is no gain).

    References
    ----------
    .. [1] The model selection of the README, section "Using it" (``--model auto``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.select import gain_spread
    >>> simple = np.full(10, 10.0)
    >>> spread = gain_spread(simple, np.array([1.0] + [10.0] * 9))  # one pixel carries the whole gain
    >>> spread["pixels_improved"], spread["gain_share_top10"]
    (0.1, 1.0)
    """
    gain = np.asarray(chi2_simple, dtype=np.float64) - np.asarray(chi2_rich, dtype=np.float64)
    total = float(gain.sum())
    top = float(np.sort(gain)[::-1][:max(1, gain.size // 10)].sum())
    improved = float(np.mean(gain > 0)) if gain.size else None  # no pixel scored: no fraction (nor NumPy's warning)
    return {"pixels_improved": improved, "gain_share_top10": top / total if total > 0 else None}


def choose(candidates: list[dict], margin: float = DEFAULT_MARGIN) -> int:
    """Index of the simplest candidate whose ``bic`` is within ``margin`` of the lowest.

    Candidates are ranked by ``parameters``, then by their order in the list
    (earlier is preferred: put the reference model first).

    References
    ----------
    .. [1] Schwarz, G. (1978). Estimating the dimension of a model. The Annals of
           Statistics, 6(2), 461-464.
    .. [2] The model selection of the README, section "Using it" (``--model auto``).

    Examples
    --------
    >>> from photostereo.estimate.select import choose
    >>> candidates = [{"parameters": 3, "bic": 100.0}, {"parameters": 4, "bic": 98.0}, {"parameters": 5, "bic": 60.0}]
    >>> choose(candidates, margin=10.0), choose(candidates, margin=50.0)
    (2, 0)
    """
    if not candidates:
        raise PhotostereoError("candidates: nothing to choose from")
    best = min(c["bic"] for c in candidates)
    order = sorted(range(len(candidates)), key=lambda i: (candidates[i]["parameters"], i))
    return next(i for i in order if candidates[i]["bic"] <= best + margin)


# ------------------------------------------------------- roughness uncertainty


def roughness_std(model, used, lights, normals, albedo, roughness, noise_variance) -> np.ndarray:
    """Standard deviation of each pixel's roughness from the Gauss-Newton covariance.

    The pixel's parameters are the normal (two tangent steps), the albedo and the
    roughness; ``cov = s^2 (J^T J)^-1``. Evaluated at a roughness of at least a
    reference value, it says how well each pixel's geometry and lights can tell
    roughness (near the view axis they cannot: tan(beta) -> 0), also where the
    fitted roughness is 0 and the derivative of the qualitative models vanishes.

    Parameters
    ----------
    model : str
    used : (K, P) bool
    lights : (K, 3) float
    normals : (P, 3) float
    albedo : (P,) float
    roughness : (P,) float or scalar
        Where the Jacobian is taken.
    noise_variance : (P,) float
        ``s^2`` of each pixel, e.g. ``RSS / (n - 4)`` of its fit.

    Returns
    -------
    std : (P,) float64
        In the model's roughness unit; inf where the roughness is not identifiable.

    References
    ----------
    .. [1] Marquardt, D. W. (1963). An algorithm for least-squares estimation of
           nonlinear parameters. Journal of the Society for Industrial and Applied
           Mathematics, 11(2), 431-441.
    .. [2] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import fit_lambertian_robust, masked_observations
    >>> scene = synthetic.render(synthetic.sphere((20, 20)), synthetic.ring_lights(12, polar_deg=45.0),
    ...                          model="oren-nayar", roughness=0.5, noise=0.002)
    >>> stack = scene.to_stack()
    >>> intensities, usable = masked_observations(stack)
    >>> lambertian = fit_lambertian_robust(intensities, stack.light_directions, usable)
    >>> from photostereo.estimate.select import roughness_std
    >>> std = roughness_std("oren-nayar", usable, stack.light_directions, np.nan_to_num(lambertian.normals),
    ...                     lambertian.albedo, 0.5, np.full(usable.shape[1], 0.002 ** 2))
    >>> bool(np.nanmedian(std) < 0.1)
    True
    """
    dims: dict = {}
    w = check_array("used", used, ("K", "P"), dtype_kind="b", dims=dims).astype(np.float64)
    s2 = np.asarray(check_array("noise_variance", noise_variance, ("P",), dtype_kind="fiu", dims=dims), np.float64)
    shade = radiance_and_jacobian(model, normals, lights, albedo, roughness)
    jac = np.concatenate([shade.d_normal, shade.d_albedo[..., None], shade.d_roughness[..., None]], axis=2)
    jac = jac * w[..., None]  # (K, P, 4)
    hessian = np.einsum("kpi,kpj->pij", jac, jac)
    # Scale to unit diagonal so that the conditioning test is unit-free.
    diag = np.diagonal(hessian, axis1=1, axis2=2)
    scale = 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0))
    scaled = hessian * scale[:, :, None] * scale[:, None, :]
    eig, vec = np.linalg.eigh(scaled)
    ok = (eig[:, 0] > 1e-12 * eig[:, -1]) & (diag[:, 3] > 0)
    inv_rr = np.einsum("pk,pk->p", vec[:, 3, :] ** 2, 1.0 / np.where(ok[:, None], eig, 1.0)) * scale[:, 3] ** 2
    return np.where(ok, np.sqrt(s2 * inv_rr), np.inf)


# ------------------------------------------------------------------- regions


def _kmeans_1d(values: np.ndarray, k: int, iterations: int = 50):
    """Lloyd's k-means on sorted 1-D values from quantile starts: (centres, labels)."""
    centres = np.quantile(values, (np.arange(k) + 0.5) / k)
    labels = np.zeros(values.size, dtype=np.int64)
    for _ in range(iterations):
        cuts = 0.5 * (centres[1:] + centres[:-1])
        labels = np.searchsorted(cuts, values)
        new = np.array([values[labels == j].mean() if np.any(labels == j) else centres[j] for j in range(k)])
        if np.allclose(new, centres):
            break
        centres = np.sort(new)
    return centres, labels


def roughness_levels(values: np.ndarray, *, min_step: float, min_count: int, max_levels: int):
    """Quantise roughness values into the most levels that stay distinct.

    Tries ``max_levels`` down to 1 levels (1-D k-means) and keeps the first
    where neighbouring levels are at least ``min_step`` apart and every level
    holds ``min_count`` values.

    Parameters
    ----------
    values : (M,) float
    min_step : float
    min_count : int
    max_levels : int

    Returns
    -------
    centres : (L,) float64 sorted, labels : (M,) int64 in [0, L)

    References
    ----------
    .. [1] Lloyd, S. P. (1982). Least squares quantization in PCM. IEEE Transactions on
           Information Theory, 28(2), 129-137.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.select import roughness_levels
    >>> values = np.array([0.1] * 50 + [0.5] * 50) + np.linspace(-0.01, 0.01, 100)
    >>> centres, labels = roughness_levels(values, min_step=0.1, min_count=10, max_levels=4)
    >>> np.round(centres, 2).tolist(), np.bincount(labels).tolist()
    ([0.09, 0.51], [50, 50])
    """
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    for k in range(min(max_levels, values.size), 1, -1):
        centres, labels = _kmeans_1d(values, k)
        sizes = np.bincount(labels, minlength=k)
        if np.all(np.diff(centres) >= min_step) and sizes.min() >= min_count:
            return centres, labels
    return np.array([values.mean()]), np.zeros(values.size, dtype=np.int64)


def _nan_median_filter(values: np.ndarray, radius: int) -> np.ndarray:
    """Median of the finite values in each (2 radius + 1)^2 window (NaN where none)."""
    h, w = values.shape
    padded = np.pad(values, radius, constant_values=np.nan)
    windows = [padded[dr:dr + h, dc:dc + w] for dr in range(2 * radius + 1) for dc in range(2 * radius + 1)]
    stack = np.stack(windows)
    out = np.full(values.shape, np.nan)
    have = np.isfinite(stack).any(axis=0)
    out[have] = np.nanmedian(stack[:, have], axis=0)
    return out


def segment_roughness(roughness, std, mask, *, min_pixels: int, min_step: float = 0.05,
                      max_std: float | None = None, max_levels: int = 4, radius: int = 1) -> np.ndarray:
    """Connected regions of similar roughness, each at least ``min_pixels`` large.

    1. Pixels whose roughness is known to ``max_std`` are reliable; their map is
       smoothed by a median over (2 ``radius`` + 1)^2 windows of reliable pixels
       (a median keeps the steps between regions where they are).
    2. The smoothed values are quantised into levels (:func:`roughness_levels`).
    3. Connected components (8-neighbour) of each level are the regions; those
       under ``min_pixels`` are dropped.
    4. Every other mask pixel joins the nearest region.

    Parameters
    ----------
    roughness : (H, W) float
        Per-pixel roughness (NaN outside the mask).
    std : (H, W) float
        Its standard deviation (inf where unidentifiable).
    mask : (H, W) bool
    min_pixels : int
        Smallest region.
    min_step : float
        Smallest roughness difference between neighbouring levels.
    max_std : float, optional
        Reliability threshold; ``min_step`` by default.
    max_levels : int
    radius : int
        Half-width of the median window, pixels (0: no smoothing).

    Returns
    -------
    labels : (H, W) int32
        0 .. R-1 inside the mask (R >= 1 when the mask is not empty), -1 outside.

    References
    ----------
    .. [1] Lloyd, S. P. (1982). Least squares quantization in PCM. IEEE Transactions on
           Information Theory, 28(2), 129-137.
    .. [2] The model selection of the README, section "Using it" (``--model auto``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.select import segment_roughness
    >>> roughness = np.where(np.arange(16) < 8, 0.1, 0.5) * np.ones((16, 1))  # two halves
    >>> labels = segment_roughness(roughness, np.full((16, 16), 0.01), np.ones((16, 16), bool), min_pixels=20)
    >>> np.unique(labels).tolist(), bool(labels[0, 0] != labels[0, 15])
    ([0, 1], True)
    """
    from scipy import ndimage

    dims: dict = {}
    mask = check_array("mask", mask, ("H", "W"), dtype_kind="b", dims=dims)
    rough = np.asarray(check_array("roughness", roughness, ("H", "W"), dtype_kind="f", dims=dims), np.float64)
    std = np.asarray(check_array("std", std, ("H", "W"), dtype_kind="f", dims=dims), np.float64)
    if min_pixels < 1:
        raise PhotostereoError(f"min_pixels: must be at least 1, got {min_pixels}")
    if not min_step > 0:
        raise PhotostereoError(f"min_step: must be positive, got {min_step}")
    max_std = min_step if max_std is None else max_std
    labels = np.full(mask.shape, -1, dtype=np.int32)
    if not mask.any():
        return labels
    reliable = mask & np.isfinite(rough) & np.isfinite(std) & (std <= max_std)
    smooth = _nan_median_filter(np.where(reliable, rough, np.nan), radius) if radius > 0 else rough
    kept = np.zeros(mask.shape, dtype=bool)
    if reliable.sum() >= min_pixels:
        _, level = roughness_levels(smooth[reliable], min_step=min_step, min_count=min_pixels,
                                    max_levels=max_levels)
        level_map = np.full(mask.shape, -1)
        level_map[reliable] = level
        count = 0
        for value in np.unique(level):
            components, num_components = ndimage.label(level_map == value, structure=np.ones((3, 3)))
            sizes = np.bincount(components.ravel(), minlength=num_components + 1)
            for c in np.flatnonzero(sizes >= min_pixels):
                if c == 0:
                    continue
                labels[components == c] = count
                kept |= components == c
                count += 1
    if not kept.any():
        labels[mask] = 0
        return labels
    _, (rows, cols) = ndimage.distance_transform_edt(~kept, return_indices=True)
    filled = labels[rows, cols]
    labels[mask] = filled[mask]
    return labels


def upsample_labels(labels_grid: np.ndarray, stride: int, mask: np.ndarray) -> np.ndarray:
    """Labels of a ``[::stride, ::stride]`` grid spread to every mask pixel (nearest grid pixel).

    Parameters
    ----------
    labels_grid : (ceil(H/stride), ceil(W/stride)) int
        -1 where unlabelled.
    stride : int
    mask : (H, W) bool

    Returns
    -------
    labels : (H, W) int32, -1 outside the mask

    References
    ----------
    .. [1] The model selection of the README, section "Using it" (``--model auto``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.select import upsample_labels
    >>> upsample_labels(np.array([[0, 1]]), 2, np.ones((2, 4), bool)).tolist()
    [[0, 0, 1, 1], [0, 0, 1, 1]]
    """
    from scipy import ndimage

    seeds = np.full(mask.shape, -1, dtype=np.int32)
    seeds[::stride, ::stride] = labels_grid
    have = seeds >= 0
    out = np.full(mask.shape, -1, dtype=np.int32)
    if not have.any():
        return out
    _, (rows, cols) = ndimage.distance_transform_edt(~have, return_indices=True)
    out[mask] = seeds[rows, cols][mask]
    return out


def refine_region_boundaries(labels, mask, chi2_by_label, *, width: int, min_gain: float = 4.0) -> np.ndarray:
    """Regions at the image's resolution: pixels near a boundary join the region that fits them.

    Labels spread from a coarse grid (:func:`upsample_labels`) put every boundary
    on the grid's blocks. Each mask pixel within ``width`` pixels of another
    region takes the region under whose roughness its chi-square is lowest, where
    that is lower than under its own label's by ``min_gain`` (pixels that cannot
    tell the roughness apart, e.g. facing the camera, keep their label); then each
    region keeps only its connected part (8-neighbour) of the most pixels, and
    the pixels cut off join the neighbouring region they touch most.

    Parameters
    ----------
    labels : (H, W) int
        0 .. R-1 inside the mask, -1 outside.
    mask : (H, W) bool
    chi2_by_label : callable
        ``chi2_by_label(pixels)`` with ``pixels`` (M,) indices into the mask's
        pixels (row-major) returns (R, M) float: each pixel's chi-square under
        each region's roughness.
    width : int
        Half-width of the band around the boundaries that is re-decided, pixels
        (the decision grid's stride).
    min_gain : float
        Chi-square drop a pixel needs to change region (4: two standard deviations).

    Returns
    -------
    labels : (H, W) int32

    References
    ----------
    .. [1] The model selection of the README, section "Using it" (``--model auto``).

    Examples
    --------
    Coarse labels put the boundary at column 8; the pixels fit best by the other
    region up to column 5 move to it.

    >>> import numpy as np
    >>> from photostereo.estimate.select import refine_region_boundaries
    >>> coarse = np.where(np.arange(12) < 8, 0, 1) * np.ones((8, 1), int)
    >>> truth = (np.where(np.arange(12) < 5, 0, 1) * np.ones((8, 1), int)).ravel()
    >>> def chi2_by_label(pixels):  # 0 under the true region's roughness, 10 under the other
    ...     return np.stack([np.where(truth[pixels] == region, 0.0, 10.0) for region in (0, 1)])
    >>> refine_region_boundaries(coarse, np.ones((8, 12), bool), chi2_by_label, width=4)[0].tolist()
    [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1]
    """
    from scipy import ndimage

    labels = np.asarray(labels, dtype=np.int32).copy()
    size = 2 * width + 1
    inside = np.where(mask, labels, np.iinfo(np.int32).max)
    band = mask & ((ndimage.maximum_filter(np.where(mask, labels, -1), size=size) != labels)
                   | (ndimage.minimum_filter(inside, size=size) != labels))
    order = np.full(mask.shape, -1, dtype=np.int64)
    order[mask] = np.arange(int(mask.sum()))
    pixels = order[band]
    if pixels.size == 0:
        return labels
    chi2 = np.asarray(chi2_by_label(pixels), dtype=np.float64)
    current = labels[band]
    best = np.argmin(chi2, axis=0)
    columns = np.arange(pixels.size)
    better = chi2[best, columns] < chi2[current, columns] - min_gain
    labels[band] = np.where(better, best, current)
    return _keep_largest_components(labels, mask)


def _keep_largest_components(labels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each label's largest connected part (8-neighbour); the other parts join the label they border most."""
    from scipy import ndimage

    structure = np.ones((3, 3))
    for value in np.unique(labels[mask]):
        parts, count = ndimage.label(labels == value, structure=structure)
        if count < 2:
            continue
        keep = np.argmax(np.bincount(parts.ravel())[1:]) + 1
        for part in range(1, count + 1):
            if part == keep:
                continue
            piece = parts == part
            ring = ndimage.binary_dilation(piece, structure=structure) & ~piece & mask
            neighbours = labels[ring]
            neighbours = neighbours[neighbours != value]
            if neighbours.size:
                labels[piece] = np.bincount(neighbours).argmax()
    return labels


def decision_grid(eligible: np.ndarray, max_pixels: int) -> int:
    """The smallest stride whose ``[::stride, ::stride]`` grid holds at most ``max_pixels`` eligible pixels.

    References
    ----------
    .. [1] The model selection of the README, section "Using it" (``--model auto``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.estimate.select import decision_grid
    >>> decision_grid(np.ones((100, 100), bool), max_pixels=2500)
    2
    """
    total = int(eligible.sum())
    stride = max(1, int(np.floor(np.sqrt(total / max(max_pixels, 1)))))
    while int(eligible[::stride, ::stride].sum()) > max_pixels:
        stride += 1
    return stride


# -------------------------------------------------------------------- selection


@dataclass
class _Subset:
    """Observations of the pixels a decision is made on, and what every fit of them shares."""

    obs: np.ndarray  # (K, D)
    used: np.ndarray  # (K, D) bool
    lights: np.ndarray  # (K, 3)
    normals: np.ndarray  # (D, 3) robust Lambertian start
    albedo: np.ndarray  # (D,)
    weights: np.ndarray  # (K, D) 1 / v(I) of the noise model where used, else 0
    solver_options: dict

    @property
    def counts(self) -> np.ndarray:
        return self.used.sum(axis=0)

    def take(self, cols: np.ndarray) -> "_Subset":
        return _Subset(self.obs[:, cols], self.used[:, cols], self.lights, self.normals[cols], self.albedo[cols],
                       self.weights[:, cols], self.solver_options)


def _fit_candidate(sub: _Subset, model: str, granularity: str, regions=None, roughness_init=None,
                   scene_chi2=None):
    """Fit one candidate to a subset and score it.

    ``scene_chi2`` (D,): the per-pixel candidate's pixels with fewer than
    :data:`MIN_PIXEL_ROUGHNESS_OBSERVATIONS` keep the scene fit (and its score).

    Returns
    -------
    fit : PixelFit
        Over the subset's D pixels.
    candidate : dict
        ``model``, ``granularity``, ``roughness_parameters``, ``parameters``,
        ``chi2``, ``noise_scale`` (chi2 / N), ``bic``, ``roughness`` (summary),
        ``seconds``, and ``roughness_zero`` (the shared roughness within
        :data:`ZERO_ROUGHNESS_SE` standard errors of 0, every label) for the
        scene and region candidates.
    chi2 : (D,) float64
        Each pixel's chi-square.
    """
    from photostereo.estimate.oren_nayar import fit_oren_nayar

    t0 = time.perf_counter()
    fitted = "lambertian" if granularity == "none" else model
    if granularity == "none":  # the robust Lambertian estimate itself: what is returned if it wins
        fit = PixelFit(normals=sub.normals, albedo=sub.albedo, valid=np.all(np.isfinite(sub.normals), axis=1),
                       residual=np.full(sub.albedo.shape, np.nan))
    else:
        # A per-pixel roughness free of the solver's pull to the scene value: the
        # criterion wants the likelihood's maximum and the segmentation an unbiased
        # map (pixels that cannot tell roughness are left out by their std instead).
        prior = {"roughness_prior": PIXEL_PRIOR} if granularity == "pixel" else {}
        fit = fit_oren_nayar(sub.obs, sub.lights, sub.used, sub.normals, sub.albedo, model=fitted,
                             roughness_mode=granularity, regions=regions, roughness_init=roughness_init,
                             sample_pixels=None, **prior, **sub.solver_options)
    seconds = time.perf_counter() - t0
    ok = fit.valid & np.all(np.isfinite(fit.normals), axis=1)
    rss = np.empty(ok.size)
    rough = 0.0 if fit.roughness is None else fit.roughness[ok]
    rss[ok] = pixel_rss(fitted, sub.obs[:, ok], sub.used[:, ok], sub.lights, fit.normals[ok], fit.albedo[ok], rough,
                        sub.weights[:, ok])
    if not ok.all():  # pixels the fit left out are scored at their Lambertian start
        rss[~ok] = pixel_rss("lambertian", sub.obs[:, ~ok], sub.used[:, ~ok], sub.lights,
                             np.nan_to_num(sub.normals[~ok]), sub.albedo[~ok], 0.0, sub.weights[:, ~ok])
    extra = {"none": 0, "scene": 1}.get(granularity)
    if granularity == "pixel":
        few = sub.counts < MIN_PIXEL_ROUGHNESS_OBSERVATIONS
        if scene_chi2 is not None and few.any():
            rss[few] = scene_chi2[few]
        extra = int((~few).sum()) + int(few.any())
    if granularity == "region":
        extra = int(np.unique(regions).size)
    params = 3 * ok.size + extra
    candidate = {
        "model": "lambertian" if granularity == "none" else model, "granularity": granularity,
        "roughness_parameters": extra, "parameters": params, "chi2": float(rss.sum()),
        "noise_scale": float(rss.sum() / max(sub.counts.sum(), 1)),
        "bic": information_criterion(rss, sub.counts, params),
        "roughness": _roughness_summary(fit, granularity), "seconds": seconds,
    }
    if granularity in ("scene", "region"):
        value = np.asarray(fit.info["roughness_parameter_value"], dtype=np.float64)
        error = np.asarray(fit.info["roughness_parameter_std_error"], dtype=np.float64)
        candidate["roughness_zero"] = bool(np.all(~(value > ZERO_ROUGHNESS_SE * error)))
    return fit, candidate, rss


def _pixel_roughness_std(sub: _Subset, model: str, fit: PixelFit, noise_scale: float) -> np.ndarray:
    """(D,) std of a per-pixel fit's roughness (inf where the fit failed or has no roughness of its own).

    The noise variance of a pixel is the noise model's mean over its used
    observations, times the candidate's fitted ``noise_scale``.
    """
    ok = fit.valid & np.all(np.isfinite(fit.normals), axis=1) & (sub.counts >= MIN_PIXEL_ROUGHNESS_OBSERVATIONS)
    at = np.clip(np.maximum(fit.roughness[ok], REFERENCE_ROUGHNESS), 0.0, ROUGHNESS_BOUNDS[model][1])
    inverse = np.where(sub.used[:, ok], sub.weights[:, ok], 0.0)
    variance = np.where(sub.used[:, ok], 1.0 / np.where(inverse > 0, inverse, 1.0), 0.0)
    s2 = noise_scale * variance.sum(axis=0) / np.maximum(sub.counts[ok], 1)
    std = np.full(ok.size, np.inf)
    std[ok] = roughness_std(model, sub.used[:, ok], sub.lights, fit.normals[ok], fit.albedo[ok], at, s2)
    return std


def _scatter_fit(fit: PixelFit, index: np.ndarray, num_pixels: int) -> PixelFit:
    """A fit over a subset of pixels spread back to all P (NaN, 0 or False elsewhere)."""

    def spread(values, fill):
        if values is None:
            return None
        out = np.full((num_pixels,) + values.shape[1:], fill, dtype=values.dtype)
        out[index] = values
        return out

    return PixelFit(
        normals=spread(fit.normals, np.nan), albedo=spread(fit.albedo, np.nan),
        valid=spread(fit.valid, False), residual=spread(fit.residual, np.nan),
        roughness=spread(fit.roughness, np.nan), iterations=spread(fit.iterations, 0),
        converged=spread(fit.converged, False), uncertainty=spread(fit.uncertainty, np.nan),
        info={**fit.info, "invalid_pixels": int(num_pixels - fit.valid.sum())},
    )


def _scene_roughness(fit: PixelFit) -> float:
    value = fit.info.get("roughness")
    if isinstance(value, dict):
        return float(np.median(list(value.values()))) if value else 0.0
    return float(value) if value is not None else 0.0


def _roughness_summary(fit: PixelFit, granularity: str):
    if granularity == "none":
        return None
    if granularity == "pixel":
        r = fit.roughness[fit.valid]
        return {"median": float(np.median(r)), "p10": float(np.percentile(r, 10)),
                "p90": float(np.percentile(r, 90))} if r.size else None
    value = fit.info.get("roughness")
    return {int(k): float(v) for k, v in value.items()} if isinstance(value, dict) else float(value)


def _check_options(models, granularities, margin, decision_pixels, compare_pixels):
    unknown = [m for m in models if ROUGHNESS_UNITS.get(m) is None]
    if not models or unknown:
        raise PhotostereoError(f"models: {unknown[0] if unknown else 'none'!r} is not a rough model "
                               f"(choose from {', '.join(ROUGH_CANDIDATES)})")
    bad = [g for g in granularities if g not in ("scene", "region", "pixel")]
    if bad or not granularities:
        raise PhotostereoError(f"granularities: {bad[0] if bad else 'none'!r} is not scene, region or pixel")
    for name, value in (("decision_pixels", decision_pixels), ("compare_pixels", compare_pixels)):
        if value < 16:
            raise PhotostereoError(f"{name}: must be at least 16, got {value}")
    if not margin >= 0:
        raise PhotostereoError(f"margin: must be non-negative, got {margin}")


def select_model(
    intensities,
    lights,
    usable,
    mask,
    lambertian: PixelFit,
    *,
    models=ROUGH_CANDIDATES,
    granularities=("scene", "region", "pixel"),
    margin: float = DEFAULT_MARGIN,
    decision_pixels: int = DEFAULT_DECISION_PIXELS,
    compare_pixels: int = DEFAULT_COMPARE_PIXELS,
    min_region_pixels: int | None = None,
    min_step: float = 0.05,
    max_levels: int = 4,
    noise: NoiseModel | None = None,
    noise_floor: float = 1e-6,
    max_iter: int | None = None,
    final_fit: bool = True,
    progress=None,
    decision_progress=None,
) -> Selection:
    """Decide from the data how much reflectance model a scene needs, and fit it.

    The candidates are fitted to a decision grid and scored as the module's
    docstring says (:meth:`_Decision.run`: the criterion, what is not evidence,
    the held-out lights); the winner is fitted to all pixels.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations of the P mask pixels (light intensities divided out).
    lights : (K, 3) float
        Unit light directions.
    usable : (K, P) bool
        Observations neither dark nor saturated.
    mask : (H, W) bool
        The P pixels, in ``mask``'s row-major order.
    lambertian : PixelFit
        The robust Lambertian estimate of the P pixels (start of every fit, and
        the result when no roughness term is needed).
    models : sequence of str
        Rough models to compare; the first is the reference.
    granularities : sequence of str
        Which of ``"scene"``, ``"region"``, ``"pixel"`` to consider beyond ``"none"``.
    margin : float
        BIC lead a richer candidate needs (see :func:`choose`).
    decision_pixels, compare_pixels : int
        Most pixels in the decision grid, and in the comparison of the rough models.
    min_region_pixels, min_step, max_levels :
        The regions (:func:`segment_roughness`): the smallest, in image pixels
        (``max(64, 2%`` of the mask) by default), the smallest roughness step
        between them (radians or r), the most roughness levels.
    noise : NoiseModel, optional
        The stack's noise model; estimated from ``lambertian``'s residuals when
        absent (:func:`photostereo.noise.estimate_noise`).
    noise_floor : float
        Smallest noise standard deviation believed (an exact render's may be 0).
    max_iter : int, optional
        Iteration limit of the rough solvers.
    final_fit : bool
        Fit the chosen candidate to all P pixels; when False only decide
        (``Selection.fit`` is None, or ``lambertian``), e.g. to fit it in tiles.
    progress : callable, optional
        ``progress(done, total)`` during the final fit of a rough choice (pixels).
    decision_progress : callable, optional
        ``decision_progress(done, total)`` after each decision step (a candidate
        fitted, the held-out check); ``total`` is the most steps the decision can
        take, and the last call has ``done == total``.

    Returns
    -------
    selection : Selection

    Raises
    ------
    PhotostereoError
        Bad shapes, unknown models or granularities, bad limits.

    References
    ----------
    .. [1] Schwarz, G. (1978). Estimating the dimension of a model. The Annals of
           Statistics, 6(2), 461-464.
    .. [2] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.
    .. [3] Foi, A., Trimeche, M., Katkovnik, V., & Egiazarian, K. (2008). Practical
           Poissonian-Gaussian noise modeling and fitting for single-image raw-data. IEEE
           Transactions on Image Processing, 17(10), 1737-1754.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import fit_lambertian_robust, masked_observations
    >>> scene = synthetic.render(synthetic.sphere((20, 20)), synthetic.ring_lights(12, polar_deg=45.0),
    ...                          model="oren-nayar", roughness=0.5, noise=0.002)
    >>> stack = scene.to_stack()
    >>> intensities, usable = masked_observations(stack)
    >>> lambertian = fit_lambertian_robust(intensities, stack.light_directions, usable)
    >>> from photostereo.estimate.select import select_model
    >>> selection = select_model(intensities, stack.light_directions, usable, stack.mask, lambertian,
    ...                          granularities=("scene",))
    >>> selection.model, selection.roughness_mode
    ('oren-nayar', 'scene')
    """
    start = time.perf_counter()
    y, lights, used_all, mask, models = _checked_inputs(intensities, lights, usable, mask, lambertian, models)
    _check_options(models, granularities, margin, decision_pixels, compare_pixels)
    noise = _noise_or_estimate(noise, y, used_all, lights, lambertian, mask)
    eligible_p = lambertian.valid & (used_all.sum(axis=0) >= MIN_DECISION_OBSERVATIONS)
    if eligible_p.sum() < MIN_DECISION_PIXELS:
        return _undecided(lambertian, y.shape[1], int(eligible_p.sum()), margin, noise, time.perf_counter() - start)
    if min_region_pixels is None:
        min_region_pixels = max(64, int(0.02 * eligible_p.sum()))
    sub, subset, grid_mask, stride = _decision_subset(y, lights, used_all, mask, lambertian, eligible_p, noise,
                                                      decision_pixels, noise_floor, max_iter)
    decision = _Decision(sub, grid_mask, stride, tuple(granularities), margin, min_step, max_levels,
                         min_cells=max(4, int(np.ceil(min_region_pixels / stride ** 2))),
                         steps=_StepCounter(decision_progress, _most_steps(models)))
    chosen, comparison, held_out = decision.run(models, compare_pixels)
    decision_seconds = time.perf_counter() - start

    t0 = time.perf_counter()
    model_name, mode, final, regions_full = _fit_choice(decision, chosen, y, lights, used_all, mask, lambertian,
                                                        subset, noise, final_fit, progress)
    info = _selection_info(decision, chosen, comparison, held_out, noise, y.shape[1], regions_full, mask,
                           min_region_pixels, model_name, mode)
    info["timings"] = {"decision": decision_seconds, "final_fit": time.perf_counter() - t0}
    if final is not None:
        final.info = {**final.info, "selection": info}
    return Selection(model=model_name, roughness_mode=mode, fit=final, regions=regions_full, info=info)


def _checked_inputs(intensities, lights, usable, mask, lambertian: PixelFit, models):
    """The inputs of :func:`select_model` checked: (y, lights, used, mask, models)."""
    dims: dict = {}
    y = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    lights = np.asarray(check_array("lights", lights, ("K", 3), dtype_kind="f", finite=True, dims=dims), np.float64)
    usable = check_array("usable", usable, ("K", "P"), dtype_kind="b", dims=dims)
    mask = check_array("mask", mask, (None, None), dtype_kind="b")
    if int(mask.sum()) != dims["P"]:
        raise PhotostereoError(f"mask: holds {int(mask.sum())} pixels, the observations {dims['P']}")
    check_array("lambertian.normals", lambertian.normals, (dims["P"], 3))
    return y, lights, usable & np.isfinite(y), mask, tuple(models)


def _noise_or_estimate(noise: NoiseModel | None, y, used_all, lights, lambertian: PixelFit, mask) -> NoiseModel:
    """``noise``, or the noise model estimated from ``lambertian``'s residuals when it is None."""
    if noise is not None:
        return noise
    from photostereo.noise import estimate_noise

    return estimate_noise(y, used_all, lights, lambertian.normals, np.nan_to_num(lambertian.albedo), mask)


def _decision_subset(y, lights, used_all, mask, lambertian: PixelFit, eligible_p, noise: NoiseModel,
                     decision_pixels: int, noise_floor: float, max_iter):
    """The decision grid, every stride-th row and column of the eligible pixels.

    Returns
    -------
    sub : _Subset
    subset : (D,) int64
        The grid's pixels among the P, row-major as the grid.
    grid_mask : (ceil(H/stride), ceil(W/stride)) bool
    stride : int
    """
    eligible = np.zeros(mask.shape, dtype=bool)
    eligible[mask] = eligible_p
    stride = decision_grid(eligible, decision_pixels)
    pixel_index = np.full(mask.shape, -1, dtype=np.int64)
    pixel_index[mask] = np.arange(y.shape[1])
    grid_mask = eligible[::stride, ::stride]
    subset = pixel_index[::stride, ::stride][grid_mask]
    grid_obs, grid_used = y[:, subset], used_all[:, subset]
    weights = np.where(grid_used, 1.0 / np.maximum(noise.variance(np.nan_to_num(grid_obs)), noise_floor ** 2), 0.0)
    sub = _Subset(grid_obs, grid_used, lights, lambertian.normals[subset], np.nan_to_num(lambertian.albedo[subset]),
                  weights, {} if max_iter is None else {"max_iter": max_iter})
    return sub, subset, grid_mask, stride


def _most_steps(models) -> int:
    """Most decision steps: Lambertian, the reference's scene, probe, pixel and region fits, the
    comparison and the winner's four, the held-out check."""
    return 5 + (5 if len(models) > 1 else 0) + 1


class _StepCounter:
    """Calls ``callback(done, total)`` after each decision step; ``finish`` reports ``total``."""

    def __init__(self, callback, total: int):
        self.callback, self.total, self.done = callback, total, 0

    def step(self) -> None:
        self.done = min(self.done + 1, self.total)
        if self.callback is not None:
            self.callback(self.done, self.total)

    def finish(self) -> None:
        if self.callback is not None and self.done < self.total:
            self.done = self.total
            self.callback(self.total, self.total)


@dataclass
class _Decision:
    """The candidates scored on the decision grid so far, and the steps that add more."""

    sub: _Subset
    grid_mask: np.ndarray
    stride: int
    granularities: tuple
    margin: float
    min_step: float
    max_levels: int
    min_cells: int
    steps: _StepCounter
    candidates: list = field(default_factory=list)
    fits: list = field(default_factory=list)
    residuals: list = field(default_factory=list)  # (D,) chi-square of each candidate's pixels
    skipped: list = field(default_factory=list)  # candidates the cheap test left out
    region_grid: np.ndarray | None = None
    compare_step: int = 1

    def run(self, models, compare_pixels: int):
        """Lambertian, the reference's ladder, the other models where the reference won, and the
        held-out check of a rough winner: (index of the chosen candidate, the reflectance
        comparison or None, :meth:`held_out_check` or None)."""
        reference = models[0]
        self.add(reference, "none")
        self.ladder(reference, self.add(reference, "scene"))
        chosen = self.decide()
        comparison = None
        if self.candidates[chosen]["granularity"] != "none" and len(models) > 1:
            comparison = self.compare(models, self.candidates[chosen]["granularity"], compare_pixels)
            winner = comparison[choose(comparison, self.margin)]["model"]
            if winner != reference:  # it beats the reference decisively: its own ladder on the grid
                self.ladder(winner, self.add(winner, "scene"))
                chosen = self.decide()
        held_out = None
        if self.candidates[chosen]["granularity"] != "none" and self.sub.lights.shape[0] >= MIN_HOLDOUT_LIGHTS:
            held_out = self.held_out_check(chosen)
            if not held_out["richer_predicts_better"]:
                chosen = 0
        self.steps.finish()
        return chosen, comparison, held_out

    def add(self, model, granularity, **kw):
        """Fit, score and keep one candidate: (its fit, its (D,) chi-square)."""
        fit, candidate, chi2 = _fit_candidate(self.sub, model, granularity, **kw)
        if self.candidates:  # candidate 0 is Lambertian
            candidate.update(gain_spread(self.residuals[0], chi2),
                             explained=_explained(self.candidates[0], candidate))
        self.candidates.append(candidate)
        self.fits.append(fit)
        self.residuals.append(chi2)
        self.steps.step()
        return fit, chi2

    def ladder(self, model, scene) -> None:
        """The per-pixel and per-region candidates of a model whose scene fit is known."""
        scene_fit, scene_chi2 = scene
        scene_rough = _scene_roughness(scene_fit)
        if self.granularities == ("scene",):
            return
        sub = self.sub
        # the cheap test: a per-pixel roughness on a probe of the grid that is no
        # evidence there (see _admissible) will not be on the whole grid either
        probe = np.arange(0, sub.albedo.size, max(1, sub.albedo.size // PROBE_PIXELS))
        probe_chi2 = _fit_candidate(sub.take(probe), model, "pixel", roughness_init=scene_rough,
                                    scene_chi2=scene_chi2[probe])[2]
        self.steps.step()
        tried = _probe_candidate(self.residuals[0][probe], probe_chi2, sub.counts[probe])
        if not _admissible(tried):
            explained = "none" if tried["explained"] is None else f"{tried['explained']:.0%}"
            share = "no gain" if tried["gain_share_top10"] is None else f"{tried['gain_share_top10']:.0%}"
            self.skipped.append(f"{model} pixel and region: a per-pixel roughness on {probe.size} pixels of the "
                                f"grid explains {explained} of Lambertian's misfit beyond the noise; 10% of them "
                                f"carry {share} of its gain")
            return
        pixel_fit, candidate, chi2 = _fit_candidate(sub, model, "pixel", roughness_init=scene_rough,
                                                    scene_chi2=scene_chi2)
        self.steps.step()
        if "pixel" in self.granularities:
            candidate.update(gain_spread(self.residuals[0], chi2), explained=_explained(self.candidates[0], candidate))
            self.candidates.append(candidate)
            self.fits.append(pixel_fit)
            self.residuals.append(chi2)
        if "region" not in self.granularities:
            return
        if self.region_grid is None:
            self.region_grid = self._segment(model, pixel_fit, candidate["noise_scale"])
        labels = self.region_grid[self.grid_mask]
        if np.unique(labels).size > 1:
            self.add(model, "region", regions=labels, roughness_init=scene_rough)

    def _segment(self, model, pixel_fit: PixelFit, noise_scale: float) -> np.ndarray:
        """Regions of the grid from a per-pixel fit's roughness map (:func:`segment_roughness`)."""
        rough_map = np.full(self.grid_mask.shape, np.nan)
        std_map = np.full(self.grid_mask.shape, np.inf)
        rough_map[self.grid_mask] = np.where(pixel_fit.valid, pixel_fit.roughness, np.nan)
        std_map[self.grid_mask] = _pixel_roughness_std(self.sub, model, pixel_fit, noise_scale)
        return segment_roughness(rough_map, std_map, self.grid_mask, min_pixels=self.min_cells,
                                 min_step=self.min_step, max_levels=self.max_levels)

    def decide(self) -> int:
        """:func:`choose` among the candidates whose gain is not a few pixels' (:data:`MAX_GAIN_SHARE`);
        a shared roughness indistinguishable from 0 is Lambertian (candidate 0)."""
        admissible = [i for i, c in enumerate(self.candidates) if _admissible(c)]
        pick = admissible[choose([self.candidates[i] for i in admissible], self.margin)]
        return 0 if self.candidates[pick].get("roughness_zero") else pick

    def compare(self, models, level: str, compare_pixels: int) -> list[dict]:
        """The rough models at the granularity the reference won with, on at most ``compare_pixels``:
        a model that does not fit that structure would lose by its misfit, and fit it slowly."""
        self.compare_step = int(np.ceil(self.sub.albedo.size / compare_pixels))
        cols = np.arange(0, self.sub.albedo.size, self.compare_step)
        regions = self.region_grid[self.grid_mask][cols] if level == "region" else None
        comparison = [_fit_candidate(self.sub.take(cols), model, level, regions=regions)[1] for model in models]
        best = min(c["bic"] for c in comparison)
        for c in comparison:
            c["delta_bic"] = c["bic"] - best
        self.steps.step()
        return comparison

    def held_out_check(self, chosen: int) -> dict:
        """Whether candidate ``chosen`` predicts held-out lights better than Lambertian on the grid."""
        from photostereo.estimate.oren_nayar import fit_oren_nayar

        pick, sub = self.candidates[chosen], self.sub
        regions = self.region_grid[self.grid_mask] if pick["granularity"] == "region" else None
        roughness_init = None if pick["granularity"] == "scene" else _scene_roughness(self.fits[chosen])

        def lambertian(train):
            return _lambertian_prediction(sub.obs, sub.lights, train)

        def rough(train):
            start = fit_lambertian_robust(sub.obs, sub.lights, train)  # no normal from the held-out lights
            fit = fit_oren_nayar(sub.obs, sub.lights, train, np.where(start.valid[:, None], np.nan_to_num(
                                     start.normals), [0.0, 0.0, 1.0]), np.nan_to_num(start.albedo),
                                 model=pick["model"],
                                 roughness_mode=pick["granularity"], regions=regions, roughness_init=roughness_init,
                                 sample_pixels=None, **sub.solver_options)
            return _prediction(pick["model"], fit, sub.lights)

        simple = held_out_error(sub.obs, sub.lights, sub.used, sub.used, lambertian)
        rich = held_out_error(sub.obs, sub.lights, sub.used, sub.used, rough)
        self.steps.step()
        return {"candidate": f"{pick['model']} {pick['granularity']}",
                **compare_held_out(simple, rich)}


def _fit_choice(decision: _Decision, chosen: int, y, lights, used_all, mask, lambertian: PixelFit, subset,
                noise: NoiseModel, final_fit: bool, progress):
    """The chosen candidate fitted to all P pixels: (model, roughness mode, fit or None, (H, W) regions or None).

    Reuses the decision fit when the grid is every pixel; one roughness for the
    scene is fitted from the solver's own start, exactly as ``--model`` fits it,
    the other modes start from the decision's scene value. Regions decided on a
    coarser grid get their boundaries at the image's resolution
    (:func:`refine_region_boundaries`).
    """
    from photostereo.estimate.oren_nayar import fit_oren_nayar

    pick = decision.candidates[chosen]
    granularity = pick["granularity"]
    if granularity == "none":  # the robust Lambertian estimate: the candidate that was scored
        return "lambertian-robust", None, lambertian, None
    model = pick["model"]
    regions_full = None
    if granularity == "region":
        regions_full = upsample_labels(decision.region_grid, decision.stride, mask)
        if decision.stride > 1:
            roughness = decision.fits[chosen].info["roughness"]
            regions_full = refine_region_boundaries(
                regions_full, mask, lambda pixels: _chi2_by_roughness(y, lights, used_all, lambertian, noise, model,
                                                                      roughness, pixels, decision.sub.solver_options),
                width=decision.stride)
    if not final_fit:
        return model, granularity, None, regions_full
    if subset.size == y.shape[1]:
        return model, granularity, _scatter_fit(decision.fits[chosen], subset, y.shape[1]), regions_full
    scene_rough = None if granularity == "scene" else next(
        _scene_roughness(f) for c, f in zip(decision.candidates, decision.fits)
        if c["model"] == model and c["granularity"] == "scene")
    labels = None if regions_full is None else np.maximum(regions_full[mask], 0)
    init = np.where(lambertian.valid[:, None], np.nan_to_num(lambertian.normals), [0.0, 0.0, 1.0])
    final = fit_oren_nayar(y, lights, used_all, init, np.nan_to_num(lambertian.albedo), model=model,
                           roughness_mode=granularity, regions=labels, roughness_init=scene_rough,
                           progress=progress, **decision.sub.solver_options)
    final.valid &= lambertian.valid
    return model, granularity, final, regions_full


def _chi2_by_roughness(y, lights, used_all, lambertian: PixelFit, noise: NoiseModel, model: str, roughness: dict,
                       pixels, solver_options: dict) -> np.ndarray:
    """(R, M) chi-square of M pixels, each fitted with every region's roughness held fixed."""
    from photostereo.estimate.oren_nayar import fit_oren_nayar

    obs, used = y[:, pixels], used_all[:, pixels]
    weights = np.where(used, 1.0 / np.maximum(noise.variance(np.nan_to_num(obs)), 1e-12), 0.0)
    start = np.where(lambertian.valid[pixels, None], np.nan_to_num(lambertian.normals[pixels]), [0.0, 0.0, 1.0])
    albedo = np.nan_to_num(lambertian.albedo[pixels])
    chi2 = np.full((len(roughness), pixels.size), np.inf)
    for label, value in roughness.items():
        fit = fit_oren_nayar(obs, lights, used, start, albedo, model=model, roughness_mode="scene",
                             roughness_init=float(value), roughness_fixed=True, sample_pixels=None, **solver_options)
        ok = fit.valid & np.all(np.isfinite(fit.normals), axis=1)
        chi2[int(label), ok] = pixel_rss(model, obs[:, ok], used[:, ok], lights, fit.normals[ok], fit.albedo[ok],
                                         fit.roughness[ok], weights[:, ok])
    return chi2


def _selection_info(decision: _Decision, chosen: int, comparison, held_out, noise: NoiseModel, num_pixels: int,
                    regions_full, mask, min_region_pixels: int, model: str, mode) -> dict:
    """:attr:`Selection.info` (without ``timings``) of a decision."""
    candidates, margin, sub = decision.candidates, decision.margin, decision.sub
    best = min(c["bic"] for c in candidates)
    for c in candidates:
        c["delta_bic"] = c["bic"] - best
    pick = candidates[chosen]
    # the chosen candidate's noise level: its fitted scale on the median observation's noise model
    typical = float(np.median(noise.std(sub.obs[sub.used]))) if sub.used.any() else 0.0
    info = {
        "requested": "auto",
        "decision": {"model": model, "granularity": pick["granularity"], "roughness_mode": mode,
                     "roughness": pick["roughness"]},
        "criterion": "BIC with the shared noise model (one scale fitted by each candidate); the candidate "
                     f"with the fewest parameters within {margin:g} of the lowest BIC; a shared roughness "
                     f"within {ZERO_ROUGHNESS_SE:g} standard errors of 0 is Lambertian; a rough winner must "
                     f"predict held-out lights {HOLDOUT_MARGIN:.0%} better than Lambertian",
        "margin": margin,
        "candidates": candidates,
        "reflectance_models": comparison,
        "compare_pixels": None if comparison is None else int(np.ceil(sub.albedo.size / decision.compare_step)),
        "decision_pixels": int(sub.albedo.size),
        "pixels": int(num_pixels),
        "stride": int(decision.stride),
        "observations": int(sub.counts.sum()),
        "noise": noise.as_dict(),
        "noise_level": typical * float(np.sqrt(pick["noise_scale"])),
        "held_out": held_out,
        "regions": None if regions_full is None else {
            "count": int(regions_full.max() + 1),
            "pixels": np.bincount(regions_full[mask], minlength=int(regions_full.max() + 1)).tolist(),
            "min_pixels": int(min_region_pixels)},
    }
    if decision.skipped:
        info["skipped"] = decision.skipped
    admitted = [c for c in candidates if _admissible(c)]
    criterion_pick = admitted[choose(admitted, margin)]
    if criterion_pick is not pick and criterion_pick.get("roughness_zero"):
        info["zero_roughness"] = (f"{criterion_pick['model']} won the criterion with a "
                                  "roughness its standard error does not tell from 0")
    excluded = [f"{c['model']} {c['granularity']}" for c in candidates if not _admissible(c)]
    if excluded:
        info["not_evidence"] = (f"{', '.join(excluded)}: more than {MAX_GAIN_SHARE:.0%} of the gain over "
                                f"Lambertian from 10% of the pixels, or less than {MIN_EXPLAINED:.0%} of its "
                                f"misfit beyond the noise explained ({MIN_EXPLAINED_PIXEL:.0%} per pixel); "
                                "not counted")
    info["summary"] = summary_line(info)
    if regions_full is not None:
        info["region_map"] = regions_full
    return info


# ------------------------------------------------------- held-out lights


def held_out_error(intensities, lights, used, scored, predict, folds: int = HOLDOUT_FOLDS) -> np.ndarray:
    """Absolute error of each scored observation predicted without its light.

    The lights are split into ``folds`` interleaved folds; each fold in turn is
    held out, ``predict`` fits the other lights' used observations and predicts
    every light, and the held-out lights' predictions are compared with what was
    observed.

    Parameters
    ----------
    intensities : (K, P) float
    lights : (K, 3) float
    used : (K, P) bool
        Observations a fit may use.
    scored : (K, P) bool
        Observations whose prediction is scored.
    predict : callable
        ``predict(train)`` with ``train`` (K, P) bool returns (K, P) float
        predictions, NaN for pixels it could not fit.
    folds : int

    Returns
    -------
    error : (K, P) float64
        ``|prediction - observation|`` where scored and predicted, NaN elsewhere.

    References
    ----------
    .. [1] Stone, M. (1974). Cross-validatory choice and assessment of statistical
           predictions. Journal of the Royal Statistical Society, Series B, 36(2), 111-147.
    .. [2] The held-out lights of the README, section "Using it" (``--model auto``).

    Examples
    --------
    A Lambertian sphere predicts its held-out lights exactly; the mean of the other
    lights' observations does not.

    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian_robust
    >>> from photostereo.estimate.select import held_out_error
    >>> lights = synthetic.cone_lights(12, 40.0, seed=1)
    >>> sphere = synthetic.sphere((8, 8))
    >>> values = 0.5 * np.maximum(lights @ sphere.normals[sphere.mask].T, 0.0)  # (12, 44)
    >>> lit = values > 0
    >>> def lambertian(train):
    ...     fit = fit_lambertian_robust(values, lights, train)
    ...     return fit.albedo[None, :] * np.maximum(lights @ fit.normals.T, 0.0)
    >>> def mean_of_the_others(train):
    ...     return np.broadcast_to(np.nanmean(np.where(train, values, np.nan), axis=0), values.shape)
    >>> exact = held_out_error(values, lights, lit, lit, lambertian, folds=4)
    >>> exact.shape, round(float(np.nanmedian(exact)), 6)
    ((12, 44), 0.0)
    >>> round(float(np.nanmedian(held_out_error(values, lights, lit, lit, mean_of_the_others, folds=4))), 3)
    0.065
    """
    dims: dict = {}
    y = np.nan_to_num(np.asarray(check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims),
                                 np.float64))
    used = check_array("used", used, ("K", "P"), dtype_kind="b", dims=dims)
    scored = check_array("scored", scored, ("K", "P"), dtype_kind="b", dims=dims)
    error = np.full(y.shape, np.nan)
    for fold in range(min(folds, dims["K"])):
        rows = np.arange(fold, dims["K"], folds)
        train = used.copy()
        train[rows] = False
        prediction = predict(train)[rows]
        error[rows] = np.where(scored[rows], np.abs(prediction - y[rows]), np.nan)
    return error


def compare_held_out(simple, rich, margin: float = HOLDOUT_MARGIN) -> dict:
    """Median held-out errors of two candidates on the observations both predicted.

    Parameters
    ----------
    simple, rich : (K, P) float
        :func:`held_out_error` of the simpler and the richer candidate.
    margin : float
        Relative lead the richer one needs.

    Returns
    -------
    verdict : dict
        ``observations`` (predicted by both), ``median_simple``, ``median_rich``
        (None when fewer than :data:`MIN_HOLDOUT_OBSERVATIONS`) and
        ``richer_predicts_better`` (its median below ``(1 - margin)`` times the
        simpler one's).

    References
    ----------
    .. [1] Stone, M. (1974). Cross-validatory choice and assessment of statistical
           predictions. Journal of the Royal Statistical Society, Series B, 36(2), 111-147.
    .. [2] The held-out lights of the README, section "Using it" (``--model auto``).

    Examples
    --------
    The two predictors of :func:`held_out_error`'s example, the mean of the other
    lights as the simpler candidate and the Lambertian fit as the richer:

    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate.lambertian import fit_lambertian_robust
    >>> from photostereo.estimate.select import held_out_error
    >>> lights = synthetic.cone_lights(12, 40.0, seed=1)
    >>> sphere = synthetic.sphere((8, 8))
    >>> values = 0.5 * np.maximum(lights @ sphere.normals[sphere.mask].T, 0.0)  # (12, 44)
    >>> lit = values > 0
    >>> def lambertian(train):
    ...     fit = fit_lambertian_robust(values, lights, train)
    ...     return fit.albedo[None, :] * np.maximum(lights @ fit.normals.T, 0.0)
    >>> def mean_of_the_others(train):
    ...     return np.broadcast_to(np.nanmean(np.where(train, values, np.nan), axis=0), values.shape)
    >>> from photostereo.estimate.select import compare_held_out
    >>> verdict = compare_held_out(held_out_error(values, lights, lit, lit, mean_of_the_others, folds=4),
    ...                            held_out_error(values, lights, lit, lit, lambertian, folds=4))
    >>> verdict["observations"], round(verdict["median_simple"], 3), verdict["richer_predicts_better"]
    (483, 0.065, True)
    """
    both = np.isfinite(simple) & np.isfinite(rich)
    count = int(both.sum())
    if count < MIN_HOLDOUT_OBSERVATIONS:
        return {"observations": count, "median_simple": None, "median_rich": None, "richer_predicts_better": False}
    median_simple, median_rich = float(np.median(simple[both])), float(np.median(rich[both]))
    return {"observations": count, "median_simple": median_simple, "median_rich": median_rich,
            "richer_predicts_better": bool(median_rich < (1.0 - margin) * median_simple)}


def _core_observations(intensities, used) -> np.ndarray:
    """(K, P) bool: the used observations that both a diffuse fit and its trimmed variant claim to
    explain (the middle of each pixel's ranking, :func:`~photostereo.estimate.observations.rank_trim`)."""
    from photostereo.estimate.observations import DEFAULT_TRIM, rank_trim

    return rank_trim(intensities, used, DEFAULT_TRIM)


def _prediction(model: str, fit: PixelFit, lights) -> np.ndarray:
    """(K, P) intensities a fit predicts for every light, NaN for the pixels it could not fit."""
    ok = fit.valid & np.all(np.isfinite(fit.normals), axis=1) & np.isfinite(fit.albedo)
    prediction = np.full((lights.shape[0], ok.size), np.nan)
    rough = 0.0 if fit.roughness is None else fit.roughness[ok]
    prediction[:, ok] = radiance(model, fit.normals[ok], lights, fit.albedo[ok], rough)
    return prediction


def _lambertian_prediction(intensities, lights, train) -> np.ndarray:
    """:func:`_prediction` of the robust Lambertian fit to the ``train`` observations."""
    return _prediction("lambertian", fit_lambertian_robust(intensities, lights, train), lights)


def trimming_pays(intensities, lights, usable, *, trim=None, pixels: int = DEFAULT_DECISION_PIXELS,
                  margin: float = HOLDOUT_MARGIN) -> dict:
    """Whether rank trimming makes robust Lambertian predict held-out lights better.

    Both fits (all usable observations, and the rank-trimmed ones) are scored on
    the middle of each pixel's ranking (:func:`_core_observations`), which
    neither fit's specular highlights or cast shadows reach: on a shiny object
    the trimmed fit predicts it better, on a matte one the fit with every
    observation does. On the ten DiLiGenT crops the median held-out error of the
    trimmed fit is 11-57% lower (pot1 11%, bear 55%) and the trimmed normals are
    better on every crop; on UW gray, where trimming costs 2.3 degrees, it is 77%
    higher.

    Parameters
    ----------
    intensities : (K, P) float
    lights : (K, 3) float
    usable : (K, P) bool
    trim : (float, float), optional
        :data:`~photostereo.estimate.observations.DEFAULT_TRIM` by default.
    pixels : int
        Most pixels scored (evenly spaced in the mask's order).
    margin : float
        Relative lead the trimmed fit needs (:func:`compare_held_out`).

    Returns
    -------
    verdict : dict
        :func:`compare_held_out`'s figures (``richer`` is the trimmed fit),
        ``trim`` and ``pixels``.

    References
    ----------
    .. [1] Stone, M. (1974). Cross-validatory choice and assessment of statistical
           predictions. Journal of the Royal Statistical Society, Series B, 36(2), 111-147.
    .. [2] The held-out lights of the README, section "Using it" (``--model auto``).
    .. [3] The observation trimming of the README, section "Using it" (``--trim``), and
           BENCHMARKS.md (``bench_trimming``).

    Examples
    --------
    A matte sphere and the same sphere with Blinn-Phong highlights, 24 lights: trimming
    pays only on the shiny one.

    >>> from photostereo import synthetic
    >>> from photostereo.estimate.observations import stack_unshadowed
    >>> from photostereo.estimate.select import trimming_pays
    >>> lights = synthetic.cone_lights(24, 45.0, seed=2)
    >>> for specular in (0.0, 0.6):
    ...     stack = synthetic.render(synthetic.sphere((24, 24)), lights, specular=specular, shininess=30.0,
    ...                              noise=0.002).to_stack()
    ...     grey = stack.images[:, stack.mask, 0]
    ...     verdict = trimming_pays(grey, lights, stack_unshadowed(stack, grey))
    ...     print(specular, verdict["richer_predicts_better"], round(verdict["median_simple"], 4),
    ...           round(verdict["median_rich"], 4))
    0.0 False 0.0016 0.0019
    0.6 True 0.0035 0.0021
    """
    from photostereo.estimate.observations import DEFAULT_TRIM, rank_trim

    trim = DEFAULT_TRIM if trim is None else trim
    dims: dict = {}
    y = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    usable = check_array("usable", usable, ("K", "P"), dtype_kind="b", dims=dims)
    cols = np.arange(0, dims["P"], max(1, int(np.ceil(dims["P"] / pixels))))
    obs, used = y[:, cols], usable[:, cols]
    trimmed = rank_trim(obs, used, trim)
    scored = trimmed if tuple(trim) == DEFAULT_TRIM else _core_observations(obs, used)

    def trimmed_fit(train):
        return _lambertian_prediction(obs, lights, train & trimmed)

    every = held_out_error(obs, lights, used, scored, lambda train: _lambertian_prediction(obs, lights, train))
    verdict = compare_held_out(every, held_out_error(obs, lights, used, scored, trimmed_fit), margin)
    return {**verdict, "trim": [float(v) for v in trim], "pixels": int(cols.size)}


def _probe_candidate(lambertian_chi2, chi2, counts) -> dict:
    """The figures :func:`_admissible` judges, of a candidate's chi-square on some pixels."""
    total = max(int(np.sum(counts)), 1)
    lambertian = {"noise_scale": float(np.sum(lambertian_chi2)) / total}
    tried = {"granularity": "pixel", "noise_scale": float(np.sum(chi2)) / total, **gain_spread(lambertian_chi2, chi2)}
    tried["explained"] = _explained(lambertian, tried)
    return tried


def _explained(lambertian: dict, candidate: dict) -> float | None:
    """Share of Lambertian's noise scale above 1 that a candidate removes (None when it has none)."""
    excess = lambertian["noise_scale"] - 1.0
    return (lambertian["noise_scale"] - candidate["noise_scale"]) / excess if excess > 0 else None


EVIDENCE_PIXELS = 4096
"""Pixels (evenly spaced) on which :func:`scene_roughness_evidence` scores a fitted scene roughness."""


def scene_roughness_evidence(intensities, usable, lights, lambertian: PixelFit, rough: PixelFit, model: str,
                             noise: NoiseModel, *, pixels: int = EVIDENCE_PIXELS, noise_floor: float = 1e-6) -> dict:
    """Whether a rough model's fitted scene roughness is evidence of roughness, by ``auto``'s rules.

    A shared roughness lowers any misfit a little, whatever its cause (gloss,
    interreflection, errors in the lights), and the normals then follow that
    misfit. So, as ``auto`` does for its candidates, the roughness counts only
    when it stands clear of 0 (:data:`ZERO_ROUGHNESS_SE` standard errors), most
    pixels share its gain over Lambertian (:data:`MAX_GAIN_SHARE`) and it
    explains at least :data:`MIN_EXPLAINED` of Lambertian's misfit beyond the
    noise model. Scored by chi-square under ``noise`` on up to ``pixels`` evenly
    spaced pixels that both fits have, with at least
    :data:`MIN_DECISION_OBSERVATIONS` usable observations (``auto``'s eligible
    pixels); with fewer than :data:`MIN_DECISION_PIXELS` of them nothing is
    judged and the roughness is kept.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations.
    usable : (K, P) bool
        The observations both fits used.
    lights : (K, 3) float
    lambertian : PixelFit
        The robust Lambertian fit of ``usable`` (the rough fit's start).
    rough : PixelFit
        The rough model's fit at its scene roughness (``info["roughness"]``, and
        ``info["exposure"]`` for the models not linear in albedo).
    model : str
        One of the rough models of :data:`photostereo.reflectance.MODELS`.
    noise : photostereo.noise.NoiseModel
    pixels : int
    noise_floor : float
        Least noise standard deviation of an observation's weight.

    Returns
    -------
    evidence : dict
        ``admitted`` (bool), ``judged`` (bool), ``fitted_roughness``, ``roughness_unit``,
        ``roughness_zero``, ``explained``, ``gain_share_top10``,
        ``pixels_improved``, ``pixels`` (those scored) and ``summary`` (a line saying
        what was decided and why).

    References
    ----------
    .. [1] The model selection of the README, section "Using it" (``--model auto``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import fit_lambertian_robust, masked_observations
    >>> from photostereo.estimate.oren_nayar import fit_oren_nayar
    >>> from photostereo.estimate.select import scene_roughness_evidence
    >>> from photostereo.noise import NoiseModel
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(12, polar_deg=45.0),
    ...                          model="oren-nayar", roughness=0.5, albedo=0.6, noise=0.005, seed=2)
    >>> stack = scene.to_stack()
    >>> y, usable = masked_observations(stack)
    >>> start = fit_lambertian_robust(y, stack.light_directions, usable)
    >>> rough = fit_oren_nayar(y, stack.light_directions, usable, start.normals, start.albedo)
    >>> evidence = scene_roughness_evidence(y, usable, stack.light_directions, start, rough, "oren-nayar",
    ...                                     NoiseModel(offset=0.005 ** 2, gain=0.0))
    >>> evidence["admitted"], evidence["explained"] > 0.9
    (True, True)
    """
    dims: dict = {}
    y = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    used = check_array("usable", usable, ("K", "P"), dtype_kind="b", dims=dims)
    value = np.asarray(rough.info["roughness_parameter_value"], dtype=np.float64)
    error = np.asarray(rough.info["roughness_parameter_std_error"], dtype=np.float64)
    cols = _evidence_columns(_evidence_pixels(used, lambertian, rough), pixels)
    obs, seen = np.nan_to_num(np.asarray(y[:, cols], np.float64)), used[:, cols]
    weights = np.where(seen, 1.0 / np.maximum(noise.variance(obs), noise_floor ** 2), 0.0)
    chi2_lambertian = pixel_rss("lambertian", obs, seen, lights, lambertian.normals[cols],
                                np.nan_to_num(lambertian.albedo[cols]), 0.0, weights)
    # The models not linear in albedo predict exposure * radiance(albedo / exposure): scored in
    # reflectance units, with the weights scaled back.
    exposure = float(rough.info.get("exposure") or 1.0)
    roughness = rough.roughness[cols] if rough.roughness is not None else float(rough.info["roughness"])
    chi2_rough = pixel_rss(model, obs / exposure, seen, lights, rough.normals[cols], rough.albedo[cols] / exposure,
                           roughness, weights * exposure ** 2)
    total = max(int(seen.sum()), 1)
    candidate = {"granularity": "scene", "noise_scale": float(chi2_rough.sum()) / total,
                 **gain_spread(chi2_lambertian, chi2_rough)}
    candidate["explained"] = _explained({"noise_scale": float(chi2_lambertian.sum()) / total}, candidate)
    zero = bool(np.all(~(value > ZERO_ROUGHNESS_SE * error)))  # an undefined (NaN) error counts as zero
    unsettled = not np.all(np.isfinite(error))
    judged = cols.size >= MIN_DECISION_PIXELS
    admitted = not judged or (not zero and _admissible(candidate))
    fitted, unit = float(rough.info["roughness"]), ROUGHNESS_UNITS[model]
    share, explained = candidate["gain_share_top10"], candidate["explained"]
    why = (f"too few pixels with {MIN_DECISION_OBSERVATIONS} usable observations to judge it" if not judged else
           "its standard error is undefined (the roughness fit did not settle)" if unsettled else
           f"within {ZERO_ROUGHNESS_SE:g} standard errors of 0" if zero else
           f"{'no' if share is None else f'{share:.0%} of its'} gain over Lambertian from 10% of the pixels, "
           + ("Lambertian fits within the noise (no misfit beyond it to explain)" if explained is None
              else f"{explained:.0%} of Lambertian's misfit beyond the noise explained"))
    verdict = "kept" if admitted else "not evidence of roughness: fitted at 0"
    return {"admitted": admitted, "judged": judged, "fitted_roughness": fitted, "roughness_unit": unit,
            "roughness_zero": zero, "explained": explained, "gain_share_top10": share,
            "pixels_improved": candidate["pixels_improved"], "pixels": int(cols.size), "reason": why,
            "summary": f"{model} roughness {fitted:.3f} ({unit}): {why}; {verdict}"}


REFERENCE_ROUGH_MODEL = "oren-nayar"
"""The rough model whose evidence of roughness also counts for the others of the family."""


def reference_roughness_evidence(intensities, usable, lights, lambertian: PixelFit, noise: NoiseModel, *,
                                 pixels: int = EVIDENCE_PIXELS) -> dict:
    """:func:`scene_roughness_evidence` of the qualitative Oren-Nayar model (:data:`REFERENCE_ROUGH_MODEL`),
    fitted with one scene roughness on the pixels that the evidence scores, from ``lambertian``.

    Whether a scene is rough is a question about the scene, not about the model asked
    for. A model whose shape differs from the shading's (the full model, Fujii or EON on
    light that qualitative Oren-Nayar describes) finds a roughness that explains little of
    the misfit and yet helps its normals (the stability sweep's sphere within 20° of the
    view: 1.60-1.74° kept, 2.37° declined), so :func:`fit_observations` keeps the roughness
    of such a model when this reference is evidence of it.

    Parameters
    ----------
    intensities : (K, P) float
    usable : (K, P) bool
    lights : (K, 3) float
    lambertian : PixelFit
        The robust Lambertian fit of ``usable``: the start, and the fit the roughness must beat.
    noise : photostereo.noise.NoiseModel
    pixels : int

    Returns
    -------
    evidence : dict
        As :func:`scene_roughness_evidence`'s, of the reference model.

    References
    ----------
    .. [1] The roughness evidence of the README, section "Using it" (``--model``).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import fit_lambertian_robust, masked_observations
    >>> from photostereo.estimate.select import reference_roughness_evidence
    >>> from photostereo.noise import NoiseModel
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(12, polar_deg=45.0),
    ...                          model="oren-nayar", roughness=0.5, albedo=0.6, noise=0.005, seed=2)
    >>> stack = scene.to_stack()
    >>> y, usable = masked_observations(stack)
    >>> start = fit_lambertian_robust(y, stack.light_directions, usable)
    >>> evidence = reference_roughness_evidence(y, usable, stack.light_directions, start,
    ...                                         NoiseModel(offset=0.005 ** 2, gain=0.0))
    >>> evidence["admitted"], round(evidence["fitted_roughness"], 1)
    (True, 0.5)
    """
    from photostereo.estimate.oren_nayar import fit_oren_nayar

    dims: dict = {}
    y = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    used = check_array("usable", usable, ("K", "P"), dtype_kind="b", dims=dims)
    cols = _evidence_columns(_evidence_pixels(used, lambertian), pixels)
    start = _pixel_subset(lambertian, cols)
    obs, seen = y[:, cols], used[:, cols]
    rough = fit_oren_nayar(obs, lights, seen, start.normals, start.albedo, model=REFERENCE_ROUGH_MODEL,
                           sample_pixels=None)
    return scene_roughness_evidence(obs, seen, lights, start, rough, REFERENCE_ROUGH_MODEL, noise, pixels=pixels)


def _evidence_pixels(used: np.ndarray, *fits: PixelFit) -> np.ndarray:
    """(P,) bool: ``auto``'s eligible pixels, valid in every one of ``fits`` with
    :data:`MIN_DECISION_OBSERVATIONS` usable observations (counted once): with the normal and
    albedo, fewer leave nothing to judge by."""
    eligible = observation_counts(used) >= MIN_DECISION_OBSERVATIONS
    for fit in fits:
        eligible &= fit.valid & np.all(np.isfinite(fit.normals), axis=1)
    return eligible


def _evidence_columns(eligible: np.ndarray, pixels: int) -> np.ndarray:
    """(N,) int64: at most ``pixels`` of the ``eligible`` ((P,) bool) pixels, evenly spaced."""
    have = np.flatnonzero(eligible)
    return have[::max(1, int(np.ceil(have.size / pixels)))] if have.size else have


def _pixel_subset(fit: PixelFit, cols: np.ndarray) -> PixelFit:
    """The normals, albedo, validity and residual of ``fit`` at the pixels ``cols`` (a Lambertian start)."""
    return PixelFit(normals=fit.normals[cols], albedo=fit.albedo[cols], valid=fit.valid[cols],
                    residual=fit.residual[cols])


def _admissible(candidate: dict) -> bool:
    """Lambertian, or a rough candidate whose gain over it most pixels share (:data:`MAX_GAIN_SHARE`)
    and that explains enough of its misfit (:data:`MIN_EXPLAINED`, :data:`MIN_EXPLAINED_PIXEL`)."""
    if candidate["granularity"] == "none":
        return True
    share, explained = candidate.get("gain_share_top10"), candidate.get("explained")
    least = MIN_EXPLAINED_PIXEL if candidate["granularity"] == "pixel" else MIN_EXPLAINED
    return share is not None and share <= MAX_GAIN_SHARE and (explained is None or explained >= least)


def _undecided(lambertian: PixelFit, num_pixels: int, eligible: int, margin: float, noise: NoiseModel,
               seconds: float) -> Selection:
    """The Lambertian estimate kept because too few pixels can take part in a decision."""
    info = {
        "requested": "auto",
        "decision": {"model": "lambertian-robust", "granularity": "none", "roughness_mode": None,
                     "roughness": None},
        "reason": f"only {eligible} pixels have {MIN_DECISION_OBSERVATIONS} usable observations, too few "
                  "to tell the models apart",
        "margin": margin, "candidates": [], "reflectance_models": None, "decision_pixels": 0,
        "noise": noise.as_dict(),
        "pixels": int(num_pixels), "regions": None, "timings": {"decision": seconds, "final_fit": 0.0},
    }
    info["summary"] = summary_line(info)
    lambertian.info = {**lambertian.info, "selection": info}
    return Selection(model="lambertian-robust", roughness_mode=None, fit=lambertian, regions=None, info=info)


def summary_line(info: dict) -> str:
    """One line for people: what was chosen and by how much it won.

    Parameters
    ----------
    info : dict
        A :class:`Selection`'s ``info``.
    """
    if info.get("reason"):
        return f"model selection: lambertian kept ({info['reason']})"
    decision = info["decision"]
    granularity = decision["granularity"]
    candidates = info["candidates"]
    name = "lambertian" if granularity == "none" else decision["model"]
    pick = next(c for c in candidates if c["model"] == name and c["granularity"] == granularity)
    what = "lambertian" if granularity == "none" else f"{name}, {GRANULARITY_WORDS[granularity]}"
    rough = pick["roughness"]
    if isinstance(rough, float):
        what += f" ({rough:.3f})"
    elif isinstance(rough, dict) and granularity == "region":
        what += f" ({', '.join(f'{v:.3f}' for v in rough.values())})"
    others = []
    for other in GRANULARITY_WORDS:
        rows = [c for c in candidates if c["granularity"] == other and c is not pick]
        if rows:
            best = min(rows, key=lambda c: c["bic"])
            label = "lambertian" if other == "none" else f"{best['model']} {other}"
            others.append(f"{label} {best['bic'] - pick['bic']:+.4g}")
    return (f"model selection: {what}; BIC of the others relative to it: {', '.join(others)} "
            f"({info['decision_pixels']} of {info['pixels']} pixels)")


NON_DIFFUSE_WORDS = {"lambertian+specular": "with specular lobes",
                     "lambertian-robust": "on rank-trimmed observations"}
"""How :func:`fit_auto`'s summary line names the fit of light that is not all diffuse."""


def _fit_non_diffuse(intensities, decided, colour, lights, noise, trimming, tile_pixels, progress, timings,
                     brightest_intensity=1.0):
    """The fit where trimming pays: Lambertian + specular lobes, or trimmed robust Lambertian.

    The lobes (:mod:`photostereo.estimate.specular`) where the stack has the lights
    for them and a noise model: on the ten DiLiGenT crops they give 9.59 deg against
    trimmed robust Lambertian's 11.20 (fractions 0.1 and 0.5 on every crop,
    benchmarks/results/trimming.md), better on 8 of 10 (ball 2.39 against 2.24, cat 6.15
    against 5.97); the 16-bit ball 1.82 deg.

    Returns the fit, its (P, C) albedo and the model fitted; ``timings`` gains its stages;
    ``brightest_intensity`` is :func:`fit_auto`'s.
    """
    from photostereo.estimate import fit_observations
    from photostereo.estimate.observations import rank_trim
    from photostereo.estimate.specular import MIN_OBSERVATIONS

    if noise is not None and lights.shape[0] >= MIN_OBSERVATIONS:
        model = "lambertian+specular"
        fit, albedo, stages = fit_observations(intensities, decided, colour, lights, model, tile_pixels=tile_pixels,
                                               progress=progress, noise=noise, brightest_intensity=brightest_intensity)
        timings.update({f"{model} {k}": v for k, v in stages.items()})
        return fit, albedo, model
    trimmed = rank_trim(intensities, decided, trimming["trim"])
    fit, albedo, stages = fit_observations(intensities, trimmed, colour, lights, "lambertian-robust",
                                           tile_pixels=tile_pixels)
    timings["lambertian_trimmed"] = stages["lambertian"]
    return fit, albedo, "lambertian-robust"


def fit_auto(intensities, usable, colour, lights, mask, *, max_iter: int | None = None,
             tile_pixels: int | None = None, progress=None, noise: NoiseModel | None = None, saturated=None,
             consider_trim: bool = True, decision_progress=None, lambertian: PixelFit | None = None,
             brightest_intensity: float = 1.0, **options):
    """``estimate_normals(stack, "auto")`` on P pixels: robust Lambertian, selection, the chosen fit.

    First the reflectance model (:func:`select_model`) on the usable observations;
    when no roughness is needed, whether the light is all diffuse: where each
    pixel's rank-trimmed middle (:func:`~photostereo.estimate.observations.rank_trim`)
    makes robust Lambertian predict held-out lights better (:func:`trimming_pays`),
    it is not, and Lambertian + specular lobes are fitted (``"lambertian+specular"``;
    trimmed robust Lambertian with fewer lights than the lobes need, or without a
    noise model). A rough model is not tried there: on the ten DiLiGenT crops its
    candidates on the trimmed observations were all declined.

    Parameters
    ----------
    intensities : (K, P) float32
    usable : (K, P) bool
        The loader's flags: the robust Lambertian fit (the result when no
        roughness is needed) is ``--model lambertian-robust``'s (with ``--trim``
        when trimming is chosen).
    colour : (K, P, C) float32
        Per-channel observations, for the albedo.
    lights : (K, 3) float64
    mask : (H, W) bool
        Where the P pixels are.
    max_iter, tile_pixels, progress :
        As :func:`photostereo.estimate.estimate_normals`.
    noise : NoiseModel, optional
        The stack's noise model, for :func:`select_model`; with ``saturated`` it
        also decides which observations the decision and the rough fits use.
    saturated : (K, P) bool, optional
    consider_trim : bool
        Whether trimming is a candidate (False when the caller trimmed already).
    decision_progress : callable, optional
        As :func:`select_model`.
    lambertian : PixelFit, optional
        ``fit_lambertian_robust(intensities, lights, usable)`` when the caller has
        it already: not fitted again.
    brightest_intensity : float
        The largest light intensity divided out of the images, for the lobe fit's
        fallback rule (:func:`photostereo.estimate.fit_observations`).
    **options
        Passed to :func:`select_model`.

    Returns
    -------
    fit : PixelFit
        ``info["selection"]`` holds the decision and the evidence
        (``trimming``: :func:`trimming_pays`, None when not considered).
    albedo : (P, C) float64
    timings : dict
    model : str
        The model chosen (``"lambertian-robust"``, ``"lambertian+specular"`` or a rough model).

    References
    ----------
    .. [1] Schwarz, G. (1978). Estimating the dimension of a model. The Annals of
           Statistics, 6(2), 461-464.
    .. [2] The model selection of the README, section "Using it" (``--model auto``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.estimate import fit_lambertian_robust, masked_observations
    >>> scene = synthetic.render(synthetic.sphere((20, 20)), synthetic.ring_lights(12, polar_deg=45.0),
    ...                          model="oren-nayar", roughness=0.5, noise=0.002)
    >>> stack = scene.to_stack()
    >>> intensities, usable = masked_observations(stack)
    >>> lambertian = fit_lambertian_robust(intensities, stack.light_directions, usable)
    >>> from photostereo.estimate.select import fit_auto
    >>> fit, albedo, timings, model = fit_auto(intensities, usable, stack.images[:, stack.mask, :],
    ...                                        stack.light_directions, stack.mask, granularities=("scene",))
    >>> model, fit.info["selection"]["decision"]["roughness_mode"]
    ('oren-nayar', 'scene')
    """
    from photostereo.estimate import channel_albedo, fit_observations

    base, base_albedo, timings = fit_observations(intensities, usable, colour, lights, "lambertian-robust",
                                                  tile_pixels=tile_pixels, progress=progress, lambertian=lambertian)
    t0 = time.perf_counter()
    decided = (usable if noise is None or saturated is None
               else noise.usable(intensities, saturated, unmeasured=usable))
    selection = select_model(intensities, lights, decided, mask, base, max_iter=max_iter, noise=noise,
                             progress=progress, decision_progress=decision_progress, **options)
    trimming = None
    if consider_trim and selection.roughness_mode is None and lights.shape[0] >= MIN_HOLDOUT_LIGHTS:
        # Trim within what the noise model calls lit: noise-level shadows counted as usable
        # would be the middle of the ranking, and trimming would keep them (1% noise, 29% of
        # the lit observations in cast shadow: 66.7 deg trimmed, 14.4 untrimmed).
        trimming = trimming_pays(intensities, lights, decided)
        if trimming["richer_predicts_better"]:
            fit, base_albedo, model = _fit_non_diffuse(intensities, decided, colour, lights, noise, trimming,
                                                       tile_pixels, progress, timings, brightest_intensity)
            fit.info = {**fit.info, "selection": selection.info}
            selection.fit, selection.model = fit, model
            selection.info["decision"]["model"] = model
            selection.info["summary"] += (f"; {NON_DIFFUSE_WORDS[model]} (trimming predicts held-out lights "
                                          "better: the light is not all diffuse)")
    selection.info["trimming"] = trimming
    timings["selection"] = time.perf_counter() - t0
    fit = selection.fit
    if noise is not None:
        fit.info["noise"] = noise.as_dict()
    if selection.roughness_mode is None:  # the robust Lambertian fit, as scored
        return fit, base_albedo, timings, selection.model
    t0 = time.perf_counter()
    ok = fit.valid & np.all(np.isfinite(fit.normals), axis=1)
    shading = np.zeros(usable.shape)
    shading[:, ok] = radiance(selection.model, fit.normals[ok], lights, 1.0, fit.roughness[ok])
    albedo_c = channel_albedo(colour, shading, decided)
    albedo_c[~ok] = np.nan
    reasons = dict(base.info.get("invalid_reasons", {}))
    if np.any(base.valid & ~ok):
        reasons["rough_fit_invalid"] = int((base.valid & ~ok).sum())
    fit.valid = ok
    fit.info["invalid_reasons"] = reasons
    timings["albedo"] = time.perf_counter() - t0
    return fit, albedo_c, timings, selection.model
