"""Finding a calibration sphere's image circle with sub-pixel accuracy.

The sphere's outline is found roughly (the largest blob of a mask, or of an
Otsu-thresholded image, with OpenCV's Hough transform as a fallback), then
refined: along rays from the rough centre the 50% crossing between the levels
just inside and just outside the rough rim is located with sub-pixel
interpolation, and a circle is fitted to those crossings by geometric least
squares with outliers (a stand, a highlight on the rim) trimmed.

Coordinates are pixel ``(row, col)`` with pixel centres at integers.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from photostereo.conventions import MAD_TO_SD, check_array
from photostereo.errors import PhotostereoError, PhotostereoWarning

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "Sphere", "fit_circle", "fit_circle_robust", "sphere_from_mask", "find_sphere", "check_camera",
    "pixel_rays", "sphere_centre_in_camera", "sphere_normals", "view_directions"
]


MIN_RADIUS = 8.0
"""Smallest sphere radius in pixels that can give useful directions."""


@dataclass(frozen=True)
class Sphere:
    """A sphere's image circle.

    Attributes
    ----------
    centre : (2,) float64
        ``(row, col)`` of the centre, sub-pixel.
    radius : float
        In pixels.
    residual : float
        RMS distance in pixels of the inlier edge points from the circle.
    num_edge_points : int
        Edge points used in the final fit.
    num_outliers : int
        Edge points trimmed as outliers.
    method : str
        How the circle was first found: ``"mask"``, ``"threshold"`` or ``"hough"``.
    edge_points : (N, 2) float64 or None
        The inlier rim points ``(row, col)``; a perspective camera fits the
        sphere's cone of sight to them (its image is an ellipse off the axis).

    References
    ----------
    .. [1] Kasa, I. (1976). A circle fitting procedure and its error analysis. IEEE
           Transactions on Instrumentation and Measurement, IM-25(1), 8-14.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> sphere = sphere_from_mask(mask)
    >>> sphere.centre.round(2).tolist(), round(sphere.radius, 1), sphere.method
    ([31.5, 31.5], 25.1, 'mask')
    """

    centre: np.ndarray
    radius: float
    residual: float
    num_edge_points: int
    num_outliers: int
    method: str
    edge_points: np.ndarray | None = None

    def as_dict(self) -> dict:
        return {
            "centre_row": float(self.centre[0]), "centre_col": float(self.centre[1]),
            "radius": float(self.radius), "fit_residual_px": float(self.residual),
            "num_edge_points": int(self.num_edge_points), "num_outliers": int(self.num_outliers),
            "method": self.method,
        }


# ------------------------------------------------------------------ circle fitting


def fit_circle(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Geometric least-squares circle through 2-D points.

    An algebraic (Kasa) fit starts Gauss-Newton iterations on the true
    point-to-circle distances, which are unbiased for points spread around the
    whole circle and for arcs alike.

    Parameters
    ----------
    points : (N, 2) float
        ``(row, col)`` points, N >= 3, not all on a line.

    Returns
    -------
    centre : (2,) float64
    radius : float

    References
    ----------
    .. [1] Kasa, I. (1976). A circle fitting procedure and its error analysis. IEEE
           Transactions on Instrumentation and Measurement, IM-25(1), 8-14.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import fit_circle
    >>> angles = np.linspace(0.0, np.pi, 20)  # half a circle is enough
    >>> centre, radius = fit_circle(np.column_stack([10 + 5 * np.sin(angles), 20 + 5 * np.cos(angles)]))
    >>> centre.round(6).tolist(), round(radius, 6)
    ([10.0, 20.0], 5.0)
    """
    pts = check_array("points", points, (None, 2), dtype_kind="fiu", finite=True).astype(np.float64)
    if pts.shape[0] < 3:
        raise PhotostereoError(f"points: a circle needs at least 3 points, got {pts.shape[0]}")
    mean = pts.mean(axis=0)
    p = pts - mean
    # Kasa: x^2 + y^2 = 2 a x + 2 b y + c, linear in (a, b, c).
    design = np.column_stack([2 * p, np.ones(len(p))])
    rhs = (p**2).sum(axis=1)
    (a, b, c), *_ = np.linalg.lstsq(design, rhs, rcond=None)
    centre = np.array([a, b])
    radius = float(np.sqrt(max(c + a * a + b * b, 1e-12)))
    for _ in range(50):
        diff = p - centre
        dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-12)
        resid = dist - radius
        # d(dist - r)/d(centre) = -diff/dist, d/dr = -1
        jac = np.column_stack([-diff / dist[:, None], -np.ones(len(p))])
        step, *_ = np.linalg.lstsq(jac, -resid, rcond=None)
        centre = centre + step[:2]
        radius += float(step[2])
        if np.abs(step).max() < 1e-10 * max(radius, 1.0):
            break
    if not np.all(np.isfinite(centre)) or not np.isfinite(radius) or radius <= 0:
        raise PhotostereoError("points: no circle fits these points (collinear?)")
    return centre + mean, abs(radius)


def fit_circle_robust(
    points: np.ndarray, min_inlier_fraction: float = 0.5
) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Circle fit with outliers trimmed iteratively.

    Points farther from the circle than ``max(0.5 px, 3 robust sigmas)`` are
    dropped and the circle refitted until the inlier set stops changing.

    Parameters
    ----------
    points : (N, 2) float
    min_inlier_fraction : float
        Fewer inliers than this fraction of N is an error (not a circle).

    Returns
    -------
    centre : (2,) float64
    radius : float
    rms : float
        RMS distance of the inliers from the circle, pixels.
    inliers : (N,) bool

    References
    ----------
    .. [1] Kasa, I. (1976). A circle fitting procedure and its error analysis. IEEE
           Transactions on Instrumentation and Measurement, IM-25(1), 8-14.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import fit_circle_robust
    >>> angles = np.linspace(0.0, 2 * np.pi, 40, endpoint=False)
    >>> points = np.column_stack([10 + 5 * np.sin(angles), 20 + 5 * np.cos(angles)])
    >>> points[:4] += 3.0  # four stray edge points
    >>> centre, radius, rms, inliers = fit_circle_robust(points)
    >>> centre.round(3).tolist(), round(radius, 3), int(inliers.sum())
    ([10.0, 20.0], 5.0, 36)
    """
    pts = check_array("points", points, (None, 2), dtype_kind="fiu", finite=True).astype(np.float64)
    inliers = np.ones(len(pts), dtype=bool)
    for _ in range(10):
        if inliers.sum() < 3:
            break
        centre, radius = fit_circle(pts[inliers])
        dist = np.abs(np.linalg.norm(pts - centre, axis=1) - radius)
        sigma = MAD_TO_SD * np.median(dist[inliers])
        new = dist <= max(0.5, 3.0 * sigma)
        if np.array_equal(new, inliers):
            break
        inliers = new
    if inliers.sum() < max(3, min_inlier_fraction * len(pts)):
        raise PhotostereoError(
            f"sphere: only {int(inliers.sum())} of {len(pts)} edge points lie on one circle"
        )
    centre, radius = fit_circle(pts[inliers])
    dist = np.linalg.norm(pts[inliers] - centre, axis=1) - radius
    return centre, radius, float(np.sqrt(np.mean(dist**2))), inliers


# ---------------------------------------------------------------- edge points


def radial_edge_points(
    image: np.ndarray,
    centre: np.ndarray,
    radius: float,
    num_rays: int = 720,
    band: float | None = None,
    min_contrast: float = 0.05,
) -> np.ndarray:
    """Sub-pixel rim crossings along rays from a rough circle's centre.

    Along each ray the image is sampled bilinearly over ``radius ± band``; the
    inside level (median of the inner third) and outside level (median of the
    outer third) give a local threshold halfway between them, and the crossing
    of that threshold nearest the rough rim is interpolated linearly. A local
    threshold keeps the crossing on the rim even where the sphere's brightness
    varies around it.

    Parameters
    ----------
    image : (H, W) float
        A mask as 0/1 or an image; brighter inside the sphere than outside.
    centre : (2,) float
        Rough ``(row, col)`` centre.
    radius : float
        Rough radius, pixels.
    num_rays : int
    band : float, optional
        Half-width of the search band, pixels; ``max(4, 0.06 radius)`` by default.
    min_contrast : float
        Rays whose inside level exceeds the outside level by less than this
        fraction of the image's range, or by less than five robust standard
        deviations of the values on either side, are skipped.

    Returns
    -------
    points : (N, 2) float64
        ``(row, col)`` crossings; N <= num_rays.
    """
    from scipy.ndimage import map_coordinates

    img = check_array("image", image, (None, None), dtype_kind="fiub").astype(np.float64)
    band = max(4.0, 0.06 * radius) if band is None else float(band)
    steps = np.arange(-band, band + 1e-9, 0.25)
    angles = np.linspace(0.0, 2 * np.pi, num_rays, endpoint=False)
    dirs = np.column_stack([np.sin(angles), np.cos(angles)])
    radii = radius + steps
    rows = centre[0] + dirs[:, :1] * radii[None, :]
    cols = centre[1] + dirs[:, 1:] * radii[None, :]
    profiles = map_coordinates(img, [rows.ravel(), cols.ravel()], order=1, cval=np.nan)
    profiles = profiles.reshape(num_rays, len(steps))
    span = float(np.nanmax(img) - np.nanmin(img)) or 1.0
    third = len(steps) // 3
    inside = np.median(profiles[:, :third], axis=1)
    outside = np.median(profiles[:, -third:], axis=1)
    level = 0.5 * (inside + outside)
    above = profiles >= level[:, None]
    falls = above[:, :-1] & ~above[:, 1:]
    # Of several falls along a ray (texture), take the one nearest the rough rim.
    nearness = np.where(falls, -np.abs(steps[:-1]), -np.inf)
    first = np.argmax(nearness, axis=1)
    rays = np.arange(num_rays)
    # The step must stand clear of the spread on either side of it (not noise).
    spread = MAD_TO_SD * np.maximum(
        np.median(np.abs(profiles[:, :third] - inside[:, None]), axis=1),
        np.median(np.abs(profiles[:, -third:] - outside[:, None]), axis=1))
    good = (falls.any(axis=1) & (inside - outside >= np.maximum(min_contrast * span, 5.0 * spread))
            & ~np.isnan(profiles).any(axis=1))  # rays leaving the image are dropped
    hi = profiles[rays, first]
    lo = profiles[rays, first + 1]
    frac = np.divide(hi - level, hi - lo, out=np.zeros(num_rays), where=hi != lo)
    r = radii[first] + frac * (radii[1] - radii[0])
    points = centre[None, :] + dirs * r[:, None]
    return points[good].astype(np.float64).reshape(-1, 2)


MIN_RIM_FRACTION = 0.4
"""At least this fraction of the rays from the centre must find the rim."""


def _refine(image: np.ndarray, centre, radius, method: str, num_rays: int = 720) -> Sphere:
    """Two rounds of radial edge points and a robust circle fit."""
    for band in (None, max(2.0, 0.03 * radius)):
        points = radial_edge_points(image, np.asarray(centre, float), radius, num_rays=num_rays, band=band)
        if len(points) < MIN_RIM_FRACTION * num_rays:
            raise PhotostereoError(
                f"sphere: no clear rim found around the circle at row {centre[0]:.0f}, "
                f"col {centre[1]:.0f}, radius {radius:.0f} px"
            )
        centre, radius, rms, inliers = fit_circle_robust(points)
    if radius < MIN_RADIUS:
        raise PhotostereoError(f"sphere: radius {radius:.1f} px is too small (at least {MIN_RADIUS:.0f} px)")
    return Sphere(centre=np.asarray(centre), radius=float(radius), residual=rms,
                  num_edge_points=int(inliers.sum()), num_outliers=int((~inliers).sum()),
                  method=method, edge_points=points[inliers])


# ------------------------------------------------------------------ finding


SECOND_SPHERE_AREA = 0.25
"""A second round blob at least this fraction of the largest's area is another
sphere in view; the largest is used, with a warning that names both."""


def _largest_component(binary: np.ndarray) -> np.ndarray | None:
    """The outline (K, 2) ``(row, col)`` of the largest 8-connected blob, or None.

    Warns (:class:`PhotostereoWarning`) when a second round blob of at least
    :data:`SECOND_SPHERE_AREA` of its area is in view too, naming which was used.
    """
    import cv2

    contours, _ = cv2.findContours(binary.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    contours = sorted(contours, key=cv2.contourArea, reverse=True)
    biggest = contours[0]
    if cv2.contourArea(biggest) < np.pi * MIN_RADIUS**2:
        return None
    outline = biggest[:, 0, ::-1].astype(np.float64)
    if len(contours) > 1 and cv2.contourArea(contours[1]) >= SECOND_SPHERE_AREA * cv2.contourArea(biggest):
        other = _rough_circle(contours[1][:, 0, ::-1].astype(np.float64), binary.shape)
        used = _rough_circle(outline, binary.shape)
        if other is not None and used is not None:
            warnings.warn(f"sphere: two spheres in view; used the larger at row {used[0][0]:.0f}, col "
                          f"{used[0][1]:.0f} (radius {used[1]:.0f} px), not the one at row {other[0][0]:.0f}, "
                          f"col {other[0][1]:.0f} (radius {other[1]:.0f} px); give a mask to choose",
                          PhotostereoWarning, stacklevel=3)
    return outline


def _rough_circle(outline: np.ndarray, shape) -> tuple[np.ndarray, float] | None:
    """A circle through most of a blob's outline (a stand or a border cut trimmed), or None.

    The outline runs through the blob's edge pixels, half a pixel inside its rim;
    where it runs along the image border it is not the sphere's.
    """
    on_border = (outline.min(axis=1) <= 0) | np.any(outline >= np.array(shape) - 1, axis=1)
    points = outline[~on_border] if (~on_border).sum() >= 10 else outline
    try:
        centre, radius, rms, _ = fit_circle_robust(points)
    except PhotostereoError:
        return None
    if rms > max(1.5, 0.03 * radius):
        return None
    return centre, radius + 0.5


def sphere_from_mask(mask: np.ndarray) -> Sphere:
    """The circle of a sphere's mask (its largest blob).

    Parameters
    ----------
    mask : (H, W) bool

    Returns
    -------
    sphere : Sphere

    References
    ----------
    .. [1] Kasa, I. (1976). A circle fitting procedure and its error analysis. IEEE
           Transactions on Instrumentation and Measurement, IM-25(1), 8-14.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> sphere = sphere_from_mask(mask)
    >>> sphere.centre.round(2).tolist(), round(sphere.radius, 1)
    ([31.5, 31.5], 25.1)
    """
    mask = check_array("mask", mask, (None, None), dtype_kind="b")
    outline = _largest_component(mask)
    if outline is None:
        raise PhotostereoError("mask: no sphere in the mask (empty or too small)")
    rough = _rough_circle(outline, mask.shape)
    if rough is None:
        raise PhotostereoError("mask: the mask's largest blob is not round")
    return _refine(mask.astype(np.float64), *rough, "mask")


def _otsu_threshold(values: np.ndarray) -> float:
    """Otsu's threshold of float values (256 bins over their range)."""
    lo, hi = float(values.min()), float(values.max())
    hist, edges = np.histogram(values, bins=256, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mean0 = m0 / np.maximum(w0, 1)
    mean1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mean0 - mean1) ** 2
    return float(centres[int(np.argmax(between[:-1]))])


def _hough_circle(image: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The strongest circle of OpenCV's Hough transform, or None."""
    import cv2

    lo, hi = float(image.min()), float(image.max())
    img8 = np.round((image - lo) / max(hi - lo, 1e-12) * 255).astype(np.uint8)
    img8 = cv2.GaussianBlur(img8, (5, 5), 1.5)
    h, w = image.shape
    circles = cv2.HoughCircles(
        img8, cv2.HOUGH_GRADIENT, dp=1, minDist=max(h, w), param1=60, param2=25,
        minRadius=int(MIN_RADIUS), maxRadius=int(min(h, w) // 2),
    )
    if circles is None:
        return None
    col, row, radius = circles[0, 0]
    return np.array([row, col], dtype=np.float64), float(radius)


def find_sphere(image: np.ndarray, mask: np.ndarray | None = None) -> Sphere:
    """Find a sphere's circle in a mask, or else in an image of it.

    Parameters
    ----------
    image : (H, W) float
        The sphere's images combined (their maximum, say), brighter than the
        background around it.
    mask : (H, W) bool, optional
        When given, the circle comes from the mask alone.

    Returns
    -------
    sphere : Sphere

    Raises
    ------
    PhotostereoError
        When no circular bright blob or Hough circle is found.

    References
    ----------
    .. [1] Kasa, I. (1976). A circle fitting procedure and its error analysis. IEEE
           Transactions on Instrumentation and Measurement, IM-25(1), 8-14.
    .. [2] Otsu, N. (1979). A threshold selection method from gray-level histograms. IEEE
           Transactions on Systems, Man, and Cybernetics, 9(1), 62-66.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> from photostereo.calibration import find_sphere
    >>> image = np.where(mask, 0.3 + 0.5 * normals[..., 2], 0.02)  # no mask: found in the image
    >>> sphere = find_sphere(image)
    >>> sphere.centre.round(1).tolist(), round(sphere.radius, 1), sphere.method
    ([31.5, 31.5], 24.9, 'threshold')
    """
    img = check_array("image", image, (None, None), dtype_kind="fiu", finite=True).astype(np.float64)
    if mask is not None:
        check_array("mask", mask, img.shape, dtype_kind="b")
        return sphere_from_mask(mask)
    if float(img.max() - img.min()) <= 0:
        raise PhotostereoError("sphere: the image is uniform, no sphere in it")
    # Clip the brightest 2% (a chrome sphere's highlights) so that Otsu's split is
    # between sphere and background, not between highlights and the rest.
    clipped = np.minimum(img, np.percentile(img, 98))
    outline = _largest_component(img > _otsu_threshold(clipped))
    rough = _rough_circle(outline, img.shape) if outline is not None else None
    if rough is not None:
        # In a dark room the body is a few percent of the highlights' level, below
        # the rim finder's contrast floor; the clipped image's rim stands out.
        for source in (img, clipped):
            try:
                return _refine(source, *rough, "threshold")
            except PhotostereoError:
                pass  # next, then the Hough transform
    found = _hough_circle(img)
    if found is not None:
        try:
            return _refine(img, found[0], found[1], "hough")
        except PhotostereoError:
            pass
    raise PhotostereoError("sphere: no sphere found in the images (no bright circular blob; give a mask)")


def check_camera(camera) -> np.ndarray:
    """Validate a 3x3 pinhole camera matrix (OpenCV layout); return it as float64.

    ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` with ``u = col`` and ``v = row``
    (pixel centres at whole numbers), focal lengths in pixels.

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> from photostereo.calibration import check_camera
    >>> check_camera([[500, 0, 320], [0, 500, 240], [0, 0, 1]]).dtype.name
    'float64'
    """
    k = check_array("camera", camera, (3, 3), dtype_kind="fiu", finite=True).astype(np.float64)
    if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0 or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise PhotostereoError("camera: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return k


def pixel_rays(rows, cols, camera: np.ndarray) -> np.ndarray:
    """Unit rays from a pinhole camera through pixels, in the camera frame.

    Parameters
    ----------
    rows, cols : array_like float, same shape S
    camera : (3, 3) float
        See :func:`check_camera`.

    Returns
    -------
    rays : (*S, 3) float64
        From the camera into the scene: x right, y up, z toward the camera, so
        a ray's z is negative.

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import pixel_rays
    >>> K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
    >>> (np.round(pixel_rays(np.array([40, 40]), np.array([50, 150]), K), 4) + 0.0).tolist()
    [[0.0, 0.0, -1.0], [0.7071, 0.0, -0.7071]]
    """
    k_inv = np.linalg.inv(check_camera(camera))
    pix = np.stack([np.asarray(cols, float), np.asarray(rows, float), np.ones(np.shape(rows))], axis=-1)
    cv = pix @ k_inv.T  # OpenCV frame: x right, y down, z forward
    rays = cv * np.array([1.0, -1.0, -1.0])
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def sphere_centre_in_camera(sphere: Sphere, camera: np.ndarray) -> np.ndarray:
    """Where a sphere of radius 1 sits for a perspective camera, from its rim.

    The rays through the rim form a cone around the ray to the sphere's centre:
    ``r . a = cos(h)`` for every rim ray ``r``, axis ``a`` and half-angle ``h``,
    which is linear in ``w = a / cos(h)``. Its distance is ``1 / sin(h)``. The
    rim points are the sphere's edge points (points on its circle when it has
    none).

    Returns
    -------
    centre : (3,) float64
        In units of the sphere's radius, camera frame.

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> from photostereo.calibration.sphere import sphere_centre_in_camera
    >>> K = np.array([[1000.0, 0.0, 31.5], [0.0, 1000.0, 31.5], [0.0, 0.0, 1.0]])
    >>> centre = sphere_centre_in_camera(sphere_from_mask(mask), K)  # unit radius: 40 radii away
    >>> (np.round(centre, 1) + 0.0).tolist()
    [0.0, 0.0, -39.9]
    """
    points = sphere.edge_points
    if points is None or len(points) < 10:
        angles = np.linspace(0, 2 * np.pi, 360, endpoint=False)
        points = np.column_stack([sphere.centre[0] + sphere.radius * np.sin(angles),
                                  sphere.centre[1] + sphere.radius * np.cos(angles)])
    rim = pixel_rays(points[:, 0], points[:, 1], camera)
    w, *_ = np.linalg.lstsq(rim, np.ones(len(rim)), rcond=None)
    cos_half = 1.0 / np.linalg.norm(w)
    return w * cos_half / np.sqrt(max(1.0 - cos_half**2, 1e-300))


def sphere_normals(
    sphere: Sphere, shape: tuple[int, int], max_radius_fraction: float = 1.0, camera: np.ndarray | None = None,
) -> np.ndarray:
    """Camera-frame normals of a sphere at each pixel centre.

    Parameters
    ----------
    sphere : Sphere
    shape : (H, W)
    max_radius_fraction : float
        Pixels farther than this fraction of the radius from the image centre
        of the circle are NaN.
    camera : (3, 3) float, optional
        A pinhole camera matrix (:func:`check_camera`); orthographic without it.

    Returns
    -------
    normals : (H, W, 3) float64
        Unit normals (x right, y up, z toward the camera); NaN off the sphere.

    References
    ----------
    .. [1] Kasa, I. (1976). A circle fitting procedure and its error analysis. IEEE
           Transactions on Instrumentation and Measurement, IM-25(1), 8-14.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> from photostereo.calibration import sphere_normals
    >>> found = sphere_normals(sphere_from_mask(mask), mask.shape)
    >>> round(float(np.degrees(np.nanmedian(np.arccos(np.clip((found * normals).sum(-1)[mask], -1, 1))))), 2)
    0.17
    """
    h, w = shape
    rr, cc = np.mgrid[:h, :w].astype(np.float64)
    x = (cc - sphere.centre[1]) / sphere.radius
    y = -(rr - sphere.centre[0]) / sphere.radius
    rho2 = x * x + y * y
    inside = rho2 <= max_radius_fraction**2
    if camera is None:
        z = np.sqrt(np.clip(1.0 - rho2, 0.0, None))
        normals = np.stack([x, y, z], axis=-1)
    else:
        centre = sphere_centre_in_camera(sphere, camera)
        rays = pixel_rays(rr, cc, camera)
        along = rays @ centre
        disc = along**2 - (centre @ centre - 1.0)
        inside &= disc >= 0
        depth = along - np.sqrt(np.clip(disc, 0.0, None))  # the nearer of the two hits
        normals = depth[..., None] * rays - centre
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    normals[~inside] = np.nan
    return normals


def view_directions(shape: tuple[int, int], camera: np.ndarray | None = None) -> np.ndarray:
    """Unit vectors from each pixel's surface point toward the camera.

    Returns
    -------
    views : (H, W, 3) float64
        ``(0, 0, 1)`` everywhere without a camera; the reversed pixel rays with one.

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import view_directions
    >>> view_directions((2, 2))[0, 0].tolist()
    [0.0, 0.0, 1.0]
    """
    h, w = shape
    if camera is None:
        return np.broadcast_to(np.array([0.0, 0.0, 1.0]), (h, w, 3))
    rr, cc = np.mgrid[:h, :w].astype(np.float64)
    return -pixel_rays(rr, cc, camera)
