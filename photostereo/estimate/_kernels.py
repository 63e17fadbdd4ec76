"""Compiled (numba) normal equations of the rough-diffuse solver.

The per-observation formulas are the scalar twins of the local models in
:mod:`photostereo.reflectance` (tests check that they agree to rounding); the
kernel evaluates them and accumulates each pixel's Gauss-Newton system in one
pass over the observations, in parallel over pixels, without (K, P) temporaries.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from photostereo.reflectance import FON_C1, FON_C2, MODELS

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["MODEL_CODES", "normal_equations", "tangent_equations", "unit_shading"]


MODEL_CODES = {name: code for code, name in enumerate(MODELS)}
_LAMBERTIAN, _QON, _FULL, _FUJII, _EON = (MODEL_CODES[m] for m in MODELS)
_TINY = 1e-12
_PI = math.pi


@njit(cache=True, inline="always")
def _fon_g(mu):
    """G(mu) of the FON directional albedo and dG/dmu (see reflectance.fon_g)."""
    mu = min(max(mu, 1e-4), 1.0)
    sin = math.sqrt((1.0 - mu) * (1.0 + mu))
    theta = math.acos(mu)
    g = sin * (theta - sin * mu) + (2.0 / 3.0) * (sin * mu * (sin + 1.0 / (1.0 + sin)) - sin)
    if sin > 1e-4:
        dg = (-(mu / sin) * theta + 3.0 * mu * mu - 2.0
              + (2.0 / 3.0) * (sin ** 3 * (1.0 + 3.0 * mu * mu) + mu ** 3 - 1.0) / (sin * mu * mu))
    else:
        dg = -theta
    return g, dg


@njit(cache=True, inline="always")
def _pixel_constants(code, cr, albedo, rough, squared):
    """Per-pixel constants of a model (they depend on n.v, albedo and roughness only).

    With ``squared`` the Oren-Nayar models' ``rough`` is sigma^2 and the derivatives
    are taken with respect to it (they do not vanish at 0, as those in sigma do).
    """
    z = 0.0
    if code == _QON or code == _FULL:
        s2 = rough if squared else rough * rough
        chain = 1.0 if squared else 2.0 * rough  # d(sigma^2) / d(parameter)
        qa = 1.0 - 0.5 * s2 / (s2 + 0.33)
        dqa = -0.5 * chain * 0.33 / (s2 + 0.33) ** 2
        qb = 0.45 * s2 / (s2 + 0.09)
        dqb = 0.45 * chain * 0.09 / (s2 + 0.09) ** 2
        if code == _QON:
            return (qa, dqa, qb, dqb, z, z, z, z, z, z)
        cr1 = min(cr, 1.0)
        return (qa, dqa, qb, dqb,
                0.125 * s2 / (s2 + 0.09), 0.125 * chain * 0.09 / (s2 + 0.09) ** 2,
                0.17 * s2 / (s2 + 0.13), 0.17 * chain * 0.13 / (s2 + 0.13) ** 2,
                math.acos(cr1), math.sqrt(max((1.0 - cr1) * (1.0 + cr1), 0.0)))
    if code == _FUJII or code == _EON:
        r = rough
        af = 1.0 / (1.0 + FON_C1 * r)
        if code == _FUJII:
            return (af, -FON_C1 * af * af, r, z, z, z, z, z, z, z)
        c1, c2, a = FON_C1, FON_C2, albedo
        denom = 1.0 + (c1 - a * (c1 - c2)) * r
        u = r * (1.0 + c2 * r) / (1.0 + c1 * r)
        du = (1.0 + 2.0 * c2 * r + c1 * c2 * r * r) / (1.0 + c1 * r) ** 2
        go, dgo = _fon_g(cr)
        return (af, -FON_C1 * af * af, r, a * a * u / denom,
                u * (2.0 * a / denom + a * a * (c1 - c2) * r / denom ** 2),
                a * a * (du / denom - u * (c1 - a * (c1 - c2)) / denom ** 2),
                c1 - go / _PI, -dgo / _PI, z, z)
    return (z, z, z, z, z, z, z, z, z, z)


@njit(cache=True, inline="always")
def _t_and_grad(ci, cr):
    if ci >= cr:
        return ci, 1.0, 0.0
    return cr, 0.0, 1.0


@njit(cache=True, inline="always")
def _shade(code, ci, cr, lv, a, c):
    """(value, d/dci, d/dcr, d/dalbedo, d/droughness) of one observation; 0 if ci <= 0."""
    if ci <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if code == _LAMBERTIAN:
        return a * ci, a, 0.0, ci, 0.0
    s = lv - ci * cr
    if code == _QON:
        big_a, d_a, big_b, d_b = c[0], c[1], c[2], c[3]
        q = dq_ci = dq_cr = 0.0
        if s > 0.0:
            t, dt_ci, dt_cr = _t_and_grad(ci, cr)
            inv_t = 1.0 / t
            q = s * inv_t
            dq_ci = -(cr + q * dt_ci) * inv_t
            dq_cr = -(ci + q * dt_cr) * inv_t
        g = ci * (big_a + big_b * q)
        return (a * g, a * (big_a + big_b * q + ci * big_b * dq_ci), a * ci * big_b * dq_cr, g,
                a * ci * (d_a + d_b * q))
    if code == _FUJII or code == _EON:
        af, daf, r = c[0], c[1], c[2]
        if s > 0.0:
            t, dt_ci, dt_cr = _t_and_grad(ci, cr)
            inv_t = 1.0 / t
            q = s * inv_t
            dq_ci = -(cr + q * dt_ci) * inv_t
            dq_cr = -(ci + q * dt_cr) * inv_t
        else:
            q, dq_ci, dq_cr = s, -cr, -ci
        g = ci * af * (1.0 + r * q)
        val = a * g
        d_ci = a * af * (1.0 + r * q + ci * r * dq_ci)
        d_cr = a * ci * af * r * dq_cr
        d_a = g
        d_r = a * ci * (daf * (1.0 + r * q) + af * q)
        if code == _EON:
            f, f_a, f_r, mo, dmo = c[3], c[4], c[5], c[6], c[7]
            gi, dgi = _fon_g(ci)
            mi = FON_C1 - gi / _PI
            dmi = -dgi / _PI
            k = 1.0 / (FON_C1 - FON_C2)
            val += k * ci * f * mi * mo
            d_ci += k * f * mo * (mi + ci * dmi)
            d_cr += k * ci * f * mi * dmo
            d_a += k * ci * f_a * mi * mo
            d_r += k * ci * f_r * mi * mo
        return val, d_ci, d_cr, d_a, d_r
    # the full 1994 model (reflectance._oren_nayar_full, scalar form)
    c1, dc1, kb, dkb, k3, dk3, k4, dk4, th_r, sin_r = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9]
    ci = min(ci, 1.0)
    sin_i = math.sqrt(max((1.0 - ci) * (1.0 + ci), 0.0))
    th_i = math.acos(ci)
    dth_i = -1.0 / max(sin_i, _TINY)
    dth_r = -1.0 / max(sin_r, _TINY)
    if th_i >= th_r:
        beta, t, sin_a, cos_a = th_r, cr, sin_i, ci
        dbeta_ci, dbeta_cr, dt_ci, dt_cr = 0.0, dth_r, 0.0, 1.0
        dsa_ci, dsa_cr = -cos_a / max(sin_a, _TINY), 0.0
    else:
        beta, t, sin_a, cos_a = th_i, ci, sin_r, cr
        dbeta_ci, dbeta_cr, dt_ci, dt_cr = dth_i, 0.0, 1.0, 0.0
        dsa_ci, dsa_cr = 0.0, -cos_a / max(sin_a, _TINY)
    ds_ci, ds_cr = -cr, -ci
    w = s / t
    dw_ci = ds_ci / t - s / (t * t) * dt_ci
    dw_cr = ds_cr / t - s / (t * t) * dt_cr
    term2, dterm2_ci, dterm2_cr = w, dw_ci, dw_cr
    if s < 0.0:
        b3 = (2.0 * beta / _PI) ** 3
        db3 = 3.0 * (2.0 / _PI) ** 3 * beta * beta
        inv_sa = 1.0 / max(sin_a, _TINY)
        term2 -= b3 * w * inv_sa
        dterm2_ci -= db3 * dbeta_ci * w * inv_sa + b3 * dw_ci * inv_sa - b3 * w * dsa_ci * inv_sa * inv_sa
        dterm2_cr -= db3 * dbeta_cr * w * inv_sa + b3 * dw_cr * inv_sa - b3 * w * dsa_cr * inv_sa * inv_sa
    sisr = sin_i * sin_r
    cphi = dcphi_ci = dcphi_cr = 0.0
    if sisr > 1e-9:
        raw = s / sisr
        cphi = min(max(raw, -1.0), 1.0)
        if abs(raw) < 1.0:
            dcphi_ci = ds_ci / sisr + cphi * ci / (sin_i * sin_i)
            dcphi_cr = ds_cr / sisr + cphi * cr / (sin_r * sin_r)
    prod = 4.0 * th_i * th_r / _PI ** 2
    p2 = prod * prod
    dp2_ci = 2.0 * prod * 4.0 * th_r / _PI ** 2 * dth_i
    dp2_cr = 2.0 * prod * 4.0 * th_i / _PI ** 2 * dth_r
    tan_h = math.tan(0.5 * (th_i + th_r))
    dtan = 0.5 * (1.0 + tan_h * tan_h)
    one_minus = 1.0 - abs(cphi)
    sign = 1.0 if cphi > 0.0 else (-1.0 if cphi < 0.0 else 0.0)
    term3 = p2 * one_minus * tan_h
    dterm3_ci = dp2_ci * one_minus * tan_h - p2 * sign * dcphi_ci * tan_h + p2 * one_minus * dtan * dth_i
    dterm3_cr = dp2_cr * one_minus * tan_h - p2 * sign * dcphi_cr * tan_h + p2 * one_minus * dtan * dth_r
    b2 = (2.0 * beta / _PI) ** 2
    db2 = 2.0 * (2.0 / _PI) ** 2 * beta
    term4 = 1.0 - cphi * b2
    dterm4_ci = -dcphi_ci * b2 - cphi * db2 * dbeta_ci
    dterm4_cr = -dcphi_cr * b2 - cphi * db2 * dbeta_cr
    single = c1 + kb * term2 + k3 * term3
    val = a * ci * single + a * a * ci * k4 * term4
    d_ci = a * (single + ci * (kb * dterm2_ci + k3 * dterm3_ci)) + a * a * k4 * (term4 + ci * dterm4_ci)
    d_cr = a * ci * (kb * dterm2_cr + k3 * dterm3_cr) + a * a * ci * k4 * dterm4_cr
    d_a = ci * single + 2.0 * a * ci * k4 * term4
    d_s = a * ci * (dc1 + dkb * term2 + dk3 * term3) + a * a * ci * dk4 * term4
    return val, d_ci, d_cr, d_a, d_s


@njit(cache=True, inline="always")
def _tangent_basis(nx, ny, nz):
    """The two tangent directions (x, y, z each) along which the normal (nx, ny, nz) steps
    (:func:`photostereo.reflectance.tangent_basis`'s)."""
    kk = 1.0 / max(1.0 + nz, _TINY)
    return 1.0 - nx * nx * kk, -nx * ny * kk, -nx, -nx * ny * kk, 1.0 - ny * ny * kk, -ny


@njit(cache=True, inline="always")
def _tangent_derivative(d_ci, d_cr, lx, ly, lz, tx, ty, tz):
    """An observation's derivative along the tangent (tx, ty, tz), from its derivatives in
    n . l (``d_ci``) and n . v (``d_cr``; v = +z)."""
    return d_ci * (lx * tx + ly * ty + lz * tz) + d_cr * tz


@njit(cache=True, parallel=True, fastmath=True)
def normal_equations(code, obs, used, lights, normals, albedo, rough, with_roughness, project, squared,
                     cost, hessian, gradient, albedo_out):
    """Fill each pixel's cost, GN Hessian, gradient and albedo (see oren_nayar._equations).

    About 100 lines on purpose: one compiled ``prange`` loop over the pixels that
    accumulates the shading, its derivatives and the normal equations in one pass over
    each pixel's observations; split, every observation would be visited once per piece.

    Parameters
    ----------
    code : int
        Index of the model in reflectance.MODELS.
    obs : (P, K) float64
        Observations, pixel-major (each pixel's K values contiguous).
    used : (P, K) bool or float64
        The observations used; float: the square roots of their weights (0: unused),
        so that each pixel's cost is ``sum_k w_k r_k^2``.
    lights : (K, 3) float64, normals : (P, 3), albedo : (P,), rough : (P,) float64
    with_roughness, project : bool
    squared : bool
        The Oren-Nayar models' ``rough`` is sigma^2 (see ``_pixel_constants``).
    cost : (P,), hessian : (P, M, M), gradient : (P, M), albedo_out : (P,) float64
        Outputs; columns are the two tangent steps, the albedo unless
        ``project``, the roughness if ``with_roughness``.
    """
    num_pixels, num_lights = obs.shape
    m = 2 + (0 if project else 1) + (1 if with_roughness else 0)
    # source column of each output column: tangent steps, albedo (unless projected), roughness
    order = np.array([0, 1, 3, 3]) if project else np.array([0, 1, 2, 3])
    full = np.empty((num_pixels, 4, 4))
    sums = np.empty((num_pixels, 2, 4))  # [col * obs or col * resid, col * value]
    for p in prange(num_pixels):
        nx, ny, nz = normals[p, 0], normals[p, 1], normals[p, 2]
        t1x, t1y, t1z, t2x, t2y, t2z = _tangent_basis(nx, ny, nz)
        a = 1.0 if project else albedo[p]
        consts = _pixel_constants(code, nz, a, rough[p], squared)
        # all four columns accumulated as scalars (cheaper than indexing small arrays)
        h00 = h01 = h02 = h03 = h11 = h12 = h13 = h22 = h23 = h33 = 0.0
        x0 = x1 = x2 = x3 = 0.0  # sum col * obs (project) or col * resid
        v0 = v1 = v2 = v3 = 0.0  # sum col * value (project)
        gg = gy = yy = 0.0
        for k in range(num_lights):
            if not used[p, k]:
                continue
            root_w = used[p, k] * 1.0  # weighted least squares: every term scaled by sqrt(w)
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            y = obs[p, k] * root_w
            ci = lx * nx + ly * ny + lz * nz
            if ci <= 0.0:  # attached shadow: the model is 0 with no derivatives
                yy += y * y
                continue
            val, d_ci, d_cr, c2, c3 = _shade(code, ci, nz, lz, a, consts)
            val, d_ci, d_cr, c2, c3 = val * root_w, d_ci * root_w, d_cr * root_w, c2 * root_w, c3 * root_w
            c0 = _tangent_derivative(d_ci, d_cr, lx, ly, lz, t1x, t1y, t1z)
            c1 = _tangent_derivative(d_ci, d_cr, lx, ly, lz, t2x, t2y, t2z)
            h00 += c0 * c0
            h01 += c0 * c1
            h02 += c0 * c2
            h03 += c0 * c3
            h11 += c1 * c1
            h12 += c1 * c2
            h13 += c1 * c3
            h22 += c2 * c2
            h23 += c2 * c3
            h33 += c3 * c3
            if project:
                gg += val * val
                gy += val * y
                yy += y * y
                v0 += c0 * val
                v1 += c1 * val
                v2 += c2 * val
                v3 += c3 * val
                x0 += c0 * y
                x1 += c1 * y
                x2 += c2 * y
                x3 += c3 * y
            else:
                resid = val - y
                yy += resid * resid
                x0 += c0 * resid
                x1 += c1 * resid
                x2 += c2 * resid
                x3 += c3 * resid
        f = full[p]
        f[0, 0], f[0, 1], f[0, 2], f[0, 3] = h00, h01, h02, h03
        f[1, 0], f[1, 1], f[1, 2], f[1, 3] = h01, h11, h12, h13
        f[2, 0], f[2, 1], f[2, 2], f[2, 3] = h02, h12, h22, h23
        f[3, 0], f[3, 1], f[3, 2], f[3, 3] = h03, h13, h23, h33
        cross, gval = sums[p, 0], sums[p, 1]
        cross[0], cross[1], cross[2], cross[3] = x0, x1, x2, x3
        gval[0], gval[1], gval[2], gval[3] = v0, v1, v2, v3
        if project:
            rho = max(gy / gg, 0.0) if gg > 0.0 else 0.0
            inv_gg = 1.0 / gg if gg > 0.0 else 0.0
            albedo_out[p] = rho
            cost[p] = max(rho * rho * gg - 2.0 * rho * gy + yy, 0.0)
            for i in range(m):
                oi = order[i]
                gradient[p, i] = rho * (rho * gval[oi] - cross[oi])
                for j in range(m):
                    oj = order[j]
                    hessian[p, i, j] = rho * rho * (f[oi, oj] - gval[oi] * gval[oj] * inv_gg)
        else:
            albedo_out[p] = albedo[p]
            cost[p] = yy
            for i in range(m):
                gradient[p, i] = cross[order[i]]
                for j in range(m):
                    hessian[p, i, j] = f[order[i], order[j]]


@njit(cache=True, parallel=True, fastmath=True)
def tangent_equations(code, obs, used, lights, normals, rough, squared, cost, hessian, gradient, albedo_out):
    """:func:`normal_equations` with the albedo projected out and the roughness fixed (every
    rough model's pixel stage with one roughness for the scene): the two tangent columns'
    sums alone, half of what the general kernel takes (24 against 31 ms on the DiLiGenT cat),
    in the same order, so the same bits.

    Parameters
    ----------
    code, obs, used, lights, normals, rough, squared
        As :func:`normal_equations`.
    cost : (P,), hessian : (P, 2, 2), gradient : (P, 2), albedo_out : (P,) float64
        Outputs.
    """
    num_pixels, num_lights = obs.shape
    for p in prange(num_pixels):
        nx, ny, nz = normals[p, 0], normals[p, 1], normals[p, 2]
        t1x, t1y, t1z, t2x, t2y, t2z = _tangent_basis(nx, ny, nz)
        consts = _pixel_constants(code, nz, 1.0, rough[p], squared)
        h00 = h01 = h11 = x0 = x1 = v0 = v1 = gg = gy = yy = 0.0
        for k in range(num_lights):
            if not used[p, k]:
                continue
            root_w = used[p, k] * 1.0
            lx, ly, lz = lights[k, 0], lights[k, 1], lights[k, 2]
            y = obs[p, k] * root_w
            ci = lx * nx + ly * ny + lz * nz
            if ci <= 0.0:
                yy += y * y
                continue
            val, d_ci, d_cr, _, _ = _shade(code, ci, nz, lz, 1.0, consts)
            val, d_ci, d_cr = val * root_w, d_ci * root_w, d_cr * root_w
            c0 = _tangent_derivative(d_ci, d_cr, lx, ly, lz, t1x, t1y, t1z)
            c1 = _tangent_derivative(d_ci, d_cr, lx, ly, lz, t2x, t2y, t2z)
            h00 += c0 * c0
            h01 += c0 * c1
            h11 += c1 * c1
            gg += val * val
            gy += val * y
            yy += y * y
            v0 += c0 * val
            v1 += c1 * val
            x0 += c0 * y
            x1 += c1 * y
        rho = max(gy / gg, 0.0) if gg > 0.0 else 0.0
        inv_gg = 1.0 / gg if gg > 0.0 else 0.0
        albedo_out[p] = rho
        cost[p] = max(rho * rho * gg - 2.0 * rho * gy + yy, 0.0)
        gradient[p, 0] = rho * (rho * v0 - x0)
        gradient[p, 1] = rho * (rho * v1 - x1)
        hessian[p, 0, 0] = rho * rho * (h00 - v0 * v0 * inv_gg)
        hessian[p, 0, 1] = rho * rho * (h01 - v0 * v1 * inv_gg)
        hessian[p, 1, 0] = rho * rho * (h01 - v1 * v0 * inv_gg)
        hessian[p, 1, 1] = rho * rho * (h11 - v1 * v1 * inv_gg)


@njit(cache=True, parallel=True, fastmath=True)
def unit_shading(code, normals, lights, rough, albedo, out):
    """Fill ``out`` (P, K) with each observation's radiance per unit albedo at its pixel's albedo
    (reflectance.radiance's value at ``albedo`` over ``albedo``, view along +z, roughness sigma
    or r; at albedo 1 the radiance), 0 where ``n . l <= 0``, in parallel over pixels.

    Parameters
    ----------
    code : int
        Index of the model in reflectance.MODELS.
    normals : (P, 3) float64 unit normals, lights : (K, 3) float64, rough : (P,) float64
    albedo : (P,) float64
        Positive; only the models not linear in albedo depend on it.
    out : (P, K) float64
    """
    num_pixels, num_lights = out.shape
    for p in prange(num_pixels):
        nx, ny, nz = normals[p, 0], normals[p, 1], normals[p, 2]
        a = albedo[p]
        consts = _pixel_constants(code, nz, a, rough[p], False)
        for k in range(num_lights):
            ci = lights[k, 0] * nx + lights[k, 1] * ny + lights[k, 2] * nz
            out[p, k] = _shade(code, ci, nz, lights[k, 2], a, consts)[0] / a if ci > 0.0 else 0.0


@njit(cache=True, parallel=True)
def pixel_major(y, used, idx, normals, lights, obs, used_out, projection, energy):
    """Gather the pixels ``idx`` of (K, P) ``y`` and ``used`` into pixel-major (N, K) ``obs``
    (float64, 0 where not used) and ``used_out`` (bool), in blocks of pixels (a transpose
    that stays in cache), with each pixel's Lambertian projection ``sum s y / sum s^2``
    (``s = max(n . l, 0)`` where used) and ``energy`` ``sum y^2``.

    Parameters
    ----------
    y : (K, P) float, used : (K, P) bool, idx : (N,) int64
    normals : (N, 3) float64, lights : (K, 3) float64
    obs : (N, K) float64, used_out : (N, K) bool, projection : (N,), energy : (N,) float64
        Outputs.
    """
    num_lights, block = y.shape[0], 64
    for b in prange((idx.size + block - 1) // block):
        first, stop = b * block, min(idx.size, (b + 1) * block)
        for k in range(num_lights):
            for j in range(first, stop):
                p = idx[j]
                flag = used[k, p]
                used_out[j, k] = flag
                obs[j, k] = np.float64(y[k, p]) if flag else 0.0
        for j in range(first, stop):
            numerator = denominator = squares = 0.0
            for k in range(num_lights):
                value = obs[j, k]
                squares += value * value
                if used_out[j, k]:
                    shade = max(normals[j, 0] * lights[k, 0] + normals[j, 1] * lights[k, 1]
                                + normals[j, 2] * lights[k, 2], 0.0)
                    numerator += shade * value
                    denominator += shade * shade
            projection[j] = numerator / max(denominator, 1e-300)
            energy[j] = squares
