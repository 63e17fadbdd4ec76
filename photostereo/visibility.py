"""What a height field does to its own lighting: cast shadows and one-bounce interreflections.

Pure geometry on an orthographic height field in the camera frame of
:mod:`photostereo.conventions` (x = column, y = H - 1 - row, z toward the
camera, heights in pixel units). The shape-aware loop of
:func:`photostereo.pipeline.reconstruct` uses it on the integrated height to
tell the estimator which observations a surface shadowed itself and how much
of each observation is light that came from the surface rather than the lamp.
"""

from __future__ import annotations

import numba
import numpy as np

from photostereo.conventions import check_array, check_int, normalize

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["SHADOW_TOLERANCE", "cast_shadow_masks", "interreflection"]

SHADOW_TOLERANCE = 1e-6
"""Pixels: a ray is blocked only where the surface rises above it by more than this."""


def _floored_height(height: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The height with the pixels outside the mask (or NaN) at the mask's lowest height."""
    inside = mask & np.isfinite(height)
    floor = float(height[inside].min()) if inside.any() else 0.0
    return np.where(inside, height, floor).astype(np.float64)


def cast_shadow_masks(height: np.ndarray, lights: np.ndarray, mask: np.ndarray,
                      tolerance: float = SHADOW_TOLERANCE) -> np.ndarray:
    """Which pixels the surface itself blocks from each light (orthographic, distant lights).

    A ray marches from each pixel toward the light in steps of one pixel; the
    pixel is in cast shadow when the surface (bilinear between pixel centres)
    rises above the ray by more than ``tolerance``.

    Parameters
    ----------
    height : (H, W) float
        Pixel units along +z; NaN or outside the mask is treated as the floor
        (the mask's lowest height).
    lights : (K, 3) float
        Directions toward the lights.
    mask : (H, W) bool
    tolerance : float
        Pixels.

    Returns
    -------
    shadowed : (K, H, W) bool
        False outside the mask.

    References
    ----------
    .. [1] The shadow-ray (horizon) construction on the camera frame of the README,
           sections "Notation and conventions" and "Using it" (``--shape-aware``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic, visibility
    >>> surface, _ = synthetic.stepped_planes((4, 12), [(0.0, 0.0, 0.0), (0.0, 0.0, 6.0)], [6])
    >>> from_the_right = np.array([[0.8, 0.0, 0.6]])  # the high plane is on the right
    >>> visibility.cast_shadow_masks(surface.height, from_the_right, surface.mask)[0, 0].astype(int).tolist()
    [1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0]
    """
    from scipy.ndimage import map_coordinates

    mask = check_array("mask", mask, (None, None), dtype_kind="b")
    height = check_array("height", height, mask.shape, dtype_kind="f")
    lights = check_array("lights", lights, (None, 3), dtype_kind="f", finite=True)
    z = _floored_height(height, mask)
    h, w = z.shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    span = float(z.max() - z.min())
    out = np.zeros((len(lights), h, w), dtype=bool)
    for k, (lx, ly, lz) in enumerate(lights):
        horiz = np.hypot(lx, ly)
        if horiz < 1e-9 or lz <= 0:
            continue
        rise = lz / horiz  # ray height gained per pixel travelled
        reach = min(span / rise + 1, np.hypot(h, w))
        dc, dr = lx / horiz, -ly / horiz  # +y is toward row 0
        blocked = np.zeros((h, w), dtype=bool)
        for s in range(1, int(np.ceil(reach)) + 1):
            rr, cc = rows + dr * s, cols + dc * s
            inside = (rr >= 0) & (rr <= h - 1) & (cc >= 0) & (cc <= w - 1)
            if not inside.any():
                break
            zs = map_coordinates(z, [rr.ravel(), cc.ravel()], order=1, mode="nearest").reshape(h, w)
            blocked |= inside & (zs > z + rise * s + tolerance)
        out[k] = blocked & mask
    return out


@numba.njit(cache=True)
def _bilinear(z, r, c):
    h, w = z.shape
    r0 = min(max(int(np.floor(r)), 0), h - 2)
    c0 = min(max(int(np.floor(c)), 0), w - 2)
    fr, fc = r - r0, c - c0
    return ((1 - fr) * ((1 - fc) * z[r0, c0] + fc * z[r0, c0 + 1])
            + fr * ((1 - fc) * z[r0 + 1, c0] + fc * z[r0 + 1, c0 + 1]))


@numba.njit(cache=True)
def _sees(z, r0, c0, z0, r1, c1, z1, tolerance):
    """Whether the segment between two surface points stays above the height field."""
    length = np.hypot(r1 - r0, c1 - c0)
    samples = int(length) + 1  # one sample per pixel travelled
    for i in range(1, samples):
        t = i / samples
        if _bilinear(z, r0 + t * (r1 - r0), c0 + t * (c1 - c0)) > z0 + t * (z1 - z0) + tolerance:
            return False
    return True


@numba.njit(parallel=True, cache=True)
def _gather_bounce(z, rows, cols, normals, emit_rows, emit_cols, emit_z, emit_normals, emit_area, emitted,
                   tolerance):
    """sum_e cos_p cos_e / (pi r^2) A_e V(p, e) emitted[k, e], for every receiver p and light k."""
    k_lights, n_emit = emitted.shape
    n_recv = rows.shape[0]
    h = z.shape[0]
    out = np.zeros((k_lights, n_recv))
    for p in numba.prange(n_recv):
        rp, cp = rows[p], cols[p]
        xp, yp, zp = cp, (h - 1) - rp, z[int(rp), int(cp)]
        for e in range(n_emit):
            re, ce = emit_rows[e], emit_cols[e]
            dx, dy, dz = ce - xp, (h - 1) - re - yp, emit_z[e] - zp
            r2 = dx * dx + dy * dy + dz * dz
            # The patch stands for its area: nearer than its own size the point
            # formula would diverge, so the distance is floored at it.
            r2 = max(r2, emit_area[e])
            r = np.sqrt(r2)
            cos_p = (normals[p, 0] * dx + normals[p, 1] * dy + normals[p, 2] * dz) / r
            cos_e = -(emit_normals[e, 0] * dx + emit_normals[e, 1] * dy + emit_normals[e, 2] * dz) / r
            if cos_p <= 0 or cos_e <= 0:
                continue
            if not _sees(z, rp, cp, zp, re, ce, emit_z[e], tolerance):
                continue
            factor = cos_p * cos_e * emit_area[e] / (np.pi * r2)
            for k in range(k_lights):
                out[k, p] += factor * emitted[k, e]
    return out


def interreflection(height: np.ndarray, normals: np.ndarray, albedo: np.ndarray, lights: np.ndarray,
                    mask: np.ndarray, shadowed: np.ndarray | None = None, *, patch: int = 4,
                    tolerance: float = 0.5) -> np.ndarray:
    """One bounce of light between the parts of a Lambertian height field.

    Each light's direct image, ``albedo max(n . l, 0)`` outside the cast
    shadows, is the radiance (times pi) the surface sends out; every pixel then
    receives, from each patch of ``patch`` x ``patch`` pixels it faces and sees
    (the segment between them stays above the height field), the irradiance
    ``I_e cos_p cos_e A_e / (pi r^2)`` with ``A_e`` the patch's surface area,
    and reflects its albedo's share of it.

    Parameters
    ----------
    height : (H, W) float
        Pixel units along +z; NaN outside the mask.
    normals : (H, W, 3) float
        Unit normals; NaN (or outside the mask) sends and receives nothing.
    albedo : (H, W) or (H, W, C) float
        In image units: a pixel facing a light of intensity 1 reads ``albedo``.
    lights : (K, 3) float
        Directions toward the lights (unit intensity).
    mask : (H, W) bool
    shadowed : (K, H, W) bool, optional
        Cast shadows (:func:`cast_shadow_masks`); none by default.
    patch : int
        Side in pixels of the emitting patches (the cost falls with its square).
    tolerance : float
        Pixels the surface may rise above a segment before it blocks it (the
        heights of an integrated normal map are not exact).

    Returns
    -------
    bounced : (K, H, W) or (K, H, W, C) float64
        The interreflected part of each observation (the shape of ``albedo``
        with K in front), 0 outside the mask.

    References
    ----------
    .. [1] Nayar, S. K., Ikeuchi, K., & Kanade, T. (1991). Shape from interreflections.
           International Journal of Computer Vision, 6(3), 173-195.
    .. [2] The shape-aware reconstruction of the README, section "Using it"
           (``--shape-aware``).

    Examples
    --------
    A V-groove lit from the camera: the two walls light each other, most near the
    fold; a plane receives nothing.

    >>> import numpy as np
    >>> from photostereo import synthetic, visibility
    >>> groove, _ = synthetic.stepped_planes((8, 16), [(-0.5, 0.0, 4.0), (0.5, 0.0, -4.0)], [8])
    >>> overhead = np.array([[0.0, 0.0, 1.0]])
    >>> bounced = visibility.interreflection(groove.height, groove.normals, np.full((8, 16), 0.5),
    ...                                      overhead, groove.mask, patch=2)
    >>> bounced.shape, np.round(bounced[0, 4, [0, 7]], 3).tolist()
    ((1, 8, 16), [0.004, 0.029])
    >>> plane, _ = synthetic.stepped_planes((8, 16), [(0.0, 0.0, 0.0)], [])
    >>> float(visibility.interreflection(plane.height, plane.normals, np.full((8, 16), 0.5),
    ...                                  overhead, plane.mask, patch=2).max())
    0.0
    """
    mask = check_array("mask", mask, (None, None), dtype_kind="b")
    shape = mask.shape
    height = check_array("height", height, shape, dtype_kind="f")
    normals = check_array("normals", normals, shape + (3,), dtype_kind="f")
    lights = normalize(check_array("lights", lights, (None, 3), dtype_kind="f", finite=True))
    albedo = np.asarray(albedo, dtype=np.float64)
    grey = albedo.ndim == 2
    albedo = check_array("albedo", albedo[..., None] if grey else albedo, shape + (None,), dtype_kind="f")
    check_int("patch", patch, 1)
    if shadowed is None:
        shadowed = np.zeros((len(lights),) + shape, dtype=bool)
    shadowed = check_array("shadowed", shadowed, (len(lights),) + shape, dtype_kind="b")
    live = mask & np.all(np.isfinite(normals), axis=-1) & np.all(np.isfinite(albedo), axis=-1) & np.isfinite(height)
    z = _floored_height(height, mask)
    n = np.where(live[..., None], np.nan_to_num(normals), 0.0)
    rho = np.where(live[..., None], np.nan_to_num(albedo), 0.0)
    direct = np.maximum(np.einsum("kd,hwd->khw", lights, n), 0.0) * ~shadowed  # (K, H, W) with albedo 1

    # Emitters: each patch's live pixels merged into one point at their mean
    # position, with their summed area (1 / n_z per pixel) and mean radiance.
    h, w = shape
    ph, pw = -(-h // patch), -(-w // patch)
    cells = (np.arange(h)[:, None] // patch) * pw + np.arange(w)[None, :] // patch
    ids = cells[live]
    rows, cols = np.nonzero(live)
    area_px = 1.0 / np.maximum(n[live][:, 2], 1e-3)
    count = np.bincount(ids, minlength=ph * pw)
    used = count > 0

    def per_patch(values):
        return np.bincount(ids, weights=values, minlength=ph * pw)[used] / count[used]

    emit_rows, emit_cols, emit_z = per_patch(rows.astype(float)), per_patch(cols.astype(float)), per_patch(z[live])
    emit_normals = normalize(np.stack([per_patch(n[live][:, d]) for d in range(3)], axis=1))
    emit_area = np.bincount(ids, weights=area_px, minlength=ph * pw)[used]
    k, c = len(lights), rho.shape[2]
    out = np.zeros((k, h, w, c))
    for channel in range(c):
        radiance = direct[:, live] * rho[live][:, channel] * area_px  # weighted by area within the patch
        emitted = np.stack([np.bincount(ids, weights=radiance[j], minlength=ph * pw)[used] for j in range(k)])
        emitted /= emit_area
        gathered = _gather_bounce(z, rows.astype(np.float64), cols.astype(np.float64), n[live],
                                  emit_rows, emit_cols, emit_z, emit_normals, emit_area,
                                  emitted, float(tolerance))
        out[:, live, channel] = gathered * rho[live][:, channel]
    return out[..., 0] if grey else out
