"""Bilateral normal integration in the paper's own form, as a stand-in for the authors' code.

Issue 5 asks for our ``bilateral`` to be 3x faster than Cao et al.'s public
implementation "at equal accuracy". That code is GPL-3 and not installable here,
so this module writes the method out from the paper (Cao et al., "Bilateral
Normal Integration", ECCV 2022), the way a straightforward SciPy program would:
sparse one-sided difference matrices, the normal equations of the weighted
least squares, SciPy's conjugate gradients with a Jacobi preconditioner warm
started from the previous step, and the paper's weights. It is timed beside our
``bilateral`` in the same run, so that the speed ratio does not depend on how busy
the machine is, and both are scored against ground truth with the same measures.
Its time on this machine is checked against the issue's figures for the authors'
code (15.8 s over nine DiLiGenT crops) before it is trusted as a stand-in.

The paper's form, which ours departs from in two places (see
:func:`photostereo.integrate.integrate_bilateral`): the equations are multiplied
by ``n_z`` (``n_z (z[nb] - z) + n_x = 0``), and the weight of the right-hand
side is ``sigmoid(k ((z - z[left])^2 - (z[right] - z)^2))``, from height
differences rather than from misfits. Stopping rule chosen for this stand-in:
the relative change of the energy below ``tol`` = 1e-4, at most 150 steps, each
step's CG to a relative residual of 1e-3 (at most 5000 iterations), k = 2.

Benchmark code only: not part of the package's API.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import LinearOperator, cg


def _difference(mask: np.ndarray, index: np.ndarray, d_row: int, d_col: int) -> sp.csr_matrix:
    """(N, N) one-sided difference ``z[neighbour] - z[pixel]``; zero rows where the neighbour is outside."""
    h, w = mask.shape
    rows, cols = np.nonzero(mask)
    nb_r, nb_c = rows + d_row, cols + d_col
    inside = (nb_r >= 0) & (nb_r < h) & (nb_c >= 0) & (nb_c < w)
    inside[inside] = mask[nb_r[inside], nb_c[inside]]
    i = index[rows[inside], cols[inside]]
    j = index[nb_r[inside], nb_c[inside]]
    n = len(rows)
    data = np.concatenate([np.ones(len(i)), -np.ones(len(i))])
    return sp.csr_matrix((data, (np.concatenate([i, i]), np.concatenate([j, i]))), shape=(n, n))


def _sigmoid(x, k):
    return 0.5 + 0.5 * np.tanh(0.5 * k * x)


def bini_paper(normals: np.ndarray, mask: np.ndarray, *, k: float = 2.0, max_iter: int = 150,
               tol: float = 1e-4, cg_rtol: float = 1e-3, cg_maxiter: int = 5000, min_nz: float = 1e-3):
    """Orthographic bilateral normal integration, written out from the paper's equations.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals in photostereo's camera frame (x right, y up, z toward the camera).
    mask : (H, W) bool
    k, max_iter, tol, cg_rtol, cg_maxiter, min_nz
        Sigmoid sharpness (1 / pixel^2); most steps; relative energy change that
        stops the iteration; each step's CG tolerance and most iterations; the
        floor of ``n_z``.

    Returns
    -------
    height : (H, W) float64
        NaN outside the mask, zero mean.
    info : dict
        ``steps``, ``cg_iterations`` (total), ``seconds``.
    """
    start = time.perf_counter()
    h, w = mask.shape
    index = -np.ones((h, w), np.int64)
    index[mask] = np.arange(int(mask.sum()))
    nx, ny, nz = (normals[..., c][mask] for c in range(3))
    # Grazing and back-facing normals (n_z <= 0 occurs in ground truth at silhouettes)
    # would give zero or negative equation weights: clip as photostereo does.
    nz = np.maximum(nz, min_nz)
    # x is +col; y is up, toward row 0.
    blocks = [_difference(mask, index, 0, 1), -_difference(mask, index, 0, -1),
              _difference(mask, index, -1, 0), -_difference(mask, index, 1, 0)]
    nz_diag = sp.diags(nz)
    A = sp.vstack([nz_diag @ d for d in blocks]).tocsr()
    b = -np.concatenate([nx, nx, ny, ny])
    n = len(nx)

    w_x = np.full(n, 0.5)
    w_y = np.full(n, 0.5)
    z = np.zeros(n)
    energy_previous = None
    total_cg = 0
    steps = 0
    for steps in range(1, int(max_iter) + 1):
        weights = np.concatenate([w_x, 1 - w_x, w_y, 1 - w_y])
        AtW = A.T @ sp.diags(weights)
        M = (AtW @ A).tocsr()
        rhs = AtW @ b
        diagonal = M.diagonal()
        inverse = np.where(diagonal > 0, 1.0 / np.where(diagonal > 0, diagonal, 1.0), 0.0)
        jacobi = LinearOperator((n, n), matvec=lambda v: inverse * v)
        counter = [0]

        def count(_):
            counter[0] += 1

        z, _ = cg(M, rhs, x0=z, M=jacobi, rtol=cg_rtol, maxiter=cg_maxiter, callback=count)
        total_cg += counter[0]
        right, left, up, down = (d @ z for d in blocks)
        w_x = _sigmoid(left**2 - right**2, k)
        w_y = _sigmoid(down**2 - up**2, k)
        residual = A @ z - b
        energy = float(residual @ (np.concatenate([w_x, 1 - w_x, w_y, 1 - w_y]) * residual))
        if energy_previous is not None and abs(energy - energy_previous) / max(energy_previous, 1e-300) < tol:
            break
        energy_previous = energy
    height = np.full((h, w), np.nan)
    height[mask] = z - z.mean()
    return height, {"steps": steps, "cg_iterations": total_cg, "seconds": time.perf_counter() - start}
