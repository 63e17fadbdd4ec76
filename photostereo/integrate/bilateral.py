"""Discontinuity-preserving integration: bilateral normal integration (Cao et al. 2022), reweighted.

The reweighting loop and the one-sided equations are shared with the perspective
form (:func:`photostereo.integrate.perspective.integrate_perspective_bilateral`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from photostereo.conventions import normals_to_gradients
from photostereo.errors import PhotostereoError
from photostereo.integrate._common import (
    IntegrationResult, _check_inputs, _crop_start, _default_maxiter, _Grid, _grid, _normal_equations_rhs, _rms,
    _solve_pairs, _surface_parts, _to_image, _zero_mean, height_range,
)
from photostereo.integrate._multigrid import PairwiseLaplacian

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "BILATERAL_TOL", "BILATERAL_STEP_REDUCTION", "BILATERAL_GRAZING_NZ", "BILATERAL_WEIGHT_FLOOR",
    "BILATERAL_WEIGHTS_FROM", "integrate_bilateral"
]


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
"""What the sigmoid of the bilateral weights compares (see :func:`_reweight`).

The orthographic default, ``"misfits"``, and its gradient-form equations (only
grazing pixels down-weighted, :data:`BILATERAL_GRAZING_NZ`) differ from Cao et
al.'s form, both because on planes meeting at a step the paper's form glued the
boundary column of the steeper plane to the other side: the squared height
differences make a steep but smooth surface look discontinuous, and equations
multiplied by ``n_z`` under-weight steep surfaces. Against ground truth on
DiLiGenT the two forms are compared side by side in
``benchmarks/bench_integration.py``."""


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


def _orthographic_equations(normals: np.ndarray, grid: _Grid, min_nz: float, grazing_nz: float):
    """The crop's slopes ``p``, ``q`` (:func:`~photostereo.conventions.normals_to_gradients`)
    and pixel weights (:func:`_grazing_scale`), (h, w) float64 each, 0 off the mask."""
    p_map, q_map = normals_to_gradients(normals, min_nz=min_nz)
    p = np.where(grid.inside, p_map[grid.box], 0.0)
    q = np.where(grid.inside, q_map[grid.box], 0.0)
    return p, q, _grazing_scale(normals[..., 2][grid.box], grid.inside, float(grazing_nz), min_nz)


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
                    cg_step_reduction, from_differences, rebuild_every=1, progress=None) -> _BilateralRun:
    """The reweighting loop of :func:`integrate_bilateral` on a crop's gradients ``p``, ``q``.

    Each step is a weighted graph Laplacian, solved by CG warm started from the
    previous height until its residual has fallen by ``cg_step_reduction`` (at
    most ``cg_maxiter`` iterations), preconditioned by aggregation multigrid whose
    aggregates follow the step's strong pairs, so that they never straddle a found
    discontinuity (:class:`photostereo.integrate._multigrid.PairwiseLaplacian`,
    K-cycle; building it costs about as much as two CG iterations).

    ``scale``: (h, w) pixel weights (:func:`_grazing_scale`); ``z_start``: (h, w)
    start, or None for the equal-weight solve; ``from_differences``: see
    :func:`_reweight`; ``rebuild_every``: a new multigrid hierarchy every so many
    steps, in between the last one's coarse levels
    (:data:`~photostereo.integrate.perspective.PERSPECTIVE_REBUILD_EVERY`);
    ``progress``: ``progress(done, max_iter + 2)`` after the first solve, each
    step and the last solve, which reports ``done == max_iter + 2`` however many
    steps the stopping rule took. The other arguments are :func:`integrate_bilateral`'s.
    """
    most = _default_maxiter(None, grid)
    total = int(max_iter) + 2

    def report(done: int) -> None:
        if progress is not None:
            progress(done, total)

    cg_iterations = []
    if z_start is None:
        half = np.full(grid.inside.shape, 0.5)
        z, its, _ = _solve_pairs(*_bilateral_pairs(grid, half, half, p, q, scale), cg_rtol, most)
        cg_iterations.append(its)
    else:
        z = z_start
    report(1)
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
        report(1 + steps)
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
    report(total)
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
        **_surface_parts(height),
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
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, IntegrationResult]:
    """Discontinuity-preserving integration after bilateral normal integration (Cao et al. 2022).

    Every pixel has four one-sided equations, toward its right, left, upper and
    lower neighbour: ``z[r, c+1] - z[r, c] = p``, ``z[r, c] - z[r, c-1] = p``,
    ``z[r-1, c] - z[r, c] = q``, ``z[r, c] - z[r+1, c] = q``. The two sides of each
    direction are weighted ``w`` and ``1 - w``, ``w_right = sigmoid(k (r_left^2 -
    r_right^2))`` from the misfits ``r`` of the two equations at the current height,
    so that the side across which the height jumps stops constraining the pixel.
    Iteratively reweighted least squares from equal weights (plain least squares),
    each step solved only roughly, since the weights move on anyway
    (:func:`_bilateral_irls`). The loop stops when a step moves the height by less
    than ``tol`` (RMS, relative to the height range) and less than the step
    before, or after ``max_iter`` steps; a last solve to ``final_rtol`` with the
    final weights gives the returned height.

    Two choices differ from the paper (see :data:`BILATERAL_WEIGHTS_FROM`): the
    sigmoid compares misfits, not height differences, and only grazing pixels are
    down-weighted (``grazing_nz``), not every equation multiplied by ``n_z``.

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
        Factor by which each step's CG cuts the residual of its warm start (default
        :data:`BILATERAL_STEP_REDUCTION`); smaller is slower and nearer exact IRLS.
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
    progress : callable, optional
        ``progress(done, max_iter + 2)`` after the first solve, each step and the last solve.

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask, zero mean per connected component.
    result : IntegrationResult
        ``weights`` holds the maps ``"x+", "x-", "y+", "y-"`` (right, left, up,
        down); ``extras`` the CG iterations, the energy and the relative height
        change of each step.

    References
    ----------
    .. [1] Cao, X., Santo, H., Shi, B., Okura, F., & Matsushita, Y. (2022). Bilateral
           normal integration. European Conference on Computer Vision (ECCV 2022).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.integrate import integrate_bilateral, integrate_lsq
    >>> surface, plane = synthetic.stepped_planes((24, 32), [(0.3, 0.1, 0.0), (-0.3, 1.1, 20.0)], [16])
    >>> def worst_plane_error(height):  # the shape of each plane, whatever the jump between them
    ...     return round(max(float(np.std((height - surface.height)[plane == k])) for k in (0, 1)), 2)
    >>> worst_plane_error(integrate_bilateral(surface.normals, surface.mask)[0])
    0.04
    >>> worst_plane_error(integrate_lsq(surface.normals, surface.mask)[0])
    1.75

    ``progress`` hears each step out of the most there may be (``max_iter + 2``), and the
    total when it converged earlier:

    >>> calls = []
    >>> _ = integrate_bilateral(surface.normals, surface.mask, progress=lambda done, total: calls.append((done, total)))
    >>> calls[:2], calls[-1], len(calls)
    ([(1, 152), (2, 152)], (152, 152), 13)
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask)
    _check_bilateral_options(k, max_iter, tol, cg_rtol, final_rtol, cg_step_reduction, cg_maxiter,
                             "grazing_nz", grazing_nz, weights_from)
    grid = _grid(mask)
    p, q, scale = _orthographic_equations(normals, grid, min_nz, grazing_nz)
    run = _bilateral_irls(grid, p, q, scale, None if x0 is None else _crop_start(x0, mask, grid), k, max_iter,
                          tol, cg_rtol, final_rtol, cg_maxiter, cg_step_reduction, weights_from == "differences",
                          progress=progress)
    height = _to_image(_zero_mean(run.z, grid), mask)
    return height, _bilateral_result(
        "bilateral", run, grid, mask, start, cg_rtol,
        {"k": k, "tol": tol, "grazing_nz": grazing_nz, "cg_maxiter": cg_maxiter, "weights_from": weights_from},
        away, height)
