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
information about a constant offset, so each connected component of the mask is
returned with zero mean height.

Every method leaves out of the mask the pixels whose normal faces away from the
camera (``n_z <= 0``): no visible surface has such a normal, and its slope,
clipped, would be integrated as a needle hundreds of pixels high. They are counted
in ``IntegrationResult.facing_away`` and their height is NaN.
"""

from __future__ import annotations

import sys
import time
import types
from dataclasses import dataclass, field, replace

import numba
import numpy as np
from scipy import ndimage

from photostereo._multigrid import GridLaplacian, PairwiseLaplacian
from photostereo.conventions import (
    check_array, check_field_of_view, check_keywords, check_option, normals_to_gradients,
)
from photostereo.errors import PhotostereoError

METHODS = ("lsq", "dct", "fc", "bilateral")
"""The orthographic integrators accepted by :func:`integrate`."""

PERSPECTIVE_METHODS = ("lsq", "bilateral")
"""The integrators :func:`integrate` offers for a pinhole camera (with ``K``)."""

LSQ_RTOL = 1e-8
"""Default relative residual ``||b - A z|| / ||b||`` at which conjugate gradients stops.

On a 612 x 512 full mask this gives height errors near 3e-8 of the height range (the
float32 output's resolution), well below what any normal map resolves, for about
12 multigrid-preconditioned iterations."""


@dataclass(frozen=True)
class IntegrationResult:
    """What an integrator did.

    Attributes
    ----------
    method : str
        ``"lsq"``, ``"dct"``, ``"fc"``, ``"bilateral"`` or ``"perspective"``.
    iterations : int
        Conjugate-gradient iterations (``lsq``, ``perspective``), reweighting
        iterations (``bilateral``), or 0 for the direct transforms.
    residual : float
        Root mean square misfit of the gradient equations of the solution, in
        height units per pixel (for ``bilateral``: of its weighted one-sided
        equations; for ``perspective``: of log-depth per pixel).
    seconds : float
        Wall time of the call.
    tolerance : float or None
        The linear solver's relative residual tolerance, where there is one.
    converged : bool
        Whether the iteration met its tolerance before its iteration limit.
    facing_away : int
        Mask pixels left out because their normal faces away from the camera
        (``n_z <= 0``; under ``perspective``, away from the pixel's ray): no
        visible surface has such a normal, and its slope would be integrated as a
        needle. Their height is NaN.
    height_range : dict or None
        Percentiles of the returned height (or depth) over the integrated pixels:
        ``{"min", "p1", "p50", "p99", "max"}``.
    weights : dict of str to (H, W) float32, or None
        ``bilateral`` only: the weight of each pixel's one-sided equation toward
        ``"x+"`` (right), ``"x-"`` (left), ``"y+"`` (up) and ``"y-"`` (down), NaN
        outside the mask; ``w["x+"] + w["x-"] = 1``. A weight near 0 marks a
        discontinuity on that side.
    extras : dict
        Method-specific numbers (e.g. the CG iterations of each reweighting step).
    """

    method: str
    iterations: int
    residual: float
    seconds: float
    tolerance: float | None = None
    converged: bool = True
    facing_away: int = 0
    height_range: dict | None = None
    weights: dict | None = None
    extras: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        state = "converged" if self.converged else "not converged"
        tolerance = f", tolerance {self.tolerance:.1e}" if self.tolerance is not None else ""
        weights = f", weights {sorted(self.weights)}" if self.weights else ""
        return (f"IntegrationResult(method {self.method!r}, {self.iterations} iterations, {state}{tolerance}, "
                f"residual {self.residual:.3g}, {self.seconds:.3g} s{weights})")


# --------------------------------------------------------------------------- helpers


def _check_inputs(normals, mask, facing=None) -> tuple[np.ndarray, np.ndarray, int]:
    """Check normals (H, W, 3) and mask (H, W) bool.

    Returns float64 normals, the mask without the pixels whose normal faces away
    (``n_z <= 0``, or not ``facing(normals)`` when that callable is given), and
    how many those were.
    """
    dims: dict = {}
    normals = check_array("normals", normals, ("H", "W", 3), dtype_kind="fiu", dims=dims)
    mask = check_array("mask", mask, ("H", "W"), dtype_kind="b", dims=dims)
    if not mask.any():
        raise PhotostereoError("mask: no pixel is set")
    normals = normals.astype(np.float64, copy=False)
    bad = ~np.all(np.isfinite(normals[mask]), axis=-1)
    if bad.any():
        raise PhotostereoError(
            f"normals: {int(bad.sum())} pixels inside the mask are NaN or infinite; "
            "remove them from the mask"
        )
    away = mask & ~(normals[..., 2] > 0 if facing is None else facing(normals))
    if away.all(where=mask):
        raise PhotostereoError(f"normals: all {int(mask.sum())} pixels of the mask face away from the camera "
                               "(n_z <= 0): flipped normals?")
    return normals, mask & ~away, int(away.sum())


def height_range(height: np.ndarray) -> dict:
    """``{"min", "p1", "p50", "p99", "max"}`` of a height map's finite values (float), for reports."""
    values = height[np.isfinite(height)].astype(np.float64)
    if not values.size:
        return {}
    p1, p50, p99 = np.percentile(values, [1, 50, 99])
    return {"min": float(values.min()), "p1": float(p1), "p50": float(p50), "p99": float(p99),
            "max": float(values.max())}


@dataclass(frozen=True)
class _Grid:
    """A mask cropped to its bounding box, with its neighbour pairs and components.

    ``box``: the crop, a pair of slices into the (H, W) image. On the crop (h, w):
    ``inside`` bool, the mask; ``right`` bool, the pair ``(r, c), (r, c+1)`` is in
    the mask (False in the last column); ``down`` bool, the pair ``(r, c), (r+1, c)``
    (False in the last row); ``labels`` int64, the 4-connected component of each
    mask pixel (0 to ``count - 1``), -1 outside.
    """

    box: tuple[slice, slice]
    inside: np.ndarray
    right: np.ndarray
    down: np.ndarray
    labels: np.ndarray
    count: int

    @property
    def pairs(self) -> int:
        return int(self.right.sum() + self.down.sum())


def _grid(mask: np.ndarray) -> _Grid:
    box = _bounding_box(mask)
    inside = np.ascontiguousarray(mask[box])
    right = np.zeros_like(inside)
    right[:, :-1] = inside[:, :-1] & inside[:, 1:]
    down = np.zeros_like(inside)
    down[:-1] = inside[:-1] & inside[1:]
    labels, count = ndimage.label(inside)  # the default structure is 4-connectivity
    return _Grid(box=box, inside=inside, right=right, down=down,
                 labels=labels.astype(np.int64) - 1, count=int(count))


def _bounding_box(mask: np.ndarray) -> tuple[slice, slice]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _pair_targets(grid: _Grid, p: np.ndarray, q: np.ndarray):
    """Trapezoid-rule height differences of every pair (module docstring).

    ``p``, ``q``: (h, w) float64 on the crop. Returns ``gx`` (``z[r, c+1] - z[r, c]``)
    and ``gy`` (``z[r+1, c] - z[r, c]``), (h, w) float64, 0 off the pairs.
    """
    gx = np.zeros(grid.inside.shape)
    gy = np.zeros(grid.inside.shape)
    gx[:, :-1] = np.where(grid.right[:, :-1], 0.5 * (p[:, :-1] + p[:, 1:]), 0.0)
    gy[:-1] = np.where(grid.down[:-1], -0.5 * (q[:-1] + q[1:]), 0.0)
    return gx, gy


def _pair_misfits(z: np.ndarray, grid: _Grid, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """(E,) float64: ``z[head] - z[tail] - g`` of every pair, horizontal ones first."""
    horizontal = (z[:, 1:] - z[:, :-1] - gx[:, :-1])[grid.right[:, :-1]]
    vertical = (z[1:] - z[:-1] - gy[:-1])[grid.down[:-1]]
    return np.concatenate([horizontal, vertical])


def _normal_equations_rhs(wx, wy, gx, gy) -> np.ndarray:
    """(h, w) float64: ``D^T W g`` of ``sum_e w_e (z[head] - z[tail] - g_e)^2``."""
    fx, fy = wx * gx, wy * gy
    b = -fx - fy
    b[:, 1:] += fx[:, :-1]
    b[1:] += fy[:-1]
    return b


def _solve_pairs(wx, wy, gx, gy, rtol: float, maxiter: int, x0=None, solver=GridLaplacian):
    """Minimise ``sum w (z[head] - z[tail] - g)^2`` on the crop: (z (h, w), iterations, converged).

    ``wx``, ``wy``: (h, w) pair weights, 0 off the pairs; ``gx``, ``gy``: targets;
    ``solver``: a class of :mod:`photostereo._multigrid`. ``z`` is 0 off the mask
    and has an arbitrary offset per component.
    """
    return solver(wx, wy).solve_grid(_normal_equations_rhs(wx, wy, gx, gy), x0, rtol, maxiter)


def _component_means(values: np.ndarray, grid: _Grid) -> np.ndarray:
    """(N,) float64: for each mask pixel (raster order), the mean of ``values`` ((N,)) over its component."""
    labels = grid.labels[grid.inside]
    sums = np.bincount(labels, values, grid.count)
    sizes = np.bincount(labels, minlength=grid.count)
    return (sums / sizes)[labels]


def _zero_mean(z: np.ndarray, grid: _Grid) -> np.ndarray:
    """(N,) float64: the mask's values of ``z`` (raster order), zero mean per component."""
    values = z[grid.inside]
    return values - _component_means(values, grid)


def _crop_start(x0, mask: np.ndarray, grid: _Grid) -> np.ndarray:
    """A warm start (H, W), checked and cropped; NaN and pixels off the mask become 0."""
    x0 = check_array("x0", x0, mask.shape, dtype_kind="fiu")
    return np.where(grid.inside, np.nan_to_num(x0[grid.box].astype(np.float64)), 0.0)


def _default_maxiter(maxiter, grid: _Grid) -> int:
    return 10 * int(grid.inside.sum()) if maxiter is None else int(maxiter)


def _to_image(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 with ``values`` ((N,) in raster order) on the mask and NaN elsewhere."""
    image = np.full(mask.shape, np.nan, dtype=np.float32)
    image[mask] = values
    return image


def _harmonic_mean(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``2ab / (a + b)`` elementwise, 0 where both are 0."""
    total = a + b
    return np.divide(2.0 * a * b, total, out=np.zeros_like(total), where=total > 0)


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2))) if values.size else 0.0


# ------------------------------------------------------------- masked least squares


def integrate_gradients_lsq(
    p: np.ndarray,
    q: np.ndarray,
    mask: np.ndarray,
    *,
    rtol: float = LSQ_RTOL,
    maxiter: int | None = None,
    x0: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, IntegrationResult]:
    """Masked least-squares integration of a gradient field with a free boundary.

    Minimises the squared misfit of the trapezoid-rule equations (module docstring)
    over every pair of neighbouring mask pixels; nothing is assumed at the mask's
    boundary. The normal equations (a graph Laplacian on the mask's bounding box,
    singular by one constant per connected component) are solved by flexible
    conjugate gradients preconditioned with aggregation multigrid on 2 x 2 blocks
    of pixels (:class:`photostereo._multigrid.GridLaplacian`), stopping when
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

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask; each connected component has zero mean.
    result : IntegrationResult
        ``residual`` is the unweighted RMS misfit.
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
                                            solver)
    residual = _rms(_pair_misfits(z, grid, gx, gy))
    return _to_image(_zero_mean(z, grid), mask), IntegrationResult(
        method="lsq",
        iterations=iterations,
        residual=residual,
        seconds=time.perf_counter() - start,
        tolerance=rtol,
        converged=converged,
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
) -> tuple[np.ndarray, IntegrationResult]:
    """Masked least-squares integration of a normal map (free boundary, multigrid CG).

    Pixels whose normal faces away (``n_z <= 0``) are left out of the mask (counted
    in ``result.facing_away``, NaN in the height), as in every integrator here.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in the camera frame; finite on the mask.
    mask : (H, W) bool
    rtol, maxiter, x0, weights
        See :func:`integrate_gradients_lsq`.
    min_nz : float
        ``n_z`` is clipped below at this value (grazing normals give large but
        finite slopes).

    Returns
    -------
    height : (H, W) float32
        Pixel units along +z, NaN outside the mask, zero mean per connected component.
    result : IntegrationResult
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask)
    p, q = normals_to_gradients(normals, min_nz=min_nz)
    height, result = integrate_gradients_lsq(p, q, mask, rtol=rtol, maxiter=maxiter, x0=x0, weights=weights)
    return height, _retimed(result, start, facing_away=away, height_range=height_range(height))


def _retimed(result: IntegrationResult, start: float, **changes) -> IntegrationResult:
    return replace(result, seconds=time.perf_counter() - start, **changes)


# ------------------------------------------------------------- rectangular domains


def _box_gradients(normals, mask, min_nz):
    """The mask's :class:`_Grid`, and gradients on its crop, zero on crop pixels outside the mask."""
    grid = _grid(mask)
    p, q = normals_to_gradients(np.where(mask[..., None], normals, 0.0)[grid.box], min_nz=min_nz)
    return grid, np.where(grid.inside, p, 0.0), np.where(grid.inside, q, 0.0)


def _finish_box(z_box, grid, mask, p, q, method, start, facing_away):
    """Zero mean on the mask, NaN elsewhere; the residual of the mask's pair equations."""
    values = z_box[grid.inside]
    residual = _rms(_pair_misfits(z_box, grid, *_pair_targets(grid, p, q)))
    height = _to_image(values - values.mean(), mask)
    return height, IntegrationResult(
        method=method, iterations=0, residual=residual,
        seconds=time.perf_counter() - start, facing_away=facing_away, height_range=height_range(height),
    )


def poisson_dct(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Least-squares height on a full rectangle by the discrete cosine transform.

    Solves the normal equations of the trapezoid-rule pair equations (module
    docstring) on every pair of the rectangle: a 5-point Poisson equation with
    Neumann boundary, diagonalised by the type-II DCT (Simchony, Chellappa and Shao
    1990). It is therefore the same solution as :func:`integrate_gradients_lsq` on
    a full mask, in O(HW log HW).

    Parameters
    ----------
    p, q : (H, W) float
        ``dz/dx`` and ``dz/dy`` (y up); finite.

    Returns
    -------
    z : (H, W) float64
        Zero mean.
    """
    from scipy.fft import dctn, idctn

    h, w = p.shape
    b = np.zeros((h, w))
    along_row = 0.5 * (p[:, :-1] + p[:, 1:])  # z[:, c+1] - z[:, c]
    b[:, 1:] += along_row
    b[:, :-1] -= along_row
    down_column = -0.5 * (q[:-1] + q[1:])  # z[r+1] - z[r]
    b[1:] += down_column
    b[:-1] -= down_column
    eigen = (2.0 - 2.0 * np.cos(np.pi * np.arange(h) / h))[:, None] + (
        2.0 - 2.0 * np.cos(np.pi * np.arange(w) / w)
    )[None, :]
    eigen[0, 0] = 1.0
    spectrum = dctn(b, type=2, norm="ortho", workers=-1) / eigen
    spectrum[0, 0] = 0.0
    return idctn(spectrum, type=2, norm="ortho", workers=-1)


def integrate_dct(
    normals: np.ndarray, mask: np.ndarray, *, min_nz: float = 1e-3
) -> tuple[np.ndarray, IntegrationResult]:
    """DCT Poisson integration (Neumann boundary) on the mask's bounding box.

    Exact least squares for a rectangular mask (the same solution as
    :func:`integrate_lsq`, in milliseconds). For other masks the box pixels
    outside the mask get zero gradient, which flattens the surface there and bends
    it near the mask's boundary: use ``lsq`` for such masks.

    Parameters
    ----------
    normals : (H, W, 3) float
    mask : (H, W) bool
    min_nz : float
        ``n_z`` is clipped below at this value.

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask, zero mean on it.
    result : IntegrationResult
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask)
    grid, p, q = _box_gradients(normals, mask, min_nz)
    return _finish_box(poisson_dct(p, q), grid, mask, p, q, "dct", start, away)


def frankot_chellappa(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Frankot-Chellappa integration: least squares over periodic surfaces plus a plane.

    In the Fourier domain, ``Z = -i (w_x P + w_r R) / (w_x^2 + w_r^2)`` with
    ``R`` the transform of ``dz/drow = -q`` (Frankot and Chellappa 1988). The mean
    gradient, which no periodic surface has, is returned as a plane; frequencies
    at Nyquist, whose derivative vanishes at the samples, are set to zero.

    Parameters
    ----------
    p, q : (H, W) float
        ``dz/dx`` and ``dz/dy`` (y up); finite.

    Returns
    -------
    z : (H, W) float64
        Zero mean.
    """
    from scipy.fft import fft2, ifft2

    h, w = p.shape
    wx = 2.0 * np.pi * np.fft.fftfreq(w)[None, :]
    wr = 2.0 * np.pi * np.fft.fftfreq(h)[:, None]
    denominator = wx**2 + wr**2
    denominator[0, 0] = 1.0
    spectrum = -1j * (wx * fft2(p, workers=-1) + wr * fft2(-q, workers=-1)) / denominator
    spectrum[0, 0] = 0.0
    if w % 2 == 0:
        spectrum[:, w // 2] = 0.0
    if h % 2 == 0:
        spectrum[h // 2, :] = 0.0
    z = ifft2(spectrum, workers=-1).real
    rows, cols = np.mgrid[0:h, 0:w]
    plane = p.mean() * cols - q.mean() * rows
    return z + plane - plane.mean()


def integrate_fc(
    normals: np.ndarray, mask: np.ndarray, *, min_nz: float = 1e-3
) -> tuple[np.ndarray, IntegrationResult]:
    """Frankot-Chellappa (FFT, periodic boundary) integration on the mask's bounding box.

    Exact for gradient fields that are periodic over the box, plus a plane (see
    :func:`frankot_chellappa`); a field that is not periodic (its surface does not
    meet itself across opposite edges) is bent near the box's edges. Box pixels
    outside the mask get zero gradient.

    Parameters
    ----------
    normals : (H, W, 3) float
    mask : (H, W) bool
    min_nz : float
        ``n_z`` is clipped below at this value.

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask, zero mean on it.
    result : IntegrationResult
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask)
    grid, p, q = _box_gradients(normals, mask, min_nz)
    return _finish_box(frankot_chellappa(p, q), grid, mask, p, q, "fc", start, away)


# ------------------------------------------------------ bilateral normal integration

BILATERAL_TOL = 1e-3
"""Default stopping rule of :func:`integrate_bilateral`: the reweighting stops once a
step moves the height by less than this RMS fraction of its range, and by less
than the step before.

The height, not the energy: the energy is dominated by the few grazing pixels of
a silhouette, whose weights flip from step to step, so its relative change
stopped the iteration after anything from 16 to 150 steps. The second condition
because from equal weights the reweighting starts slowly: on the steps scene at
twice the tests' size the first step moved the height by 0.14% of its range and
the sixth by 2.5%. On the ten DiLiGenT crops this rule takes 2 to 18 steps. The
steps are solved inexactly, so the rule and :data:`BILATERAL_STEP_REDUCTION` were
chosen together, on the nine crops other than goblet (CPU time, median of five
interleaved repeats; slope errors against the true normals, one-sided mean and
central median, ``benchmarks/bench_integration.py``): 1e-3 with 0.2 took 3.66 s
(2.288 / 1.034 degrees), with 0.3 3.35 s (2.292 / 1.030), but with 0.3 the steps
scene at twice the tests' size settled on a worse fixed point (third plane 5.54
px against least squares' 11.38; 3.04 px with 0.2). The scaled V-cycle with
6e-4 and 0.2, the previous default, took 3.53 s for 2.324 / 1.093 degrees: its
inexact steps moved the height less and so stopped the iteration sooner
(harvest: 8 steps against 18)."""

BILATERAL_STEP_REDUCTION = 0.2
"""Default ``cg_step_reduction`` of :func:`integrate_bilateral` (see :data:`BILATERAL_TOL`)."""

BILATERAL_GRAZING_NZ = 0.3
"""Default ``grazing_nz`` of :func:`integrate_bilateral`: pixels whose normal has
``n_z`` below it (more than 72.5 degrees from the view) weigh ``(n_z /
grazing_nz)^2`` in the energy.

The slope ``-n_x / n_z`` is ill-conditioned there (its error grows as ``1 /
n_z^2`` for a given error of the normal) and, at a silhouette, a pixel's normal
is not the slope between its centre and its neighbour's. Cao et al. multiply
every equation by ``n_z``, which weighs all pixels ``n_z^2``; on planes of
different steepness meeting at a step that glued the steeper plane's boundary
column to its neighbour, so only grazing pixels are down-weighted here. On the
ground-truth normals of nine DiLiGenT crops it lowered the slope error of the
heights, averaged over the crops, from 2.69 to 2.33 degrees (one-sided mean) and
from 1.49 to 1.09 (central median), and the ball's height error against its
true sphere from 2.6% to 0.7% of the range (``benchmarks/bench_integration.py``);
the step scenes have no grazing pixels."""

BILATERAL_WEIGHT_FLOOR = 1e-4
"""Smallest weight of a neighbour pair in :func:`integrate_bilateral`.

Keeps every pair of the mask in the system, so the graph never changes; across a
found discontinuity it only settles the constant part of the jump, which the
normals cannot tell."""


BILATERAL_WEIGHTS_FROM = ("misfits", "differences")
"""What the sigmoid of the bilateral weights compares (see :func:`_reweight`)."""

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
partial discontinuities (bear's neck, cat's paws), not from the equations."""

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
precondition the new weights (:meth:`photostereo._multigrid.PairwiseLaplacian.reweighted`).

With one or two CG iterations per step, building the hierarchy was about 40% of a
step. On the nine DiLiGenT objects (MADE in mm, mean over the nine, and CPU time;
same run, other settings the defaults): every step 1.49 at 5.18 s, every third
1.45 at 4.56 s, every fifth 1.39 at 5.01 s, every tenth 1.51 at 4.41 s. The
staler preconditioner also changes the inexact steps' path: every fifth, buddha
went from 0.97 to 0.56 and harvest from 2.32 to 1.83; every tenth, buddha stopped
at 1.64 again."""


def _grazing_scale(nz: np.ndarray, inside: np.ndarray, grazing_nz: float, min_nz: float) -> np.ndarray:
    """(h, w) float64 weight of each pixel's equations: ``min(1, n_z / grazing_nz)^2``, 0 outside.

    See :data:`BILATERAL_GRAZING_NZ`; ``grazing_nz = 0`` weighs every pixel 1.
    """
    if grazing_nz == 0:
        return inside.astype(np.float64)
    return np.where(inside, np.minimum(np.maximum(nz, min_nz) / grazing_nz, 1.0) ** 2, 0.0)


@numba.jit(nopython=True, cache=True, nogil=True)
def _reweight(z, p, q, right, down, k, w_right, w_up, update, scale, from_differences):
    """The one-sided misfits at ``z``, new weights from them, and the energy.

    Each pixel has four one-sided equations: ``right = z[r, c+1] - z[r, c] - p``,
    ``left = z[r, c] - z[r, c-1] - p``, ``up = z[r-1, c] - z[r, c] - q`` and ``down
    = z[r, c] - z[r+1, c] - q`` (0 where the neighbour is missing). If ``update``,
    the weights of the right and the upper equation become ``sigmoid(k (left^2 -
    right^2))`` and ``sigmoid(k (down^2 - up^2))`` (in place, (h, w) float64): the
    side whose equation fits worse is taken as the discontinuous one; the left and
    the lower equation get ``1 -`` these. With ``from_differences`` the sigmoid
    compares instead the one-sided height differences (``z[r, c+1] - z[r, c]``
    and so on) times ``sqrt(scale[r, c])``: the side toward which the height
    changes more is the discontinuous one (Cao et al.'s form). Returns the
    weighted sum of squared misfits under the (new) weights, each pixel's four
    scaled by ``scale[r, c]`` (:func:`_grazing_scale`). One pass, compiled: the
    same in NumPy took a tenth of a bilateral run.
    """
    h, w = z.shape
    energy = 0.0
    for r in range(h):
        for c in range(w):
            has_right = c + 1 < w and right[r, c]
            has_left = c > 0 and right[r, c - 1]
            has_down = r + 1 < h and down[r, c]
            has_up = r > 0 and down[r - 1, c]
            right_step = z[r, c + 1] - z[r, c] if has_right else 0.0
            left_step = z[r, c] - z[r, c - 1] if has_left else 0.0
            down_step = z[r, c] - z[r + 1, c] if has_down else 0.0
            up_step = z[r - 1, c] - z[r, c] if has_up else 0.0
            right_misfit = right_step - p[r, c] if has_right else 0.0
            left_misfit = left_step - p[r, c] if has_left else 0.0
            down_misfit = down_step - q[r, c] if has_down else 0.0
            up_misfit = up_step - q[r, c] if has_up else 0.0
            if update:
                if from_differences:
                    # scale * (step^2 - step^2): sqrt(scale) times each step, squared.
                    x_term = scale[r, c] * (left_step**2 - right_step**2)
                    y_term = scale[r, c] * (down_step**2 - up_step**2)
                else:
                    x_term = left_misfit**2 - right_misfit**2
                    y_term = down_misfit**2 - up_misfit**2
                # sigmoid(t) = (1 + tanh(t / 2)) / 2
                w_right[r, c] = 0.5 + 0.5 * np.tanh(0.5 * k * x_term)
                w_up[r, c] = 0.5 + 0.5 * np.tanh(0.5 * k * y_term)
            energy += scale[r, c] * (w_right[r, c] * right_misfit**2 + (1.0 - w_right[r, c]) * left_misfit**2
                                     + w_up[r, c] * up_misfit**2 + (1.0 - w_up[r, c]) * down_misfit**2)
    return energy


@numba.jit(nopython=True, cache=True, nogil=True)
def _merged_pairs(w_right, w_up, p, q, right, down, floor, scale):
    """Pair weights and targets of the weighted one-sided equations, merged per pair.

    A horizontal pair collects the left pixel's right equation ``z[r, c+1] - z[r, c]
    = p[r, c]`` (weight ``w_right[r, c]``) and the right pixel's left one, ``= p[r,
    c+1]`` (weight ``1 - w_right[r, c+1]``); a vertical pair (``z[r+1, c] - z[r, c]``)
    the upper pixel's lower equation ``= -q[r, c]`` (weight ``1 - w_up[r, c]``) and
    the lower pixel's upper one ``= -q[r+1, c]`` (weight ``w_up[r+1, c]``). Each
    equation's weight is further multiplied by its pixel's ``scale``.

    Returns
    -------
    wx, wy, gx, gy : (h, w) float64
        ``sum wx (z[r, c+1] - z[r, c] - gx)^2 + sum wy (z[r+1, c] - z[r, c] - gy)^2``
        is the energy up to a constant; weights are floored at ``floor`` on the
        pairs and 0 elsewhere.
    """
    h, w = p.shape
    wx, wy = np.zeros((h, w)), np.zeros((h, w))
    gx, gy = np.zeros((h, w)), np.zeros((h, w))
    for r in range(h):
        for c in range(w):
            if c + 1 < w and right[r, c]:
                first, second = scale[r, c] * w_right[r, c], scale[r, c + 1] * (1.0 - w_right[r, c + 1])
                total = first + second
                gx[r, c] = (first * p[r, c] + second * p[r, c + 1]) / max(total, 1e-300)
                wx[r, c] = max(total, floor)
            if r + 1 < h and down[r, c]:
                first, second = scale[r, c] * (1.0 - w_up[r, c]), scale[r + 1, c] * w_up[r + 1, c]
                total = first + second
                gy[r, c] = -(first * q[r, c] + second * q[r + 1, c]) / max(total, 1e-300)
                wy[r, c] = max(total, floor)
    return wx, wy, gx, gy


def _bilateral_pairs(grid: _Grid, w_right, w_up, p, q, scale):
    """:func:`_merged_pairs` on the crop's pairs, floored at :data:`BILATERAL_WEIGHT_FLOOR`."""
    return _merged_pairs(w_right, w_up, p, q, grid.right, grid.down, BILATERAL_WEIGHT_FLOOR, scale)


def _check_bilateral_options(k, max_iter, tol, cg_rtol, final_rtol, cg_step_reduction, cg_maxiter,
                             grazing_name, grazing, weights_from) -> None:
    for name, value in (("k", k), ("tol", tol), ("cg_rtol", cg_rtol), ("final_rtol", final_rtol),
                        ("cg_step_reduction", cg_step_reduction)):
        if not (np.isfinite(value) and value > 0):
            raise PhotostereoError(f"{name}: must be a positive number, got {value}")
    if int(max_iter) < 1:
        raise PhotostereoError(f"max_iter: must be at least 1, got {max_iter}")
    if not (np.isfinite(grazing) and 0 <= grazing <= 1):
        raise PhotostereoError(f"{grazing_name}: must be a number in [0, 1], got {grazing}")
    if cg_maxiter is not None and int(cg_maxiter) < 1:
        raise PhotostereoError(f"cg_maxiter: must be at least 1 or None, got {cg_maxiter}")
    if weights_from not in BILATERAL_WEIGHTS_FROM:
        raise PhotostereoError(f"weights_from: {weights_from!r} is not one of {', '.join(BILATERAL_WEIGHTS_FROM)}")


@dataclass(frozen=True)
class _BilateralRun:
    """What :func:`_bilateral_irls` found on the crop: the unknown ``z`` (h, w) float64
    (arbitrary offset per component), the weights ``w_right`` and ``w_up`` (h, w)
    float64, and the per-step figures."""

    z: np.ndarray
    w_right: np.ndarray
    w_up: np.ndarray
    steps: int
    converged: bool
    cg_iterations: list
    energies: list
    changes: list


def _bilateral_irls(grid: _Grid, p, q, scale, z_start, k, max_iter, tol, cg_rtol, final_rtol, cg_maxiter,
                    cg_step_reduction, from_differences, rebuild_every=1) -> _BilateralRun:
    """The reweighting loop of :func:`integrate_bilateral` on a crop's gradients ``p``, ``q``.

    ``scale``: (h, w) pixel weights (:func:`_grazing_scale`); ``z_start``: (h, w)
    start, or None for the equal-weight solve; ``from_differences``: see
    :func:`_reweight`; ``rebuild_every``: a new multigrid hierarchy every so many
    steps, in between the last one's coarse levels (:data:`PERSPECTIVE_REBUILD_EVERY`).
    The other arguments are :func:`integrate_bilateral`'s.
    """
    most = _default_maxiter(None, grid)
    cg_iterations = []
    if z_start is None:
        half = np.full(grid.inside.shape, 0.5)
        z, its, _ = _solve_pairs(*_bilateral_pairs(grid, half, half, p, q, scale), cg_rtol, most)
        cg_iterations.append(its)
    else:
        z = z_start
    w_right, w_up = np.zeros_like(p), np.zeros_like(p)
    energies = [_reweight(z, p, q, grid.right, grid.down, float(k), w_right, w_up, True, scale, from_differences)]
    changes = []
    converged = False
    steps = 0
    pattern = None
    for steps in range(1, int(max_iter) + 1):
        wx, wy, gx, gy = _bilateral_pairs(grid, w_right, w_up, p, q, scale)
        # Every pair keeps a weight (floored), so each step's Laplacian has the
        # first one's sparsity pattern.
        if (steps - 1) % rebuild_every == 0:
            laplacian = PairwiseLaplacian(wx, wy, pattern)
        else:
            laplacian = laplacian.reweighted(wx, wy)
        pattern = laplacian.pattern
        b = _normal_equations_rhs(wx, wy, gx, gy)
        if cg_maxiter is None:
            step_rtol, step_maxiter = cg_rtol, most
        else:
            # Solve each step only as far as the weights are right: cut the
            # residual of the warm start by the factor cg_step_reduction.
            step_rtol = max(cg_step_reduction * laplacian.relative_residual(z, b), cg_rtol)
            step_maxiter = int(cg_maxiter)
        previous = z
        z, its, _ = laplacian.solve_grid(b, z, step_rtol, step_maxiter)
        cg_iterations.append(its)
        # Per-component means are not fixed by the system: compare shapes, not offsets.
        moved = _zero_mean(z - previous, grid)
        changes.append(_rms(moved) / max(float(np.ptp(z[grid.inside])), 1e-300))
        energies.append(_reweight(z, p, q, grid.right, grid.down, float(k), w_right, w_up, True, scale, from_differences))
        # Only once the changes shrink: from equal weights the reweighting starts
        # slowly (each step finds a little more of the discontinuities), so a small
        # first change does not mean convergence.
        if changes[-1] <= tol and len(changes) > 1 and changes[-1] <= changes[-2]:
            converged = True
            break
    if cg_maxiter is not None:
        wx, wy, gx, gy = _bilateral_pairs(grid, w_right, w_up, p, q, scale)
        z, its, _ = PairwiseLaplacian(wx, wy, pattern).solve_grid(_normal_equations_rhs(wx, wy, gx, gy), z,
                                                                  final_rtol, most)
        cg_iterations.append(its)
        energies.append(_reweight(z, p, q, grid.right, grid.down, float(k), w_right, w_up, False, scale, from_differences))
    return _BilateralRun(z=z, w_right=w_right, w_up=w_up, steps=steps, converged=converged,
                         cg_iterations=cg_iterations, energies=energies, changes=changes)


def _bilateral_weight_maps(run: _BilateralRun, grid: _Grid, mask: np.ndarray) -> dict:
    """The ``weights`` of the result: (H, W) float32 maps ``"x+", "x-", "y+", "y-"``, NaN outside."""
    w_right, w_up = run.w_right[grid.inside], run.w_up[grid.inside]
    return {"x+": _to_image(w_right, mask), "x-": _to_image(1.0 - w_right, mask),
            "y+": _to_image(w_up, mask), "y-": _to_image(1.0 - w_up, mask)}


def _bilateral_result(method: str, run: _BilateralRun, grid: _Grid, mask, start: float, cg_rtol: float,
                      options: dict, facing_away: int, height: np.ndarray) -> IntegrationResult:
    return IntegrationResult(
        method=method,
        iterations=run.steps,
        residual=float(np.sqrt(run.energies[-1] / max(2 * grid.pairs, 1))),
        seconds=time.perf_counter() - start,
        tolerance=cg_rtol,
        converged=run.converged,
        facing_away=facing_away,
        height_range=height_range(height),
        weights=_bilateral_weight_maps(run, grid, mask),
        extras={**options, "cg_iterations": run.cg_iterations, "energies": run.energies,
                "height_changes": run.changes},
    )


def integrate_bilateral(
    normals: np.ndarray,
    mask: np.ndarray,
    *,
    k: float = 2.0,
    max_iter: int = 150,
    tol: float = BILATERAL_TOL,
    cg_rtol: float = 1e-6,
    final_rtol: float = 1e-4,
    cg_maxiter: int | None = 20,
    cg_step_reduction: float = BILATERAL_STEP_REDUCTION,
    x0: np.ndarray | None = None,
    min_nz: float = 1e-3,
    grazing_nz: float = BILATERAL_GRAZING_NZ,
    weights_from: str = "misfits",
) -> tuple[np.ndarray, IntegrationResult]:
    """Discontinuity-preserving integration after bilateral normal integration (Cao et al. 2022).

    Every pixel has four one-sided equations, toward its right, left, upper and
    lower neighbour: ``z[r, c+1] - z[r, c] = p``, ``z[r, c] - z[r, c-1] = p``,
    ``z[r-1, c] - z[r, c] = q``, ``z[r, c] - z[r+1, c] = q``. The two sides of each
    direction are weighted ``w`` and ``1 - w``, ``w_right = sigmoid(k (r_left^2 -
    r_right^2))`` from the misfits ``r`` of the two equations at the current height,
    so that the side across which the height jumps stops constraining the pixel.
    Iteratively reweighted least squares from equal weights (plain least squares).
    Each step is a weighted graph Laplacian; it is solved only roughly, since the
    weights move on anyway: CG warm started from the previous height, until its
    residual has fallen by ``cg_step_reduction`` (at most ``cg_maxiter``
    iterations), preconditioned by aggregation multigrid whose aggregates follow
    the step's strong pairs, so that they never straddle a found discontinuity
    (:class:`photostereo._multigrid.PairwiseLaplacian`, K-cycle, rebuilt each step:
    it costs about as much as two CG iterations). The loop stops when a step moves the
    height by less than ``tol`` (RMS, relative to the height range) and less than
    the step before, or after ``max_iter`` steps; a last solve to ``final_rtol``
    with the final weights gives the returned height.

    Two choices differ from the paper, both because on planes meeting at a step
    the paper's form glued the boundary column of the steeper plane to the other
    side: the sigmoid compares the squared misfits of the two one-sided equations,
    not the squared height differences (which makes a steep but smooth surface look
    discontinuous), and the equations are in gradient form rather than multiplied
    by ``n_z`` (which under-weights steep surfaces); only grazing pixels, whose
    slopes are ill-conditioned, are down-weighted (``grazing_nz``). Against ground
    truth on DiLiGenT the two forms are compared side by side in
    ``benchmarks/bench_integration.py``.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in the camera frame; finite on the mask.
    mask : (H, W) bool
    k : float
        Sharpness of the sigmoid, in 1 / pixel^2 (heights are in pixels). Larger
        values find smaller jumps; Cao et al. use 2.
    max_iter : int
        Most reweighting steps.
    tol : float
        RMS change of the height in one step, relative to the height range, below
        which the iteration stops once the changes shrink (default
        :data:`BILATERAL_TOL`).
    cg_rtol : float
        Relative residual tolerance of the first linear solve (and of every step
        when ``cg_maxiter`` is None).
    final_rtol : float
        Relative residual tolerance of the last solve, with the final weights. On
        the ten DiLiGenT crops 1e-4 moved the heights by at most 0.014% of their
        range from 1e-6, in 5-8 iterations instead of 11-14.
    cg_maxiter : int or None
        Most CG iterations per reweighting step; None solves every step to
        ``cg_rtol`` (exact IRLS, several times slower, same result on the tests).
    cg_step_reduction : float
        Factor by which each step's CG cuts the residual of its warm start
        (default :data:`BILATERAL_STEP_REDUCTION`). Smaller is slower and nearer
        exact IRLS; the trade-off on DiLiGenT is charted in BENCHMARKS.md
        (``benchmarks/bench_integration.py``).
    x0 : (H, W) float, optional
        Start height (e.g. from ``lsq``), replacing the first, equal-weight solve.
    min_nz : float
        ``n_z`` is clipped below at this value for the slopes ``-n_x / n_z``.
    grazing_nz : float
        In [0, 1]: a pixel whose ``n_z`` is below it weighs ``(n_z / grazing_nz)^2``
        (default :data:`BILATERAL_GRAZING_NZ`); 0 weighs every pixel alike.
    weights_from : str
        ``"misfits"`` (default): the sigmoid compares the squared misfits of the two
        one-sided equations; ``"differences"``: the squared one-sided height
        differences, each pixel's times its weight (``(n_z / grazing_nz)^2``), the
        paper's form (with ``grazing_nz = 1``).

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask, zero mean per connected component.
    result : IntegrationResult
        ``weights`` holds the maps ``"x+", "x-", "y+", "y-"`` (right, left, up,
        down); ``extras`` the CG iterations, the energy and the relative height
        change of each step.
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask)
    _check_bilateral_options(k, max_iter, tol, cg_rtol, final_rtol, cg_step_reduction, cg_maxiter,
                             "grazing_nz", grazing_nz, weights_from)
    p_map, q_map = normals_to_gradients(normals, min_nz=min_nz)
    grid = _grid(mask)
    p = np.where(grid.inside, p_map[grid.box], 0.0)
    q = np.where(grid.inside, q_map[grid.box], 0.0)
    scale = _grazing_scale(normals[..., 2][grid.box], grid.inside, float(grazing_nz), min_nz)
    run = _bilateral_irls(grid, p, q, scale, None if x0 is None else _crop_start(x0, mask, grid), k, max_iter,
                          tol, cg_rtol, final_rtol, cg_maxiter, cg_step_reduction, weights_from == "differences")
    height = _to_image(_zero_mean(run.z, grid), mask)
    return height, _bilateral_result(
        "bilateral", run, grid, mask, start, cg_rtol,
        {"k": k, "tol": tol, "grazing_nz": grazing_nz, "cg_maxiter": cg_maxiter, "weights_from": weights_from},
        away, height)


# ------------------------------------------------------------------ perspective camera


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
    """Raise unless ``mean_depth`` is a number within :data:`MEAN_DEPTH_RANGE`; return it as float."""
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
    rtol, maxiter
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
    """
    start = time.perf_counter()
    # Under a pinhole camera a normal faces away when it does not face its pixel's ray.
    normals, mask, away = _check_inputs(normals, mask,
                                        facing=lambda n: _faces_camera(n, check_camera_matrix(K, n.shape[:2])))
    K = check_camera_matrix(K, mask.shape)
    mean_depth = _checked_mean_depth(mean_depth, K)
    g_col, g_row = log_depth_gradients(np.where(mask[..., None], normals, 0.0), K, min_cos)
    # integrate_gradients_lsq takes d/dx (x = +col) and d/dy (y = -row).
    log_depth, lsq = integrate_gradients_lsq(g_col, -g_row, mask, rtol=rtol, maxiter=maxiter)
    depth = _to_image(_depth_of_log_depth(log_depth[mask].astype(np.float64), _grid(mask), mean_depth), mask)
    return depth, _retimed(lsq, start, method="perspective", facing_away=away, height_range=height_range(depth))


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

    Returns
    -------
    depth : (H, W) float32
        Distance along the optical axis (> 0), NaN outside the mask.
    result : IntegrationResult
        ``method`` is ``"perspective-bilateral"``; ``weights`` and ``extras`` as for
        :func:`integrate_bilateral`, ``residual`` in units of ``u``.
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask,
                                        facing=lambda n: _faces_camera(n, check_camera_matrix(K, n.shape[:2])))
    K = check_camera_matrix(K, mask.shape)
    mean_depth = _checked_mean_depth(mean_depth, K)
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
                          cg_step_reduction, weights_from == "differences", PERSPECTIVE_REBUILD_EVERY)
    depth = _to_image(_depth_of_log_depth(run.z[grid.inside] / fx, grid, mean_depth), mask)
    return depth, _bilateral_result(
        "perspective-bilateral", run, grid, mask, start, cg_rtol,
        {"k": k, "tol": tol, "grazing_cos": grazing_cos, "cg_maxiter": cg_maxiter, "weights_from": weights_from},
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
    """
    depth = check_array("depth", depth, (None, None), dtype_kind="fiu")
    K = check_camera_matrix(K, depth.shape)
    points = _rays(K, depth.shape) * depth[..., None]
    return (points * np.array([1.0, -1.0, -1.0])).astype(np.float32)


# ------------------------------------------------------------------------ dispatcher


def integrate(
    normals: np.ndarray, mask: np.ndarray, method: str = "lsq", *, K: np.ndarray | None = None, **options
) -> tuple[np.ndarray, IntegrationResult]:
    """Integrate a normal map with one of :data:`METHODS` (orthographic camera, or pinhole with ``K``).

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in the camera frame; finite on the mask.
    mask : (H, W) bool
    method : str
        ``"lsq"`` (:func:`integrate_lsq`), ``"dct"`` (:func:`integrate_dct`),
        ``"fc"`` (:func:`integrate_fc`) or ``"bilateral"`` (:func:`integrate_bilateral`);
        with ``K`` one of :data:`PERSPECTIVE_METHODS`: ``"lsq"``
        (:func:`integrate_perspective`) or ``"bilateral"``
        (:func:`integrate_perspective_bilateral`).
    K : (3, 3) float, optional
        Camera matrix of a pinhole camera (see :func:`check_camera_matrix`).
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
    """
    if K is not None:
        perspective = {"lsq": integrate_perspective, "bilateral": integrate_perspective_bilateral}
        if method not in perspective:
            raise PhotostereoError(f"method: {method!r} with a camera matrix K is not one of "
                                   f"{', '.join(PERSPECTIVE_METHODS)}")
        function = perspective[method]
        return function(normals, mask, K, **check_keywords(options, function, f"method {method!r} with K"))
    functions = {"lsq": integrate_lsq, "dct": integrate_dct, "fc": integrate_fc,
                 "bilateral": integrate_bilateral}
    function = functions[check_option("method", method, METHODS)]
    return function(normals, mask, **check_keywords(options, function, f"method {method!r}"))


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
