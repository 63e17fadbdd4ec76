"""Integration under a pinhole camera: log-depth, its least-squares and bilateral forms, back-projection."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from photostereo.conventions import check_array, check_field_of_view
from photostereo.errors import PhotostereoError
from photostereo.integrate._common import (
    IntegrationResult, _check_inputs, _component_means, _Grid, _grid, _retimed, _to_image, height_range,
)
from photostereo.integrate.bilateral import (
    _bilateral_irls, _bilateral_result, _check_bilateral_options, _grazing_scale,
)
from photostereo.integrate.lsq import LSQ_RTOL, integrate_gradients_lsq

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "PERSPECTIVE_GRAZING_COS", "PERSPECTIVE_WEIGHTS_FROM", "PERSPECTIVE_TOL",
    "PERSPECTIVE_STEP_REDUCTION", "PERSPECTIVE_REBUILD_EVERY", "MEAN_DEPTH_RANGE",
    "check_camera_matrix", "check_mean_depth", "log_depth_gradients", "integrate_perspective",
    "integrate_perspective_bilateral", "backproject", "camera_frame_height"
]


PERSPECTIVE_GRAZING_COS = 1.0
"""Default ``grazing_cos`` of :func:`integrate_perspective_bilateral`: every pixel's
equations weigh ``cos^2`` (normal against viewing ray), Cao et al.'s form; see
:data:`PERSPECTIVE_WEIGHTS_FROM`."""

PERSPECTIVE_WEIGHTS_FROM = "differences"
"""Default ``weights_from`` of :func:`integrate_perspective_bilateral`: the sigmoid
compares ``cos`` times the one-sided differences of ``u = fx log(depth)``, Cao et
al.'s form.

Measured on the ground-truth normals and true depth of the nine DiLiGenT objects
(``benchmarks/bench_depth.py``; MADE, the paper's mean depth error after a median
scale, in mm, mean over the nine), with k = 2 and the orthographic stopping rule:
1.75 in this form, 1.65 with the orthographic defaults (weights from misfits,
``grazing_cos`` 0.3), 3.19 from misfits with ``cos^2`` weights, 1.51 from
differences with ``grazing_cos`` 0.5 (at 4.5 times the CPU time). Per object the
forms differ more than the means: this one gave cat 0.09 (0.34 from misfits), cow
0.06 (0.23), bear 0.48 (0.59), buddha 1.67 (0.68). A start from the true depth is
not a fixed point of either form: the errors come from how the reweighting cuts
partial discontinuities (bear's neck, cat's paws), not from the equations.

Where it loses to Cao et al.'s published figures (bear 0.49 against 0.33 mm, cat
0.09 against 0.07) the error on bear is a rigid offset of the head against the
body (-2.7 px of ``u``, about 1 mm). It comes from the chin, an occluding contour
that the weights never cut: the occluded chest pixels drop their equation toward
the chin, but the grazing chin pixels keep theirs (median weight 0.53), since
their sigmoid is flattened by ``cos^2`` and the step across the contour is smaller
than their own steep slope; that slope, extrapolated across the contour, sets the
head's offset. The energy prefers this state to the true depth (bear 145.8
against 178.0 under each one's own weights), so exact steps do not help (bear
0.50, cat 0.09), and bear's MADE of 0.07 after two steps is the path crossing
the truth (the head's offset goes from +6.6 px at the start to -2.7 px). Letting
a pixel's cut remove its neighbour's equation of the pair too won bear and cat
(0.18, 0.07 mm) but lost cow (0.077) and harvest (2.88). These equations and weights
solved as the paper describes (SciPy CG, Jacobi preconditioner, warm start,
relative residual 1e-3 per step, energy rule 1e-4) gave bear 0.40 and cat 0.086,
with each step solved to 1e-6 0.50 and 0.093, as here. None
of these won eight of the nine (each against the published figures, other
settings the defaults): k 1.5 (bear 0.24, cat 0.07, but buddha 1.87 and harvest
2.56; two of nine), 1.75 (two), 1.9 (three), 2.1 (six); a pair weight floor of
1e-2 (three); the sigmoid of the plain differences of ``u`` (two) or of the
misfits times ``cos^2`` (none); 100 steps (six: buddha 0.48 and harvest 1.55,
but cow 0.069)."""

PERSPECTIVE_TOL = 1.5e-4
"""Default ``tol`` of :func:`integrate_perspective_bilateral`, chosen with
:data:`PERSPECTIVE_STEP_REDUCTION` on the nine DiLiGenT objects (MADE in mm, mean
over the nine; CPU time against perspective least squares in the same run, one
core; ``benchmarks/bench_depth.py``; the hierarchy rebuilt every step).

The orthographic 1e-3 stopped buddha and harvest early: the reweighting finds
their discontinuities over 40 to 80 steps (harvest's MADE 6.4 after 5 steps, 2.3
after 30, 1.9 after 60). Step reduction 0.2: tol 1e-3 1.75 mm at 5.8x, 3e-4 1.45
at 8.7x, 1e-4 1.43 at 11.5x; 0.3: 3e-4 1.56 at 6.2x, 2e-4 1.56 at 6.3x; 0.4: 2e-4
1.54 at 7.1x, 1.5e-4 1.49 at 7.0x, 1e-4 1.48 at 7.5x. Most of the spread is
buddha, whose MADE falls from about 1.6 to about 0.9 mm during a stretch of slow
steps that the rule may stop in. A larger k settles sooner (k = 3, tol 5e-4:
1.42 at 6.2x) but then the two planes of the tests lose their jump (per-plane
error 0.042 against least squares' 0.096, 0.005 at k = 2) and cat goes from 0.09
to 0.21 mm."""

PERSPECTIVE_STEP_REDUCTION = 0.4
"""Default ``cg_step_reduction`` of :func:`integrate_perspective_bilateral` (see :data:`PERSPECTIVE_TOL`)."""

PERSPECTIVE_REBUILD_EVERY = 5
"""How often :func:`integrate_perspective_bilateral` builds a new multigrid hierarchy:
every fifth reweighting step; in between, the last hierarchy's coarse levels
precondition the new weights (:meth:`photostereo.integrate._multigrid.PairwiseLaplacian.reweighted`).

With one or two CG iterations per step, building the hierarchy was about 40% of a
step. On the nine DiLiGenT objects (MADE in mm, mean over the nine, and CPU time;
same run, other settings the defaults): every step 1.49 at 5.18 s, every third
1.45 at 4.56 s, every fifth 1.39 at 5.01 s, every tenth 1.51 at 4.41 s. The
staler preconditioner also changes the inexact steps' path: every fifth, buddha
went from 0.97 to 0.56 and harvest from 2.32 to 1.83; every tenth, buddha stopped
at 1.64 again."""


def check_camera_matrix(K, shape: tuple[int, int]) -> np.ndarray:
    """Check a pinhole camera matrix in OpenCV layout against the image size.

    Parameters
    ----------
    K : (3, 3) float
        ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, for pixel centres at
        integer ``(col, row)`` coordinates (OpenCV's convention).
    shape : (H, W)
        The image size the matrix must belong to.

    Returns
    -------
    K : (3, 3) float64

    Raises
    ------
    PhotostereoError
        If K is not of that form, its principal point lies outside the image
        (the matrix of another resolution or an uncropped frame), or its focal
        lengths are too short for a pinhole camera
        (:func:`~photostereo.conventions.check_field_of_view`).

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.integrate import check_camera_matrix
    >>> K = check_camera_matrix([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], (480, 640))
    >>> K.dtype.name
    'float64'
    >>> try:
    ...     check_camera_matrix(np.eye(2), (480, 640))
    ... except PhotostereoError as error:
    ...     print(error)
    K: dimension 0 is 2, expected 3
    """
    K = check_array("K", K, (3, 3), dtype_kind="fiu", finite=True).astype(np.float64)
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
        raise PhotostereoError(f"K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise PhotostereoError(f"K: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    h, w = shape
    cx, cy = K[0, 2], K[1, 2]
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise PhotostereoError(
            f"K: principal point ({cx:g}, {cy:g}) lies outside the {w} x {h} image; "
            "is K for another image size or for the uncropped frame?"
        )
    check_field_of_view(K, shape, "K")
    return K


MEAN_DEPTH_RANGE = (1e-12, 1e12)
"""Mean depths outside this range are refused: depths are float32 (normal numbers
1.2e-38 to 3.4e38), and within it the depths, the back-projected points and their
squares (mesh normals and areas) stay inside that range."""


def check_mean_depth(mean_depth: float, name: str = "mean_depth") -> float:
    """Raise unless ``mean_depth`` is a number within :data:`MEAN_DEPTH_RANGE`; return it as float.

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.integrate import check_mean_depth
    >>> check_mean_depth(1500)
    1500.0
    >>> try:
    ...     check_mean_depth(-1.0)
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    mean_depth: must be a number from 1e-12 to 1e+12 (...), got -1.0
    """
    low, high = MEAN_DEPTH_RANGE
    if not (isinstance(mean_depth, (int, float, np.number)) and low <= mean_depth <= high):
        raise PhotostereoError(f"{name}: must be a number from {low:g} to {high:g} (a float32 depth map holds it "
                               f"without overflow or underflow), got {mean_depth!r}")
    return float(mean_depth)


def _rays(K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) float64: ``K^-1 (col, row, 1)`` per pixel, OpenCV camera frame (z forward)."""
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    pixels = np.stack([cols, rows, np.ones_like(cols)], axis=-1)
    return pixels @ np.linalg.inv(K).T


def _viewing_cosines(m: np.ndarray, rays: np.ndarray, length: np.ndarray, min_cos: float) -> np.ndarray:
    """(H, W) float64: the cosine between each normal and the reversed viewing ray, at least ``min_cos``.

    ``m``: (H, W, 3) normals in OpenCV's camera frame; ``rays``: (H, W, 3) ``K^-1 (u, v, 1)``,
    of length ``length`` (H, W). A visible point's normal faces the camera, so ``m . ray < 0``.
    """
    return np.maximum(-np.einsum("hwc,hwc->hw", m, rays) / length, min_cos)


def log_depth_gradients(normals: np.ndarray, K: np.ndarray, min_cos: float = 1e-3):
    """Gradients of log-depth along +col and +row under a pinhole camera.

    A surface point is ``d K^-1 (u, v, 1)`` (d: depth along the optical axis); its
    tangents ``d(point)/du`` and ``d(point)/dv`` are orthogonal to the normal, which
    gives ``d log d / du = -(m . K^-1 e_1) / (m . K^-1 (u, v, 1))`` (likewise ``v``,
    ``e_2``) with ``m`` the normal in OpenCV's camera frame, ``(n_x, -n_y, -n_z)``.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in photostereo's camera frame (x right, y up, z toward the camera).
    K : (3, 3) float
        Checked camera matrix.
    min_cos : float
        The cosine between normal and viewing ray is clipped to at least this, so
        grazing normals give large but finite slopes.

    Returns
    -------
    g_col, g_row : (H, W) float64

    References
    ----------
    .. [1] Cao, X., Santo, H., Shi, B., Okura, F., & Matsushita, Y. (2022). Bilateral
           normal integration. European Conference on Computer Vision (ECCV 2022).
    .. [2] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import numpy as np
    >>> K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    >>> normals = np.zeros((32, 32, 3)); normals[..., 2] = 1.0  # a fronto-parallel plane
    >>> mask = np.ones((32, 32), bool)
    >>> from photostereo.integrate import log_depth_gradients
    >>> g_col, g_row = log_depth_gradients(normals, K)
    >>> round(float(np.abs(g_col).max()), 6), round(float(np.abs(g_row).max()), 6)
    (0.0, 0.0)
    """
    m = np.asarray(normals, dtype=np.float64) * np.array([1.0, -1.0, -1.0])
    rays = _rays(K, normals.shape[:2])
    length = np.linalg.norm(rays, axis=-1)
    facing = -_viewing_cosines(m, rays, length, min_cos) * length
    k_inv = np.linalg.inv(K)
    g_col = -(m @ k_inv[:, 0]) / facing
    g_row = -(m @ k_inv[:, 1]) / facing
    return g_col, g_row


def _faces_camera(normals: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) bool: the normal (camera frame) has a negative component along its pixel's ray (OpenCV frame)."""
    m = normals * np.array([1.0, -1.0, -1.0])
    return np.einsum("hwc,hwc->hw", m, _rays(K, normals.shape[:2])) < 0


def integrate_perspective(
    normals: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    *,
    mean_depth: float | None = None,
    rtol: float = LSQ_RTOL,
    maxiter: int | None = None,
    min_cos: float = 1e-3,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, IntegrationResult]:
    """Depth under a pinhole camera: masked least squares on log-depth.

    Integrates the log-depth gradients of :func:`log_depth_gradients` with
    :func:`integrate_gradients_lsq` (free boundary, multigrid CG) and exponentiates.
    Normals fix the shape only up to scale, which ``mean_depth`` sets.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in the camera frame (x right, y up, z toward the camera).
    mask : (H, W) bool
    K : (3, 3) float
        Camera matrix in OpenCV layout for this image (see :func:`check_camera_matrix`).
    mean_depth : float, optional
        Mean depth over each connected component of the mask, in the units wanted
        for the output. Default ``fx``: there, one pixel spans about one unit, like
        the pixel units of the orthographic heights. Within :data:`MEAN_DEPTH_RANGE`.
    rtol, maxiter, progress
        See :func:`integrate_gradients_lsq`.
    min_cos : float
        See :func:`log_depth_gradients`.

    Returns
    -------
    depth : (H, W) float32
        Distance along the optical axis (> 0), NaN outside the mask and where the
        normal faces away from its pixel's ray (``result.facing_away``). Camera-frame
        points follow from :func:`backproject`.
    result : IntegrationResult
        ``method`` is ``"perspective"``; ``residual`` is in log-depth per pixel.

    References
    ----------
    .. [1] Cao, X., Santo, H., Shi, B., Okura, F., & Matsushita, Y. (2022). Bilateral
           normal integration. European Conference on Computer Vision (ECCV 2022).
    .. [2] Queau, Y., Durou, J.-D., & Aujol, J.-F. (2018). Normal integration: a survey.
           Journal of Mathematical Imaging and Vision, 60(4), 576-593.
    .. [3] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import numpy as np
    >>> K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    >>> normals = np.zeros((32, 32, 3)); normals[..., 2] = 1.0  # a fronto-parallel plane
    >>> mask = np.ones((32, 32), bool)
    >>> from photostereo.integrate import integrate_perspective
    >>> depth, result = integrate_perspective(normals, mask, K, mean_depth=100.0)
    >>> round(float(np.nanmin(depth)), 3), round(float(np.nanmax(depth)), 3)
    (100.0, 100.0)
    """
    start = time.perf_counter()
    normals, mask, away, K, mean_depth = _checked_perspective_inputs(normals, mask, K, mean_depth)
    g_col, g_row = log_depth_gradients(np.where(mask[..., None], normals, 0.0), K, min_cos)
    # integrate_gradients_lsq takes d/dx (x = +col) and d/dy (y = -row).
    log_depth, lsq = integrate_gradients_lsq(g_col, -g_row, mask, rtol=rtol, maxiter=maxiter, progress=progress)
    depth = _to_image(_depth_of_log_depth(log_depth[mask].astype(np.float64), _grid(mask), mean_depth), mask)
    return depth, _retimed(lsq, start, method="perspective", facing_away=away, height_range=height_range(depth),
                           extras={"mean_depth": mean_depth})


def _checked_perspective_inputs(normals, mask, K, mean_depth):
    """The checks both perspective integrators start with.

    Normals and mask as :func:`_check_inputs` checks them, except that under a
    pinhole camera a normal faces away when it does not face its pixel's ray; the
    camera matrix for the image's size (checked once); the mean depth.

    Returns
    -------
    normals, mask, away, K, mean_depth
    """
    camera = []

    def faces_camera(n):
        camera.append(check_camera_matrix(K, n.shape[:2]))
        return _faces_camera(n, camera[0])

    normals, mask, away = _check_inputs(normals, mask, facing=faces_camera)
    return normals, mask, away, camera[0], _checked_mean_depth(mean_depth, camera[0])


def _checked_mean_depth(mean_depth, K: np.ndarray) -> float:
    """``mean_depth`` checked (:func:`check_mean_depth`), or ``fx`` when None."""
    if mean_depth is None:
        return check_mean_depth(K[0, 0], "mean_depth (default: fx)")
    return check_mean_depth(mean_depth)


def _depth_of_log_depth(log_depth: np.ndarray, grid: _Grid, mean_depth: float) -> np.ndarray:
    """(N,) float64 depth of the mask pixels' log-depth ((N,), raster order), ``mean_depth`` per component."""
    # Shift first: exp of a large log-depth would overflow before the rescaling.
    depth = np.exp(log_depth - _component_means(log_depth, grid))
    return depth * (mean_depth / _component_means(depth, grid))


def integrate_perspective_bilateral(
    normals: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    *,
    mean_depth: float | None = None,
    k: float = 2.0,
    max_iter: int = 150,
    tol: float = PERSPECTIVE_TOL,
    cg_rtol: float = 1e-6,
    final_rtol: float = 1e-4,
    cg_maxiter: int | None = 20,
    cg_step_reduction: float = PERSPECTIVE_STEP_REDUCTION,
    min_cos: float = 1e-3,
    grazing_cos: float = PERSPECTIVE_GRAZING_COS,
    weights_from: str = PERSPECTIVE_WEIGHTS_FROM,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, IntegrationResult]:
    """Discontinuity-preserving depth under a pinhole camera: :func:`integrate_bilateral` on log-depth.

    The unknown is ``u = fx log(depth)``, whose one-sided differences are the
    gradients of :func:`log_depth_gradients` times ``fx``. Log-depth makes the
    equations linear (Cao et al. 2022 do the same); the factor ``fx`` makes a
    difference of ``u`` between neighbours the depth step in units of the pixel's
    footprint on the surface (``depth / fx``), so that ``k`` means what it means
    for the orthographic heights in pixels, whatever the scene's distance or units.
    The one-sided equations and the reweighting are those of
    :func:`integrate_bilateral`, with the cosine between normal and viewing ray in
    place of ``n_z``; but by default in the paper's form, which measured closer to
    the true depth here (:data:`PERSPECTIVE_WEIGHTS_FROM`): every pixel's equations
    weigh ``cos^2``, and the sigmoid compares ``cos`` times the one-sided
    differences of ``u``, not the misfits. ``exp(u / fx)``, scaled to
    ``mean_depth`` per connected component, is the depth.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in the camera frame (x right, y up, z toward the camera).
    mask : (H, W) bool
    K : (3, 3) float
        Camera matrix in OpenCV layout for this image (see :func:`check_camera_matrix`).
    mean_depth : float, optional
        See :func:`integrate_perspective`.
    k, max_iter, tol, cg_rtol, final_rtol, cg_maxiter, cg_step_reduction
        See :func:`integrate_bilateral`; ``k`` in 1 / pixel^2 of ``u``; defaults
        :data:`PERSPECTIVE_TOL` and :data:`PERSPECTIVE_STEP_REDUCTION`.
    min_cos : float
        See :func:`log_depth_gradients`.
    grazing_cos : float
        In [0, 1]: a pixel whose normal makes a cosine below it with the viewing
        ray weighs ``(cos / grazing_cos)^2`` (``grazing_nz`` of
        :func:`integrate_bilateral`; default :data:`PERSPECTIVE_GRAZING_COS`).
    weights_from : str
        ``"differences"`` (default, :data:`PERSPECTIVE_WEIGHTS_FROM`) or
        ``"misfits"``: what the sigmoid compares (see :func:`integrate_bilateral`).
    progress : callable, optional
        See :func:`integrate_bilateral`.

    Returns
    -------
    depth : (H, W) float32
        Distance along the optical axis (> 0), NaN outside the mask.
    result : IntegrationResult
        ``method`` is ``"perspective-bilateral"``; ``weights`` and ``extras`` as for
        :func:`integrate_bilateral`, ``residual`` in units of ``u``.

    References
    ----------
    .. [1] Cao, X., Santo, H., Shi, B., Okura, F., & Matsushita, Y. (2022). Bilateral
           normal integration. European Conference on Computer Vision (ECCV 2022).
    .. [2] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import numpy as np
    >>> K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    >>> normals = np.zeros((32, 32, 3)); normals[..., 2] = 1.0  # a fronto-parallel plane
    >>> mask = np.ones((32, 32), bool)
    >>> from photostereo.integrate import integrate_perspective_bilateral
    >>> depth, result = integrate_perspective_bilateral(normals, mask, K, mean_depth=100.0)
    >>> round(float(np.nanmin(depth)), 3), round(float(np.nanmax(depth)), 3)
    (100.0, 100.0)
    """
    start = time.perf_counter()
    normals, mask, away, K, mean_depth = _checked_perspective_inputs(normals, mask, K, mean_depth)
    _check_bilateral_options(k, max_iter, tol, cg_rtol, final_rtol, cg_step_reduction, cg_maxiter,
                             "grazing_cos", grazing_cos, weights_from)
    grid = _grid(mask)
    crop_normals = np.where(grid.inside[..., None], normals[grid.box], 0.0)
    # The crop's own camera: the principal point moves with the crop's corner.
    crop_K = K.copy()
    crop_K[0, 2] -= grid.box[1].start
    crop_K[1, 2] -= grid.box[0].start
    g_col, g_row = log_depth_gradients(crop_normals, crop_K, min_cos)
    fx = float(K[0, 0])
    # The bilateral machinery takes d/dx (x = +col) and d/dy (y = -row).
    p = np.where(grid.inside, fx * g_col, 0.0)
    q = np.where(grid.inside, -fx * g_row, 0.0)
    rays = _rays(crop_K, grid.inside.shape)
    cosines = _viewing_cosines(crop_normals * np.array([1.0, -1.0, -1.0]), rays, np.linalg.norm(rays, axis=-1),
                               min_cos)
    scale = _grazing_scale(cosines, grid.inside, float(grazing_cos), min_cos)
    run = _bilateral_irls(grid, p, q, scale, None, k, max_iter, tol, cg_rtol, final_rtol, cg_maxiter,
                          cg_step_reduction, weights_from == "differences", PERSPECTIVE_REBUILD_EVERY, progress)
    depth = _to_image(_depth_of_log_depth(run.z[grid.inside] / fx, grid, mean_depth), mask)
    return depth, _bilateral_result(
        "perspective-bilateral", run, grid, mask, start, cg_rtol,
        {"k": k, "tol": tol, "grazing_cos": grazing_cos, "cg_maxiter": cg_maxiter, "weights_from": weights_from,
         "mean_depth": mean_depth},
        away, depth)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points of a depth map.

    Parameters
    ----------
    depth : (H, W) float
        Distance along the optical axis; NaN where unknown.
    K : (3, 3) float
        Camera matrix in OpenCV layout for this image.

    Returns
    -------
    points : (H, W, 3) float32
        In photostereo's camera frame (x right, y up, z toward the camera, camera at
        the origin), so visible points have z = -depth; NaN where depth is NaN.

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.
    .. [2] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.integrate import backproject
    >>> K = np.array([[10.0, 0.0, 1.0], [0.0, 10.0, 1.0], [0.0, 0.0, 1.0]])
    >>> points = backproject(np.full((3, 3), 20.0), K)
    >>> (points[0, 2] + 0.0).tolist(), (points[1, 1] + 0.0).tolist()
    ([2.0, 2.0, -20.0], [0.0, 0.0, -20.0])
    """
    depth = check_array("depth", depth, (None, None), dtype_kind="fiu")
    K = check_camera_matrix(K, depth.shape)
    points = _rays(K, depth.shape) * depth[..., None]
    return (points * np.array([1.0, -1.0, -1.0])).astype(np.float32)


def camera_frame_height(depth: np.ndarray, K: np.ndarray,
                        result: IntegrationResult) -> tuple[np.ndarray, np.ndarray, IntegrationResult]:
    """The points and camera-frame height of a perspective integration, with the result to report.

    The perspective integrators return depth, positive away from the camera; what
    ``reconstruct`` and ``integrate`` write as the height is the points' camera-frame
    ``z = -depth``. The result's ``height_range`` is made that height's, so that a
    report gives the range of the map it describes; the depth's is kept as
    ``extras["depth_range"]``.

    Parameters
    ----------
    depth : (H, W) float
        From :func:`integrate_perspective` or :func:`integrate_perspective_bilateral`.
    K : (3, 3) float
        Its camera matrix.
    result : IntegrationResult
        Its result.

    Returns
    -------
    points : (H, W, 3) float32
        :func:`backproject` of ``depth``.
    height : (H, W) float32
        ``points[..., 2]``: camera-frame z, NaN where the depth is.
    result : IntegrationResult
        ``height_range`` of ``height``, ``extras["depth_range"]`` of ``depth``.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.integrate import camera_frame_height, integrate_perspective
    >>> K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    >>> normals = np.zeros((32, 32, 3)); normals[..., 2] = 1.0  # a fronto-parallel plane
    >>> depth, result = integrate_perspective(normals, np.ones((32, 32), bool), K, mean_depth=100.0)
    >>> points, height, result = camera_frame_height(depth, K, result)
    >>> round(float(np.nanmax(height)), 3), round(result.height_range["max"], 3), result.extras["depth_range"]["max"]
    (-100.0, -100.0, 100.0)
    """
    points = backproject(depth, K)
    height = points[..., 2]
    return points, height, replace(result, height_range=height_range(height),
                                   extras={**result.extras, "depth_range": height_range(depth)})
