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
__all__ = ["SHADOW_TOLERANCE", "cast_shadow_masks", "interreflection", "grid_stride", "grid_slices"]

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
    rises above the ray by more than ``tolerance``. Compiled (numba, both cores):
    the cost is lights x pixels x the steps until a ray is blocked, leaves the
    image or clears the highest point.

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
    mask = check_array("mask", mask, (None, None), dtype_kind="b")
    height = check_array("height", height, mask.shape, dtype_kind="f")
    lights = check_array("lights", lights, (None, 3), dtype_kind="f", finite=True)
    z = _floored_height(height, mask)
    out = np.zeros((len(lights),) + z.shape, dtype=bool)
    top = float(z.max())
    for k, (lx, ly, lz) in enumerate(lights):
        horiz = np.hypot(lx, ly)
        if horiz < 1e-9 or lz <= 0:
            continue
        # +y is toward row 0; the ray gains lz / horiz in height per pixel travelled
        _march_shadows(z, mask, -ly / horiz, lx / horiz, lz / horiz, top, float(tolerance), out[k])
    return out


@numba.njit(parallel=True, cache=True)
def _march_shadows(z, mask, dr, dc, rise, top, tolerance, out):
    """out[r, c] = whether the ray from (r, c) along (dr, dc), rising by ``rise`` a step, meets the surface."""
    h, w = z.shape
    for r in numba.prange(h):
        for c in range(w):
            if not mask[r, c]:
                continue
            z0 = z[r, c]
            s = 1
            while True:
                rr, cc = r + dr * s, c + dc * s
                ray = z0 + rise * s
                if rr < 0 or rr > h - 1 or cc < 0 or cc > w - 1 or ray > top:
                    break  # the ray left the image, or passed over the highest point
                if _bilinear(z, rr, cc) > ray + tolerance:
                    out[r, c] = True
                    break
                s += 1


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
    """The irradiance vector sum_e d_pe cos_e A_e V(p, e) emitted[j, e] / (pi r^2) of every receiver p
    and light (and channel) j, over the emitters in front of p: (n_recv, J, 3)."""
    n_lit, n_emit = emitted.shape
    n_recv = rows.shape[0]
    h = z.shape[0]
    out = np.zeros((n_recv, n_lit, 3))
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
            factor = cos_e * emit_area[e] / (np.pi * r2 * r)  # n_p . (dx, dy, dz) factor = cos_p cos_e A / (pi r^2)
            fx, fy, fz = factor * dx, factor * dy, factor * dz
            for j in range(n_lit):
                out[p, j, 0] += fx * emitted[j, e]
                out[p, j, 1] += fy * emitted[j, e]
                out[p, j, 2] += fz * emitted[j, e]
    return out


@numba.njit(parallel=True, cache=True)
def _spread_bounce(vectors, origin, stride, normals, live, out):
    """out[k, r, c, ch] = max(n . E, 0) at every live pixel, E bilinear between the grid's
    irradiance vectors (gh, gw, K C, 3) of light k and channel ch (j = k C + ch), grid node
    (i, m) at pixel (origin[0] + i stride, origin[1] + m stride)."""
    gh, gw = vectors.shape[0], vectors.shape[1]
    channels = out.shape[3]
    h, w = live.shape
    for r in numba.prange(h):
        fr = min(max((r - origin[0]) / stride, 0.0), gh - 1.0)
        i0 = min(int(fr), max(gh - 2, 0))
        i1 = min(i0 + 1, gh - 1)
        ar = fr - i0
        for c in range(w):
            if not live[r, c]:
                continue
            fc = min(max((c - origin[1]) / stride, 0.0), gw - 1.0)
            m0 = min(int(fc), max(gw - 2, 0))
            m1 = min(m0 + 1, gw - 1)
            ac = fc - m0
            w00, w01, w10, w11 = (1 - ar) * (1 - ac), (1 - ar) * ac, ar * (1 - ac), ar * ac
            for j in range(vectors.shape[2]):
                value = 0.0
                for d in range(3):
                    value += normals[r, c, d] * (w00 * vectors[i0, m0, j, d] + w01 * vectors[i0, m1, j, d]
                                                 + w10 * vectors[i1, m0, j, d] + w11 * vectors[i1, m1, j, d])
                out[j // channels, r, c, j % channels] = max(value, 0.0)


def grid_stride(pixels: int, budget: int) -> int:
    """The step between the rows and columns of a grid that holds at most about ``budget`` of ``pixels``.

    Parameters
    ----------
    pixels : int
        The pixels the grid samples (e.g. a mask's).
    budget : int

    Returns
    -------
    stride : int
        At least 1; every ``stride``-th row and column keeps ``pixels / stride**2``.

    References
    ----------
    .. [1] The shape-aware reconstruction of the README, section "Using it"
           (``--shape-aware``).

    Examples
    --------
    >>> from photostereo.visibility import grid_stride
    >>> grid_stride(16384, 16384), grid_stride(150_000, 16384)
    (1, 4)
    """
    return max(1, int(np.ceil(np.sqrt(pixels / budget))))


def grid_slices(mask: np.ndarray, stride: int):
    """The bounding box of ``mask`` and, within it, every ``stride``-th row and column.

    A small object in a large frame then costs what its pixels cost. The grid starts
    ``stride // 2`` rows and columns into the box, so each of its pixels stands for
    the ``stride`` x ``stride`` block around it.

    Parameters
    ----------
    mask : (H, W) bool
    stride : int

    Returns
    -------
    box, grid : (slice, slice) each, or None where ``mask`` is empty

    References
    ----------
    .. [1] The shape-aware reconstruction of the README, section "Using it"
           (``--shape-aware``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.visibility import grid_slices
    >>> mask = np.zeros((8, 8), bool)
    >>> mask[2:7, 1:5] = True
    >>> box, grid = grid_slices(mask, 2)
    >>> mask[box].shape, mask[grid].shape
    ((5, 4), (2, 2))
    """
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    grid = (slice(rows[0] + stride // 2, rows[-1] + 1, stride), slice(cols[0] + stride // 2, cols[-1] + 1, stride))
    return box, grid


def interreflection(height: np.ndarray, normals: np.ndarray, albedo: np.ndarray, lights: np.ndarray,
                    mask: np.ndarray, shadowed: np.ndarray | None = None, *, patch: int = 4,
                    tolerance: float = 0.5, stride: int = 1) -> np.ndarray:
    """One bounce of light between the parts of a Lambertian height field.

    Each light's direct image, ``albedo max(n . l, 0)`` outside the cast
    shadows, is the radiance (times pi) the surface sends out; every pixel then
    receives, from each patch of ``patch`` x ``patch`` pixels it faces and sees
    (the segment between them stays above the height field), the irradiance
    ``I_e cos_p cos_e A_e / (pi r^2)`` with ``A_e`` the patch's surface area,
    and reflects its albedo's share of it.

    With ``stride`` > 1 the light is exchanged between the pixels of every
    ``stride``-th row and column only (``patch`` then counts that grid's pixels),
    which costs ``stride**4`` times less: each of them gathers the irradiance
    vector ``E`` (the sum of the light arriving, times its direction), and every
    pixel reflects ``max(n . E, 0)`` of the ``E`` interpolated between the four
    nearest (bilinear), with its own normal. The light bounced inside a concavity
    changes slowly across it; its own normal is what varies from pixel to pixel.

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
        Side, in pixels of the grid, of the emitting patches (the cost falls with
        its square).
    tolerance : float
        Pixels of the grid the surface may rise above a segment before it blocks
        it (the heights of an integrated normal map are not exact).
    stride : int
        Rows and columns between the pixels that exchange light (1: all of them).

    Returns
    -------
    bounced : (K, H, W) or (K, H, W, C) float32
        The interreflected part of each observation (the shape of ``albedo``
        with K in front), 0 outside the mask.

    References
    ----------
    .. [1] Nayar, S. K., Ikeuchi, K., & Kanade, T. (1991). Shape from interreflections.
           International Journal of Computer Vision, 6(3), 173-195.
    .. [2] Arvo, J. (1994). The irradiance Jacobian for partially occluded polyhedral
           sources. SIGGRAPH 1994, 343-350 (the irradiance vector).
    .. [3] The shape-aware reconstruction of the README, section "Using it"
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
    >>> bounced.shape, np.round(bounced[0, 4, [0, 7]].astype(float), 3).tolist()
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
    check_int("stride", stride, 1)
    if shadowed is None:
        shadowed = np.zeros((len(lights),) + shape, dtype=bool)
    shadowed = check_array("shadowed", shadowed, (len(lights),) + shape, dtype_kind="b")
    live = mask & np.all(np.isfinite(normals), axis=-1) & np.all(np.isfinite(albedo), axis=-1) & np.isfinite(height)
    z = _floored_height(height, mask)
    n = np.where(live[..., None], np.nan_to_num(normals), 0.0)
    rho = np.where(live[..., None], np.nan_to_num(albedo), 0.0)
    out = np.zeros((len(lights),) + shape + (rho.shape[2],), dtype=np.float32)
    slices = grid_slices(live, stride)
    if slices is not None:
        box, grid = slices
        if live[grid].any():
            vectors = _grid_irradiance(z[grid] / stride, n[grid], rho[grid], lights, live[grid],
                                       shadowed[(slice(None),) + grid], patch, tolerance)  # (gh, gw, K C, 3)
            _spread_bounce(vectors, np.array([stride // 2, stride // 2], dtype=np.float64), float(stride),
                           n[box], live[box], out[(slice(None),) + box])
    out *= rho.astype(np.float32)
    return out[..., 0] if grey else out


def _grid_irradiance(z, n, rho, lights, live, shadowed, patch, tolerance) -> np.ndarray:
    """The irradiance vectors (h, w, K * C, 3) float64 of one height field's pixels, from its patches;
    a pixel outside ``live`` takes its nearest live pixel's, for the interpolation."""
    from scipy.ndimage import distance_transform_edt

    h, w = live.shape
    direct = np.maximum(np.einsum("kd,hwd->khw", lights, n), 0.0) * ~shadowed  # (K, h, w) with albedo 1
    # Emitters: each patch's live pixels merged into one point at their mean
    # position, with their summed area (1 / n_z per pixel) and mean radiance.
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
    # radiance weighted by area within the patch, light by light and channel by channel (j = k C + c)
    radiance = (direct[:, live][:, None, :] * rho[live].T[None] * area_px).reshape(-1, ids.size)
    emitted = np.stack([np.bincount(ids, weights=row, minlength=ph * pw)[used] for row in radiance])
    emitted /= emit_area
    gathered = _gather_bounce(z, rows.astype(np.float64), cols.astype(np.float64), n[live],
                              emit_rows, emit_cols, emit_z, emit_normals, emit_area, emitted, float(tolerance))
    nearest = distance_transform_edt(~live, return_distances=False, return_indices=True)
    vectors = np.zeros((h, w) + gathered.shape[1:])
    vectors[live] = gathered
    return vectors[nearest[0], nearest[1]]
