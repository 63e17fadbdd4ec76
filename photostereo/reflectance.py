"""Forward reflectance models and their analytic derivatives.

Five diffuse models, all evaluated for an orthographic camera and distant lights:

============== ============================================ ===================
model          what                                         roughness unit
============== ============================================ ===================
lambertian     ``albedo * max(0, n.l)``                     (none, ignored)
oren-nayar     qualitative Oren-Nayar (QON, 1994, eq. 30)    sigma, radians
oren-nayar-full the full 1994 model (C1, C2, C3 and the      sigma, radians
               interreflection term)
fujii          Fujii's improved Oren-Nayar (FON, Blender     r in [0, 1]
               Cycles 4.2 Diffuse BSDF)
eon            energy-preserving Oren-Nayar (Portsmouth,     r in [0, 1]
               Kutz and Hill, JCGT 2025): FON plus its
               multiple-scattering lobe
============== ============================================ ===================

Normalisation
-------------
Every model is scaled so that roughness 0 gives exactly ``albedo * max(0, n.l)``:
the physical ``1/pi`` of a diffuse BRDF is folded into the albedo, so albedo means
the same in every model and matches what Lambertian least squares returns. In
physical terms, ``radiance(...) / pi`` is the reflected radiance under unit
irradiance (light of unit intensity at normal incidence) of a surface whose
diffuse reflectance is ``albedo``; :func:`directional_albedo` integrates it.
The two models with a multiple-scattering term (``oren-nayar-full``'s
interreflection and ``eon``'s lobe) depend on the albedo non-linearly
(``albedo**2`` and ``rho_ms(albedo)``), so for them the intensity scale matters:
``albedo`` is the physical reflectance only when a white Lambertian surface lit
head-on would read 1.

Geometry
--------
Everything depends on the normal only through ``ci = n.l`` and ``cr = n.v``
(with ``s = l.v - ci*cr``), so each model is written once as a function of
``(ci, cr, l.v)`` and its partial derivatives; :func:`radiance_and_jacobian`
chains them onto the normal's two degrees of freedom. Attached shadows are in
the model: radiance and all derivatives are 0 where ``n.l <= 0``. Normals facing
away from the camera are not seen; ``n.v`` is clamped at a small positive value.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from photostereo.conventions import VIEW, check_array, check_numbers, check_option
from photostereo.errors import PhotostereoError

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "MODELS", "ROUGHNESS_UNITS", "ROUGHNESS_BOUNDS", "LINEAR_IN_ALBEDO", "FON_C1", "FON_C2",
    "check_model", "tangent_basis", "retract", "fon_g", "local_shading", "radiance",
    "radiance_and_jacobian", "directional_albedo", "ggx_distribution", "half_vectors", "ggx_lobe",
    "ggx_lobe_and_jacobian"
]


MODELS = ("lambertian", "oren-nayar", "oren-nayar-full", "fujii", "eon")
"""The reflectance models, by the names the CLI and the solvers use."""

ROUGHNESS_UNITS = {
    "lambertian": None,
    "oren-nayar": "sigma_rad",
    "oren-nayar-full": "sigma_rad",
    "fujii": "r",
    "eon": "r",
}
"""Roughness unit of each model: Oren-Nayar sigma in radians, or r in [0, 1]."""

ROUGHNESS_BOUNDS = {
    "lambertian": (0.0, 0.0),
    "oren-nayar": (0.0, np.pi / 2),
    "oren-nayar-full": (0.0, np.pi / 2),
    "fujii": (0.0, 1.0),
    "eon": (0.0, 1.0),
}
"""The roughness range each model accepts (sigma up to pi/2 rad, r in [0, 1])."""

LINEAR_IN_ALBEDO = {
    "lambertian": True,
    "oren-nayar": True,
    "oren-nayar-full": False,
    "fujii": True,
    "eon": False,
}
"""Whether radiance is ``albedo * g(n, roughness)``: the solvers eliminate such albedo."""

# FON / EON constants (EON paper, section 4): A = 1 / (1 + FON_C1 r), and the
# hemispherical average of the FON directional albedo is A (1 + FON_C2 r).
FON_C1 = 0.5 - 2.0 / (3.0 * np.pi)
FON_C2 = 2.0 / 3.0 - 28.0 / (15.0 * np.pi)

_TINY = 1e-12
_MIN_CR = 1e-6


class Shading(NamedTuple):
    """Radiance and its derivatives over K lights and P pixels.

    Attributes
    ----------
    value : (K, P) float64
        Radiance (see the module's normalisation).
    d_normal : (K, P, 2) float64 or None
        Derivative along the two tangent directions of :func:`tangent_basis`:
        ``d_normal[k, p, j] = d value[k, p] / d delta_j`` for the normal
        ``normalize(n + delta_1 t_1 + delta_2 t_2)`` at ``delta = 0``.
    d_albedo : (K, P) float64
    d_roughness : (K, P) float64
        Per unit of the model's roughness (radians or r); 0 for ``lambertian``.
    """

    value: np.ndarray
    d_normal: np.ndarray | None
    d_albedo: np.ndarray | None
    d_roughness: np.ndarray | None


class LocalShading(NamedTuple):
    """A model's value and partial derivatives in the local variables ``(ci, cr)``.

    All fields are (K, P) float64 (or broadcastable): the value, and its partials
    with respect to ``ci = n.l``, ``cr = n.v``, the albedo and the roughness,
    with ``l.v`` held fixed.
    """

    value: np.ndarray
    d_ci: np.ndarray
    d_cr: np.ndarray
    d_albedo: np.ndarray
    d_roughness: np.ndarray


def check_model(model: str) -> str:
    """Return ``model`` if it is one of :data:`MODELS`, else raise PhotostereoError.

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
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.reflectance import check_model
    >>> check_model("eon")
    'eon'
    >>> try:
    ...     check_model("phong")
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    model: 'phong' is not one of lambertian, oren-nayar, oren-nayar-full, fujii, eon
    """
    return check_option("model", model, MODELS)


def check_roughness(model: str, roughness) -> np.ndarray:
    """Roughness as float64, checked against :data:`ROUGHNESS_BOUNDS` (lambertian: any)."""
    rough = check_numbers("roughness", roughness)
    if model == "lambertian":
        return rough
    if not np.all(np.isfinite(rough)):
        raise PhotostereoError("roughness: contains NaN or infinite values")
    low, high = ROUGHNESS_BOUNDS[model]
    if np.any(rough < low) or np.any(rough > high):
        unit = "sigma in radians" if ROUGHNESS_UNITS[model] == "sigma_rad" else "r"
        raise PhotostereoError(
            f"roughness: {model} needs {unit} in [{low:g}, {high:g}], got "
            f"[{rough.min():g}, {rough.max():g}]"
        )
    return rough


def tangent_basis(normals: np.ndarray) -> np.ndarray:
    """Two orthonormal tangent vectors per normal, smooth over the visible hemisphere.

    The basis is the rotation that takes the camera axis z onto ``n`` applied to
    x and y (Rodrigues), so at ``n = (0, 0, 1)`` it is ``(x, y)``. It is
    singular only at ``n = (0, 0, -1)``, which faces away from the camera.

    Parameters
    ----------
    normals : (P, 3) float
        Unit normals.

    Returns
    -------
    basis : (P, 2, 3) float64
        ``basis[p, 0] = t_1``, ``basis[p, 1] = t_2``, both orthogonal to ``n``.

    References
    ----------
    .. [1] The rotation of the camera axis onto the normal by Rodrigues' rotation
           formula.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.reflectance import tangent_basis
    >>> (tangent_basis(np.array([[0.0, 0.0, 1.0]])) + 0.0).tolist()
    [[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]]
    >>> basis = tangent_basis(np.array([[0.6, 0.0, 0.8]]))
    >>> (np.round(basis[0] @ np.array([0.6, 0.0, 0.8]), 12) + 0.0).tolist()  # both tangent to the normal
    [0.0, 0.0]
    """
    n = np.asarray(normals, dtype=np.float64)
    nx, ny, nz = n[:, 0], n[:, 1], n[:, 2]
    k = 1.0 / np.maximum(1.0 + nz, _TINY)
    t1 = np.stack([1.0 - nx * nx * k, -nx * ny * k, -nx], axis=-1)
    t2 = np.stack([-nx * ny * k, 1.0 - ny * ny * k, -ny], axis=-1)
    return np.stack([t1, t2], axis=1)


def retract(normals: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Move normals along their tangent basis: ``normalize(n + delta_1 t_1 + delta_2 t_2)``.

    Parameters
    ----------
    normals : (P, 3) float
    delta : (P, 2) float

    Returns
    -------
    moved : (P, 3) float64 unit normals

    References
    ----------
    .. [1] The rotation of the camera axis onto the normal by Rodrigues' rotation
           formula.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.reflectance import retract
    >>> moved = retract(np.array([[0.0, 0.0, 1.0]]), np.array([[0.1, 0.0]]))
    >>> np.round(moved, 4).tolist(), round(float(np.degrees(np.arccos(moved[0, 2]))), 2)
    ([[0.0995, 0.0, 0.995]], 5.71)
    """
    basis = tangent_basis(normals)
    moved = normals + np.einsum("pj,pjc->pc", delta, basis)
    return moved / np.linalg.norm(moved, axis=1, keepdims=True)


# --------------------------------------------------------------------------------
# The models in local variables. Each takes broadcastable arrays ci, cr (cr > 0),
# lv, albedo, roughness, and returns a LocalShading that is 0 where ci <= 0.
# --------------------------------------------------------------------------------


def _lambertian(ci, cr, lv, albedo, rough):
    lit = ci > 0.0
    zero = np.zeros(np.broadcast_shapes(np.shape(ci), np.shape(albedo)))
    value = np.where(lit, albedo * ci, 0.0)
    return LocalShading(value, np.where(lit, albedo, 0.0) + zero, zero,
                        np.where(lit, ci, 0.0) + zero, zero)


def _max_and_grad(ci, cr):
    """t = max(ci, cr) and its partials (dt/dci, dt/dcr)."""
    i_larger = ci >= cr
    return np.where(i_larger, ci, cr), i_larger * 1.0, (~i_larger) * 1.0


def _qon_coefficients(sigma):
    """QON A, B and their derivatives with respect to sigma."""
    s2 = sigma * sigma
    a = 1.0 - 0.5 * s2 / (s2 + 0.33)
    b = 0.45 * s2 / (s2 + 0.09)
    da = -0.5 * 2.0 * sigma * 0.33 / (s2 + 0.33) ** 2
    db = 0.45 * 2.0 * sigma * 0.09 / (s2 + 0.09) ** 2
    return a, b, da, db


def _oren_nayar(ci, cr, lv, albedo, sigma):
    """QON: albedo ci (A + B max(0, s) / max(ci, cr)), the vector form of eq. 30."""
    lit = ci > 0.0
    a, b, da, db = _qon_coefficients(sigma)
    s = lv - ci * cr
    t, dt_ci, dt_cr = _max_and_grad(ci, cr)
    pos = s > 0.0
    q = np.where(pos, s / t, 0.0)
    dq_ci = np.where(pos, -cr / t - s / (t * t) * dt_ci, 0.0)
    dq_cr = np.where(pos, -ci / t - s / (t * t) * dt_cr, 0.0)
    g = ci * (a + b * q)
    value = np.where(lit, albedo * g, 0.0)
    d_ci = np.where(lit, albedo * (a + b * q + ci * b * dq_ci), 0.0)
    d_cr = np.where(lit, albedo * ci * b * dq_cr, 0.0)
    d_albedo = np.where(lit, g, 0.0)
    d_sigma = np.where(lit, albedo * ci * (da + db * q), 0.0)
    return LocalShading(value, d_ci, d_cr, d_albedo, d_sigma)


def _fon_single(ci, cr, lv, albedo, r):
    """FON: albedo ci A (1 + r s/t), t = max(ci, cr) where s > 0 and 1 elsewhere."""
    lit = ci > 0.0
    af = 1.0 / (1.0 + FON_C1 * r)
    daf = -FON_C1 * af * af
    s = lv - ci * cr
    t, dt_ci, dt_cr = _max_and_grad(ci, cr)
    pos = s > 0.0
    q = np.where(pos, s / t, s)
    dq_ci = np.where(pos, -cr / t - s / (t * t) * dt_ci, -cr)
    dq_cr = np.where(pos, -ci / t - s / (t * t) * dt_cr, -ci)
    g = ci * af * (1.0 + r * q)
    value = np.where(lit, albedo * g, 0.0)
    d_ci = np.where(lit, albedo * af * (1.0 + r * q + ci * r * dq_ci), 0.0)
    d_cr = np.where(lit, albedo * ci * af * r * dq_cr, 0.0)
    d_albedo = np.where(lit, g, 0.0)
    d_r = np.where(lit, albedo * ci * (daf * (1.0 + r * q) + af * q), 0.0)
    return LocalShading(value, d_ci, d_cr, d_albedo, d_r)


def fon_g(mu):
    """The G function of the FON directional albedo and its derivative dG/dmu.

    The FON directional albedo is ``E(mu, r) = A (1 + r G(mu) / pi)`` (EON paper,
    eq. 16), with ``G = S acos(mu) - S^2 mu + (2/3)((S/mu)(1 - S^3) - S)`` and
    ``S = sqrt(1 - mu^2)``. Written here without the cancellations at mu -> 0
    and mu -> 1: ``(S/mu)(1 - S^3) = S mu (S + 1/(1 + S))``, and near mu = 1,
    ``G ~ theta^3 / 3`` so ``dG/dmu ~ -theta``.

    Parameters
    ----------
    mu : ndarray float
        Cosines in (0, 1].

    Returns
    -------
    g, dg : ndarray float64, shaped like mu

    References
    ----------
    .. [1] Portsmouth, J., Kutz, P., & Hill, S. (2025). EON: A practical energy-
           preserving rough diffuse BRDF. Journal of Computer Graphics Techniques (JCGT),
           14(1).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.reflectance import fon_g
    >>> g, dg = fon_g(np.array([0.5, 1.0]))
    >>> (np.round(g, 4) + 0.0).tolist(), (np.round(dg, 4) + 0.0).tolist()
    ([0.3592, 0.0], [-1.0489, 0.0])
    """
    mu = np.clip(np.asarray(mu, dtype=np.float64), 1e-4, 1.0)
    sin = np.sqrt((1.0 - mu) * (1.0 + mu))
    theta = np.arccos(mu)
    g = sin * (theta - sin * mu) + (2.0 / 3.0) * (sin * mu * (sin + 1.0 / (1.0 + sin)) - sin)
    safe_sin = np.maximum(sin, 1e-4)
    dg_formula = (
        -(mu / safe_sin) * theta
        + 3.0 * mu * mu
        - 2.0
        + (2.0 / 3.0) * (safe_sin**3 * (1.0 + 3.0 * mu * mu) + mu**3 - 1.0) / (safe_sin * mu * mu)
    )
    dg = np.where(sin > 1e-4, dg_formula, -theta)
    return g, dg


def _eon(ci, cr, lv, albedo, r):
    """EON: the FON lobe plus the multiple-scattering lobe, cancellation-free.

    With ``m(mu) = FON_C1 - G(mu)/pi`` (so ``1 - E(mu) = r m / (1 + C1 r)``),
    the lobe ``rho_ms (1 - E_o)(1 - E_i) / (1 - E_avg)`` times pi ci is
    ``ci F m(ci) m(cr) / (C1 - C2)`` with
    ``F = albedo^2 r (1 + C2 r) / ((1 + C1 r)(1 + (C1 - albedo (C1 - C2)) r))``.
    """
    single = _fon_single(ci, cr, lv, albedo, r)
    lit = ci > 0.0
    c1, c2 = FON_C1, FON_C2
    gi, dgi = fon_g(np.where(lit, ci, 1.0))
    go, dgo = fon_g(cr)
    mi, dmi = c1 - gi / np.pi, -dgi / np.pi
    mo, dmo = c1 - go / np.pi, -dgo / np.pi
    denom = 1.0 + (c1 - albedo * (c1 - c2)) * r
    u = r * (1.0 + c2 * r) / (1.0 + c1 * r)
    du = (1.0 + 2.0 * c2 * r + c1 * c2 * r * r) / (1.0 + c1 * r) ** 2
    f = albedo * albedo * u / denom
    f_albedo = u * (2.0 * albedo / denom + albedo * albedo * (c1 - c2) * r / denom**2)
    f_r = albedo * albedo * (du / denom - u * (c1 - albedo * (c1 - c2)) / denom**2)
    k = 1.0 / (c1 - c2)
    value = single.value + np.where(lit, k * ci * f * mi * mo, 0.0)
    d_ci = single.d_ci + np.where(lit, k * f * mo * (mi + ci * dmi), 0.0)
    d_cr = single.d_cr + np.where(lit, k * ci * f * mi * dmo, 0.0)
    d_albedo = single.d_albedo + np.where(lit, k * ci * f_albedo * mi * mo, 0.0)
    d_r = single.d_roughness + np.where(lit, k * ci * f_r * mi * mo, 0.0)
    return LocalShading(value, d_ci, d_cr, d_albedo, d_r)


def _angle_and_grad(c):
    """theta = acos(c) and d theta / dc = -1 / sin(theta) (guarded), for c in (0, 1]."""
    c = np.minimum(c, 1.0)
    sin = np.sqrt(np.maximum((1.0 - c) * (1.0 + c), 0.0))
    return np.arccos(c), sin, -1.0 / np.maximum(sin, _TINY)


def _oren_nayar_full(ci, cr, lv, albedo, sigma):
    """The full 1994 model (Oren and Nayar, eqs. 27-29 and 32), in (ci, cr) form.

    With ``theta_i = acos ci``, ``theta_r = acos cr``, ``alpha = max``, ``beta = min``,
    ``cos(dphi) = s / (sin theta_i sin theta_r)``:

    * ``cos(dphi) C2 tan(beta) = B s / t - [s < 0] B (2 beta/pi)^3 s / (sin(alpha) t)``
      with ``t = cos(beta) = max(ci, cr)``, ``B = 0.45 sigma^2/(sigma^2 + 0.09)``;
    * ``C3 = 0.125 sigma^2/(sigma^2 + 0.09) (4 alpha beta / pi^2)^2`` times
      ``(1 - |cos dphi|) tan((alpha + beta)/2)``, where ``alpha beta = theta_i theta_r``
      and ``alpha + beta = theta_i + theta_r``;
    * the interreflection ``0.17 albedo^2 ci sigma^2/(sigma^2 + 0.13) (1 - cos(dphi) (2 beta/pi)^2)``.
    """
    lit = ci > 0.0
    ci_safe = np.where(lit, ci, 1.0)
    s2 = sigma * sigma
    c1, _, dc1, _ = _qon_coefficients(sigma)
    kb = 0.45 * s2 / (s2 + 0.09)
    dkb = 0.45 * 2.0 * sigma * 0.09 / (s2 + 0.09) ** 2
    k3 = 0.125 * s2 / (s2 + 0.09)
    dk3 = 0.125 * 2.0 * sigma * 0.09 / (s2 + 0.09) ** 2
    k4 = 0.17 * s2 / (s2 + 0.13)
    dk4 = 0.17 * 2.0 * sigma * 0.13 / (s2 + 0.13) ** 2

    th_i, sin_i, dth_i = _angle_and_grad(ci_safe)
    th_r, sin_r, dth_r = _angle_and_grad(cr)
    s = lv - ci_safe * cr
    i_larger = th_i >= th_r  # alpha = theta_i, beta = theta_r
    beta = np.where(i_larger, th_r, th_i)
    t = np.where(i_larger, cr, ci_safe)  # cos(beta)
    sin_a = np.where(i_larger, sin_i, sin_r)
    cos_a = np.where(i_larger, ci_safe, cr)
    # partials of beta, t, sin(alpha) with respect to (ci, cr)
    dbeta_ci = np.where(i_larger, 0.0, dth_i)
    dbeta_cr = np.where(i_larger, dth_r, 0.0)
    dt_ci, dt_cr = (~i_larger) * 1.0, i_larger * 1.0
    # sin(alpha) = sqrt(1 - cos(alpha)^2): d/dc = -cos(alpha)/sin(alpha) for alpha's own cosine
    dsa = -cos_a / np.maximum(sin_a, _TINY)
    dsa_ci = np.where(i_larger, dsa, 0.0)
    dsa_cr = np.where(i_larger, 0.0, dsa)
    ds_ci, ds_cr = -cr, -ci_safe

    # C2 term: w = s/t, z = (2 beta/pi)^3 w / sin(alpha)
    w = s / t
    dw_ci = ds_ci / t - s / (t * t) * dt_ci
    dw_cr = ds_cr / t - s / (t * t) * dt_cr
    b3 = (2.0 * beta / np.pi) ** 3
    db3 = 3.0 * (2.0 / np.pi) ** 3 * beta * beta
    inv_sa = 1.0 / np.maximum(sin_a, _TINY)
    z = b3 * w * inv_sa
    dz_ci = db3 * dbeta_ci * w * inv_sa + b3 * dw_ci * inv_sa - b3 * w * dsa_ci * inv_sa**2
    dz_cr = db3 * dbeta_cr * w * inv_sa + b3 * dw_cr * inv_sa - b3 * w * dsa_cr * inv_sa**2
    neg = s < 0.0
    term2 = w - np.where(neg, z, 0.0)
    dterm2_ci = dw_ci - np.where(neg, dz_ci, 0.0)
    dterm2_cr = dw_cr - np.where(neg, dz_cr, 0.0)

    # cos(dphi) and its partials; 0 where an angle vanishes (every use is then 0)
    sisr = sin_i * sin_r
    defined = sisr > 1e-9
    inv_sisr = 1.0 / np.where(defined, sisr, 1.0)
    raw_cphi = s * inv_sisr
    inside = np.abs(raw_cphi) < 1.0
    cphi = np.where(defined, np.clip(raw_cphi, -1.0, 1.0), 0.0)
    grad_ok = defined & inside
    dcphi_ci = np.where(
        grad_ok, ds_ci * inv_sisr + cphi * ci_safe / np.where(defined, sin_i * sin_i, 1.0), 0.0
    )
    dcphi_cr = np.where(grad_ok, ds_cr * inv_sisr + cphi * cr / np.where(defined, sin_r * sin_r, 1.0), 0.0)

    # C3 term: k3 (4 th_i th_r / pi^2)^2 (1 - |cphi|) tan((th_i + th_r)/2)
    prod = 4.0 * th_i * th_r / np.pi**2
    p2 = prod * prod
    dp2_ci = 2.0 * prod * 4.0 * th_r / np.pi**2 * dth_i
    dp2_cr = 2.0 * prod * 4.0 * th_i / np.pi**2 * dth_r
    tan_h = np.tan(0.5 * (th_i + th_r))
    dtan = 0.5 * (1.0 + tan_h * tan_h)
    one_minus = 1.0 - np.abs(cphi)
    sign = np.sign(cphi)
    term3 = p2 * one_minus * tan_h
    dterm3_ci = dp2_ci * one_minus * tan_h - p2 * sign * dcphi_ci * tan_h + p2 * one_minus * dtan * dth_i
    dterm3_cr = dp2_cr * one_minus * tan_h - p2 * sign * dcphi_cr * tan_h + p2 * one_minus * dtan * dth_r

    # interreflection bracket: 1 - cphi (2 beta / pi)^2
    b2 = (2.0 * beta / np.pi) ** 2
    db2 = 2.0 * (2.0 / np.pi) ** 2 * beta
    term4 = 1.0 - cphi * b2
    dterm4_ci = -dcphi_ci * b2 - cphi * db2 * dbeta_ci
    dterm4_cr = -dcphi_cr * b2 - cphi * db2 * dbeta_cr

    single = c1 + kb * term2 + k3 * term3
    value = albedo * ci_safe * single + albedo * albedo * ci_safe * k4 * term4
    d_ci = (
        albedo * (single + ci_safe * (kb * dterm2_ci + k3 * dterm3_ci))
        + albedo * albedo * k4 * (term4 + ci_safe * dterm4_ci)
    )
    d_cr = albedo * ci_safe * (kb * dterm2_cr + k3 * dterm3_cr) + albedo * albedo * ci_safe * k4 * dterm4_cr
    d_albedo = ci_safe * single + 2.0 * albedo * ci_safe * k4 * term4
    d_sigma = albedo * ci_safe * (dc1 + dkb * term2 + dk3 * term3) + albedo * albedo * ci_safe * dk4 * term4
    return LocalShading(*(np.where(lit, x, 0.0) for x in (value, d_ci, d_cr, d_albedo, d_sigma)))


_LOCAL = {
    "lambertian": _lambertian,
    "oren-nayar": _oren_nayar,
    "oren-nayar-full": _oren_nayar_full,
    "fujii": _fon_single,
    "eon": _eon,
}


def local_shading(model: str, ci, cr, lv, albedo, roughness) -> LocalShading:
    """A model's value and partials in the local variables (no shape checks).

    Parameters
    ----------
    model : str
        One of :data:`MODELS`.
    ci : (K, P) float
        ``n . l``.
    cr : (P,) or (1, P) float
        ``n . v``; clamped below at 1e-6 (the derivative is 0 there).
    lv : (K,) or (K, 1) float
        ``l . v``.
    albedo, roughness : (P,) float or scalar
        Broadcast against (K, P).

    Returns
    -------
    LocalShading
        Fields broadcast to (K, P) float64.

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
    >>> import numpy as np
    >>> from photostereo.reflectance import local_shading
    >>> shading = local_shading("lambertian", np.array([[0.5]]), np.array([1.0]), np.array([0.5]), 0.8, 0.0)
    >>> float(shading.value[0, 0])
    0.4
    """
    seen = cr > _MIN_CR
    local = _LOCAL[model](ci, np.where(seen, cr, _MIN_CR), lv, albedo, roughness)
    return local._replace(d_cr=np.where(seen, local.d_cr, 0.0))


def _prepare(model, normals, lights, albedo, roughness, view):
    check_model(model)
    dims: dict = {}
    n = check_array("normals", normals, ("P", 3), dtype_kind="fiu", finite=True, dims=dims)
    l = check_array("lights", lights, ("K", 3), dtype_kind="fiu", finite=True, dims=dims)
    v = check_array("view", view, (3,), dtype_kind="fiu", finite=True)
    n = np.asarray(n, dtype=np.float64)
    l = np.asarray(l, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    num_pixels = dims["P"]
    alb = check_numbers("albedo", albedo)
    rough = check_roughness(model, roughness)
    for name, arr in (("albedo", alb), ("roughness", rough)):
        if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != num_pixels):
            raise PhotostereoError(f"{name}: expected a scalar or shape ({num_pixels},), got {arr.shape}")
    ci = l @ n.T
    cr = (n @ v)[None, :]
    lv = (l @ v)[:, None]
    return n, l, v, ci, cr, lv, alb, rough


def radiance(model: str, normals, lights, albedo, roughness, view=VIEW) -> np.ndarray:
    """Radiance of P surface points under K distant lights, attached shadows included.

    Parameters
    ----------
    model : str
        One of :data:`MODELS`.
    normals : (P, 3) float
        Unit normals in the camera frame.
    lights : (K, 3) float
        Unit directions toward the lights (scale them for light intensity).
    albedo : (P,) float or scalar
        In the units where roughness 0 reads ``albedo * max(0, n.l)``.
    roughness : (P,) float or scalar
        Oren-Nayar sigma in radians, or Fujii / EON r in [0, 1]; ignored by
        ``lambertian``.
    view : (3,) float
        Unit vector toward the camera.

    Returns
    -------
    radiance : (K, P) float64
        0 where ``n.l <= 0``. See the module docstring for the normalisation.

    Raises
    ------
    PhotostereoError
        Unknown model, bad shapes, non-finite input or roughness out of range.

    References
    ----------
    .. [1] Lambert, J. H. (1760). Photometria, sive de mensura et gradibus luminis,
           colorum et umbrae.
    .. [2] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.
    .. [3] Fujii, Y. (2012). A tiny improvement of Oren-Nayar reflectance model
           (technical note, web).
    .. [4] Portsmouth, J., Kutz, P., & Hill, S. (2025). EON: A practical energy-
           preserving rough diffuse BRDF. Journal of Computer Graphics Techniques (JCGT),
           14(1).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.reflectance import radiance
    >>> normal, light = np.array([[0.0, 0.0, 1.0]]), np.array([[np.sin(1.0), 0.0, np.cos(1.0)]])
    >>> for model, roughness in [("lambertian", 0.0), ("oren-nayar", 0.5), ("fujii", 0.5), ("eon", 0.5)]:
    ...     print(model, round(float(radiance(model, normal, light, 0.8, roughness)[0, 0]), 4))
    lambertian 0.4322
    oren-nayar 0.3391
    fujii 0.3779
    eon 0.4148
    """
    _, _, _, ci, cr, lv, alb, rough = _prepare(model, normals, lights, albedo, roughness, view)
    return np.broadcast_to(local_shading(model, ci, cr, lv, alb, rough).value, ci.shape).copy()


def radiance_and_jacobian(model: str, normals, lights, albedo, roughness, view=VIEW) -> Shading:
    """Radiance and its derivatives with respect to the normal, albedo and roughness.

    The normal has two degrees of freedom: ``n(delta) = normalize(n + delta_1 t_1
    + delta_2 t_2)`` with ``(t_1, t_2) = tangent_basis(n)``; ``d_normal`` is the
    derivative at ``delta = 0`` (a small ``delta`` turns the normal by
    ``|delta|`` radians).

    Parameters
    ----------
    Same as :func:`radiance`.

    Returns
    -------
    Shading
        ``value`` (K, P), ``d_normal`` (K, P, 2), ``d_albedo`` (K, P),
        ``d_roughness`` (K, P), all float64. Derivatives are one-sided at the
        models' kinks (``s = 0``, ``n.l = n.v``).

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
    >>> import numpy as np
    >>> from photostereo.reflectance import radiance, radiance_and_jacobian, retract
    >>> normals, lights = np.array([[0.3, 0.1, np.sqrt(0.9)]]), np.array([[0.6, 0.0, 0.8], [0.0, 0.6, 0.8]])
    >>> shading = radiance_and_jacobian("oren-nayar", normals, lights, 0.7, 0.4)
    >>> step = 1e-6  # a finite difference along the first tangent direction agrees
    >>> moved = radiance("oren-nayar", retract(normals, np.array([[step, 0.0]])), lights, 0.7, 0.4)
    >>> bool(np.allclose((moved - shading.value) / step, shading.d_normal[..., 0], atol=1e-4))
    True
    """
    n, l, v, ci, cr, lv, alb, rough = _prepare(model, normals, lights, albedo, roughness, view)
    loc = local_shading(model, ci, cr, lv, alb, rough)
    basis = tangent_basis(n)  # (P, 2, 3)
    l_t = np.einsum("kc,pjc->kpj", l, basis)
    v_t = np.einsum("c,pjc->pj", v, basis)
    d_ci = np.broadcast_to(loc.d_ci, ci.shape)[..., None]
    d_cr = np.broadcast_to(loc.d_cr, ci.shape)[..., None]
    d_normal = d_ci * l_t + d_cr * v_t[None]
    shape = ci.shape
    return Shading(
        np.broadcast_to(loc.value, shape).copy(),
        d_normal,
        np.broadcast_to(loc.d_albedo, shape).copy(),
        np.broadcast_to(loc.d_roughness, shape).copy(),
    )


def directional_albedo(
    model: str,
    albedo: float,
    roughness: float,
    view_angle: float = 0.0,
    num_polar: int = 192,
    num_azimuth: int = 384,
) -> float:
    """Directional albedo in the physical normalisation: the fraction of light reflected.

    ``integral over the hemisphere of radiance(l) / pi dl`` for ``n = (0, 0, 1)``
    and a view at ``view_angle`` from the normal, i.e. the integral of
    ``BRDF * cos(theta_i)`` with the model's physical BRDF ``radiance / (pi n.l)``.
    For a white furnace (``albedo = 1``) an energy-preserving model gives 1.

    Parameters
    ----------
    model : str
    albedo, roughness : float
    view_angle : float
        Radians, in [0, pi/2).
    num_polar, num_azimuth : int
        Quadrature size: Gauss-Legendre in ``cos(theta_i)``, split at the view's
        cosine where the models have a kink; the midpoint rule in azimuth, with
        the kink ``s = 0`` at panel edges.

    Returns
    -------
    albedo : float

    References
    ----------
    .. [1] Portsmouth, J., Kutz, P., & Hill, S. (2025). EON: A practical energy-
           preserving rough diffuse BRDF. Journal of Computer Graphics Techniques (JCGT),
           14(1).

    Examples
    --------
    >>> from photostereo.reflectance import directional_albedo
    >>> round(directional_albedo("lambertian", 1.0, 0.0, num_polar=48, num_azimuth=96), 3)
    1.0
    >>> round(directional_albedo("eon", 1.0, 1.0, num_polar=48, num_azimuth=96), 3)
    1.0
    """
    check_model(model)
    if not 0.0 <= view_angle < np.pi / 2:
        raise PhotostereoError(f"view_angle: {view_angle} is not in [0, pi/2)")
    nodes, weights = np.polynomial.legendre.leggauss(num_polar)
    cos_v = np.cos(view_angle)
    mus, mu_weights = [], []
    for lo, hi in ((0.0, cos_v), (cos_v, 1.0)):
        if hi > lo:
            mus.append(0.5 * (hi - lo) * nodes + 0.5 * (hi + lo))
            mu_weights.append(0.5 * (hi - lo) * weights)
    mu = np.concatenate(mus)
    mu_w = np.concatenate(mu_weights)
    # azimuth measured from the view's azimuth plane; s = 0 at +-pi/2 falls on panel edges
    phi = (np.arange(num_azimuth) + 0.5) * (2.0 * np.pi / num_azimuth)
    sin_t = np.sqrt(1.0 - mu * mu)
    lights = np.stack(
        [
            (sin_t[:, None] * np.cos(phi)[None, :]).ravel(),
            (sin_t[:, None] * np.sin(phi)[None, :]).ravel(),
            np.repeat(mu, num_azimuth),
        ],
        axis=1,
    )
    view = np.array([np.sin(view_angle), 0.0, cos_v])
    values = radiance(model, np.array([[0.0, 0.0, 1.0]]), lights, albedo, roughness, view=view)[:, 0]
    d_omega = np.repeat(mu_w, num_azimuth) * (2.0 * np.pi / num_azimuth)
    return float(np.sum(values * d_omega) / np.pi)


# --------------------------------------------------------------------------------
# Specular lobes: the microfacet (GGX) lobes that the diffuse + specular models add,
# each with unit weight; their weights are fitted, so no Fresnel or shadowing term.
# --------------------------------------------------------------------------------


def ggx_distribution(cos_h, alpha):
    """The GGX (Trowbridge-Reitz) microfacet distribution and its derivative.

    ``D(c) = alpha^2 / (pi (c^2 (alpha^2 - 1) + 1)^2)`` with ``c = n.h``.

    Parameters
    ----------
    cos_h : ndarray float
        ``n.h``, the cosine between the normal and the half vector.
    alpha : float
        GGX width (roughness squared in the usual parametrisation), > 0.

    Returns
    -------
    d, dd_dcos : ndarray float64, shaped like ``cos_h``

    References
    ----------
    .. [1] Walter, B., Marschner, S. R., Li, H., & Torrance, K. E. (2007). Microfacet
           models for refraction through rough surfaces. Eurographics Symposium on
           Rendering (EGSR 2007), 195-206.

    Examples
    --------
    The peak ``1 / (pi alpha^2)`` at ``n.h = 1``, and how fast a narrow lobe falls off:

    >>> import numpy as np
    >>> from photostereo.reflectance import ggx_distribution
    >>> d, dd_dcos = ggx_distribution(np.array([1.0, 0.9]), 0.2)
    >>> np.round(d, 3).tolist(), np.round(dd_dcos, 3).tolist()
    ([7.958, 0.257], [763.944, 4.0])
    """
    c = np.asarray(cos_h, dtype=np.float64)
    a2 = alpha * alpha
    denom = c * c * (a2 - 1.0) + 1.0
    d = a2 / (np.pi * denom * denom)
    return d, -4.0 * a2 * (a2 - 1.0) * c / (np.pi * denom ** 3)


def half_vectors(lights, view=VIEW) -> np.ndarray:
    """(K, 3) float64 unit half vectors ``normalize(l + v)`` of unit lights and view.

    Parameters
    ----------
    lights : (K, 3) float
        Unit directions toward the lights.
    view : (3,) float
        Unit vector toward the camera (:data:`VIEW` by default).

    Returns
    -------
    halves : (K, 3) float64

    References
    ----------
    .. [1] Blinn, J. F. (1977). Models of light reflection for computer synthesized
           pictures. Proceedings of SIGGRAPH '77, 192-198.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.reflectance import half_vectors
    >>> np.round(half_vectors(np.array([[0.6, 0.0, 0.8], [0.0, 0.0, 1.0]])), 3).tolist()
    [[0.316, 0.0, 0.949], [0.0, 0.0, 1.0]]
    """
    h = np.asarray(lights, dtype=np.float64) + np.asarray(view, dtype=np.float64)
    return h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), _TINY)


def _ggx_inputs(normals, lights, alpha, view):
    """Checked float64 normals, lights, view and ``n.l``, ``n.h``, clamped ``n.v`` and its seen mask."""
    dims: dict = {}
    n = np.asarray(check_array("normals", normals, ("P", 3), dtype_kind="fiu", finite=True, dims=dims), np.float64)
    l = np.asarray(check_array("lights", lights, ("K", 3), dtype_kind="fiu", finite=True, dims=dims), np.float64)
    v = np.asarray(check_array("view", view, (3,), dtype_kind="fiu", finite=True), np.float64)
    if not (np.isfinite(alpha) and alpha > 0):
        raise PhotostereoError(f"alpha: the GGX width must be a positive number, got {alpha!r}")
    h = half_vectors(l, v)
    cr_raw = n @ v
    seen = cr_raw > _MIN_CR
    return n, v, h, l @ n.T, h @ n.T, np.where(seen, cr_raw, _MIN_CR)[None, :], seen


def ggx_lobe(normals, lights, alpha, view=VIEW) -> np.ndarray:
    """A unit-weight GGX lobe ``S = D_GGX(n.h; alpha) / (4 n.v)``, ``h = normalize(l + v)``.

    Parameters
    ----------
    normals : (P, 3) float
        Unit normals in the camera frame.
    lights : (K, 3) float
        Unit directions toward the lights.
    alpha : float
        GGX width, > 0.
    view : (3,) float
        Unit vector toward the camera.

    Returns
    -------
    value : (K, P) float64
        0 where ``n.l <= 0`` (attached shadow) or ``n.h <= 0``; ``n.v`` is
        clamped below at 1e-6 as in the diffuse models.

    Raises
    ------
    PhotostereoError
        Bad shapes, non-finite input or ``alpha <= 0``.

    References
    ----------
    .. [1] Walter, B., Marschner, S. R., Li, H., & Torrance, K. E. (2007). Microfacet
           models for refraction through rough surfaces. Eurographics Symposium on
           Rendering (EGSR 2007), 195-206.

    Examples
    --------
    A normal facing the camera and one tilted 37 degrees, under an overhead light and
    one 37 degrees off: bright where the half vector meets the normal.

    >>> import numpy as np
    >>> from photostereo.reflectance import ggx_lobe
    >>> normals = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> lights = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> np.round(ggx_lobe(normals, lights, 0.2), 3).tolist()
    [[1.989, 0.027], [0.172, 0.215]]
    """
    _, _, _, ci, ch, cr, _ = _ggx_inputs(normals, lights, alpha, view)
    return np.where((ci > 0.0) & (ch > 0.0), ggx_distribution(ch, alpha)[0] / (4.0 * cr), 0.0)


def ggx_lobe_and_jacobian(normals, lights, alpha, view=VIEW) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ggx_lobe` and its derivative with respect to the normal.

    Parameters
    ----------
    Same as :func:`ggx_lobe`.

    Returns
    -------
    value : (K, P) float64
        As :func:`ggx_lobe`.
    d_normal : (K, P, 2) float64
        Derivative along the two tangent directions of :func:`tangent_basis`
        (as :attr:`Shading.d_normal`).

    References
    ----------
    .. [1] Walter, B., Marschner, S. R., Li, H., & Torrance, K. E. (2007). Microfacet
           models for refraction through rough surfaces. Eurographics Symposium on
           Rendering (EGSR 2007), 195-206.

    Examples
    --------
    The derivative against a finite difference along the first tangent direction:

    >>> import numpy as np
    >>> from photostereo.reflectance import ggx_lobe, ggx_lobe_and_jacobian, retract
    >>> normals = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> lights = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    >>> value, d_normal = ggx_lobe_and_jacobian(normals, lights, 0.2)
    >>> moved = retract(normals, np.array([[1e-6, 0.0], [1e-6, 0.0]]))
    >>> difference = (ggx_lobe(moved, lights, 0.2) - value) / 1e-6
    >>> d_normal.shape, np.round(d_normal[..., 0], 3).tolist(), bool(np.allclose(difference, d_normal[..., 0], atol=1e-4))
    ((2, 2, 2), [[0.0, -0.108], [1.458, -1.661]], True)
    """
    n, v, h, ci, ch, cr, seen = _ggx_inputs(normals, lights, alpha, view)
    on = (ci > 0.0) & (ch > 0.0)
    d, dd = ggx_distribution(ch, alpha)
    value = np.where(on, d / (4.0 * cr), 0.0)
    d_ch = np.where(on, dd / (4.0 * cr), 0.0)
    d_cr = np.where(on & seen[None, :], -value / cr, 0.0)
    basis = tangent_basis(n)
    h_t = np.einsum("kc,pjc->kpj", h, basis)
    v_t = np.einsum("c,pjc->pj", v, basis)
    return value, d_ch[..., None] * h_t + d_cr[..., None] * v_t[None]
