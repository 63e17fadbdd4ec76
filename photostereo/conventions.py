"""The one camera frame of photostereo, its conversions, and the shape checks.

Frame (stated once here and in the README; every reader converts into it and
every writer out of it):

* Orthographic camera, view vector ``v = (0, 0, 1)``.
* Camera frame: x to the right, **y up**, z toward the camera.
* Arrays are indexed ``[row, col]`` with row 0 at the top, so +x is +col and
  +y is -row.
* Light directions are unit vectors from the surface toward the light.
* Normals are unit vectors pointing out of the surface, ``n_z > 0`` where seen.
* Heights ``z(x, y)`` are in pixel units along +z (toward the camera); the surface
  gradient is ``p = dz/dx = -n_x / n_z``, ``q = dz/dy = -n_y / n_z``.
* Oren-Nayar ``sigma`` is in radians; Fujii / EON roughness ``r`` is in [0, 1].

DiLiGenT uses exactly this frame.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from photostereo.errors import PhotostereoError

VIEW = np.array([0.0, 0.0, 1.0])
"""(3,) float64: the orthographic view vector, from the surface toward the camera."""

BT601_WEIGHTS = np.array([0.2989, 0.5870, 0.1140])
"""(3,) float64: MATLAB ``rgb2gray`` weights, used by the official DiLiGenT baseline."""


def check_array(
    name: str,
    array,
    shape: Sequence[int | str | None],
    *,
    dtype_kind: str | None = None,
    finite: bool = False,
    dims: dict | None = None,
) -> np.ndarray:
    """Check an array's shape (and optionally kind and finiteness); return it as ndarray.

    Parameters
    ----------
    name : str
        The parameter's name, used in the error message.
    array : array_like
        The value to check.
    shape : sequence of int, str or None
        Expected shape. An int must match exactly, ``None`` matches anything, and a
        string is a named dimension that must agree wherever it appears (and with
        ``dims`` when given), e.g. ``("K", 3)``.
    dtype_kind : str, optional
        Allowed ``numpy.dtype.kind`` characters, e.g. ``"fiu"``, ``"b"``.
    finite : bool
        Reject NaN and infinite values.
    dims : dict, optional
        Named dimensions that are already known; updated in place with new ones.

    Returns
    -------
    array : ndarray

    Raises
    ------
    PhotostereoError
        Naming ``name`` and what is wrong.
    """
    arr = np.asarray(array)
    if arr.ndim != len(shape):
        raise PhotostereoError(
            f"{name}: expected {len(shape)} dimensions {tuple(shape)}, got shape {arr.shape}"
        )
    known = {} if dims is None else dims
    for axis, (want, got) in enumerate(zip(shape, arr.shape)):
        if want is None:
            continue
        if isinstance(want, str):
            if want in known and known[want] != got:
                raise PhotostereoError(
                    f"{name}: dimension {axis} ({want}) is {got}, expected {known[want]}"
                )
            known[want] = got
        elif want != got:
            raise PhotostereoError(f"{name}: dimension {axis} is {got}, expected {want}")
    if dtype_kind is not None and arr.dtype.kind not in dtype_kind:
        raise PhotostereoError(f"{name}: dtype {arr.dtype} is not allowed here")
    if finite and arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
        raise PhotostereoError(f"{name}: contains NaN or infinite values")
    return arr


def normalize(vectors: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """Scale vectors to unit length along ``axis``; zero vectors stay zero."""
    vectors = np.asarray(vectors)
    length = np.linalg.norm(vectors, axis=axis, keepdims=True)
    return vectors / np.maximum(length, eps)


def pixel_to_camera_xy(rows, cols, height: int):
    """Camera-frame (x, y) of pixel centres; ``y = height - 1 - row`` so that y is up.

    Parameters
    ----------
    rows, cols : array_like of int or float
    height : int
        The image height H.

    Returns
    -------
    x, y : ndarray float64
    """
    return np.asarray(cols, dtype=np.float64), (height - 1) - np.asarray(rows, dtype=np.float64)


MAX_HALF_FIELD_OF_VIEW_DEG = 80.0
"""Pinhole camera matrices whose rays through the image corners lie farther than this
from the optical axis are refused: that wide a view is no pinhole lens (a focal length
given in other units than pixels, e.g. 1e-9, would put the rays in the image plane)."""


def check_field_of_view(K: np.ndarray, shape: tuple[int, int], name: str) -> None:
    """Raise unless the rays of a pinhole camera through an (H, W) image's corners stay
    within :data:`MAX_HALF_FIELD_OF_VIEW_DEG` of the optical axis.

    Parameters
    ----------
    K : (3, 3) float
        ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, fx, fy > 0, pixel
        centres at integer ``(col, row)``.
    shape : (H, W)
    name : str
        The matrix or option, for the message.
    """
    h, w = shape
    rows = np.array([-0.5, -0.5, h - 0.5, h - 0.5])
    cols = np.array([-0.5, w - 0.5, -0.5, w - 0.5])
    with np.errstate(over="ignore"):
        y = (rows - K[1, 2]) / K[1, 1]
        x = (cols - K[0, 2] - K[0, 1] * y) / K[0, 0]
        angle = float(np.degrees(np.arctan(np.max(np.hypot(x, y)))))
    if not angle <= MAX_HALF_FIELD_OF_VIEW_DEG:
        reach = float(np.max(np.hypot(cols - K[0, 2], rows - K[1, 2])))
        raise PhotostereoError(
            f"{name}: focal lengths fx={K[0, 0]:.4g}, fy={K[1, 1]:.4g} put the rays through the {w}x{h} image's "
            f"corners {angle:.2f} degrees off the optical axis, more than {MAX_HALF_FIELD_OF_VIEW_DEG:g}; "
            f"focal lengths are in pixels, at least {reach / np.tan(np.radians(MAX_HALF_FIELD_OF_VIEW_DEG)):.3g} here")


def normals_to_gradients(normals: np.ndarray, min_nz: float = 1e-3):
    """Surface gradients of a normal map in the camera frame.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals; NaN allowed.
    min_nz : float
        n_z is clipped below at this value so that grazing normals give large but
        finite slopes.

    Returns
    -------
    p, q : (H, W) float64
        ``p = dz/dx = -n_x/n_z`` (x = col) and ``q = dz/dy = -n_y/n_z`` (y up, so
        ``dz/drow = -q``).
    """
    n = np.asarray(normals, dtype=np.float64)
    nz = np.maximum(n[..., 2], min_nz)
    return -n[..., 0] / nz, -n[..., 1] / nz


def gradients_to_normals(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) float64 from gradients p = dz/dx and q = dz/dy."""
    n = np.stack([-np.asarray(p, float), -np.asarray(q, float), np.ones(np.shape(p))], axis=-1)
    return normalize(n)


def normals_to_rgb16(normals: np.ndarray) -> np.ndarray:
    """Encode unit normals as 16-bit RGB, ``(n * 0.5 + 0.5) * 65535``; NaN becomes 0.

    Parameters
    ----------
    normals : (H, W, 3) float

    Returns
    -------
    rgb : (H, W, 3) uint16
        Channel order R = x, G = y, B = z (convert to BGR only when calling OpenCV).
    """
    n = np.nan_to_num(np.asarray(normals, dtype=np.float64), nan=-1.0)
    return np.round(np.clip(n * 0.5 + 0.5, 0.0, 1.0) * 65535.0).astype(np.uint16)


def rgb16_to_normals(rgb: np.ndarray) -> np.ndarray:
    """Decode :func:`normals_to_rgb16`; returns (H, W, 3) float32 unit normals."""
    n = np.asarray(rgb, dtype=np.float64) / 65535.0 * 2.0 - 1.0
    return normalize(n).astype(np.float32)


def to_grey(images: np.ndarray, clip: bool = True) -> np.ndarray:
    """Grey values by the BT.601 weights of MATLAB ``rgb2gray``.

    Parameters
    ----------
    images : (..., C) float
        C is 1 (returned as is) or 3 (RGB).
    clip : bool
        Clip the result at 1, as ``rgb2gray`` does for float images (the DiLiGenT
        baseline relies on this).

    Returns
    -------
    grey : (...) float32
    """
    images = np.asarray(images)
    if images.shape[-1] == 1:
        grey = images[..., 0].astype(np.float32)
    elif images.shape[-1] == 3:
        grey = np.tensordot(images, BT601_WEIGHTS.astype(np.float32), axes=([-1], [0]))
        grey = grey.astype(np.float32)
    else:
        raise PhotostereoError(f"images: expected 1 or 3 channels, got {images.shape[-1]}")
    if clip:
        np.minimum(grey, 1.0, out=grey)
    return grey
