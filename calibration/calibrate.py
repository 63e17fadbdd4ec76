"""The whole calibration on arrays: chrome sphere to directions, matte sphere to intensities."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from photostereo.conventions import check_array, check_field_of_view
from photostereo.errors import PhotostereoError

from .chrome import ChromeCalibration, HighlightOptions, chrome_directions
from .matte import MatteFit, fit_matte
from .sphere import Sphere, check_camera, find_sphere, sphere_normals

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["Calibration", "calibrate"]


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
    dark = (matte_images <= DARK_LEVEL).all(axis=3)
    fit = fit_matte(matte_images, ~(matte_saturated | dark), normals, chrome.directions,
                    refine_directions=refine_directions, names=matte_names)
    return Calibration(directions=fit.directions, intensities=fit.intensities, chrome=chrome,
                       matte_sphere=matte_sphere, matte=fit)
