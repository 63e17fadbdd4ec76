"""Helpers of the integration tests: grids, masks, offset-free errors and the dense references."""

from __future__ import annotations

import numpy as np

from photostereo.conventions import pixel_to_camera_xy


def grid_xy(h, w):
    """Camera-frame x, y (H, W) float64 of every pixel (y up)."""
    rows, cols = np.mgrid[0:h, 0:w]
    return pixel_to_camera_xy(rows, cols, h)


def component_offsets_removed(a, b, mask):
    """a - b after removing the mean difference on each 4-connected component of the mask."""
    from scipy.ndimage import label

    labels, count = label(mask)
    diff = np.where(mask, a.astype(np.float64) - b, 0.0)
    for k in range(1, count + 1):
        part = labels == k
        diff[part] -= diff[part].mean()
    return diff[mask]


def rmse_best_offset(height, truth, mask):
    return float(np.sqrt(np.mean(component_offsets_removed(height, truth, mask) ** 2)))


def reference_lsq(p, q, mask):
    """Slow, obviously correct masked least squares: a dense lstsq over explicit pairs."""
    h, w = mask.shape
    index = -np.ones((h, w), int)
    index[mask] = np.arange(mask.sum())
    rows, rhs = [], []
    for r in range(h):
        for c in range(w):
            if not mask[r, c]:
                continue
            if c + 1 < w and mask[r, c + 1]:
                row = np.zeros(mask.sum())
                row[index[r, c + 1]], row[index[r, c]] = 1.0, -1.0
                rows.append(row)
                rhs.append(0.5 * (p[r, c] + p[r, c + 1]))
            if r + 1 < h and mask[r + 1, c]:
                row = np.zeros(mask.sum())
                row[index[r + 1, c]], row[index[r, c]] = 1.0, -1.0
                rows.append(row)
                rhs.append(-0.5 * (q[r, c] + q[r + 1, c]))
    z = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    out = np.full((h, w), np.nan)
    out[mask] = z
    return out


def irregular_mask(h, w, seed=0):
    """A disc with a hole plus a separate blob: two components, a non-convex boundary."""
    y, x = np.mgrid[0:h, 0:w]
    disc = (x - 0.4 * w) ** 2 + (y - 0.5 * h) ** 2 < (0.35 * min(h, w)) ** 2
    hole = (x - 0.4 * w) ** 2 + (y - 0.5 * h) ** 2 < (0.08 * min(h, w)) ** 2
    blob = (x - 0.88 * w) ** 2 + (y - 0.2 * h) ** 2 < (0.08 * min(h, w)) ** 2
    return (disc & ~hole) | blob


def reference_bilateral(p, q, mask, k, steps, scale=None, from_differences=False):
    """Slow, obviously correct IRLS of the one-sided equations: dense weighted lstsq.

    ``scale``: (H, W) extra weight of each pixel's four equations (default 1);
    ``from_differences``: the sigmoid compares the one-sided height differences
    times ``sqrt(scale)`` instead of the misfits.
    """
    h, w = mask.shape
    index = -np.ones((h, w), int)
    index[mask] = np.arange(mask.sum())
    n = int(mask.sum())
    # (pixel, neighbour, target, side) for the right, left, up and down equations.
    sides = {"x+": (0, 1), "x-": (0, -1), "y+": (-1, 0), "y-": (1, 0)}
    equations = []
    for r, c in zip(*np.nonzero(mask)):
        for side, (dr, dc) in sides.items():
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and mask[rr, cc]:
                # "+" sides: z[nb] - z[i] = g; "-" sides: z[i] - z[nb] = g.
                sign = 1.0 if side.endswith("+") else -1.0
                target = p[r, c] if side.startswith("x") else q[r, c]
                equations.append((index[r, c], index[rr, cc], sign, target, side))

    def residuals(z):
        res = {s: np.zeros(n) for s in sides}
        for i, j, sign, target, side in equations:
            if from_differences:
                res[side][i] = np.sqrt(pixel_scale[i]) * sign * (z[j] - z[i])
            else:
                res[side][i] = sign * (z[j] - z[i]) - target
        return res

    pixel_scale = np.ones(n) if scale is None else scale[mask]
    w_plus = {"x": np.full(n, 0.5), "y": np.full(n, 0.5)}
    z = np.zeros(n)
    for _ in range(steps + 1):
        rows, rhs = [], []
        for i, j, sign, target, side in equations:
            weight = w_plus[side[0]][i] if side.endswith("+") else 1 - w_plus[side[0]][i]
            weight *= pixel_scale[i]
            row = np.zeros(n)
            row[j], row[i] = sign, -sign
            rows.append(np.sqrt(weight) * row)
            rhs.append(np.sqrt(weight) * target)
        z = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
        res = residuals(z)
        w_plus = {"x": 1 / (1 + np.exp(-k * (res["x-"] ** 2 - res["x+"] ** 2))),
                  "y": 1 / (1 + np.exp(-k * (res["y-"] ** 2 - res["y+"] ** 2)))}
    out = np.full((h, w), np.nan)
    out[mask] = z - z.mean()
    return out, w_plus


def sphere_in_front_of_a_camera(h=96, w=128, f=160.0, distance=10.0, radius=2.0):
    """Depth, normals and points of a sphere on the optical axis, seen by a pinhole camera."""
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([cols, rows, np.ones((h, w))], axis=-1) @ np.linalg.inv(K).T
    centre = np.array([0.0, 0.0, distance])
    a, b = np.sum(rays**2, axis=-1), -2 * rays @ centre
    disc = b * b - 4 * a * (centre @ centre - radius**2)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    points_cv = rays * t[..., None]
    normals = (points_cv - centre) / radius * np.array([1.0, -1.0, -1.0])
    mask = (disc > 0) & (normals[..., 2] > 0.5)
    return K, points_cv[..., 2], normals, mask, points_cv * np.array([1.0, -1.0, -1.0])
