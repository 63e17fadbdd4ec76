"""What the integrators share: their result, input checks, the masked grid and its pair equations.

The pair equations are the trapezoid rule of :mod:`photostereo.integrate`; the
solvers of their normal equations are in :mod:`photostereo.integrate._multigrid`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from photostereo.conventions import UNIT_TOLERANCE, check_array
from photostereo.errors import PhotostereoError
from photostereo.integrate._multigrid import GridLaplacian

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["COMPONENT_PIXELS_LISTED", "IntegrationResult", "height_range"]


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
    components : int
        The 4-connected parts of the integrated pixels. The normals do not tell how
        high separate parts lie relative to one another: ``lsq`` and ``bilateral``
        give each part zero mean height, the perspective methods the mean depth,
        ``dct`` and ``fc`` join them by flat ground across the bounding box. Their
        offsets are arbitrary wherever this is more than 1.
    component_pixels : tuple of int
        The pixel counts of the :data:`COMPONENT_PIXELS_LISTED` largest parts, largest first.
    height_range : dict or None
        Percentiles of the returned height (or depth) over the integrated pixels:
        ``{"min", "p1", "p50", "p99", "max"}``; after
        :func:`~photostereo.integrate.camera_frame_height`, of the camera-frame z.
    weights : dict of str to (H, W) float32, or None
        ``bilateral`` only: the weight of each pixel's one-sided equation toward
        ``"x+"`` (right), ``"x-"`` (left), ``"y+"`` (up) and ``"y-"`` (down), NaN
        outside the mask; ``w["x+"] + w["x-"] = 1``. A weight near 0 marks a
        discontinuity on that side.
    extras : dict
        Method-specific numbers (e.g. the CG iterations of each reweighting step).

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
    >>> from photostereo.integrate import integrate_dct
    >>> height, result = integrate_dct(surface.normals, surface.mask)
    >>> result.method, result.iterations, result.facing_away, round(result.residual, 4)
    ('dct', 0, 0, 0.0002)
    """

    method: str
    iterations: int
    residual: float
    seconds: float
    tolerance: float | None = None
    converged: bool = True
    facing_away: int = 0
    components: int = 1
    component_pixels: tuple = ()
    height_range: dict | None = None
    weights: dict | None = None
    extras: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        state = "converged" if self.converged else "not converged"
        tolerance = f", tolerance {self.tolerance:.1e}" if self.tolerance is not None else ""
        weights = f", weights {sorted(self.weights)}" if self.weights else ""
        return (f"IntegrationResult(method {self.method!r}, {self.iterations} iterations, {state}{tolerance}, "
                f"residual {self.residual:.3g}, {self.seconds:.3g} s{weights})")


def _check_inputs(normals, mask, facing=None) -> tuple[np.ndarray, np.ndarray, int]:
    """Check normals (H, W, 3) and mask (H, W) bool.

    Returns float64 normals, of unit length on the mask, the mask without the pixels
    whose normal faces away (``n_z <= 0``, or not ``facing(normals)`` when that
    callable is given), and how many those were.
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
    normals = _unit_on_mask(normals, mask)
    away = mask & ~(normals[..., 2] > 0 if facing is None else facing(normals))
    if away.all(where=mask):
        raise PhotostereoError(f"normals: all {int(mask.sum())} pixels of the mask face away from the camera "
                               "(n_z <= 0): flipped normals?")
    return normals, mask & ~away, int(away.sum())


COMPONENT_PIXELS_LISTED = 10
"""How many parts' sizes :attr:`IntegrationResult.component_pixels` lists (a mask may have thousands)."""


def _unit_on_mask(normals: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 ``normals`` with the mask's vectors of other than unit length made unit.

    A normals file may hold scaled vectors (an albedo-scaled map, a decoded 8-bit one). The
    slopes do not depend on the length, but the bilateral and perspective weights read ``n_z``
    (the cosine to the view) as if unit. Vectors within :data:`UNIT_TOLERANCE` of unit length
    are kept as they are (float32 normals are unit to about 1e-7), zero vectors stay zero (they
    face away).
    """
    length = np.linalg.norm(normals, axis=-1)
    rescale = mask & (np.abs(length - 1.0) > UNIT_TOLERANCE) & (length > 0)
    if not rescale.any():
        return normals
    normals = normals.copy()
    normals[rescale] /= length[rescale][:, None]
    return normals


def _surface_parts(height: np.ndarray) -> dict:
    """``components`` and ``component_pixels`` of :class:`IntegrationResult` for a returned (H, W) height.

    The parts are the 4-connected components of the finite heights (the pairs of
    the integrators' equations), so that a part's height is tied to itself only.
    """
    labels, count = ndimage.label(np.isfinite(height))  # the default structure is 4-connectivity
    sizes = np.sort(np.bincount(labels.ravel())[1:])[::-1]
    return {"components": int(count), "component_pixels": tuple(int(n) for n in sizes[:COMPONENT_PIXELS_LISTED])}


def height_range(height: np.ndarray) -> dict:
    """``{"min", "p1", "p50", "p99", "max"}`` of a height map's finite values (float), for reports.

    References
    ----------
    .. [1] The ``integration.height_range`` entry of ``report.json`` (README, "What
           OUTDIR holds").

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.integrate import height_range
    >>> height_range(np.array([[0.0, 1.0, np.nan], [2.0, 3.0, 4.0]]))
    {'min': 0.0, 'p1': 0.04, 'p50': 2.0, 'p99': 3.96, 'max': 4.0}
    """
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
    """Trapezoid-rule height differences of every pair (:mod:`photostereo.integrate`).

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


def _solve_pairs(wx, wy, gx, gy, rtol: float, maxiter: int, x0=None, solver=GridLaplacian, progress=None):
    """Minimise ``sum w (z[head] - z[tail] - g)^2`` on the crop: (z (h, w), iterations, converged).

    ``wx``, ``wy``: (h, w) pair weights, 0 off the pairs; ``gx``, ``gy``: targets;
    ``solver``: a class of :mod:`photostereo.integrate._multigrid`; ``progress``: the
    solve's callback (:meth:`~photostereo.integrate._multigrid.GridLaplacian.solve`).
    ``z`` is 0 off the mask and has an arbitrary offset per component.
    """
    return solver(wx, wy).solve_grid(_normal_equations_rhs(wx, wy, gx, gy), x0, rtol, maxiter, progress)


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


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2))) if values.size else 0.0


def _retimed(result: IntegrationResult, start: float, **changes) -> IntegrationResult:
    return replace(result, seconds=time.perf_counter() - start, **changes)
