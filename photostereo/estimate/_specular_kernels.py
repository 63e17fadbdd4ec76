"""Compiled (numba) per-pixel fit of the diffuse + specular-lobe models.

Each pixel is fitted on its own, in parallel over pixels: iteratively reweighted
(Cauchy) Levenberg-Marquardt on the normal's two tangent steps, with the linear
coefficients (the diffuse albedo and the non-negative lobe weights) eliminated in
closed form at every evaluation by an exact non-negative least squares over the
few columns (the full set, then every subset of the at most 5 columns where the
full set's optimum is not feasible). The Gauss-Newton matrix is Kaufman's
variable-projection approximation. The scalar formulas
are those of :func:`photostereo.reflectance.ggx_lobe_and_jacobian` and of the
diffuse kernels in :mod:`photostereo.estimate._kernels`; the slow reference in
:mod:`photostereo.estimate.specular` runs the same algorithm on those NumPy
functions, and the tests check that the two agree.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from photostereo.conventions import MAD_TO_SD
from photostereo.estimate._kernels import _pixel_constants, _shade

# What the package uses: photostereo.estimate.specular calls the per-pixel fit.
__all__ = ["fit_pixels"]

MAX_LOBES = 4
_TINY = 1e-12
_MIN_CR = 1e-6
_PI = math.pi
_LAMBDA_START, _LAMBDA_MIN, _LAMBDA_MAX = 1e-3, 1e-9, 1e9
_PROBE_ITER = 3
"""Iterations each start runs before the pixel continues from the best of them only."""
_SAME_START_COS = math.cos(math.radians(1.0))
"""A start within 1 degree of an earlier one of the same pixel is not run."""
_MAX_TRIES = 8
"""Levenberg-Marquardt damping increases tried per iteration before the pixel stops."""
_STEP_TOL = 1e-5
"""A tangent step (radians) below this ends a pixel's iterations."""


@njit(cache=True, inline="always", error_model="numpy")
def _columns(code, consts, nx, ny, nz, lights, halves, alphas, idx, cols, dcols):
    """Fill the model columns (diffuse, lobes) and their tangent derivatives at normal n.

    ``cols[i, c]`` for the i-th used light ``idx[i]``: column 0 the unit-albedo
    diffuse shading, column 1 + j the unit-weight GGX lobe of ``alphas[j]``;
    ``dcols[i, c, d]`` their derivatives along the tangent steps.
    """
    kk = 1.0 / max(1.0 + nz, _TINY)
    t1x, t1y, t1z = 1.0 - nx * nx * kk, -nx * ny * kk, -nx
    t2x, t2y, t2z = -nx * ny * kk, 1.0 - ny * ny * kk, -ny
    seen = nz > _MIN_CR
    cr = nz if seen else _MIN_CR
    num_lobes = alphas.shape[0]
    for i in range(idx.shape[0]):
        k = idx[i]
        lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
        ci = lx * nx + ly * ny + lz * nz
        for c in range(1 + num_lobes):
            cols[i, c] = 0.0
            dcols[i, c, 0] = 0.0
            dcols[i, c, 1] = 0.0
        if ci <= 0.0:  # attached shadow: every column is 0 with no derivatives
            continue
        val, d_ci, d_cr, _, _ = _shade(code, ci, cr, lz, 1.0, consts)
        if not seen:
            d_cr = 0.0
        cols[i, 0] = val
        dcols[i, 0, 0] = d_ci * (lx * t1x + ly * t1y + lz * t1z) + d_cr * t1z
        dcols[i, 0, 1] = d_ci * (lx * t2x + ly * t2y + lz * t2z) + d_cr * t2z
        hx, hy, hz = halves[k, 0], halves[k, 1], halves[k, 2]
        ch = hx * nx + hy * ny + hz * nz
        if ch <= 0.0:
            continue
        ht1 = hx * t1x + hy * t1y + hz * t1z
        ht2 = hx * t2x + hy * t2y + hz * t2z
        for j in range(num_lobes):
            a2 = alphas[j] * alphas[j]
            denom = ch * ch * (a2 - 1.0) + 1.0
            d = a2 / (_PI * denom * denom)
            dd = -4.0 * a2 * (a2 - 1.0) * ch / (_PI * denom * denom * denom)
            s = d / (4.0 * cr)
            ds_ch = dd / (4.0 * cr)
            ds_cr = -s / cr if seen else 0.0
            cols[i, 1 + j] = s
            dcols[i, 1 + j, 0] = ds_ch * ht1 + ds_cr * t1z
            dcols[i, 1 + j, 1] = ds_ch * ht2 + ds_cr * t2z


@njit(cache=True, inline="always", error_model="numpy")
def _solve_small(m, a, b, x):
    """Solve the m x m system a x = b in place (Gaussian elimination, partial pivoting).

    Returns False when a pivot vanishes (a singular subset of columns).
    """
    for c in range(m):
        piv = c
        for r in range(c + 1, m):
            if abs(a[r, c]) > abs(a[piv, c]):
                piv = r
        if abs(a[piv, c]) < 1e-300:
            return False
        if piv != c:
            for q in range(m):
                a[c, q], a[piv, q] = a[piv, q], a[c, q]
            b[c], b[piv] = b[piv], b[c]
        for r in range(c + 1, m):
            f = a[r, c] / a[c, c]
            for q in range(c, m):
                a[r, q] -= f * a[c, q]
            b[r] -= f * b[c]
    for c in range(m - 1, -1, -1):
        s = b[c]
        for q in range(c + 1, m):
            s -= a[c, q] * x[q]
        x[c] = s / a[c, c]
    return True


@njit(cache=True, error_model="numpy")
def _nnls(cols, y, w, gram, rhs, yy, coef, work_a, work_b, work_x, sel):
    """Exact weighted NNLS of y on the columns, every coefficient >= 0.

    ``gram`` (C, C) and ``rhs`` (C,) are the weighted normal equations of all
    columns and ``yy`` the weighted sum of y^2. Every subset of columns is solved
    and the feasible one of least cost kept (the unconstrained optimum of a
    subset is the constrained one when it is feasible, and the best feasible
    subset optimum is the NNLS solution). Returns the weighted cost; ``coef``
    (C,) holds the solution, zeros off its support.
    """
    num_cols = cols.shape[1]
    best = yy  # the empty support: every coefficient 0
    for c in range(num_cols):
        coef[c] = 0.0
    full = (1 << num_cols) - 1
    for step in range(full):
        # The full set first: when its optimum is feasible it is the NNLS solution.
        subset = full if step == 0 else step
        m = 0
        for c in range(num_cols):
            if subset & (1 << c):
                sel[m] = c
                m += 1
        for r in range(m):
            work_b[r] = rhs[sel[r]]
            for q in range(m):
                work_a[r, q] = gram[sel[r], sel[q]]
        if not _solve_small(m, work_a, work_b, work_x):
            continue
        feasible = True
        gain = 0.0
        for r in range(m):
            if work_x[r] < 0.0:
                feasible = False
            gain += work_x[r] * rhs[sel[r]]
        cost = yy - gain  # at a subset's least-squares optimum
        if feasible and cost < best:
            best = cost
            for c in range(num_cols):
                coef[c] = 0.0
            for r in range(m):
                coef[sel[r]] = work_x[r]
            if subset == full:
                break
    return max(best, 0.0)


@njit(cache=True, error_model="numpy")
def _weighted_fit(cols, y, w, coef, gram, rhs, work_a, work_b, work_x, sel):
    """Weighted normal equations of the columns, then their NNLS; returns the cost."""
    n, num_cols = cols.shape
    yy = 0.0
    for r in range(num_cols):
        rhs[r] = 0.0
        for q in range(num_cols):
            gram[r, q] = 0.0
    for i in range(n):
        wi = w[i]
        yy += wi * y[i] * y[i]
        for r in range(num_cols):
            cr = wi * cols[i, r]
            rhs[r] += cr * y[i]
            for q in range(r, num_cols):
                gram[r, q] += cr * cols[i, q]
    for r in range(num_cols):
        for q in range(r):
            gram[r, q] = gram[q, r]
    return _nnls(cols, y, w, gram, rhs, yy, coef, work_a, work_b, work_x, sel)


@njit(cache=True, error_model="numpy")
def _cauchy_weights(cols, coef, y, scale_factor, floor, resid, w):
    """Cauchy weights ``1 / (1 + (r / c)^2)``, ``c = scale_factor * max(1.4826 median|r|, floor)``."""
    n, num_cols = cols.shape
    for i in range(n):
        pred = 0.0
        for c in range(num_cols):
            pred += cols[i, c] * coef[c]
        resid[i] = pred - y[i]
    scale = scale_factor * max(MAD_TO_SD * np.median(np.abs(resid)), floor)
    for i in range(n):
        q = resid[i] / scale
        w[i] = 1.0 / (1.0 + q * q)
    return scale


@njit(cache=True, error_model="numpy")
def _levenberg_marquardt(code, consts, lights, halves, alphas, idx, y, floor, scale_factor, num_iter, state, lam,
                         cols, dcols, coef, w, resid, trial_cols, trial_dcols, trial_coef, gram, rhs,
                         work_a, work_b, work_x, sel):
    """Up to ``num_iter`` reweighted LM iterations of one pixel from ``state``.

    ``state`` is (nx, ny, nz, done); ``cols``, ``dcols`` and ``coef`` hold the
    columns and coefficients at that normal. All of them and the damping
    ``lam[0]`` are updated (``state[3]`` becomes 1 once converged or stuck).
    Returns the iterations run.
    """
    count, num_cols = cols.shape
    nx, ny, nz = state[0], state[1], state[2]
    it = 0
    while it < num_iter and state[3] == 0.0:
        it += 1
        _cauchy_weights(cols, coef, y, scale_factor, floor, resid, w)
        cost = _weighted_fit(cols, y, w, coef, gram, rhs, work_a, work_b, work_x, sel)
        # Kaufman's reduced Gauss-Newton system: J = sum_c coef_c dA_c, with the
        # component in the span of the active columns projected out.
        g0 = g1 = h00 = h01 = h11 = 0.0
        m = 0
        for c in range(num_cols):
            if coef[c] > 0.0:
                sel[m] = c
                m += 1
        aj = np.zeros((m, 2))
        for i in range(count):
            j0 = j1 = pred = 0.0
            for c in range(num_cols):
                j0 += coef[c] * dcols[i, c, 0]
                j1 += coef[c] * dcols[i, c, 1]
                pred += coef[c] * cols[i, c]
            r = pred - y[i]
            wi = w[i]
            g0 += wi * j0 * r
            g1 += wi * j1 * r
            h00 += wi * j0 * j0
            h01 += wi * j0 * j1
            h11 += wi * j1 * j1
            for q in range(m):
                aj[q, 0] += wi * cols[i, sel[q]] * j0
                aj[q, 1] += wi * cols[i, sel[q]] * j1
        for d in range(2):  # subtract (A^T W J)^T (A^T W A)^-1 (A^T W J)
            for r in range(m):
                work_b[r] = aj[r, d]
                for q in range(m):
                    work_a[r, q] = gram[sel[r], sel[q]]
            if m > 0 and _solve_small(m, work_a, work_b, work_x):
                for r in range(m):
                    if d == 0:
                        h00 -= aj[r, 0] * work_x[r]
                        h01 -= aj[r, 1] * work_x[r]
                    else:
                        h11 -= aj[r, 1] * work_x[r]
        h00 = max(h00, 0.0)
        h11 = max(h11, 0.0)
        accepted = False
        step = 0.0
        for _ in range(_MAX_TRIES):
            a00 = h00 * (1.0 + lam[0]) + 1e-12
            a11 = h11 * (1.0 + lam[0]) + 1e-12
            det = a00 * a11 - h01 * h01
            if det <= 0.0:
                lam[0] = min(lam[0] * 4.0, _LAMBDA_MAX)
                continue
            d0 = -(a11 * g0 - h01 * g1) / det
            d1 = -(a00 * g1 - h01 * g0) / det
            step = math.sqrt(d0 * d0 + d1 * d1)
            kk = 1.0 / max(1.0 + nz, _TINY)
            mx = nx + d0 * (1.0 - nx * nx * kk) + d1 * (-nx * ny * kk)
            my = ny + d0 * (-nx * ny * kk) + d1 * (1.0 - ny * ny * kk)
            mz = nz - d0 * nx - d1 * ny
            norm = math.sqrt(mx * mx + my * my + mz * mz)
            mx, my, mz = mx / norm, my / norm, mz / norm
            _columns(code, consts, mx, my, mz, lights, halves, alphas, idx, trial_cols, trial_dcols)
            trial = _weighted_fit(trial_cols, y, w, trial_coef, gram, rhs, work_a, work_b, work_x, sel)
            if trial < cost and mz > 0.0:
                nx, ny, nz = mx, my, mz
                cols[:, :] = trial_cols
                dcols[:, :, :] = trial_dcols
                coef[:] = trial_coef
                lam[0] = max(lam[0] / 3.0, _LAMBDA_MIN)
                accepted = True
                break
            lam[0] = min(lam[0] * 4.0, _LAMBDA_MAX)
        if not accepted or step < _STEP_TOL:
            state[3] = 1.0
    state[0], state[1], state[2] = nx, ny, nz
    return it


@njit(cache=True, parallel=True, fastmath=True, error_model="numpy")
def fit_pixels(code, rough, obs, used, lights, halves, alphas, init, floor, scale_factor, max_iter,
               normals_out, coef_out, residual_out, scale_out, inliers_out, iterations_out):
    """Fit every pixel's normal, albedo and lobe weights.

    About 100 lines on purpose: one compiled ``prange`` loop over the pixels, whose
    per-pixel work (starts, Levenberg-Marquardt steps, the NNLS) runs in registers and
    small scratch arrays; split into functions it would pass those arrays per pixel.

    Each start runs :data:`_PROBE_ITER` iterations; the pixel then continues
    from the start of least Cauchy loss (at the smallest of the starts' scales).

    Parameters
    ----------
    code : int
        Diffuse model, an index of :data:`photostereo.reflectance.MODELS` (one
        linear in albedo).
    rough : float
        Its (fixed) roughness.
    obs : (P, K) float64, used : (P, K) bool
        Observations, pixel-major, and those to fit.
    lights, halves : (K, 3) float64
        Unit light directions and their half vectors with the view (0, 0, 1).
    alphas : (J,) float64
        GGX widths of the lobes, J <= :data:`MAX_LOBES`.
    init : (S, P, 3) float64
        Start normals (n_z > 0).
    floor : (P,) float64
        Lowest robust residual scale of each pixel (its noise).
    scale_factor : float
        Cauchy scale in units of the robust residual sd (2.385 is 95% efficiency).
    max_iter : int
    normals_out : (P, 3), coef_out : (P, 1 + J), residual_out, scale_out : (P,) float64
    inliers_out, iterations_out : (P,) int64
        Outputs: the normal, [albedo, lobe weights], the RMS residual over the
        used observations, the final Cauchy scale, the number of observations
        with weight above 1/2 (residual within the scale), the iterations.
    """
    num_pixels, num_lights = obs.shape
    num_starts = init.shape[0]
    num_cols = 1 + alphas.shape[0]
    consts = _pixel_constants(code, 1.0, 1.0, rough, False)  # QON / Fujii: independent of n.v
    for p in prange(num_pixels):
        count = 0
        for k in range(num_lights):
            if used[p, k]:
                count += 1
        if count < 3:  # no normal to fit: the caller marks the pixel invalid
            for c in range(3):
                normals_out[p, c] = np.nan
            for c in range(num_cols):
                coef_out[p, c] = np.nan
            residual_out[p] = scale_out[p] = np.nan
            inliers_out[p] = iterations_out[p] = 0
            continue
        idx = np.empty(count, dtype=np.int64)
        y = np.empty(count)
        count = 0
        for k in range(num_lights):
            if used[p, k]:
                idx[count] = k
                y[count] = obs[p, k]
                count += 1
        cols = np.empty((num_starts, count, num_cols))
        dcols = np.empty((num_starts, count, num_cols, 2))
        coefs = np.zeros((num_starts, num_cols))
        states = np.empty((num_starts, 4))
        lams = np.empty(num_starts)
        its = np.zeros(num_starts, dtype=np.int64)
        resids = np.empty((num_starts, count))
        scales = np.empty(num_starts)
        skipped = np.zeros(num_starts, dtype=np.bool_)
        trial_cols = np.empty((count, num_cols))
        trial_dcols = np.empty((count, num_cols, 2))
        trial_coef = np.zeros(num_cols)
        w = np.ones(count)
        gram = np.empty((num_cols, num_cols))
        rhs = np.empty(num_cols)
        work_a = np.empty((num_cols, num_cols))
        work_b = np.empty(num_cols)
        work_x = np.empty(num_cols)
        sel = np.empty(num_cols, dtype=np.int64)
        for st in range(num_starts):
            duplicate = False  # a start next to an earlier one is not run again
            for other in range(st):
                if (init[st, p, 0] * init[other, p, 0] + init[st, p, 1] * init[other, p, 1]
                        + init[st, p, 2] * init[other, p, 2]) > _SAME_START_COS:
                    duplicate = True
            # A flag, not scales[st] = inf: under fastmath the compiler may assume no value is
            # infinite and drop the test, and a skipped start's unset state then won now and
            # then (identical inputs gave NaN normals).
            skipped[st] = duplicate
            if not duplicate:
                state = states[st]
                state[0], state[1], state[2], state[3] = init[st, p, 0], init[st, p, 1], init[st, p, 2], 0.0
                lams[st] = _LAMBDA_START
                w[:] = 1.0
                _columns(code, consts, state[0], state[1], state[2], lights, halves, alphas, idx, cols[st],
                         dcols[st])
                _weighted_fit(cols[st], y, w, coefs[st], gram, rhs, work_a, work_b, work_x, sel)
                probe = max_iter if num_starts == 1 else min(_PROBE_ITER, max_iter)
                its[st] = _levenberg_marquardt(code, consts, lights, halves, alphas, idx, y, floor[p], scale_factor,
                                               probe, state, lams[st:st + 1], cols[st], dcols[st], coefs[st], w,
                                               resids[st], trial_cols, trial_dcols, trial_coef, gram, rhs,
                                               work_a, work_b, work_x, sel)
                scales[st] = _cauchy_weights(cols[st], coefs[st], y, scale_factor, floor[p], resids[st], w)
        best = 0
        if num_starts > 1:
            # The starts compared by their Cauchy loss at one scale, the smallest of theirs.
            common = scales[0]  # start 0 is never skipped
            for st in range(1, num_starts):
                if not skipped[st] and scales[st] < common:
                    common = scales[st]
            best_loss = -1.0  # none yet (a loss is >= 0; no infinity under fastmath)
            for st in range(num_starts):
                if not skipped[st]:
                    loss = 0.0
                    for i in range(count):
                        q = resids[st, i] / common
                        loss += math.log1p(q * q)
                    if best_loss < 0.0 or loss < best_loss:
                        best, best_loss = st, loss
            its[best] += _levenberg_marquardt(code, consts, lights, halves, alphas, idx, y, floor[p], scale_factor,
                                              max_iter - its[best], states[best], lams[best:best + 1], cols[best],
                                              dcols[best], coefs[best], w, resids[best], trial_cols, trial_dcols,
                                              trial_coef, gram, rhs, work_a, work_b, work_x, sel)
        resid = resids[best]
        scale = _cauchy_weights(cols[best], coefs[best], y, scale_factor, floor[p], resid, w)
        ss = 0.0
        inl = 0
        for i in range(count):
            ss += resid[i] * resid[i]
            if w[i] > 0.5:
                inl += 1
        for c in range(3):
            normals_out[p, c] = states[best, c]
        for c in range(num_cols):
            coef_out[p, c] = coefs[best, c]
        residual_out[p] = math.sqrt(ss / count)
        scale_out[p] = scale
        inliers_out[p] = inl
        iterations_out[p] = its[best]
