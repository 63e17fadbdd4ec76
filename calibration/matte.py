"""Relative light intensities (and optionally directions) from a matte sphere.

A matte (Lambertian) sphere of uniform albedo rho under light k reads
``I = E_kc rho_c max(0, n . l_k)``. With the sphere's normals known from its
circle and the directions from the chrome sphere, ``s_kc = E_kc rho_c`` is a
one-parameter least squares per light and channel over the pixels the light
clearly lights. Outliers (a gloss highlight, dust, the stand) are trimmed.
The sphere's colour cannot be told from the lights' colour, so the sphere is
taken to be neutral grey and the intensities are scaled to a mean of 1.

Optionally each direction is refined as well: ``b_k = E_k l_k`` solves
``I = n . b_k`` over the lit pixels (the classic Lambertian-sphere calibration),
and the direction is ``b_k / |b_k|``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from photostereo.conventions import MAD_TO_SD, check_array, normalize, to_grey
from photostereo.errors import PhotostereoError, PhotostereoWarning

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["MatteFit", "refine_direction", "fit_matte", "matte_misfit", "MAX_MATTE_RESIDUAL", "MAX_REFINED_TURN_DEG"]


MAX_REFINED_TURN_DEG = 10.0
"""Refining a direction on the matte sphere that turns it farther than this from the
chrome sphere's is warned about: the two should agree within a few degrees."""

MAX_MATTE_RESIDUAL = 0.35
"""A matte fit whose RMS residual exceeds this share of the sphere's mean brightness is
warned about: it is not the diffuse shading of these lights. Rendered spheres leave
0.02 (Lambertian, 1% noise), 0.10 (Oren-Nayar sigma 0.6), 0.14 (sigma 1.0) and 0.21
(Fujii r = 1); UW's matte grey sphere 0.05-0.09; UW's chrome sphere given as the
matte one 0.69-0.91, with intensities still written, 25% apart."""


@dataclass
class MatteFit:
    """Per-light intensities fitted on a matte sphere.

    Attributes
    ----------
    intensities : (K, C) float64
        Relative intensities, mean 1 over all lights and channels.
    directions : (K, 3) float64
        The directions used: the input ones, or refined ones.
    residual : (K,) float64
        RMS residual of the fit over its inliers, relative to their mean
        brightness (all channels).
    num_pixels : (K,) int64
        Inlier pixels per light.
    info : dict
        Settings and the change of direction when refined (degrees).

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> from photostereo.calibration import fit_matte
    >>> lights = np.array([[0.5, 0.0, 0.75 ** 0.5], [0.0, -0.5, 0.75 ** 0.5]])
    >>> matte = 0.4 * np.clip(np.einsum("hwc,kc->khw", np.where(mask[..., None], normals, np.nan), lights), 0, None)
    >>> fit = fit_matte(matte[..., None], np.ones(matte.shape, bool), np.where(mask[..., None], normals, np.nan), lights)
    >>> fit.intensities.round(3).tolist(), bool((fit.num_pixels > 100).all())
    ([[1.0], [1.0]], True)
    """

    intensities: np.ndarray
    directions: np.ndarray
    residual: np.ndarray
    num_pixels: np.ndarray
    info: dict = field(default_factory=dict)


def _trimmed_scale(values: np.ndarray, shading: np.ndarray, rounds: int = 3):
    """Least-squares s of values ~ s * shading with residuals over 3 robust sigmas trimmed.

    Parameters
    ----------
    values : (P, C) float64
    shading : (P,) float64

    Returns
    -------
    scale : (C,) float64
    inliers : (P,) bool
    """
    inliers = np.ones(len(shading), dtype=bool)
    for _ in range(rounds):
        d = shading[inliers]
        scale = d @ values[inliers] / (d @ d)
        resid = np.abs(values - shading[:, None] * scale).max(axis=1)
        sigma = MAD_TO_SD * np.median(resid[inliers])
        new = resid <= max(3.0 * sigma, 1e-9)
        if np.array_equal(new, inliers) or new.sum() < 10:
            break
        inliers = new
    d = shading[inliers]
    return d @ values[inliers] / (d @ d), inliers


def _trimmed_vector(values: np.ndarray, normals: np.ndarray, rounds: int = 3):
    """Least-squares b of values ~ normals @ b with residuals over 3 robust sigmas trimmed.

    Parameters
    ----------
    values : (P,) float64
    normals : (P, 3) float64

    Returns
    -------
    b : (3,) float64
    inliers : (P,) bool
    """
    inliers = np.ones(len(values), dtype=bool)
    for _ in range(rounds):
        b, *_ = np.linalg.lstsq(normals[inliers], values[inliers], rcond=None)
        resid = np.abs(values - normals @ b)
        sigma = MAD_TO_SD * np.median(resid[inliers])
        new = resid <= max(3.0 * sigma, 1e-9)
        if np.array_equal(new, inliers) or new.sum() < 10:
            break
        inliers = new
    b, *_ = np.linalg.lstsq(normals[inliers], values[inliers], rcond=None)
    return b, inliers


def refine_direction(
    values: np.ndarray, normals: np.ndarray, usable: np.ndarray, direction: np.ndarray,
    min_shading: float = 0.2, iterations: int = 5,
) -> np.ndarray:
    """One light's direction from a Lambertian sphere's grey values.

    The lit set (``n . l >= min_shading``, where the clamp at zero is surely
    inactive) depends on the direction, so fit and lit set are alternated.

    Parameters
    ----------
    values : (P,) float
        Grey values of the sphere's pixels.
    normals : (P, 3) float
    usable : (P,) bool
        Neither saturated nor dark.
    direction : (3,) float
        Starting direction.

    Returns
    -------
    direction : (3,) float64
        Unit.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> from photostereo.calibration import refine_direction
    >>> light = np.array([0.3, 0.2, np.sqrt(0.87)])
    >>> values = np.clip(np.where(mask[..., None], normals, 0.0) @ light, 0, None)
    >>> guess = np.array([0.25, 0.25, np.sqrt(0.875)])
    >>> refined = refine_direction(values, np.where(mask[..., None], normals, np.nan), mask, guess)
    >>> round(float(np.degrees(np.arccos(min(1.0, refined @ light)))), 3)
    0.0
    """
    direction = np.asarray(direction, dtype=np.float64)
    for _ in range(iterations):
        lit = usable & (normals @ direction >= min_shading)
        if lit.sum() < 10:
            break
        b, _ = _trimmed_vector(values[lit], normals[lit])
        new = b / np.linalg.norm(b)
        if np.allclose(new, direction, atol=1e-9):
            break
        direction = new
    return direction


def _warn_unlike_shading(residual: np.ndarray, names: list[str]) -> None:
    """Warn where the (K,) relative residuals say the images are not a matte sphere's shading."""
    far = np.flatnonzero(residual > MAX_MATTE_RESIDUAL)
    if far.size:
        worst = int(far[np.argmax(residual[far])])
        warnings.warn(f"matte sphere: the Lambertian shading leaves an RMS residual over {MAX_MATTE_RESIDUAL:g} of "
                      f"the mean brightness on {far.size} of {residual.size} images ({names[worst]}: "
                      f"{residual[worst]:.2f}); is it a matte sphere, taken under these lights? Its intensities "
                      "are unreliable", PhotostereoWarning, stacklevel=3)


def fit_matte(
    images: np.ndarray,
    usable: np.ndarray,
    normals: np.ndarray,
    directions: np.ndarray,
    min_shading: float = 0.2,
    refine_directions: bool = False,
    names: list[str] | None = None,
) -> MatteFit:
    """Fit per-light, per-channel intensities on a matte sphere.

    Parameters
    ----------
    images : (K, H, W, C) float
        Linear values, fraction of full scale.
    usable : (K, H, W) bool
        Observations neither saturated nor dark.
    normals : (H, W, 3) float
        The sphere's normals; NaN off the sphere (and off the part to use).
    directions : (K, 3) float
        Unit light directions (from the chrome sphere).
    min_shading : float
        Only pixels with ``n . l`` at least this are used: far from the
        shadow line, where ambient light and the clamp matter most.
    refine_directions : bool
        Refine each direction on the matte sphere too.
    names : list of str, optional
        Image names for error messages.

    Returns
    -------
    fit : MatteFit

    Warns
    -----
    PhotostereoWarning
        Where a light's fit leaves more than :data:`MAX_MATTE_RESIDUAL` of the mean
        brightness unexplained (not a matte sphere, or not under these lights), and
        where a refined direction turns more than :data:`MAX_REFINED_TURN_DEG`.

    References
    ----------
    .. [1] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> from photostereo.calibration import fit_matte
    >>> lights = np.array([[0.5, 0.0, 0.75 ** 0.5], [0.0, -0.5, 0.75 ** 0.5]])
    >>> brightness = np.array([1.0, 2.0])[:, None, None]  # the second light twice as bright
    >>> matte = brightness * 0.4 * np.clip(np.einsum("hwc,kc->khw", np.nan_to_num(normals), lights), 0, None)
    >>> fit = fit_matte(matte[..., None], np.ones(matte.shape, bool), np.where(mask[..., None], normals, np.nan), lights)
    >>> fit.intensities.round(3).tolist()
    [[0.667], [1.333]]
    """
    dims: dict = {}
    imgs = check_array("images", images, ("K", "H", "W", "C"), dtype_kind="f", dims=dims)
    check_array("usable", usable, ("K", "H", "W"), dtype_kind="b", dims=dims)
    check_array("normals", normals, ("H", "W", 3), dtype_kind="f", dims=dims)
    dirs = normalize(check_array("directions", directions, ("K", 3), finite=True, dims=dims).astype(np.float64))
    k_count, channels = dims["K"], dims["C"]
    names = names or [f"image {k + 1}" for k in range(k_count)]
    on_sphere = ~np.isnan(normals[..., 0])
    n = normals[on_sphere].astype(np.float64)
    scales = np.empty((k_count, channels))
    residual = np.empty(k_count)
    counts = np.empty(k_count, dtype=np.int64)
    turned = np.zeros(k_count)
    for k in range(k_count):
        values = imgs[k][on_sphere].astype(np.float64)
        ok = usable[k][on_sphere]
        if refine_directions:
            new = refine_direction(to_grey(values, clip=False).astype(np.float64), n, ok, dirs[k], min_shading)
            turned[k] = np.degrees(np.arccos(np.clip(new @ dirs[k], -1, 1)))
            dirs[k] = new
        shading = n @ dirs[k]
        lit = ok & (shading >= min_shading)
        if lit.sum() < 10:
            raise PhotostereoError(
                f"{names[k]}: only {int(lit.sum())} usable lit pixels on the matte sphere "
                f"(saturated, dark, or the light is not where the chrome sphere puts it)"
            )
        scale, inliers = _trimmed_scale(values[lit], shading[lit])
        if np.any(scale <= 0):
            raise PhotostereoError(f"{names[k]}: the matte sphere is not lit by this light")
        model = shading[lit][inliers, None] * scale
        obs = values[lit][inliers]
        residual[k] = np.sqrt(np.mean((obs - model) ** 2)) / max(float(obs.mean()), 1e-12)
        scales[k] = scale
        counts[k] = int(inliers.sum())
    far = np.flatnonzero(turned > MAX_REFINED_TURN_DEG)
    if far.size:
        worst = int(far[np.argmax(turned[far])])
        warnings.warn(f"refine_directions: the matte sphere turns {far.size} light(s) more than "
                      f"{MAX_REFINED_TURN_DEG:g} degrees from the chrome sphere's directions ({names[worst]}: "
                      f"{turned[worst]:.1f} degrees); were both spheres taken under the same lights, in order?",
                      PhotostereoWarning, stacklevel=2)
    _warn_unlike_shading(residual, names)
    intensities = scales / scales.mean()
    info = {"min_shading": min_shading, "refine_directions": refine_directions}
    if refine_directions:
        info["direction_change_deg"] = turned.tolist()
    return MatteFit(intensities=intensities, directions=dirs, residual=residual, num_pixels=counts, info=info)


def matte_misfit(grey: np.ndarray, usable: np.ndarray, normals: np.ndarray, directions: np.ndarray,
                 min_shading: float = 0.2) -> float:
    """How far a matte sphere's shading is from Lambertian under these directions.

    Each light's grey values on the lit pixels (``n . l`` at least ``min_shading``)
    are fitted as ``a (n . l) + b``, outliers over 3 robust sigmas trimmed; the
    misfit is the mean over lights of the RMS residual over the mean value. The
    offset ``b`` takes up what a constant does (ambient light, a black level, most
    of a camera response's curvature), which a wrong camera would otherwise be
    fitted to explain.

    Parameters
    ----------
    grey : (K, P) float
    usable : (K, P) bool
    normals : (P, 3) float
    directions : (K, 3) float

    Returns
    -------
    misfit : float
        ``inf`` where some light lights fewer than 10 usable pixels.

    References
    ----------
    .. [1] Lambert's law as in Woodham's photometric stereo (Optical Engineering 19(1),
           1980), with a constant for ambient light added per image.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration.matte import matte_misfit
    >>> normals = np.random.default_rng(0).normal(size=(500, 3)) * [1, 1, 0.2] + [0, 0, 1]
    >>> normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    >>> lights = np.array([[0.3, 0.0, 0.954], [0.0, -0.3, 0.954]])
    >>> grey = 0.05 + 0.6 * np.clip(lights @ normals.T, 0, None)  # ambient 0.05
    >>> round(matte_misfit(grey, np.ones(grey.shape, bool), normals, lights), 6)
    0.0
    """
    misfits = []
    for k, light in enumerate(directions):
        shading = normals @ light
        lit = usable[k] & (shading >= min_shading)
        if lit.sum() < 10:
            return np.inf
        observed = grey[k][lit]
        design = np.column_stack([shading[lit], np.ones(observed.size)])
        coefficients, inliers = _trimmed_vector(observed, design)
        values = observed[inliers]
        misfits.append(np.sqrt(np.mean((values - design[inliers] @ coefficients) ** 2)) / max(values.mean(), 1e-12))
    return float(np.mean(misfits))
