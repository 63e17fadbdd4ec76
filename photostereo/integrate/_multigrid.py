"""Multigrid solvers for the weighted graph Laplacians of a masked pixel grid.

The systems of :mod:`photostereo.integrate` are all of one kind: minimise
``sum_e w_e (z[head_e] - z[tail_e] - g_e)^2`` over the pairs of 4-neighbouring
pixels of a mask. Their normal equations ``A z = b`` are a weighted graph
Laplacian, given here by two (H, W) arrays of pair weights,

* ``wx[r, c]``: the pair ``(r, c), (r, c+1)`` (0 in the last column, or where
  either pixel is outside the mask),
* ``wy[r, c]``: the pair ``(r, c), (r+1, c)`` (0 in the last row, likewise).

``A`` is singular (constant on each connected component) and ``b`` sums to zero on
each component, so the system is consistent and conjugate gradients solves it as
it stands; the caller fixes each component's offset.

Both solvers are aggregation multigrid after Notay's AGMG: piecewise-constant
interpolation from aggregates of cells, and Galerkin coarse operators ``P^T A P``
(sums of the fine entries between two aggregates, no sparse-matrix products),
inside flexible conjugate gradients. One Gauss-Seidel sweep smooths before and
one, in reverse order, after each coarse correction. Levels of at most
:data:`COARSEST` unknowns are solved by a dense Cholesky factorisation (one unknown
per component held at zero). They differ in their aggregates and cycle:

* :class:`GridLaplacian`: the 2 x 2 blocks of the grid, so that every level is
  again a grid and its kernels need no index arrays (red-black Gauss-Seidel).
  Piecewise-constant interpolation needs Krylov acceleration on every level to
  converge independently of the number of levels: the K-cycle (two flexible-CG
  steps per coarse level, Notay and Vassilevski 2008). Right for equal weights
  (least squares): about 12 iterations to 1e-8 at 612 x 512.
* :class:`PairwiseLaplacian`: two passes of pairwise matching along each cell's
  strongest coupling, never across a weak one, on compressed sparse rows, with
  the K-cycle compiled whole. Right for weights that vary by orders of magnitude
  (the discontinuities of bilateral integration): fixed blocks glue the two sides
  of a jump together (pot1's last system: 265 iterations against 14). On the last
  systems of the bilateral runs of nine DiLiGenT crops the K-cycle took 11-14 CG
  iterations to 1e-6 and 17-19 to 1e-8, where the V-cycle with scaled coarse
  corrections took 18-73 and 30-105; a K-cycle iteration costs about two of those.
  ``compiled_cycle`` selects the plain V-cycle (0), that scaled V-cycle (1;
  each coarse correction times the factor that minimises the energy along it,
  the first step of the K-cycle without its second) or the K-cycle (2), which
  is tested against the Python one.

Everything that touches pixels is compiled with numba; the cycle itself is Python.
"""

from __future__ import annotations

import numba
import numpy as np

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["STRONG_COUPLING", "DENSE_AT_MOST", "GridLaplacian", "PairwiseLaplacian"]


COARSEST = 200
"""A level with at most this many unknowns (grid cells) is solved directly."""

K_CYCLE_RESIDUAL_RATIO = 0.25
"""The K-cycle skips its second coarse step when the first cut the residual this much."""

K_CYCLE_CANCELLATION = 1e-8
"""The K-cycle drops its second step when that step adds less than this fraction of
new energy (``rho2 / (c2' A c2)``), below which ``rho2`` is mostly rounding error."""

STRONG_COUPLING = 0.25
"""Pairwise matching joins cells ``i, j`` only if ``-a_ij >= STRONG_COUPLING * max_k -a_ik``
and likewise for row ``j``."""

DENSE_AT_MOST = 1000
"""A stalled last level of more unknowns is smoothed rather than factorised."""

STALLED = 0.9
"""Coarsening stops when a level would keep this fraction of its unknowns."""

PROGRESS_STEPS = 100
"""A solve given a ``progress`` callback reports ``(done, PROGRESS_STEPS)``: the
fraction of the way from its start to its tolerance in log residual, which CG
covers at a roughly constant rate, so the time remaining follows from it."""

PROGRESS_EVERY = 4
"""With a ``progress`` callback, the compiled solve reports after every so many CG iterations."""

_JIT = {"nopython": True, "cache": True, "nogil": True}


def _log_residual_progress(progress, start: float, limit: float):
    """``report(norm)``: ``progress(done, PROGRESS_STEPS)`` for a residual of norm ``norm`` on the
    way from ``start`` to ``limit`` (at most ``PROGRESS_STEPS - 1`` until the solve ends)."""
    span = np.log(start / limit)

    def report(norm: float) -> None:
        done = int(PROGRESS_STEPS * np.log(start / max(norm, 1e-300)) / span)
        progress(min(max(done, 0), PROGRESS_STEPS - 1), PROGRESS_STEPS)

    return report


# ------------------------------------------------------------- vector kernels (1-D)


@numba.jit(**_JIT)
def _dot(a, b):
    s = 0.0
    for i in range(a.size):
        s += a[i] * b[i]
    return s


@numba.jit(**_JIT)
def _axpy(alpha, x, y):
    """y += alpha x."""
    for i in range(x.size):
        y[i] += alpha * x[i]


@numba.jit(**_JIT)
def _combine(a, x, b, y, out):
    """out = a x + b y (``out`` may be ``x`` or ``y``)."""
    for i in range(x.size):
        out[i] = a * x[i] + b * y[i]


@numba.jit(**_JIT)
def _remove_component_means(x, labels, sizes):
    """Subtract from ``x`` (N,) float64, in place, its mean over each connected component
    (``labels`` (N,) int64, -1 on unknowns without a pair, left as they are; ``sizes``
    (C,) float64)."""
    sums = np.zeros(sizes.size)
    for i in range(x.size):
        if labels[i] >= 0:
            sums[labels[i]] += x[i]
    for i in range(x.size):
        if labels[i] >= 0:
            x[i] -= sums[labels[i]] / sizes[labels[i]]


@numba.jit(**_JIT)
def _root(parent, i):
    """The root of ``i`` in the union-find forest ``parent`` (N,) int64, halving the path on the way."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@numba.jit(**_JIT)
def _join(parent, in_pair, a, b):
    """Put unknowns ``a`` and ``b`` in one component; the smaller root stays a root."""
    in_pair[a], in_pair[b] = True, True
    root_a, root_b = _root(parent, a), _root(parent, b)
    if root_a < root_b:
        parent[root_b] = root_a
    elif root_b < root_a:
        parent[root_a] = root_b


@numba.jit(**_JIT)
def _forest_components(parent, in_pair):
    """Labels (N,) int64 and sizes (C,) float64 of a union-find forest whose roots are each tree's
    smallest unknown: components numbered in the order of their first unknown, -1 outside every pair."""
    labels = np.full(parent.size, -1, dtype=np.int64)
    count = 0
    for i in range(parent.size):
        if in_pair[i]:
            root = _root(parent, i)
            if root == i:
                labels[i] = count
                count += 1
            else:
                labels[i] = labels[root]
    sizes = np.zeros(count)
    for i in range(parent.size):
        if labels[i] >= 0:
            sizes[labels[i]] += 1.0
    return labels, sizes


@numba.jit(**_JIT)
def _grid_components(wx, wy):
    """:func:`_pair_components` of a grid's pairs: each cell with the next along its row where
    ``wx`` (H, W) > 0, with the next down its column where ``wy`` (H, W) > 0 (flat indices)."""
    width, size = wx.shape[1], wx.size
    flat_x, flat_y = wx.ravel(), wy.ravel()
    parent, in_pair = np.arange(size), np.zeros(size, dtype=np.bool_)
    for i in range(size):
        if flat_x[i] > 0 and i + 1 < size:
            _join(parent, in_pair, i, i + 1)
        if flat_y[i] > 0 and i + width < size:
            _join(parent, in_pair, i, i + width)
    return _forest_components(parent, in_pair)


@numba.jit(**_JIT)
def _sparse_components(indptr, indices):
    """:func:`_pair_components` of the pairs (row, column) of every stored entry of a CSR matrix."""
    size = indptr.size - 1
    parent, in_pair = np.arange(size), np.zeros(size, dtype=np.bool_)
    for row in range(size):
        for entry in range(indptr[row], indptr[row + 1]):
            _join(parent, in_pair, row, indices[entry])
    return _forest_components(parent, in_pair)


def _pair_components(num_unknowns: int, tails: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The connected components of the pairs ``(tails[e], heads[e])`` among ``num_unknowns``, by SciPy.

    The reference of the compiled union-find (:func:`_grid_components`, :func:`_sparse_components`),
    which the solvers use: on a 4000x3000 grid this one's sparse graph and sort took 2 GB beside
    the solve, the union-find 0.2 GB.

    Returns
    -------
    labels : (N,) int64
        Each unknown's component; -1 for an unknown in no pair.
    sizes : (C,) float64
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(tails.size), (tails, heads)), shape=(num_unknowns, num_unknowns))
    _, labels = connected_components(graph, directed=False)
    in_pair = np.zeros(num_unknowns, dtype=bool)
    in_pair[tails], in_pair[heads] = True, True
    _, labels = np.unique(np.where(in_pair, labels, -1), return_inverse=True)
    labels = labels.astype(np.int64) - (0 if in_pair.all() else 1)
    return labels, np.bincount(labels[labels >= 0]).astype(np.float64)


DEPENDENT_PIVOT = 1e-10
"""A Cholesky pivot below this fraction of its diagonal marks a dependent row."""


@numba.jit(**_JIT)
def _envelope(dense):
    """(M,) int64: the column of the first nonzero of each row of a symmetric matrix (<= the row)."""
    m = dense.shape[0]
    first = np.arange(m)
    for i in range(m):
        for k in range(i):
            if dense[i, k] != 0.0:
                first[i] = k
                break
    return first


@numba.jit(**_JIT)
def _pinned_cholesky(dense, first):
    """Lower Cholesky factor of a graph Laplacian with one unknown per component held at 0.

    ``A`` is singular, constant on each connected component; factorising in order,
    the pivot of the last row of each component vanishes (below
    :data:`DEPENDENT_PIVOT` of its diagonal). That unknown is held at zero: its
    row and column leave the factor and its pivot is set to infinity, so
    :func:`_cholesky_solve` returns 0 there and, for a consistent right-hand side,
    an exact solution elsewhere. (A small diagonal shift instead would turn the
    rounding error of ``b``'s constant part into a huge constant, which spoils the
    K-cycle's products.) ``first`` is the envelope of :func:`_envelope`, within
    which the factor's fill stays, so the work is the sum of squared envelope
    widths rather than ``M^3 / 3``. Written out rather than LAPACK's, whose threads
    cost more to wake on a busy machine than these few hundred rows take.
    """
    m = dense.shape[0]
    factor = np.zeros((m, m))
    for j in range(m):
        s = dense[j, j]
        for k in range(first[j], j):
            s -= factor[j, k] * factor[j, k]
        if s <= DEPENDENT_PIVOT * dense[j, j] or s <= 0.0:
            factor[j, :j] = 0.0
            factor[j, j] = np.inf
            continue
        pivot = np.sqrt(s)
        factor[j, j] = pivot
        for i in range(j + 1, m):
            if first[i] > j:
                continue
            t = dense[i, j]
            for k in range(max(first[i], first[j]), j):
                t -= factor[i, k] * factor[j, k]
            factor[i, j] = t / pivot
    return factor


@numba.jit(**_JIT)
def _cholesky_solve(factor, first, b, x):
    """x = (L L^T)^-1 b for the lower factor L of :func:`_pinned_cholesky` and its envelope."""
    m = factor.shape[0]
    for i in range(m):
        s = b[i]
        for k in range(first[i], i):
            s -= factor[i, k] * x[k]
        x[i] = s / factor[i, i]
    for i in range(m - 1, -1, -1):
        x[i] /= factor[i, i]
        for k in range(first[i], i):
            x[k] -= factor[i, k] * x[i]


@numba.jit(**_JIT)
def _coarsest_solve(factor, first, order, b, x):
    """x = A^-1 b (one unknown per component at 0) for a factor of ``A[order][:, order]``."""
    m = len(order)
    permuted = np.empty(m)
    for k in range(m):
        permuted[k] = b[order[k]]
    y = np.zeros(m)
    _cholesky_solve(factor, first, permuted, y)
    for k in range(m):
        x[order[k]] = y[k]


def _factorise_coarsest(indptr, indices, data, diag) -> tuple:
    """``(factor, first, order)`` of a singular CSR Laplacian for :func:`_coarsest_solve`.

    ``indptr, indices, data`` hold the off-diagonal entries, ``diag`` the diagonal.
    ``order`` is the reverse Cuthill-McKee ordering, which keeps the envelope (and
    the factor's work) narrow: a stalled last level of 700 unknowns factorises in
    a few milliseconds instead of 60.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    m = len(diag)
    if m == 0:
        return np.zeros((0, 0)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = reverse_cuthill_mckee(csr_matrix((data, indices, indptr), shape=(m, m)),
                                  symmetric_mode=True).astype(np.int64)
    permuted = _csr_dense_permuted(indptr, indices, data, diag, order)
    first = _envelope(permuted)
    return _pinned_cholesky(permuted, first), first, order


# --------------------------------------------------------------- the K-cycle solver


class _KCycleSolver:
    """Flexible CG preconditioned by the K-cycle, over levels that subclasses define.

    Subclasses set ``self.sizes`` (unknowns per level, finest first) and
    ``self.coarsest`` (the :func:`_factorise_coarsest` of the last level) and implement the
    per-level kernels below, all on 1-D float64 vectors.
    """

    sizes: list
    coarsest: np.ndarray

    def _smooth(self, level, x, b, backward):
        raise NotImplementedError

    def _residual(self, level, x, b, out):
        raise NotImplementedError

    def _apply(self, level, x, out):
        raise NotImplementedError

    def _restrict(self, level, fine, coarse):
        raise NotImplementedError

    def _prolong_add(self, level, coarse, x):
        raise NotImplementedError

    def _to_coarsest(self, b):
        """The last level's right-hand side as a vector of the dense matrix."""
        return b

    def _from_coarsest(self, x, shape_like):
        return x

    def _solve_coarsest(self, b):
        factor, first, order = self.coarsest
        x = np.zeros(len(order))
        _coarsest_solve(factor, first, order, np.ascontiguousarray(self._to_coarsest(b)), x)
        return self._from_coarsest(x, b)

    def cycle(self, b: np.ndarray, level: int = 0) -> np.ndarray:
        """One K-cycle from zero for ``A_level x = b``."""
        if level == len(self.sizes) - 1:
            return self._solve_coarsest(b)
        x = np.zeros_like(b)
        self._smooth(level, x, b, False)
        r = np.empty_like(b)
        self._residual(level, x, b, r)
        rc = np.empty(self.sizes[level + 1])
        self._restrict(level, r, rc)
        self._prolong_add(level, self._coarse_correction(rc, level + 1), x)
        self._smooth(level, x, b, True)
        return x

    def _coarse_correction(self, rc: np.ndarray, level: int) -> np.ndarray:
        """Approximate ``A_level^-1 rc`` by at most two flexible CG steps on the next cycle."""
        if level == len(self.sizes) - 1:
            return self._solve_coarsest(rc)
        c1 = self.cycle(rc, level)
        v1 = np.empty_like(rc)
        self._apply(level, c1, v1)
        rho1 = _dot(c1, v1)
        if rho1 <= 0.0:
            return c1
        step = _dot(c1, rc) / rho1
        rt = rc.copy()
        _axpy(-step, v1, rt)
        if _dot(rt, rt) <= K_CYCLE_RESIDUAL_RATIO**2 * _dot(rc, rc):
            c1 *= step
            return c1
        c2 = self.cycle(rt, level)
        v2 = np.empty_like(rc)
        self._apply(level, c2, v2)
        gamma = _dot(c2, v1)
        alpha2 = _dot(c2, rt)
        beta = _dot(c2, v2)
        rho2 = beta - gamma * gamma / rho1
        # rho2 is a difference of near-equal numbers when c2 repeats c1: then skip c2.
        if rho2 <= K_CYCLE_CANCELLATION * beta:
            c1 *= step
            return c1
        _combine(step - gamma * alpha2 / (rho1 * rho2), c1, alpha2 / rho2, c2, c1)
        return c1

    def _pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """(E,) int64 tails and heads of the finest level's pairs, as unknowns (for the reference,
        :func:`_pair_components`)."""
        raise NotImplementedError

    def _components(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`_pair_components` of the finest level's pairs, compiled."""
        raise NotImplementedError

    def components(self) -> tuple[np.ndarray, np.ndarray]:
        """The connected components of the finest level's pairs (cached): (N,) int64 labels, -1 on
        an unknown in no pair, and (C,) float64 sizes."""
        if getattr(self, "_component_cache", None) is None:
            self._component_cache = self._components()
        return self._component_cache

    def _preconditioned(self, r: np.ndarray) -> np.ndarray:
        """One cycle for ``r``, less its mean on each component. ``A`` is blind to a constant
        on a component, and the cycle can return a large one (on a weakly weighted speck of
        a mask: 1e5 times the rest on UW's rock); CG's curvature ``d . A d`` is then lost in
        rounding and the solve stops short of its tolerance (rock: 5 iterations, relative
        residual 0.098). In exact arithmetic the constant changes no iterate but by constants."""
        z = self.cycle(r)
        _remove_component_means(z, *self.components())
        return z

    def _gather(self, grid_vector: np.ndarray) -> np.ndarray:
        """(N,) float64 unknowns of an (H, W) grid array."""
        raise NotImplementedError

    def _scatter(self, x: np.ndarray, shape) -> np.ndarray:
        """(H, W) float64 grid array of the unknowns ``x``, 0 on cells without pairs."""
        raise NotImplementedError

    def solve_grid(self, b: np.ndarray, x0, rtol: float, maxiter: int, progress=None):
        """:meth:`solve` for (H, W) float64 arrays ``b``, ``x0``; returns (x (H, W), iterations, converged)."""
        x, iterations, converged = self.solve(
            self._gather(b), None if x0 is None else self._gather(x0), rtol, maxiter, progress)
        return self._scatter(x, b.shape), iterations, converged

    def relative_residual(self, x: np.ndarray, b: np.ndarray) -> float:
        """``||b - A x|| / ||b||`` for (H, W) float64 arrays."""
        b = self._gather(b)
        r = self.residual(self._gather(x), b)
        return float(np.sqrt(_dot(r, r) / max(_dot(b, b), 1e-300)))

    def residual(self, x: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``b - A x`` on the finest level."""
        out = np.empty_like(b)
        self._residual(0, x, b, out)
        return out

    def solve(self, b: np.ndarray, x0, rtol: float, maxiter: int, progress=None):
        """Flexible CG for ``A x = b`` until ``||b - A x|| <= rtol ||b||``.

        Parameters
        ----------
        b : (N,) float64
            Sums to zero on each component.
        x0 : (N,) float64 or None
            Start (zero if None).
        rtol : float
        maxiter : int
        progress : callable, optional
            ``progress(done, total)`` after iterations (see :data:`PROGRESS_STEPS`),
            and with ``done == total`` when the solve ends.

        Returns
        -------
        x : (N,) float64
        iterations : int
        converged : bool
        """
        x, iterations, converged = self._fcg(b, x0, rtol, maxiter, progress)
        if progress is not None:
            progress(PROGRESS_STEPS, PROGRESS_STEPS)
        return x, iterations, converged

    def _fcg(self, b, x0, rtol, maxiter, progress):
        """The iterations of :meth:`solve`."""
        if not np.any(b):
            return np.zeros_like(b), 0, True
        x = np.zeros_like(b) if x0 is None else np.array(x0, dtype=np.float64)
        r = self.residual(x, b)
        limit = rtol * np.sqrt(_dot(b, b))
        if np.sqrt(_dot(r, r)) <= limit:
            return x, 0, True
        report = None if progress is None else _log_residual_progress(progress, np.sqrt(_dot(r, r)), limit)
        d = self._preconditioned(r)
        q = np.empty_like(b)
        for iteration in range(1, maxiter + 1):
            self._apply(0, d, q)
            dq = _dot(d, q)
            if dq <= 0.0:
                return x, iteration, False
            alpha = _dot(d, r) / dq
            _axpy(alpha, d, x)
            _axpy(-alpha, q, r)
            if np.sqrt(_dot(r, r)) <= limit:
                return x, iteration, True
            if report is not None:
                report(np.sqrt(_dot(r, r)))
            z = self._preconditioned(r)
            # Flexible CG: A-orthogonalise the new direction against the last one.
            _combine(1.0, z, -_dot(z, q) / dq, d, d)
        return x, maxiter, False


# ------------------------------------------------------------------ grid kernels


@numba.jit(**_JIT)
def _grid_diagonal(wx, wy):
    h, w = wx.shape
    diag = np.zeros((h, w))
    for r in range(h):
        for c in range(w):
            s = wx[r, c] + wy[r, c]
            if c > 0:
                s += wx[r, c - 1]
            if r > 0:
                s += wy[r - 1, c]
            diag[r, c] = s
    return diag


@numba.jit(**_JIT)
def _grid_residual(wx, wy, diag, x_flat, b_flat, out_flat, sign):
    """out = b - A x (``sign`` 1), or out = A x (``sign`` -1, b unused)."""
    h, w = wx.shape
    x = x_flat.reshape(h, w)
    b = b_flat.reshape(h, w)
    out = out_flat.reshape(h, w)
    for r in range(h):
        for c in range(w):
            if diag[r, c] == 0.0:
                out[r, c] = 0.0
                continue
            s = -diag[r, c] * x[r, c]
            if c + 1 < w:
                s += wx[r, c] * x[r, c + 1]
            if c > 0:
                s += wx[r, c - 1] * x[r, c - 1]
            if r + 1 < h:
                s += wy[r, c] * x[r + 1, c]
            if r > 0:
                s += wy[r - 1, c] * x[r - 1, c]
            out[r, c] = b[r, c] + s if sign > 0 else -s


@numba.jit(**_JIT)
def _grid_gauss_seidel(wx, wy, diag, x_flat, b_flat, backward):
    """One red-black Gauss-Seidel sweep for A x = b, in place.

    Cells with even ``r + c`` first, then the odd ones (reversed if ``backward``, so
    a forward and a backward sweep make a symmetric smoother). Within one colour no
    cell depends on another, which avoids the serial dependency that makes a
    lexicographic sweep about three times slower.
    """
    h, w = wx.shape
    x = x_flat.reshape(h, w)
    b = b_flat.reshape(h, w)
    for k in range(2):
        colour = 1 - k if backward else k
        for r in range(h):
            for c in range((r + colour) % 2, w, 2):
                d = diag[r, c]
                if d == 0.0:
                    continue
                s = b[r, c]
                if c + 1 < w:
                    s += wx[r, c] * x[r, c + 1]
                if c > 0:
                    s += wx[r, c - 1] * x[r, c - 1]
                if r + 1 < h:
                    s += wy[r, c] * x[r + 1, c]
                if r > 0:
                    s += wy[r - 1, c] * x[r - 1, c]
                x[r, c] = s / d


@numba.jit(**_JIT)
def _grid_coarsen(wx, wy):
    """Pair weights of the 2 x 2-block Galerkin operator: (wx, wy) of shape (ceil(H/2), ceil(W/2))."""
    h, w = wx.shape
    cx = np.zeros(((h + 1) // 2, (w + 1) // 2))
    cy = np.zeros(((h + 1) // 2, (w + 1) // 2))
    for r in range(h):
        for c in range(w):
            # A pair crosses between blocks when it leaves an odd column (row).
            if c % 2 == 1 and c + 1 < w:
                cx[r // 2, c // 2] += wx[r, c]
            if r % 2 == 1 and r + 1 < h:
                cy[r // 2, c // 2] += wy[r, c]
    return cx, cy


@numba.jit(**_JIT)
def _grid_restrict(fine_flat, w, coarse_flat, wc):
    """coarse = P^T fine: the sum over each 2 x 2 block."""
    coarse_flat[:] = 0.0
    for i in range(fine_flat.size):
        r = i // w
        c = i - r * w
        coarse_flat[(r // 2) * wc + c // 2] += fine_flat[i]


@numba.jit(**_JIT)
def _grid_prolong_add(coarse_flat, wc, diag, x_flat):
    """x += P coarse on the cells that are in the system."""
    h, w = diag.shape
    x = x_flat.reshape(h, w)
    for r in range(h):
        for c in range(w):
            if diag[r, c] != 0.0:
                x[r, c] += coarse_flat[(r // 2) * wc + c // 2]


@numba.jit(**_JIT)
def _grid_dense(wx, wy, diag):
    """(M, M) dense A on the cells with a nonzero diagonal, and their flat indices (M,)."""
    h, w = wx.shape
    cells = np.flatnonzero(diag.ravel() != 0.0)
    m = len(cells)
    where = -np.ones(h * w, np.int64)
    for k in range(m):
        where[cells[k]] = k
    dense = np.zeros((m, m))
    for k in range(m):
        i = cells[k]
        r = i // w
        c = i - r * w
        dense[k, k] = diag[r, c]
        if c + 1 < w and wx[r, c] != 0.0:
            j = where[i + 1]
            dense[k, j] -= wx[r, c]
            dense[j, k] -= wx[r, c]
        if r + 1 < h and wy[r, c] != 0.0:
            j = where[i + w]
            dense[k, j] -= wy[r, c]
            dense[j, k] -= wy[r, c]
    return dense, cells


class GridLaplacian(_KCycleSolver):
    """The grid Laplacian of pair weights ``wx, wy`` ((H, W) float64), 2 x 2-block aggregates.

    Vectors are (H * W,) float64 in raster order, zero on cells without pairs.
    """

    def __init__(self, wx: np.ndarray, wy: np.ndarray):
        wx = np.ascontiguousarray(wx, dtype=np.float64)
        wy = np.ascontiguousarray(wy, dtype=np.float64)
        self.levels = [(wx, wy, _grid_diagonal(wx, wy))]
        while wx.size > COARSEST:
            wx, wy = _grid_coarsen(wx, wy)
            self.levels.append((wx, wy, _grid_diagonal(wx, wy)))
        self.sizes = [level[0].size for level in self.levels]
        dense, self._cells = _grid_dense(*self.levels[-1])
        # The grid's raster order already has a narrow envelope (one coarse row).
        order = np.arange(len(dense), dtype=np.int64)
        first = _envelope(dense)
        self.coarsest = (_pinned_cholesky(dense, first), first, order)

    def _smooth(self, level, x, b, backward):
        _grid_gauss_seidel(*self.levels[level], x, b, backward)

    def _residual(self, level, x, b, out):
        _grid_residual(*self.levels[level], x, b, out, 1)

    def _apply(self, level, x, out):
        _grid_residual(*self.levels[level], x, x, out, -1)

    def _restrict(self, level, fine, coarse):
        _grid_restrict(fine, self.levels[level][0].shape[1], coarse, self.levels[level + 1][0].shape[1])

    def _prolong_add(self, level, coarse, x):
        _grid_prolong_add(coarse, self.levels[level + 1][0].shape[1], self.levels[level][2], x)

    def _to_coarsest(self, b):
        return b[self._cells]

    def _from_coarsest(self, x, shape_like):
        out = np.zeros_like(shape_like)
        out[self._cells] = x
        return out

    def _pairs(self):
        wx, wy = self.levels[0][:2]
        right, down = np.flatnonzero(wx > 0), np.flatnonzero(wy > 0)
        return np.concatenate((right, down)), np.concatenate((right + 1, down + wx.shape[1]))

    def _components(self):
        wx, wy = self.levels[0][:2]
        return _grid_components(np.ascontiguousarray(wx), np.ascontiguousarray(wy))

    def _gather(self, grid_vector):
        return np.ascontiguousarray(grid_vector, dtype=np.float64).ravel()

    def _scatter(self, x, shape):
        return x.reshape(shape)


# -------------------------------------------------------------------- CSR kernels


@numba.jit(**_JIT)
def _grid_to_csr(wx, wy):
    """CSR Laplacian of the pair weights on the cells that have a pair.

    Returns ``indptr, indices, data`` (off-diagonal entries only), ``diag`` (N,),
    ``cells`` (N,), the flat grid index of each unknown, and ``source`` (nnz,),
    the flat index of each entry's weight in ``[wx.ravel(), wy.ravel()]`` (for
    :func:`_csr_values`). The unknowns are numbered red-black: the cells with
    even ``r + c`` first (raster order), then the odd ones. No two cells of one
    colour are neighbours, so a Gauss-Seidel sweep in this order
    (:func:`_csr_gauss_seidel`) has no serial dependency within a colour, which
    makes it about twice as fast as in raster order.
    """
    h, w = wx.shape
    has_pair = _grid_diagonal(wx, wy) > 0.0
    cells_list = np.zeros(h * w, np.int64)
    number = -np.ones(h * w, np.int64)
    n = 0
    for colour in range(2):
        for r in range(h):
            for c in range((r + colour) % 2, w, 2):
                if has_pair[r, c]:
                    number[r * w + c] = n
                    cells_list[n] = r * w + c
                    n += 1
    cells = cells_list[:n].copy()
    indptr = np.zeros(n + 1, np.int64)
    indices = np.zeros(4 * n, np.int64)
    source = np.zeros(4 * n, np.int64)
    k = 0
    for i in range(n):
        r = cells[i] // w
        c = cells[i] - r * w
        if r > 0 and wy[r - 1, c] > 0.0:
            indices[k], source[k] = number[cells[i] - w], h * w + cells[i] - w
            k += 1
        if c > 0 and wx[r, c - 1] > 0.0:
            indices[k], source[k] = number[cells[i] - 1], cells[i] - 1
            k += 1
        if c + 1 < w and wx[r, c] > 0.0:
            indices[k], source[k] = number[cells[i] + 1], cells[i]
            k += 1
        if r + 1 < h and wy[r, c] > 0.0:
            indices[k], source[k] = number[cells[i] + w], h * w + cells[i]
            k += 1
        indptr[i + 1] = k
    source = source[:k].copy()
    data, diag = _csr_values(wx, wy, indptr, source)
    return indptr, indices[:k].copy(), data, diag, cells, source


@numba.jit(**_JIT)
def _csr_values(wx, wy, indptr, source):
    """``data`` (off-diagonal, ``-w``) and ``diag`` (row sums of ``w``) of the CSR
    Laplacian whose entry ``k`` has the weight ``[wx.ravel(), wy.ravel()][source[k]]``."""
    size = wx.size
    flat_x, flat_y = wx.ravel(), wy.ravel()
    n = len(indptr) - 1
    data = np.empty(len(source))
    diag = np.zeros(n)
    for i in range(n):
        s = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            j = source[k]
            weight = flat_x[j] if j < size else flat_y[j - size]
            data[k] = -weight
            s += weight
        diag[i] = s
    return data, diag


@numba.jit(**_JIT)
def _pairwise_aggregates(indptr, indices, data, beta):
    """Greedy pairwise matching: (N,) int64 aggregate of each unknown, and their count.

    Each unmatched unknown, in order, is paired with its unmatched neighbour of the
    strongest coupling, if that coupling is strong for both (``-a_ij >= beta
    max_k -a_ik`` and ``>= beta max_k -a_jk``); otherwise it stays alone. Both
    sides matter: a pixel tied to all its neighbours only weakly (across
    discontinuities) must not be glued to one whose other ties are strong.
    """
    n = len(indptr) - 1
    strongest = np.zeros(n)
    for i in range(n):
        for k in range(indptr[i], indptr[i + 1]):
            strongest[i] = max(strongest[i], -data[k])
    aggregate = -np.ones(n, np.int64)
    count = 0
    for i in range(n):
        if aggregate[i] >= 0:
            continue
        best, best_value = -1, 0.0
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            value = -data[k]
            if (aggregate[j] < 0 and value > best_value and value >= beta * strongest[i]
                    and value >= beta * strongest[j]):
                best, best_value = j, value
        aggregate[i] = count
        if best >= 0:
            aggregate[best] = count
        count += 1
    return aggregate, count


@numba.jit(**_JIT)
def _galerkin(indptr, indices, data, diag, aggregate, count):
    """``P^T A P`` for piecewise-constant ``P``: sums of entries between aggregates.

    Returns the coarse ``indptr, indices, data`` (off-diagonal) and ``diag``.
    """
    n = len(indptr) - 1
    # Members of each aggregate, grouped (a counting sort).
    starts = np.zeros(count + 1, np.int64)
    for i in range(n):
        starts[aggregate[i] + 1] += 1
    for a in range(count):
        starts[a + 1] += starts[a]
    members = np.zeros(n, np.int64)
    fill = starts[:-1].copy()
    for i in range(n):
        members[fill[aggregate[i]]] = i
        fill[aggregate[i]] += 1
    position = -np.ones(count, np.int64)
    c_indptr = np.zeros(count + 1, np.int64)
    c_indices = np.zeros(len(indices), np.int64)
    c_data = np.zeros(len(indices))
    c_diag = np.zeros(count)
    k = 0
    for a in range(count):
        row_start = k
        d = 0.0
        for m in range(starts[a], starts[a + 1]):
            i = members[m]
            d += diag[i]
            for e in range(indptr[i], indptr[i + 1]):
                b = aggregate[indices[e]]
                if b == a:
                    d += data[e]  # a pair inside the aggregate
                elif position[b] < row_start:
                    position[b] = k
                    c_indices[k] = b
                    c_data[k] = data[e]
                    k += 1
                else:
                    c_data[position[b]] += data[e]
        c_diag[a] = d
        c_indptr[a + 1] = k
    return c_indptr, c_indices[:k].copy(), c_data[:k].copy(), c_diag


@numba.jit(**_JIT)
def _csr_residual(indptr, indices, data, diag, x, b, out, sign):
    """out = b - A x (``sign`` 1), or out = A x (``sign`` -1, b unused)."""
    n = len(diag)
    for i in range(n):
        s = -diag[i] * x[i]
        for k in range(indptr[i], indptr[i + 1]):
            s -= data[k] * x[indices[k]]
        out[i] = b[i] + s if sign > 0 else -s


@numba.jit(**_JIT)
def _csr_gauss_seidel(indptr, indices, data, diag, x, b, backward):
    n = len(diag)
    for step in range(n):
        i = n - 1 - step if backward else step
        if diag[i] == 0.0:
            continue
        s = b[i]
        for k in range(indptr[i], indptr[i + 1]):
            s -= data[k] * x[indices[k]]
        x[i] = s / diag[i]


@numba.jit(**_JIT)
def _aggregate_sum(fine, aggregate, coarse):
    coarse[:] = 0.0
    for i in range(fine.size):
        coarse[aggregate[i]] += fine[i]


@numba.jit(**_JIT)
def _aggregate_add(coarse, aggregate, x):
    for i in range(x.size):
        x[i] += coarse[aggregate[i]]


@numba.jit(**_JIT)
def _csr_dense_permuted(indptr, indices, data, diag, order):
    """Dense ``A[order][:, order]`` of a CSR matrix (off-diagonal entries) and its diagonal."""
    n = len(diag)
    position = np.empty(n, np.int64)
    for k in range(n):
        position[order[k]] = k
    dense = np.zeros((n, n))
    for i in range(n):
        p = position[i]
        dense[p, p] += diag[i]
        for k in range(indptr[i], indptr[i + 1]):
            dense[p, position[indices[k]]] += data[k]
    return dense


class PairwiseLaplacian(_KCycleSolver):
    """The grid Laplacian of pair weights ``wx, wy`` ((H, W) float64), pairwise aggregates.

    Each level's aggregates come from two passes of :func:`_pairwise_aggregates`
    (about four unknowns each). Vectors are (N,) float64 over :attr:`cells`, the
    flat grid indices of the cells with at least one pair (raster order).
    """

    compiled_cycle = 2
    """The compiled cycle: 0, the V-cycle; 1, the V-cycle with each coarse correction
    scaled by its energy-minimising factor; 2, the K-cycle (module docstring)."""

    def __init__(self, wx: np.ndarray, wy: np.ndarray, pattern: tuple | None = None):
        """``pattern``: the :attr:`pattern` of a Laplacian whose weights are positive
        on the same pairs as ``wx, wy``; it skips finding the cells and their
        neighbours again (the reweighted systems of bilateral integration keep
        every pair)."""
        wx = np.ascontiguousarray(wx, dtype=np.float64)
        wy = np.ascontiguousarray(wy, dtype=np.float64)
        if pattern is None:
            indptr, indices, data, diag, cells, source = _grid_to_csr(wx, wy)
            pattern = (wx.shape, indptr, indices, cells, source)
        else:
            shape, indptr, indices, cells, source = pattern
            if shape != wx.shape:
                raise ValueError(f"pattern is for a {shape} grid, the weights are {wx.shape}")
            data, diag = _csr_values(wx, wy, indptr, source)
        self.pattern = pattern
        """``(shape, indptr, indices, cells, source)`` of the finest level (:func:`_grid_to_csr`)."""
        self.cells = cells
        self.levels = [(indptr, indices, data, diag)]
        self.aggregates = []
        while len(diag) > COARSEST:
            first, count = _pairwise_aggregates(indptr, indices, data, STRONG_COUPLING)
            middle = _galerkin(indptr, indices, data, diag, first, count)
            second, count = _pairwise_aggregates(*middle[:3], STRONG_COUPLING)
            if count >= STALLED * len(diag):
                # Few strong ties left (cells cut off by discontinuities): stop here.
                # Matching across weak ties instead made every step's CG slower.
                break
            # (P1 P2)^T A (P1 P2) = P2^T (P1^T A P1) P2: from the middle level, half the work.
            indptr, indices, data, diag = _galerkin(*middle, second, count)
            self.levels.append((indptr, indices, data, diag))
            self.aggregates.append(second[first])
        self.sizes = [len(level[3]) for level in self.levels]
        # A stalled hierarchy (say, thousands of separate pixel pairs) can leave a
        # last level too large for a dense solve: smooth there instead.
        self._dense_last = self.sizes[-1] <= DENSE_AT_MOST
        self.coarsest = _factorise_coarsest(*self.levels[-1]) if self._dense_last else None
        self._flat = None

    def reweighted(self, wx: np.ndarray, wy: np.ndarray) -> "PairwiseLaplacian":
        """The Laplacian of new weights on the same pairs, keeping this one's coarse levels.

        Only the finest level takes the new weights; the aggregates and coarse
        operators stay those of the old ones, so the cycle is a staler but valid
        preconditioner for the flexible CG of :meth:`solve` (which iterates on the
        new finest level), at the cost of the weights alone instead of a new
        hierarchy (about two CG iterations).
        """
        shape, indptr, indices, cells, source = self.pattern
        if shape != wx.shape:
            raise ValueError(f"pattern is for a {shape} grid, the weights are {wx.shape}")
        data, diag = _csr_values(np.ascontiguousarray(wx, dtype=np.float64),
                                 np.ascontiguousarray(wy, dtype=np.float64), indptr, source)
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.levels = [(indptr, indices, data, diag), *self.levels[1:]]
        new._flat = None
        return new

    def flattened(self) -> tuple:
        """The hierarchy as the flat arrays of the compiled cycle (:func:`_flat_kcycle`)."""
        if self._flat is None:
            n_start = np.cumsum([0] + self.sizes).astype(np.int64)
            nnz_start = np.cumsum([0] + [len(level[1]) for level in self.levels]).astype(np.int64)
            aggregates = self.aggregates + [np.zeros(self.sizes[-1], np.int64)]
            self._flat = (
                n_start, nnz_start,
                np.concatenate([level[0] for level in self.levels]),
                np.concatenate([level[1] for level in self.levels]),
                np.concatenate([level[2] for level in self.levels]),
                np.concatenate([level[3] for level in self.levels]),
                np.concatenate(aggregates),
                *(self.coarsest if self._dense_last
                  else (np.zeros((0, 0)), np.zeros(0, np.int64), np.zeros(0, np.int64))),
                self._dense_last,
                np.int64(self.compiled_cycle),
            )
        return self._flat

    def _fcg(self, b, x0, rtol, maxiter, progress):
        """As :meth:`_KCycleSolver._fcg`, its iterations compiled (the Python cycle's calls
        from level to level cost more than their arithmetic): in one call, or with
        ``progress`` in calls of :data:`PROGRESS_EVERY` iterations, which carry the
        whole state (``x``, ``r``, ``d``), so the iterates are the same."""
        if not np.any(b):
            return np.zeros_like(b), 0, True
        b = np.ascontiguousarray(b, dtype=np.float64)
        x = np.zeros_like(b) if x0 is None else np.array(x0, dtype=np.float64)
        r = self.residual(x, b)
        limit = rtol * np.sqrt(_dot(b, b))
        if np.sqrt(_dot(r, r)) <= limit:
            return x, 0, True
        report = None if progress is None else _log_residual_progress(progress, np.sqrt(_dot(r, r)), limit)
        hierarchy = self.flattened()
        work = _flat_workspace(hierarchy)
        labels, sizes = self.components()
        d = _flat_kcycle(r, hierarchy, work)
        _remove_component_means(d, labels, sizes)
        chunk = int(maxiter) if report is None else PROGRESS_EVERY
        first = 1
        while True:
            iteration, status = _flat_fcg_iterations(x, r, d, float(limit), first, min(first + chunk - 1, int(maxiter)),
                                                     hierarchy, work, labels, sizes)
            if status != 0 or iteration >= maxiter:
                return x, iteration, status > 0
            report(np.sqrt(_dot(r, r)))
            first = iteration + 1

    def solve_reference(self, b, x0, rtol, maxiter):
        """The same solve through the Python cycle of :class:`_KCycleSolver` (for tests)."""
        return _KCycleSolver._fcg(self, b, x0, rtol, maxiter, None)

    def _solve_coarsest(self, b):
        if self._dense_last:
            return super()._solve_coarsest(b)
        x = np.zeros_like(b)
        level = len(self.levels) - 1
        self._smooth(level, x, b, False)
        self._smooth(level, x, b, True)
        return x

    def _pairs(self):
        indptr, indices = self.levels[0][:2]
        tails = np.repeat(np.arange(len(indptr) - 1, dtype=np.int64), np.diff(indptr))
        return tails, np.asarray(indices, dtype=np.int64)

    def _components(self):
        indptr, indices = self.levels[0][:2]
        return _sparse_components(np.asarray(indptr, dtype=np.int64), np.asarray(indices, dtype=np.int64))

    def _gather(self, grid_vector):
        return np.ascontiguousarray(grid_vector, dtype=np.float64).ravel()[self.cells]

    def _scatter(self, x, shape):
        out = np.zeros(shape)
        out.ravel()[self.cells] = x
        return out

    def _smooth(self, level, x, b, backward):
        _csr_gauss_seidel(*self.levels[level], x, b, backward)

    def _residual(self, level, x, b, out):
        _csr_residual(*self.levels[level], x, b, out, 1)

    def _apply(self, level, x, out):
        _csr_residual(*self.levels[level], x, x, out, -1)

    def _restrict(self, level, fine, coarse):
        _aggregate_sum(fine, self.aggregates[level], coarse)

    def _prolong_add(self, level, coarse, x):
        _aggregate_add(coarse, self.aggregates[level], x)


# --------------------------------------------- the compiled cycles of PairwiseLaplacian


@numba.jit(**_JIT)
def _flat_level(level, hierarchy):
    """The CSR arrays (indptr, indices, data, diag) of one level of a flattened hierarchy."""
    n_start, nnz_start = hierarchy[0], hierarchy[1]
    indptr_all, indices_all, data_all, diag_all = hierarchy[2], hierarchy[3], hierarchy[4], hierarchy[5]
    n0, n1 = n_start[level], n_start[level + 1]
    indptr = indptr_all[n0 + level:n1 + level + 1]
    z0, z1 = nnz_start[level], nnz_start[level + 1]
    return indptr, indices_all[z0:z1], data_all[z0:z1], diag_all[n0:n1]


@numba.jit(**_JIT)
def _flat_coarsest(b, hierarchy):
    last_is_dense = hierarchy[10]
    x = np.zeros(b.size)
    if last_is_dense:
        _coarsest_solve(hierarchy[7], hierarchy[8], hierarchy[9], b, x)
    else:
        indptr, indices, data, diag = _flat_level(len(hierarchy[0]) - 2, hierarchy)
        _csr_gauss_seidel(indptr, indices, data, diag, x, b, False)
        _csr_gauss_seidel(indptr, indices, data, diag, x, b, True)
    return x


@numba.jit(**_JIT)
def _segment(values, n_start, level):
    return values[n_start[level]:n_start[level + 1]]


@numba.jit(**_JIT)
def _flat_finish(parent, correction, hierarchy, x_all, rhs_all):
    """End the cycle of ``parent``: add the interpolated coarse correction, smooth back."""
    n_start = hierarchy[0]
    indptr, indices, data, diag = _flat_level(parent, hierarchy)
    x = _segment(x_all, n_start, parent)
    _aggregate_add(correction, _segment(hierarchy[6], n_start, parent), x)
    _csr_gauss_seidel(indptr, indices, data, diag, x, _segment(rhs_all, n_start, parent), True)


@numba.jit(**_JIT)
def _flat_workspace(hierarchy):
    """The per-level vectors of :func:`_flat_kcycle`, allocated once per solve."""
    total = hierarchy[0][-1]
    return np.zeros((7, total))


@numba.jit(**_JIT)
def _flat_kcycle(b, hierarchy, work):
    """One cycle from zero for the finest level of a flattened hierarchy.

    ``hierarchy[11]`` picks it (:attr:`PairwiseLaplacian.compiled_cycle`): 0 the
    V-cycle, 1 the V-cycle with energy-minimising coarse corrections, 2 the
    K-cycle, the compiled twin of :meth:`_KCycleSolver.cycle` (the same operations
    in the same order). Written as a loop over an explicit stack of levels rather
    than as recursion, which numba cannot cache. Per level: ``rhs`` (the level's right-hand
    side), ``x`` (its cycle's result), ``rc`` (the right-hand side its coarse
    correction started from), ``c1``, ``v1``, ``rt`` (the first flexible-CG step)
    and ``phase`` (0: waiting for the first cycle, 1: for the second).
    """
    n_start = hierarchy[0]
    last = len(n_start) - 2
    rhs_all, x_all, temp_all, rc_all, c1_all, v1_all, rt_all = (
        work[0], work[1], work[2], work[3], work[4], work[5], work[6])
    phase = np.zeros(last + 1, np.int64)
    step = np.zeros(last + 1)
    rho1 = np.zeros(last + 1)
    _segment(rhs_all, n_start, 0)[:] = b
    level = 0
    while True:
        # Start a cycle at `level` from zero.
        x = _segment(x_all, n_start, level)
        x[:] = 0.0
        rhs = _segment(rhs_all, n_start, level)
        if level == last:
            x[:] = _flat_coarsest(rhs, hierarchy)
        else:
            indptr, indices, data, diag = _flat_level(level, hierarchy)
            _csr_gauss_seidel(indptr, indices, data, diag, x, rhs, False)
            r = _segment(temp_all, n_start, level)
            _csr_residual(indptr, indices, data, diag, x, rhs, r, 1)
            coarse = level + 1
            rc = _segment(rc_all, n_start, coarse)
            _aggregate_sum(r, _segment(hierarchy[6], n_start, level), rc)
            if coarse < last:
                _segment(rhs_all, n_start, coarse)[:] = rc
                phase[coarse] = 0
                level = coarse
                continue
            _flat_finish(level, _flat_coarsest(rc, hierarchy), hierarchy, x_all, rhs_all)
        # The cycle at `level` is done: hand its result to the coarse correction above.
        restart = False
        while level > 0 and not restart:
            indptr, indices, data, diag = _flat_level(level, hierarchy)
            x = _segment(x_all, n_start, level)
            rc = _segment(rc_all, n_start, level)
            c1 = _segment(c1_all, n_start, level)
            v1 = _segment(v1_all, n_start, level)
            rt = _segment(rt_all, n_start, level)
            if phase[level] == 0 and hierarchy[11] == 0:
                c1[:] = x  # a V-cycle: the coarse cycle's result as it stands
            elif phase[level] == 0:
                c1[:] = x
                _csr_residual(indptr, indices, data, diag, c1, c1, v1, -1)
                rho1[level] = _dot(c1, v1)
                if rho1[level] > 0.0:
                    step[level] = _dot(c1, rc) / rho1[level]
                    rt[:] = rc
                    _axpy(-step[level], v1, rt)
                    if hierarchy[11] == 2 and _dot(rt, rt) > K_CYCLE_RESIDUAL_RATIO**2 * _dot(rc, rc):
                        phase[level] = 1
                        _segment(rhs_all, n_start, level)[:] = rt
                        restart = True
                        continue
                    c1 *= step[level]
            else:
                c2 = x
                v2 = _segment(temp_all, n_start, level)
                _csr_residual(indptr, indices, data, diag, c2, c2, v2, -1)
                gamma = _dot(c2, v1)
                alpha2 = _dot(c2, rt)
                beta = _dot(c2, v2)
                rho2 = beta - gamma * gamma / rho1[level]
                if rho2 <= K_CYCLE_CANCELLATION * beta:
                    c1 *= step[level]
                else:
                    _combine(step[level] - gamma * alpha2 / (rho1[level] * rho2), c1,
                             alpha2 / rho2, c2, c1)
            _flat_finish(level - 1, c1, hierarchy, x_all, rhs_all)
            level -= 1
        if not restart:
            return _segment(x_all, n_start, 0).copy()


@numba.jit(**_JIT)
def _flat_fcg_iterations(x, r, d, limit, first, last, hierarchy, work, labels, sizes):
    """Iterations ``first`` to ``last`` of flexible CG on the finest level of a flattened
    hierarchy, preconditioned by its cycle less each component's mean (``labels``,
    ``sizes``: :meth:`_KCycleSolver.components`), in place on the iterate ``x``, its
    residual ``r`` and the search direction ``d``; the compiled twin of the loop of
    :meth:`_KCycleSolver._fcg`. Returns (iteration, status): status 1 when
    ``||r|| <= limit``, -1 when the direction lost positive curvature, 0 otherwise."""
    indptr, indices, data, diag = _flat_level(0, hierarchy)
    q = np.empty(r.size)
    for iteration in range(first, last + 1):
        _csr_residual(indptr, indices, data, diag, d, d, q, -1)
        dq = _dot(d, q)
        if dq <= 0.0:
            return iteration, -1
        alpha = _dot(d, r) / dq
        _axpy(alpha, d, x)
        _axpy(-alpha, q, r)
        if np.sqrt(_dot(r, r)) <= limit:
            return iteration, 1
        z = _flat_kcycle(r, hierarchy, work)
        _remove_component_means(z, labels, sizes)
        _combine(1.0, z, -_dot(z, q) / dq, d, d)
    return last, 0
