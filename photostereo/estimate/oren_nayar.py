"""Rough-diffuse photometric stereo: normals, albedo and roughness by Levenberg-Marquardt.

Per pixel the solver fits a reflectance model of :mod:`photostereo.reflectance`
to the observations marked usable, starting from a (robust Lambertian) estimate:

* The normal has two degrees of freedom, a step ``delta`` in its tangent plane
  (:func:`photostereo.reflectance.retract`).
* Where the model is linear in albedo (``oren-nayar``, ``fujii``) the albedo is
  eliminated in closed form (variable projection with Kaufman's Jacobian), so each
  pixel solves a 2x2 system (3x3 with a per-pixel roughness). Otherwise albedo is
  a third unknown.
* Roughness is one value for the scene (the default), one per region, or one per
  pixel. The Oren-Nayar models are fitted in ``sigma^2`` (:data:`SQUARED_ROUGHNESS`).
  A shared roughness is fitted jointly with the normals of a subsample of
  pixels (block-arrow normal equations, the roughness by Schur complement, each
  pixel's step kept only where it lowers that pixel's cost); the normals of all
  pixels are then fitted at that roughness, the subsample's both from the joint
  state and from the start, keeping the lower. Near the view axis the
  roughness term vanishes (``tan(beta) -> 0``) and albedo and roughness cannot be
  told apart; a shared roughness is decided by the pixels that can tell, and a
  per-pixel roughness is held to the scene value by a weak prior there (weighted
  by the pixel's noise variance when it is known, by its signal otherwise). The
  conditioning of each pixel's (normal, albedo, roughness) problem is reported.

Everything is vectorised over pixels: batched small solves, no Python loop over
pixels.

The full 1994 model's interreflection term and EON's multiple scattering grow with the
square of the albedo, which they take as a reflectance in [0, 1]: the images' scale is part
of those models, so scaling the images is not a change of albedo alone. Unless it is given,
their fit therefore takes the scene's exposure (image value of unit reflectance under unit
light) as one more shared unknown, fitted with the shared roughness
(:data:`EXPOSURE_BRIGHTEST`); the images are divided by it and its fit works on images
normalised by their own brightness, so its result does not depend on the images' scale.
Without it, a noise-free 16-bit EON render at x0.5 and x0.25 moved EON's normals by up to
1.37 and 2.10 deg (r 0.700 fitted as 0.644 and 0.618); with it by 0.010 deg, the rounding to
16 bits (r 0.700 at each; the full model 0.011 deg). The other models are linear in albedo:
their fits are the same at any scale.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from photostereo.conventions import check_array, check_number
from photostereo.errors import PhotostereoError
from photostereo.estimate._result import PixelFit
from photostereo.estimate.observations import observation_counts
from photostereo.scratch import OBSERVATIONS, scratch_array
from photostereo.reflectance import (
    LINEAR_IN_ALBEDO,
    ROUGHNESS_BOUNDS,
    ROUGHNESS_UNITS,
    check_model,
    local_shading,
    retract,
    tangent_basis,
)

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["SQUARED_ROUGHNESS", "MAX_ITER", "unit_shading", "fit_oren_nayar"]


ROUGHNESS_MODES = ("scene", "region", "pixel")
MIN_OBSERVATIONS = 3
DEFAULT_ROUGHNESS_INIT = 0.3
"""Start value of sigma (radians) or r when none is given."""
MAX_ITER = 50
"""Default iteration limit of each Levenberg-Marquardt stage (``max_iter``; ``report.json`` records it)."""
ILL_CONDITIONED = 1e4
"""Scaled condition number above which a pixel's roughness is called unidentifiable."""

_SHARED_PRIOR = 1e-8
"""Weight of the prior on a shared roughness (toward its start), relative to the sum of
squared observations of its pixels: enough to keep a label whose pixels all face the
camera well-posed, far too weak to bias one that has information."""

SQUARED_ROUGHNESS = ("oren-nayar", "oren-nayar-full")
"""Models whose shading depends on sigma only through sigma^2. The solver fits
``s = sigma^2`` for them: every derivative in sigma carries a factor 2 sigma, so
sigma = 0 would be a stationary point that a fit started (or clipped) there never
leaves; in ``s`` the derivatives at 0 are those of any other roughness, and
a Lambertian surface is reached in one step onto the bound ``s = 0``."""

PIXEL_PRIOR_SD = 0.05
"""Standard deviation of the per-pixel roughness prior on the solver's parameter (sigma^2
or r) when the noise is known: a pixel's roughness moves from the scene value only as
far as its data tell it to, by the same measure at every noise level."""

_SE_FRACTION = 0.01
"""A roughness step below this fraction of the roughness's standard error counts as converged."""

EXPOSURE_BRIGHTEST = (0.02, 2.0)
"""Bracket of the exposure fitted for the models not linear in albedo, as the reflectance it
gives the 99th percentile of the start albedo: from a dark scene, whose multiple scattering
vanishes, to twice white (the start is a Lambertian albedo, which a rough surface's darker
grazing light can halve)."""

EXPOSURE_SAMPLE = 1024
"""Pixels (per label) the exposure is fitted on: one number, which a thousand pixels under
every light settle, at an eighth of the shared stage's cost per try."""

_EXPOSURE_TOL = 1e-3
"""Of the exposure fit, in log exposure (a 0.1% exposure moves EON's r by about 1e-4)."""

_LAMBDA_START = 1e-3
_LAMBDA_MIN, _LAMBDA_MAX = 1e-9, 1e9


@dataclass
class _Equations:
    """Gauss-Newton normal equations of P pixels at one state.

    Column order of ``hessian`` and ``gradient``: the normal's two tangent steps,
    then the albedo (only when it is a free unknown), then the roughness (only
    when it is fitted).
    """

    cost: np.ndarray  # (P,) sum of squared residuals over the used observations
    hessian: np.ndarray  # (P, M, M)
    gradient: np.ndarray  # (P, M), J^T r
    albedo: np.ndarray  # (P,) the albedo the residuals were taken at


try:  # the compiled kernel; the NumPy twin below is its reference and fallback
    from photostereo.estimate import _kernels
except ImportError:  # numba missing
    _kernels = None


def _equations(model, obs, used, lights, normals, albedo, rough, with_roughness, project_albedo,
               squared=False):
    """Residuals and normal equations of every pixel (compiled when numba is present).

    Arguments as :func:`_equations_numpy`.
    """
    if _kernels is None:
        return _equations_numpy(model, obs, used, lights, normals, albedo, rough, with_roughness,
                                project_albedo, squared)
    num_pixels = normals.shape[0]
    m = 2 + (0 if project_albedo else 1) + (1 if with_roughness else 0)
    eq = _Equations(np.empty(num_pixels), np.empty((num_pixels, m, m)), np.empty((num_pixels, m)),
                    np.empty(num_pixels))
    if project_albedo and not with_roughness:
        _kernels.tangent_equations(
            _kernels.MODEL_CODES[model], np.ascontiguousarray(obs),
            np.ascontiguousarray(used if used.dtype == np.float64 else used.astype(bool, copy=False)), lights,
            np.ascontiguousarray(normals), np.ascontiguousarray(rough, dtype=np.float64), squared,
            eq.cost, eq.hessian, eq.gradient, eq.albedo)
        return eq
    _kernels.normal_equations(
        _kernels.MODEL_CODES[model], np.ascontiguousarray(obs),
        np.ascontiguousarray(used if used.dtype == np.float64 else used.astype(bool, copy=False)), lights,
        np.ascontiguousarray(normals), np.ascontiguousarray(albedo, dtype=np.float64),
        np.ascontiguousarray(rough, dtype=np.float64), with_roughness, project_albedo, squared,
        eq.cost, eq.hessian, eq.gradient, eq.albedo)
    return eq


def unit_shading(model, normals, lights, roughness, albedo=None) -> np.ndarray:
    """(K, P) float64 radiance at albedo 1 (:func:`photostereo.reflectance.radiance`), compiled when
    numba is present; ``normals`` (P, 3) unit or zero (zero rows give 0), ``roughness`` (P,).
    With ``albedo``, the radiance per unit albedo at each pixel's own albedo, which differs
    from it for the models not linear in albedo (their multiple scattering grows with it).

    Parameters
    ----------
    model : str
        A reflectance model of :data:`photostereo.reflectance.MODELS`.
    normals : (P, 3) float
    lights : (K, 3) float
    roughness : (P,) float or float
        In the model's unit (README, "Reflectance models").
    albedo : (P,) float, optional
        Positive; default 1.

    Returns
    -------
    shading : (K, P) float64
        ``radiance(albedo) / albedo``.

    References
    ----------
    .. [1] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.
    .. [2] Fujii, Y. (2012). A tiny improvement of Oren-Nayar reflectance model
           (technical note, web).
    .. [3] Portsmouth, J., Kutz, P., & Hill, S. (2025). EON: A practical energy-
           preserving rough diffuse BRDF. Journal of Computer Graphics Techniques (JCGT),
           14(1).

    Examples
    --------
    A pixel facing the camera and a zero normal, under an overhead and an oblique
    light: Lambert's cosines, and the rough model's darker values at sigma 0.5.

    >>> import numpy as np
    >>> from photostereo.estimate.oren_nayar import unit_shading
    >>> normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    >>> lights = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> np.round(unit_shading("lambertian", normals, lights, np.zeros(2)), 3).tolist()
    [[1.0, 0.0], [0.8, 0.0]]
    >>> np.round(unit_shading("oren-nayar", normals, lights, np.full(2, 0.5)), 3).tolist()
    [[0.784, 0.0], [0.628, 0.0]]
    """
    albedo = np.ones(normals.shape[0]) if albedo is None else np.asarray(albedo, dtype=np.float64)
    if _kernels is None:
        from photostereo.reflectance import radiance

        return radiance(model, normals, lights, albedo, roughness) / albedo
    out = np.empty((normals.shape[0], lights.shape[0]))
    _kernels.unit_shading(_kernels.MODEL_CODES[model], np.ascontiguousarray(normals, dtype=np.float64),
                          np.ascontiguousarray(lights, dtype=np.float64),
                          np.ascontiguousarray(np.broadcast_to(roughness, normals.shape[:1]), dtype=np.float64),
                          np.ascontiguousarray(albedo), out)
    return out.T


def _equations_numpy(model, obs, used, lights, normals, albedo, rough, with_roughness, project_albedo,
                     squared=False):
    """Residuals and normal equations of every pixel at (normals, albedo, rough).

    Parameters
    ----------
    obs : (P, K) float64
        Observations, pixel-major, zero where not used.
    used : (P, K) bool or float64
        The observations used; float: the square roots of their weights (0:
        unused), for the cost ``sum_k w_k r_k^2``.
    lights : (K, 3) float64
    normals : (P, 3), albedo : (P,), rough : (P,) float64
    with_roughness : bool
        Add the roughness column.
    project_albedo : bool
        Eliminate albedo in closed form (needs a model linear in albedo); else
        albedo is a column.
    squared : bool
        ``rough`` is sigma^2 (a model of :data:`SQUARED_ROUGHNESS`), and so is
        the roughness column's parameter.
    """
    used = used.T.astype(np.float64)
    obs = obs.T * used
    ci = lights @ normals.T
    cr = normals[:, 2][None, :]
    lv = lights[:, 2][:, None]
    basis = tangent_basis(normals)
    sigma = np.sqrt(np.maximum(rough, 0.0)) if squared else rough
    loc = local_shading(model, ci, cr, lv, 1.0 if project_albedo else albedo, sigma)
    d_rough = loc.d_roughness
    if with_roughness and squared:  # d/d(sigma^2) = d/dsigma / (2 sigma), its limit taken at 1e-6
        at = np.maximum(sigma, 1e-6)
        if np.any(sigma < 1e-6):
            d_rough = local_shading(model, ci, cr, lv, 1.0 if project_albedo else albedo, at).d_roughness
        d_rough = d_rough / (2.0 * at)
    columns = []
    for j in range(2):
        lt = lights @ basis[:, j, :].T
        columns.append((loc.d_ci * lt + loc.d_cr * basis[:, j, 2][None, :]) * used)
    if not project_albedo:
        columns.append(loc.d_albedo * used)
    if with_roughness:
        columns.append(d_rough * used)
    value = loc.value * used

    def dot(a, b):
        return np.einsum("kp,kp->p", a, b)

    m = len(columns)
    num_pixels = normals.shape[0]
    gram = np.empty((num_pixels, m, m))
    for i in range(m):
        for j in range(i, m):
            gram[:, i, j] = gram[:, j, i] = dot(columns[i], columns[j])
    if project_albedo:
        gg = dot(value, value)
        safe_gg = np.where(gg > 0, gg, 1.0)
        rho = np.where(gg > 0, np.maximum(dot(value, obs) / safe_gg, 0.0), 0.0)
        resid = rho * value - obs
        gc = np.stack([dot(value, c) for c in columns], axis=1)
        hessian = rho[:, None, None] ** 2 * (gram - gc[:, :, None] * gc[:, None, :] / safe_gg[:, None, None])
        gradient = rho[:, None] * np.stack([dot(c, resid) for c in columns], axis=1)
    else:
        rho = albedo
        resid = value - obs
        hessian = gram
        gradient = np.stack([dot(c, resid) for c in columns], axis=1)
    return _Equations(dot(resid, resid), hessian, gradient, rho)


def _largest_diagonal(diag):
    """(P,) the largest of each row of ``diag`` (P, M) and 0, as ``diag.max(axis=1, initial=0.0)``,
    column by column: NumPy's reduction over a short strided axis cost 5 ms a fit on the DiLiGenT cat."""
    largest = np.zeros(diag.shape[0])
    for column in diag.T:
        largest = np.maximum(largest, column)
    return largest


def _damped_solve(hessian, rhs, lam):
    """Solve (H + lam diag(H)) x = rhs per pixel; rhs (P, M) or (P, M, R)."""
    m = hessian.shape[-1]
    diag = np.diagonal(hessian, axis1=1, axis2=2)
    # Relative, but never subnormal: a pixel whose Jacobian is zero (albedo 0) then takes a zero
    # step; with a 1e-312 floor its solve was NaN, which the shared roughness's Schur sums spread
    # to every pixel (the fit then never accepted a step and kept its start).
    floor = np.maximum(1e-12 * _largest_diagonal(diag), 1e-300)
    damped = hessian + (lam[:, None] * diag + floor[:, None])[:, :, None] * np.eye(m)
    vector = rhs.ndim == 2
    if m == 2 and vector:  # LAPACK's batched solve of 2x2 systems costs 10x more than the elimination
        (a, b), (c, d) = damped[:, 0].T, damped[:, 1].T
        lower = c / a  # positive definite: no pivoting (and no a * d underflowing at the 1e-300 floor)
        second = (rhs[:, 1] - lower * rhs[:, 0]) / (d - lower * b)
        return np.stack(((rhs[:, 0] - b * second) / a, second), axis=1)
    x = np.linalg.solve(damped, rhs[..., None] if vector else rhs)
    return x[..., 0] if vector else x


def _bounded_step(hessian, gradient, lam, rough, bounds):
    """The damped GN step; where it would take the roughness (last column) past a
    bound, the roughness moves to the bound and the other parameters take their
    best step given that move (the projected step: otherwise a pixel whose optimum
    lies on the bound keeps proposing a step that the clip undoes, and never stops)."""
    step = -_damped_solve(hessian, gradient, lam)
    target = rough + step[:, -1]
    outside = (target < bounds[0]) | (target > bounds[1])
    if outside.any():
        h = hessian[outside]
        to_bound = np.clip(target[outside], *bounds) - rough[outside]
        rest = gradient[outside, :-1] + h[:, :-1, -1] * to_bound[:, None]
        step[outside, :-1] = -_damped_solve(h[:, :-1, :-1], rest, lam[outside])
        step[outside, -1] = to_bound
    return step


def _apply_step(normals, albedo, rough, step, free_albedo, free_rough, bounds):
    """The state after a step; the normal stays in the visible hemisphere."""
    moved = retract(normals, step[:, :2])
    moved[:, 2] = np.maximum(moved[:, 2], 1e-3)
    moved /= np.linalg.norm(moved, axis=1, keepdims=True)
    col = 2
    if free_albedo:
        albedo = np.maximum(albedo + step[:, col], 0.0)
        col += 1
    if free_rough:
        rough = np.clip(rough + step[:, col], *bounds)
    return moved, albedo, rough


def _take(eq: _Equations, index) -> _Equations:
    return _Equations(eq.cost[index], eq.hessian[index], eq.gradient[index], eq.albedo[index])


def _put(eq: _Equations, index, part: _Equations) -> None:
    eq.cost[index] = part.cost
    eq.hessian[index] = part.hessian
    eq.gradient[index] = part.gradient
    eq.albedo[index] = part.albedo


def _fit_shared_roughness(model, obs, used, lights, normals, albedo, labels, num_labels, rough0,
                          prior_weight, max_iter, tol, bounds, squared):
    """Joint LM over the normals (and albedo) of P pixels and one roughness per label.

    The normal equations are block-arrow: each pixel's block couples only to its
    label's roughness. The roughness step is solved by Schur complement, with one
    LM damping per label and one per pixel. A label's roughness step is kept if its
    total cost fell; given the roughness the pixels are independent, so each pixel
    keeps its own step only if that lowers its cost at the new roughness (else it
    stays where it was): no pixel can trade its basin for a fall of the label's
    total. The roughness has converged when its step is below ``tol`` or below
    1% of its standard error (and nearly all normals have settled).

    Parameters
    ----------
    rough0 : float
        Start, in the solver's parameter (sigma^2 for :data:`SQUARED_ROUGHNESS`).
    bounds : (float, float)
        Of the parameter.
    squared : bool
        The parameter is sigma^2.

    Returns
    -------
    rough : (R,) float64, normals : (P, 3), albedo : (P,), iterations : int,
    converged : (R,) bool, std_error : (R,) float64 (of the parameter, normals re-fitted)
    """
    project = LINEAR_IN_ALBEDO[model]
    rough = np.full(num_labels, rough0, dtype=np.float64)
    std_error = np.full(num_labels, np.inf)

    def equations(n, a, r):
        return _equations(model, obs, used, lights, n, a, r[labels], True, project, squared)

    eq = equations(normals, albedo, rough)
    lam_label = np.full(num_labels, _LAMBDA_START)
    lam_pixel = np.full(labels.size, _LAMBDA_START)
    members = np.bincount(labels, None, num_labels)
    num_params = 3 * members + 1
    dof = np.maximum(np.bincount(labels, np.count_nonzero(used, axis=1), num_labels) - num_params, 1)
    converged = np.zeros(num_labels, dtype=bool)
    iterations = 0

    def label_cost(costs, r):
        return np.bincount(labels, costs, num_labels) + prior_weight * (r - rough0) ** 2

    for iterations in range(1, max_iter + 1):
        local = eq.hessian[:, :-1, :-1]
        coupling = eq.hessian[:, :-1, -1]
        solved = _damped_solve(local, np.stack([eq.gradient[:, :-1], coupling], axis=2), lam_pixel)
        x_grad, x_coup = solved[..., 0], solved[..., 1]
        reduced = np.bincount(labels, eq.hessian[:, -1, -1] - np.sum(coupling * x_coup, axis=1), num_labels)
        rhs = np.bincount(labels, eq.gradient[:, -1] - np.sum(coupling * x_grad, axis=1), num_labels)
        schur = reduced * (1.0 + lam_label) + prior_weight
        rhs = rhs + prior_weight * (rough - rough0)
        d_rough = -rhs / np.maximum(schur, 1e-300)
        d_rough = np.clip(rough + d_rough, *bounds) - rough
        step_local = -(x_grad + x_coup * d_rough[labels][:, None])
        step = np.concatenate([step_local, np.zeros((len(labels), 1))], axis=1)
        t_normals, t_albedo, _ = _apply_step(normals, albedo, rough[labels], step, not project, False, bounds)
        t_rough = rough + d_rough
        t_eq = equations(t_normals, t_albedo, t_rough)
        # each pixel's better of its step and its old state, at the new roughness
        stay = equations(normals, albedo, t_rough) if np.any(d_rough != 0) else eq
        better = t_eq.cost <= stay.cost
        before = label_cost(eq.cost, rough)
        after = label_cost(np.where(better, t_eq.cost, stay.cost), t_rough)
        accept = after <= before
        take, hold = accept[labels] & better, accept[labels] & ~better
        normals = np.where(take[:, None], t_normals, normals)
        albedo = np.where(take, t_albedo, albedo)
        rough = np.where(accept, t_rough, rough)
        _put(eq, take, _take(t_eq, take))
        _put(eq, hold, _take(stay, hold))
        # The Schur step is the Newton step of the cost with the normals re-fitted; it
        # means that only once the normals have (nearly all) settled too. They are
        # refined afterwards, so 1e-4 rad is close enough here.
        moving = np.bincount(labels, np.max(np.abs(step_local[:, :2]), axis=1) > 1e-4, num_labels)
        noise = np.bincount(labels, eq.cost, num_labels) / dof
        std_error = np.sqrt(noise / np.maximum(reduced + prior_weight, 1e-300))
        small = np.abs(d_rough) < np.maximum(tol, _SE_FRACTION * std_error)
        converged = small & (moving <= 0.01 * members)
        lam_label = np.clip(np.where(accept, lam_label / 3.0, lam_label * 4.0), _LAMBDA_MIN, _LAMBDA_MAX)
        lam_pixel = np.clip(np.where(take, lam_pixel / 3.0, np.where(better, lam_pixel, lam_pixel * 4.0)),
                            _LAMBDA_MIN, _LAMBDA_MAX)
        if np.all(converged | (lam_label >= _LAMBDA_MAX)):
            break
    return rough, normals, albedo, iterations, converged, std_error


def _fit_pixels(model, obs, used, lights, normals, albedo, rough, free_rough, prior_center, prior_weight,
                max_iter, tol, bounds, squared, progress=None):
    """Independent per-pixel LM at a fixed roughness, or with a per-pixel roughness.

    The roughness is the solver's parameter (sigma^2 for :data:`SQUARED_ROUGHNESS`,
    ``squared``), within ``bounds``; a per-pixel one carries the prior
    ``prior_weight (r - prior_center)^2`` and stops at a bound by a projected step.
    A pixel has converged when every component of its step is below ``tol`` or
    below 1% of that parameter's noise-limited standard deviation
    ``sqrt(s^2 / H_jj)`` (at the models' kinks GN otherwise zig-zags on at that
    scale); converged pixels drop out of the active set.

    ``progress(done, total)``, when given, is called after each iteration with the
    pixels that have stopped.

    Returns
    -------
    normals, albedo, rough, iterations (P,) int32, converged (P,) bool, eq (final _Equations)
    """
    project = LINEAR_IN_ALBEDO[model]
    num_pixels = normals.shape[0]

    def evaluate(idx, n, a, r):
        whole = idx.size == num_pixels  # active sets only shrink, so this is every pixel in order
        eq = _equations(model, obs if whole else obs[idx], used if whole else used[idx], lights, n, a, r,
                        free_rough, project, squared)
        if free_rough:
            offset = r - prior_center[idx]
            eq.cost += prior_weight[idx] * offset**2
            eq.hessian[:, -1, -1] += prior_weight[idx]
            eq.gradient[:, -1] += prior_weight[idx] * offset
        return eq

    everyone = np.arange(num_pixels)
    num_params = 3 + (1 if free_rough else 0)
    dof = np.maximum(np.count_nonzero(used, axis=1) - num_params, 1)
    eq = evaluate(everyone, normals, albedo, rough)
    albedo = eq.albedo.copy()
    lam = np.full(num_pixels, _LAMBDA_START)
    iterations = np.zeros(num_pixels, dtype=np.int32)
    converged = np.zeros(num_pixels, dtype=bool)
    active = everyone
    for _ in range(max_iter):
        if active.size == 0:
            break
        cur = _take(eq, active)
        if free_rough:
            step = _bounded_step(cur.hessian, cur.gradient, lam[active], rough[active], bounds)
        else:
            step = -_damped_solve(cur.hessian, cur.gradient, lam[active])
        # a step below tol (or far below the noise) changes nothing that matters:
        # take it and stop, unevaluated
        diag = np.maximum(np.diagonal(cur.hessian, axis1=1, axis2=2), 1e-300)
        noise_sd = np.sqrt(cur.cost / dof[active])[:, None] / np.sqrt(diag)
        tiny = np.all(np.abs(step) < np.maximum(tol, 0.01 * noise_sd), axis=1)
        if tiny.any():
            done = active[tiny]
            normals[done], albedo[done], rough[done] = _apply_step(
                normals[done], albedo[done], rough[done], step[tiny], not project, free_rough, bounds)
            converged[done] = True
            active, cur, step = active[~tiny], _take(cur, ~tiny), step[~tiny]
            if active.size == 0:
                break
        t_n, t_a, t_r = _apply_step(normals[active], albedo[active], rough[active], step, not project,
                                    free_rough, bounds)
        t_eq = evaluate(active, t_n, t_a, t_r)
        iterations[active] += 1
        accept = t_eq.cost <= cur.cost
        moved = active[accept]
        normals[moved], albedo[moved], rough[moved] = t_n[accept], t_eq.albedo[accept], t_r[accept]
        _put(eq, moved, _take(t_eq, accept))
        lam[active] = np.clip(np.where(accept, lam[active] / 3.0, lam[active] * 4.0), _LAMBDA_MIN, _LAMBDA_MAX)
        active = active[lam[active] < _LAMBDA_MAX]  # the rest are stuck
        if progress is not None:
            progress(num_pixels - active.size, num_pixels)
    if progress is not None:
        progress(num_pixels, num_pixels)
    return normals, albedo, rough, iterations, converged, eq


def _uncertainty_deg(eq: _Equations, counts, num_params):
    """Angular standard deviation (degrees) of the normal from the GN covariance.

    ``cov = s^2 H^-1`` with ``s^2 = cost / (n - params)``; the normal's block
    gives ``sqrt(trace)`` radians, since a tangent step of length d turns it by d.
    """
    dof = np.maximum(counts - num_params, 1)
    s2 = eq.cost / dof
    m = eq.hessian.shape[-1]
    diag = np.diagonal(eq.hessian, axis1=1, axis2=2)
    floor = 1e-12 * np.maximum(_largest_diagonal(diag), 1e-300)
    floored = eq.hessian + floor[:, None, None] * np.eye(m)
    if m == 2:  # the inverse's trace by elimination: LAPACK's batched inverse costs 10x more
        (a, b), (c, d) = floored[:, 0].T, floored[:, 1].T
        schur = d - c / a * b  # positive definite: the inverse's diagonal is d / (a schur), 1 / schur
        with np.errstate(over="ignore"):  # a zero Hessian's subnormal floor: infinite, as LAPACK's
            trace = np.maximum((d / a + 1.0) / schur, 0.0)
    else:
        inv = np.linalg.inv(floored)
        trace = np.maximum(inv[:, 0, 0] + inv[:, 1, 1], 0.0)
    with np.errstate(invalid="ignore"):  # 0 x inf: a zero Hessian's is unknown (NaN)
        return np.degrees(np.sqrt(s2 * trace))


def _condition_numbers(model, obs, used, lights, normals, albedo, param, squared=False):
    """Scaled condition number of each pixel's full (normal, albedo, roughness) GN Hessian, in
    the fit's roughness parameter ``param`` (sigma^2 when ``squared``): in sigma itself the
    roughness column vanishes at sigma = 0, where most real scenes settle, and every pixel
    would read as unidentifiable."""
    eq = _equations(model, obs, used, lights, normals, albedo, param, True, False, squared)
    diag = np.diagonal(eq.hessian, axis1=1, axis2=2)
    scale = 1.0 / np.sqrt(np.maximum(diag, 1e-300))
    scaled = eq.hessian * scale[:, :, None] * scale[:, None, :]
    eig = np.linalg.eigvalsh(scaled)
    return eig[:, -1] / np.maximum(eig[:, 0], 1e-300 * eig[:, -1] + 1e-300)


def _subsample(labels, num_labels, per_label):
    """Up to ``per_label`` indices of each label, evenly strided; all when None."""
    if per_label is None:
        return np.arange(labels.size)
    picks = []
    for label in range(num_labels):
        members = np.flatnonzero(labels == label)
        stride = max(1, members.size // per_label)
        picks.append(members[::stride][:per_label])
    return np.sort(np.concatenate(picks)) if picks else np.zeros(0, dtype=np.int64)


def fit_oren_nayar(
    intensities,
    lights,
    valid,
    init_normals,
    init_albedo=None,
    *,
    model: str = "oren-nayar",
    roughness_mode: str = "scene",
    regions=None,
    roughness_init=None,
    roughness_fixed: bool = False,
    roughness_prior: float = 1e-4,
    noise_variance=None,
    weights=None,
    exposure: float | None = None,
    sample_pixels: int | None = 4096,
    max_iter: int = MAX_ITER,
    tol: float = 1e-7,
    progress=None,
) -> PixelFit:
    """Fit normals, albedo and roughness of a rough-diffuse model, pixel by pixel.

    Parameters
    ----------
    intensities : (K, P) float
        Grey observations (light intensities divided out).
    lights : (K, 3) float
        Unit light directions.
    valid : (K, P) bool or None
        Usable observations (neither shadowed nor saturated); None uses every
        finite one. Non-finite observations are never used.
    init_normals : (P, 3) float
        Starting normals, e.g. robust Lambertian; NaN or zero rows start at the
        view axis.
    init_albedo : (P,) float, optional
        Starting albedo for the models not linear in albedo (ignored by the
        others, which eliminate it); a projection of the data when absent.
    model : str
        ``"oren-nayar"`` (qualitative), ``"oren-nayar-full"``, ``"fujii"``,
        ``"eon"`` (or ``"lambertian"``, a shadow-aware Lambertian refinement).
    roughness_mode : {"scene", "region", "pixel"}
        One roughness for the scene, one per label of ``regions``, or one per
        pixel (held to the scene value by ``roughness_prior`` where unidentifiable).
    regions : (P,) int, optional
        Non-negative region labels, for ``roughness_mode="region"``.
    roughness_init : float, optional
        Start of the roughness (sigma radians or r); 0.3 when absent.
    roughness_fixed : bool
        Take ``roughness_init`` as the shared roughness instead of fitting it
        (scene mode: every pixel's roughness; pixel mode: the prior's centre).
        Lets tiles and bands share one roughness fitted once.
    roughness_prior : float
        Weight of the per-pixel prior (``roughness_mode="pixel"``) pulling the
        roughness to the scene value, relative to the sum of the pixel's squared
        observations. It acts on the solver's parameter: sigma^2 for
        :data:`SQUARED_ROUGHNESS`, r otherwise.
    noise_variance : (P,) float, optional
        Each pixel's noise variance (e.g. a noise model's mean over its
        observations). When given, the per-pixel prior is a Gaussian of standard
        deviation :data:`PIXEL_PRIOR_SD` on the parameter (weight
        ``noise_variance / PIXEL_PRIOR_SD^2``) instead of ``roughness_prior``:
        weighted by the noise, not by the signal. (A shared roughness carries a far weaker prior toward
        ``roughness_init``, only to stay well-posed.)
    weights : (K, P) float, optional
        Non-negative per-observation weights of the least squares (robust losses
        by iteratively reweighted least squares,
        :func:`photostereo.estimate.observations.fit_robust`); 1 when absent.
    exposure : float, optional
        For the models not linear in albedo (``"oren-nayar-full"``, ``"eon"``): the
        image value of unit reflectance under unit light, ``y = exposure * radiance``.
        Fitted when absent (:func:`_fit_exposure`, on the shared roughness's sample,
        at the fixed roughness when ``roughness_fixed``), so that their fit does not
        depend on the images' scale; given, it is held (tiles and bands share one).
        Ignored by the other models.
    sample_pixels : int or None
        Pixels per label used to fit a shared roughness (None: all); the normals
        of all pixels are fitted afterwards at that roughness.
    max_iter : int
        Iteration limit of each LM stage.
    tol : float
        Convergence threshold on the step (radians of normal, units of albedo
        and of the roughness parameter); a step below 1% of the parameter's
        standard error also counts as converged.
    progress : callable, optional
        ``progress(done, total)`` after each iteration of the every-pixel stage,
        with the pixels that have stopped (for a progress bar).

    Returns
    -------
    fit : PixelFit
        ``normals`` (P, 3) (NaN rows where invalid), ``albedo``, ``roughness``,
        ``residual`` (RMS), ``iterations``, ``converged``, ``uncertainty``
        (degrees), ``valid`` (at least 3 used observations). ``info`` holds
        ``model``, ``roughness_mode``, ``roughness`` (scene value or per label),
        ``roughness_unit``, ``converged_pixels``, ``iterations_mean``/``max``,
        ``condition`` (median, p95 and fraction above 1e4 of the scaled condition
        number of the (normal, albedo, roughness) problem, over the roughness
        sample), ``timings``; for the models not linear in albedo ``exposure`` (the
        returned ``albedo`` is in image units, the reflectance ``albedo / exposure``).

    Raises
    ------
    PhotostereoError
        Bad shapes, unknown model or mode, or bad region labels.

    References
    ----------
    .. [1] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.
    .. [2] Fujii, Y. (2012). A tiny improvement of Oren-Nayar reflectance model
           (technical note, web).
    .. [3] Portsmouth, J., Kutz, P., & Hill, S. (2025). EON: A practical energy-
           preserving rough diffuse BRDF. Journal of Computer Graphics Techniques (JCGT),
           14(1).
    .. [4] Marquardt, D. W. (1963). An algorithm for least-squares estimation of
           nonlinear parameters. Journal of the Society for Industrial and Applied
           Mathematics, 11(2), 431-441.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(12, polar_deg=45.0),
    ...                          model="oren-nayar", roughness=0.5, albedo=0.6)
    >>> stack = scene.to_stack()
    >>> import numpy as np
    >>> from photostereo.estimate import fit_lambertian_robust, masked_observations
    >>> from photostereo.estimate.oren_nayar import fit_oren_nayar
    >>> intensities, usable = masked_observations(stack)
    >>> start = fit_lambertian_robust(intensities, stack.light_directions, usable)
    >>> fit = fit_oren_nayar(intensities, stack.light_directions, usable, start.normals, start.albedo)
    >>> round(float(np.median(fit.roughness)), 2), round(float(np.median(fit.albedo)), 2)
    (0.5, 0.6)
    """
    start = time.perf_counter()
    problem = _checked_problem(intensities, lights, valid, init_normals, init_albedo, model, roughness_mode,
                               regions, roughness_init, roughness_fixed, noise_variance, weights)
    if exposure is not None:
        exposure = check_number("exposure", exposure)
        if not exposure > 0:
            raise PhotostereoError(f"exposure: must be a positive finite number, got {exposure}")
    state = _start_state(problem, init_normals, init_albedo, weights)
    timings = {}
    t0 = time.perf_counter()
    if problem.has_rough and not LINEAR_IN_ALBEDO[model]:
        if exposure is None:
            exposure = _fit_exposure(problem, state, sample_pixels, max_iter, tol)
            timings["exposure"] = time.perf_counter() - t0
        _divide_by_exposure(problem, state, exposure)
    else:
        exposure = None
    t0 = time.perf_counter()
    shared = _shared_stage(problem, state, sample_pixels, max_iter, tol)
    timings["roughness"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pixels = _pixel_stage(problem, state, shared, roughness_prior, max_iter, tol, progress)
    timings["normals"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    diagnostics = _diagnostics(problem, state, shared, pixels, sample_pixels)
    timings["diagnostics"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - start
    return _assemble(problem, state, shared, pixels, diagnostics, sample_pixels, timings, exposure)


@dataclass
class _Problem:
    """The checked inputs of :func:`fit_oren_nayar`, in the solver's terms."""

    model: str
    roughness_mode: str
    y: np.ndarray  # (K, P) observations as given
    lights: np.ndarray  # (K, 3) float64
    used: np.ndarray  # (K, P) bool: usable and finite
    labels: np.ndarray  # (P,) int64 region labels (0 outside region mode)
    noise_variance: np.ndarray | None
    roughness_fixed: bool
    has_rough: bool
    squared: bool  # the roughness parameter is sigma^2 (SQUARED_ROUGHNESS)
    rough0: float  # start of the roughness (sigma or r)
    bounds: tuple  # (low, high) of the roughness parameter

    def to_parameter(self, value):
        return value * value if self.squared else value

    def to_roughness(self, value):
        return np.sqrt(np.maximum(value, 0.0)) if self.squared else value


def _checked_problem(intensities, lights, valid, init_normals, init_albedo, model, roughness_mode, regions,
                     roughness_init, roughness_fixed, noise_variance, weights) -> _Problem:
    """Check every argument of :func:`fit_oren_nayar` (one-line :class:`PhotostereoError` naming it)."""
    check_model(model)
    if roughness_mode not in ROUGHNESS_MODES:
        raise PhotostereoError(f"roughness_mode: {roughness_mode!r} is not one of {', '.join(ROUGHNESS_MODES)}")
    dims: dict = {}
    y = check_array("intensities", intensities, ("K", "P"), dtype_kind="fiu", dims=dims)
    lights = np.asarray(check_array("lights", lights, ("K", 3), dtype_kind="fiu", finite=True, dims=dims),
                        dtype=np.float64)
    check_array("init_normals", init_normals, ("P", 3), dtype_kind="fiu", dims=dims)
    finite = np.isfinite(y)
    if valid is None:
        used_b = finite
    else:
        used_b = check_array("valid", valid, ("K", "P"), dtype_kind="b", dims=dims) & finite
    if init_albedo is not None:
        check_array("init_albedo", init_albedo, ("P",), dtype_kind="fiu", dims=dims)
    if noise_variance is not None:
        noise_variance = check_array("noise_variance", noise_variance, ("P",), dtype_kind="fiu", dims=dims)
    if weights is not None:
        weights = check_array("weights", weights, ("K", "P"), dtype_kind="fiu", dims=dims)
        if not np.all(weights[used_b] >= 0):
            raise PhotostereoError("weights: must be non-negative and finite where observations are used")
    has_rough = ROUGHNESS_UNITS[model] is not None
    bounds = ROUGHNESS_BOUNDS[model]
    rough0 = DEFAULT_ROUGHNESS_INIT if roughness_init is None else float(roughness_init)
    if has_rough and not bounds[0] <= rough0 <= bounds[1]:
        raise PhotostereoError(f"roughness_init: {rough0} is outside {bounds} for {model}")
    if not has_rough:
        rough0 = 0.0
    if roughness_fixed and (roughness_init is None or roughness_mode == "region"):
        raise PhotostereoError("roughness_fixed: needs roughness_init, in scene or pixel mode")
    if roughness_mode == "region":
        if regions is None:
            raise PhotostereoError("regions: roughness_mode='region' needs (P,) region labels")
        labels = check_array("regions", regions, ("P",), dtype_kind="iu", dims=dims).astype(np.int64)
        if labels.size and labels.min() < 0:
            raise PhotostereoError("regions: labels must be non-negative integers")
    else:
        labels = np.zeros(dims["P"], dtype=np.int64)
    # The solver's roughness parameter: sigma^2 where sigma would be stationary at 0.
    squared = model in SQUARED_ROUGHNESS
    param_bounds = tuple(value * value for value in bounds) if squared else bounds
    return _Problem(model, roughness_mode, y, lights, used_b, labels, noise_variance, roughness_fixed,
                    has_rough, squared, rough0, param_bounds)


@dataclass
class _State:
    """The pixels with enough observations, pixel-major, and their start."""

    idx: np.ndarray  # (N,) indices of those pixels among the P
    counts: np.ndarray  # (P,) usable observations of every pixel
    obs: np.ndarray  # (N, K) float64, zero where not used
    used: np.ndarray  # (N, K) bool, or float64 square roots of the weights
    normals: np.ndarray  # (N, 3)
    albedo: np.ndarray  # (N,)
    energy: np.ndarray  # (N,) weighted sum of squared observations


def _start_state(problem: _Problem, init_normals, init_albedo, weights) -> _State:
    """Gather the pixels with at least :data:`MIN_OBSERVATIONS` usable observations and their
    start: the given normals (NaN or zero rows at the view axis, kept in the visible
    hemisphere), the given albedo or the Lambertian projection of the data on them."""
    counts = observation_counts(problem.used)
    idx = np.flatnonzero(counts >= MIN_OBSERVATIONS)
    normals = np.nan_to_num(np.asarray(init_normals, dtype=np.float64)[idx])
    length = np.linalg.norm(normals, axis=1)
    normals = np.where(length[:, None] > 0, normals / np.where(length > 0, length, 1.0)[:, None], [0.0, 0.0, 1.0])
    normals[:, 2] = np.maximum(normals[:, 2], 1e-3)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    used, obs, projection, energy = _pixel_major(problem.y, problem.used, idx, normals, problem.lights)
    if init_albedo is not None and not LINEAR_IN_ALBEDO[problem.model]:
        albedo = np.nan_to_num(np.asarray(init_albedo, dtype=np.float64)[idx])
    else:  # the Lambertian projection of the data on the start normals
        albedo = projection
    if weights is not None:  # the solvers take the square roots of the weights in place of the flags
        used = np.ascontiguousarray(np.sqrt(np.asarray(weights, dtype=np.float64)[:, idx].T) * used)
        energy = np.einsum("pk,pk,pk->p", obs, obs, used * used)
    return _State(idx, counts, obs, used, normals, albedo, energy)


def _fit_exposure(problem: _Problem, state: _State, sample_pixels, max_iter, tol) -> float:
    """The exposure ``g`` of a model not linear in albedo (``y = g * radiance``): bounded Brent
    over log ``g`` of the cost, in image units, of the shared stage's fit (at a fixed roughness:
    of the pixels' fit) on :data:`EXPOSURE_SAMPLE` pixels per label with the images divided by
    ``g``, each fit started where the best so far ended. The bracket, :data:`EXPOSURE_BRIGHTEST`,
    is relative to the start albedo's 99th percentile, so the same images at another scale give
    the same fit, scaled; 1 where there is no signal."""
    from scipy.optimize import minimize_scalar

    per_label = EXPOSURE_SAMPLE if sample_pixels is None else min(sample_pixels, EXPOSURE_SAMPLE)
    _, _, fit_labels, count, sample, prior = _joint_sample(problem, state, per_label)
    bright = float(np.percentile(state.albedo[sample], 99)) if sample.size else 0.0
    if not bright > 0:
        return 1.0
    obs, used, sample_labels = state.obs[sample], state.used[sample], fit_labels[sample]
    # the best fit so far, its albedo in image units: where the next one starts
    best = {"cost": np.inf, "normals": state.normals[sample], "albedo": state.albedo[sample],
            "param": np.full(count, problem.to_parameter(problem.rough0))}

    def cost(log_reflectance):
        g = bright / np.exp(log_reflectance)
        y, start_a = obs / g, best["albedo"] / g
        if problem.roughness_fixed:
            param = best["param"][sample_labels]
            normals, a, _, _, _, eq = _fit_pixels(problem.model, y, used, problem.lights, best["normals"].copy(),
                                                  start_a, param.copy(), False, param, np.zeros(sample.size),
                                                  max_iter, tol, problem.bounds, problem.squared)
            rough = best["param"]
        else:
            rough, normals, a, *_ = _fit_shared_roughness(
                problem.model, y, used, problem.lights, best["normals"], start_a, sample_labels, count,
                float(best["param"][0]) if count == 1 else problem.to_parameter(problem.rough0),
                prior / (g * g), max_iter, tol, problem.bounds, problem.squared)
            eq = _equations(problem.model, y, used, problem.lights, normals, a, rough[sample_labels], False, False,
                            problem.squared)
        value = g * g * float(eq.cost.sum())
        if value < best["cost"]:
            best.update(cost=value, normals=normals, albedo=a * g, param=rough)
        return value

    found = minimize_scalar(cost, bounds=tuple(np.log(EXPOSURE_BRIGHTEST)), method="bounded",
                            options={"xatol": _EXPOSURE_TOL})
    return bright / float(np.exp(found.x))


def _divide_by_exposure(problem: _Problem, state: _State, exposure: float) -> None:
    """The observations (and what scales with them) in units of ``exposure``, in place."""
    state.obs = state.obs / exposure
    state.albedo = state.albedo / exposure
    state.energy = state.energy / exposure**2
    if problem.noise_variance is not None:
        problem.noise_variance = np.asarray(problem.noise_variance, dtype=np.float64) / exposure**2


def _pixel_major(y, used, idx, normals, lights):
    """The pixels ``idx`` of (K, P) ``y`` and ``used``, pixel-major (each pixel's observations
    contiguous), with the Lambertian projection of each pixel's data on its ``normals``
    (N, 3) and the sum of its squared observations.

    Returns
    -------
    flags : (N, K) bool, obs : (N, K) float64 (0 where not used), projection : (N,), energy : (N,)
    """
    if _kernels is None or y.dtype not in (np.float32, np.float64):
        flags = np.ascontiguousarray(used[:, idx].T)
        obs = np.where(flags, y[:, idx].T, 0.0).astype(np.float64)
        shade = np.maximum(normals @ lights.T, 0.0) * flags
        projection = np.einsum("pk,pk->p", shade, obs) / np.maximum(np.einsum("pk,pk->p", shade, shade), 1e-300)
        return flags, obs, projection, np.einsum("pk,pk->p", obs, obs)
    # the float64 values in the noise model's residual buffer, written already (no fresh pages)
    flags = np.empty((idx.size, y.shape[0]), dtype=bool)
    obs = scratch_array(OBSERVATIONS, idx.size * y.shape[0]).reshape(idx.size, y.shape[0])
    projection, energy = np.empty(idx.size), np.empty(idx.size)
    _kernels.pixel_major(np.ascontiguousarray(y), np.ascontiguousarray(used), idx, normals, lights, obs, flags,
                         projection, energy)
    return flags, obs, projection, energy


@dataclass
class _Shared:
    """Stage 1's result: the shared roughness parameter of each label and of each pixel."""

    uniq: np.ndarray  # (R,) the region labels present
    labels: np.ndarray  # (N,) each pixel's index into uniq
    label_param: np.ndarray  # (R,)
    converged: np.ndarray  # (R,) bool
    std_error: np.ndarray  # (R,) of the parameter (NaN where not fitted)
    iterations: int
    param: np.ndarray  # (N,) the parameter each pixel starts stage 2 with
    sample: np.ndarray  # pixels (indices into N) the joint fit used
    start_normals: np.ndarray  # (N, 3) and start_albedo (N,): the state before the joint fit
    start_albedo: np.ndarray


def _joint_sample(problem: _Problem, state: _State, per_label):
    """The labels and subsample of a joint fit of one roughness per label.

    Returns
    -------
    uniq : (R,) the region labels present, labels : (N,) each pixel's index into ``uniq``,
    fit_labels : (N,) the joint fit's label of each pixel (all 0 but in region mode),
    count : int (of fit labels), sample : (S,) pixel indices (:func:`_subsample`),
    prior : (count,) float64 the weight of each fit label's roughness prior (:data:`_SHARED_PRIOR`)
    """
    uniq, labels = np.unique(problem.labels[state.idx], return_inverse=True)
    region = problem.roughness_mode == "region"
    fit_labels = labels if region else np.zeros_like(labels)
    count = uniq.size if region else 1
    sample = _subsample(fit_labels, count, per_label)
    prior = _SHARED_PRIOR * np.bincount(fit_labels[sample], state.energy[sample], count)
    return uniq, labels, fit_labels, count, sample, prior


def _shared_stage(problem: _Problem, state: _State, sample_pixels, max_iter, tol) -> _Shared:
    """Stage 1: one roughness per label (scene or region; the prior centre in pixel mode),
    fitted jointly with the normals of a subsample (:func:`_fit_shared_roughness`), whose
    normals and albedo in ``state`` are updated in place."""
    uniq, labels, fit_labels, fit_count, sample, prior_label = _joint_sample(problem, state, sample_pixels)
    num_labels = uniq.size
    param0 = problem.to_parameter(problem.rough0)
    shared = _Shared(uniq, labels, np.full(num_labels, param0), np.ones(num_labels, dtype=bool),
                     np.full(num_labels, np.nan), 0, np.full(state.idx.size, param0), np.zeros(0, dtype=np.int64),
                     state.normals.copy(), state.albedo.copy())
    if problem.has_rough and state.idx.size and not problem.roughness_fixed:
        (shared.label_param, state.normals[sample], state.albedo[sample], shared.iterations, shared.converged,
         shared.std_error) = _fit_shared_roughness(
            problem.model, state.obs[sample], state.used[sample], problem.lights, state.normals[sample],
            state.albedo[sample], fit_labels[sample], fit_count, param0, prior_label, max_iter, tol,
            problem.bounds, problem.squared)
        shared.param = shared.label_param[fit_labels]
        shared.sample = sample
    return shared


@dataclass
class _Pixels:
    """Stage 2's result over the N pixels."""

    normals: np.ndarray
    albedo: np.ndarray
    param: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    eq: _Equations
    free_rough: bool
    prior_center: np.ndarray
    prior_weight: np.ndarray


def _pixel_stage(problem: _Problem, state: _State, shared: _Shared, roughness_prior, max_iter, tol,
                 progress) -> _Pixels:
    """Stage 2: every pixel's normal (and albedo, and roughness in pixel mode) at the shared
    roughness (:func:`_fit_pixels`). The joint stage may leave a pixel in another basin than
    its start's, so the sample is fitted from the start too, keeping whichever ends lower."""
    free_rough = problem.has_rough and problem.roughness_mode == "pixel"
    prior_center = shared.param.copy()
    if problem.noise_variance is None:
        prior_weight = roughness_prior * state.energy
    else:
        prior_weight = np.asarray(problem.noise_variance, dtype=np.float64)[state.idx] / PIXEL_PRIOR_SD ** 2

    def fit_pixels(index, start_n, start_a, start_p):
        """Stage 2 on the pixels ``index`` (all, without copying the observations, when None)."""
        pick = slice(None) if index is None else index
        return _fit_pixels(problem.model, state.obs[pick], state.used[pick], problem.lights, start_n[pick].copy(),
                           start_a[pick].copy(), start_p[pick].copy(), free_rough, prior_center[pick],
                           prior_weight[pick], max_iter, tol, problem.bounds, problem.squared,
                           progress if index is None else None)

    normals, albedo, param, iterations, converged, eq = fit_pixels(None, state.normals, state.albedo, shared.param)
    sample = shared.sample
    if sample.size:  # from the start normals, at the roughness the first pass reached
        alt_n, alt_a, alt_p, alt_it, alt_conv, alt_eq = fit_pixels(sample, shared.start_normals,
                                                                   shared.start_albedo, param)
        lower = alt_eq.cost < eq.cost[sample]
        chosen = sample[lower]
        normals[chosen], albedo[chosen], param[chosen] = alt_n[lower], alt_a[lower], alt_p[lower]
        iterations[chosen] = iterations[chosen] + alt_it[lower]
        converged[chosen] = alt_conv[lower]
        _put(eq, chosen, _take(alt_eq, lower))
    return _Pixels(normals, albedo, param, iterations, converged, eq, free_rough, prior_center, prior_weight)


def _diagnostics(problem: _Problem, state: _State, shared: _Shared, pixels: _Pixels, sample_pixels):
    """Stage 3: each pixel's normal uncertainty (degrees) and RMS residual (the prior's term
    left out), and the conditioning summary over the shared-roughness sample of every label.

    Returns
    -------
    uncertainty : (N,), rms : (N,) float64, condition : dict
    """
    counts = state.counts[state.idx]
    num_params = 3 + (1 if pixels.free_rough else 0)  # normal (2), albedo (free or eliminated), roughness
    uncertainty = _uncertainty_deg(pixels.eq, counts, num_params) if state.idx.size else np.zeros(0)
    prior_cost = pixels.prior_weight * (pixels.param - pixels.prior_center) ** 2 if pixels.free_rough else 0.0
    rms = np.sqrt(np.maximum(pixels.eq.cost - prior_cost, 0.0) / np.maximum(counts, 1))
    condition = {}
    if problem.has_rough and state.idx.size:
        probe = _subsample(shared.labels, shared.uniq.size, sample_pixels)
        cond = _condition_numbers(problem.model, state.obs[probe], state.used[probe], problem.lights,
                                  pixels.normals[probe], pixels.albedo[probe], pixels.param[probe],
                                  problem.squared)
        condition = {
            "median": float(np.median(cond)),
            "p95": float(np.percentile(cond, 95)),
            "fraction_above_1e4": float(np.mean(cond > ILL_CONDITIONED)),
        }
    return uncertainty, rms, condition


def _assemble(problem: _Problem, state: _State, shared: _Shared, pixels: _Pixels, diagnostics, sample_pixels,
              timings, exposure) -> PixelFit:
    """The :class:`PixelFit` over all P pixels (NaN, 0 or False where too few observations) and its
    info; albedo and residual back in image units where the images were divided by ``exposure``."""
    uncertainty, rms, condition = diagnostics
    scale = 1.0 if exposure is None else exposure
    model, idx, num_pixels = problem.model, state.idx, problem.y.shape[1]
    rough = problem.to_roughness(pixels.param)
    label_rough = problem.to_roughness(shared.label_param)
    scene_rough = float(np.median(problem.to_roughness(shared.param))) if shared.param.size else problem.rough0

    def scatter(values, fill, dtype=np.float64):
        out = np.full((num_pixels,) + values.shape[1:], fill, dtype=dtype)
        out[idx] = values
        return out

    info = {
        "model": model,
        "roughness_mode": problem.roughness_mode,
        "roughness_unit": ROUGHNESS_UNITS[model],
        "roughness": scene_rough if problem.roughness_mode != "region"
        else dict(zip(shared.uniq.tolist(), label_rough.tolist())),
        "roughness_converged": bool(np.all(shared.converged)),
        # the fitted parameter (sigma^2 for SQUARED_ROUGHNESS) and its standard error
        # with the normals re-fitted, per label (NaN where the roughness was not fitted)
        "roughness_parameter": "sigma^2" if problem.squared else ROUGHNESS_UNITS[model],
        "roughness_parameter_value": shared.label_param.tolist(),
        "roughness_parameter_std_error": shared.std_error.tolist(),
        "roughness_iterations": int(shared.iterations),
        "sample_pixels": sample_pixels,
        "valid_pixels": int(idx.size),
        "invalid_pixels": int(num_pixels - idx.size),
        "converged_pixels": int(pixels.converged.sum()),
        "iterations_mean": float(pixels.iterations.mean()) if idx.size else 0.0,
        "iterations_max": int(pixels.iterations.max(initial=0)),
        "condition": condition,
        "timings": timings,
    }
    if exposure is not None:
        info["exposure"] = exposure
    valid = np.zeros(num_pixels, dtype=bool)
    valid[idx] = True
    return PixelFit(
        normals=scatter(pixels.normals, np.nan),
        albedo=scatter(pixels.albedo * scale, np.nan),
        valid=valid,
        residual=scatter(rms * scale, np.nan),
        roughness=scatter(rough, np.nan) if problem.has_rough else None,
        iterations=scatter(pixels.iterations, 0, np.int32),
        converged=scatter(pixels.converged, False, bool),
        uncertainty=scatter(uncertainty, np.nan),
        info=info,
    )
