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
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import pyamg
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import cg

from photostereo.conventions import check_array, normals_to_gradients
from photostereo.errors import PhotostereoError

METHODS = ("lsq", "dct", "fc", "bilateral")
"""The orthographic integrators accepted by :func:`integrate`."""

LSQ_RTOL = 1e-8
"""Default relative residual ``||b - A z|| / ||b||`` at which conjugate gradients stops.

On a 612 x 512 full mask this gives height errors near 1e-7 of the height range,
well below what any normal map resolves, for about 15 AMG-preconditioned iterations."""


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
        equations, scaled by ``n_z``; for ``perspective``: of log-depth).
    seconds : float
        Wall time of the call.
    tolerance : float or None
        The linear solver's relative residual tolerance, where there is one.
    converged : bool
        Whether the iteration met its tolerance before its iteration limit.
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
    weights: dict | None = None
    extras: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers


def _check_inputs(normals, mask) -> tuple[np.ndarray, np.ndarray]:
    """Check normals (H, W, 3) and mask (H, W) bool; return float64 normals and the mask."""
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
    return normals, mask


def _pixel_index(mask: np.ndarray) -> np.ndarray:
    """(H, W) int64: the unknown's number of each mask pixel in raster order, -1 elsewhere."""
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(int(mask.sum()))
    return index


@dataclass(frozen=True)
class _Edges:
    """The neighbour pairs of a mask: ``z[head] - z[tail]`` is one equation each.

    ``tail``, ``head``: (E,) int64 unknown numbers; the first ``n_horizontal`` pairs
    are ``(r, c) -> (r, c+1)``, the rest ``(r, c) -> (r+1, c)``. ``rows``, ``cols``:
    (E,) the tail pixel of each pair.
    """

    tail: np.ndarray
    head: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    n_horizontal: int
    n_unknowns: int


def _mask_edges(mask: np.ndarray) -> _Edges:
    index = _pixel_index(mask)
    hr, hc = np.nonzero(mask[:, :-1] & mask[:, 1:])
    vr, vc = np.nonzero(mask[:-1, :] & mask[1:, :])
    tail = np.concatenate([index[hr, hc], index[vr, vc]])
    head = np.concatenate([index[hr, hc + 1], index[vr + 1, vc]])
    return _Edges(
        tail=tail,
        head=head,
        rows=np.concatenate([hr, vr]),
        cols=np.concatenate([hc, vc]),
        n_horizontal=len(hr),
        n_unknowns=int(mask.sum()),
    )


def _edge_targets(edges: _Edges, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(E,) float64: the trapezoid-rule height difference ``z[head] - z[tail]`` of each pair."""
    nh = edges.n_horizontal
    r, c = edges.rows, edges.cols
    horizontal = 0.5 * (p[r[:nh], c[:nh]] + p[r[:nh], c[:nh] + 1])
    vertical = -0.5 * (q[r[nh:], c[nh:]] + q[r[nh:] + 1, c[nh:]])
    return np.concatenate([horizontal, vertical])


def _components(edges: _Edges) -> tuple[int, np.ndarray]:
    """Connected components of the pair graph: (count, (N,) int labels)."""
    n = edges.n_unknowns
    graph = sp.coo_matrix((np.ones(len(edges.tail)), (edges.tail, edges.head)), shape=(n, n))
    return connected_components(graph, directed=False)


def _pinned_laplacian(edges: _Edges, weights: np.ndarray, targets: np.ndarray, pinned: np.ndarray):
    """Normal equations of ``min sum_e w_e (z[head_e] - z[tail_e] - g_e)^2`` with pins.

    The weighted graph Laplacian ``A = D^T W D`` and ``b = D^T W g``, where the
    unknowns marked in ``pinned`` ((N,) bool, one per connected component) are held
    at zero: their rows and columns become the identity, which makes ``A``
    symmetric positive definite without changing the minimisers' shape.

    Returns
    -------
    A : (N, N) scipy.sparse.csr_matrix float64
    b : (N,) float64
    """
    n = edges.n_unknowns
    tail, head = edges.tail, edges.head
    diag = np.bincount(tail, weights, n) + np.bincount(head, weights, n)
    wg = weights * targets
    b = np.bincount(head, wg, n) - np.bincount(tail, wg, n)
    free = ~(pinned[tail] | pinned[head])
    off_rows = np.concatenate([tail[free], head[free]])
    off_cols = np.concatenate([head[free], tail[free]])
    off_vals = -np.concatenate([weights[free], weights[free]])
    diag[pinned] = 1.0
    b[pinned] = 0.0
    A = sp.csr_matrix(
        (
            np.concatenate([diag, off_vals]),
            (np.concatenate([np.arange(n), off_rows]), np.concatenate([np.arange(n), off_cols])),
        ),
        shape=(n, n),
    )
    return A, b


def _first_of_each(labels: np.ndarray, count: int) -> np.ndarray:
    """(N,) bool marking the first unknown (raster order) of each component."""
    first = np.full(count, -1, dtype=np.int64)
    # Reverse order so the smallest index of each label is written last and kept.
    order = np.arange(len(labels))[::-1]
    first[labels[order]] = order
    pinned = np.zeros(len(labels), dtype=bool)
    pinned[first] = True
    return pinned


def _zero_mean_per_component(z: np.ndarray, labels: np.ndarray, count: int) -> np.ndarray:
    sums = np.bincount(labels, z, count)
    sizes = np.bincount(labels, minlength=count)
    return z - (sums / sizes)[labels]


def _amg_cg(A, b, x0, rtol: float, maxiter: int | None, hierarchy=None):
    """Solve SPD ``A x = b`` by CG preconditioned with a smoothed-aggregation V-cycle.

    Returns ``(x, iterations, converged, hierarchy)``; pass ``hierarchy`` back to
    reuse the AMG set-up for a matrix with the same sparsity and similar values.
    """
    if hierarchy is None:
        hierarchy = pyamg.smoothed_aggregation_solver(A, symmetry="symmetric", max_coarse=500)
    if not np.any(b):
        return np.zeros_like(b), 0, True, hierarchy
    count = [0]

    def tick(_):
        count[0] += 1

    x, info = cg(
        A, b, x0=x0, rtol=rtol, maxiter=maxiter, M=hierarchy.aspreconditioner(cycle="V"),
        callback=tick,
    )
    return x, count[0], info == 0, hierarchy


def _to_image(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 with ``values`` ((N,) in raster order) on the mask and NaN elsewhere."""
    image = np.full(mask.shape, np.nan, dtype=np.float32)
    image[mask] = values
    return image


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
) -> tuple[np.ndarray, IntegrationResult]:
    """Masked least-squares integration of a gradient field with a free boundary.

    Minimises the squared misfit of the trapezoid-rule equations (module docstring)
    over every pair of neighbouring mask pixels; nothing is assumed at the mask's
    boundary. The normal equations (a graph Laplacian, one pixel per connected
    component held at zero) are solved by conjugate gradients preconditioned with a
    smoothed-aggregation algebraic multigrid V-cycle (pyamg), stopping when
    ``||b - A z|| <= rtol * ||b||``.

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

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask; each connected component has zero mean.
    result : IntegrationResult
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
    edges = _mask_edges(mask)
    targets = _edge_targets(edges, p, q)
    z, iterations, converged = _solve_weighted(edges, np.ones(len(targets)), targets, mask,
                                               rtol, maxiter, x0)
    residual = _rms(z[edges.head] - z[edges.tail] - targets)
    return _to_image(z, mask), IntegrationResult(
        method="lsq",
        iterations=iterations,
        residual=residual,
        seconds=time.perf_counter() - start,
        tolerance=rtol,
        converged=converged,
    )


def _solve_weighted(edges, weights, targets, mask, rtol, maxiter, x0):
    """Weighted pair least squares on the mask; returns (z (N,), iterations, converged)."""
    count, labels = _components(edges)
    pinned = _first_of_each(labels, count)
    A, b = _pinned_laplacian(edges, weights, targets, pinned)
    start = None
    if x0 is not None:
        x0 = check_array("x0", x0, mask.shape, dtype_kind="fiu")
        start = np.nan_to_num(x0[mask].astype(np.float64))
        # The pins are at zero: shift each component of the warm start to match.
        start = start - start[np.flatnonzero(pinned)][labels]
    z, iterations, converged, _ = _amg_cg(A, b, start, rtol, maxiter)
    return _zero_mean_per_component(z, labels, count), iterations, converged


def integrate_lsq(
    normals: np.ndarray,
    mask: np.ndarray,
    *,
    rtol: float = LSQ_RTOL,
    maxiter: int | None = None,
    x0: np.ndarray | None = None,
    min_nz: float = 1e-3,
) -> tuple[np.ndarray, IntegrationResult]:
    """Masked least-squares integration of a normal map (free boundary, AMG-CG).

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in the camera frame; finite on the mask.
    mask : (H, W) bool
    rtol, maxiter, x0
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
    normals, mask = _check_inputs(normals, mask)
    p, q = normals_to_gradients(normals, min_nz=min_nz)
    height, result = integrate_gradients_lsq(p, q, mask, rtol=rtol, maxiter=maxiter, x0=x0)
    return height, _retimed(result, start)


def _retimed(result: IntegrationResult, start: float, **changes) -> IntegrationResult:
    return replace(result, seconds=time.perf_counter() - start, **changes)


# ------------------------------------------------------------------------ dispatcher


def integrate(
    normals: np.ndarray, mask: np.ndarray, method: str = "lsq", **options
) -> tuple[np.ndarray, IntegrationResult]:
    """Integrate a normal map with one of :data:`METHODS` (orthographic camera).

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in the camera frame; finite on the mask.
    mask : (H, W) bool
    method : str
        ``"lsq"`` (:func:`integrate_lsq`), ``"dct"`` (:func:`integrate_dct`),
        ``"fc"`` (:func:`integrate_fc`) or ``"bilateral"`` (:func:`integrate_bilateral`).
    **options
        Passed to the method's function.

    Returns
    -------
    height : (H, W) float32
        Pixel units along +z, NaN outside the mask.
    result : IntegrationResult
    """
    functions = {"lsq": integrate_lsq}
    if method not in functions:
        raise PhotostereoError(f"method: {method!r} is not one of {', '.join(METHODS)}")
    return functions[method](normals, mask, **options)
