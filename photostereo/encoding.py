"""What an image file's header says about its tone encoding: linear radiance or a display curve.

Photometric stereo needs linear radiance, and a display-encoded image (sRGB, a gamma of
1/2.2) read as linear bends every shading curve: the normals tilt toward the brightest
lights, and the albedo and roughness absorb the rest, with nothing to show for it but
worse shape. The files often say which they hold. A PNG may carry an ``sRGB`` chunk, a
``gAMA`` chunk (the file's gamma: 0.45455 for display, 1.0 for linear) or an ICC profile
(``iCCP``); a JPEG or TIFF an ICC profile, or an EXIF colour space of sRGB, which every
camera writes in its JPEGs. An ICC profile declares a display curve only through its tone
reproduction curves (``rTRC``, ``gTRC``, ``bTRC``, ``kTRC``): a linear profile (a raw
converter's linear output) has a curve of gamma 1. Files that say nothing (OpenCV's own
PNGs and JPEGs, DiLiGenT's and UW's images) are taken at their word: as linear.

Only headers are read, never the pixels.
"""

from __future__ import annotations

import os
import struct
import warnings
import zlib
from pathlib import Path

from photostereo.errors import PhotostereoWarning

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["LINEAR", "DISPLAY", "PNG_SIGNATURE", "tone_encoding", "warn_tone_encoding", "png_chunks_ahead_of_image"]

LINEAR = "linear"
""":func:`tone_encoding`'s word for a file that declares linear values."""

DISPLAY = "display"
""":func:`tone_encoding`'s word for a file that declares a display (non-linear) curve."""

LINEAR_TOLERANCE = 0.02
"""A tone curve within this of the identity at 1/4, 1/2 and 3/4 of full scale is linear; a
gamma of 1/2.2 maps 1/2 to 0.73 (sRGB: 0.21 the other way), a gamma of 1.02 to 0.507."""

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
"""The eight bytes every PNG file starts with."""
_TRC_TAGS = (b"kTRC", b"gTRC", b"rTRC", b"bTRC")
_PARAMETERS = {0: 1, 1: 3, 2: 4, 3: 5, 4: 7}
"""The parameters of each ICC ``para`` curve's function type (g, a, b, c, d, e, f)."""


def tone_encoding(path) -> tuple[str, str] | None:
    """What the header of a PNG, JPEG or TIFF file declares of its tone encoding.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    encoding : (str, str) or None
        :data:`LINEAR` or :data:`DISPLAY`, with what in the header says so (``"an sRGB
        chunk"``, ``"gamma 0.45455 (gAMA chunk)"``, ``"an ICC profile whose tone curve maps
        0.5 to 0.21"``, ``"EXIF colour space sRGB"``); None where the header says nothing,
        cannot be read, or the file is of another format.

    References
    ----------
    .. [1] W3C, Portable Network Graphics (PNG) Specification (Third Edition), 2025: the
           ``sRGB``, ``gAMA`` and ``iCCP`` chunks.
    .. [2] International Color Consortium, ICC.1:2022 (profile version 4.4): ``curv`` and
           ``para`` tone reproduction curves.
    .. [3] JEITA CP-3451, Exchangeable image file format for digital still cameras (Exif):
           the ColorSpace tag (0xA001).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from PIL import Image
    >>> from photostereo.encoding import tone_encoding
    >>> tmp = tempfile.TemporaryDirectory()
    >>> Image.fromarray(np.zeros((2, 3), np.uint8)).save(Path(tmp.name) / "plain.png")
    >>> print(tone_encoding(Path(tmp.name) / "plain.png"))
    None
    >>> exif = Image.Exif()
    >>> exif.get_ifd(0x8769)[0xA001] = 1
    >>> Image.fromarray(np.zeros((2, 3, 3), np.uint8)).save(Path(tmp.name) / "camera.jpg", exif=exif.tobytes())
    >>> tone_encoding(Path(tmp.name) / "camera.jpg")
    ('display', 'EXIF colour space sRGB')
    >>> tmp.cleanup()
    """
    suffix = Path(path).suffix.lower()
    try:
        if suffix == ".png":
            return _png_encoding(Path(path))
        if suffix in (".jpg", ".jpeg", ".tif", ".tiff"):
            return _pillow_encoding(Path(path))
    except Exception:  # a header that cannot be read (or a decompression bomb) is the decoder's to report
        return None
    return None


def png_chunks_ahead_of_image(path, kinds) -> tuple[dict, bool] | None:
    """The chunks of ``kinds`` that a PNG holds ahead of its image data, read header by header.

    Parameters
    ----------
    path : str or Path
    kinds : collection of bytes
        Chunk types, such as ``b"sRGB"``.

    Returns
    -------
    found : dict or None
        Each chunk type found, to its data (the first of each); None when the file is not a PNG.
    reached : bool
        Whether the image data (``IDAT``) was reached: False for a file cut short.

    References
    ----------
    .. [1] W3C, Portable Network Graphics (PNG) Specification (Third Edition), 2025: the
           chunk layout (length, type, data, CRC).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from PIL import Image
    >>> from photostereo.encoding import png_chunks_ahead_of_image
    >>> tmp = tempfile.TemporaryDirectory()
    >>> Image.fromarray(np.zeros((2, 3), np.uint8)).save(Path(tmp.name) / "a.png")
    >>> png_chunks_ahead_of_image(Path(tmp.name) / "a.png", (b"IHDR",))[0][b"IHDR"][:8]
    b'\\x00\\x00\\x00\\x03\\x00\\x00\\x00\\x02'
    >>> tmp.cleanup()
    """
    found: dict[bytes, bytes] = {}
    with open(path, "rb", buffering=0) as file:
        if file.read(8) != PNG_SIGNATURE:
            return None
        while True:
            head = file.read(8)
            if len(head) < 8:
                return found, False
            length, kind = struct.unpack(">I4s", head)
            if kind == b"IDAT":
                return found, True
            if kind in kinds and kind not in found:
                found[kind] = file.read(length)
                file.seek(4, os.SEEK_CUR)
            else:
                file.seek(length + 4, os.SEEK_CUR)


def _png_encoding(path: Path) -> tuple[str, str] | None:
    """The ``sRGB``, ``iCCP`` or ``gAMA`` chunk ahead of a PNG's image data, in that order of precedence
    (the PNG specification's)."""
    chunks = png_chunks_ahead_of_image(path, (b"sRGB", b"iCCP", b"gAMA"))
    found = chunks[0] if chunks is not None else {}
    if b"sRGB" in found:
        return DISPLAY, "an sRGB chunk"
    if b"iCCP" in found:
        rest = found[b"iCCP"].partition(b"\x00")[2]  # after the profile's name
        encoding = _icc_encoding(zlib.decompress(rest[1:]))  # after the compression method byte
        if encoding is not None:
            return encoding
    if b"gAMA" in found and len(found[b"gAMA"]) == 4:
        gamma = struct.unpack(">I", found[b"gAMA"])[0] / 100000.0
        word = LINEAR if abs(gamma - 1.0) <= LINEAR_TOLERANCE else DISPLAY
        return word, f"gamma {gamma:.5g} (gAMA chunk)"
    return None


def _pillow_encoding(path: Path) -> tuple[str, str] | None:
    """A JPEG's or TIFF's ICC profile, else its EXIF colour space (1 is sRGB), by Pillow's header reader."""
    from PIL import Image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Pillow's warnings about odd tags are not ours to pass on
        with Image.open(path) as image:
            profile = image.info.get("icc_profile")
            exif = image.getexif()
            colour_space = exif.get_ifd(0x8769).get(0xA001, exif.get(0xA001))
    if profile:
        encoding = _icc_encoding(profile)
        if encoding is not None:
            return encoding
    if colour_space == 1:
        return DISPLAY, "EXIF colour space sRGB"
    return None


def _icc_encoding(profile: bytes) -> tuple[str, str] | None:
    """:data:`LINEAR` or :data:`DISPLAY` by an ICC profile's first tone reproduction curve (grey, then
    green, red, blue); None when it has none (a look-up-table profile) or it cannot be read."""
    if len(profile) < 132:
        return None
    count = struct.unpack(">I", profile[128:132])[0]
    tags = {}
    for i in range(min(count, (len(profile) - 132) // 12)):
        signature, offset, size = struct.unpack(">4sII", profile[132 + 12 * i : 144 + 12 * i])
        tags[signature] = profile[offset : offset + size]
    for signature in _TRC_TAGS:
        if signature in tags:
            curve = _tone_curve(tags[signature])
            if curve is None:
                return None
            worst = max((0.25, 0.5, 0.75), key=lambda x: abs(curve(x) - x))
            if abs(curve(worst) - worst) <= LINEAR_TOLERANCE:
                return LINEAR, "an ICC profile whose tone curve is linear"
            return DISPLAY, f"an ICC profile whose tone curve maps {worst:g} to {curve(worst):.2f}"
    return None


def _tone_curve(data: bytes):
    """The function of an ICC ``curv`` or ``para`` element (device value to linear, both in
    [0, 1]), or None for another type."""
    if len(data) < 12:
        return None
    kind = data[:4]
    if kind == b"curv":
        n = struct.unpack(">I", data[8:12])[0]
        if n == 0:
            return lambda x: x
        if n == 1:
            gamma = struct.unpack(">H", data[12:14])[0] / 256.0
            return lambda x: x**gamma
        table = struct.unpack(f">{n}H", data[12 : 12 + 2 * n])

        def interpolated(x):
            at = x * (n - 1)
            low = min(int(at), n - 2)
            return (table[low] + (at - low) * (table[low + 1] - table[low])) / 65535.0

        return interpolated
    if kind == b"para":
        function = struct.unpack(">H", data[8:10])[0]
        if function not in _PARAMETERS:
            return None
        values = struct.unpack(f">{_PARAMETERS[function]}i", data[12 : 12 + 4 * _PARAMETERS[function]])
        g, a, b, c, d, e, f = ([v / 65536.0 for v in values] + [1.0, 0.0, 0.0, 0.0, 0.0, 0.0])[:7]
        if function == 0:
            a, b = 1.0, 0.0

        def parametric(x):
            if function in (0, 1, 2):  # (a x + b)^g [+ c], 0 [c] below -b/a
                base = a * x + b
                return (base**g if base >= 0 else 0.0) + (c if function == 2 else 0.0)
            if x >= d:  # types 3 and 4: (a x + b)^g [+ e] from d, c x [+ f] below
                return max(a * x + b, 0.0) ** g + (e if function == 4 else 0.0)
            return c * x + (f if function == 4 else 0.0)

        return parametric
    return None


def warn_tone_encoding(image_path, srgb: bool) -> None:
    """Warn when an image's header contradicts how it is read: a display curve read as linear, or
    linear values linearised again by ``srgb``.

    Parameters
    ----------
    image_path : str or Path
        A stack's (or a calibration sphere's) first image; the others are of its format.
    srgb : bool
        Whether the images are read as sRGB-encoded (``--srgb``, ``srgb=True``).

    References
    ----------
    .. [1] The conventions of the README, section "Notation and conventions" (images are
           linear radiance).

    Examples
    --------
    >>> import tempfile, warnings
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from PIL import Image
    >>> from photostereo.encoding import warn_tone_encoding
    >>> tmp = tempfile.TemporaryDirectory()
    >>> exif = Image.Exif()
    >>> exif.get_ifd(0x8769)[0xA001] = 1
    >>> Image.fromarray(np.zeros((2, 3, 3), np.uint8)).save(Path(tmp.name) / "camera.jpg", exif=exif.tobytes())
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     warn_tone_encoding(Path(tmp.name) / "camera.jpg", srgb=False)
    ...     warn_tone_encoding(Path(tmp.name) / "camera.jpg", srgb=True)
    >>> len(caught), str(caught[0].message).split("; ")[0].split(": ", 1)[1]
    (1, 'its header declares a display tone curve (EXIF colour space sRGB), but images are read as linear radiance')
    >>> tmp.cleanup()
    """
    encoding = tone_encoding(image_path)
    if encoding is None:
        return
    word, what = encoding
    if word == DISPLAY and not srgb:
        fix = ("give --srgb (srgb=True) if it is sRGB, or save linear images (a raw converter's linear output)"
               if _is_integer(image_path) else
               "--srgb linearises 8- and 16-bit images only: save linear images (a raw converter's linear output)")
        warnings.warn(f"{image_path}: its header declares a display tone curve ({what}), but images are read as "
                      f"linear radiance; the normals, albedo and roughness of display-encoded images are wrong: "
                      f"{fix}", PhotostereoWarning, stacklevel=3)
    elif word == LINEAR and srgb:
        warnings.warn(f"{image_path}: its header declares linear values ({what}), but --srgb (srgb=True) "
                      "linearises them as sRGB: leave --srgb out for linear images", PhotostereoWarning,
                      stacklevel=3)


def _is_integer(path) -> bool:
    """Whether an image file holds 8- or 16-bit integer samples (not float), by its header: a PNG
    always does; else Pillow's mode."""
    if Path(path).suffix.lower() == ".png":
        return True
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(path) as image:
                return image.mode not in ("F", "I", "RGBF", "RGBAF")
    except Exception:  # read by tone_encoding a moment ago; the decoder reports a file gone bad
        return True
