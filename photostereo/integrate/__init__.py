"""Normal integration: from a normal map to a height map (or a depth map).

Every method takes normals ``(H, W, 3)`` in the camera frame of
:mod:`photostereo.conventions` and a mask ``(H, W)`` bool, and returns a height
``(H, W) float32`` in pixel units along +z (toward the camera), NaN outside the
mask, together with an :class:`IntegrationResult`.

Discretisation (shared by ``lsq``, ``dct`` and the reference in the tests): one
equation per pair of 4-neighbouring pixels, the difference of their heights equals
the mean of their two gradients (the trapezoid rule),

* horizontal pair ``(r, c), (r, c+1)``: ``z[r, c+1] - z[r, c] = (p[r, c] + p[r, c+1]) / 2``,
* vertical pair ``(r, c), (r+1, c)``: ``z[r+1, c] - z[r, c] = -(q[r, c] + q[r+1, c]) / 2``
  (row + 1 is y - 1 because y is up),

with ``p = dz/dx = -n_x/n_z`` and ``q = dz/dy = -n_y/n_z``. The normals carry no
information about a constant offset: ``lsq`` and ``bilateral`` return each
4-connected component of the mask with zero mean height (the perspective methods at
the mean depth), ``dct`` and ``fc`` the whole mask with zero mean, its components
joined by the flat ground of the bounding box. Either way the components' offsets
are arbitrary; ``IntegrationResult.components`` counts them.

Every method leaves out of the mask the pixels whose normal faces away from the
camera (``n_z <= 0``): no visible surface has such a normal, and its slope,
clipped, would be integrated as a needle hundreds of pixels high. They are counted
in ``IntegrationResult.facing_away`` and their height is NaN.

The methods live one per module: :mod:`~photostereo.integrate.lsq` (masked least
squares), :mod:`~photostereo.integrate.fourier` (DCT Poisson and Frankot-Chellappa
on the bounding box), :mod:`~photostereo.integrate.bilateral` (discontinuities),
:mod:`~photostereo.integrate.perspective` (pinhole camera), with their multigrid
solvers in :mod:`photostereo.integrate._multigrid`; this module dispatches.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable

import numpy as np

from photostereo.conventions import check_keywords, check_option, check_type
from photostereo.errors import PhotostereoError
from photostereo.integrate._common import COMPONENT_PIXELS_LISTED, IntegrationResult, height_range
from photostereo.integrate.bilateral import (
    BILATERAL_GRAZING_NZ, BILATERAL_STEP_REDUCTION, BILATERAL_TOL, BILATERAL_WEIGHT_FLOOR, BILATERAL_WEIGHTS_FROM,
    integrate_bilateral,
)
from photostereo.integrate.fourier import frankot_chellappa, integrate_dct, integrate_fc, poisson_dct
from photostereo.integrate.lsq import LSQ_RTOL, integrate_gradients_lsq, integrate_lsq
from photostereo.integrate.perspective import (
    MEAN_DEPTH_RANGE, PERSPECTIVE_GRAZING_COS, PERSPECTIVE_REBUILD_EVERY, PERSPECTIVE_STEP_REDUCTION, PERSPECTIVE_TOL,
    PERSPECTIVE_WEIGHTS_FROM, backproject, camera_frame_height, check_camera_matrix, check_mean_depth,
    integrate_perspective, integrate_perspective_bilateral, log_depth_gradients,
)

METHODS = ("lsq", "dct", "fc", "bilateral")
"""The orthographic integrators accepted by :func:`integrate`."""

PERSPECTIVE_METHODS = ("lsq", "bilateral")
"""The integrators :func:`integrate` offers for a pinhole camera (with ``K``)."""

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "METHODS", "PERSPECTIVE_METHODS", "IntegrationResult", "COMPONENT_PIXELS_LISTED", "integrate", "height_range",
    "LSQ_RTOL", "integrate_gradients_lsq", "integrate_lsq",
    "poisson_dct", "integrate_dct", "frankot_chellappa", "integrate_fc",
    "BILATERAL_TOL", "BILATERAL_STEP_REDUCTION", "BILATERAL_GRAZING_NZ", "BILATERAL_WEIGHT_FLOOR",
    "BILATERAL_WEIGHTS_FROM", "integrate_bilateral",
    "PERSPECTIVE_GRAZING_COS", "PERSPECTIVE_WEIGHTS_FROM", "PERSPECTIVE_TOL", "PERSPECTIVE_STEP_REDUCTION",
    "PERSPECTIVE_REBUILD_EVERY", "MEAN_DEPTH_RANGE", "check_camera_matrix", "check_mean_depth",
    "check_integrate_options",
    "log_depth_gradients", "integrate_perspective", "integrate_perspective_bilateral", "backproject",
    "camera_frame_height",
]


def integrate(
    normals: np.ndarray, mask: np.ndarray, method: str = "lsq", *, K: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None, **options
) -> tuple[np.ndarray, IntegrationResult]:
    """Integrate a normal map with one of :data:`METHODS` (orthographic camera, or pinhole with ``K``).

    Parameters
    ----------
    normals : (H, W, 3) float
        Normals in the camera frame, finite on the mask; vectors not of unit length
        (more than :data:`~photostereo.conventions.UNIT_TOLERANCE` off) are normalised.
    mask : (H, W) bool
    method : str
        ``"lsq"`` (:func:`integrate_lsq`), ``"dct"`` (:func:`integrate_dct`),
        ``"fc"`` (:func:`integrate_fc`) or ``"bilateral"`` (:func:`integrate_bilateral`);
        with ``K`` one of :data:`PERSPECTIVE_METHODS`: ``"lsq"``
        (:func:`integrate_perspective`) or ``"bilateral"``
        (:func:`integrate_perspective_bilateral`).
    K : (3, 3) float, optional
        Camera matrix of a pinhole camera (see :func:`check_camera_matrix`).
    progress : callable, optional
        ``progress(done, total)``, called as the integrator goes (``lsq``: the
        solve's progress in log residual; ``bilateral``: each reweighting step out
        of ``max_iter + 2``; ``dct`` and ``fc``, one transform: once at the end),
        last with ``done == total``. It only reports: a progress bar, a log line.
    **options
        Passed to the method's function; an option it does not take, or an
        integer or number option of another type, is an error.

    Returns
    -------
    height : (H, W) float32
        Pixel units along +z, NaN outside the mask; with ``K``, the depth along the
        optical axis instead.
    result : IntegrationResult

    Raises
    ------
    PhotostereoError
        Naming the argument or option that is wrong.

    References
    ----------
    .. [1] Queau, Y., Durou, J.-D., & Aujol, J.-F. (2018). Normal integration: a survey.
           Journal of Mathematical Imaging and Vision, 60(4), 576-593.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> surface = synthetic.bumps((32, 32), count=4, amplitude=3.0, width=5.0)
    >>> def rms_error(height):  # against the true height, both with zero mean
    ...     error = (height - surface.height)[surface.mask]
    ...     return round(float(np.sqrt(np.mean((error - error.mean()) ** 2))), 3)
    >>> from photostereo.integrate import integrate
    >>> for method in ("lsq", "dct", "fc", "bilateral"):
    ...     height, result = integrate(surface.normals, surface.mask, method=method)
    ...     print(method, rms_error(height), result.converged)
    lsq 0.004 True
    dct 0.004 True
    fc 0.146 True
    bilateral 0.004 True

    ``progress`` hears the solve's steps: ``lsq``'s fraction of the way to ``rtol`` out
    of 100, one call for a transform.

    >>> for method in ("lsq", "dct"):
    ...     calls = []
    ...     _ = integrate(surface.normals, surface.mask, method=method,
    ...                   progress=lambda done, total: calls.append((done, total)))
    ...     print(method, len(calls) > 1, calls[-1])
    lsq True (100, 100)
    dct False (1, 1)
    """
    check_type("progress", progress, Callable, "a callable progress(done, total)", optional=True)
    function = _checked_method(method, K is not None, options)
    if K is not None:
        return function(normals, mask, K, progress=progress, **options)
    if method in ("dct", "fc"):
        height, result = function(normals, mask, **options)
        if progress is not None:
            progress(1, 1)
        return height, result
    return function(normals, mask, progress=progress, **options)


def check_integrate_options(method: str, options: dict | None = None, shape: tuple[int, int] | None = None) -> None:
    """Check :func:`integrate`'s ``method`` and its ``options`` (``K`` among them) without integrating.

    For a caller with work to do before the integration (:func:`photostereo.pipeline.reconstruct`'s
    estimation), so that a wrong option is named before that work.

    Parameters
    ----------
    method : str
        One of :data:`METHODS` (with ``K``, of :data:`PERSPECTIVE_METHODS`).
    options : dict, optional
        Keyword arguments of :func:`integrate` (``K``, ``progress`` and the method's options).
    shape : (int, int), optional
        The (H, W) of the normals to come, against which ``K`` is checked
        (:func:`check_camera_matrix`); ``mean_depth`` is checked by :func:`check_mean_depth`.

    Raises
    ------
    PhotostereoError
        Naming the first wrong one, as :func:`integrate` would.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.integrate import check_integrate_options
    >>> check_integrate_options("bilateral", {"k": 2.0})
    >>> try:
    ...     check_integrate_options("lsq", {"k": 2.0})
    ... except PhotostereoError as error:
    ...     print(str(error).split(" (")[0])
    k: not an option of method 'lsq'
    """
    options = dict(options or {})
    K, progress = options.pop("K", None), options.pop("progress", None)
    check_type("progress", progress, Callable, "a callable progress(done, total)", optional=True)
    _checked_method(method, K is not None, options)
    if K is not None and shape is not None:
        check_camera_matrix(K, shape)
    if options.get("mean_depth") is not None:
        check_mean_depth(options["mean_depth"])


def _checked_method(method: str, perspective: bool, options: dict):
    """The function of ``method`` (of a pinhole camera where ``perspective``), its ``options`` checked."""
    if perspective:
        functions = {"lsq": integrate_perspective, "bilateral": integrate_perspective_bilateral}
        if method not in functions:
            raise PhotostereoError(f"method: {method!r} with a camera matrix K is not one of "
                                   f"{', '.join(PERSPECTIVE_METHODS)}")
        check_keywords(options, functions[method], f"method {method!r} with K")
        return functions[method]
    functions = {"lsq": integrate_lsq, "dct": integrate_dct, "fc": integrate_fc,
                 "bilateral": integrate_bilateral}
    function = functions[check_option("method", method, METHODS)]
    check_keywords(options, function, f"method {method!r}")
    return function


class _CallableModule(types.ModuleType):
    """This module's type: calling the module calls :func:`integrate`.

    ``photostereo.integrate`` names both the function of the curated API and this
    module; a callable module lets both readings work, whatever has been imported
    (``ps.integrate(normals, mask)`` and ``import photostereo.integrate as m;
    m.integrate_lsq(...)``).
    """

    def __call__(self, normals, mask, method: str = "lsq", **options):
        return integrate(normals, mask, method=method, **options)


sys.modules[__name__].__class__ = _CallableModule
