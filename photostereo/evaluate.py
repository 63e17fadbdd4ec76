"""Accuracy figures: angular error of normal maps, with the DiLiGenT protocol."""

from __future__ import annotations

import numpy as np

from photostereo.conventions import check_array

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["angular_error", "error_statistics", "evaluate_normals", "missing_normals", "check_ground_truth_facing",
           "mirrored_frame_hint", "error_map_rgb"]


THRESHOLDS_DEG = (11.25, 30.0, 45.0)

MIRRORS = (("n_x", (-1.0, 1.0, 1.0)), ("n_y", (1.0, -1.0, 1.0)), ("n_x and n_y", (-1.0, -1.0, 1.0)),
           ("n_z", (1.0, 1.0, -1.0)), ("n_y and n_z", (1.0, -1.0, -1.0)), ("n_x and n_z", (-1.0, 1.0, -1.0)),
           ("n_x, n_y and n_z", (-1.0, -1.0, -1.0)))
"""The other frames normals are commonly saved in: x to the left, y down (image rows), both (a
half turn about the view), and each of these with z away from the camera (OpenCV's camera
frame: y down, z away; all three: inward normals), each as the components it negates."""

MIRROR_RATIO = 0.5
"""A mirrored estimate whose mean error is below this fraction of the estimate's own is
reported: an estimate in the right frame is far worse mirrored (a sphere: 0 deg against
about 50), and one that is poor either way stays near its own figure."""


def angular_error(normals: np.ndarray, normals_gt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-pixel angle between estimated and ground-truth normals.

    Follows the DiLiGenT protocol, the angle ``acos(n_gt . n_est)`` over the mask
    (computed as ``atan2(|n_gt x n_est|, n_gt . n_est)``, equal for unit vectors). Zero-length ground-truth normals and missing estimates inside the
    mask score 90 degrees, so invalid pixels are never silently dropped; a vector with
    any NaN or infinite component (estimate or ground truth) counts as zero-length.

    Parameters
    ----------
    normals : (H, W, 3) float
    normals_gt : (H, W, 3) float
    mask : (H, W) bool

    Returns
    -------
    error : (H, W) float64
        Degrees, NaN outside the mask.

    References
    ----------
    .. [1] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.evaluate import angular_error
    >>> truth = np.zeros((1, 3, 3)); truth[..., 2] = 1.0
    >>> estimate = truth.copy(); estimate[0, 1] = [np.sin(0.1), 0.0, np.cos(0.1)]; estimate[0, 2] = np.nan
    >>> np.round(angular_error(estimate, truth, np.ones((1, 3), bool)), 3).tolist()
    [[0.0, 5.73, 90.0]]
    """
    dims: dict = {}
    normals = check_array("normals", normals, ("H", "W", 3), dtype_kind="f", dims=dims)
    normals_gt = check_array("normals_gt", normals_gt, ("H", "W", 3), dtype_kind="f", dims=dims)
    mask = check_array("mask", mask, ("H", "W"), dtype_kind="b", dims=dims)
    degenerate = _no_direction(normals) | _no_direction(normals_gt)
    # Zeroed, a vector without a direction gives a finite angle, replaced by 90 below.
    est = np.where(degenerate[..., None], 0.0, normals.astype(np.float64))
    gt = np.where(degenerate[..., None], 0.0, normals_gt.astype(np.float64))
    # atan2(|a x b|, a . b) is the same angle as acos(a . b) for unit vectors but
    # stays accurate near 0 deg for float32 inputs, whose norms are off by ~1e-7.
    cross = np.linalg.norm(np.cross(est, gt), axis=-1)
    err = np.degrees(np.arctan2(cross, np.sum(est * gt, axis=-1)))
    err[degenerate] = 90.0
    return np.where(mask, err, np.nan)


def error_statistics(errors_deg: np.ndarray) -> dict:
    """Mean, median and threshold fractions of angular errors (degrees, NaN ignored).

    Returns
    -------
    stats : dict
        ``mean``, ``median``, ``under_11.25``, ``under_30``, ``under_45``
        (fractions in [0, 1]) and ``pixels``.

    References
    ----------
    .. [1] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.evaluate import error_statistics
    >>> stats = error_statistics(np.array([1.0, 5.0, 20.0, 40.0, np.nan]))
    >>> stats["mean"], stats["median"], stats["under_11.25"], stats["pixels"]
    (16.5, 12.5, 0.5, 4)
    """
    e = np.asarray(errors_deg, dtype=np.float64)
    e = e[np.isfinite(e)]
    stats = {"mean": float(e.mean()) if e.size else float("nan"),
             "median": float(np.median(e)) if e.size else float("nan"), "pixels": int(e.size)}
    for t in THRESHOLDS_DEG:
        stats[f"under_{t:g}"] = float((e < t).mean()) if e.size else float("nan")
    return stats


def evaluate_normals(normals: np.ndarray, normals_gt: np.ndarray, mask: np.ndarray) -> dict:
    """:func:`error_statistics` of :func:`angular_error`.

    References
    ----------
    .. [1] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.grid_lights(4, 3), albedo=0.6)
    >>> stack = scene.to_stack()
    >>> from photostereo.estimate import estimate_normals
    >>> from photostereo.evaluate import evaluate_normals
    >>> est = estimate_normals(stack, "lambertian-robust")
    >>> round(evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"], 2)
    0.0
    """
    return error_statistics(angular_error(normals, normals_gt, mask))


def missing_normals(normals: np.ndarray, mask: np.ndarray) -> int:
    """How many pixels of ``mask`` have no normal (zero length, or a NaN or infinite component): :func:`angular_error`
    scores each 90 degrees, so a figure that counts them should say how many there are.

    Parameters
    ----------
    normals : (H, W, 3) float
    mask : (H, W) bool

    References
    ----------
    .. [1] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.evaluate import missing_normals
    >>> normals = np.zeros((1, 3, 3)); normals[0, 0] = [0.0, 0.0, 1.0]; normals[0, 1] = np.nan
    >>> missing_normals(normals, np.ones((1, 3), bool))
    2
    """
    dims: dict = {}
    normals = check_array("normals", normals, ("H", "W", 3), dtype_kind="f", dims=dims)
    mask = check_array("mask", mask, ("H", "W"), dtype_kind="b", dims=dims)
    return int(_no_direction(normals[mask]).sum())


def check_ground_truth_facing(normals_gt: np.ndarray, mask: np.ndarray, name: str) -> None:
    """Refuse ground truth whose normals mostly point away from the camera (n_z < 0).

    In the camera frame of this package z points toward the camera, so the normals of what
    a camera sees face it: DiLiGenT's ground truth has at most 0.93% of its normals below
    n_z = 0 (goblet: 244 of 26193, at grazing angles). A map with most of them below is in a
    frame whose z points away, and every angular error read against it would be its
    supplement (180 deg for a perfect estimate), so it is an error, not a figure.

    Parameters
    ----------
    normals_gt : (H, W, 3) float
    mask : (H, W) bool
    name : str
        The ground truth's file, for the message.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.evaluate import check_ground_truth_facing
    >>> truth = np.zeros((1, 2, 3)); truth[..., 2] = -1.0
    >>> try:
    ...     check_ground_truth_facing(truth, np.ones((1, 2), bool), "Normal_gt.mat")
    ... except PhotostereoError as error:
    ...     print(str(error).split(";")[0])
    Normal_gt.mat: 2 of the 2 ground-truth normals in the mask point away from the camera (n_z < 0)
    """
    from photostereo.errors import PhotostereoError

    inside = np.asarray(normals_gt)[mask]
    directed = inside[~_no_direction(inside)]
    away = int((directed[:, 2] < 0).sum())
    if away > directed.shape[0] / 2:
        raise PhotostereoError(f"{name}: {away} of the {directed.shape[0]} ground-truth normals in the mask point away "
                               "from the camera (n_z < 0); z points toward the camera here (README, \"Notation and "
                               "conventions\"): negate the normals, or convert them from their frame")


def mirrored_frame_hint(normals: np.ndarray, normals_gt: np.ndarray, mask: np.ndarray,
                        what: str = "the normals") -> str | None:
    """Say so when the estimate fits the ground truth far better in a mirrored frame.

    The figures themselves are never changed: a normal map saved with y down (or x to the
    left) is scored as given, and this says which components, negated, would score how much
    better (:data:`MIRRORS`, :data:`MIRROR_RATIO`), so that a frame mix-up is not read as the
    method's error.

    Parameters
    ----------
    normals : (H, W, 3) float
    normals_gt : (H, W, 3) float
    mask : (H, W) bool
    what : str
        What the normals are, for the message (e.g. ``"oren-nayar's normals"``).

    Returns
    -------
    hint : str or None
        One line for a warning, or None when no mirror scores below ``MIRROR_RATIO`` of the
        mean error as given.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.evaluate import mirrored_frame_hint
    >>> truth = np.zeros((1, 2, 3)); truth[0, 0] = [0.0, 0.6, 0.8]; truth[0, 1] = [0.6, 0.0, 0.8]
    >>> print(mirrored_frame_hint(truth, truth, np.ones((1, 2), bool)))
    None
    >>> mirrored_frame_hint(truth * [1, -1, 1], truth, np.ones((1, 2), bool)).split(":")[0]
    'the normals agree with the ground truth far better with n_y negated (mean 0.00 deg against 36.87 deg)'
    """
    given = evaluate_normals(normals, normals_gt, mask)["mean"]
    means = {axis: evaluate_normals(normals * np.asarray(signs, normals.dtype), normals_gt, mask)["mean"]
             for axis, signs in MIRRORS}
    axis = min(means, key=means.get)
    if not means[axis] < MIRROR_RATIO * given:
        return None
    return (f"{what} agree with the ground truth far better with {axis} negated (mean {means[axis]:.2f} deg "
            f"against {given:.2f} deg): is one of them saved in another frame? Here x points right, y up, "
            "toward row 0, and z toward the camera (README, \"Notation and conventions\"); the figures are as "
            "given")


def _no_direction(vectors: np.ndarray) -> np.ndarray:
    """(..., 3) vectors to (...) bool: True where a vector has no direction, zero length or
    a NaN or infinite component (zeroing only the NaN of ``[nan, 0, 1]`` would score it as
    ``(0, 0, 1)``, a normal the estimate never gave)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    finite = np.isfinite(vectors).all(axis=-1)
    lengths = np.linalg.norm(np.where(finite[..., None], vectors, 0.0), axis=-1)
    return ~finite | (lengths < 1e-6)


def error_map_rgb(error_deg: np.ndarray, max_deg: float = 45.0) -> np.ndarray:
    """Colour an angular-error map (viridis-like via OpenCV's colormap).

    Parameters
    ----------
    error_deg : (H, W) float
        NaN outside the mask (drawn black).
    max_deg : float
        The error mapped to the top of the scale.

    Returns
    -------
    rgb : (H, W, 3) uint8

    References
    ----------
    .. [1] The colour map is OpenCV's COLORMAP_VIRIDIS (cv2.applyColorMap).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.evaluate import error_map_rgb
    >>> rgb = error_map_rgb(np.array([[0.0, 45.0, np.nan]]))
    >>> rgb.shape, rgb.dtype.name, rgb[0, 2].tolist()
    ((1, 3, 3), 'uint8', [0, 0, 0])
    """
    import cv2

    e = np.asarray(error_deg, dtype=np.float64)
    scaled = np.clip(np.nan_to_num(e, nan=0.0) / max_deg, 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    bgr[~np.isfinite(e)] = 0
    return bgr[:, :, ::-1].copy()
