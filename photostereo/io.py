"""Reading image stacks and light files into the camera frame; writing results safely.

Every reader here converts into the frame of :mod:`photostereo.conventions`; every
writer converts out of it. Errors a user can cause raise
:class:`~photostereo.errors.PhotostereoError` naming the file.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import math
import os
import re
import stat
import struct
import sys
import tempfile
import threading
import warnings
import zipfile
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from photostereo import conventions
from photostereo.conventions import (  # UNIT_TOLERANCE stays importable from here since the light rule moved
    BT601_WEIGHTS,
    UNIT_TOLERANCE,
    check_array,
    check_number,
    check_numbers,
    check_path,
    check_type,
    to_grey,
)
from photostereo.encoding import PNG_SIGNATURE, png_chunks_ahead_of_image, warn_tone_encoding
from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.outdir import atomic_directory, current_umask  # noqa: F401  (atomic_directory: re-exported)
from photostereo.stack import FRAMES_CHECKED_FINITE, ImageStack

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "DARK_FRACTION", "MAX_LIGHT_CONDITION", "MASK_FILE_NAMES", "check_regular_file", "read_text", "read_image",
    "exif_orientation", "warn_exif_orientation", "warn_image_headers", "full_scale", "iter_images", "read_images", "check_same_format",
    "read_mask", "NUMBER", "number_table", "check_light_directions", "check_light_set", "read_light_directions",
    "read_light_intensities", "read_carried_intensities", "expand_intensities", "default_threads", "white_level",
    "check_white_level", "clipped_frames",
    "warn_white_level",
    "raw_flags", "flag_frame", "check_srgb", "srgb_to_linear", "convert_raw", "check_observations",
    "build_stack", "bit_depth_of", "read_npy", "read_normals_mat", "StackFiles", "read_uw_listing",
    "find_folder_mask", "natural_order", "list_folder_images", "find_stack_files", "load_files", "load_diligent",
    "load_uw", "load_folder", "load_stack", "atomic_directory", "atomic_path", "write_image",
    "write_npy", "write_json", "finite_json", "write_diligent"
]


IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".tga", ".jpg", ".jpeg", ".bmp", ".exr")
DARK_FRACTION = 1.0 / 255.0
"""Raw values at or below this fraction of full scale count as dark (shadowed)."""


# ---------------------------------------------------------------------------- files

_FILE_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
               (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def check_regular_file(path, what: str) -> Path:
    """Raise unless ``path`` is a regular file (links followed); call it before opening.

    Opening a FIFO blocks until a writer comes, and a device may never end, so
    every reader checks what it is given first.

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for the message (e.g. ``"image listing"``).

    Returns
    -------
    path : Path

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the file).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.io import check_regular_file
    >>> try:
    ...     check_regular_file(folder, "lights file")  # a folder, not a file
    ... except PhotostereoError as error:
    ...     print(type(error).__name__)
    PhotostereoError
    >>> tmp.cleanup()
    """
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise PhotostereoError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise PhotostereoError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    if not stat.S_ISREG(mode):
        kind = next((words for is_kind, words in _FILE_KINDS if is_kind(mode)), "not a file")
        raise PhotostereoError(f"{path}: {what} is {kind}, not a regular file")
    return path


def read_text(path, what: str) -> str:
    """The text of a regular file, UTF-8 with or without a byte-order mark.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the file).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import read_text
    >>> _ = (folder / "lights.txt").write_bytes(b"\\xef\\xbb\\xbf0 0 1")  # with a byte-order mark
    >>> read_text(folder / "lights.txt", "lights file")
    '0 0 1'
    >>> tmp.cleanup()
    """
    path = check_regular_file(path, what)
    try:
        return path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise PhotostereoError(f"{path}: cannot read {what} ({getattr(exc, 'strerror', None) or exc})") from None


# --------------------------------------------------------------------------- images


DECODER_TRUNCATION_HINT = "premature end"
"""libjpeg's words for a truncated file; it still returns an image, padded with grey."""


@contextlib.contextmanager
def decoder_messages():
    """Capture what C decoders (libpng, libtiff, libjpeg) print on file descriptor 2.

    They write errors and warnings straight to the process's stderr, which would
    break the one-line error of the command line; the captured text goes into
    photostereo's own message instead. Yields a list that holds the text
    afterwards (empty when there is no stderr to protect).
    """
    captured: list[str] = []
    try:
        saved = os.dup(2)
    except OSError:
        yield captured
        return
    with tempfile.TemporaryFile() as sink:
        sys.stderr.flush()
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            captured.append(sink.read().decode("utf-8", "replace"))


def _first_line(text: str) -> str:
    """The first non-empty line of decoder output, without OpenCV's log prefix."""
    for line in text.splitlines():
        line = re.sub(r"^\[[^\]]*\]\s*(global\s+\S+\s+)?", "", line.strip())
        if line:
            return line
    return ""


MAX_DECODED_PIXELS = 2**30
"""OpenCV decodes at most this many pixels per image (its CV_IO_MAX_IMAGE_PIXELS default)."""

_PNG_SAMPLES = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
"""Samples per decoded pixel of each PNG colour type (grey, RGB, palette, grey + alpha, RGBA)."""


def _png_header(data: np.ndarray) -> tuple[int, int, int, int] | None:
    """Width, height, bit depth and colour type of a PNG's IHDR; None for another format."""
    head = data[:26].tobytes()
    if head.startswith(PNG_SIGNATURE) and head[12:16] == b"IHDR" and len(head) == 26:
        width, height = struct.unpack(">II", head[16:24])
        return width, height, head[24], head[25]
    return None


def _opencv_flags(data: np.ndarray) -> int:
    """OpenCV's reading of the file's pixels as stored: an RGB PNG decoded in RGB order at its own depth
    (sparing a BGR-to-RGB copy, 2% of the decoding), anything else unchanged."""
    import cv2

    png = _png_header(data)
    if png is not None and png[3] == 2 and hasattr(cv2, "IMREAD_COLOR_RGB"):  # colour type 2: RGB; OpenCV 4.11+
        return cv2.IMREAD_COLOR_RGB | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION
    return cv2.IMREAD_UNCHANGED


def _libpng_pixels(data: np.ndarray) -> np.ndarray | None:
    """The pixels of an 8- or 16-bit grey or RGB PNG by imagecodecs' libpng; None for any other file.

    The same values as OpenCV's (in RGB order), in less time: 8.4-9.9 against 10.9-11.1 ms
    a 16-bit 612x512 RGB frame of the DiLiGenT ball on one thread (best of 11, two runs). None too where
    imagecodecs cannot decode the file, so that OpenCV decodes it or says why it cannot.
    A transparency chunk (tRNS), which imagecodecs expands into alpha, is dropped as
    OpenCV's reading of colour types 0 and 2 drops it.

    Parameters
    ----------
    data : (N,) uint8
        The file's bytes.

    Returns
    -------
    pixels : (H, W) or (H, W, 3) uint8 or uint16, or None
    """
    png = _png_header(data)
    if png is None or png[3] not in (0, 2) or png[2] not in (8, 16):
        return None
    import imagecodecs

    try:
        pixels = imagecodecs.png_decode(data)
    except Exception:  # imagecodecs.PngError and whatever else a corrupt file raises
        return None
    if pixels.ndim == 3 and pixels.shape[2] in (2, 4):  # tRNS as alpha
        pixels = pixels[:, :, 0] if pixels.shape[2] == 2 else np.ascontiguousarray(pixels[:, :, :3])
    return pixels


def _opencv_pixels(path: Path, data: np.ndarray, alpha: bool) -> np.ndarray:
    """OpenCV's decoding of an image file's bytes ``data`` (N,) uint8, in RGB(A) order; alpha kept
    only with ``alpha``. Raises a :class:`PhotostereoError` naming ``path`` where it cannot."""
    import cv2

    flags = _opencv_flags(data)
    try:
        arr = cv2.imdecode(data, flags)
    except cv2.error as exc:  # e.g. a size over OpenCV's limit in a header not read above
        said = str(exc).split("error:", 1)[-1]
        raise PhotostereoError(f"{path}: OpenCV cannot decode the image ({' '.join(said.split())})") from None
    if arr is None:
        raise PhotostereoError(f"{path}: cannot decode image (truncated, corrupt or unsupported)")
    if flags == cv2.IMREAD_UNCHANGED and arr.ndim == 3 and arr.shape[2] in (3, 4) and \
            arr.dtype in (np.uint8, np.uint16, np.float32):
        # OpenCV's BGR(A) to RGB, contiguous in one pass: copying a reversed view takes 15x longer.
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB if arr.shape[2] == 3 else
                           cv2.COLOR_BGRA2RGBA if alpha else cv2.COLOR_BGRA2RGB)
    elif arr.ndim == 3 and arr.shape[2] == 4 and not alpha:  # a pixel type refused below, not for its alpha
        arr = arr[:, :, :3]
    return arr


def image_header_size(data: np.ndarray) -> tuple[int, int, int] | None:
    """What an encoded image's header claims, read without decoding the pixels.

    PNG's IHDR is read here; other formats by Pillow's lazy open, which reads
    the header only.

    Parameters
    ----------
    data : (N,) uint8
        The file's bytes.

    Returns
    -------
    size : (width, height, bytes per decoded pixel) or None
        None where the header is not understood (OpenCV then decides).
    """
    png = _png_header(data)
    if png is not None:
        width, height, depth, colour_type = png
        return width, height, _PNG_SAMPLES.get(colour_type, 4) * (2 if depth == 16 else 1)
    from io import BytesIO

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow's decompression-bomb warning: the size is checked here
            with Image.open(BytesIO(data.tobytes())) as im:
                width, height = im.size
                sample = 4 if im.mode in ("I", "F") else 2 if im.mode.startswith("I;16") else 1
                return width, height, len(im.getbands()) * sample
    except Exception:  # not a format Pillow knows, corrupt, or over Pillow's own limit
        return None


def check_image_size(path, width: int, height: int, bytes_per_pixel: int, available: int | None = None) -> None:
    """Raise unless an image of the claimed size can be decoded: at most
    :data:`MAX_DECODED_PIXELS` pixels, and its decoded bytes within ``available``
    (default: the memory there is now, :func:`photostereo.tiles.memory_limit`)."""
    from photostereo.tiles import format_bytes, memory_limit

    pixels = width * height
    available = memory_limit() if available is None else available
    decoded = pixels * bytes_per_pixel
    if pixels > MAX_DECODED_PIXELS:
        reason = f"OpenCV decodes at most {MAX_DECODED_PIXELS} pixels"
    elif decoded > available:
        reason = f"{format_bytes(available)} of memory is available"
    else:
        return
    raise PhotostereoError(f"{path}: the header claims {width}x{height} pixels ({pixels:.3g} pixels, "
                           f"{format_bytes(decoded)} decoded); {reason}")


def decode_image(path, available: int | None = None, alpha: bool = False) -> np.ndarray:
    """Decode one image at its native bit depth, without touching stderr.

    Use :func:`read_image` (or :func:`iter_images`) unless you capture the
    decoders' messages yourself (:func:`decoder_messages`). ``available`` is the
    memory the decoded image may take (:func:`check_image_size`); ``alpha``
    keeps an alpha channel (a grey one comes as RGB) as a fourth.

    Returns
    -------
    image : (H, W, C) uint8, uint16 or float32
        C is 1 or 3, or 4 (RGBA) with ``alpha`` for a file that has one.
    """
    path = check_regular_file(path, "image file")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise PhotostereoError(f"{path}: cannot read image ({exc.strerror or exc})") from None
    if data.size == 0:
        raise PhotostereoError(f"{path}: image file is empty")
    claimed = image_header_size(data)
    if claimed is not None:
        check_image_size(path, *claimed, available=available)
    if path.suffix.lower() == ".tga":
        from io import BytesIO

        from PIL import Image

        try:
            with Image.open(BytesIO(data.tobytes())) as im:
                im.load()
                mode = im.mode
                if mode in ("I;16", "I;16B", "I"):
                    raise PhotostereoError(f"{path}: 16-bit TGA is not supported")
                keep = alpha and (mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in im.info))
                arr = np.asarray(im.convert("RGBA" if keep else "L" if mode in ("L", "1") else "RGB"))
        except PhotostereoError:
            raise
        except Exception as exc:  # Pillow raises many types for corrupt files
            raise PhotostereoError(f"{path}: cannot decode TGA image ({exc})") from None
    else:
        arr = _libpng_pixels(data)
        if arr is None:
            arr = _opencv_pixels(path, data, alpha)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] not in ((1, 3, 4) if alpha else (1, 3)):
        raise PhotostereoError(f"{path}: expected a grey or RGB image, got shape {arr.shape}")
    if arr.dtype not in (np.uint8, np.uint16, np.float32):
        raise PhotostereoError(f"{path}: unsupported pixel type {arr.dtype}")
    if arr.dtype == np.float32 and not np.all(np.isfinite(arr)):
        raise PhotostereoError(f"{path}: image contains NaN or infinite values")
    return np.ascontiguousarray(arr)


def read_image(path, alpha: bool = False) -> np.ndarray:
    """Read one image at its native bit depth, channels in RGB order.

    imagecodecs' libpng decodes grey and RGB PNG (OpenCV's pixels, sooner), OpenCV
    everything else but TGA (8- and 16-bit kept as they are); Pillow decodes TGA, which is 8-bit only (Pillow truncates 16-bit RGB PNG, so it is
    never used for anything else). The decoders' own complaints are caught and
    put into the error message; a truncated JPEG (which libjpeg pads) is an error.

    Parameters
    ----------
    path : str or Path
    alpha : bool
        Keep an alpha channel (masks: a transparent pixel is outside) instead of dropping it.

    Returns
    -------
    image : (H, W, C) uint8, uint16 or float32
        C is 1 (grey) or 3 (RGB); an alpha channel is dropped, or with ``alpha``
        kept as a fourth after the colour (a grey image with alpha comes as RGBA).

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import read_image, write_image
    >>> write_image(folder / "a.png", np.array([[[65535, 0, 0]]], np.uint16))  # one red 16-bit pixel
    >>> image = read_image(folder / "a.png")
    >>> image.dtype.name, image[0, 0].tolist()
    ('uint16', [65535, 0, 0])
    >>> tmp.cleanup()
    """
    path = Path(path)
    error = None
    with decoder_messages() as messages:
        try:
            arr = decode_image(path, alpha=alpha)
        except PhotostereoError as exc:
            error = exc
    text = messages[0] if messages else ""
    said = _first_line(text)
    if error is not None:
        raise PhotostereoError(f"{error} [{said}]" if said else str(error)) from None
    if DECODER_TRUNCATION_HINT in text.lower():
        raise PhotostereoError(f"{path}: image is truncated [{said}]")
    return arr


EXIF_ORIENTATIONS = {2: "mirrored left to right", 3: "rotated 180 degrees", 4: "mirrored top to bottom",
                     5: "transposed", 6: "rotated 90 degrees clockwise", 7: "transversed",
                     8: "rotated 90 degrees counter-clockwise"}
"""How a viewer turns an image with each EXIF orientation tag (1 is as stored)."""


PNG_EXIF_TAIL = 1 << 16
"""Bytes at the end of a PNG searched for an ``eXIf`` chunk after the image data (where
libpng may write it; the chunks there are small: text, time, the EXIF, ``IEND``)."""


def _chunk_in(data: bytes, kind: bytes) -> bytes | None:
    """The data of the first whole PNG chunk ``kind`` in ``data`` whose CRC holds, or None
    (the CRC tells a chunk from the same four bytes inside compressed image data)."""
    at = data.find(kind, 4)
    while at >= 0:
        end = at + 4 + struct.unpack(">I", data[at - 4 : at])[0]
        if end + 4 <= len(data) and zlib.crc32(data[at:end]) == struct.unpack(">I", data[end : end + 4])[0]:
            return data[at + 4 : end]
        at = data.find(kind, at + 1)
    return None


def _png_exif(path: Path) -> bytes | None:
    """A PNG's ``eXIf`` chunk, read without the pixels: the chunks ahead of the image data
    header by header, then the last :data:`PNG_EXIF_TAIL` bytes."""
    chunks = png_chunks_ahead_of_image(path, (b"eXIf",))
    if chunks is None or not chunks[1]:
        return None if chunks is None else chunks[0].get(b"eXIf")
    if b"eXIf" in chunks[0]:
        return chunks[0][b"eXIf"]
    with open(path, "rb", buffering=0) as file:
        file.seek(max(0, os.fstat(file.fileno()).st_size - PNG_EXIF_TAIL))
        return _chunk_in(file.read(), b"eXIf")


def exif_orientation(path) -> int:
    """The EXIF orientation tag of a JPEG, TIFF or PNG file: 1 (as stored) when absent or unreadable.

    Only headers are read, never the pixels: Pillow's for JPEG and TIFF, the ``eXIf``
    chunk for PNG (:func:`_png_exif`; Pillow would decode a PNG to find one after its
    image data). The DiLiGenT ball's 96 16-bit PNGs take 14 ms in all (37 ms from a cold
    page cache), of the 0.78 s its loading took on two cores (both measured 2026-12-18).

    References
    ----------
    .. [1] JEITA CP-3451, Exchangeable image file format for digital still cameras
           (Exif): the Orientation tag (0x0112).
    .. [2] Extensions to the PNG 1.2 Specification, version 1.5.0: the ``eXIf`` chunk.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from PIL import Image
    >>> from photostereo.io import exif_orientation
    >>> tmp = tempfile.TemporaryDirectory()
    >>> exif = Image.Exif()
    >>> exif[0x0112] = 6
    >>> Image.fromarray(np.zeros((2, 3), np.uint8)).save(Path(tmp.name) / "a.png", exif=exif.tobytes())
    >>> exif_orientation(Path(tmp.name) / "a.png")
    6
    >>> tmp.cleanup()
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        header = _png_orientation_header(path)
        return header if isinstance(header, int) else _orientation_in_exif(header)
    if suffix not in (".jpg", ".jpeg", ".tif", ".tiff"):
        return 1
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            path = check_regular_file(path, "image file")
            from PIL import Image

            with Image.open(path) as im:
                return int(im.getexif().get(0x0112, 1))
    except Exception:  # a file Pillow cannot parse is reported by the decoder
        return 1


def _png_orientation_header(path) -> int | bytes:
    """A PNG's orientation as far as its header tells without Pillow: 1 where it has no ``eXIf``
    chunk (or cannot be read; the decoder reports it), else the chunk's bytes
    (:func:`_orientation_in_exif`). It leaves the warnings filters alone, which are the process's,
    so it may run in a thread beside other work (:func:`load_files`)."""
    try:
        return _png_exif(check_regular_file(path, "image file")) or 1
    except Exception:
        return 1


def _orientation_in_exif(exif: bytes) -> int:
    """The orientation tag of raw EXIF bytes (a PNG's ``eXIf`` chunk), by Pillow; 1 where absent or unreadable."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from PIL import Image

            tags = Image.Exif()
            tags.load(exif)
            return int(tags.get(0x0112, 1))
    except Exception:
        return 1


def warn_exif_orientation(image_paths, mask_path=None) -> None:
    """Warn when a stack's images or its mask carry an EXIF orientation.

    Pixels are used as stored, never turned: that is the frame in which the
    lights are measured (a chrome sphere's images are read the same way), and a
    mask drawn on the turned view would not match. Every image is looked at (by
    its header, :func:`exif_orientation`): one warning names the first image
    that carries an orientation and how many do, so that one turned image among
    its siblings is not passed over.

    Parameters
    ----------
    image_paths : path or list of paths
        The stack's images (one path: that image alone).
    mask_path : path, optional

    References
    ----------
    .. [1] JEITA CP-3451, Exchangeable image file format for digital still cameras
           (Exif): the Orientation tag.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> import warnings
    >>> from photostereo.io import warn_exif_orientation, write_image
    >>> write_image(folder / "a.png", np.zeros((2, 2), np.uint8))
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     warn_exif_orientation([folder / "a.png"])  # written without an EXIF orientation
    >>> len(caught)
    0
    >>> tmp.cleanup()
    """
    paths = [image_paths] if isinstance(image_paths, (str, os.PathLike)) else list(image_paths)
    _warn_orientations(paths, [None] * len(paths), mask_path)


def warn_image_headers(image_paths, mask_path=None, srgb: bool = False) -> None:
    """What a reader of a stack's or a calibration sphere's files says of their headers:
    :func:`warn_exif_orientation` of the images and the mask, and
    :func:`photostereo.encoding.warn_tone_encoding` of the first image.

    Parameters
    ----------
    image_paths : list of paths
    mask_path : path, optional
    srgb : bool
        Whether the images are read as sRGB-encoded.

    References
    ----------
    .. [1] The conventions of the README, section "Notation and conventions" (pixels as
           stored; images are linear radiance).

    Examples
    --------
    >>> import tempfile, warnings
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo.io import warn_image_headers, write_image
    >>> tmp = tempfile.TemporaryDirectory()
    >>> write_image(Path(tmp.name) / "a.png", np.zeros((2, 2), np.uint8))
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     warn_image_headers([Path(tmp.name) / "a.png"])
    >>> len(caught)
    0
    >>> tmp.cleanup()
    """
    paths = list(image_paths)
    warn_exif_orientation(paths, mask_path)
    warn_tone_encoding(paths[0], srgb)


def _png_headers(paths) -> list:
    """For each path, :func:`_png_orientation_header` of a PNG, None of any other file: what the
    images' headers tell of their orientation without Pillow, read in a thread while they decode."""
    return [_png_orientation_header(p) if Path(p).suffix.lower() == ".png" else None for p in paths]


def _warn_orientations(paths: list, headers: list, mask_path) -> None:
    """:func:`warn_exif_orientation` of ``paths``, given :func:`_png_headers` (None: not read yet)."""
    tags = [exif_orientation(p) if h is None else h if isinstance(h, int) else _orientation_in_exif(h)
            for p, h in zip(paths, headers)]
    turned = [(path, tag) for path, tag in zip(paths, tags) if tag in EXIF_ORIENTATIONS]
    if turned:
        count = f"{len(turned)} of {len(paths)} images {'carries' if len(turned) == 1 else 'carry'} one"
        _warn_orientation(*turned[0], f" ({count})" if len(paths) > 1 else "")
    tag = exif_orientation(mask_path) if mask_path is not None else 1
    if tag in EXIF_ORIENTATIONS:
        _warn_orientation(mask_path, tag, "")


def _warn_orientation(path, tag: int, how_many: str) -> None:
    warnings.warn(f"{path}: EXIF orientation {tag} ({EXIF_ORIENTATIONS[tag]} for display) is ignored{how_many}; "
                  "photostereo uses the pixels as stored, in the lights' frame, so a mask drawn on the turned "
                  "view will not match", PhotostereoWarning, stacklevel=5)


def full_scale(dtype) -> float:
    """The raw value of full scale: 255 for uint8, 65535 for uint16, 1 for float.

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import full_scale
    >>> full_scale(np.uint8), full_scale(np.uint16), full_scale(np.float32)
    (255.0, 65535.0, 1.0)
    """
    return {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(np.dtype(dtype), 1.0)


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """Invert the sRGB transfer curve; values in [0, 1].

    Parameters
    ----------
    values : (...) float
        sRGB-encoded values over full scale.

    Returns
    -------
    linear : (...) float32

    References
    ----------
    .. [1] IEC 61966-2-1:1999, Multimedia systems and equipment - Colour measurement and
           management - sRGB.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import srgb_to_linear
    >>> [round(float(v), 4) for v in srgb_to_linear(np.array([0.0, 0.5, 1.0]))]
    [0.0, 0.214, 1.0]
    """
    v = np.asarray(values, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def default_threads() -> int:
    """Decoder threads: OpenCV releases the GIL, so twice the cores, at most 8.

    Returns
    -------
    threads : int
        ``min(8, 2 * os.cpu_count())`` (2 cores assumed where unknown).

    References
    ----------
    .. [1] The threads of the README, section "Speed and accuracy" (images are decoded in
           ``2 x cores`` threads, at most 8).

    Examples
    --------
    >>> import os
    >>> from photostereo.io import default_threads
    >>> default_threads() == min(8, 2 * (os.cpu_count() or 2)), 2 <= default_threads() <= 8
    (True, True)
    """
    return min(8, (os.cpu_count() or 2) * 2)


def _try_decode(path: Path, index: int, then, available: int):
    try:
        image = decode_image(path, available)
    except PhotostereoError as exc:
        image = exc
    except Exception as exc:  # a bug or no memory: ``then`` still hears of it, then it propagates
        if then is not None:
            then(index, exc)
        raise
    return image if then is None else then(index, image)


def iter_images(paths, threads: int | None = None, then=None, batch: int | None = None):
    """Decode images in parallel threads and yield them in order, a few at a time.

    At most ``threads`` decoded images are held at once beyond the one the
    caller holds, so a long stack of large images streams in bounded memory.
    Decoder chatter is captured per batch of ``threads`` images (stderr stays
    clean between batches, e.g. for progress lines), or over the whole run with
    ``then``; a failing file is decoded again alone so that its error carries the
    decoder's own message.

    Parameters
    ----------
    paths : list of str or Path
    threads : int, optional
        Decoder threads (:func:`default_threads`).
    then : callable, optional
        ``then(index, image)``, run in the decoding thread as each image arrives
        (e.g. to convert it into its place in a stack); its result is yielded
        instead of the image. ``image`` is the exception instead where decoding
        failed; a :class:`PhotostereoError` that ``then`` returns (not raises) is
        raised in the caller's thread, in the order of ``paths``.
    batch : int, optional
        Images decoded per batch, between which stderr is the caller's (e.g. for
        progress lines): ``threads`` without ``then``, all the images with it.

    Yields
    ------
    image : (H, W, C) uint8, uint16 or float32
        Or what ``then`` returned.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), bit_depth=8)
    >>> folder = synthetic.write_scene(scene, Path(tmp.name) / "sphere")  # DiLiGenT layout: 001.png, ...
    >>> from photostereo.io import iter_images
    >>> [image.shape for image in iter_images(sorted(folder.glob("00*.png"))[:2])]
    [(16, 16, 1), (16, 16, 1)]
    >>> tmp.cleanup()
    """
    from photostereo.tiles import memory_limit

    paths = [Path(p) for p in paths]
    workers = threads or default_threads()
    # With ``then`` each decoded image is consumed in its thread, so memory stays bounded by the
    # threads without batches; one batch then spares a wait for the slowest image of every batch.
    per_batch = batch or (max(len(paths), 1) if then is not None else workers)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for first in range(0, len(paths), per_batch):
            batch = paths[first : first + per_batch]
            available = memory_limit()  # once a batch: 0.2 ms of cgroup files, 2% of a 612x512 PNG's decoding
            with decoder_messages() as messages:
                results = list(pool.map(_try_decode, batch, range(first, first + len(batch)),
                                        [then] * len(batch), [available] * len(batch)))
            suspicious = bool(messages) and DECODER_TRUNCATION_HINT in messages[0].lower()
            for path, result in zip(batch, results):
                if isinstance(result, PhotostereoError) or (
                        suspicious and path.suffix.lower() in (".jpg", ".jpeg")):
                    read_image(path)  # alone, to raise with the decoder's message
                    if isinstance(result, PhotostereoError):
                        raise result
            yield from results


def read_images(paths, threads: int | None = None) -> list[np.ndarray]:
    """Decode many images in parallel threads (see :func:`iter_images`).

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), bit_depth=8)
    >>> folder = synthetic.write_scene(scene, Path(tmp.name) / "sphere")  # DiLiGenT layout: 001.png, ...
    >>> from photostereo.io import read_images
    >>> images = read_images(sorted(folder.glob("00*.png")))
    >>> len(images), images[0].dtype.name
    (6, 'uint8')
    >>> tmp.cleanup()
    """
    return list(iter_images(paths, threads))


def check_same_format(name: str, image: np.ndarray, first_name: str, first: np.ndarray) -> None:
    """Raise unless ``image`` has the size, channel count and pixel type of ``first``.

    References
    ----------
    .. [1] The error convention of the README, section "Python API" (one-line messages
           naming the file).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.io import check_same_format
    >>> try:
    ...     check_same_format("002.png", np.zeros((4, 4, 1), np.uint16), "001.png", np.zeros((4, 4, 1), np.uint8))
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    002.png: pixel type uint16 (16-bit) differs from 001.png (uint8, 8-bit)
    """
    if image.shape[:2] != first.shape[:2]:
        raise PhotostereoError(f"{name}: size {image.shape[1]}x{image.shape[0]} differs from {first_name} "
                               f"({first.shape[1]}x{first.shape[0]})")
    if image.shape[2] != first.shape[2]:
        raise PhotostereoError(f"{name}: {image.shape[2]} channel(s), {first_name} has {first.shape[2]}")
    if image.dtype != first.dtype:
        raise PhotostereoError(f"{name}: pixel type {image.dtype} ({_depth_words(image.dtype)}) differs from "
                               f"{first_name} ({first.dtype}, {_depth_words(first.dtype)})")


def _depth_words(dtype) -> str:
    return {np.dtype(np.uint8): "8-bit", np.dtype(np.uint16): "16-bit"}.get(np.dtype(dtype), "float")


def _check_mask_size(path, mask: np.ndarray, shape: tuple[int, int], image_name: str | None = None) -> None:
    """Raise unless the (H, W) mask read from ``path`` has the images' size ``shape``
    (that of ``image_name`` when given, so the message names it too)."""
    if mask.shape != tuple(shape):
        which = f" (the first, {image_name})" if image_name else ""
        raise PhotostereoError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, "
                               f"images are {shape[1]}x{shape[0]}{which}")


def _rounded_grey(rgb: np.ndarray) -> np.ndarray:
    """``round(to_grey(rgb / full scale) * full scale)``: (..., 3) uint8, uint16 or float32 to (...) float32.

    rgb2gray on integers rounds; a 0/255 mask stays 0/255.
    """
    scale = full_scale(rgb.dtype)
    return np.round(to_grey(rgb.astype(np.float64) / scale, clip=True) * scale)


def _mask_grey(rgb: np.ndarray) -> np.ndarray:
    """:func:`_rounded_grey` of a mask's colours, (H, W, 3) to (H, W) float32.

    An 8-bit mask whose three channels are equal everywhere (DiLiGenT's are stored so)
    has its values looked up in :func:`_rounded_grey` of the 256 grey levels: 1 ms
    instead of 12 of float64 passes, read before any image decodes, and of a BLAS
    product whose threads then spin beside the decoders. The same values: each level
    ``v`` gives ``v * 0.9999`` before rounding, within 0.03 of ``v``, so no last-bit
    difference of the product can round it otherwise.
    """
    if rgb.dtype == np.uint8 and np.array_equal(rgb[:, :, 0], rgb[:, :, 1]) and \
            np.array_equal(rgb[:, :, 0], rgb[:, :, 2]):
        levels = np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, axis=1)
        return _rounded_grey(levels).take(rgb[:, :, 0])
    return _rounded_grey(rgb)


def read_mask(path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask image: True where the grey value is at least half of full scale.

    DiLiGenT's masks hold 0 and full scale only. A mask saved as JPEG (whose
    compression noise scatters values around both) or drawn with soft edges
    holds others too; they are thresholded at half scale, with a
    :class:`PhotostereoWarning` saying how many there are. A mask with no value
    that high (e.g. saved as 0 and 1) counts every non-zero pixel as inside.
    A transparent pixel is outside: with an alpha channel the grey value is
    taken over black (times alpha / full scale, rounded), so a mask exported
    from a layer (white, the rest transparent) is its opaque part, and a fully
    opaque alpha changes nothing.

    Parameters
    ----------
    path : str or Path
    shape : (H, W), optional
        Required size.

    Returns
    -------
    mask : (H, W) bool

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import read_mask, write_image
    >>> write_image(folder / "mask.png", np.array([[0, 255, 255, 0]], np.uint8))
    >>> read_mask(folder / "mask.png").tolist()
    [[False, True, True, False]]
    >>> tmp.cleanup()
    """
    raw = read_image(path, alpha=True)
    scale = full_scale(raw.dtype)
    if raw.shape[2] >= 3:
        grey = _mask_grey(raw[:, :, :3])
    else:
        grey = raw[:, :, 0].astype(np.float64)
    if raw.shape[2] == 4:  # over black: what is transparent is not drawn, whatever its colour
        grey = grey * (raw[:, :, 3].astype(np.float64) / scale)
        grey = np.round(grey) if raw.dtype.kind != "f" else grey
    half = scale / 2
    mask = grey >= half
    reaches_half = bool(mask.any())
    if not reaches_half:
        mask = grey > 0
    between = int(((grey > 0) & (grey < scale)).sum())
    if between and (reaches_half or grey.max() > 1):  # a mask saved as 0 and 1 is no surprise
        rule = (f"those at {half:g} or above count as inside" if reaches_half
                else f"none reaches {half:g}, so every non-zero pixel counts as inside")
        warnings.warn(f"{path}: {between} mask pixel(s) ({between / grey.size:.1%}) are neither 0 nor {scale:g} "
                      f"(JPEG compression or soft edges?); {rule}", PhotostereoWarning, stacklevel=2)
    if shape is not None:
        _check_mask_size(path, mask, shape)
    if not mask.any():
        raise PhotostereoError(f"{path}: mask is empty")
    return mask


# ---------------------------------------------------------------------- light files

MIN_LIGHTS = 3
"""A normal has three unknowns: fewer lights cannot determine it."""
MAX_LIGHT_CONDITION = 100.0
"""Light matrices worse conditioned than this are rank-deficient or nearly coplanar:
the normals' error would be amplified that many times (a ring of lights 1 degree off
the view axis scores 81; DiLiGenT 3.2, UW 6.4)."""


def _read_text_lines(path, what: str) -> list[str]:
    return [line.strip() for line in read_text(path, what).splitlines() if line.strip()]


NUMBER = re.compile(r"[+-]?(?:(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?|nan|inf(?:inity)?)", re.IGNORECASE | re.ASCII)
"""A number as a light, intensity or camera file writes it: ASCII digits with an optional sign,
point and exponent, or ``nan``/``inf`` (read, then refused by name as not finite). Python's
``float`` also takes ``1_5`` (as 15), full-width and other non-ASCII digits, which no such file means."""

COUNT = re.compile(r"\d+", re.ASCII)
"""A count line: ASCII digits only (``int`` also takes ``1_2``, as 12)."""


def _is_number(token: str) -> bool:
    return NUMBER.fullmatch(token) is not None


def number_table(rows) -> np.ndarray:
    """The float64 array of a text table's rows, each token a :data:`NUMBER`.

    Parameters
    ----------
    rows : list of (int, list of str)
        Each row's line number in its file and its tokens.

    Raises
    ------
    ValueError
        Naming the line and the first token that is not a number (``float`` would
        read ``1_5`` as 15), or for rows of different lengths; the caller names the file.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).
    .. [2] Python's ``float``: PEP 515 (underscores in numeric literals), which ``float``
           and ``int`` accept in strings too.

    Examples
    --------
    >>> number_table([(1, ["0", "-.5", "1e0"])]).tolist()
    [[0.0, -0.5, 1.0]]
    >>> number_table([(1, ["0", "0", "1"]), (2, ["1_5", "0", "0.8"])])
    Traceback (most recent call last):
    ...
    ValueError: line 2: '1_5' is not a number
    """
    for line, tokens in rows:
        bad = next((token for token in tokens if not _is_number(token)), None)
        if bad is not None:
            raise ValueError(f"line {line}: {bad!r} is not a number")
    return np.asarray([tokens for _, tokens in rows], dtype=np.float64)


def _json_numbers(data, where: str = ""):
    """``data`` (parsed JSON), raising ValueError at the first leaf that is not a JSON number
    (a string ``"0.5"`` or ``true`` was read as 0.5 or 1)."""
    if isinstance(data, list):
        for i, item in enumerate(data):
            _json_numbers(item, f"{where}[{i}]")
    elif isinstance(data, bool) or not isinstance(data, (int, float)):
        raise ValueError(f"{where or 'the file'}: {data!r} is not a number")
    return data


def _without_header(rows: list[list[str]]) -> list[list[str]]:
    """``rows`` (the tokens of a text table's lines) less a first line of column names.

    A first line is a header when none of its tokens is a number and it names as
    many columns as the line after it holds numbers (``x,y,z`` over ``0,0,1``);
    anything else is left to fail as a row that is not numbers.

    Examples
    --------
    >>> _without_header([["x", "y", "z"], ["0", "0", "1"]])
    [['0', '0', '1']]
    >>> _without_header([["x", "y"], ["0", "0", "1"]])  # not the table's columns: left as it is
    [['x', 'y'], ['0', '0', '1']]
    """
    if len(rows) > 1 and not any(_is_number(token) for token in rows[0]) and len(rows[0]) == len(rows[1]) \
            and all(_is_number(token) for token in rows[1]):
        return rows[1:]
    return rows


_COLOUR_NAMES = {"red": "r", "green": "g", "blue": "b"}


def _named_order(header: list[str], axes: str) -> list[int] | None:
    """The column of each of ``axes`` (``"xyz"`` or ``"rgb"``) that a header line names, or None
    where it does not name each once (``x y z``, ``lx,ly,lz``, ``B G R``, ``blue green red``).

    Examples
    --------
    >>> _named_order(["b", "g", "r"], "rgb"), _named_order(["lx", "ly", "lz"], "xyz")
    ([2, 1, 0], [0, 1, 2])
    >>> _named_order(["u", "v", "w"], "xyz") is None
    True
    """
    names = [_COLOUR_NAMES.get(t.casefold(), t.casefold()) for t in header]
    if len(names) != len(axes) or len({n[:-1] for n in names}) != 1 or sorted(n[-1] for n in names) != sorted(axes):
        return None
    return [[n[-1] for n in names].index(axis) for axis in axes]


def _json_table(text: str, what: str) -> np.ndarray:
    """A JSON list of rows, or the ``directions`` or ``intensities`` (the last word of ``what``) of an object."""
    data = json.loads(text)
    where = ""
    if isinstance(data, dict):
        where = what.split()[-1]
        if where not in data:  # an intensities file of directions alone was read as intensities
            raise ValueError(f"no {where!r} key; keys: {', '.join(map(str, data)) or 'none'}")
        data = data[where]
    return np.asarray(_json_numbers(data, where), dtype=np.float64)


def _text_table(text: str, what: str) -> np.ndarray:
    rows = [(number, line.split()) for number, line in enumerate(text.replace(",", " ").splitlines(), 1)
            if line.strip() and not line.lstrip().startswith("#")]
    # A spreadsheet's CSV names its columns first; columns named in another order (z,y,x; b,g,r)
    # are read by their names, not their places.
    order = None
    if len(_without_header([tokens for _, tokens in rows])) < len(rows):
        order = _named_order(rows[0][1], "xyz" if "directions" in what else "rgb")
        rows = rows[1:]
    # A lone count line first (the UW layout) is not a row of the table.
    if len(rows) > 1 and len(rows[0][1]) == 1 and len(rows[1][1]) > 1 and COUNT.fullmatch(rows[0][1][0]):
        if int(rows[0][1][0]) != len(rows) - 1:
            raise ValueError(f"the count line says {rows[0][1][0]}, {len(rows) - 1} rows follow")
        rows = rows[1:]
    table = number_table(rows)
    return table[:, order] if order is not None and table.ndim == 2 else table


def _read_table(path, what: str) -> np.ndarray:
    path = Path(path)
    text = read_text(path, f"{what} file")
    try:
        table = _json_table(text, what) if path.suffix.lower() == ".json" else _text_table(text, what)
    except (ValueError, TypeError) as exc:  # json.JSONDecodeError is a ValueError
        raise PhotostereoError(f"{path}: cannot parse {what} ({exc})") from None
    if table.ndim == 1:
        table = table[:, None]
    if table.ndim != 2 or table.size == 0:
        raise PhotostereoError(f"{path}: {what} file holds no table of numbers")
    if not np.all(np.isfinite(table)):
        raise PhotostereoError(f"{path}: {what} contain NaN or infinite values")
    return table


def check_light_directions(directions: np.ndarray, name: str) -> np.ndarray:
    """Validate (K, 3) light directions; return them normalised to unit length.

    Zero-length vectors and lights at or below the horizon (z <= 0) are errors;
    vectors that are not unit length are normalised with a :class:`~photostereo.errors.PhotostereoWarning`
    (the rule is :func:`photostereo.conventions.check_light_directions`).

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".
    .. [2] The error convention of the README, section "Python API" (one-line messages
           naming the file).

    Examples
    --------
    >>> import warnings
    >>> from photostereo.io import check_light_directions
    >>> with warnings.catch_warnings():
    ...     warnings.simplefilter("ignore")  # it warns that it normalised them
    ...     lights = check_light_directions([[0.0, 0.0, 2.0], [0.0, 0.6, 0.8], [0.6, 0.0, 0.8]], "lights.txt")
    >>> lights[0].tolist()
    [0.0, 0.0, 1.0]
    """
    return conventions.check_light_directions(name, directions, normalise=True)


def check_light_set(unit: np.ndarray, name: str) -> None:
    """Raise unless (K, 3) unit lights can determine a normal: K >= 3, well conditioned.

    Parameters
    ----------
    unit : (K, 3) float64
        Unit vectors toward the lights.
    name : str
        The file or parameter, for the message.

    Raises
    ------
    PhotostereoError
        Fewer than :data:`MIN_LIGHTS` lights, or a condition number above :data:`MAX_LIGHT_CONDITION`.

    References
    ----------
    .. [1] The lights of the README, section "Notation and conventions", and
           :data:`MAX_LIGHT_CONDITION` for the bound's figures (DiLiGenT 3.2, UW 6.4).

    Examples
    --------
    >>> from photostereo.io import check_light_set
    >>> from photostereo.errors import PhotostereoError
    >>> import numpy as np
    >>> check_light_set(np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8]]), "lights.txt")
    >>> try:
    ...     check_light_set(np.array([[0.0, 0.0, 1.0]] * 3), "lights.txt")
    ... except PhotostereoError as error:
    ...     print(error)
    lights.txt: the light set is rank-deficient or nearly coplanar (condition number inf, at most 100 usable)
    """
    if unit.shape[0] < MIN_LIGHTS:
        raise PhotostereoError(f"{name}: {unit.shape[0]} light(s); photometric stereo needs at least {MIN_LIGHTS}")
    s = np.linalg.svd(unit, compute_uv=False)
    condition = float(s[0] / s[-1]) if s[-1] > 1e-300 else float("inf")
    if not condition <= MAX_LIGHT_CONDITION:
        raise PhotostereoError(f"{name}: the light set is rank-deficient or nearly coplanar "
                               f"(condition number {condition:.3g}, at most {MAX_LIGHT_CONDITION:g} usable)")


def read_light_directions(path) -> np.ndarray:
    """Read light directions (K, 3) float64 unit from txt, csv or json.

    A first line holding just the count (the UW ``lights.txt`` layout) is skipped.
    The set must hold at least 3 lights and be well conditioned (:func:`check_light_set`).

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).
    .. [2] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import read_light_directions
    >>> _ = (folder / "lights.txt").write_text("0 0 1\\n0.6 0 0.8\\n0 0.6 0.8\\n")
    >>> read_light_directions(folder / "lights.txt").round(12).tolist()
    [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8]]
    >>> tmp.cleanup()

    """
    table = _read_table(path, "light directions")
    if table.shape[1] != 3:
        raise PhotostereoError(f"{path}: expected 3 numbers per row, got {table.shape[1]}")
    unit = check_light_directions(table, str(path))
    check_light_set(unit, str(path))
    return unit


INTENSITY_RANGE = (1e-12, 1e12)
"""Light intensities outside this range are refused: images are float32, whose normal
numbers span 1.2e-38 to 3.4e38, and with intensities in this range every divided value
(full scale, or one 16-bit step, over an intensity) and its square stay inside it."""


def check_intensities(intensities: np.ndarray, name: str) -> None:
    """Raise unless every intensity of (K, C) is finite, positive and within :data:`INTENSITY_RANGE`."""
    if not np.all(np.isfinite(intensities)) or np.any(intensities <= 0):
        raise PhotostereoError(f"{name}: every intensity must be positive and finite")
    low, high = INTENSITY_RANGE
    outside = (intensities < low) | (intensities > high)
    if outside.any():
        row = int(np.flatnonzero(outside.any(axis=1))[0])
        worst = intensities[row][outside[row]][0]
        raise PhotostereoError(f"{name}: intensity {worst:.3g} of light {row + 1} is outside {low:g} to {high:g}, "
                               f"the range in which the divided float32 images neither overflow nor underflow "
                               f"({int(outside.sum())} value(s) outside)")


def read_light_intensities(path, num_lights: int) -> np.ndarray:
    """Read per-light intensities (K, 1) or (K, 3) float64, all positive (:func:`check_intensities`).

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import read_light_intensities
    >>> _ = (folder / "light_intensities.txt").write_text("1 1 1\\n0.5 0.6 0.7\\n")
    >>> read_light_intensities(folder / "light_intensities.txt", 2).tolist()
    [[1.0, 1.0, 1.0], [0.5, 0.6, 0.7]]
    >>> tmp.cleanup()

    """
    table = _read_table(path, "light intensities")
    if table.shape[0] != num_lights:
        raise PhotostereoError(f"{path}: {table.shape[0]} intensities for {num_lights} lights")
    if table.shape[1] not in (1, 3):
        raise PhotostereoError(f"{path}: expected 1 or 3 intensities per row, got {table.shape[1]}")
    check_intensities(table, str(path))
    return table


def read_carried_intensities(lights_path, num_lights: int) -> np.ndarray | None:
    """The intensities a lights JSON carries beside its directions, or None.

    A lights file ``{"directions": [...], "intensities": [...]}`` holds both; any
    other lights file (txt, csv, a JSON list or an object without ``intensities``)
    holds none. They are read and checked as an intensities file's are
    (:func:`read_light_intensities`).

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import json, tempfile
    >>> from pathlib import Path
    >>> from photostereo.io import read_carried_intensities
    >>> tmp = tempfile.TemporaryDirectory()
    >>> path = Path(tmp.name) / "lights.json"
    >>> lights = {"directions": [[0, 0, 1], [0.6, 0, 0.8], [0, 0.6, 0.8]], "intensities": [1, 0.5, 2]}
    >>> _ = path.write_text(json.dumps(lights))
    >>> read_carried_intensities(path, 3).tolist()
    [[1.0], [0.5], [2.0]]
    >>> tmp.cleanup()
    """
    path = Path(lights_path)
    if path.suffix.lower() != ".json":
        return None
    try:
        data = json.loads(read_text(path, "light directions file"))
    except ValueError:  # reported by read_light_directions, which reads the file first
        return None
    if not isinstance(data, dict) or "intensities" not in data:
        return None
    return read_light_intensities(path, num_lights)


def _agreed_intensities(lights_path, carried, intens_path, num_lights: int):
    """The stack's intensities and their file: ``intens_path``'s, else those ``lights_path`` carried.

    Both there (and not one file) they must agree (relative 1e-6, a (K, 1) column against each
    channel), else one line names both files and the first light that differs.
    """
    separate = read_light_intensities(intens_path, num_lights) if intens_path is not None else None
    if carried is None or separate is not None and os.path.abspath(intens_path) == os.path.abspath(lights_path):
        return separate, intens_path
    if separate is None:
        return carried, lights_path
    ours, theirs = np.broadcast_arrays(carried, separate)
    differ = ~np.isclose(ours, theirs, rtol=1e-6, atol=0.0)
    if differ.any():
        k = int(np.flatnonzero(differ.any(axis=1))[0])
        raise PhotostereoError(f"{lights_path}: its intensities differ from those of {intens_path} (light {k + 1}: "
                               f"{np.round(ours[k], 6).tolist()} against {np.round(theirs[k], 6).tolist()}); "
                               "give the intensities in one of them")
    return separate, intens_path


# --------------------------------------------------------------------------- stacks

MIN_USABLE = 3
"""Observations a pixel needs that are neither dark nor saturated."""


def expand_intensities(light_intensities, num_lights: int, channels: int, name: str = "light intensities") -> np.ndarray:
    """(K, C) float64 intensities from (K, 1), (K, 3) or None (ones).

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> from photostereo.io import expand_intensities
    >>> expand_intensities(None, 2, 3).tolist(), expand_intensities([[2.0], [4.0]], 2, 3).tolist()
    ([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]], [[2.0, 2.0, 2.0], [4.0, 4.0, 4.0]])
    """
    if light_intensities is None:
        return np.ones((num_lights, channels))
    intensities = check_numbers(name, light_intensities)
    if intensities.ndim not in (1, 2):
        raise PhotostereoError(f"{name}: shape {intensities.shape}, expected ({num_lights}, {channels})")
    if intensities.ndim == 1:
        intensities = intensities[:, None]
    if intensities.shape[1] == 1 and channels == 3:
        intensities = np.repeat(intensities, 3, axis=1)
    if intensities.shape[1] == 3 and channels == 1:
        intensities = intensities @ BT601_WEIGHTS[:, None]
    if intensities.shape != (num_lights, channels):
        raise PhotostereoError(f"{name}: shape {intensities.shape}, expected ({num_lights}, {channels})")
    check_intensities(intensities, name)
    return intensities


MIN_SENSOR_BITS = 8
"""The fewest significant bits :func:`white_level` takes for a sensor's."""

SENSOR_FULL_SCALES = frozenset([2 ** bits - 1 for bits in range(MIN_SENSOR_BITS, 16)]
                               + [65536 - 2 ** (16 - bits) for bits in range(MIN_SENSOR_BITS, 16)])
"""The 16-bit values at which a sensor of ``b`` bits (``MIN_SENSOR_BITS <= b <= 15``) clips:
``2^b - 1``, stored as it is, or ``65536 - 2^(16 - b)``, shifted to the top bits."""


def white_level(peak: int, dtype) -> float:
    """The raw value at which a stack's sensor clipped: full scale, or below it for a 16-bit
    file that holds a sensor of fewer bits.

    A 10-, 12- or 14-bit camera's values in a 16-bit file top out at ``2^b - 1`` (stored
    as they are, 4095 for 12 bits) or at ``65536 - 2^(16 - b)`` (shifted to the top bits,
    65520), never at 65535, so full scale alone never flags their clipped highlights
    (a sphere with 35% of its observations clipped at 4095: robust Lambertian 5.15 deg
    against 0.053 with them flagged). So where the stack's largest value has that bit
    pattern, one of :data:`SENSOR_FULL_SCALES` (``b`` from :data:`MIN_SENSOR_BITS` to 15)
    above the dark level, it is taken for the white level. Contiguous set bits alone are
    not the pattern: 32766 (``0x7FFE``) or 32764 are no sensor's full scale, and random
    16-bit images that topped out there were flagged. Unclipped 16-bit data whose largest
    value happens to have the pattern (15 of the 65,534 values below full scale, 8 of
    them from 32,768 up) lose only their observations at that value, which are the
    stack's brightest.

    Parameters
    ----------
    peak : int
        The largest raw value of the stack.
    dtype : numpy dtype
        Its pixel type.

    Returns
    -------
    level : float
        Raw values at or above it are saturated: ``peak`` where it is such a sensor's
        full scale, else :func:`full_scale` (8-bit and float stacks always).

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import white_level
    >>> white_level(4095, np.uint16), white_level(65520, np.uint16), white_level(4000, np.uint16)
    (4095.0, 65520.0, 65535.0)
    >>> white_level(65535, np.uint16), white_level(127, np.uint8), white_level(32766, np.uint16)
    (65535.0, 255.0, 65535.0)
    """
    scale = full_scale(dtype)
    peak = int(peak)
    if np.dtype(dtype) == np.uint16 and peak in SENSOR_FULL_SCALES and peak > scale * DARK_FRACTION:
        return float(peak)
    return scale


def check_white_level(level: float | None, dtype, name: str) -> None:
    """Raise unless a given white level (``--white-level``) fits integer images of ``dtype``:
    above their dark level (:data:`DARK_FRACTION` of full scale), at most full scale.

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.io import check_white_level
    >>> check_white_level(15359, np.uint16, "001.png")
    >>> try:
    ...     check_white_level(300, np.uint8, "001.png")
    ... except PhotostereoError as error:
    ...     print(error)
    --white-level 300: 001.png is 8-bit, whose values run to 255
    """
    if level is None:
        return
    scale = full_scale(dtype)
    if np.dtype(dtype).kind == "f":
        raise PhotostereoError(f"--white-level {level:g}: {name} is float ({np.dtype(dtype)}), whose values have no "
                               "white level")
    if level > scale:
        raise PhotostereoError(f"--white-level {level:g}: {name} is {_depth_words(dtype)}, whose values run to "
                               f"{scale:g}")
    if level <= scale * DARK_FRACTION:
        raise PhotostereoError(f"--white-level {level:g}: at or below the dark level of {name}, "
                               f"{math.floor(scale * DARK_FRACTION)}")


def clipped_frames(images: np.ndarray, intensities: np.ndarray, level: float, dtype, srgb: bool = False) -> np.ndarray:
    """Where converted frames hold a raw value at or above ``level`` in any channel.

    :func:`convert_raw`'s conversion is strictly increasing in the raw value (the
    quotients of consecutive 16-bit values by full scale are 1.5e-5 apart, far above
    float32's rounding), so ``raw >= level`` is exactly ``image >= conversion(level)``,
    the level converted by :func:`convert_raw` itself under each light: the flags of
    :func:`raw_flags` at the level, found after conversion.

    Parameters
    ----------
    images : (K, H, W, C) float32
        Frames as :func:`convert_raw` makes them.
    intensities : (K, C) float
        Their light intensities.
    level : float
        Raw white level.
    dtype : numpy dtype
        The raw pixel type (integer).
    srgb : bool
        The frames were sRGB-linearised (8- or 16-bit).

    Returns
    -------
    clipped : (K, H, W) bool

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import clipped_frames, convert_raw
    >>> raw = np.array([[[[4095], [4094]]]], np.uint16)
    >>> images, _, _ = convert_raw(raw, np.array([[[[0.5]]]]))
    >>> clipped_frames(images, np.array([[0.5]]), 4095.0, np.uint16).tolist()
    [[[True, False]]]
    """
    intensities = np.asarray(intensities)
    # the least integer raw value at the level, as a one-pixel frame under each light
    at_level = np.full((intensities.shape[0], 1, intensities.shape[1]), math.ceil(level), dtype=dtype)
    threshold = convert_raw(at_level, intensities[:, None, :], srgb)[0][:, 0]  # (K, C)
    clipped = np.empty(images.shape[:-1], dtype=bool)
    for k in range(images.shape[0]):  # a frame at a time: no (K, H, W, C) temporary
        np.any(images[k] >= threshold[k], axis=-1, out=clipped[k])
    return clipped


def warn_white_level(name: str, level: float, clipped: int, total: int) -> None:
    """The one warning that a stack's white level is below full scale, with its clipped share.

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import warnings
    >>> from photostereo.io import warn_white_level
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     warn_white_level("images", 4095.0, 25, 100)
    >>> print(caught[0].message)  # doctest: +ELLIPSIS
    images: 16-bit values top out at 4095, ... (25 observations, 25.00% of the mask's, flagged saturated)
    """
    warnings.warn(f"{name}: 16-bit values top out at {level:g}, a sensor's full scale below 65535: read as "
                  f"clipped there ({clipped} observations, {clipped / max(total, 1):.2%} of the mask's, "
                  "flagged saturated)", PhotostereoWarning, stacklevel=3)


def raw_flags(raw: np.ndarray, saturated: np.ndarray | None = None, dark: np.ndarray | None = None,
              white: float | None = None):
    """Saturated (any channel at full scale, or at ``white``) and dark (every channel at most
    :data:`DARK_FRACTION` of full scale) flags of raw values (..., C); two (...) bool,
    written into ``saturated`` and ``dark`` when given.

    Float images (e.g. HDR TIFF) have no full scale, so none of their values is
    saturated (NaN and infinity are refused when they are decoded); dark is at
    most :data:`DARK_FRACTION` of 1.
    ``white`` (a raw value, :func:`white_level`) takes the place of full scale as
    the level of saturation, for integer images.

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import raw_flags
    >>> saturated, dark = raw_flags(np.array([[[255, 0, 0], [1, 1, 0], [100, 100, 100]]], np.uint8))
    >>> saturated.tolist(), dark.tolist()
    ([[True, False, False]], [[False, True, False]])
    """
    scale = full_scale(raw.dtype)
    brightest = raw[..., 0]
    for c in range(1, raw.shape[-1]):  # faster than a reduction over a short last axis
        brightest = np.maximum(brightest, raw[..., c])
    if saturated is None:
        saturated = np.empty(brightest.shape, dtype=bool)
    if dark is None:
        dark = np.empty(brightest.shape, dtype=bool)
    if raw.dtype.kind == "f":
        saturated[...] = False
    else:
        np.greater_equal(brightest, scale if white is None else white, out=saturated)
    np.less_equal(brightest, scale * DARK_FRACTION, out=dark)
    return saturated, dark


def check_srgb(dtype, srgb: bool, name: str) -> None:
    """Raise when sRGB linearisation is asked for images that are not 8- or 16-bit integers.

    An encoding's code values are fractions of full scale, so 8-bit and 16-bit files
    (an editor's 16-bit sRGB export) are linearised alike; float images hold radiance
    already (HDR, EXR, a raw converter's float output).

    References
    ----------
    .. [1] IEC 61966-2-1:1999, Multimedia systems and equipment - Colour measurement and
           management - sRGB.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.io import check_srgb
    >>> check_srgb(np.uint8, True, "--srgb")
    >>> check_srgb(np.uint16, True, "--srgb")
    >>> try:
    ...     check_srgb(np.float32, True, "--srgb")
    ... except PhotostereoError as error:
    ...     print(type(error).__name__)
    PhotostereoError
    """
    if srgb and np.dtype(dtype) not in (np.uint8, np.uint16):
        raise PhotostereoError(f"srgb (--srgb): {name} is {_depth_words(dtype)} ({np.dtype(dtype)}); sRGB "
                               "linearisation is for 8- and 16-bit encoded images, float ones are read as linear")


def convert_raw(raw: np.ndarray, intensities: np.ndarray, srgb: bool = False, out=None, white: float | None = None):
    """Raw values to linear radiance with the intensities divided out, plus the flags.

    Elementwise, so converting a whole frame or a band of rows gives the same bits.

    Parameters
    ----------
    raw : (..., C) uint8, uint16 or float32
    intensities : (..., C) float
        Broadcast against ``raw`` (e.g. (C,) for one frame, (K, 1, 1, C) for a band).
    srgb : bool
        Linearise sRGB-encoded values.
    out : (images, saturated, dark), optional
        Arrays of the shapes and dtypes returned, written in place (e.g. one frame
        of a stack), so that no temporary of the frame's size is made.
    white : float, optional
        Raw white level (:func:`white_level`), full scale by default.

    Returns
    -------
    images : (..., C) float32
        ``max(raw / full_scale, 0) / intensity``.
    saturated : (...) bool
        Any channel at full scale (or ``white``).
    dark : (...) bool
        Every channel at or below :data:`DARK_FRACTION` of full scale.

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".
    .. [2] IEC 61966-2-1:1999, Multimedia systems and equipment - Colour measurement and
           management - sRGB.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import convert_raw
    >>> images, saturated, dark = convert_raw(np.array([[[255], [51]]], np.uint8), np.array([[0.5]]))
    >>> images.astype(float).round(3).tolist(), saturated.tolist(), dark.tolist()
    ([[[2.0], [0.4]]], [[True, False]], [[False, False]])
    """
    frame, saturated, dark = out if out is not None else (np.empty(raw.shape, dtype=np.float32), None, None)
    saturated, dark = raw_flags(raw, saturated, dark, white)
    # float32 division of the exact float32 values of the raw integers, straight into place.
    np.divide(raw, np.float32(full_scale(raw.dtype)), out=frame, dtype=np.float32)
    if srgb:
        frame[...] = srgb_to_linear(frame)
    if raw.dtype.kind == "f":  # clip at 0 as the DiLiGenT baseline does (float inputs may carry negative noise)
        np.maximum(frame, 0.0, out=frame)
    _divide_channels(frame, np.asarray(intensities).astype(np.float32))
    return frame, saturated, dark


def _divide_channels(frame: np.ndarray, divisor: np.ndarray) -> None:
    """``frame /= divisor`` in place: (..., W, C) float32 by a float32 divisor broadcast against it.

    One frame's (C,) divisor is laid out as a row of W * C, which NumPy divides
    with its vector loop; broadcast along a last axis of 3 it takes ten times longer.
    The quotients are the same bits either way.
    """
    if divisor.ndim <= 1 and frame.ndim >= 2 and frame.flags.c_contiguous:
        width, channels = frame.shape[-2:]
        rows = frame.reshape(-1, width * channels)
        rows /= np.tile(np.broadcast_to(divisor, (channels,)), width)
    else:
        frame /= divisor


_COMPILED_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))
"""Pixel types :func:`_convert_frame` converts (what :func:`decode_image` returns)."""


def _reference_frame(raw, intensities, srgb, mask_pixels, frame, saturated, dark, usable) -> tuple[int, int, int]:
    """:func:`_convert_frame` in NumPy (:func:`convert_raw`, then the mask's flags): its reference,
    and the path of pixel types it does not compile. ``mask_pixels`` (P,) int, the mask's flat indices."""
    convert_raw(raw, intensities, srgb, out=(frame, saturated, dark))
    dark_in = dark.reshape(-1)[mask_pixels]
    saturated_in = saturated.reshape(-1)[mask_pixels]
    np.logical_not(dark_in | saturated_in, out=usable)
    peak = int(max(raw.max(), 0)) if raw.dtype.kind in "ui" else 0
    return int(np.count_nonzero(dark_in)), int(np.count_nonzero(saturated_in)), peak


def _convert_frame(raw, intensities, srgb, mask, frame, saturated, dark, usable) -> tuple[int, int, int]:
    """:func:`convert_raw` of one image into its frame, with its flags inside the mask, in one pass.

    A compiled pass (:mod:`photostereo._load_kernels`) that releases the GIL, so that
    frames convert while other threads decode; the same bits as :func:`convert_raw`.

    Parameters
    ----------
    raw : (H, W, C) uint8, uint16 or float32
    intensities : (C,) float
    srgb : bool
        Linearise sRGB-encoded (8- or 16-bit) values.
    mask : (H, W) bool
    frame : (H, W, C) float32, C-contiguous
        Written: :func:`convert_raw`'s images.
    saturated, dark : (H, W) bool
        Written: :func:`convert_raw`'s flags.
    usable : (P,) bool
        Written: neither dark nor saturated, for the P mask pixels in row-major order.

    Returns
    -------
    dark_inside, saturated_inside : int
        Dark and saturated pixels inside the mask.
    peak : int
        The frame's largest raw value, for :func:`white_level` (0 for float images).

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import _convert_frame
    >>> raw = np.array([[[255], [51], [0]]], np.uint8)
    >>> frame, saturated, dark = np.empty((1, 3, 1), np.float32), np.empty((1, 3), bool), np.empty((1, 3), bool)
    >>> usable = np.empty(2, bool)
    >>> _convert_frame(raw, np.array([0.5]), False, np.array([[True, True, False]]), frame, saturated, dark,
    ...                usable)
    (0, 1, 255)
    >>> frame.astype(float).round(3).tolist(), usable.tolist(), dark.tolist()
    ([[[2.0], [0.4], [0.0]]], [False, True], [[False, False, True]])
    """
    from photostereo import _load_kernels

    raw, mask = np.ascontiguousarray(raw), np.ascontiguousarray(mask)  # no copies for decoded images
    divisor = np.tile(np.asarray(intensities).astype(np.float32), raw.shape[1])  # the row of _divide_channels
    scale = full_scale(raw.dtype)
    saturated_at, dark_at = _flag_thresholds(raw.dtype)
    peak = np.zeros(1, dtype=raw.dtype)
    counts = _load_kernels.convert_frame(raw, _srgb_table(raw.dtype) if srgb else None, np.float32(scale), raw.dtype.kind == "f",
                                         divisor, saturated_at, dark_at, mask, frame, saturated, dark, usable, peak)
    return int(counts[0]), int(counts[1]), int(peak[0]) if raw.dtype.kind in "ui" else 0


def _flag_thresholds(dtype, white: float | None = None):
    """:func:`raw_flags`' saturation and dark levels as scalars of the raw ``dtype``, for the compiled
    flags: a raw value at or above the first (NaN for float images: never) is saturated, one at or
    below the second dark."""
    dtype = np.dtype(dtype)
    scale = full_scale(dtype)
    if dtype.kind == "f":  # as NumPy compares float32 with a Python float: in float32; never saturated
        return np.float32(np.nan), np.float32(scale * DARK_FRACTION)
    # exact integers of raw's type: no float64 comparison (flags 0.3 ms a frame, not 0.5); an integer is at
    # or above a level when it is at or above the level's ceiling
    return (dtype.type(math.ceil(scale if white is None else white)),
            dtype.type(math.floor(scale * DARK_FRACTION)))


def flag_frame(raw: np.ndarray, mask: np.ndarray, usable: np.ndarray,
               white: float | None = None) -> tuple[int, int, int]:
    """:func:`raw_flags` of one image inside the mask, and its largest value, in one pass.

    For images kept raw (the banded loader's cache): the flags and the peak of
    :func:`_convert_frame` without the conversion, by the same compiled row pass
    (:mod:`photostereo._load_kernels`, which releases the GIL); NumPy for the pixel
    types it does not compile.

    Parameters
    ----------
    raw : (H, W, C) uint8, uint16 or float32 (or another type of :func:`raw_flags`)
    mask : (H, W) bool
    usable : (P,) bool
        Written: neither dark nor saturated, for the P mask pixels in row-major order.
    white : float, optional
        Raw white level (:func:`white_level`), full scale by default.

    Returns
    -------
    dark_inside, saturated_inside : int
        Dark and saturated pixels inside the mask.
    peak : int
        The image's largest raw value, for :func:`white_level` (0 for float images).

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import flag_frame
    >>> usable = np.empty(2, bool)
    >>> flag_frame(np.array([[[40950], [5100], [0]]], np.uint16), np.array([[True, True, False]]), usable, white=40950)
    (0, 1, 40950)
    >>> usable.tolist()
    [False, True]
    """
    h, w = raw.shape[:2]
    if raw.dtype not in _COMPILED_DTYPES:
        saturated, dark = raw_flags(raw, white=white)
        saturated, dark = saturated[mask], dark[mask]
        np.logical_not(saturated | dark, out=usable)
        peak = int(max(raw.max(), 0)) if raw.dtype.kind in "ui" else 0
        return int(np.count_nonzero(dark)), int(np.count_nonzero(saturated)), peak
    from photostereo import _load_kernels

    raw, mask = np.ascontiguousarray(raw), np.ascontiguousarray(mask)
    saturated_at, dark_at = _flag_thresholds(raw.dtype, white)
    peak = np.zeros(1, dtype=raw.dtype)
    counts = _load_kernels.flag_frame(raw, saturated_at, dark_at, mask, np.empty((h, w), dtype=bool),
                                      np.empty((h, w), dtype=bool), usable, peak)
    return int(counts[0]), int(counts[1]), int(peak[0]) if raw.dtype.kind in "ui" else 0


@functools.lru_cache(maxsize=2)
def _srgb_table(dtype) -> np.ndarray:
    """(256,) or (65536,) float32, read-only: :func:`convert_raw`'s linearised value of each uint8 or
    uint16 value."""
    dtype = np.dtype(dtype)
    table = srgb_to_linear(np.divide(np.arange(int(full_scale(dtype)) + 1, dtype=dtype), np.float32(full_scale(dtype)),
                                     dtype=np.float32))
    table.flags.writeable = False
    return table


def check_observations(usable_counts: np.ndarray, dark: int, saturated: int, total: int, name: str) -> None:
    """Raise when no pixel has :data:`MIN_USABLE` usable observations.

    Parameters
    ----------
    usable_counts : (P,) int
        Per mask pixel, the observations neither dark nor saturated.
    dark, saturated, total : int
        Observation counts inside the mask.
    name : str
        The stack, for the message.

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".
    .. [2] The error convention of the README, section "Python API" (one-line messages
           naming the file).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.io import check_observations
    >>> try:
    ...     check_observations(np.array([2, 1, 0]), dark=10, saturated=2, total=12, name="images")
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    images: no pixel inside the mask has 3 observations that are neither dark nor saturated (83% dark, 17% saturated)
    """
    if usable_counts.size and int(usable_counts.max()) >= MIN_USABLE:
        return
    if total and dark == total:
        raise PhotostereoError(f"{name}: every observation inside the mask is dark "
                               f"(at most {DARK_FRACTION:.3g} of full scale): under-exposed stack?")
    if total and saturated == total:
        raise PhotostereoError(f"{name}: every observation inside the mask is saturated: over-exposed stack?")
    raise PhotostereoError(f"{name}: no pixel inside the mask has {MIN_USABLE} observations that are neither "
                           f"dark nor saturated ({dark / max(total, 1):.0%} dark, {saturated / max(total, 1):.0%} saturated)")


def build_stack(
    raw_images: list[np.ndarray],
    light_directions: np.ndarray,
    light_intensities: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    normals_gt: np.ndarray | None = None,
    names: list[str] | None = None,
    srgb: bool = False,
    source: dict | None = None,
) -> ImageStack:
    """Turn raw decoded images into an :class:`ImageStack`.

    Parameters
    ----------
    raw_images : list of (H, W, C) uint8, uint16 or float32
        All of one size, channel count and bit depth.
    light_directions : (K, 3) float
        Normalised (with a warning) when not unit; at least 3, well conditioned.
    light_intensities : (K, 1) or (K, C) float, optional
        Divided out per light and channel; ones when absent.
    mask : (H, W) bool, optional
        All pixels when absent.
    normals_gt : (H, W, 3) float, optional
    names : list of str, optional
        What to call each image in error messages.
    srgb : bool
        Linearise sRGB-encoded 8- or 16-bit images.
    source : dict, optional

    Returns
    -------
    stack : ImageStack

    Raises
    ------
    PhotostereoError
        Mismatched images, bad lights, a mask of another size or empty, or a
        stack in which no pixel has 3 usable (neither dark nor saturated) observations.

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import build_stack
    >>> raw = [np.full((4, 4, 1), value, np.uint8) for value in (100, 120, 140, 255, 0)]
    >>> stack = build_stack(raw, [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [-0.6, 0.0, 0.8], [0.0, -0.6, 0.8]])
    >>> stack.num_lights, int(stack.saturated.sum()), int(stack.dark.sum())
    (5, 16, 16)
    """
    check_type("raw_images", raw_images, (list, tuple), "a list of (H, W, C) arrays")
    check_type("names", names, (list, tuple), "a list of str", optional=True)
    check_type("source", source, dict, "a dict", optional=True)
    k = len(raw_images)
    names = names or [f"image {i + 1}" for i in range(k)]
    if len(names) != k:
        raise PhotostereoError(f"names: {len(names)} names for {k} images")
    info = dict(source or {})
    stack_name = str(info.get("folder") or info.get("listing") or "images")
    if k == 0:
        raise PhotostereoError(f"{stack_name}: the stack has no images")
    raw_images = [check_array(name, img, ("H", "W", "C"), dtype_kind="uif") for name, img in zip(names, raw_images)]
    for name, img in zip(names, raw_images):
        check_same_format(name, img, names[0], raw_images[0])
    assembly = _StackAssembly(names, light_directions, light_intensities, srgb, info, lambda h, w: mask)
    for i, img in enumerate(raw_images):
        problem = assembly.add(i, img)
        if problem is not None:
            raise problem
    return assembly.stack(normals_gt)


class _FrameAssembly:
    """Decoded images taken in one at a time, from the decoding threads (``iter_images(..., then=add)``).

    The first image (index 0) fixes the size, channel count and pixel type and
    lays out what the others go into (:meth:`_lay_out`, which sets ``first``);
    the others wait for that, are checked against it, then go in (:meth:`_fill`).

    Parameters
    ----------
    names : list of str
        The K images, for messages.
    """

    def __init__(self, names: list[str]):
        self.names = names
        self.first = None
        self.laid_out = threading.Event()

    def _lay_out(self, first: np.ndarray) -> None:
        raise NotImplementedError

    def _fill(self, index: int, raw: np.ndarray) -> PhotostereoError | None:
        raise NotImplementedError

    def add(self, index: int, raw) -> PhotostereoError | None:
        """Take in decoded image ``index`` (image 0 first lays out the rest).

        ``raw`` is the (H, W, C) image, or the exception that decoding it raised.

        Returns
        -------
        problem : PhotostereoError or None
            What is wrong with this image, or with the stack as image 0 fixes it;
            None for the other images when image 0 had a problem (it is raised first).
        """
        if isinstance(raw, Exception):  # it did not decode: the others must not wait for it
            if index == 0:
                self.laid_out.set()
            return raw if isinstance(raw, PhotostereoError) else None
        if index == 0:
            try:
                self._lay_out(raw)
            except PhotostereoError as exc:
                return exc
            finally:
                self.laid_out.set()
        else:
            self.laid_out.wait()
            if self.first is None:
                return None
        try:
            check_same_format(self.names[index], raw, self.names[0], self.first)
        except PhotostereoError as exc:
            return exc
        return self._fill(index, raw)


class _StackAssembly(_FrameAssembly):
    """An :class:`ImageStack` filled one converted frame at a time, from any thread.

    The first image (index 0) fixes the size, channel count and pixel type: its
    :meth:`_lay_out` checks the lights, intensities and mask against it (as
    :func:`build_stack` documents) and allocates the stack; the other frames
    wait for that, then convert into their places.

    Parameters
    ----------
    names : list of str
        The K images, for messages.
    light_directions, light_intensities, srgb :
        As :func:`build_stack`.
    info : dict
        The stack's ``source``.
    mask_for : callable
        ``mask_for(h, w) -> mask or None``, called once the size is known.
    white : float, optional
        The raw white level given (``--white-level``); None: :func:`white_level` detects it.
    """

    def __init__(self, names: list[str], light_directions, light_intensities, srgb: bool, info: dict, mask_for,
                 white: float | None = None):
        super().__init__(names)
        self.light_directions, self.light_intensities = light_directions, light_intensities
        self.srgb, self.info, self.mask_for, self.white = srgb, info, mask_for, white
        self.stack_name = str(info.get("folder") or info.get("listing") or "images")
        self.images = None

    def _lay_out(self, first: np.ndarray) -> None:
        info, k = self.info, len(self.names)
        check_srgb(first.dtype, self.srgb, self.names[0])
        check_white_level(self.white, first.dtype, self.names[0])
        lights_name = str(info.get("light_directions") or "light directions")
        dirs = check_light_directions(self.light_directions, lights_name)
        if dirs.shape[0] != k:
            raise PhotostereoError(f"{lights_name}: {dirs.shape[0]} lights for {k} images")
        check_light_set(dirs, lights_name)
        h, w, c = first.shape
        intensities = expand_intensities(self.light_intensities, k, c,
                                         str(info.get("light_intensities") or "light intensities"))
        mask = self.mask_for(h, w)
        mask_name = str(info.get("mask") or "mask")
        if mask is None:
            mask = np.ones((h, w), dtype=bool)
        else:
            mask = check_array(mask_name, mask, (None, None))
            if mask.dtype.kind != "b":
                raise PhotostereoError(f"{mask_name}: dtype {mask.dtype}, expected bool (e.g. mask > 0)")
            if mask.shape != (h, w):
                raise PhotostereoError(f"{mask_name}: size {mask.shape[1]}x{mask.shape[0]}, images are {w}x{h}")
        if not mask.any():
            raise PhotostereoError(f"{mask_name}: no pixel is inside the mask")
        self.dirs, self.intensities, self.mask = dirs, intensities, mask
        self.mask_pixels = np.flatnonzero(mask)
        self.images = np.empty((k, h, w, c), dtype=np.float32)
        self.saturated = np.empty((k, h, w), dtype=bool)
        self.dark = np.empty((k, h, w), dtype=bool)
        self.usable = np.empty((k, self.mask_pixels.size), dtype=bool)  # inside the mask
        self.counts = np.zeros((k, 2), dtype=np.int64)  # dark, saturated inside the mask
        self.peaks = np.zeros(k, dtype=np.int64)  # each frame's largest value, for white_level
        self.first = first

    def _fill(self, index: int, raw: np.ndarray) -> PhotostereoError | None:
        """Convert image ``index`` into its frame."""
        name = self.names[index]
        out = (self.images[index], self.saturated[index], self.dark[index])
        if raw.dtype in _COMPILED_DTYPES:
            dark, saturated, peak = _convert_frame(raw, self.intensities[index], self.srgb, self.mask, *out,
                                                   self.usable[index])
        else:  # other pixel types of build_stack's arrays
            dark, saturated, peak = _reference_frame(raw, self.intensities[index], self.srgb, self.mask_pixels,
                                                     *out, self.usable[index])
        self.counts[index], self.peaks[index] = (dark, saturated), peak
        # Integer values over intensities within INTENSITY_RANGE are finite; float ones may overflow.
        if raw.dtype.kind == "f" and not np.isfinite(out[0]).all():
            return PhotostereoError(f"{name}: values not finite after dividing by its light intensities "
                                    f"{self.intensities[index].tolist()}")
        return None

    def _checked_normals(self, normals_gt) -> np.ndarray | None:
        """(H, W, 3) float32 ground truth of the images' size, facing the camera, or None."""
        from photostereo.evaluate import check_ground_truth_facing

        if normals_gt is None:
            return None
        info, (h, w) = self.info, self.first.shape[:2]
        normals_gt = check_array(str(info.get("normals_gt") or "normals_gt"), normals_gt, ("H", "W", "3"),
                                 dtype_kind="fiu").astype(np.float32)
        if normals_gt.shape != (h, w, 3):
            raise PhotostereoError(f"{info.get('normals_gt') or 'ground-truth normals'}: shape "
                                   f"{normals_gt.shape}, expected ({h}, {w}, 3)")
        check_ground_truth_facing(normals_gt, self.mask, info.get("normals_gt") or "ground-truth normals")
        return normals_gt

    def _flag_clipped(self) -> None:
        """Flag as saturated what reaches a :func:`white_level` below full scale (16-bit files of a
        sensor with fewer bits), recorded in the source as ``white_level``."""
        dtype = self.first.dtype
        level = white_level(int(self.peaks.max()), dtype) if self.white is None else self.white
        if level >= full_scale(dtype):
            return
        clipped = clipped_frames(self.images, self.intensities, level, dtype, self.srgb)
        np.logical_or(self.saturated, clipped, out=self.saturated)
        inside = clipped.reshape(clipped.shape[0], -1)[:, self.mask_pixels]
        self.usable &= ~inside
        self.counts[:, 1] = np.count_nonzero(self.saturated.reshape(clipped.shape[0], -1)[:, self.mask_pixels], axis=1)
        self.info["white_level"] = level
        if self.white is None:  # detected: say so
            warn_white_level(self.stack_name, level, int(np.count_nonzero(inside)), inside.size)

    def stack(self, normals_gt=None) -> ImageStack:
        """The stack of every frame added, with ``normals_gt`` (H, W, 3) when given, once each
        pixel's usable observations are checked."""
        self._flag_clipped()
        dark, saturated = (int(n) for n in self.counts.sum(axis=0))
        k = self.usable.shape[0]  # counted in uint16 for fewer than 2**16 images: 0.15 ms, not 0.7 in int64
        check_observations(self.usable.sum(axis=0, dtype=np.uint16 if k < 2**16 else np.int64), dark, saturated,
                           self.usable.size, self.stack_name)
        normals_gt = self._checked_normals(normals_gt)
        info = self.info
        info.setdefault("images", self.names)
        info["dtype"] = str(self.first.dtype)
        checked = FRAMES_CHECKED_FINITE.set(True)
        try:
            return ImageStack(
                images=self.images, light_directions=self.dirs, light_intensities=self.intensities, mask=self.mask,
                saturated=self.saturated, dark=self.dark, normals_gt=normals_gt,
                bit_depth=bit_depth_of(self.first.dtype), source=info,
            )
        finally:
            FRAMES_CHECKED_FINITE.reset(checked)


def bit_depth_of(dtype) -> int:
    """16 for uint16, 8 for uint8, 32 for float images.

    References
    ----------
    .. [1] The camera frame and the observation flags of the README, section "Notation
           and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import bit_depth_of
    >>> bit_depth_of(np.uint8), bit_depth_of(np.uint16), bit_depth_of(np.float32)
    (8, 16, 32)
    """
    return {np.dtype(np.uint16): 16, np.dtype(np.uint8): 8}.get(np.dtype(dtype), 32)


_NPY_MAGIC = b"\x93NUMPY"
_OTHER_MAGICS = {b"PK\x03\x04": "an .npz archive", b"\x89PNG": "a PNG image", b"\xff\xd8\xff": "a JPEG image",
                 b"II*\x00": "a TIFF image", b"MM\x00*": "a TIFF image"}
"""File signatures named when a .npy file is expected and another format is given."""


def read_npy(path, what: str = "array file") -> np.ndarray:
    """An array from a .npy file, never unpickled; anything else is a :class:`PhotostereoError` naming the file.

    ``np.load`` alone returns an ``NpzFile`` for an .npz archive and tries to unpickle
    any other file; here an archive is named with its keys and other files by what
    their first bytes say they are.

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for the message (:func:`check_regular_file`).

    Returns
    -------
    array : numpy.ndarray
        Of the shape and dtype stored.

    References
    ----------
    .. [1] The NumPy .npy format (``numpy.lib.format``): a ``\\x93NUMPY`` magic string, a header, the data.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.io import read_npy
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> np.save(folder / "a.npy", np.eye(2))
    >>> read_npy(folder / "a.npy").tolist()
    [[1.0, 0.0], [0.0, 1.0]]
    >>> np.savez(folder / "b.npz", normals=np.eye(2))
    >>> try:
    ...     read_npy(folder / "b.npz")
    ... except PhotostereoError as error:
    ...     print(str(error).split(": ", 1)[1])
    an .npz archive (normals), not a .npy file: save the array with numpy.save
    >>> tmp.cleanup()
    """
    path = check_regular_file(path, what)
    try:
        with open(path, "rb") as file:
            head = file.read(len(_NPY_MAGIC))
        kind = None if head.startswith(_NPY_MAGIC) else \
            next((name for magic, name in _OTHER_MAGICS.items() if head.startswith(magic)), "")
        if kind == "an .npz archive":
            with np.load(path, allow_pickle=False) as archive:
                keys = ", ".join(archive.files)
        elif kind is None:
            return np.load(path, allow_pickle=False)
    except (ValueError, zipfile.BadZipFile) as exc:  # a PhotostereoError is a ValueError: none is raised in here
        if "allow_pickle" in str(exc):
            raise PhotostereoError(f"{path}: holds pickled Python objects, not an array of numbers") from None
        raise PhotostereoError(f"{path}: not a NumPy .npy file ({exc})") from None
    except OSError as exc:
        raise PhotostereoError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if kind == "an .npz archive":
        raise PhotostereoError(f"{path}: an .npz archive ({keys}), not a .npy file: save the array with numpy.save")
    raise PhotostereoError(f"{path}: not a NumPy .npy file" + (f" ({kind}?)" if kind else ""))


MAT_COMPRESSED = 15
"""The data type of a level-5 MAT-file's compressed element (miCOMPRESSED): a zlib stream of one element."""


def _inflated_mat(data: bytes) -> bytes | None:
    """A level-5 MAT-file with each element inflated by zlib-ng, or None to read it as it is.

    scipy.io.loadmat inflates with Python's zlib: 28 of its 30 ms on the DiLiGenT ball's
    ``Normal_gt.mat``, against 2.5 ms by imagecodecs' zlib-ng. The file of the inflated
    elements behind the same header is one that loadmat reads to the same arrays. None
    for anything else (level 4, HDF5-based 7.3, big-endian, an uncompressed element, a
    stream zlib-ng refuses): loadmat reads those itself and says what is wrong.

    Parameters
    ----------
    data : bytes
        The file.

    Returns
    -------
    inflated : bytes or None
    """
    if len(data) <= 128 or data[126:128] != b"IM":  # little-endian level 5 after a 128-byte header
        return None
    import imagecodecs

    parts, offset = [data[:128]], 128
    while offset < len(data):
        if offset + 8 > len(data):
            return None
        kind, size = struct.unpack_from("<II", data, offset)
        stream = data[offset + 8 : offset + 8 + size]
        if kind != MAT_COMPRESSED or len(stream) != size:
            return None
        # The inflated element's own tag gives its size, which zlib-ng then fills in one go (2.5 ms, not 14).
        try:
            tag = zlib.decompressobj().decompress(stream, 8)
            if len(tag) < 8:
                return None
            expected = 8 + struct.unpack("<II", tag)[1]
            element = imagecodecs.zlibng_decode(stream, out=expected)
        except Exception:  # zlib.error, imagecodecs.ZlibngError: a corrupt stream, or one longer than its tag says
            return None
        if len(element) != expected:
            return None
        parts.append(element)
        offset += 8 + size
    return b"".join(parts)


def read_normals_mat(path, key: str = "Normal_gt") -> np.ndarray:
    """Read ground-truth normals (H, W, 3) float32 from a MATLAB file.

    References
    ----------
    .. [1] The MATLAB MAT-file format as read by scipy.io.loadmat (DiLiGenT's
           ``Normal_gt.mat``).
    .. [2] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), bit_depth=8)
    >>> folder = synthetic.write_scene(scene, Path(tmp.name) / "sphere")  # DiLiGenT layout: 001.png, ...
    >>> from photostereo.io import read_normals_mat
    >>> normals = read_normals_mat(folder / "Normal_gt.mat")
    >>> normals.shape, normals.dtype.name
    ((16, 16, 3), 'float32')
    >>> tmp.cleanup()
    """
    import scipy.io

    path = check_regular_file(path, "MATLAB file")
    try:
        inflated = _inflated_mat(path.read_bytes())
        data = scipy.io.loadmat(str(path) if inflated is None else io.BytesIO(inflated))
    except Exception as exc:
        raise PhotostereoError(f"{path}: cannot read MATLAB file ({exc})") from None
    if key not in data:
        keys = sorted(k for k in data if not k.startswith("__"))
        raise PhotostereoError(f"{path}: no key {key!r} (keys: {', '.join(keys) or 'none'})")
    try:
        normals = np.asarray(data[key], dtype=np.float32)
    except (TypeError, ValueError):
        raise PhotostereoError(f"{path}: {key!r} is not a numeric array") from None
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise PhotostereoError(f"{path}: {key!r} has shape {normals.shape}, expected (H, W, 3)")
    return normals


@dataclass(frozen=True)
class StackFiles:
    """The files of a stack, found and checked before any image is decoded.

    Attributes
    ----------
    image_paths : list of Path
        One image per light, in light order.
    light_directions : (K, 3) float64
        Unit, checked (:func:`check_light_set`).
    light_intensities : (K, 1) or (K, 3) float64 or None
    mask_path, normals_gt_path : Path or None
    srgb : bool
        Linearise sRGB-encoded images.
    source : dict
        Layout and paths, for the report.
    white_level : float or None
        Raw value at which the sensor clips (:func:`check_white_level`); None: detected
        (:func:`white_level`).

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), bit_depth=8)
    >>> folder = synthetic.write_scene(scene, Path(tmp.name) / "sphere")  # DiLiGenT layout: 001.png, ...
    >>> from photostereo.io import find_stack_files
    >>> files = find_stack_files(folder)
    >>> len(files.image_paths), files.mask_path.name, files.source["layout"]
    (6, 'mask.png', 'diligent')
    >>> tmp.cleanup()
    """

    image_paths: list
    light_directions: np.ndarray
    light_intensities: np.ndarray | None
    mask_path: Path | None
    normals_gt_path: Path | None
    srgb: bool = False
    source: dict = field(default_factory=dict)
    white_level: float | None = None

    @property
    def num_lights(self) -> int:
        return len(self.image_paths)

    @property
    def name(self) -> str:
        """The stack's folder or listing, for messages."""
        return str(self.source.get("folder") or self.source.get("listing"))


def _diligent_files(folder: Path, srgb: bool, mask=None) -> StackFiles:
    listing = folder / "filenames.txt"
    paths = [folder / n for n in _read_text_lines(listing, "image listing")]
    if not paths:
        raise PhotostereoError(f"{listing}: lists no images")
    lights_path = folder / "light_directions.txt"
    dirs = read_light_directions(lights_path)
    if dirs.shape[0] != len(paths):
        raise PhotostereoError(f"{lights_path}: {dirs.shape[0]} lights for {len(paths)} images in {listing}")
    intens_path = folder / "light_intensities.txt"
    intensities = read_light_intensities(intens_path, len(paths)) if intens_path.exists() else None
    # As a generic folder's: a mask.tif or object_mask.png was no mask at all, every pixel in.
    mask_path = Path(mask) if mask else find_folder_mask(folder)
    gt_path = folder / "Normal_gt.mat"
    return StackFiles(
        paths, dirs, intensities, mask_path,
        gt_path if gt_path.exists() else None, srgb,
        {"layout": "diligent", "folder": str(folder), "light_directions": str(lights_path),
         "light_intensities": str(intens_path) if intensities is not None else None,
         "mask": str(mask_path) if mask_path is not None else None,
         "normals_gt": str(gt_path) if gt_path.exists() else None},
    )


def read_uw_listing(listing) -> tuple[list[Path], Path | None]:
    """The image paths and mask path of a UW listing ``<object>.txt``.

    A count line, the image paths, then optionally the mask path, all relative to
    the folder above the listing's folder.

    References
    ----------
    .. [1] The UW psmImages listing format of the README's ``STACK`` table (the
           University of Washington photometric stereo course data of Steven Seitz; see
           the data's SOURCE.md).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import read_uw_listing
    >>> _ = (folder / "cat.txt").write_text("2\\ncat/cat.0.tga\\ncat/cat.1.tga\\ncat/cat.mask.tga\\n")
    >>> images, mask = read_uw_listing(folder / "cat.txt")
    >>> [p.relative_to(folder.parent).as_posix() for p in images], mask.name
    (['cat/cat.0.tga', 'cat/cat.1.tga'], 'cat.mask.tga')
    >>> tmp.cleanup()

    """
    listing = Path(listing)
    lines = _read_text_lines(listing, "UW listing")
    if not lines or not COUNT.fullmatch(lines[0]):
        said = f", not {lines[0]!r}" if lines else ""
        raise PhotostereoError(f"{listing}: first line must be the image count{said}")
    count = int(lines[0])
    if count < 1 or len(lines) < count + 1:
        raise PhotostereoError(f"{listing}: lists {len(lines) - 1} paths, the count line says {count}")
    # A count that disagrees with the lines shifts the mask into the images, or an image into the mask.
    if len(lines) > count + 2:
        raise PhotostereoError(f"{listing}: {len(lines) - 1} lines follow the count line, which says {count} "
                               "(the images, then at most the mask)")
    named = next((i for i, p in enumerate(lines[1 : 1 + count]) if is_mask_name(Path(p))), None)
    if named is not None:
        raise PhotostereoError(f"{listing}: image {named + 1} of the {count} the count line says, "
                               f"{lines[1 + named]}, is named as a mask")
    base = listing.parent.parent
    paths = [base / p for p in lines[1 : 1 + count]]
    return paths, (base / lines[1 + count] if len(lines) > count + 1 else None)


def natural_key(name: str) -> list:
    """Sort key that orders the digit runs of a name by value: ``img_2`` before ``img_10``.

    Case-insensitive; digit runs compare as integers, the rest as text (a tiny key
    rather than the natsort package: this is the only ordering the folders need).
    """
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name.casefold())]


def natural_order(paths, folder) -> list[Path]:
    """``paths`` in natural order of their names (:func:`natural_key`).

    Raises
    ------
    PhotostereoError
        Two names sort as one (``img1`` and ``img01``, ``IMG_2`` and ``img_2``): their
        order would be the directory listing's, and with it which image goes with which
        light. The message names both and ``folder``.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> from pathlib import Path
    >>> from photostereo.io import natural_order
    >>> [p.name for p in natural_order([Path("img_10.png"), Path("img_2.png")], "stack")]
    ['img_2.png', 'img_10.png']
    >>> natural_order([Path("img1.png"), Path("img01.png")], "stack")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    photostereo.errors.PhotostereoError: stack: img01.png and img1.png sort as one name ...
    """
    keyed = sorted((natural_key(p.name), p.name, p) for p in paths)  # the name breaks a tie only for the message
    for (key, name, _), (next_key, next_name, _) in zip(keyed, keyed[1:]):
        if key == next_key:
            raise PhotostereoError(f"{folder}: {name} and {next_name} sort as one name (digit runs by value, "
                                   "case aside), so which of them goes with which light would be the directory "
                                   "listing's choice; rename one, or list the images in order in filenames.txt")
    return [p for _, _, p in keyed]


MASK_STEM = re.compile(r"(?:^|.*[._])mask$", re.IGNORECASE)
"""A file whose stem is ``mask``, ``*.mask`` or ``*_mask`` (any case) is a mask, never an image."""


def is_mask_name(path: Path) -> bool:
    """Whether a file's name says it is a mask (:data:`MASK_STEM`)."""
    return MASK_STEM.fullmatch(Path(path).stem) is not None


def _image_files(folder: Path) -> list[Path]:
    """The image files (not folders) of a folder, by suffix."""
    return [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]


def find_folder_mask(folder) -> Path | None:
    """The mask of a generic folder: ``mask.png`` (and the other :data:`MASK_FILE_NAMES`)
    first, else the one image file whose stem names a mask (:func:`is_mask_name`).

    Raises
    ------
    PhotostereoError
        Several files name a mask and none is ``mask.*``.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import find_folder_mask, write_image
    >>> write_image(folder / "object_mask.png", np.zeros((2, 2), np.uint8))
    >>> find_folder_mask(folder).name
    'object_mask.png'
    >>> tmp.cleanup()
    """
    folder = Path(folder)
    # Not is_file(): a FIFO or device named mask.png is then refused by its reader, not skipped as no mask.
    named = next((folder / n for n in MASK_FILE_NAMES if (folder / n).exists() and not (folder / n).is_dir()), None)
    if named is not None:
        return named
    masks = sorted((p for p in _image_files(folder) if is_mask_name(p)), key=lambda p: natural_key(p.name))
    if len(masks) > 1:
        raise PhotostereoError(f"{folder}: several masks ({', '.join(repr(p.name) for p in masks)}); "
                               "name the one to use with --mask")
    return masks[0] if masks else None


def list_folder_images(folder, mask_path: Path | None = None) -> list[Path]:
    """A folder's images: in ``filenames.txt`` order when present, else every image
    file (folders named like images do not count) in natural order of their names
    (:func:`natural_order`: ``img_2`` before ``img_10``; two names that sort as one are
    refused), except the mask, files whose stem names a mask (:func:`is_mask_name`) and
    files named ``mask*`` or ``normal*``.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import list_folder_images, write_image
    >>> for name in ("img_10.png", "img_2.png", "mask.png"):
    ...     write_image(folder / name, np.zeros((2, 2), np.uint8))
    >>> [p.name for p in list_folder_images(folder, folder / "mask.png")]
    ['img_2.png', 'img_10.png']
    >>> tmp.cleanup()
    """
    folder = Path(folder)
    listing = folder / "filenames.txt"
    if listing.exists():
        paths = [folder / n for n in _read_text_lines(listing, "image listing")]
    else:
        # The mask by its absolute spelling: a --mask given otherwise than the folder was still taken for an image.
        mask_file = os.path.abspath(mask_path) if mask_path is not None else None
        paths = natural_order([p for p in _image_files(folder)
                               if os.path.abspath(p) != mask_file and not is_mask_name(p)
                               and not p.stem.lower().startswith(("mask", "normal"))], folder)
    if not paths:
        raise PhotostereoError(f"{folder}: no images found")
    return paths


PAIRING_SHOWN = 3
"""Image-light pairs recorded at each end of the list in ``source["pairing"]``."""


def pairing_summary(image_paths, light_directions: np.ndarray) -> dict:
    """The first and last few image-light pairs, for the report and the progress lines.

    Returns
    -------
    pairing : dict
        ``{"count": K, "first": [[name, [x, y, z]], ...], "last": [...]}`` with
        :data:`PAIRING_SHOWN` pairs at each end (all K in ``first`` when K is small).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import pairing_summary
    >>> pairing = pairing_summary([f"{i:03d}.png" for i in range(1, 97)], np.tile([0.0, 0.6, 0.8], (96, 1)))
    >>> pairing["count"], [name for name, _ in pairing["first"] + pairing["last"]], pairing["last"][-1][1]
    (96, ['001.png', '002.png', '003.png', '094.png', '095.png', '096.png'], [0.0, 0.6, 0.8])
    """
    count = min(len(image_paths), len(light_directions))

    def pairs(indices: range) -> list:  # only those shown: the K Path objects took 0.6 ms of the loading's start
        return [[Path(image_paths[i]).name, [round(float(v), 4) for v in light_directions[i]]] for i in indices]

    if count <= 2 * PAIRING_SHOWN:
        return {"count": count, "first": pairs(range(count)), "last": []}
    return {"count": count, "first": pairs(range(PAIRING_SHOWN)), "last": pairs(range(count - PAIRING_SHOWN, count))}


def check_listed_once(image_paths, light_directions: np.ndarray, name: str) -> None:
    """Raise where one image file is listed for two lights whose directions differ.

    One photograph is taken under one light: a name repeated in a listing (a slip
    of ``filenames.txt`` or a UW listing) pairs its pixels with a second light,
    and every normal comes out wrong with nothing said (a 6-light sphere: 0.003
    to 9.1 degrees). A repeat with the same direction is odd but not wrong; a
    :class:`PhotostereoWarning` gives the count.

    Parameters
    ----------
    image_paths : list of str or Path
        K images, in light order; the same file spelt two ways counts once.
    light_directions : (K, 3) float64
    name : str
        The listing or folder, for the message.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.io import check_listed_once
    >>> lights = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8]])
    >>> try:
    ...     check_listed_once(["a.png", "b.png", "./a.png"], lights, "filenames.txt")
    ... except PhotostereoError as error:
    ...     print(error)  # doctest: +ELLIPSIS
    filenames.txt: a.png is listed for lights 1 and 3, whose directions differ ...
    """
    first: dict = {}
    repeats = []
    for i, path in enumerate(image_paths):
        j = first.setdefault(os.path.abspath(path), i)  # string work only: no call on the file system
        if j != i:
            repeats.append((j, i))
    for j, i in repeats:
        if not np.array_equal(light_directions[j], light_directions[i]):
            raise PhotostereoError(f"{name}: {Path(image_paths[i]).name} is listed for lights {j + 1} and {i + 1}, "
                                   f"whose directions differ ({len(repeats)} image(s) listed more than once); "
                                   "an image is taken under one light")
    if repeats:
        warnings.warn(f"{name}: {len(repeats)} image(s) listed more than once, each time with the same light "
                      "direction; each listing counts as an observation", PhotostereoWarning, stacklevel=2)


def _with_pairing(files: StackFiles) -> StackFiles:
    return replace(files, source={**files.source, "pairing": pairing_summary(files.image_paths,
                                                                             files.light_directions)})


def _uw_files(listing: Path, lights=None) -> StackFiles:
    paths, mask_path = read_uw_listing(listing)
    count = len(paths)
    lights_path = Path(lights) if lights else listing.parent / "lights.txt"
    dirs = read_light_directions(lights_path)
    if dirs.shape[0] != count:
        raise PhotostereoError(f"{lights_path}: {dirs.shape[0]} lights for {count} images in {listing}")
    return StackFiles(
        paths, dirs, None, mask_path, None, False,
        {"layout": "uw", "listing": str(listing), "light_directions": str(lights_path),
         "mask": str(mask_path) if mask_path else None},
    )


LIGHT_FILE_NAMES = ("light_directions.txt", "lights.txt", "light_directions.csv", "lights.csv",
                    "light_directions.json", "lights.json")
INTENSITY_FILE_NAMES = ("light_intensities.txt", "light_intensities.csv", "light_intensities.json")
MASK_FILE_NAMES = ("mask.png", "mask.tif", "mask.tiff", "mask.tga", "mask.bmp")


def _folder_files(folder: Path, lights=None, intensities=None, mask=None, srgb: bool = False) -> StackFiles:
    def find(names):
        return next((folder / n for n in names if (folder / n).exists()), None)

    mask_path = Path(mask) if mask else find_folder_mask(folder)
    paths = list_folder_images(folder, mask_path)
    lights_path = Path(lights) if lights else find(LIGHT_FILE_NAMES)
    if lights_path is None:
        raise PhotostereoError(f"{folder}: no lights file ({', '.join(LIGHT_FILE_NAMES[:2])}, ...) and no --lights given")
    if lights_path.is_dir():
        calib_intensities = lights_path / "light_intensities.txt"
        intensities = intensities or (calib_intensities if calib_intensities.exists() else None)
        lights_path = lights_path / "light_directions.txt"
    dirs = read_light_directions(lights_path)
    if dirs.shape[0] != len(paths):
        raise PhotostereoError(f"{lights_path}: {dirs.shape[0]} lights for {len(paths)} images in {folder}")
    carried = read_carried_intensities(lights_path, len(paths))
    # Those of a lights JSON given with --lights replace the folder's own, as a calibration folder's do.
    own = None if carried is not None and lights else find(INTENSITY_FILE_NAMES)
    intens, intens_path = _agreed_intensities(lights_path, carried, Path(intensities) if intensities else own,
                                              len(paths))
    gt_path = folder / "Normal_gt.mat"
    return StackFiles(
        paths, dirs, intens, mask_path, gt_path if gt_path.exists() else None, srgb,
        {"layout": "folder", "folder": str(folder), "light_directions": str(lights_path),
         "light_intensities": str(intens_path) if intens_path else None,
         "mask": str(mask_path) if mask_path else None,
         "normals_gt": str(gt_path) if gt_path.exists() else None},
    )


def _with_light_files(files: StackFiles, lights=None, intensities=None) -> StackFiles:
    """Replace a stack's lights with a file's or a calibration folder's."""
    dirs, intens, source = files.light_directions, files.light_intensities, dict(files.source)
    if lights is not None:
        lights = Path(lights)
        if lights.is_dir():
            calib_intensities = lights / "light_intensities.txt"
            intensities = intensities or (calib_intensities if calib_intensities.exists() else None)
            lights = lights / "light_directions.txt"
        dirs = read_light_directions(lights)
        if dirs.shape[0] != files.num_lights:
            raise PhotostereoError(f"{lights}: {dirs.shape[0]} lights for {files.num_lights} images in {files.name}")
        source["light_directions"] = str(lights)
    carried = read_carried_intensities(lights, files.num_lights) if lights is not None else None
    if intensities is not None or carried is not None:
        intens, intens_path = _agreed_intensities(lights, carried, intensities, files.num_lights)
        source["light_intensities"] = str(intens_path)
    return replace(files, light_directions=dirs, light_intensities=intens, source=source)


def find_stack_files(path, lights=None, intensities=None, mask=None, srgb: bool = False,
                     white_level: float | None = None) -> StackFiles:
    """Find a stack's files in any supported layout, chosen by what ``path`` is.

    * a ``.txt`` file: a UW psmImages listing;
    * a folder with ``filenames.txt`` and ``light_directions.txt``: DiLiGenT;
    * any other folder: a generic folder of images plus a lights file.

    ``lights`` (a file, or a calibration folder holding ``light_directions.txt`` and
    optionally ``light_intensities.txt``; a lights JSON's ``"intensities"`` count as
    such a file's), ``intensities`` and ``mask`` replace the stack's own; intensities
    given twice that disagree are refused (:func:`load_folder`). ``white_level`` (a raw
    value) is where the sensor clips, in place of the one :func:`white_level` detects.
    Light files are read and checked; images are not decoded.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), bit_depth=8)
    >>> folder = synthetic.write_scene(scene, Path(tmp.name) / "sphere")  # DiLiGenT layout: 001.png, ...
    >>> from photostereo.io import find_stack_files
    >>> files = find_stack_files(folder)
    >>> files.image_paths[0].name, files.light_directions.shape, files.normals_gt_path.name
    ('001.png', (6, 3), 'Normal_gt.mat')
    >>> tmp.cleanup()
    """
    path = Path(path)
    if not path.exists():
        raise PhotostereoError(f"{path}: no such file or folder")
    if not path.is_dir():
        if path.suffix.lower() != ".txt":
            raise PhotostereoError(f"{path}: expected a folder or a UW listing (.txt)")
        files = _with_light_files(_uw_files(path), lights, intensities)
    elif (path / "filenames.txt").exists() and (path / "light_directions.txt").exists():
        files = _with_light_files(_diligent_files(path, srgb, mask), lights, intensities)
    else:
        files = _folder_files(path, lights, intensities, mask, srgb)
    if mask is not None and files.mask_path != Path(mask):
        files = replace(files, mask_path=Path(mask), source={**files.source, "mask": str(mask)})
    if white_level is not None:
        level = check_number("white_level (--white-level)", white_level)
        files = replace(files, white_level=level, source={**files.source, "white_level_given": level})
    listing = files.source.get("listing") or (path / "filenames.txt" if (path / "filenames.txt").is_file() else path)
    check_listed_once(files.image_paths, files.light_directions, str(listing))
    _check_mask_not_an_image(files.mask_path, files.image_paths, str(listing))
    return _with_pairing(files)


def _check_mask_not_an_image(mask_path, image_paths, listing: str) -> None:
    """Raise where the mask is one of the stack's images (``--mask`` naming a file that
    ``filenames.txt`` or a UW listing lists): the photograph, thresholded at half scale,
    became the mask and was fitted as an image too, with nothing said (the bundled
    example with ``--mask 001.png``: a mask of 7,775 pixels for its mask's 7,900)."""
    if mask_path is None:
        return
    mask_file = os.path.abspath(mask_path)
    for k, image in enumerate(image_paths):
        if os.path.abspath(image) == mask_file:
            raise PhotostereoError(f"{mask_path}: the mask is image {k + 1} of {listing}; give the object's mask "
                                   "(white inside, black outside), not a photograph of the stack")


def load_files(files: StackFiles, threads: int | None = None) -> ImageStack:
    """Decode a stack's images (in parallel threads) into an :class:`ImageStack`.

    Each image is converted into its frame in the thread that decoded it, as it
    arrives, so the raw images are never all held at once.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), bit_depth=8)
    >>> folder = synthetic.write_scene(scene, Path(tmp.name) / "sphere")  # DiLiGenT layout: 001.png, ...
    >>> from photostereo.io import find_stack_files, load_files
    >>> stack = load_files(find_stack_files(folder))
    >>> stack.num_lights, stack.shape, stack.bit_depth
    (6, (16, 16), 8)
    >>> tmp.cleanup()
    """
    files = _with_pairing(files)
    paths = files.image_paths
    with ThreadPoolExecutor(max_workers=1) as beside:
        # The ground truth (30 ms of MATLAB decompression for the DiLiGenT ball) is read from the start, on
        # the core that the mask's reading leaves idle, then while the images decode.
        normals_gt = beside.submit(read_normals_mat, files.normals_gt_path) if files.normals_gt_path else None
        # Every PNG's header (25 ms of the DiLiGenT ball's load in the main thread) is read there too,
        # while the images decode; warned of here, after them.
        headers = beside.submit(_png_headers, paths)
        warn_tone_encoding(paths[0], files.srgb)
        # Read here, not in a decoding thread, whose stderr (a warning's too) is captured as decoder chatter.
        mask = read_mask(files.mask_path) if files.mask_path is not None else None

        def mask_for(h: int, w: int):
            if mask is not None:
                _check_mask_size(files.mask_path, mask, (h, w), str(paths[0]))  # the others are not all decoded yet
            return mask

        assembly = _StackAssembly([str(p) for p in paths], files.light_directions, files.light_intensities,
                                  files.srgb, dict(files.source), mask_for, files.white_level)
        for problem in iter_images(paths, threads, then=assembly.add):
            if problem is not None:
                raise problem
        _warn_orientations(paths, headers.result(), files.mask_path)
        return assembly.stack(normals_gt.result() if normals_gt is not None else None)


def load_diligent(folder, srgb: bool = False) -> ImageStack:
    """Load a stack in the DiLiGenT layout.

    ``filenames.txt``, ``light_directions.txt``, ``light_intensities.txt``,
    ``mask.png`` (or another mask name, :func:`find_folder_mask`) and optionally ``Normal_gt.mat`` (key ``Normal_gt``).

    References
    ----------
    .. [1] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.
    .. [2] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((16, 16)), synthetic.ring_lights(6), bit_depth=8)
    >>> folder = synthetic.write_scene(scene, Path(tmp.name) / "sphere")  # DiLiGenT layout: 001.png, ...
    >>> from photostereo.io import load_diligent
    >>> stack = load_diligent(folder)
    >>> stack.num_lights, stack.normals_gt is not None
    (6, True)
    >>> tmp.cleanup()
    """
    return load_files(_diligent_files(Path(folder), srgb))


def load_uw(listing, lights=None) -> ImageStack:
    """Load a UW psmImages stack from its listing ``<object>.txt``.

    The listing holds a count line, the image paths, then the mask path; the paths
    are relative to the folder above the listing's folder. The lights come from
    ``lights.txt`` beside the listing unless ``lights`` names another file.

    References
    ----------
    .. [1] The UW psmImages listing format of the README's ``STACK`` table (the
           University of Washington photometric stereo course data of Steven Seitz; see
           the data's SOURCE.md).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo import synthetic
    >>> from photostereo.io import load_uw, write_image
    >>> scene = synthetic.render(synthetic.sphere((8, 8)), synthetic.ring_lights(4), bit_depth=8)
    >>> (folder / "ball").mkdir()
    >>> for k, image in enumerate(scene.raw_images):
    ...     write_image(folder / "ball" / f"ball.{k}.png", image[..., 0])
    >>> write_image(folder / "ball" / "ball.mask.png", scene.mask.astype(np.uint8) * 255)
    >>> names = [f"ball/ball.{k}.png" for k in range(4)] + ["ball/ball.mask.png"]
    >>> _ = (folder / "ball" / "ball.txt").write_text("4\\n" + "\\n".join(names) + "\\n")
    >>> np.savetxt(folder / "ball" / "lights.txt", scene.light_directions, header="4", comments="")
    >>> stack = load_uw(folder / "ball" / "ball.txt")
    >>> stack.num_lights, stack.shape
    (4, (8, 8))
    >>> tmp.cleanup()

    """
    return load_files(_uw_files(Path(listing), lights))


def load_folder(folder, lights=None, intensities=None, mask=None, srgb: bool = False) -> ImageStack:
    """Load a generic folder: images sorted by name plus a lights file.

    Images are every PNG, TIFF, TGA, JPEG or BMP in the folder except the mask (in
    ``filenames.txt`` order when that exists). The lights file is ``lights`` (a
    file or a calibration folder) or the first of :data:`LIGHT_FILE_NAMES`
    present (txt/csv: one ``x y z`` per row, a lone count line allowed; json: a
    list of triples or ``{"directions": ...}``). A lights JSON's ``"intensities"``
    are divided out as an intensities file's are (:func:`read_carried_intensities`);
    where an intensities file is also given, or found in the folder beside a lights
    JSON found there, the two must agree, or the stack is refused naming both; a
    lights JSON given with ``lights`` replaces the folder's own intensities, as a
    calibration folder's do.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo import synthetic
    >>> from photostereo.io import load_folder, write_image
    >>> scene = synthetic.render(synthetic.sphere((8, 8)), synthetic.ring_lights(4), bit_depth=8)
    >>> for k, image in enumerate(scene.raw_images):
    ...     write_image(folder / f"img_{k + 1}.png", image[..., 0])
    >>> np.savetxt(folder / "lights.txt", scene.light_directions)
    >>> stack = load_folder(folder)
    >>> stack.num_lights, stack.shape, int(stack.mask.sum())
    (4, (8, 8), 64)
    >>> tmp.cleanup()
    """
    return load_files(_folder_files(Path(folder), lights, intensities, mask, srgb))


def load_stack(path, lights=None, intensities=None, mask=None, srgb: bool = False) -> ImageStack:
    """Load an image stack from disk, in any supported layout, into the camera frame.

    The layout is chosen by what ``path`` is (:func:`find_stack_files`):

    * a folder holding ``filenames.txt`` and ``light_directions.txt``: the DiLiGenT
      layout (also ``light_intensities.txt``, ``mask.png``, optional ``Normal_gt.mat``
      with key ``Normal_gt``);
    * a ``.txt`` file: a UW psmImages listing (a count line, the image paths relative
      to the folder above the listing's, the mask path), with ``lights.txt`` beside it;
    * any other folder: a generic folder of images (PNG, TIFF, TGA, JPEG, BMP; 8- or
      16-bit; grey or RGB), in ``filenames.txt`` order or sorted by name, with a
      lights file (one of :data:`LIGHT_FILE_NAMES`) and optional ``mask.png`` and
      ``light_intensities.txt``.

    Parameters
    ----------
    path : str or os.PathLike
        The stack's folder, or a UW listing file.
    lights : str or os.PathLike, optional
        A light directions file (txt/csv: one ``x y z`` row per image; json), or a
        calibration folder written by ``photostereo calibrate``; replaces the
        stack's own lights (and intensities, when the folder or a lights JSON's
        ``"intensities"`` has them).
    intensities : str or os.PathLike, optional
        A per-light (K rows of 1 or 3 numbers) intensities file; where the lights
        JSON carries intensities too, they must agree.
    mask : str or os.PathLike, optional
        A mask image (white = object) in place of the stack's own.
    srgb : bool
        Linearise sRGB-encoded 8- or 16-bit images.

    Returns
    -------
    stack : ImageStack
        ``images`` (K, H, W, C) float32 linear radiance with the intensities divided
        out, unit ``light_directions`` (K, 3) float64, ``mask`` (H, W) bool, the
        dark and saturated flags (K, H, W) bool, ``normals_gt`` where the stack has
        ground truth, and ``source`` naming the files read.

    Raises
    ------
    PhotostereoError
        One line naming the file or argument that is wrong: a missing or unreadable
        file, images of different sizes or bit depths, bad lights (fewer than 3,
        nearly coplanar, below the horizon), a mask of another size or empty, or
        no pixel with 3 usable observations.

    References
    ----------
    .. [1] The stack layouts of the README, section "Using it" (the ``STACK`` table).
    .. [2] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.

    Examples
    --------
    >>> import photostereo as ps
    >>> stack = ps.load_stack("examples/rough_bumpy_sphere")
    >>> stack.num_lights, stack.shape
    (40, (112, 112))
    """
    check_path("path", path)
    for name, value in (("lights", lights), ("intensities", intensities), ("mask", mask)):
        check_path(name, value, optional=True)
    check_type("srgb", srgb, (bool, np.bool_), "True or False")
    return load_files(find_stack_files(path, lights, intensities, mask, srgb))


# -------------------------------------------------------------------------- writing


@contextlib.contextmanager
def atomic_path(target):
    """Yield a temporary path beside ``target``; rename it onto ``target`` on success.

    On any exception (Ctrl-C included) the temporary file is removed, so no
    half-written output is ever left under the target's name. A failed write (a
    full disk: NumPy's "N requested and M written", ``ENOSPC``) raises
    :class:`~photostereo.errors.PhotostereoError` naming ``target``.

    References
    ----------
    .. [1] The atomic writes of the README, section "What OUTDIR holds" (a temporary
           name, then one rename).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import atomic_path
    >>> with atomic_path(folder / "a.txt") as part:
    ...     _ = part.write_text("done")
    ...     print((folder / "a.txt").exists())
    False
    >>> (folder / "a.txt").read_text()
    'done'
    >>> tmp.cleanup()
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix + ".part", dir=target.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; outputs get the usual permissions
    try:
        yield Path(tmp)
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename in (None, tmp):
            # NumPy's short write says only "N requested and M written", without errno.
            reason = exc.strerror or f"{exc}; is the disk full?"
            raise PhotostereoError(f"{target}: cannot write ({reason})") from None
        raise


def write_image(path, image: np.ndarray) -> None:
    """Write an 8- or 16-bit image (RGB order, or grey) with OpenCV, atomically.

    References
    ----------
    .. [1] The atomic writes of the README, section "What OUTDIR holds" (a temporary
           name, then one rename).
    .. [2] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import read_image, write_image
    >>> write_image(folder / "a.png", np.array([[1000, 65535]], np.uint16))
    >>> read_image(folder / "a.png").tolist()
    [[[1000], [65535]]]
    >>> tmp.cleanup()
    """
    import cv2

    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = image[:, :, ::-1]
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix.lower() or ".png", np.ascontiguousarray(image))
    if not ok:
        raise PhotostereoError(f"{path}: cannot encode image")
    with atomic_path(path) as tmp:
        buf.tofile(tmp)


def write_npy(path, array: np.ndarray) -> None:
    """Save a NumPy array atomically.

    References
    ----------
    .. [1] NEP 1, A simple file format for NumPy arrays (the .npy format).
    .. [2] The atomic writes of the README, section "What OUTDIR holds" (a temporary
           name, then one rename).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.io import write_npy
    >>> write_npy(folder / "a.npy", np.arange(3.0))
    >>> np.load(folder / "a.npy").tolist()
    [0.0, 1.0, 2.0]
    >>> tmp.cleanup()
    """
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array))


def finite_json(value):
    """``value`` with NumPy scalars and arrays as Python values and every NaN or infinity as None.

    Strict JSON has no NaN (``json.dumps`` writes ``NaN``, which other readers refuse), so
    :func:`write_json` and ``report.json`` write a missing figure as null.

    References
    ----------
    .. [1] Bray, T. (ed.) (2017). The JavaScript Object Notation (JSON) Data Interchange
           Format. RFC 8259 (numbers: no NaN or infinity).

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.io import finite_json
    >>> finite_json({"mean": np.float32(0.5), "range": np.array([np.nan, 2.0]), "n": np.int64(3)})
    {'mean': 0.5, 'range': [None, 2.0], 'n': 3}
    """
    if isinstance(value, dict):
        return {key: finite_json(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(item) for item in value]
    if isinstance(value, np.ndarray):
        return finite_json(value.tolist())
    if isinstance(value, np.generic):
        return finite_json(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path, data) -> None:
    """Write JSON atomically (NumPy scalars and arrays converted; NaN and infinities as null).

    Python's ``json`` writes NaN and Infinity, which RFC 8259 does not allow and strict
    readers (JavaScript's ``JSON.parse``) refuse: they are written as null.

    References
    ----------
    .. [1] RFC 8259, The JavaScript Object Notation (JSON) Data Interchange Format.
    .. [2] The atomic writes of the README, section "What OUTDIR holds" (a temporary
           name, then one rename).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> import json
    >>> from photostereo.io import write_json
    >>> write_json(folder / "a.json", {"mean": np.float32(1.5), "counts": np.arange(2)})
    >>> json.loads((folder / "a.json").read_text())
    {'mean': 1.5, 'counts': [0, 1]}
    >>> tmp.cleanup()
    """

    def default(obj):  # NumPy values are converted by finite_json already
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"not JSON serialisable: {type(obj)}")

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(finite_json(data), indent=2, default=default, allow_nan=False) + "\n")


def write_diligent(folder, raw_images, light_directions, light_intensities=None, mask=None,
                   normals_gt=None) -> None:
    """Write a stack in the DiLiGenT layout (the inverse of :func:`load_diligent`).

    Parameters
    ----------
    folder : str or Path
    raw_images : (K, H, W, C) uint8 or uint16
    light_directions : (K, 3) float
    light_intensities : (K, C) float, optional
    mask : (H, W) bool, optional
    normals_gt : (H, W, 3) float, optional
        Saved as ``Normal_gt.mat``.

    References
    ----------
    .. [1] Shi, B., Wu, Z., Mo, Z., Duan, D., Yeung, S.-K., & Tan, P. (2016). A benchmark
           dataset and evaluation for non-Lambertian and uncalibrated photometric stereo.
           CVPR 2016, 3707-3716; extended in IEEE TPAMI 41(2), 2019.
    .. [2] The stack layouts of the README, section "Using it" (the ``STACK`` table).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo import synthetic
    >>> from photostereo.io import load_stack, write_diligent
    >>> scene = synthetic.render(synthetic.sphere((8, 8)), synthetic.ring_lights(4))
    >>> write_diligent(folder / "ball", list(scene.raw_images), scene.light_directions, mask=scene.mask)
    >>> load_stack(folder / "ball").num_lights, sorted(p.name for p in (folder / "ball").iterdir())[:2]
    (4, ['001.png', '002.png'])
    >>> tmp.cleanup()
    """
    import scipy.io

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = [f"{i + 1:03d}.png" for i in range(len(raw_images))]
    for name, img in zip(names, raw_images):
        write_image(folder / name, img if img.shape[-1] == 3 else img[..., 0])
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(folder / "light_directions.txt", np.asarray(light_directions), fmt="%.8f")
    if light_intensities is not None:
        np.savetxt(folder / "light_intensities.txt", np.asarray(light_intensities), fmt="%.8f")
    if mask is not None:
        write_image(folder / "mask.png", np.where(mask, 255, 0).astype(np.uint8))
    if normals_gt is not None:
        scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": np.asarray(normals_gt, np.float64)})
