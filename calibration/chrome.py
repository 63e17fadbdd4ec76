"""Light directions from the highlights on a mirror (chrome) sphere.

Under the orthographic view ``v = (0, 0, 1)`` a mirror sphere at normal ``n``
reflects the direction ``l = 2 (n . v) n - v``. In each image the brightest blob
on the sphere is found, and the light direction is the intensity-weighted mean
of the reflected directions of its pixels, normalised. Because a unit of image
area on an orthographic mirror sphere reflects the same solid angle everywhere
(``4 / r^2`` steradians per square pixel), that mean is the centroid of the
light's own radiance on the sky, so it is free of the radial squeeze of a
highlight's image near the rim that biases an image-plane centroid.

With a pinhole camera matrix the sphere is placed in front of the camera from
its image circle, and each pixel's normal and view vector come from its ray
(:func:`~.sphere.sphere_normals`, :func:`~.sphere.view_directions`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from photostereo.conventions import VIEW, check_array
from photostereo.errors import PhotostereoError, PhotostereoWarning

from .sphere import Sphere, sphere_normals, view_directions

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "HighlightOptions", "Highlight", "ChromeCalibration", "mirror_directions", "find_highlight",
    "chrome_directions"
]


@dataclass(frozen=True)
class HighlightOptions:
    """Thresholds of highlight detection.

    Attributes
    ----------
    min_contrast : float
        The brightest sphere pixel must exceed the sphere's median by this
        fraction of full scale.
    level : float
        The blob is the pixels above ``median + level * (peak - median)``.
    min_second_area : int
        Another blob above the level at least this large (and at least a tenth
        of the main blob) counts as a second highlight.
    max_saturated_fraction : float
        More saturated blob pixels than this fraction of the sphere's area is
        an error (an over-exposed or very large source: the centre is unsure).
    rim_margin : float
        A blob pixel within ``max(1.5 px, rim_margin * radius)`` of the rim is
        an error (a light behind the sphere, or a reflection of the backdrop).

    References
    ----------
    .. [1] The mirror-sphere construction: a light's direction is the view reflected
           about the sphere's normal at its highlight, l = 2 (n . v) n - v (law of
           reflection), as with the mirrored-ball light probes of Debevec, P. (1998).
           Rendering synthetic objects into real scenes. Proceedings of SIGGRAPH '98,
           189-198.

    Examples
    --------
    >>> from photostereo.calibration import HighlightOptions
    >>> HighlightOptions().level, HighlightOptions(level=0.7).level
    (0.5, 0.7)
    """

    min_contrast: float = 0.1
    level: float = 0.5
    min_second_area: int = 3
    max_saturated_fraction: float = 0.01
    rim_margin: float = 0.02
    skirt: int = 2


@dataclass(frozen=True)
class Highlight:
    """One image's highlight and the light direction it gives.

    Attributes
    ----------
    direction : (3,) float64
        Unit vector toward the light, camera frame.
    position : (2,) float64
        Intensity-weighted ``(row, col)`` centroid of the blob.
    area : int
        Blob pixels.
    saturated : int
        Saturated blob pixels.
    peak : float
        Brightest value of the blob, fraction of full scale.
    contrast : float
        Peak minus the sphere's median, fraction of full scale.
    spread_deg : float
        Weighted RMS angle between the blob pixels' reflected directions and
        ``direction``: the light's apparent angular radius, roughly.
    elongation : float
        Length over width of the highlight on the sky: the square root of the
        ratio of the principal second moments of its reflected directions about
        ``direction``. A round light gives about 1 (UW's 1.4-1.7); a saturated
        highlight smeared along a column (a sensor's bloom) gives several.

    References
    ----------
    .. [1] The mirror-sphere construction: a light's direction is the view reflected
           about the sphere's normal at its highlight, l = 2 (n . v) n - v (law of
           reflection), as with the mirrored-ball light probes of Debevec, P. (1998).
           Rendering synthetic objects into real scenes. Proceedings of SIGGRAPH '98,
           189-198.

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
    >>> from photostereo.calibration import find_highlight
    >>> highlight = find_highlight(images[0, ..., 0], saturated[0], sphere_from_mask(mask))
    >>> highlight.position.round(1).tolist(), highlight.direction.round(3).tolist()
    ([31.5, 37.9], [0.499, 0.0, 0.866])
    """

    direction: np.ndarray
    position: np.ndarray
    area: int
    saturated: int
    peak: float
    contrast: float
    spread_deg: float
    elongation: float

    def as_dict(self) -> dict:
        return {
            "direction": [float(v) for v in self.direction],
            "highlight_row": float(self.position[0]), "highlight_col": float(self.position[1]),
            "blob_area": int(self.area), "saturated_pixels": int(self.saturated),
            "peak": float(self.peak), "contrast": float(self.contrast),
            "spread_deg": float(self.spread_deg), "elongation": float(self.elongation),
        }


@dataclass
class ChromeCalibration:
    """Light directions from a chrome sphere.

    Attributes
    ----------
    directions : (K, 3) float64
    highlights : list of Highlight
        One per image.
    sphere : Sphere
    info : dict
        The options used.

    References
    ----------
    .. [1] The mirror-sphere construction: a light's direction is the view reflected
           about the sphere's normal at its highlight, l = 2 (n . v) n - v (law of
           reflection), as with the mirrored-ball light probes of Debevec, P. (1998).
           Rendering synthetic objects into real scenes. Proceedings of SIGGRAPH '98,
           189-198.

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
    >>> from photostereo.calibration import chrome_directions
    >>> calibration = chrome_directions(images, saturated, sphere_from_mask(mask))
    >>> calibration.directions.shape, len(calibration.highlights)
    ((2, 3), 2)
    """

    directions: np.ndarray
    highlights: list
    sphere: Sphere
    info: dict = field(default_factory=dict)


def mirror_directions(normals: np.ndarray, views: np.ndarray | None = None) -> np.ndarray:
    """Directions a mirror reflects toward the camera.

    Parameters
    ----------
    normals : (..., 3) float
        Unit normals.
    views : (..., 3) float, optional
        Unit vectors toward the camera; ``v = (0, 0, 1)`` (orthographic) without them.

    Returns
    -------
    directions : (..., 3) float64
        ``2 (n . v) n - v``.

    References
    ----------
    .. [1] The mirror-sphere construction: a light's direction is the view reflected
           about the sphere's normal at its highlight, l = 2 (n . v) n - v (law of
           reflection), as with the mirrored-ball light probes of Debevec, P. (1998).
           Rendering synthetic objects into real scenes. Proceedings of SIGGRAPH '98,
           189-198.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import mirror_directions
    >>> normal = np.array([np.sin(np.pi / 8), 0.0, np.cos(np.pi / 8)])  # 22.5 deg from the view
    >>> round(float(np.degrees(np.arccos(mirror_directions(normal)[2]))), 3)
    45.0
    """
    n = np.asarray(normals, dtype=np.float64)
    v = VIEW if views is None else np.asarray(views, dtype=np.float64)
    return 2.0 * np.sum(n * v, axis=-1, keepdims=True) * n - v


def _components(binary: np.ndarray):
    import cv2

    count, labels, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    return count, labels, stats[:, cv2.CC_STAT_AREA]


def _grow(binary: np.ndarray, pixels: int) -> np.ndarray:
    """Dilate a binary image by a (2 pixels + 1) square."""
    import cv2

    if pixels <= 0:
        return binary
    kernel = np.ones((2 * pixels + 1, 2 * pixels + 1), np.uint8)
    return cv2.dilate(binary.astype(np.uint8), kernel).astype(bool)


def _check_inside_image(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], name: str) -> None:
    """Raise where a highlight's blob pixels (``rows``, ``cols``: (N,) int) reach the image's border.

    The part beyond the border is unseen, so the centroid of what is left is pulled
    inward (3.9 degrees for a 6-degree light half cut off at 70 degrees from the view).
    """
    h, w = shape
    on_edge = np.flatnonzero((rows == 0) | (rows == h - 1) | (cols == 0) | (cols == w - 1))
    if on_edge.size:
        row, col = int(rows[on_edge[0]]), int(cols[on_edge[0]])
        where = f"row {row}" if row in (0, h - 1) else f"col {col}"
        raise PhotostereoError(f"{name}: the highlight runs off the image (at {where}); its direction cannot be "
                               "told from the part in view: frame the whole sphere")


def find_highlight(
    image: np.ndarray,
    saturated: np.ndarray,
    sphere: Sphere,
    options: HighlightOptions = HighlightOptions(),
    name: str = "image",
    camera: np.ndarray | None = None,
) -> Highlight:
    """The highlight of one image of a chrome sphere and its light direction.

    Parameters
    ----------
    image : (H, W) float
        Brightness (the maximum over channels), fraction of full scale.
    saturated : (H, W) bool
        Pixels at the sensor's maximum.
    sphere : Sphere
    options : HighlightOptions
    name : str
        The image's name in error messages.
    camera : (3, 3) float, optional
        A pinhole camera matrix; orthographic without it.

    Returns
    -------
    highlight : Highlight

    Raises
    ------
    PhotostereoError
        No highlight, two highlights, a highlight touching the rim or running
        off the image, saturated over a large area, or pointing behind the sphere.

    References
    ----------
    .. [1] The mirror-sphere construction: a light's direction is the view reflected
           about the sphere's normal at its highlight, l = 2 (n . v) n - v (law of
           reflection), as with the mirrored-ball light probes of Debevec, P. (1998).
           Rendering synthetic objects into real scenes. Proceedings of SIGGRAPH '98,
           189-198.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import find_highlight, sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> mask = (rows - 31.5) ** 2 + (cols - 31.5) ** 2 < 25 ** 2
    >>> image = np.where(mask, 0.1, 0.0)
    >>> image[31:33, 44:46] = 1.0  # 13 px right of the centre: n = (0.52, 0, 0.85), l = 2 (n . v) n - v
    >>> highlight = find_highlight(image, np.zeros(mask.shape, bool), sphere_from_mask(mask))
    >>> (highlight.direction.round(3) + 0.0).tolist()
    [0.887, 0.0, 0.462]
    """
    dims: dict = {}
    img = check_array("image", image, ("H", "W"), dtype_kind="f", finite=True, dims=dims)
    check_array("saturated", saturated, ("H", "W"), dtype_kind="b", dims=dims)
    return _find_highlight(img, saturated, sphere, options, name, sphere_normals(sphere, img.shape, camera=camera),
                           view_directions(img.shape, camera))


def _brightness(images: np.ndarray) -> np.ndarray:
    """(K, H, W) the maximum of (K, H, W, C) ``images`` over their channels, as ``np.max(images,
    axis=-1)`` (NaN too), by ``np.maximum`` of the C planes: the reduction over the short last axis
    took 140 ms of UW's 12 chrome images, each of the 18 times ``--focal-length auto`` asks."""
    brightest = np.array(images[..., 0])
    for c in range(1, images.shape[-1]):
        np.maximum(brightest, images[..., c], out=brightest)
    return brightest


def _find_highlight(img, saturated, sphere, options, name, normals, views) -> Highlight:
    """:func:`find_highlight` of checked arguments, given the sphere's (H, W, 3) ``normals`` and the
    (H, W, 3) ``views`` of the camera: the same for every image of a stack, so computed once
    (per image they were most of ``calibrate --focal-length auto``'s time)."""
    disk = ~np.isnan(normals[..., 0])
    if disk.sum() < 10:
        raise PhotostereoError(f"{name}: the sphere has almost no pixels inside the image")
    values = img[disk]
    background = float(np.median(values))
    peak = float(values.max())
    contrast = peak - background
    if contrast < options.min_contrast:
        raise PhotostereoError(
            f"{name}: no highlight on the sphere (brightest pixel only {contrast:.3f} of full "
            f"scale above the sphere's median; at least {options.min_contrast} needed)"
        )
    threshold = background + options.level * contrast
    count, labels, areas = _components((img >= threshold) & disk)
    peak_label = labels[np.unravel_index(np.argmax(np.where(disk, img, -np.inf)), img.shape)]
    blob = labels == peak_label
    area = int(areas[peak_label])
    rows, cols = np.nonzero(blob)
    _check_inside_image(rows, cols, img.shape, name)
    dist = np.hypot(rows - sphere.centre[0], cols - sphere.centre[1])
    margin = max(1.5, options.rim_margin * sphere.radius)
    if dist.max() > sphere.radius - margin:
        raise PhotostereoError(
            f"{name}: the highlight touches the sphere's rim (at row {rows[np.argmax(dist)]}, "
            f"col {cols[np.argmax(dist)]}); the light is behind the sphere or it is a reflection "
            f"of the background"
        )
    others = [a for lab, a in enumerate(areas) if lab not in (0, peak_label)
              and a >= max(options.min_second_area, 0.1 * area)]
    if others:
        raise PhotostereoError(
            f"{name}: {len(others) + 1} highlights on the sphere (blobs of {area} and "
            f"{max(others)} px); one light per image is needed"
        )
    num_saturated = int(saturated[blob].sum())
    if num_saturated > options.max_saturated_fraction * disk.sum():
        raise PhotostereoError(
            f"{name}: the highlight is saturated over {num_saturated} px "
            f"({100 * num_saturated / disk.sum():.1f}% of the sphere, at most "
            f"{100 * options.max_saturated_fraction:.1f}%); lower the exposure"
        )
    # Weigh the blob and its skirt (a few pixels around it) above the local
    # background: the skirt carries the sub-pixel position of a small highlight.
    region = _grow(blob, options.skirt) & disk
    ring = _grow(blob, options.skirt + 3) & disk & ~region
    local = float(np.median(img[ring])) if ring.any() else background
    rows, cols = np.nonzero(region)
    weights = np.clip(img[region] - local, 0.0, None)
    weights = weights / weights.sum()
    reflected = mirror_directions(normals[region], views[region])
    direction = weights @ reflected
    direction /= np.linalg.norm(direction)
    if direction[2] <= 0:
        raise PhotostereoError(f"{name}: the highlight gives a light behind the sphere (z <= 0)")
    position = np.array([weights @ rows, weights @ cols], dtype=np.float64)
    cosines = np.clip(reflected @ direction, -1.0, 1.0)
    spread = float(np.degrees(np.sqrt(weights @ np.arccos(cosines) ** 2)))
    return Highlight(direction=direction, position=position, area=area, saturated=num_saturated,
                     peak=peak, contrast=contrast, spread_deg=spread,
                     elongation=_elongation(reflected, weights, direction))


def _elongation(reflected: np.ndarray, weights: np.ndarray, direction: np.ndarray) -> float:
    """Length over width of a highlight on the sky.

    Parameters
    ----------
    reflected : (N, 3) float64
        The highlight pixels' reflected directions.
    weights : (N,) float64
        Their weights, summing to 1.
    direction : (3,) float64
        The light's direction, unit.

    Returns
    -------
    elongation : float
        The square root of the ratio of the larger to the smaller principal second
        moment of the directions' components across ``direction``.
    """
    # Two unit axes across the light's direction; the coordinate axis least along it
    # keeps the cross product well away from zero.
    first = np.cross(direction, np.eye(3)[int(np.argmin(np.abs(direction)))])
    first /= np.linalg.norm(first)
    across = np.stack([first, np.cross(direction, first)])
    offsets = reflected @ across.T
    offsets -= weights @ offsets
    low, high = np.linalg.eigvalsh((offsets * weights[:, None]).T @ offsets)
    return float(np.sqrt(high / max(low, 1e-300)))


WEAK_HIGHLIGHT_FRACTION = 0.25
"""A highlight whose contrast is under this fraction of the median highlight's is
weak: its light was dim, far off, or partly hidden, and its direction is less sure."""

MAX_ELONGATION = 2.5
"""A highlight longer than this many times its width on the sky (:attr:`Highlight.elongation`)
is warned about: UW's round lights give 1.4-1.7, and a saturated highlight of an 8-bit render
smeared 10 px down its column, as a sensor's bloom does, 3.0-4.2 with its direction 3-4 degrees
off (5 px: 1.6-2.0, about 1 degree)."""


def _listed(flagged: np.ndarray, names: list[str], values: np.ndarray, digits: int) -> str:
    """The first five flagged images' names with their values, and how many more."""
    listed = ", ".join(f"{names[k]} ({values[k]:.{digits}f})" for k in flagged[:5])
    return listed + (f" and {flagged.size - 5} more" if flagged.size > 5 else "")


def _warn_weak_highlights(highlights: list, names: list[str]) -> None:
    """Warn, naming them, about highlights much fainter than the set's median."""
    contrasts = np.array([h.contrast for h in highlights])
    floor = WEAK_HIGHLIGHT_FRACTION * float(np.median(contrasts))
    weak = np.flatnonzero(contrasts < floor)
    if weak.size:
        warnings.warn(f"chrome sphere: {weak.size} weak highlight(s), contrast under "
                      f"{WEAK_HIGHLIGHT_FRACTION:g} of the median {np.median(contrasts):.3f}: "
                      f"{_listed(weak, names, contrasts, 3)}", PhotostereoWarning, stacklevel=3)


def _warn_elongated_highlights(highlights: list, names: list[str]) -> None:
    """Warn, naming them, about highlights longer than :data:`MAX_ELONGATION` times their width."""
    elongations = np.array([h.elongation for h in highlights])
    long = np.flatnonzero(elongations > MAX_ELONGATION)
    if long.size:
        warnings.warn(f"chrome sphere: {long.size} highlight(s) more than {MAX_ELONGATION:g} times as long as "
                      f"wide on the sky (a saturated highlight bloomed or smeared along the sensor, or a long "
                      f"light), their centres unsure: {_listed(long, names, elongations, 1)}",
                      PhotostereoWarning, stacklevel=3)


def chrome_directions(
    images: np.ndarray,
    saturated: np.ndarray,
    sphere: Sphere,
    options: HighlightOptions = HighlightOptions(),
    names: list[str] | None = None,
    camera: np.ndarray | None = None,
) -> ChromeCalibration:
    """Light directions from K images of a chrome sphere.

    Parameters
    ----------
    images : (K, H, W, C) float
        Fraction of full scale; C is 1 or 3 (the maximum over channels is used,
        so that a coloured light is as clear as a white one).
    saturated : (K, H, W) bool
    sphere : Sphere
    options : HighlightOptions
    names : list of str, optional
        Image names for error messages.
    camera : (3, 3) float, optional
        A pinhole camera matrix; orthographic without it.

    Returns
    -------
    calibration : ChromeCalibration

    Warns
    -----
    PhotostereoWarning
        Where highlights are much fainter than the median one
        (:data:`WEAK_HIGHLIGHT_FRACTION`) or longer than :data:`MAX_ELONGATION`
        times their width on the sky.

    References
    ----------
    .. [1] The mirror-sphere construction: a light's direction is the view reflected
           about the sphere's normal at its highlight, l = 2 (n . v) n - v (law of
           reflection), as with the mirrored-ball light probes of Debevec, P. (1998).
           Rendering synthetic objects into real scenes. Proceedings of SIGGRAPH '98,
           189-198.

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
    >>> from photostereo.calibration import chrome_directions
    >>> found = chrome_directions(images, saturated, sphere_from_mask(mask)).directions
    >>> np.round(np.degrees(np.arccos(np.clip((found * lights).sum(1), -1, 1))), 2).tolist()
    [0.05, 0.05]
    """
    dims: dict = {}
    imgs = check_array("images", images, ("K", "H", "W", None), dtype_kind="f", dims=dims)
    check_array("saturated", saturated, ("K", "H", "W"), dtype_kind="b", dims=dims)
    names = names or [f"image {k + 1}" for k in range(dims["K"])]
    shape = (dims["H"], dims["W"])
    normals, views = sphere_normals(sphere, shape, camera=camera), view_directions(shape, camera)
    brightness = _brightness(imgs)
    not_finite = ~np.isfinite(brightness).all(axis=(1, 2))
    if not_finite.any():
        raise PhotostereoError(f"{names[int(np.argmax(not_finite))]}: contains NaN or infinite values")
    highlights = [_find_highlight(brightness[k], saturated[k], sphere, options, names[k], normals, views)
                  for k in range(dims["K"])]
    _warn_weak_highlights(highlights, names)
    _warn_elongated_highlights(highlights, names)
    directions = np.stack([h.direction for h in highlights])
    return ChromeCalibration(directions=directions, highlights=highlights, sphere=sphere,
                             info={"options": options.__dict__.copy(),
                                   "camera": None if camera is None else np.asarray(camera).tolist()})
