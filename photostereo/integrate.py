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
from pyamg import amg_core
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from photostereo.conventions import check_array, normals_to_gradients
from photostereo.errors import PhotostereoError

METHODS = ("lsq", "dct", "fc", "bilateral")
"""The orthographic integrators accepted by :func:`integrate`."""

LSQ_RTOL = 1e-8
"""Default relative residual ``||b - A z|| / ||b||`` at which conjugate gradients stops.

On a 612 x 512 full mask this gives height errors near 3e-8 of the height range (the
float32 output's resolution), well below what any normal map resolves, for about
10 AMG-preconditioned iterations."""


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


class _PinnedLaplacian:
    """Normal equations of ``min sum_e w_e (z[head_e] - z[tail_e] - g_e)^2`` with pins.

    The weighted graph Laplacian ``A = D^T W D`` and ``b = D^T W g``, where the
    unknowns marked in ``pinned`` ((N,) bool, one per connected component) are held
    at zero: their rows and columns become the identity, which makes ``A``
    symmetric positive definite without changing the minimisers' shape. The
    sparsity pattern is built once; :meth:`assemble` only fills in values, so that
    reweighting loops do not re-sort the matrix.
    """

    def __init__(self, edges: _Edges, pinned: np.ndarray):
        n = edges.n_unknowns
        self.edges, self.pinned = edges, pinned
        self.free = ~(pinned[edges.tail] | pinned[edges.head])
        tail, head = edges.tail[self.free], edges.head[self.free]
        rows = np.concatenate([np.arange(n), tail, head])
        cols = np.concatenate([np.arange(n), head, tail])
        # Entries are distinct, so CSR conversion only permutes them; remember how.
        order = sp.csr_matrix((np.arange(1, len(rows) + 1, dtype=np.float64), (rows, cols)),
                              shape=(n, n))
        self.pattern = order
        self.permutation = order.data.astype(np.int64) - 1

    def assemble(self, weights: np.ndarray, targets: np.ndarray):
        """Return ``(A, b)``: (N, N) csr_matrix float64 and (N,) float64 for these pairs."""
        edges, n = self.edges, self.edges.n_unknowns
        tail, head = edges.tail, edges.head
        diag = np.bincount(tail, weights, n) + np.bincount(head, weights, n)
        wg = weights * targets
        b = np.bincount(head, wg, n) - np.bincount(tail, wg, n)
        diag[self.pinned] = 1.0
        b[self.pinned] = 0.0
        off = -weights[self.free]
        values = np.concatenate([diag, off, off])
        A = self.pattern.copy()
        A.data = values[self.permutation]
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


class _Multigrid:
    """Algebraic multigrid V-cycle (a preconditioner) whose values can be refreshed.

    The interpolation comes from a classical (Ruge-Stuben) AMG set-up; on these
    graph Laplacians it needed fewer iterations and half the set-up time of
    smoothed aggregation, and it stays good when pair weights span 1e-4 to 2.
    :meth:`refresh` keeps that interpolation but recomputes the coarse operators
    (``R A P``) and the coarsest pseudo-inverse for a matrix with the same graph
    and new values: a fraction of a new set-up, and, for the reweighted matrices
    of :func:`integrate_bilateral`, a far better preconditioner than the old
    operators. Smoothing is one forward and one backward Gauss-Seidel sweep.
    """

    def __init__(self, A):
        hierarchy = pyamg.ruge_stuben_solver(A, interpolation="direct", max_coarse=_COARSEST)
        self.P = [level.P for level in hierarchy.levels[:-1]]
        self.R = [level.R for level in hierarchy.levels[:-1]]
        self._use([level.A for level in hierarchy.levels])

    def refresh(self, A) -> "_Multigrid":
        """Use the matrix ``A`` (same graph as the set-up's) and its Galerkin coarse operators."""
        operators = [A]
        for P, R in zip(self.P, self.R):
            operators.append((R @ operators[-1] @ P).tocsr())
        return self._use(operators)

    def _use(self, operators) -> "_Multigrid":
        self.A = operators
        self.coarsest = np.linalg.pinv(operators[-1].toarray(), hermitian=True)
        return self

    def __call__(self, b: np.ndarray, level: int = 0) -> np.ndarray:
        """One V-cycle from zero for ``A x = b``: (N,) float64."""
        # pyamg's own aspreconditioner computes two vector norms per cycle with BLAS,
        # which is what costs most on a busy machine (see _dot); its relaxation
        # wrappers re-check their arguments on every call.
        if level == len(self.A) - 1:
            return self.coarsest @ b
        A = self.A[level]
        x = np.zeros_like(b)
        n = len(b)
        amg_core.gauss_seidel(A.indptr, A.indices, A.data, x, b, 0, n, 1)
        x += self.P[level] @ self(self.R[level] @ (b - A @ x), level + 1)
        amg_core.gauss_seidel(A.indptr, A.indices, A.data, x, b, n - 1, -1, -1)
        return x


_COARSEST = 100
"""Size at which the multigrid hierarchy stops coarsening (solved by a pseudo-inverse)."""


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    # einsum, not np.dot: on a busy machine a threaded BLAS dot of 1e5 numbers
    # can cost milliseconds (thread hand-off), more than the whole V-cycle.
    return float(np.einsum("i,i->", a, b))


def _pcg(A, b, x0, preconditioner, rtol: float, maxiter: int):
    """Preconditioned conjugate gradients; stops at ``||b - A x|| <= rtol ||b||``.

    Returns ``(x, iterations, converged)``.
    """
    x = np.zeros_like(b) if x0 is None else np.array(x0, dtype=np.float64)
    r = b - A @ x
    limit = rtol * np.sqrt(_dot(b, b))
    if np.sqrt(_dot(r, r)) <= limit:
        return x, 0, True
    z = preconditioner(r)
    direction = z.copy()
    rz = _dot(r, z)
    for iteration in range(1, maxiter + 1):
        a_direction = A @ direction
        step = rz / _dot(direction, a_direction)
        x += step * direction
        r -= step * a_direction
        if np.sqrt(_dot(r, r)) <= limit:
            return x, iteration, True
        z = preconditioner(r)
        rz, rz_old = _dot(r, z), rz
        direction *= rz / rz_old
        direction += z
    return x, maxiter, False


def _amg_cg(A, b, x0, rtol: float, maxiter: int | None, multigrid=None):
    """Solve SPD ``A x = b`` by CG preconditioned with an AMG V-cycle.

    ``maxiter`` defaults to ``10 N``. Returns ``(x, iterations, converged,
    multigrid)``; pass ``multigrid`` (a :class:`_Multigrid`) back to reuse its
    set-up for a matrix with the same graph (refresh it first for new values).
    """
    if multigrid is None:
        multigrid = _Multigrid(A)
    if not np.any(b):
        return np.zeros_like(b), 0, True, multigrid
    x, iterations, converged = _pcg(A, b, x0, multigrid, rtol,
                                    10 * len(b) if maxiter is None else int(maxiter))
    return x, iterations, converged, multigrid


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
    A, b = _PinnedLaplacian(edges, pinned).assemble(weights, targets)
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


# ------------------------------------------------------------- rectangular domains


def _bounding_box(mask: np.ndarray) -> tuple[slice, slice]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _box_gradients(normals, mask, min_nz):
    """Gradients on the mask's bounding box, zero on box pixels outside the mask."""
    box = _bounding_box(mask)
    p, q = normals_to_gradients(np.where(mask[..., None], normals, 0.0)[box], min_nz=min_nz)
    inside = mask[box]
    return box, np.where(inside, p, 0.0), np.where(inside, q, 0.0)


def _finish_box(z_box, box, mask, p, q, method, start, iterations=0):
    """Zero mean on the mask, NaN elsewhere; the residual of the mask's pair equations."""
    z = np.zeros(mask.shape)
    z[box] = z_box
    values = z[mask]
    values = values - values.mean()
    edges = _mask_edges(mask)
    full_p = np.zeros(mask.shape)
    full_q = np.zeros(mask.shape)
    full_p[box], full_q[box] = p, q
    targets = _edge_targets(edges, full_p, full_q)
    residual = _rms(values[edges.head] - values[edges.tail] - targets)
    return _to_image(values, mask), IntegrationResult(
        method=method, iterations=iterations, residual=residual,
        seconds=time.perf_counter() - start,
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
    normals, mask = _check_inputs(normals, mask)
    box, p, q = _box_gradients(normals, mask, min_nz)
    return _finish_box(poisson_dct(p, q), box, mask, p, q, "dct", start)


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
    normals, mask = _check_inputs(normals, mask)
    box, p, q = _box_gradients(normals, mask, min_nz)
    return _finish_box(frankot_chellappa(p, q), box, mask, p, q, "fc", start)


# ------------------------------------------------------ bilateral normal integration

BILATERAL_TOL = 3e-4
"""Default stopping rule of :func:`integrate_bilateral`: the reweighting stops once a
step moves the height by less than this RMS fraction of its range.

The height, not the energy: the energy is dominated by the few grazing pixels of
a silhouette, whose weights flip from step to step, so its relative change
stopped the iteration after anything from 16 to 150 steps. On the DiLiGenT
crops this rule takes 3 to 15 steps."""

BILATERAL_WEIGHT_FLOOR = 1e-4
"""Smallest weight of a neighbour pair in :func:`integrate_bilateral`.

Keeps every pair of the mask in the system, so the graph (and its pins) never
changes; across a found discontinuity it only settles the constant part of the
jump, which the normals cannot tell."""


def _one_sided_residuals(z: np.ndarray, edges: _Edges, p: np.ndarray, q: np.ndarray):
    """Misfit of each pixel's four one-sided equations at ``z``; 0 where the neighbour is missing.

    Returns ``right, left, up, down``: (N,) float64, e.g. ``right = z[r, c+1] - z[r, c] - p``,
    ``left = z[r, c] - z[r, c-1] - p``, ``up = z[r-1, c] - z[r, c] - q`` and
    ``down = z[r, c] - z[r+1, c] - q``.
    """
    n, nh = edges.n_unknowns, edges.n_horizontal
    t, h = edges.tail, edges.head
    d = z[h] - z[t]
    right = np.zeros(n)
    left = np.zeros(n)
    up = np.zeros(n)
    down = np.zeros(n)
    right[t[:nh]] = d[:nh] - p[t[:nh]]
    left[h[:nh]] = d[:nh] - p[h[:nh]]
    # Vertical pairs run down a column (head below tail), so z[tail] - z[head] = -d.
    down[t[nh:]] = -d[nh:] - q[t[nh:]]
    up[h[nh:]] = -d[nh:] - q[h[nh:]]
    return right, left, up, down


def _bilateral_weights(residuals, k: float):
    """Weights of the right and the upper equation, ``sigmoid(k (r_-^2 - r_+^2))``, (N,) float64.

    ``residuals`` are those of :func:`_one_sided_residuals`. The side whose one-sided
    equation fits worse is taken as the discontinuous one; the left and the lower
    equation get ``1 -`` these.
    """
    right, left, up, down = residuals
    # sigmoid(t) = (1 + tanh(t / 2)) / 2, three times faster than scipy's expit here.
    return (0.5 + 0.5 * np.tanh(0.5 * k * (left**2 - right**2)),
            0.5 + 0.5 * np.tanh(0.5 * k * (down**2 - up**2)))


def _bilateral_pairs(edges: _Edges, w_right, w_up, p, q):
    """Pair weights and targets of the weighted one-sided equations, merged per pair.

    A horizontal pair collects the tail's right equation ``z[h] - z[t] = p[t]``
    (weight ``w_right[t]``) and the head's left one ``z[h] - z[t] = p[h]`` (weight
    ``1 - w_right[h]``); a vertical pair (head below) the tail's lower equation
    ``z[h] - z[t] = -q[t]`` and the head's upper one ``z[h] - z[t] = -q[h]``.

    Returns
    -------
    weights, targets : (E,) float64
        ``sum_e weights_e (z[head] - z[tail] - targets_e)^2`` is the energy up to a
        constant; weights are floored at :data:`BILATERAL_WEIGHT_FLOOR`.
    """
    nh = edges.n_horizontal
    t, h = edges.tail, edges.head
    w_tail = np.concatenate([w_right[t[:nh]], 1.0 - w_up[t[nh:]]])
    w_head = np.concatenate([1.0 - w_right[h[:nh]], w_up[h[nh:]]])
    g_tail = np.concatenate([p[t[:nh]], -q[t[nh:]]])
    g_head = np.concatenate([p[h[:nh]], -q[h[nh:]]])
    weights = w_tail + w_head
    targets = (w_tail * g_tail + w_head * g_head) / np.maximum(weights, 1e-300)
    return np.maximum(weights, BILATERAL_WEIGHT_FLOOR), targets


def _bilateral_energy(residuals, w_right, w_up) -> float:
    """The weighted sum of squared one-sided misfits (``residuals`` of :func:`_one_sided_residuals`)."""
    right, left, up, down = residuals
    return float(
        np.sum(w_right * right**2 + (1.0 - w_right) * left**2)
        + np.sum(w_up * up**2 + (1.0 - w_up) * down**2)
    )


def integrate_bilateral(
    normals: np.ndarray,
    mask: np.ndarray,
    *,
    k: float = 2.0,
    max_iter: int = 150,
    tol: float = BILATERAL_TOL,
    cg_rtol: float = 1e-6,
    cg_maxiter: int | None = 20,
    cg_step_reduction: float = 0.1,
    x0: np.ndarray | None = None,
    min_nz: float = 1e-3,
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
    iterations), preconditioned by the first step's AMG interpolation with coarse
    operators recomputed for the step's weights (:class:`_Multigrid`). The loop
    stops when a step moves the height by less than ``tol`` (RMS, relative to the
    height range), or after ``max_iter`` steps; a last solve to ``cg_rtol`` with
    the final weights and a new AMG set-up gives the returned height.

    Two choices differ from the paper, both because on planes meeting at a step
    the paper's form glued the boundary column of the steeper plane to the other
    side: the sigmoid compares the squared misfits of the two one-sided equations,
    not the squared height differences (which makes a steep but smooth surface look
    discontinuous), and the equations are in gradient form rather than multiplied
    by ``n_z`` (which under-weights steep surfaces).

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
        which the iteration stops (default :data:`BILATERAL_TOL`).
    cg_rtol : float
        Relative residual tolerance of the first and the last linear solve (and of
        every step when ``cg_maxiter`` is None).
    cg_maxiter : int or None
        Most CG iterations per reweighting step; None solves every step to
        ``cg_rtol`` (exact IRLS, several times slower, same result on the tests).
    cg_step_reduction : float
        Factor by which each step's CG cuts the residual of its warm start.
    x0 : (H, W) float, optional
        Start height (e.g. from ``lsq``), replacing the first, equal-weight solve.
    min_nz : float
        ``n_z`` is clipped below at this value for the slopes ``-n_x / n_z``.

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
    normals, mask = _check_inputs(normals, mask)
    for name, value in (("k", k), ("tol", tol), ("cg_rtol", cg_rtol), ("cg_step_reduction", cg_step_reduction)):
        if not (np.isfinite(value) and value > 0):
            raise PhotostereoError(f"{name}: must be a positive number, got {value}")
    if int(max_iter) < 1:
        raise PhotostereoError(f"max_iter: must be at least 1, got {max_iter}")
    p_map, q_map = normals_to_gradients(normals, min_nz=min_nz)
    p, q = p_map[mask], q_map[mask]
    edges = _mask_edges(mask)
    count, labels = _components(edges)
    pinned = _first_of_each(labels, count)

    if cg_maxiter is not None and int(cg_maxiter) < 1:
        raise PhotostereoError(f"cg_maxiter: must be at least 1 or None, got {cg_maxiter}")
    system = _PinnedLaplacian(edges, pinned)
    multigrid = None
    cg_iterations = []
    if x0 is None:
        half = np.full(edges.n_unknowns, 0.5)
        A, b = system.assemble(*_bilateral_pairs(edges, half, half, p, q))
        z, its, _, multigrid = _amg_cg(A, b, None, cg_rtol, None)
        cg_iterations.append(its)
    else:
        x0 = check_array("x0", x0, mask.shape, dtype_kind="fiu")
        z = np.nan_to_num(x0[mask].astype(np.float64))
        z = z - z[np.flatnonzero(pinned)][labels]
    residuals = _one_sided_residuals(z, edges, p, q)
    w_right, w_up = _bilateral_weights(residuals, k)
    energies = [_bilateral_energy(residuals, w_right, w_up)]
    changes = []
    converged = False
    steps = 0
    for steps in range(1, int(max_iter) + 1):
        A, b = system.assemble(*_bilateral_pairs(edges, w_right, w_up, p, q))
        multigrid = _Multigrid(A) if multigrid is None else multigrid.refresh(A)
        if cg_maxiter is None:
            step_rtol, step_maxiter = cg_rtol, None
        else:
            # Solve each step only as far as the weights are right: cut the
            # residual of the warm start by the factor cg_step_reduction.
            misfit = b - A @ z
            step_rtol = max(cg_step_reduction * np.sqrt(_dot(misfit, misfit) / max(_dot(b, b), 1e-300)),
                            cg_rtol)
            step_maxiter = cg_maxiter
        previous = z
        z, its, _, _ = _amg_cg(A, b, z, step_rtol, step_maxiter, multigrid)
        cg_iterations.append(its)
        changes.append(_rms(z - previous) / max(float(np.ptp(z)), 1e-300))
        residuals = _one_sided_residuals(z, edges, p, q)
        w_right, w_up = _bilateral_weights(residuals, k)
        energies.append(_bilateral_energy(residuals, w_right, w_up))
        if changes[-1] <= tol:
            converged = True
            break
    if cg_maxiter is not None:
        A, b = system.assemble(*_bilateral_pairs(edges, w_right, w_up, p, q))
        # A new set-up: the interpolation of the first step's equal weights does not
        # know the found discontinuities, and CG to cg_rtol needed 5x the iterations.
        z, its, _, _ = _amg_cg(A, b, z, cg_rtol, None)
        cg_iterations.append(its)
        energies.append(_bilateral_energy(_one_sided_residuals(z, edges, p, q), w_right, w_up))

    z = _zero_mean_per_component(z, labels, count)
    weight_maps = {
        "x+": _to_image(w_right, mask),
        "x-": _to_image(1.0 - w_right, mask),
        "y+": _to_image(w_up, mask),
        "y-": _to_image(1.0 - w_up, mask),
    }
    return _to_image(z, mask), IntegrationResult(
        method="bilateral",
        iterations=steps,
        residual=float(np.sqrt(energies[-1] / max(2 * len(edges.tail), 1))),
        seconds=time.perf_counter() - start,
        tolerance=cg_rtol,
        converged=converged,
        weights=weight_maps,
        extras={"k": k, "tol": tol, "cg_maxiter": cg_maxiter, "cg_iterations": cg_iterations,
                "energies": energies, "height_changes": changes},
    )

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
        If K is not of that form, or its principal point lies outside the image
        (the matrix of another resolution or an uncropped frame).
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
    return K


def _rays(K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) float64: ``K^-1 (col, row, 1)`` per pixel, OpenCV camera frame (z forward)."""
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    pixels = np.stack([cols, rows, np.ones_like(cols)], axis=-1)
    return pixels @ np.linalg.inv(K).T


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
    # A visible point's normal faces the camera, so m . ray < 0; clip it away from 0.
    facing = np.minimum(np.einsum("hwc,hwc->hw", m, rays) / length, -min_cos) * length
    k_inv = np.linalg.inv(K)
    g_col = -(m @ k_inv[:, 0]) / facing
    g_row = -(m @ k_inv[:, 1]) / facing
    return g_col, g_row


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
    :func:`integrate_gradients_lsq` (free boundary, AMG-CG) and exponentiates.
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
        the pixel units of the orthographic heights.
    rtol, maxiter
        See :func:`integrate_gradients_lsq`.
    min_cos : float
        See :func:`log_depth_gradients`.

    Returns
    -------
    depth : (H, W) float32
        Distance along the optical axis (> 0), NaN outside the mask. Camera-frame
        points follow from :func:`backproject`.
    result : IntegrationResult
        ``method`` is ``"perspective"``; ``residual`` is in log-depth per pixel.
    """
    start = time.perf_counter()
    normals, mask = _check_inputs(normals, mask)
    K = check_camera_matrix(K, mask.shape)
    if mean_depth is None:
        mean_depth = float(K[0, 0])
    if not (np.isfinite(mean_depth) and mean_depth > 0):
        raise PhotostereoError(f"mean_depth: must be a positive number, got {mean_depth}")
    g_col, g_row = log_depth_gradients(np.where(mask[..., None], normals, 0.0), K, min_cos)
    # integrate_gradients_lsq takes d/dx (x = +col) and d/dy (y = -row).
    log_depth, lsq = integrate_gradients_lsq(g_col, -g_row, mask, rtol=rtol, maxiter=maxiter)
    depth = np.exp(log_depth.astype(np.float64))
    count, labels = _components(_mask_edges(mask))
    values = depth[mask]
    values *= mean_depth / (np.bincount(labels, values, count) / np.bincount(labels))[labels]
    return _to_image(values, mask), _retimed(lsq, start, method="perspective")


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
    functions = {"lsq": integrate_lsq, "dct": integrate_dct, "fc": integrate_fc,
                 "bilateral": integrate_bilateral}
    if method not in functions:
        raise PhotostereoError(f"method: {method!r} is not one of {', '.join(METHODS)}")
    return functions[method](normals, mask, **options)
