"""Masked least-squares integration with a free boundary: multigrid-preconditioned conjugate gradients.

The equations are the trapezoid rule of :mod:`photostereo.integrate` over every
pair of neighbouring mask pixels, optionally weighted by each pixel's confidence.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from photostereo.conventions import check_array, normals_to_gradients
from photostereo.errors import PhotostereoError
from photostereo.integrate._common import (
    IntegrationResult, _check_inputs, _crop_start, _default_maxiter, _grid, _pair_misfits, _pair_targets,
    _retimed, _rms, _solve_pairs, _surface_parts, _to_image, _zero_mean, height_range,
)
from photostereo.integrate._multigrid import GridLaplacian, PairwiseLaplacian

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["LSQ_RTOL", "integrate_gradients_lsq", "integrate_lsq"]


LSQ_RTOL = 1e-8
"""Default relative residual ``||b - A z|| / ||b||`` at which conjugate gradients stops.

On a 612 x 512 full mask this gives height errors near 3e-8 of the height range (the
float32 output's resolution), well below what any normal map resolves, for about
12 multigrid-preconditioned iterations."""


def _harmonic_mean(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``2ab / (a + b)`` elementwise, 0 where both are 0."""
    total = a + b
    return np.divide(2.0 * a * b, total, out=np.zeros_like(total), where=total > 0)


def integrate_gradients_lsq(
    p: np.ndarray,
    q: np.ndarray,
    mask: np.ndarray,
    *,
    rtol: float = LSQ_RTOL,
    maxiter: int | None = None,
    x0: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, IntegrationResult]:
    """Masked least-squares integration of a gradient field with a free boundary.

    Minimises the squared misfit of the trapezoid-rule equations (:mod:`photostereo.integrate`)
    over every pair of neighbouring mask pixels; nothing is assumed at the mask's
    boundary. The normal equations (a graph Laplacian on the mask's bounding box,
    singular by one constant per connected component) are solved by flexible
    conjugate gradients preconditioned with aggregation multigrid on 2 x 2 blocks
    of pixels (:class:`photostereo.integrate._multigrid.GridLaplacian`), stopping when
    ``||b - A z|| <= rtol * ||b||``; each component is then shifted to zero mean.

    Parameters
    ----------
    p, q : (H, W) float
        ``dz/dx`` (x = +col) and ``dz/dy`` (y = -row); only mask pixels are read.
    mask : (H, W) bool
    rtol : float
        Relative residual tolerance of CG (default :data:`LSQ_RTOL`).
    maxiter : int, optional
        CG iteration limit (default: scipy's, 10 N).
    x0 : (H, W) float, optional
        Warm start, e.g. the height of a previous solve; NaN outside the mask is fine.
    weights : (H, W) float, optional
        Confidence of each pixel's gradient, positive and finite on the mask (e.g.
        the inverse standard deviation of its slope, up to a factor). A pair's
        equation weighs the harmonic mean of its two pixels' weights, which is
        inversely proportional to the variance of the mean of two independent
        slopes of those standard deviations. Default: every pair weighs 1.
    progress : callable, optional
        ``progress(done, total)``, called as CG goes: ``done`` out of ``total``
        (:data:`~photostereo.integrate._multigrid.PROGRESS_STEPS`) is the fraction
        of the way to ``rtol`` in log residual; last with ``done == total``.

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask; each connected component has zero mean.
    result : IntegrationResult
        ``residual`` is the unweighted RMS misfit.

    References
    ----------
    .. [1] Queau, Y., Durou, J.-D., & Aujol, J.-F. (2018). Normal integration: a survey.
           Journal of Mathematical Imaging and Vision, 60(4), 576-593.
    .. [2] Hestenes, M. R., & Stiefel, E. (1952). Methods of conjugate gradients for
           solving linear systems. Journal of Research of the National Bureau of
           Standards, 49(6), 409-436.
    .. [3] Notay, Y., & Vassilevski, P. S. (2008). Recursive Krylov-based multigrid
           cycles. Numerical Linear Algebra with Applications, 15(5), 473-487.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.integrate import integrate_gradients_lsq
    >>> rows, cols = np.mgrid[0:16, 0:16]
    >>> p, q = np.full((16, 16), 0.5), np.full((16, 16), -0.25)  # the plane z = 0.5 x - 0.25 y
    >>> mask = (rows - 7.5) ** 2 + (cols - 7.5) ** 2 < 50
    >>> height, result = integrate_gradients_lsq(p, q, mask)
    >>> round(float(height[8, 9] - height[8, 8]), 4), round(float(height[7, 8] - height[8, 8]), 4)
    (0.5, -0.25)
    """
    start = time.perf_counter()
    dims: dict = {}
    mask = check_array("mask", mask, ("H", "W"), dtype_kind="b", dims=dims)
    p = check_array("p", p, ("H", "W"), dtype_kind="fiu", dims=dims).astype(np.float64, copy=False)
    q = check_array("q", q, ("H", "W"), dtype_kind="fiu", dims=dims).astype(np.float64, copy=False)
    if not mask.any():
        raise PhotostereoError("mask: no pixel is set")
    if not (np.all(np.isfinite(p[mask])) and np.all(np.isfinite(q[mask]))):
        raise PhotostereoError("p, q: NaN or infinite values inside the mask")
    if not rtol > 0:
        raise PhotostereoError(f"rtol: must be positive, got {rtol}")
    if weights is not None:
        weights = check_array("weights", weights, ("H", "W"), dtype_kind="fiu", dims=dims).astype(np.float64)
        if not np.all(np.isfinite(weights[mask]) & (weights[mask] > 0)):
            raise PhotostereoError("weights: must be positive and finite inside the mask")
    grid = _grid(mask)
    p, q = p[grid.box], q[grid.box]
    gx, gy = _pair_targets(grid, p, q)
    start_height = None if x0 is None else _crop_start(x0, mask, grid)
    wx, wy = grid.right.astype(np.float64), grid.down.astype(np.float64)
    solver = GridLaplacian
    if weights is not None:
        w = np.where(grid.inside, weights[grid.box], 0.0)
        wx[:, :-1] *= _harmonic_mean(w[:, :-1], w[:, 1:])
        wy[:-1] *= _harmonic_mean(w[:-1], w[1:])
        # Weights that vary by orders of magnitude need aggregates that follow them.
        solver = PairwiseLaplacian
    z, iterations, converged = _solve_pairs(wx, wy, gx, gy, rtol, _default_maxiter(maxiter, grid), start_height,
                                            solver, progress)
    residual = _rms(_pair_misfits(z, grid, gx, gy))
    height = _to_image(_zero_mean(z, grid), mask)
    return height, IntegrationResult(
        method="lsq",
        iterations=iterations,
        residual=residual,
        seconds=time.perf_counter() - start,
        tolerance=rtol,
        converged=converged,
        **_surface_parts(height),
    )


def integrate_lsq(
    normals: np.ndarray,
    mask: np.ndarray,
    *,
    rtol: float = LSQ_RTOL,
    maxiter: int | None = None,
    x0: np.ndarray | None = None,
    min_nz: float = 1e-3,
    weights: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, IntegrationResult]:
    """Masked least-squares integration of a normal map (free boundary, multigrid CG).

    Pixels whose normal faces away (``n_z <= 0``) are left out of the mask (counted
    in ``result.facing_away``, NaN in the height), as in every integrator here.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in the camera frame; finite on the mask.
    mask : (H, W) bool
    rtol, maxiter, x0, weights, progress
        See :func:`integrate_gradients_lsq`.
    min_nz : float
        ``n_z`` is clipped below at this value (grazing normals give large but
        finite slopes).

    Returns
    -------
    height : (H, W) float32
        Pixel units along +z, NaN outside the mask, zero mean per connected component.
    result : IntegrationResult

    References
    ----------
    .. [1] Queau, Y., Durou, J.-D., & Aujol, J.-F. (2018). Normal integration: a survey.
           Journal of Mathematical Imaging and Vision, 60(4), 576-593.
    .. [2] Hestenes, M. R., & Stiefel, E. (1952). Methods of conjugate gradients for
           solving linear systems. Journal of Research of the National Bureau of
           Standards, 49(6), 409-436.
    .. [3] Notay, Y., & Vassilevski, P. S. (2008). Recursive Krylov-based multigrid
           cycles. Numerical Linear Algebra with Applications, 15(5), 473-487.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> surface = synthetic.bumps((32, 32), count=4, amplitude=3.0, width=5.0)
    >>> def rms_error(height):  # against the true height, both with zero mean
    ...     error = (height - surface.height)[surface.mask]
    ...     return round(float(np.sqrt(np.mean((error - error.mean()) ** 2))), 3)
    >>> from photostereo.integrate import integrate_lsq
    >>> height, result = integrate_lsq(surface.normals, surface.mask)
    >>> rms_error(height), result.converged
    (0.004, True)
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask)
    p, q = normals_to_gradients(normals, min_nz=min_nz)
    height, result = integrate_gradients_lsq(p, q, mask, rtol=rtol, maxiter=maxiter, x0=x0, weights=weights,
                                             progress=progress)
    return height, _retimed(result, start, facing_away=away, height_range=height_range(height))
