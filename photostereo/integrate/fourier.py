"""Integration on the mask's bounding box by fast transforms: DCT Poisson and Frankot-Chellappa."""

from __future__ import annotations

import time

import numpy as np

from photostereo.conventions import normals_to_gradients
from photostereo.integrate._common import (
    IntegrationResult, _check_inputs, _grid, _pair_misfits, _pair_targets, _rms, _surface_parts, _to_image,
    height_range,
)

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["poisson_dct", "integrate_dct", "frankot_chellappa", "integrate_fc"]


def _box_gradients(normals, mask, min_nz):
    """The mask's :class:`_Grid`, and gradients on its crop, zero on crop pixels outside the mask."""
    grid = _grid(mask)
    p, q = normals_to_gradients(np.where(mask[..., None], normals, 0.0)[grid.box], min_nz=min_nz)
    return grid, np.where(grid.inside, p, 0.0), np.where(grid.inside, q, 0.0)


def _finish_box(z_box, grid, mask, p, q, method, start, facing_away):
    """Zero mean on the mask, NaN elsewhere; the residual of the mask's pair equations."""
    values = z_box[grid.inside]
    residual = _rms(_pair_misfits(z_box, grid, *_pair_targets(grid, p, q)))
    height = _to_image(values - values.mean(), mask)
    return height, IntegrationResult(
        method=method, iterations=0, residual=residual,
        seconds=time.perf_counter() - start, facing_away=facing_away, height_range=height_range(height),
        **_surface_parts(height),
    )


def poisson_dct(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Least-squares height on a full rectangle by the discrete cosine transform.

    Solves the normal equations of the trapezoid-rule pair equations (module
    docstring) on every pair of the rectangle: a 5-point Poisson equation with
    Neumann boundary, diagonalised by the type-II DCT (Simchony, Chellappa and Shao
    1990). It is therefore the same solution as :func:`integrate_gradients_lsq` on
    a full mask, in O(HW log HW).

    Parameters
    ----------
    p, q : (H, W) float
        ``dz/dx`` and ``dz/dy`` (y up); finite.

    Returns
    -------
    z : (H, W) float64
        Zero mean.

    References
    ----------
    .. [1] Simchony, T., Chellappa, R., & Shao, M. (1990). Direct analytical methods for
           solving Poisson equations in computer vision problems. IEEE Transactions on
           Pattern Analysis and Machine Intelligence, 12(5), 435-446.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.integrate import poisson_dct
    >>> z = poisson_dct(np.full((8, 8), 1.0), np.zeros((8, 8)))  # slope 1 along x
    >>> round(float(z[0, 1] - z[0, 0]), 4), round(float(z.mean()), 4)
    (1.0, 0.0)
    """
    from scipy.fft import dctn, idctn

    h, w = p.shape
    b = np.zeros((h, w))
    along_row = 0.5 * (p[:, :-1] + p[:, 1:])  # z[:, c+1] - z[:, c]
    b[:, 1:] += along_row
    b[:, :-1] -= along_row
    down_column = -0.5 * (q[:-1] + q[1:])  # z[r+1] - z[r]
    b[1:] += down_column
    b[:-1] -= down_column
    eigen = (2.0 - 2.0 * np.cos(np.pi * np.arange(h) / h))[:, None] + (
        2.0 - 2.0 * np.cos(np.pi * np.arange(w) / w)
    )[None, :]
    eigen[0, 0] = 1.0
    spectrum = dctn(b, type=2, norm="ortho", workers=-1) / eigen
    spectrum[0, 0] = 0.0
    return idctn(spectrum, type=2, norm="ortho", workers=-1)


def integrate_dct(
    normals: np.ndarray, mask: np.ndarray, *, min_nz: float = 1e-3
) -> tuple[np.ndarray, IntegrationResult]:
    """DCT Poisson integration (Neumann boundary) on the mask's bounding box.

    Exact least squares for a rectangular mask (the same solution as
    :func:`integrate_lsq`, in milliseconds). For other masks the box pixels
    outside the mask get zero gradient, which flattens the surface there and bends
    it near the mask's boundary: use ``lsq`` for such masks.

    Parameters
    ----------
    normals : (H, W, 3) float
    mask : (H, W) bool
    min_nz : float
        ``n_z`` is clipped below at this value.

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask, zero mean on it.
    result : IntegrationResult

    References
    ----------
    .. [1] Simchony, T., Chellappa, R., & Shao, M. (1990). Direct analytical methods for
           solving Poisson equations in computer vision problems. IEEE Transactions on
           Pattern Analysis and Machine Intelligence, 12(5), 435-446.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> surface = synthetic.bumps((32, 32), count=4, amplitude=3.0, width=5.0)
    >>> def rms_error(height):  # against the true height, both with zero mean
    ...     error = (height - surface.height)[surface.mask]
    ...     return round(float(np.sqrt(np.mean((error - error.mean()) ** 2))), 3)
    >>> from photostereo.integrate import integrate_dct
    >>> height, result = integrate_dct(surface.normals, surface.mask)
    >>> rms_error(height)
    0.004
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask)
    grid, p, q = _box_gradients(normals, mask, min_nz)
    return _finish_box(poisson_dct(p, q), grid, mask, p, q, "dct", start, away)


def frankot_chellappa(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Frankot-Chellappa integration: least squares over periodic surfaces plus a plane.

    In the Fourier domain, ``Z = -i (w_x P + w_r R) / (w_x^2 + w_r^2)`` with
    ``R`` the transform of ``dz/drow = -q`` (Frankot and Chellappa 1988). The mean
    gradient, which no periodic surface has, is returned as a plane; frequencies
    at Nyquist, whose derivative vanishes at the samples, are set to zero.

    Parameters
    ----------
    p, q : (H, W) float
        ``dz/dx`` and ``dz/dy`` (y up); finite.

    Returns
    -------
    z : (H, W) float64
        Zero mean.

    References
    ----------
    .. [1] Frankot, R. T., & Chellappa, R. (1988). A method for enforcing integrability
           in shape from shading algorithms. IEEE Transactions on Pattern Analysis and
           Machine Intelligence, 10(4), 439-451.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.integrate import frankot_chellappa
    >>> cols = np.arange(16)
    >>> p = np.tile(np.cos(2 * np.pi * cols / 16) * 2 * np.pi / 16, (16, 1))  # z = sin(2 pi x / 16)
    >>> z = frankot_chellappa(p, np.zeros((16, 16)))
    >>> round(float(np.abs(z[0] - np.sin(2 * np.pi * cols / 16)).max()), 3)
    0.0
    """
    from scipy.fft import fft2, ifft2

    h, w = p.shape
    wx = 2.0 * np.pi * np.fft.fftfreq(w)[None, :]
    wr = 2.0 * np.pi * np.fft.fftfreq(h)[:, None]
    denominator = wx**2 + wr**2
    denominator[0, 0] = 1.0
    spectrum = -1j * (wx * fft2(p, workers=-1) + wr * fft2(-q, workers=-1)) / denominator
    spectrum[0, 0] = 0.0
    if w % 2 == 0:
        spectrum[:, w // 2] = 0.0
    if h % 2 == 0:
        spectrum[h // 2, :] = 0.0
    z = ifft2(spectrum, workers=-1).real
    rows, cols = np.mgrid[0:h, 0:w]
    plane = p.mean() * cols - q.mean() * rows
    return z + plane - plane.mean()


def integrate_fc(
    normals: np.ndarray, mask: np.ndarray, *, min_nz: float = 1e-3
) -> tuple[np.ndarray, IntegrationResult]:
    """Frankot-Chellappa (FFT, periodic boundary) integration on the mask's bounding box.

    Exact for gradient fields that are periodic over the box, plus a plane (see
    :func:`frankot_chellappa`); a field that is not periodic (its surface does not
    meet itself across opposite edges) is bent near the box's edges. Box pixels
    outside the mask get zero gradient.

    Parameters
    ----------
    normals : (H, W, 3) float
    mask : (H, W) bool
    min_nz : float
        ``n_z`` is clipped below at this value.

    Returns
    -------
    height : (H, W) float32
        NaN outside the mask, zero mean on it.
    result : IntegrationResult

    References
    ----------
    .. [1] Frankot, R. T., & Chellappa, R. (1988). A method for enforcing integrability
           in shape from shading algorithms. IEEE Transactions on Pattern Analysis and
           Machine Intelligence, 10(4), 439-451.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> surface = synthetic.bumps((32, 32), count=4, amplitude=3.0, width=5.0)
    >>> def rms_error(height):  # against the true height, both with zero mean
    ...     error = (height - surface.height)[surface.mask]
    ...     return round(float(np.sqrt(np.mean((error - error.mean()) ** 2))), 3)
    >>> from photostereo.integrate import integrate_fc
    >>> height, result = integrate_fc(surface.normals, surface.mask)
    >>> rms_error(height)
    0.146
    """
    start = time.perf_counter()
    normals, mask, away = _check_inputs(normals, mask)
    grid, p, q = _box_gradients(normals, mask, min_nz)
    return _finish_box(frankot_chellappa(p, q), grid, mask, p, q, "fc", start, away)
