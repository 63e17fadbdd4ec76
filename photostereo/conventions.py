"""The one camera frame of photostereo, its conversions, the light rule, and the argument checks.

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

import inspect
import os
import warnings
from typing import Sequence, get_args

import numpy as np

from photostereo.errors import PhotostereoError, PhotostereoWarning

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "FRAME", "PINHOLE_HEIGHTS", "pinhole_heights", "VIEW", "BT601_WEIGHTS", "MAD_TO_SD", "UNIT_TOLERANCE", "check_array", "shown",
    "check_type", "check_option", "check_int", "check_number", "check_numbers", "check_path", "check_keywords",
    "check_light_directions", "normalize", "pixel_to_camera_xy", "check_field_of_view",
    "normals_to_gradients", "gradients_to_normals", "normals_to_rgb16", "rgb16_to_normals",
    "to_grey"
]


FRAME = ("orthographic camera, view vector v = (0, 0, 1); x to the right, y up, z toward the camera; "
         "arrays [row, col] with row 0 at the top (+x = +col, +y = -row); lights are unit vectors from the "
         "surface toward the light; normals unit and outward; heights in pixels along +z")
"""The frame in one line, as ``report.json`` states it."""

def pinhole_heights(mean_depth_key: str = "integration.extras.mean_depth") -> str:
    """What :data:`FRAME` adds in a ``report.json`` whose height was integrated under a pinhole camera.

    Parameters
    ----------
    mean_depth_key : str
        Where that report holds the mean depth, the height's unit (``reconstruct``'s
        report under ``integration.extras``, ``integrate``'s at the top).

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> from photostereo.conventions import pinhole_heights
    >>> pinhole_heights("mean_depth").split("units of ")[1][:27]
    'the mean depth (mean_depth)'
    """
    return ("with a camera matrix K (a pinhole camera), the height is the camera-frame z of the points "
            "back-projected through K, the camera at the origin and the surface at z < 0, in the units of "
            f"the mean depth ({mean_depth_key}), and the mesh vertices are those points")


PINHOLE_HEIGHTS = pinhole_heights()
"""``reconstruct``'s :func:`pinhole_heights`."""

VIEW = np.array([0.0, 0.0, 1.0])
"""(3,) float64: the orthographic view vector, from the surface toward the camera."""

BT601_WEIGHTS = np.array([0.2989, 0.5870, 0.1140])
"""(3,) float64: MATLAB ``rgb2gray`` weights, used by the official DiLiGenT baseline."""

MAD_TO_SD = 1.4826
"""The standard deviation of normal residuals per median absolute value (1 / Phi^-1(3/4)
to four places): every robust scale of the package, ``MAD_TO_SD * median |r|``."""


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

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_array
    >>> from photostereo.errors import PhotostereoError
    >>> check_array("lights", [[0.0, 0.0, 1.0]], ("K", 3)).shape
    (1, 3)
    >>> try:
    ...     check_array("lights", [[0.0, 1.0]], ("K", 3))
    ... except PhotostereoError as error:
    ...     print(error)
    lights: dimension 1 is 2, expected 3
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
    if finite and arr.size and not _all_finite(arr):
        raise PhotostereoError(f"{name}: contains NaN or infinite values")
    return arr


def _all_finite(arr: np.ndarray) -> bool:
    # min and max propagate NaN and show infinities without an (array-sized) mask:
    # an ImageStack checks gigabytes of images this way.
    if arr.dtype.kind == "f":
        return bool(np.isfinite(arr.min()) and np.isfinite(arr.max()))
    return arr.dtype.kind != "c" or bool(np.all(np.isfinite(arr)))


def shown(value) -> str:
    """A value as an error message shows it: one short line (an array by its shape and dtype).

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.conventions import shown
    >>> shown(np.zeros((2, 3), np.float32)), shown("a" * 100)[-5:]
    ('an array of shape (2, 3) (float32)', 'a str')
    """
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} ({value.dtype})"
    text = " ".join(repr(value).split())
    return text if len(text) <= 60 else f"a {type(value).__name__}"


def check_type(name: str, value, types, expected: str, *, optional: bool = False):
    """Check that ``value`` is an instance of ``types`` (or None, when ``optional``); return it.

    Parameters
    ----------
    name : str
        The parameter's name, used in the error message.
    value : object
    types : type or tuple of types
    expected : str
        What the message says was expected, e.g. ``"an ImageStack"``.
    optional : bool
        Accept None.

    Raises
    ------
    PhotostereoError
        ``"<name>: expected <expected>, got <value>"``.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_type
    >>> from photostereo.errors import PhotostereoError
    >>> try:
    ...     check_type("stack", 3, dict, "a dict")
    ... except PhotostereoError as error:
    ...     print(error)
    stack: expected a dict, got 3
    """
    if (value is None and optional) or isinstance(value, types):
        return value
    raise PhotostereoError(f"{name}: expected {expected}, got {shown(value)}")


def check_option(name: str, value, choices: Sequence[str]) -> str:
    """Check that ``value`` is one of the strings ``choices``; return it.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_option
    >>> from photostereo.errors import PhotostereoError
    >>> try:
    ...     check_option("method", "fft", ("lsq", "dct"))
    ... except PhotostereoError as error:
    ...     print(error)
    method: 'fft' is not one of lsq, dct
    """
    if not (isinstance(value, str) and value in choices):
        raise PhotostereoError(f"{name}: {shown(value)} is not one of {', '.join(choices)}")
    return value


def check_int(name: str, value, minimum: int | None = None, *, optional: bool = False) -> int | None:
    """Check that ``value`` is an integer (not a bool), at least ``minimum``; return it as int.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_int
    >>> from photostereo.errors import PhotostereoError
    >>> check_int("tile_pixels", 64, 1)
    64
    >>> try:
    ...     check_int("tile_pixels", 1.5, 1)
    ... except PhotostereoError as error:
    ...     print(error)
    tile_pixels: expected an integer, got 1.5
    """
    if value is None and optional:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise PhotostereoError(f"{name}: expected an integer, got {shown(value)}")
    if minimum is not None and value < minimum:
        raise PhotostereoError(f"{name}: must be at least {minimum}, got {value}")
    return int(value)


def check_number(name: str, value, *, optional: bool = False) -> float | None:
    """Check that ``value`` is a finite real number (not a bool); return it as float.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_number
    >>> from photostereo.errors import PhotostereoError
    >>> check_number("exposure", 2)
    2.0
    >>> try:
    ...     check_number("exposure", [1.0, 2.0])
    ... except PhotostereoError as error:
    ...     print(error)
    exposure: expected a number, got [1.0, 2.0]
    """
    if value is None and optional:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PhotostereoError(f"{name}: expected a number, got {shown(value)}")
    if not np.isfinite(value):
        raise PhotostereoError(f"{name}: must be finite, got {value}")
    return float(value)


def check_numbers(name: str, value) -> np.ndarray:
    """``value`` as a float64 array; an error naming ``name`` when it holds anything but numbers.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_numbers
    >>> from photostereo.errors import PhotostereoError
    >>> check_numbers("weights", [1, 2]).dtype.name
    'float64'
    >>> try:
    ...     check_numbers("weights", ["a", 2])
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    weights: expected numbers, got ['a', 2]
    """
    try:
        arr = np.asarray(value)
    except ValueError:  # ragged nested sequences
        arr = None
    if arr is None or arr.dtype.kind not in "fiu":
        raise PhotostereoError(f"{name}: expected numbers, got {shown(value)}")
    return arr.astype(np.float64, copy=False)


def check_path(name: str, value, *, optional: bool = False):
    """Check that ``value`` is a path (str or os.PathLike), or None when ``optional``; return it.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_path
    >>> from photostereo.errors import PhotostereoError
    >>> check_path("outdir", "out")
    'out'
    >>> try:
    ...     check_path("outdir", 3)
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    outdir: expected a path (str or pathlib.Path), got 3
    """
    return check_type(name, value, (str, os.PathLike), "a path (str or pathlib.Path)", optional=optional)


def check_keywords(options: dict, function, what: str) -> dict:
    """Check keyword options against the keyword-only parameters of ``function``.

    Names it does not take are errors, and so are values of the wrong type for a
    parameter annotated ``int`` or ``float`` (optionally ``| None``); other values
    are left to ``function``.

    Parameters
    ----------
    options : dict
        Keyword arguments meant for ``function``.
    function : callable
    what : str
        What takes them, for the message (e.g. ``"method 'dct'"``).

    Returns
    -------
    options : dict

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_keywords
    >>> from photostereo.errors import PhotostereoError
    >>> def solve(normals, *, rtol: float = 1e-6, maxiter: int | None = None): ...
    >>> check_keywords({"rtol": 1e-8}, solve, "method 'lsq'")
    {'rtol': 1e-08}
    >>> try:
    ...     check_keywords({"k": 2}, solve, "method 'lsq'")
    ... except PhotostereoError as error:
    ...     print(error)
    k: not an option of method 'lsq' (its options: maxiter, rtol)
    """
    parameters = {p.name: _annotation_names(p.annotation)
                  for p in inspect.signature(function).parameters.values() if p.kind is p.KEYWORD_ONLY}
    for key, value in options.items():
        if key not in parameters:
            accepted = ", ".join(sorted(parameters)) or "none"
            raise PhotostereoError(f"{key}: not an option of {what} (its options: {accepted})")
        optional = bool(parameters[key] & {"None", "NoneType"})
        kinds = parameters[key] - {"None", "NoneType"}
        if kinds == {"int"}:
            check_int(key, value, optional=optional)
        elif kinds == {"float"}:
            check_number(key, value, optional=optional)
    return options


def _annotation_names(annotation) -> set[str]:
    """The type names of an annotation, ``"int | None"`` -> {"int", "None"}, without evaluating it
    (names imported only for type checking stay names)."""
    if isinstance(annotation, str):
        return {part.strip() for part in annotation.split("|")}
    return {getattr(part, "__name__", str(part)) for part in get_args(annotation) or (annotation,)}


UNIT_TOLERANCE = 1e-3
"""Light vectors whose length is off 1 by more than this are not unit: a reader
normalises them with a warning, an :class:`~photostereo.stack.ImageStack` refuses them.
The integrators normalise the normals so far from unit length (:mod:`photostereo.integrate`)."""


def _length_words(length: float) -> str:
    return f"{length:.4g}" if np.isfinite(length) else f"above {np.finfo(np.float64).max:.3g}"


def check_light_directions(name: str, directions, *, normalise: bool = False) -> np.ndarray:
    """Check (K, 3) light directions: finite, non-zero, above the horizon, unit length.

    The one rule for lights, shared by the readers (``normalise=True``) and
    :class:`~photostereo.stack.ImageStack` (``normalise=False``).

    Parameters
    ----------
    name : str
        The file or parameter, for the message.
    directions : (K, 3) array_like of float
        From the surface toward each light.
    normalise : bool
        Scale vectors whose length is off 1 by more than :data:`UNIT_TOLERANCE` to
        unit length with a :class:`~photostereo.errors.PhotostereoWarning`; when
        False they are an error (a light scaled by 10 would scale the albedo by 0.1).

    Returns
    -------
    unit : (K, 3) float64
        Unit vectors with z > 0.

    Raises
    ------
    PhotostereoError
        Wrong shape, NaN or infinite components, zero length, z <= 0 (at or
        below the horizon), or (``normalise=False``) not unit length.

    References
    ----------
    .. [1] The camera frame and shapes of the README, section "Notation and conventions".
    .. [2] The error convention of the README, section "Python API" (one-line messages
           naming the argument).

    Examples
    --------
    >>> from photostereo.conventions import check_light_directions
    >>> from photostereo.errors import PhotostereoError
    >>> try:
    ...     check_light_directions("lights.txt", [[0.0, 0.6, -0.8]])
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    lights.txt: light 1 points below the horizon (z <= 0)
    """
    directions = check_numbers(name, directions)
    if directions.ndim != 2 or directions.shape[1] != 3:
        raise PhotostereoError(f"{name}: expected one x y z direction per row, got shape {directions.shape}")
    if not np.all(np.isfinite(directions)):
        bad = int(np.flatnonzero(~np.isfinite(directions).all(axis=1))[0])
        raise PhotostereoError(f"{name}: light {bad + 1} has NaN or infinite components")
    # Scaled by the largest component first, so that the norm of a huge vector
    # (1e200 components) does not overflow and read as a zero or downward direction.
    largest = np.max(np.abs(directions), axis=1)
    relative = np.linalg.norm(directions / np.where(largest > 0, largest, 1.0)[:, None], axis=1)
    with np.errstate(over="ignore"):
        length = largest * relative
    if np.any(length < 1e-8):
        raise PhotostereoError(f"{name}: light {int(np.argmin(length)) + 1} has zero length")
    unit = directions / largest[:, None] / relative[:, None]
    below = np.flatnonzero(unit[:, 2] <= 0)
    if below.size:
        raise PhotostereoError(f"{name}: light {below[0] + 1} points below the horizon (z <= 0)")
    off = np.abs(length - 1.0)
    if np.any(off > UNIT_TOLERANCE):
        worst = int(np.argmax(off))
        words = (f"{int((off > UNIT_TOLERANCE).sum())} light vector(s) are not unit length "
                 f"(light {worst + 1} has length {_length_words(length[worst])})")
        if not normalise:
            raise PhotostereoError(f"{name}: {words}; give unit vectors (light intensities go in light_intensities)")
        warnings.warn(f"{name}: {words}; normalised", PhotostereoWarning, stacklevel=3)
    return unit


def normalize(vectors: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """Scale vectors to unit length along ``axis``; zero vectors stay zero.

    References
    ----------
    .. [1] The camera frame and shapes of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.conventions import normalize
    >>> normalize(np.array([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0]])).tolist()
    [[0.6, 0.0, 0.8], [0.0, 0.0, 0.0]]
    """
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

    References
    ----------
    .. [1] The camera frame and shapes of the README, section "Notation and conventions".

    Examples
    --------
    >>> from photostereo.conventions import pixel_to_camera_xy
    >>> x, y = pixel_to_camera_xy([0, 9], [0, 4], height=10)  # the top-left and a bottom pixel
    >>> x.tolist(), y.tolist()
    ([0.0, 4.0], [9.0, 0.0])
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

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.conventions import check_field_of_view
    >>> from photostereo.errors import PhotostereoError
    >>> check_field_of_view(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), (480, 640), "K")
    >>> try:
    ...     check_field_of_view(np.array([[1.0, 0, 320], [0, 1.0, 240], [0, 0, 1]]), (480, 640), "K")
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    K: focal lengths fx=1, fy=1 put the rays through the 640x480 image's corners 89.86 degrees off ...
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

    References
    ----------
    .. [1] The camera frame and shapes of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.conventions import normals_to_gradients
    >>> p, q = normals_to_gradients(np.array([[[-0.6, 0.0, 0.8]]]))  # a plane rising toward +x
    >>> round(float(p[0, 0]), 4), float(q[0, 0]) + 0.0
    (0.75, 0.0)
    """
    n = np.asarray(normals, dtype=np.float64)
    nz = np.maximum(n[..., 2], min_nz)
    return -n[..., 0] / nz, -n[..., 1] / nz


def gradients_to_normals(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) float64 from gradients p = dz/dx and q = dz/dy.

    References
    ----------
    .. [1] The camera frame and shapes of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.conventions import gradients_to_normals
    >>> (gradients_to_normals(np.array([[0.75]]), np.array([[0.0]]))[0, 0].round(4) + 0.0).tolist()
    [-0.6, 0.0, 0.8]
    """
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

    References
    ----------
    .. [1] The 16-bit normal-map PNG of DiLiGenT's ``Normal_gt.png`` convention, ``(n +
           1) / 2``.
    .. [2] The camera frame and shapes of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.conventions import normals_to_rgb16
    >>> normals_to_rgb16(np.array([[[0.0, 0.0, 1.0], [np.nan, np.nan, np.nan]]])).tolist()
    [[[32768, 32768, 65535], [0, 0, 0]]]
    """
    n = np.nan_to_num(np.asarray(normals, dtype=np.float64), nan=-1.0)
    return np.round(np.clip(n * 0.5 + 0.5, 0.0, 1.0) * 65535.0).astype(np.uint16)


def rgb16_to_normals(rgb: np.ndarray) -> np.ndarray:
    """Decode :func:`normals_to_rgb16`; returns (H, W, 3) float32 unit normals.

    References
    ----------
    .. [1] The 16-bit normal-map PNG of DiLiGenT's ``Normal_gt.png`` convention, ``(n +
           1) / 2``.
    .. [2] The camera frame and shapes of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.conventions import normals_to_rgb16, rgb16_to_normals
    >>> normal = np.array([[[0.6, 0.0, 0.8]]])
    >>> rgb16_to_normals(normals_to_rgb16(normal))[0, 0].astype(float).round(4).tolist()
    [0.6, 0.0, 0.8]
    """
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

    References
    ----------
    .. [1] ITU-R Recommendation BT.601, Studio encoding parameters of digital television
           (luma weights).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.conventions import to_grey
    >>> grey = to_grey(np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]))
    >>> grey.astype(float).round(4).tolist()
    [0.2989, 0.9999, 1.0]
    """
    images = np.asarray(images)
    if images.shape[-1] == 1:
        grey = images[..., 0].astype(np.float32)
    elif images.shape[-1] == 3:
        grey = np.tensordot(images, BT601_WEIGHTS.astype(np.float32), axes=([-1], [0]))
        grey = grey.astype(np.float32, copy=False)  # tensordot of float32 is float32 already: no copy
    else:
        raise PhotostereoError(f"images: expected 1 or 3 channels, got {images.shape[-1]}")
    if clip:
        np.minimum(grey, 1.0, out=grey)
    return grey
