"""The whole calibration on arrays: chrome sphere to directions, matte sphere to intensities."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from photostereo.conventions import check_array, check_field_of_view, to_grey
from photostereo.errors import PhotostereoError

from .chrome import ChromeCalibration, HighlightOptions, chrome_directions
from .matte import MatteFit, fit_matte, matte_misfit
from .sphere import Sphere, check_camera, find_sphere, sphere_normals

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["Calibration", "calibrate", "FocalFit", "fit_focal_length", "centred_camera", "FOCAL_SEARCH_DIAGONALS",
           "MIN_FOCAL_GAIN"]


DARK_LEVEL = 1.0 / 255.0
"""Matte observations at or below this fraction of full scale are left out (shadow, noise)."""

MATTE_RADIUS_FRACTION = 0.9
"""The matte fit uses the sphere's inner 90% of radius: normals near the rim are
too sensitive to the circle, and rim pixels are part background."""


@dataclass
class Calibration:
    """Lights from a chrome sphere and, optionally, a matte sphere.

    Attributes
    ----------
    directions : (K, 3) float64
        Unit light directions, camera frame (refined on the matte sphere when asked).
    intensities : (K, C) float64 or None
        Relative per-channel intensities (mean 1); None without a matte sphere.
    chrome : ChromeCalibration
    matte_sphere : Sphere or None
    matte : MatteFit or None

    References
    ----------
    .. [1] The mirror-sphere construction: a light's direction is the view reflected
           about the sphere's normal at its highlight, l = 2 (n . v) n - v (law of
           reflection), as with the mirrored-ball light probes of Debevec, P. (1998).
           Rendering synthetic objects into real scenes. Proceedings of SIGGRAPH '98,
           189-198.
    .. [2] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> lights = np.array([[0.5, 0.0, 0.75 ** 0.5], [0.0, -0.5, 0.75 ** 0.5]])
    >>> halves = (lights + [0, 0, 1]) / np.linalg.norm(lights + [0, 0, 1], axis=1)[:, None]
    >>> images = np.where(mask, 0.1 + 0.9 * np.exp(-300 * (1 - np.einsum("hwc,kc->khw", normals, halves))), 0.0)
    >>> images, saturated = images[..., None], np.zeros(images.shape, bool)  # a highlight where n = half vector
    >>> from photostereo.calibration import calibrate
    >>> calibration = calibrate(images, saturated, mask)
    >>> calibration.directions.round(3).tolist(), calibration.intensities
    ([[0.499, 0.0, 0.866], [0.0, -0.499, 0.866]], None)
    """

    directions: np.ndarray
    intensities: np.ndarray | None
    chrome: ChromeCalibration
    matte_sphere: Sphere | None = None
    matte: MatteFit | None = None


FOCAL_SEARCH_DIAGONALS = (0.5, 50.0)
""":func:`fit_focal_length` searches focal lengths from 0.5 to 50 image diagonals (in
pixels): a half field of view across the diagonal of 45 degrees down to 0.6."""

MIN_FOCAL_GAIN = 0.10
"""A fitted focal length is kept only where it lowers the matte sphere's misfit by at
least this fraction of the orthographic one. Synthetic spheres whose orthographic
directions are 0.75 to 2.5 degrees off gain 89 to 97%; a flatter minimum is the
fit taking up something else (the left half of UW gray alone drew 511 px for a
gain of 4.4%, and scored on the right half its directions did worse: 7.44 against
5.03 degrees)."""

FOCAL_GRID_POINTS = 7
"""Log-spaced focal lengths tried before the bounded search refines the best."""


@dataclass
class FocalFit:
    """A pinhole focal length fitted on a matte sphere (:func:`fit_focal_length`).

    Attributes
    ----------
    focal_px : float or None
        The focal length in pixels, principal point at the image centre; None where
        the orthographic model fits as well (within :data:`MIN_FOCAL_GAIN`).
    best_px : float
        The focal length of the least residual, kept or not.
    residual : float
        The matte sphere's misfit at ``best_px`` (:func:`matte_misfit`: the mean over
        lights of the RMS residual of an affine Lambertian fit over its mean value).
    orthographic_residual : float
        The same with the orthographic model.
    searched_px : (2,) tuple of float
        The range searched.
    evaluations : int
        Calibrations tried.

    References
    ----------
    .. [1] Brent, R. P. (1973). Algorithms for Minimization without Derivatives,
           Prentice-Hall: the search that finds ``best_px`` (:func:`fit_focal_length`).

    Examples
    --------
    >>> from photostereo.calibration import FocalFit
    >>> fit = FocalFit(focal_px=None, best_px=9000.0, residual=0.0098, orthographic_residual=0.0100,
    ...                searched_px=(50.0, 5000.0), evaluations=16)
    >>> fit.as_dict()["focal_px"] is None  # no better than orthographic: not kept
    True
    """

    focal_px: float | None
    best_px: float
    residual: float
    orthographic_residual: float
    searched_px: tuple
    evaluations: int

    def as_dict(self) -> dict:
        return {"focal_px": self.focal_px, "best_px": self.best_px, "residual": self.residual,
                "orthographic_residual": self.orthographic_residual, "searched_px": list(self.searched_px),
                "evaluations": self.evaluations, "min_gain": MIN_FOCAL_GAIN,
                "rule": "the focal length (principal point at the image centre) whose chrome directions and "
                        "sphere normals fit the matte sphere's shading best (a Lambertian scale and an offset "
                        "per light, relative RMS residual); kept where it lowers the orthographic residual by "
                        "at least min_gain of it"}


def centred_camera(focal_px: float, shape: tuple[int, int]) -> np.ndarray:
    """(3, 3) float64 pinhole matrix of focal ``focal_px`` with the principal point at the
    centre of an (H, W) image (pixel centres at integer coordinates).

    References
    ----------
    .. [1] Section 6.1 of Hartley and Zisserman's Multiple View Geometry in Computer
           Vision (2004): the principal point and focal length of a pinhole's K.

    Examples
    --------
    >>> from photostereo.calibration import centred_camera
    >>> centred_camera(500.0, (340, 512)).tolist()
    [[500.0, 0.0, 255.5], [0.0, 500.0, 169.5], [0.0, 0.0, 1.0]]
    """
    h, w = shape
    return np.array([[focal_px, 0.0, (w - 1) / 2], [0.0, focal_px, (h - 1) / 2], [0.0, 0.0, 1.0]])


def fit_focal_length(
    chrome_images: np.ndarray,
    chrome_saturated: np.ndarray,
    chrome_mask: np.ndarray | None,
    matte_images: np.ndarray,
    matte_saturated: np.ndarray,
    matte_mask: np.ndarray | None = None,
    options: HighlightOptions = HighlightOptions(),
) -> FocalFit:
    """Fit the focal length of an unknown pinhole camera on the matte sphere.

    A perspective camera changes both the directions a chrome highlight gives (the
    view ray at the highlight is not (0, 0, 1)) and the matte sphere's normals at
    each pixel; the right focal length is the one under which the two agree, i.e.
    the matte sphere's shading is best explained as Lambertian under the chrome
    directions. The misfit (:func:`matte_misfit`, with an offset per light, so that
    ambient light or a black level is not taken for perspective) is evaluated on a
    log-spaced grid over :data:`FOCAL_SEARCH_DIAGONALS`, and the best grid point
    refined by a bounded scalar search in log focal length. One parameter, fitted on
    a calibration target of known shape: the object is not used.

    Parameters
    ----------
    chrome_images : (K, H, W, C) float
    chrome_saturated : (K, H, W) bool
    chrome_mask : (H, W) bool or None
    matte_images : (K, H, W, C2) float
        Linear, fraction of full scale; the same image size as the chrome sphere's
        (one camera).
    matte_saturated : (K, H, W) bool
    matte_mask : (H, W) bool, optional
    options : HighlightOptions

    Returns
    -------
    fit : FocalFit

    References
    ----------
    .. [1] Brent, R. P. (1973). Algorithms for Minimization without Derivatives,
           Prentice-Hall: the bounded scalar search (``scipy.optimize.minimize_scalar``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import fit_focal_length
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # orthographic spheres of radius 25 px
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> lights = np.array([[0.5, 0.0, 0.75 ** 0.5], [0.0, -0.5, 0.75 ** 0.5], [-0.3, 0.3, 0.9 ** 0.5]])
    >>> halves = (lights + [0, 0, 1]) / np.linalg.norm(lights + [0, 0, 1], axis=1)[:, None]
    >>> chrome = np.where(mask, 0.1 + 0.9 * np.exp(-300 * (1 - np.einsum("hwc,kc->khw", normals, halves))), 0.0)
    >>> matte = np.where(mask, 0.4 * np.clip(np.einsum("hwc,kc->khw", normals, lights), 0, None), 0.0)
    >>> unsaturated = np.zeros(chrome.shape, bool)
    >>> fit = fit_focal_length(chrome[..., None], unsaturated, mask, matte[..., None], unsaturated, mask)
    >>> fit.focal_px is None  # an orthographic scene keeps the orthographic model
    True
    """
    from scipy.optimize import minimize_scalar  # here: SciPy's optimize costs start-up time everywhere else

    dims: dict = {}
    chrome_images = check_array("chrome images", chrome_images, ("K", "H", "W", None), dtype_kind="f", dims=dims)
    check_array("chrome saturated", chrome_saturated, ("K", "H", "W"), dtype_kind="b", dims=dims)
    check_array("matte images", matte_images, ("K", None, None, None), dtype_kind="f", dims=dims)
    if matte_images.shape[1:3] != chrome_images.shape[1:3]:
        raise PhotostereoError("focal length: the matte images are {} x {} pixels, the chrome images {} x {}; "
                               "one camera cannot serve both".format(*matte_images.shape[1:3],
                                                                     *chrome_images.shape[1:3]))
    check_array("matte saturated", matte_saturated, matte_images.shape[:3], dtype_kind="b")
    shape = chrome_images.shape[1:3]
    chrome_sphere = locate_sphere(chrome_images, chrome_mask)
    matte_sphere = locate_sphere(matte_images, matte_mask)
    usable = matte_usable(matte_images, matte_saturated)
    evaluations = 0

    grey = to_grey(matte_images, clip=False)

    def residual(camera) -> float:
        nonlocal evaluations
        evaluations += 1
        normals = sphere_normals(matte_sphere, shape, MATTE_RADIUS_FRACTION, camera)
        on_sphere = np.isfinite(normals[..., 0]) if matte_mask is None else np.isfinite(normals[..., 0]) & matte_mask
        # The calibration that follows warns once of weak or elongated highlights; not each try.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            directions = chrome_directions(chrome_images, chrome_saturated, chrome_sphere, options,
                                           camera=camera).directions
        return matte_misfit(grey[:, on_sphere], usable[:, on_sphere], normals[on_sphere], directions)

    def residual_at(log_focal: float) -> float:
        try:
            return residual(centred_camera(float(np.exp(log_focal)), shape))
        except PhotostereoError:
            return np.inf  # a focal length whose view rays miss the chrome sphere's highlights

    diagonal = float(np.hypot(*shape))
    low, high = (np.log(f * diagonal) for f in FOCAL_SEARCH_DIAGONALS)
    orthographic = residual(None)
    if not np.isfinite(orthographic):
        raise PhotostereoError("focal length: some light lights fewer than 10 usable pixels of the matte sphere "
                               "under the chrome sphere's directions; calibrate without fitting the focal length "
                               "says which")
    grid = np.linspace(low, high, FOCAL_GRID_POINTS)
    values = np.array([residual_at(g) for g in grid])
    best = int(np.argmin(values))
    search = minimize_scalar(residual_at, method="bounded",
                             bounds=(grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]),
                             options={"xatol": 0.01})
    best_log, best_value = (search.x, search.fun) if search.fun < values[best] else (grid[best], values[best])
    best_value = float(best_value)
    best_px = float(np.exp(best_log))
    kept = best_value <= (1.0 - MIN_FOCAL_GAIN) * orthographic
    return FocalFit(focal_px=best_px if kept else None, best_px=best_px, residual=best_value,
                    orthographic_residual=orthographic,
                    searched_px=(float(np.exp(low)), float(np.exp(high))), evaluations=evaluations)


def matte_usable(images: np.ndarray, saturated: np.ndarray) -> np.ndarray:
    """(K, H, W) bool: the matte sphere's observations neither saturated nor dark (every
    channel at or below :data:`DARK_LEVEL`), as its fits take them.

    Parameters
    ----------
    images : (K, H, W, C) float
    saturated : (K, H, W) bool
    """
    return ~(saturated | (images <= DARK_LEVEL).all(axis=3))


def locate_sphere(images: np.ndarray, mask: np.ndarray | None) -> Sphere:
    """A sphere's circle from its mask, or else from the maximum of its images.

    Parameters
    ----------
    images : (K, H, W, C) float
    mask : (H, W) bool or None
    """
    return find_sphere(images.max(axis=(0, 3)), mask)


def calibrate(
    chrome_images: np.ndarray,
    chrome_saturated: np.ndarray,
    chrome_mask: np.ndarray | None = None,
    matte_images: np.ndarray | None = None,
    matte_saturated: np.ndarray | None = None,
    matte_mask: np.ndarray | None = None,
    options: HighlightOptions = HighlightOptions(),
    refine_directions: bool = False,
    chrome_names: list[str] | None = None,
    matte_names: list[str] | None = None,
    camera: np.ndarray | None = None,
) -> Calibration:
    """Calibrate K lights.

    Parameters
    ----------
    chrome_images : (K, H, W, C) float
        The chrome sphere under each light, fraction of full scale.
    chrome_saturated : (K, H, W) bool
    chrome_mask : (H, W) bool, optional
        The chrome sphere's mask; the sphere is found in the images without it.
    matte_images : (K, H2, W2, C2) float, optional
        A matte sphere under the same lights, linear, fraction of full scale.
    matte_saturated : (K, H2, W2) bool, optional
        Required with ``matte_images``.
    matte_mask : (H2, W2) bool, optional
    options : HighlightOptions
    refine_directions : bool
        Refine the directions on the matte sphere as well.
    chrome_names, matte_names : list of str, optional
        Image names for error messages.
    camera : (3, 3) float, optional
        A pinhole camera matrix (:func:`~.sphere.check_camera`) for a
        perspective calibration of both spheres, whose images must then be of
        one size; orthographic without it.

    Returns
    -------
    calibration : Calibration

    References
    ----------
    .. [1] The mirror-sphere construction: a light's direction is the view reflected
           about the sphere's normal at its highlight, l = 2 (n . v) n - v (law of
           reflection), as with the mirrored-ball light probes of Debevec, P. (1998).
           Rendering synthetic objects into real scenes. Proceedings of SIGGRAPH '98,
           189-198.
    .. [2] Woodham, R. J. (1980). Photometric method for determining surface orientation
           from multiple images. Optical Engineering, 19(1), 139-144.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> lights = np.array([[0.5, 0.0, 0.75 ** 0.5], [0.0, -0.5, 0.75 ** 0.5]])
    >>> halves = (lights + [0, 0, 1]) / np.linalg.norm(lights + [0, 0, 1], axis=1)[:, None]
    >>> images = np.where(mask, 0.1 + 0.9 * np.exp(-300 * (1 - np.einsum("hwc,kc->khw", normals, halves))), 0.0)
    >>> images, saturated = images[..., None], np.zeros(images.shape, bool)  # a highlight where n = half vector
    >>> from photostereo.calibration import calibrate
    >>> matte = np.array([1.0, 2.0])[:, None, None] * 0.4 * np.clip(np.einsum("hwc,kc->khw", normals, lights), 0, None)
    >>> matte = np.where(mask, matte, 0.0)[..., None]
    >>> calibration = calibrate(images, saturated, mask, matte, np.zeros(matte.shape[:3], bool), mask)
    >>> calibration.directions.round(3).tolist(), calibration.intensities.round(3).tolist()
    ([[0.499, 0.0, 0.866], [0.0, -0.499, 0.866]], [[0.667], [1.333]])
    """
    dims: dict = {}
    chrome_images = check_array("chrome images", chrome_images, ("K", "H", "W", None), dtype_kind="f", dims=dims)
    check_array("chrome saturated", chrome_saturated, ("K", "H", "W"), dtype_kind="b", dims=dims)
    if refine_directions and matte_images is None:
        raise PhotostereoError("refine_directions: needs a matte sphere")
    if matte_images is not None:
        if len(matte_images) != dims["K"]:
            raise PhotostereoError(
                f"matte images: {len(matte_images)} images, the chrome sphere has {dims['K']}; "
                "both must be taken under the same lights"
            )
        if matte_saturated is None:
            raise PhotostereoError("matte saturated: required with matte images")
        check_array("matte images", matte_images, (dims["K"], None, None, None), dtype_kind="f")
        check_array("matte saturated", matte_saturated, matte_images.shape[:3], dtype_kind="b")
    if camera is not None:
        camera = check_camera(camera)
        check_field_of_view(camera, chrome_images.shape[1:3], "camera")
        if matte_images is not None and matte_images.shape[1:3] != chrome_images.shape[1:3]:
            raise PhotostereoError("camera: the matte images are {} x {} pixels, the chrome images {} x {}; one "
                                   "camera matrix cannot serve both".format(*matte_images.shape[1:3],
                                                                            *chrome_images.shape[1:3]))
    sphere = locate_sphere(chrome_images, chrome_mask)
    chrome = chrome_directions(chrome_images, chrome_saturated, sphere, options, chrome_names, camera)
    if matte_images is None:
        return Calibration(directions=chrome.directions, intensities=None, chrome=chrome)
    matte_sphere = locate_sphere(matte_images, matte_mask)
    normals = sphere_normals(matte_sphere, matte_images.shape[1:3], MATTE_RADIUS_FRACTION, camera)
    if matte_mask is not None:
        normals[~matte_mask] = np.nan
    fit = fit_matte(matte_images, matte_usable(matte_images, matte_saturated), normals, chrome.directions,
                    refine_directions=refine_directions, names=matte_names)
    return Calibration(directions=fit.directions, intensities=fit.intensities, chrome=chrome,
                       matte_sphere=matte_sphere, matte=fit)
