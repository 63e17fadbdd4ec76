"""Reading image stacks and light files into the camera frame; writing results safely.

Every reader here converts into the frame of :mod:`photostereo.conventions`; every
writer converts out of it. Errors a user can cause raise
:class:`~photostereo.errors.PhotostereoError` naming the file.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from photostereo.conventions import normalize, to_grey
from photostereo.errors import PhotostereoError
from photostereo.stack import ImageStack

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".tga", ".jpg", ".jpeg", ".bmp", ".exr")
DARK_FRACTION = 1.0 / 255.0
"""Raw values at or below this fraction of full scale count as dark (shadowed)."""


# --------------------------------------------------------------------------- images


def read_image(path) -> np.ndarray:
    """Read one image at its native bit depth, channels in RGB order.

    OpenCV decodes everything but TGA (8- and 16-bit kept as they are); Pillow
    decodes TGA, which is 8-bit only (Pillow truncates 16-bit RGB PNG, so it is
    never used for anything else).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    image : (H, W, C) uint8, uint16 or float32
        C is 1 (grey) or 3 (RGB); an alpha channel is dropped.
    """
    path = Path(path)
    if not path.is_file():
        raise PhotostereoError(f"{path}: image file not found")
    if path.suffix.lower() == ".tga":
        from PIL import Image

        try:
            with Image.open(path) as im:
                im.load()
                mode = im.mode
                if mode in ("I;16", "I;16B", "I"):
                    raise PhotostereoError(f"{path}: 16-bit TGA is not supported")
                arr = np.asarray(im.convert("L" if mode in ("L", "1") else "RGB"))
        except PhotostereoError:
            raise
        except Exception as exc:  # Pillow raises many types for corrupt files
            raise PhotostereoError(f"{path}: cannot decode TGA image ({exc})") from None
    else:
        import cv2

        data = np.fromfile(path, dtype=np.uint8)
        arr = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if arr is None:
            raise PhotostereoError(f"{path}: cannot decode image (truncated, corrupt or unsupported)")
        if arr.ndim == 3:
            if arr.shape[2] == 4:
                arr = arr[:, :, :3]
            arr = arr[:, :, ::-1]  # OpenCV's BGR to RGB
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.dtype not in (np.uint8, np.uint16, np.float32):
        raise PhotostereoError(f"{path}: unsupported pixel type {arr.dtype}")
    return np.ascontiguousarray(arr)


def full_scale(dtype) -> float:
    """The raw value of full scale: 255 for uint8, 65535 for uint16, 1 for float."""
    return {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(np.dtype(dtype), 1.0)


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """Invert the sRGB transfer curve; values in [0, 1]."""
    v = np.asarray(values, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def read_images(paths, threads: int | None = None) -> list[np.ndarray]:
    """Decode many images in parallel threads (OpenCV releases the GIL)."""
    paths = [Path(p) for p in paths]
    workers = threads or min(8, (os.cpu_count() or 2) * 2)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(read_image, paths))


def read_mask(path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask image: True where the grey value is full scale (the DiLiGenT protocol).

    Parameters
    ----------
    path : str or Path
    shape : (H, W), optional
        Required size.

    Returns
    -------
    mask : (H, W) bool
    """
    raw = read_image(path)
    scale = full_scale(raw.dtype)
    if raw.shape[2] == 3:
        # rgb2gray on integers rounds; a 0/255 mask stays 0/255.
        grey = np.round(to_grey(raw.astype(np.float64) / scale, clip=True) * scale)
    else:
        grey = raw[:, :, 0].astype(np.float64)
    mask = grey >= scale
    if not mask.any():
        # Masks saved as 0/1 or with anti-aliased edges: fall back to any non-zero pixel.
        mask = grey > 0
    if shape is not None and mask.shape != tuple(shape):
        raise PhotostereoError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, images are {shape[1]}x{shape[0]}")
    if not mask.any():
        raise PhotostereoError(f"{path}: mask is empty")
    return mask


# ---------------------------------------------------------------------- light files


def _read_table(path, what: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise PhotostereoError(f"{path}: {what} file not found")
    try:
        if path.suffix.lower() == ".json":
            with open(path) as fh:
                data = json.load(fh)
            if isinstance(data, dict):
                key = "directions" if "directions" in data else "intensities"
                data = data.get(what.split()[-1], data.get(key))
            table = np.asarray(data, dtype=np.float64)
        else:
            text = Path(path).read_text().replace(",", " ")
            rows = [line.split() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
            # A lone count line first (the UW layout) is not a row of the table.
            if len(rows) > 1 and len(rows[0]) == 1 and len(rows[1]) > 1 and rows[0][0].isdigit():
                if int(rows[0][0]) != len(rows) - 1:
                    raise ValueError(f"the count line says {rows[0][0]}, {len(rows) - 1} rows follow")
                rows = rows[1:]
            table = np.asarray(rows, dtype=np.float64)
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        raise PhotostereoError(f"{path}: cannot parse {what} ({exc})") from None
    if table.ndim == 1:
        table = table[:, None]
    if not np.all(np.isfinite(table)):
        raise PhotostereoError(f"{path}: {what} contain NaN or infinite values")
    return table


def check_light_directions(directions: np.ndarray, name: str) -> np.ndarray:
    """Validate (K, 3) light directions; return them normalised to unit length.

    Zero-length vectors and lights at or below the horizon (z <= 0) are errors.
    """
    directions = np.asarray(directions, dtype=np.float64)
    if directions.ndim != 2 or directions.shape[1] != 3:
        raise PhotostereoError(f"{name}: expected one x y z direction per row, got shape {directions.shape}")
    if not np.all(np.isfinite(directions)):
        raise PhotostereoError(f"{name}: light directions contain NaN or infinite values")
    length = np.linalg.norm(directions, axis=1)
    if np.any(length < 1e-8):
        raise PhotostereoError(f"{name}: light {int(np.argmin(length)) + 1} has zero length")
    unit = directions / length[:, None]
    below = np.flatnonzero(unit[:, 2] <= 0)
    if below.size:
        raise PhotostereoError(f"{name}: light {below[0] + 1} points below the horizon (z <= 0)")
    return unit


def read_light_directions(path) -> np.ndarray:
    """Read light directions (K, 3) float64 unit from txt, csv or json.

    A first line holding just the count (the UW ``lights.txt`` layout) is skipped.
    """
    table = _read_table(path, "light directions")
    if table.shape[1] != 3:
        raise PhotostereoError(f"{path}: expected 3 numbers per row, got {table.shape[1]}")
    return check_light_directions(table, str(path))


def read_light_intensities(path, num_lights: int) -> np.ndarray:
    """Read per-light intensities (K, 1) or (K, 3) float64, all positive."""
    table = _read_table(path, "light intensities")
    if table.shape[0] != num_lights:
        raise PhotostereoError(f"{path}: {table.shape[0]} intensities for {num_lights} lights")
    if table.shape[1] not in (1, 3):
        raise PhotostereoError(f"{path}: expected 1 or 3 intensities per row, got {table.shape[1]}")
    if np.any(table <= 0):
        raise PhotostereoError(f"{path}: light intensities must be positive")
    return table


# --------------------------------------------------------------------------- stacks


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
    light_intensities : (K, 1) or (K, C) float, optional
        Divided out per light and channel; ones when absent.
    mask : (H, W) bool, optional
        All pixels when absent.
    normals_gt : (H, W, 3) float, optional
    names : list of str, optional
        What to call each image in error messages.
    srgb : bool
        Linearise sRGB-encoded 8-bit images.
    source : dict, optional

    Returns
    -------
    stack : ImageStack
    """
    k = len(raw_images)
    names = names or [f"image {i + 1}" for i in range(k)]
    if k == 0:
        raise PhotostereoError("images: the stack has no images")
    first = raw_images[0]
    for name, img in zip(names, raw_images):
        if img.shape[:2] != first.shape[:2]:
            raise PhotostereoError(f"{name}: size {img.shape[1]}x{img.shape[0]} differs from {names[0]} ({first.shape[1]}x{first.shape[0]})")
        if img.shape[2] != first.shape[2]:
            raise PhotostereoError(f"{name}: {img.shape[2]} channels, {names[0]} has {first.shape[2]}")
        if img.dtype != first.dtype:
            raise PhotostereoError(f"{name}: pixel type {img.dtype} differs from {names[0]} ({first.dtype})")
    dirs = check_light_directions(light_directions, "light directions")
    if dirs.shape[0] != k:
        raise PhotostereoError(f"light directions: {dirs.shape[0]} lights for {k} images")
    h, w, c = first.shape
    if light_intensities is None:
        intensities = np.ones((k, c))
    else:
        intensities = np.asarray(light_intensities, dtype=np.float64)
        if intensities.shape[1] == 1 and c == 3:
            intensities = np.repeat(intensities, 3, axis=1)
        if intensities.shape[1] == 3 and c == 1:
            intensities = intensities @ np.array([[0.2989], [0.5870], [0.1140]])
        if intensities.shape != (k, c):
            raise PhotostereoError(f"light intensities: shape {intensities.shape}, expected ({k}, {c})")
    scale = full_scale(first.dtype)
    images = np.empty((k, h, w, c), dtype=np.float32)
    saturated = np.empty((k, h, w), dtype=bool)
    dark = np.empty((k, h, w), dtype=bool)
    for i, img in enumerate(raw_images):
        saturated[i] = (img >= scale).any(axis=2) if scale > 1 else (img >= 1.0).any(axis=2)
        dark[i] = (img <= scale * DARK_FRACTION).all(axis=2)
        frame = img.astype(np.float32) / np.float32(scale)
        if srgb:
            frame = srgb_to_linear(frame)
        # Clip at 0 as the DiLiGenT baseline does (float inputs may carry negative noise).
        np.maximum(frame, 0.0, out=frame)
        images[i] = frame / intensities[i].astype(np.float32)
    if mask is None:
        mask = np.ones((h, w), dtype=bool)
    elif mask.shape != (h, w):
        raise PhotostereoError(f"mask: size {mask.shape[1]}x{mask.shape[0]}, images are {w}x{h}")
    if not mask.any():
        raise PhotostereoError("mask: no pixel is inside the mask")
    if normals_gt is not None:
        normals_gt = np.asarray(normals_gt, dtype=np.float32)
        if normals_gt.shape != (h, w, 3):
            raise PhotostereoError(f"ground-truth normals: shape {normals_gt.shape}, expected ({h}, {w}, 3)")
    info = dict(source or {})
    info.setdefault("images", names)
    info["dtype"] = str(first.dtype)
    return ImageStack(
        images=images, light_directions=dirs, light_intensities=intensities, mask=mask,
        saturated=saturated, dark=dark, normals_gt=normals_gt,
        bit_depth=16 if first.dtype == np.uint16 else (8 if first.dtype == np.uint8 else 32),
        source=info,
    )


def read_normals_mat(path, key: str = "Normal_gt") -> np.ndarray:
    """Read ground-truth normals (H, W, 3) float32 from a MATLAB file."""
    import scipy.io

    try:
        data = scipy.io.loadmat(str(path))
    except Exception as exc:
        raise PhotostereoError(f"{path}: cannot read MATLAB file ({exc})") from None
    if key not in data:
        keys = sorted(k for k in data if not k.startswith("__"))
        raise PhotostereoError(f"{path}: no key {key!r} (keys: {', '.join(keys)})")
    normals = np.asarray(data[key], dtype=np.float32)
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise PhotostereoError(f"{path}: {key!r} has shape {normals.shape}, expected (H, W, 3)")
    return normals


def load_diligent(folder, srgb: bool = False) -> ImageStack:
    """Load a stack in the DiLiGenT layout.

    ``filenames.txt``, ``light_directions.txt``, ``light_intensities.txt``,
    ``mask.png`` and optionally ``Normal_gt.mat`` (key ``Normal_gt``).
    """
    folder = Path(folder)
    listing = folder / "filenames.txt"
    names = [ln.strip() for ln in listing.read_text().splitlines() if ln.strip()]
    paths = [folder / n for n in names]
    dirs = read_light_directions(folder / "light_directions.txt")
    if dirs.shape[0] != len(paths):
        raise PhotostereoError(f"{folder / 'light_directions.txt'}: {dirs.shape[0]} lights for {len(paths)} images in {listing}")
    intens_path = folder / "light_intensities.txt"
    intensities = read_light_intensities(intens_path, len(paths)) if intens_path.exists() else None
    raw = read_images(paths)
    mask_path = folder / "mask.png"
    mask = read_mask(mask_path, raw[0].shape[:2]) if mask_path.exists() else None
    gt_path = folder / "Normal_gt.mat"
    normals_gt = read_normals_mat(gt_path) if gt_path.exists() else None
    return build_stack(
        raw, dirs, intensities, mask, normals_gt, names=[str(p) for p in paths], srgb=srgb,
        source={"layout": "diligent", "folder": str(folder),
                "light_directions": str(folder / "light_directions.txt"),
                "light_intensities": str(intens_path) if intensities is not None else None,
                "mask": str(mask_path) if mask is not None else None,
                "normals_gt": str(gt_path) if normals_gt is not None else None},
    )


def load_uw(listing, lights=None) -> ImageStack:
    """Load a UW psmImages stack from its listing ``<object>.txt``.

    The listing holds a count line, the image paths, then the mask path; the paths
    are relative to the folder above the listing's folder. The lights come from
    ``lights.txt`` beside the listing unless ``lights`` names another file.
    """
    listing = Path(listing)
    lines = [ln.strip() for ln in listing.read_text().splitlines() if ln.strip()]
    try:
        count = int(lines[0])
    except (ValueError, IndexError):
        raise PhotostereoError(f"{listing}: first line must be the image count") from None
    if len(lines) < count + 1:
        raise PhotostereoError(f"{listing}: lists {len(lines) - 1} paths, the count line says {count}")
    base = listing.parent.parent
    paths = [base / p for p in lines[1 : 1 + count]]
    mask_path = base / lines[1 + count] if len(lines) > count + 1 else None
    lights_path = Path(lights) if lights else listing.parent / "lights.txt"
    dirs = read_light_directions(lights_path)
    if dirs.shape[0] != count:
        raise PhotostereoError(f"{lights_path}: {dirs.shape[0]} lights for {count} images in {listing}")
    raw = read_images(paths)
    mask = read_mask(mask_path, raw[0].shape[:2]) if mask_path is not None else None
    return build_stack(
        raw, dirs, None, mask, None, names=[str(p) for p in paths],
        source={"layout": "uw", "listing": str(listing), "light_directions": str(lights_path),
                "mask": str(mask_path) if mask_path else None},
    )


LIGHT_FILE_NAMES = ("light_directions.txt", "lights.txt", "light_directions.csv", "lights.csv",
                    "light_directions.json", "lights.json")
INTENSITY_FILE_NAMES = ("light_intensities.txt", "light_intensities.csv", "light_intensities.json")
MASK_FILE_NAMES = ("mask.png", "mask.tif", "mask.tiff", "mask.tga", "mask.bmp")


def load_folder(folder, lights=None, intensities=None, mask=None, srgb: bool = False) -> ImageStack:
    """Load a generic folder: images sorted by name plus a lights file.

    Images are every PNG, TIFF, TGA, JPEG or BMP in the folder except the mask (in
    ``filenames.txt`` order when that exists). The lights file is ``lights`` or the
    first of :data:`LIGHT_FILE_NAMES` present (txt/csv: one ``x y z`` per row, a
    lone count line allowed; json: a list of triples or ``{"directions": ...}``).
    """
    folder = Path(folder)
    listing = folder / "filenames.txt"

    def find(names):
        return next((folder / n for n in names if (folder / n).exists()), None)

    mask_path = Path(mask) if mask else find(MASK_FILE_NAMES)
    if listing.exists():
        paths = [folder / ln.strip() for ln in listing.read_text().splitlines() if ln.strip()]
    else:
        paths = sorted(p for p in folder.iterdir()
                       if p.suffix.lower() in IMAGE_SUFFIXES and p != mask_path
                       and not p.stem.lower().startswith(("mask", "normal")))
    if not paths:
        raise PhotostereoError(f"{folder}: no images found")
    lights_path = Path(lights) if lights else find(LIGHT_FILE_NAMES)
    if lights_path is None:
        raise PhotostereoError(f"{folder}: no lights file ({', '.join(LIGHT_FILE_NAMES[:2])}, ...) and no --lights given")
    dirs = read_light_directions(lights_path)
    if dirs.shape[0] != len(paths):
        raise PhotostereoError(f"{lights_path}: {dirs.shape[0]} lights for {len(paths)} images in {folder}")
    intens_path = Path(intensities) if intensities else find(INTENSITY_FILE_NAMES)
    intens = read_light_intensities(intens_path, len(paths)) if intens_path else None
    raw = read_images(paths)
    mask_arr = read_mask(mask_path, raw[0].shape[:2]) if mask_path else None
    gt_path = folder / "Normal_gt.mat"
    gt = read_normals_mat(gt_path) if gt_path.exists() else None
    return build_stack(
        raw, dirs, intens, mask_arr, gt, names=[str(p) for p in paths], srgb=srgb,
        source={"layout": "folder", "folder": str(folder), "light_directions": str(lights_path),
                "light_intensities": str(intens_path) if intens_path else None,
                "mask": str(mask_path) if mask_path else None},
    )


def load_stack(path, lights=None, intensities=None, mask=None, srgb: bool = False) -> ImageStack:
    """Load a stack from any supported layout, chosen by what ``path`` is.

    * a ``.txt`` file: a UW psmImages listing;
    * a folder with ``filenames.txt`` and ``light_directions.txt``: DiLiGenT;
    * any other folder: a generic folder of images plus a lights file.

    ``lights`` (a file, or a calibration folder holding ``light_directions.txt``
    and optionally ``light_intensities.txt``) replaces the stack's own lights.
    """
    path = Path(path)
    if not path.exists():
        raise PhotostereoError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix.lower() != ".txt":
            raise PhotostereoError(f"{path}: expected a folder or a UW listing (.txt)")
        stack = load_uw(path)
    elif (path / "filenames.txt").exists() and (path / "light_directions.txt").exists():
        stack = load_diligent(path, srgb=srgb)
    else:
        stack = load_folder(path, lights=lights if lights and Path(lights).is_file() else None,
                            intensities=intensities, mask=mask, srgb=srgb)
        lights = None if lights and Path(lights).is_file() else lights
    if mask is not None and stack.source.get("mask") != str(mask):
        m = read_mask(mask, stack.shape)
        stack = ImageStack(**{**stack.__dict__, "mask": m})
    if lights is not None:
        stack = apply_light_files(stack, lights, intensities)
    return stack


def apply_light_files(stack: ImageStack, lights, intensities=None) -> ImageStack:
    """Replace a stack's lights with those of a file or calibration folder."""
    lights = Path(lights)
    if lights.is_dir():
        dirs = read_light_directions(lights / "light_directions.txt")
        ipath = lights / "light_intensities.txt"
        intensities = intensities or (ipath if ipath.exists() else None)
    else:
        dirs = read_light_directions(lights)
    if dirs.shape[0] != stack.num_lights:
        raise PhotostereoError(f"{lights}: {dirs.shape[0]} lights for {stack.num_lights} images")
    intens = read_light_intensities(intensities, stack.num_lights) if intensities else None
    out = stack.with_lights(dirs, intens)
    out.source["light_directions"] = str(lights)
    if intensities:
        out.source["light_intensities"] = str(intensities)
    return out


# -------------------------------------------------------------------------- writing


@contextlib.contextmanager
def atomic_path(target):
    """Yield a temporary path beside ``target``; rename it onto ``target`` on success.

    On any exception (Ctrl-C included) the temporary file is removed, so no
    half-written output is ever left under the target's name.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix + ".part", dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_directory(target, force: bool = False):
    """Yield a fresh temporary folder beside ``target``; move it into place on success.

    A non-empty ``target`` is an error unless ``force``, in which case it is
    replaced only once the new contents are complete.
    """
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise PhotostereoError(f"{target}: exists and is not a folder")
    if target.is_dir() and any(target.iterdir()) and not force:
        raise PhotostereoError(f"{target}: output folder is not empty (use --force to overwrite)")
    parent = target.parent if str(target.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".part", dir=parent))
    except OSError as exc:
        raise PhotostereoError(f"{target}: cannot write output folder ({exc.strerror})") from None
    try:
        yield tmp
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=parent))
            os.replace(target, old / "x")
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_image(path, image: np.ndarray) -> None:
    """Write an 8- or 16-bit image (RGB order, or grey) with OpenCV, atomically."""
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
    """Save a NumPy array atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array))


def write_json(path, data) -> None:
    """Write JSON atomically (NumPy scalars and arrays converted)."""

    def default(obj):
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"not JSON serialisable: {type(obj)}")

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=default) + "\n")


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
