"""The file side of calibration: reading sphere image sets, writing OUTDIR, drawing the overlay.

Everything that touches files or draws lives here; the compute modules
(:mod:`.sphere`, :mod:`.chrome`, :mod:`.matte`, :mod:`.calibrate`) take arrays.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.io import (
    check_same_format, check_srgb, find_folder_mask, full_scale, list_folder_images, raw_flags, read_images,
    number_table, read_mask, read_text, read_uw_listing, srgb_to_linear, warn_image_headers, white_level,
    write_image, write_json,
)
from photostereo.labels import least_overlapping

from .calibrate import Calibration
from .sphere import Sphere

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["list_images", "read_sphere_images", "read_camera", "draw_overlay", "write_calibration"]


FORMAT_VERSION = 1


@dataclass
class SphereImages:
    """A calibration sphere's images as read from disk.

    Attributes
    ----------
    images : (K, H, W, C) float32
        Raw values over full scale (255, 65535, or 1 for float files), linearised
        when they were read as sRGB.
    saturated : (K, H, W) bool
        Any channel at the white level (never in float files: :func:`~photostereo.io.raw_flags`).
    mask : (H, W) bool or None
    names : list of str
        The image paths.
    source : str
        The folder or listing given.
    mask_path : str or None
    dtype : str
        The files' pixel type.
    white_level : float or None
        The raw value from which a pixel counts as saturated: full scale, or a 16-bit
        file's sensor full scale below it (:func:`~photostereo.io.white_level`); None
        for float files.
    srgb : bool
        The 8- or 16-bit images were sRGB-encoded and are linearised.
    """

    images: np.ndarray
    saturated: np.ndarray
    mask: np.ndarray | None
    names: list
    source: str
    mask_path: str | None
    dtype: str
    white_level: float | None = None
    srgb: bool = False


def list_images(path) -> tuple[list[Path], Path | None]:
    """The image paths and mask path of a folder or a UW listing.

    A folder's images are those in ``filenames.txt`` order when it exists, else
    every image file sorted by name except masks; its mask is a stack folder's
    (:func:`~photostereo.io.find_folder_mask`): the first of ``mask.png``,
    ``mask.tif``, ... present, else the one image whose stem names a mask
    (``chrome_mask.png``, ``chrome.mask.tga``).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    paths : list of Path
    mask : Path or None

    References
    ----------
    .. [1] The calibration files of the README, section "Using it" (``photostereo
           calibrate``).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo.calibration.files import list_images
    >>> from photostereo.io import write_image
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     for name in ("img_2.png", "img_10.png", "mask.png"):
    ...         write_image(Path(folder) / name, np.zeros((4, 4), np.uint8))
    ...     paths, mask = list_images(folder)
    ...     print([p.name for p in paths], mask.name)
    ['img_2.png', 'img_10.png'] mask.png
    """
    path = Path(path)
    if not path.exists():
        raise PhotostereoError(f"{path}: no such file or folder")
    if not path.is_dir():
        if path.suffix.lower() != ".txt":
            raise PhotostereoError(f"{path}: expected a folder of images or a UW listing (.txt)")
        return read_uw_listing(path)
    mask = find_folder_mask(path)  # as a stack's folder: mask.png first, else one *_mask or *.mask file
    return list_folder_images(path, mask), mask


def read_sphere_images(path, srgb: bool = False) -> SphereImages:
    """Read a calibration sphere's images (and mask) from a folder or UW listing.

    ``srgb`` says that 8- or 16-bit images are sRGB-encoded, as ``reconstruct --srgb`` reads
    an object's: they are linearised (the flags stay on the raw values). Read as
    linear, such a matte sphere's intensities are pulled toward their mean (lights of
    0.4 to 1 came out 0.80 to 1.18 times their mean, not 0.57 to 1.43: 40% off).

    References
    ----------
    .. [1] The calibration files of the README, section "Using it" (``photostereo
           calibrate``).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo.calibration.files import read_sphere_images
    >>> from photostereo.io import write_image
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     for k in range(3):
    ...         write_image(Path(folder) / f"chrome_{k}.png", np.full((4, 5), 60 * k, np.uint8))
    ...     chrome = read_sphere_images(folder)
    ...     print(chrome.images.shape, chrome.mask)
    (3, 4, 5, 1) None
    """
    paths, mask_path = list_images(path)
    warn_image_headers(paths, mask_path, srgb)
    raw = read_images(paths)
    first = raw[0]
    check_srgb(first.dtype, srgb, str(paths[0]))
    for p, img in zip(paths, raw):
        check_same_format(str(p), img, str(paths[0]), first)
    stacked = np.stack(raw)
    scale = full_scale(first.dtype)
    # A 16-bit file of a 12-bit sensor clips at 4095: full scale alone would leave its
    # clipped highlights and matte pixels unflagged (intensities 4.1% off on a test sphere).
    white = None if first.dtype.kind == "f" else white_level(int(stacked.max()), first.dtype)
    saturated, _ = raw_flags(stacked, white=white)
    if white is not None and white < scale:
        warnings.warn(f"{path}: 16-bit values top out at {white:g}, a sensor's full scale below 65535: read as "
                      f"clipped there ({int(saturated.sum())} pixels of {saturated.size} flagged saturated)",
                      PhotostereoWarning, stacklevel=2)
    images = stacked.astype(np.float32) / np.float32(scale)
    if srgb:
        images = srgb_to_linear(images)
    mask = read_mask(mask_path, first.shape[:2]) if mask_path is not None else None
    return SphereImages(images=images, saturated=saturated, mask=mask, names=[str(p) for p in paths],
                        source=str(path), mask_path=str(mask_path) if mask_path else None,
                        dtype=str(first.dtype), white_level=white, srgb=srgb)


def read_camera(path) -> np.ndarray:
    """A 3x3 camera matrix from a text file (one row a line, spaces or commas).

    References
    ----------
    .. [1] Hartley, R., & Zisserman, A. (2004). Multiple View Geometry in Computer Vision
           (2nd ed.), Cambridge University Press: the pinhole camera matrix K.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from photostereo.calibration.files import read_camera
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = Path(folder) / "K.txt"
    ...     _ = path.write_text("500 0 320\\n0 500 240\\n0 0 1\\n")
    ...     print(read_camera(path).tolist())
    [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]
    """
    from .sphere import check_camera

    path = Path(path)
    text = read_text(path, "camera matrix file")
    try:
        rows = [(number, ln.replace(",", " ").split()) for number, ln in enumerate(text.splitlines(), 1)
                if ln.strip() and not ln.lstrip().startswith("#")]
        matrix = number_table(rows)
    except ValueError as exc:
        raise PhotostereoError(f"{path}: cannot parse the camera matrix ({exc})") from None
    if matrix.shape != (3, 3):
        raise PhotostereoError(f"{path}: expected 3 rows of 3 numbers, got shape {matrix.shape}")
    try:
        return check_camera(matrix)
    except PhotostereoError as exc:
        raise PhotostereoError(f"{path}: {exc}") from None


# ------------------------------------------------------------------------ report


def calibration_report(cal: Calibration, chrome: SphereImages, matte: SphereImages | None,
                       focal_fit=None) -> dict:
    """The content of ``calibration.json`` (``focal_fit``: a :class:`~.calibrate.FocalFit`, or None)."""
    lights = []
    for k, hl in enumerate(cal.chrome.highlights):
        entry = {"index": k + 1, "image": chrome.names[k], **hl.as_dict()}
        entry["chrome_direction"] = entry.pop("direction")
        entry["direction"] = [float(v) for v in cal.directions[k]]
        entry["residual_deg"] = entry.pop("spread_deg")
        if cal.matte is not None:
            entry["intensity"] = [float(v) for v in cal.intensities[k]]
            entry["matte_image"] = matte.names[k]
            entry["matte_residual"] = float(cal.matte.residual[k])
            entry["matte_pixels"] = int(cal.matte.num_pixels[k])
            if "direction_change_deg" in cal.matte.info:
                entry["matte_direction_change_deg"] = cal.matte.info["direction_change_deg"][k]
        lights.append(entry)
    report = {
        "format_version": FORMAT_VERSION,
        "frame": "camera: x right, y up, z toward the camera; directions point from the surface "
                 "toward the light",
        "projection": "orthographic, view (0, 0, 1)" if cal.chrome.info.get("camera") is None
                      else "perspective",
        "camera": cal.chrome.info.get("camera"),
        "fields": {
            "direction": "the light direction written to light_directions.txt",
            "chrome_direction": "the direction from the chrome highlight alone",
            "highlight_row/col": "intensity-weighted centroid of the highlight, pixels (row 0 at the top)",
            "blob_area": "highlight pixels above the blob level",
            "residual_deg": "weighted RMS angle of the highlight pixels' reflected directions "
                            "about the light direction (the light's apparent size)",
            "elongation": "length over width of the highlight on the sky (about 1 for a round light)",
            "matte_residual": "RMS residual of the matte fit over its mean brightness",
            "white_level": "the raw value from which a pixel counts as saturated (null for float files)",
            "srgb": "the 8- or 16-bit images were read as sRGB-encoded and linearised (--srgb)",
            "focal_length_fit": "with --focal-length auto: the focal length fitted on the matte sphere, in "
                                "pixels (focal_px null: the orthographic model kept); null otherwise",
        },
        "num_lights": int(len(cal.directions)),
        "chrome": {"source": chrome.source, "mask": chrome.mask_path, "dtype": chrome.dtype,
                   "white_level": chrome.white_level, "srgb": chrome.srgb, "sphere": cal.chrome.sphere.as_dict(),
                   "options": cal.chrome.info.get("options")},
        "matte": None,
        "lights": lights,
    }
    if cal.matte is not None:
        report["matte"] = {"source": matte.source, "mask": matte.mask_path, "dtype": matte.dtype,
                           "white_level": matte.white_level, "srgb": matte.srgb, "sphere": cal.matte_sphere.as_dict(),
                           **cal.matte.info}
    report["focal_length_fit"] = None if focal_fit is None else focal_fit.as_dict()
    return report


# ----------------------------------------------------------------------- drawing


def draw_overlay(maximum: np.ndarray, sphere: Sphere, positions: np.ndarray | None = None) -> np.ndarray:
    """The fitted circle and numbered highlights over the images' maximum.

    The maximum is shown with a 1/2.2 display gamma so that a dark chrome
    sphere stays visible; small images are enlarged by a whole factor.

    Parameters
    ----------
    maximum : (H, W, C) float
        Fraction of full scale, C = 1 or 3.
    sphere : Sphere
    positions : (K, 2) float, optional
        Highlight ``(row, col)`` positions, numbered 1..K.

    Returns
    -------
    overlay : (H * s, W * s, 3) uint8
        RGB.

    References
    ----------
    .. [1] The calibration files of the README, section "Using it" (``photostereo
           calibrate``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> from photostereo.calibration.files import draw_overlay
    >>> overlay = draw_overlay(np.where(mask, 0.5, 0.0)[..., None], sphere_from_mask(mask))
    >>> overlay.dtype.name, overlay.shape[2], overlay.shape[0] >= 64
    ('uint8', 3, True)
    """
    import cv2

    h, w = maximum.shape[:2]
    factor = int(min(8, max(1, np.ceil(640 / max(h, w)))))
    display = np.clip(np.asarray(maximum, dtype=np.float64), 0, 1) ** (1 / 2.2)
    if display.shape[2] == 1:
        display = np.repeat(display, 3, axis=2)
    img = np.round(display * 255).astype(np.uint8)
    img = np.ascontiguousarray(np.repeat(np.repeat(img, factor, axis=0), factor, axis=1))
    shift = 4
    one = 1 << shift

    def point(row, col):
        # Pixel centre (row, col) in the enlarged image, fixed point.
        return (int(round((col * factor + (factor - 1) / 2) * one)),
                int(round((row * factor + (factor - 1) / 2) * one)))

    thick = max(1, factor // 2)
    cv2.circle(img, point(*sphere.centre), int(round(sphere.radius * factor * one)), (0, 255, 0), thick,
               cv2.LINE_AA, shift)
    cv2.drawMarker(img, tuple(v >> shift for v in point(*sphere.centre)), (0, 255, 0), cv2.MARKER_CROSS,
                   6 * factor, thick)
    if positions is not None:
        scale = 0.35 + 0.1 * factor
        centres = [tuple(v >> shift for v in point(row, col)) for row, col in np.asarray(positions, np.float64)]
        for (x, y) in centres:
            cv2.circle(img, (x << shift, y << shift), 3 * factor * one, (255, 40, 40), thick, cv2.LINE_AA, shift)
        boxes = [(x - 3 * factor, y - 3 * factor, x + 3 * factor, y + 3 * factor) for x, y in centres]
        for k, (x, y) in enumerate(centres):
            label = str(k + 1)
            (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thick + 2)
            org = _label_origin(x, y, tw, th, 4 * factor, boxes, img.shape)
            boxes.append((org[0], org[1] - th, org[0] + tw, org[1]))
            cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
            cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 80), thick, cv2.LINE_AA)
    return img


def _label_origin(x: int, y: int, width: int, height: int, gap: int, taken: list, shape) -> tuple[int, int]:
    """Where a label of this size goes beside the marker at (x, y): the first of eight
    places around it whose box overlaps no box in ``taken`` (else the least-overlapping)."""
    origins = []
    for dx, dy in ((1, -1), (1, 1), (-1, -1), (-1, 1), (1, 0), (-1, 0), (0, -1), (0, 1)):
        left = x + gap if dx > 0 else (x - gap - width if dx < 0 else x - width // 2)
        bottom = y - gap if dy < 0 else (y + gap + height if dy > 0 else y + height // 2)
        origins.append((int(np.clip(left, 0, shape[1] - width)), int(np.clip(bottom, height, shape[0] - 1))))
    boxes = [(left, bottom - height, left + width, bottom) for left, bottom in origins]
    return origins[least_overlapping(boxes, taken)]


# ----------------------------------------------------------------------- writing


def write_calibration(folder, cal: Calibration, chrome: SphereImages, matte: SphereImages | None = None,
                      focal_fit=None) -> list[str]:
    """Write the calibration files into ``folder``.

    ``light_directions.txt`` (one ``x y z`` a row), ``light_intensities.txt``
    (with a matte sphere: one ``r g b`` or ``v`` a row), ``calibration.json``,
    ``calibration.png`` (chrome circle and highlights) and, with a matte
    sphere, ``calibration_matte.png``. ``folder`` is meant to be the temporary
    folder of :func:`photostereo.outdir.atomic_directory`, which moves it into
    place once complete. ``focal_fit`` (a :class:`~.calibrate.FocalFit`) goes into
    ``calibration.json`` when the focal length was fitted.

    Returns
    -------
    files : list of str
        The names written.

    References
    ----------
    .. [1] The calibration files of the README, section "Using it" (``photostereo
           calibrate``).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.calibration import sphere_from_mask
    >>> rows, cols = np.mgrid[0:64, 0:64]
    >>> x, y = (cols - 31.5) / 25.0, (31.5 - rows) / 25.0  # a sphere of radius 25 px, y up
    >>> mask = x ** 2 + y ** 2 < 1
    >>> normals = np.dstack([x, y, np.sqrt(np.clip(1 - x ** 2 - y ** 2, 0, None))])
    >>> lights = np.array([[0.5, 0.0, 0.75 ** 0.5], [0.0, -0.5, 0.75 ** 0.5]])
    >>> halves = (lights + [0, 0, 1]) / np.linalg.norm(lights + [0, 0, 1], axis=1)[:, None]
    >>> images = np.where(mask, 0.1 + 0.9 * np.exp(-300 * (1 - np.einsum("hwc,kc->khw", normals, halves))), 0.0)
    >>> images, saturated = images[..., None], np.zeros(images.shape, bool)  # a highlight where n = half vector
    >>> import tempfile
    >>> from pathlib import Path
    >>> from photostereo.calibration import calibrate
    >>> from photostereo.calibration.files import read_sphere_images, write_calibration
    >>> from photostereo.io import write_image
    >>> calibration = calibrate(images, saturated, mask)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     for k, image in enumerate(images):
    ...         write_image(Path(folder) / f"chrome_{k}.png", (image[..., 0] * 255).astype(np.uint8))
    ...     chrome = read_sphere_images(folder)
    ...     (Path(folder) / "out").mkdir()
    ...     print(sorted(write_calibration(Path(folder) / "out", calibration, chrome)))
    ['calibration.json', 'calibration.png', 'light_directions.txt']
    """
    folder = Path(folder)
    files = []
    np.savetxt(folder / "light_directions.txt", cal.directions, fmt="%.8f")
    files.append("light_directions.txt")
    if cal.intensities is not None:
        np.savetxt(folder / "light_intensities.txt", cal.intensities, fmt="%.8f")
        files.append("light_intensities.txt")
    write_json(folder / "calibration.json", calibration_report(cal, chrome, matte, focal_fit))
    positions = np.array([hl.position for hl in cal.chrome.highlights])
    write_image(folder / "calibration.png", draw_overlay(chrome.images.max(axis=0), cal.chrome.sphere, positions))
    files += ["calibration.json", "calibration.png"]
    if matte is not None and cal.matte_sphere is not None:
        write_image(folder / "calibration_matte.png", draw_overlay(matte.images.max(axis=0), cal.matte_sphere))
        files.append("calibration_matte.png")
    return files
