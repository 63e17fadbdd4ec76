"""Estimation in row bands, so that memory stays bounded whatever the stack size.

A stack too large for memory (96 lights of 4000x3000 16-bit RGB is 6.9 GB raw,
13.8 GB as float32) is decoded once, image by image, into a :class:`RawCache`:
one file of the raw values, (K, H, W, C), written and read with plain file I/O
(not ``np.memmap``, whose touched pages would count as resident memory). A
:class:`LazyStack` then hands out bands of rows across all K images as small
:class:`~photostereo.stack.ImageStack` objects, converted by the same elementwise
code as the in-memory loader.

The tile API is three functions that :mod:`photostereo.distributed` maps onto
``dask.array.map_blocks`` unchanged:

* :func:`band_stack` turns a raw band (K, h, W, C) and its mask into an ImageStack;
* :func:`solve_tile` fits a band and packs the result into an (h, W, F) float32 block
  (fields: :func:`tile_fields`);
* :func:`unpack_tiles` turns the (H, W, F) array of all blocks into a NormalEstimate.

Pixels are fitted independently; the rough models share one roughness, fitted
first on a subsample of rows (:func:`fit_scene_roughness`) and then held fixed in
every tile. The bands depend only on the stack and the memory budget, so a run
is reproducible bit for bit, and a Dask run gives the same bits as a local one.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from photostereo.errors import PhotostereoError
from photostereo.estimate import (
    AUTO,
    LAMBERTIAN_MODELS,
    MODELS,
    ROUGH_MODELS,
    NormalEstimate,
    check_model_keywords,
    distrust_unseen_and_unlit,
    fit_observations,
    masked_observations,
)
from photostereo.estimate.lambertian import MIN_OBSERVATIONS, observation_noise, warn_clipped_at_one
from photostereo.estimate.observations import stack_unshadowed
from photostereo.evaluate import check_ground_truth_facing
from photostereo.io import (
    NUMBER,
    StackFiles,
    _check_mask_size,
    _FrameAssembly,
    bit_depth_of,
    check_observations,
    check_srgb,
    check_white_level,
    convert_raw,
    default_threads,
    expand_intensities,
    flag_frame,
    full_scale,
    iter_images,
    read_mask,
    read_normals_mat,
    warn_image_headers,
    warn_white_level,
    white_level,
)
from photostereo.stack import ImageStack
from photostereo.threads import solver_threads

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "DEFAULT_MEMORY_FRACTION", "BASELINE_BYTES", "parse_memory", "format_bytes",
    "cgroup_memory_limit", "memory_limit", "default_memory_budget", "bytes_per_band_pixel",
    "bytes_per_image_pixel", "in_memory_bytes", "plan_rows", "band_plan_bytes", "RawCache", "LazyStack",
    "open_lazy_stack", "band_stack", "stack_band", "tile_fields", "solve_tile", "unpack_tiles",
    "strided_substack", "resolve_model", "band_noise", "check_tiled_model", "estimate_in_tiles"
]


# ----------------------------------------------------------------------- memory

DEFAULT_MEMORY_FRACTION = 0.5
"""The default budget is this fraction of the machine's physical memory or of its
cgroup's memory limit (a fixed number per machine, so the bands, and the results,
do not vary between runs; under ``ulimit -v`` it also depends on what is mapped
when the budget is taken: :func:`default_memory_budget`)."""

BASELINE_BYTES = 400 * 2**20
"""Python, NumPy, SciPy, OpenCV and numba once imported (measured: ~330 MB RSS)."""

SOLVER_BYTES = {"lambertian": 56, "lambertian-robust": 96}
"""Working bytes per observation (light x pixel) of the solvers beyond the converted
band, rough models (and ``auto``, which may choose one) :data:`ROUGH_SOLVER_BYTES`.
Upper bounds: with them a 4000x3000, 96-light band plan for 8 GiB peaked at 4.5 GiB
(benchmarks/bench_memory.py); tests/test_tiles.py checks them with tracemalloc."""
ROUGH_SOLVER_BYTES = 160

UNITS = {"": 1, "b": 1, "k": 2**10, "kb": 2**10, "kib": 2**10, "m": 2**20, "mb": 2**20, "mib": 2**20,
         "g": 2**30, "gb": 2**30, "gib": 2**30, "t": 2**40, "tb": 2**40, "tib": 2**40}


def parse_memory(text: str, name: str = "--memory") -> int:
    """Bytes from a size such as ``"8G"``, ``"512MiB"`` or ``"1.5g"`` (binary units).

    References
    ----------
    .. [1] IEC 80000-13:2008, binary prefixes (KiB, MiB, GiB) for sizes in bytes.

    Examples
    --------
    >>> from photostereo.tiles import parse_memory
    >>> parse_memory("8G"), parse_memory("512MiB"), parse_memory("1.5g")
    (8589934592, 536870912, 1610612736)
    """
    # A plain ASCII number, as a light file's (float() took 1_5 as 15, full-width digits and
    # surrounding spaces), then its unit, one space between allowed as format_bytes writes it.
    number = str(text).rstrip("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ")
    unit = str(text)[len(number):].lower()
    number = number.removesuffix(" ") if unit else number
    if NUMBER.fullmatch(number) is None:
        raise PhotostereoError(f"{name}: cannot read {text!r} as a size (a plain number with a unit, e.g. 8G, 512M)")
    value = float(number)
    if unit not in UNITS or not np.isfinite(value) or value <= 0:
        raise PhotostereoError(f"{name}: cannot read {text!r} as a positive size (e.g. 8G, 512M)")
    return int(value * UNITS[unit])


def format_bytes(n: float) -> str:
    """``"6.9 GiB"`` style.

    References
    ----------
    .. [1] IEC 80000-13:2008, binary prefixes (KiB, MiB, GiB) for sizes in bytes.

    Examples
    --------
    >>> from photostereo.tiles import format_bytes
    >>> format_bytes(7.4e9), format_bytes(2048)
    ('6.9 GiB', '2.0 KiB')
    """
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


CGROUP_ROOT = Path("/sys/fs/cgroup")
"""Where the cgroup file systems are mounted (v2 at the top, v1 under ``memory/``)."""
PROC_SELF = Path("/proc/self")


def physical_memory() -> int:
    """The machine's physical memory in bytes."""
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def cgroup_memory_limit() -> int | None:
    """The tightest memory limit of this process's cgroup and its ancestors, in bytes.

    Reads cgroup v2 ``memory.max`` and v1 ``memory.limit_in_bytes`` along the
    path of ``/proc/self/cgroup`` (and at the mount's top, which is the
    container's own cgroup inside a container). None when no limit is set.

    References
    ----------
    .. [1] The Linux kernel's Control Group v2 documentation (``memory.max``); cgroup v1
           ``memory.limit_in_bytes``.

    Examples
    --------
    >>> from photostereo.tiles import cgroup_memory_limit
    >>> limit = cgroup_memory_limit()  # None where no cgroup limits memory
    >>> limit is None or limit > 0
    True
    """
    try:
        lines = (PROC_SELF / "cgroup").read_text().splitlines()
    except OSError:
        lines = []
    files = {CGROUP_ROOT / "memory.max", CGROUP_ROOT / "memory" / "memory.limit_in_bytes"}
    for line in lines:
        if line.count(":") < 2:
            continue
        hierarchy, controllers, path = line.split(":", 2)
        if hierarchy == "0":
            folder, name = CGROUP_ROOT, "memory.max"
        elif "memory" in controllers.split(","):
            folder, name = CGROUP_ROOT / "memory", "memory.limit_in_bytes"
        else:
            continue
        parts = Path(path.strip()).parts[1:]
        files.update(folder.joinpath(*parts[:depth]) / name for depth in range(len(parts) + 1))
    limits = []
    for file in files:
        try:
            text = file.read_text().strip()
        except OSError:
            continue
        if text.isdigit():  # "max" (v2) means none; v1 writes a huge number instead
            limits.append(int(text))
    limit = min(limits, default=None)
    return limit if limit is not None and limit < physical_memory() else None


def address_space_left() -> int | None:
    """Bytes of address space this process may still map under ``ulimit -v``
    (``RLIMIT_AS``), or None when there is no such limit."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    try:
        mapped = int((PROC_SELF / "statm").read_text().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        mapped = BASELINE_BYTES
    return max(0, soft - mapped)


def memory_limit() -> int:
    """The most memory this process can get: physical memory, capped by a cgroup
    limit and by the address space left under ``ulimit -v``.

    References
    ----------
    .. [1] The Linux kernel's Control Group v2 documentation (``memory.max``); cgroup v1
           ``memory.limit_in_bytes``.
    .. [2] POSIX getrlimit(): RLIMIT_AS, the address-space limit that ``ulimit -v`` sets.

    Examples
    --------
    >>> from photostereo.tiles import memory_limit, physical_memory
    >>> 0 < memory_limit() <= physical_memory()
    True
    """
    limits = [physical_memory(), cgroup_memory_limit(), address_space_left()]
    return min(limit for limit in limits if limit is not None)


def default_memory_budget() -> int:
    """:data:`DEFAULT_MEMORY_FRACTION` of the physical memory or of a cgroup memory limit,
    whichever is smaller; under ``ulimit -v`` at most :data:`BASELINE_BYTES` (already
    mapped) plus that fraction of the address space left (the rest goes to thread
    stacks, allocator arenas and mapped libraries, which count there too).

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).
    .. [2] The Linux kernel's Control Group v2 documentation (``memory.max``); cgroup v1
           ``memory.limit_in_bytes``.

    Examples
    --------
    >>> from photostereo.tiles import DEFAULT_MEMORY_FRACTION, default_memory_budget, memory_limit
    >>> default_memory_budget() <= DEFAULT_MEMORY_FRACTION * memory_limit() + 1
    True
    """
    limit = min(physical_memory(), cgroup_memory_limit() or physical_memory())
    budget = DEFAULT_MEMORY_FRACTION * limit
    address_space = address_space_left()
    if address_space is not None:
        budget = min(budget, BASELINE_BYTES + DEFAULT_MEMORY_FRACTION * address_space)
    return int(budget)


def solver_bytes(model: str) -> int:
    return SOLVER_BYTES.get(model, ROUGH_SOLVER_BYTES)


def bytes_per_band_pixel(num_lights: int, channels: int, itemsize: int, model: str) -> int:
    """Working bytes per pixel of a band: raw, converted, grey, flags, masked copies, solver.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo.tiles import bytes_per_band_pixel
    >>> bytes_per_band_pixel(96, 3, 2, "lambertian-robust") < bytes_per_band_pixel(96, 3, 2, "oren-nayar")
    True
    """
    per_observation = (channels * (itemsize + 4 + 4)  # raw, float32 frame, masked colour
                       + 4 + 4 + 3                      # grey (and its product), dark/saturated/usable
                       + 4 + 1 + solver_bytes(model))   # masked grey, masked usable, solver
    return num_lights * per_observation


def bytes_per_image_pixel(channels: int, model: str, with_truth: bool) -> int:
    """Bytes per pixel of the whole-image arrays kept while tiling (blocks, maps, mask).

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo.tiles import bytes_per_image_pixel
    >>> bytes_per_image_pixel(3, "oren-nayar", True) > bytes_per_image_pixel(3, "lambertian-robust", False)
    True
    """
    fields = sum(width for _, width in tile_fields(model, channels))
    return 2 * 4 * fields + 2 + 2 + (12 if with_truth else 0)


def in_memory_bytes(num_lights: int, shape, channels: int, itemsize: int, mask_pixels: int, model: str) -> int:
    """Peak bytes of the in-memory path: every image decoded, converted and fitted at once.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo.tiles import format_bytes, in_memory_bytes
    >>> format_bytes(in_memory_bytes(96, (512, 612), 3, 2, 100_000, "lambertian-robust"))
    '2.1 GiB'
    """
    h, w = shape
    frames = num_lights * h * w * (channels * (itemsize + 4) + 2 + 4)  # raw list, images, flags, grey
    fitted = num_lights * mask_pixels * (4 + 1 + 4 * channels + solver_bytes(model))
    return BASELINE_BYTES + frames + fitted + h * w * bytes_per_image_pixel(channels, model, True)


def plan_rows(shape, num_lights: int, channels: int, itemsize: int, model: str, budget: int,
              with_truth: bool = False) -> int:
    """Rows per band so that the estimation stays within ``budget`` bytes.

    Raises
    ------
    PhotostereoError
        When not even one row fits (naming ``--memory`` and what is needed).

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo.tiles import plan_rows
    >>> rows = plan_rows((512, 612), 96, 3, 2, "lambertian-robust", budget=2 ** 30)
    >>> 0 < rows <= 512
    True
    """
    h, w = shape
    fixed = band_plan_bytes(shape, num_lights, channels, itemsize, model, 0, with_truth)
    per_row = band_plan_bytes(shape, num_lights, channels, itemsize, model, 1, with_truth) - fixed
    rows = (budget - fixed) // per_row
    if rows < 1:
        raise PhotostereoError(f"--memory: {format_bytes(budget)} is too little for a {w}x{h} stack of "
                               f"{num_lights} lights; it needs at least {format_bytes(fixed + per_row)}")
    return int(min(h, rows))


def band_plan_bytes(shape, num_lights: int, channels: int, itemsize: int, model: str, rows: int,
                    with_truth: bool = False) -> int:
    """Peak bytes of the estimation in bands of ``rows`` rows of an (H, W) stack: the baseline, the
    whole-image arrays and one band (what :func:`plan_rows` keeps within the budget).

    References
    ----------
    .. [1] The README's ``--memory`` (section "Using it"); ``reconstruct`` warns where
           ``--tile-rows`` asks for more than it.

    Examples
    --------
    >>> from photostereo.tiles import band_plan_bytes, format_bytes, plan_rows
    >>> rows = plan_rows((512, 612), 96, 3, 2, "lambertian-robust", budget=2 ** 30)
    >>> band_plan_bytes((512, 612), 96, 3, 2, "lambertian-robust", rows) <= 2 ** 30
    True
    """
    h, w = shape
    return (BASELINE_BYTES + h * w * bytes_per_image_pixel(channels, model, with_truth)
            + rows * w * bytes_per_band_pixel(num_lights, channels, itemsize, model))


# ------------------------------------------------------------------- raw cache


class RawCache:
    """The raw images of a stack in one file, (K, H, W, C), read back in row bands.

    Picklable (a path and a shape), so that Dask workers that see the same file
    system can read bands themselves; ``__getitem__`` lets ``dask.array.from_array``
    wrap it.

    Parameters
    ----------
    path : Path
        The cache file.
    shape : (K, H, W, C)
    dtype : uint8, uint16 or float32

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> import tempfile
    >>> import numpy as np
    >>> from photostereo.tiles import RawCache
    >>> images = np.arange(2 * 4 * 3, dtype=np.uint16).reshape(2, 4, 3, 1)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     cache = RawCache.create(folder, images.shape, np.uint16)
    ...     for k, image in enumerate(images):
    ...         cache.write_image(k, image)
    ...     print(bool((cache.read_band(1, 3) == images[:, 1:3]).all()))
    True
    """

    def __init__(self, path, shape, dtype):
        self.path = Path(path)
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self.ndim = 4

    @classmethod
    def create(cls, folder, shape, dtype) -> "RawCache":
        """An empty (sparse) cache file ``raw.bin`` in ``folder``, after checking the free space."""
        folder = Path(folder)
        cache = cls(folder / "raw.bin", shape, dtype)
        free = shutil.disk_usage(folder).free
        if free < cache.nbytes:
            raise PhotostereoError(f"{folder}: the image cache needs {format_bytes(cache.nbytes)}, only "
                                   f"{format_bytes(free)} free (choose another place with --cache-dir)")
        with cache._writing(), open(cache.path, "wb") as fh:
            fh.truncate(cache.nbytes)
        return cache

    @contextlib.contextmanager
    def _writing(self):
        """Turn a failed write of the cache (a full disk, a file-size limit) into an error naming the cache:
        the OSError of a write says only "No space left on device", without the file."""
        try:
            yield
        except OSError as exc:
            if exc.filename not in (None, str(self.path)):
                raise
            raise PhotostereoError(f"{self.path}: cannot write the image cache ({exc.strerror or exc}; "
                                   "choose another place with --cache-dir)") from None

    @property
    def frame_bytes(self) -> int:
        return int(np.prod(self.shape[1:])) * self.dtype.itemsize

    @property
    def row_bytes(self) -> int:
        return self.shape[2] * self.shape[3] * self.dtype.itemsize

    @property
    def nbytes(self) -> int:
        return self.shape[0] * self.frame_bytes

    def write_image(self, index: int, image: np.ndarray) -> None:
        """Store image ``index``, (H, W, C) of the cache's dtype."""
        image = np.ascontiguousarray(image, dtype=self.dtype)
        with self._writing(), open(self.path, "r+b") as fh:
            fh.seek(index * self.frame_bytes)
            fh.write(memoryview(image).cast("B"))

    def read_image(self, index: int) -> np.ndarray:
        """Image ``index``: (H, W, C) of the cache's dtype."""
        count = int(np.prod(self.shape[1:]))
        image = np.fromfile(self.path, dtype=self.dtype, count=count, offset=index * self.frame_bytes)
        if image.size != count:
            raise PhotostereoError(f"{self.path}: image cache is truncated")
        return image.reshape(self.shape[1:])

    def read_band(self, first: int, stop: int) -> np.ndarray:
        """Rows ``first:stop`` of every image: (K, stop - first, W, C)."""
        k, h, w, c = self.shape
        first, stop = max(0, first), min(h, stop)
        out = np.empty((k, max(0, stop - first), w, c), dtype=self.dtype)
        if out.size == 0:
            return out
        with open(self.path, "rb", buffering=0) as fh:
            for i in range(k):
                view = memoryview(out[i]).cast("B")
                offset = i * self.frame_bytes + first * self.row_bytes
                done = 0
                while done < len(view):
                    got = os.preadv(fh.fileno(), [view[done:]], offset + done)
                    if got <= 0:
                        raise PhotostereoError(f"{self.path}: image cache is truncated")
                    done += got
        return out

    def __getitem__(self, key) -> np.ndarray:
        key = key if isinstance(key, tuple) else (key,)
        key = key + (slice(None),) * (4 - len(key))
        rows = key[1] if isinstance(key[1], slice) else slice(key[1], key[1] + 1)
        start, stop, step = rows.indices(self.shape[1])
        band = self.read_band(start, stop) if stop > start else np.empty((self.shape[0], 0) + self.shape[2:], self.dtype)
        out = band[(key[0], slice(None, None, step), key[2], key[3])]
        return out if isinstance(key[1], slice) else out[:, 0]

    def __repr__(self) -> str:
        return f"RawCache({str(self.path)!r}, shape={self.shape}, dtype={self.dtype})"


@dataclass(frozen=True)
class LazyStack:
    """A stack whose images stay on disk; an :class:`ImageStack` band by band.

    Attributes
    ----------
    cache : RawCache
        (K, H, W, C) raw values.
    light_directions : (K, 3) float64
    light_intensities : (K, C) float64
    mask : (H, W) bool
    normals_gt : (H, W, 3) float32 or None
    srgb : bool
    source : dict
    counts : dict
        ``saturated_observations``, ``dark_observations`` inside the mask.
    white : float or None
        Raw white level below full scale (:func:`photostereo.io.white_level`), or None.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.io import find_stack_files
    >>> from photostereo.tiles import open_lazy_stack
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0))
    >>> lazy = open_lazy_stack(find_stack_files(synthetic.write_scene(scene, Path(tmp.name) / "s")), tmp.name)
    >>> band = lazy.band(0, 8)
    >>> lazy.num_lights, lazy.shape, band.shape
    (8, (24, 24), (8, 24))
    >>> tmp.cleanup()
    """

    cache: RawCache
    light_directions: np.ndarray
    light_intensities: np.ndarray
    mask: np.ndarray
    normals_gt: np.ndarray | None = None
    srgb: bool = False
    source: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    white: float | None = None

    @property
    def num_lights(self) -> int:
        return self.cache.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        return self.cache.shape[1:3]

    @property
    def num_channels(self) -> int:
        return self.cache.shape[3]

    @property
    def bit_depth(self) -> int:
        return bit_depth_of(self.cache.dtype)

    def band(self, first: int, stop: int) -> ImageStack:
        """Rows ``first:stop`` as an ImageStack (converted as the in-memory loader does)."""
        return band_stack(self.cache.read_band(first, stop), self.mask[first:stop], self.light_directions,
                          self.light_intensities, self.srgb, self.white)


class _CacheFill(_FrameAssembly):
    """Decoded images written into a :class:`RawCache` from the decoding threads, with the
    counts :func:`open_lazy_stack` checks: image 0 creates the cache and checks the mask
    (``mask``, read beforehand, or None for every pixel) against its size."""

    def __init__(self, files: StackFiles, cache_folder, mask: np.ndarray | None):
        super().__init__([str(p) for p in files.image_paths])
        self.files, self.cache_folder, self.mask = files, cache_folder, mask
        self.lock = threading.Lock()

    def _lay_out(self, first: np.ndarray) -> None:
        files, k = self.files, len(self.names)
        check_srgb(first.dtype, files.srgb, self.names[0])
        check_white_level(files.white_level, first.dtype, self.names[0])
        h, w, c = first.shape
        if self.mask is None:
            self.mask = np.ones((h, w), dtype=bool)
        else:
            _check_mask_size(files.mask_path, self.mask, (h, w))
        self.intensities = expand_intensities(files.light_intensities, k, c,
                                              str(files.source.get("light_intensities") or "light intensities"))
        self.cache = RawCache.create(self.cache_folder, (k, h, w, c), first.dtype)
        self.usable = np.zeros(int(self.mask.sum()), dtype=np.int32)
        self.counts = np.zeros((k, 2), dtype=np.int64)  # saturated, dark inside the mask
        self.peaks = np.zeros(k, dtype=np.int64)  # each frame's largest value, for white_level
        self.first = first

    def _fill(self, index: int, raw: np.ndarray) -> None:
        self.cache.write_image(index, raw)
        self.peaks[index] = self._count(index, raw, self.files.white_level)

    def _count(self, index: int, raw: np.ndarray, white: float | None = None) -> int:
        """Count image ``index``'s flags inside the mask (at ``white``, or full scale); return its peak,
        which the flags' pass finds (:func:`photostereo.io.flag_frame`)."""
        usable = np.empty(self.usable.size, dtype=bool)
        dark, saturated, peak = flag_frame(raw, self.mask, usable, white)
        self.counts[index] = saturated, dark
        with self.lock:
            self.usable += usable
        return peak


def open_lazy_stack(files: StackFiles, cache_folder, threads: int | None = None, progress=None) -> LazyStack:
    """Decode a stack's images, once each, into a :class:`RawCache` in ``cache_folder``.

    Checks what :func:`photostereo.io.load_files` checks (one size, channel count
    and bit depth; mask size; usable observations) while holding only a few
    decoded images at a time.

    Parameters
    ----------
    files : StackFiles
    cache_folder : Path
        Where the cache file goes (removed by the caller).
    threads : int, optional
        Decoder threads.
    progress : callable, optional
        ``progress(done, total)`` after each image.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.io import find_stack_files
    >>> from photostereo.tiles import open_lazy_stack
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0))
    >>> lazy = open_lazy_stack(find_stack_files(synthetic.write_scene(scene, Path(tmp.name) / "s")), tmp.name)
    >>> bool((lazy.band(0, 24).images == scene.to_stack().images).all())
    True
    >>> tmp.cleanup()
    """
    paths = [str(p) for p in files.image_paths]
    k = len(paths)
    warn_image_headers(files.image_paths, files.mask_path, files.srgb)
    # Read here, not in a decoding thread, whose stderr (a warning's too) is captured as decoder chatter.
    mask = read_mask(files.mask_path) if files.mask_path is not None else None
    fill = _CacheFill(files, cache_folder, mask)
    workers = threads or default_threads()
    # Each image goes into the cache in the thread that decoded it; a batch of them at a time, so that
    # the progress lines come between batches, when stderr is not the decoders'.
    for i, problem in enumerate(iter_images(files.image_paths, workers, then=fill.add, batch=workers)):
        if problem is not None:
            raise problem
        if progress is not None:
            progress(i + 1, k)
    white = files.white_level
    if white is None:
        white = white_level(int(fill.peaks.max()), fill.first.dtype)
    if files.white_level is None and white < full_scale(fill.first.dtype):  # count again at its own full scale
        fill.usable[:] = 0
        for index in range(k):
            fill._count(index, fill.cache.read_image(index), white)
        saturated = int(fill.counts[:, 0].sum())
        warn_white_level(files.name, white, saturated, k * int(fill.usable.size))
    (h, w), cache, mask, intensities, usable = fill.first.shape[:2], fill.cache, fill.mask, fill.intensities, fill.usable
    saturated, dark = (int(n) for n in fill.counts.sum(axis=0))
    check_observations(usable, dark, saturated, k * usable.size, files.name)
    normals_gt = None
    if files.normals_gt_path is not None:
        normals_gt = read_normals_mat(files.normals_gt_path)
        if normals_gt.shape != (h, w, 3):
            raise PhotostereoError(f"{files.normals_gt_path}: shape {normals_gt.shape}, expected ({h}, {w}, 3)")
        check_ground_truth_facing(normals_gt, mask, str(files.normals_gt_path))
    # Not the cache's path: it is removed with the run's temporary folder, and the report would name a lost file.
    source = {**files.source, "images": paths, "dtype": str(cache.dtype)}
    clipped = white < full_scale(cache.dtype)
    if clipped:
        source["white_level"] = white
    return LazyStack(cache=cache, light_directions=files.light_directions, light_intensities=intensities,
                     mask=mask, normals_gt=normals_gt, srgb=files.srgb, source=source,
                     counts={"saturated_observations": saturated, "dark_observations": dark},
                     white=white if clipped else None)


# ---------------------------------------------------------------------- tile API


def band_stack(raw: np.ndarray, mask: np.ndarray, light_directions: np.ndarray, light_intensities: np.ndarray,
               srgb: bool = False, white: float | None = None) -> ImageStack:
    """An ImageStack of one band of raw rows.

    Parameters
    ----------
    raw : (K, h, W, C) uint8, uint16 or float32
    mask : (h, W) bool
    light_directions : (K, 3) float64
    light_intensities : (K, C) float64
    srgb : bool
    white : float, optional
        Raw white level below full scale (:func:`photostereo.io.white_level`).

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> import numpy as np
    >>> from photostereo.tiles import band_stack
    >>> raw = np.full((8, 2, 24, 1), 30000, np.uint16)
    >>> band = band_stack(raw, stack.mask[:2], stack.light_directions, stack.light_intensities)
    >>> band.shape, round(float(band.images.max()), 4)
    ((2, 24), 0.4578)
    """
    images, saturated, dark = convert_raw(raw, light_intensities[:, None, None, :], srgb, white=white)
    return ImageStack(images=images, light_directions=light_directions, light_intensities=light_intensities,
                      mask=np.ascontiguousarray(mask), saturated=saturated, dark=dark,
                      bit_depth=bit_depth_of(raw.dtype))


def stack_band(stack: ImageStack, first: int, stop: int) -> ImageStack:
    """Rows ``first:stop`` of an in-memory ImageStack (views).

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> from photostereo.tiles import stack_band
    >>> stack_band(stack, 4, 10).shape
    (6, 24)
    """
    rows = slice(first, stop)
    return ImageStack(images=stack.images[:, rows], light_directions=stack.light_directions,
                      light_intensities=stack.light_intensities, mask=stack.mask[rows],
                      saturated=stack.saturated[:, rows], dark=stack.dark[:, rows], bit_depth=stack.bit_depth)


STATE_OUTSIDE, STATE_VALID, STATE_FEW, STATE_DEGENERATE, STATE_FACING_AWAY, STATE_UNLIT = 0, 1, 2, 3, 4, 5
"""The ``state`` field of a tile: outside the mask, valid, too few usable observations, degenerate,
facing away or unlit (:func:`photostereo.estimate.distrust_unseen_and_unlit`)."""

INVALID_REASONS = {STATE_FEW: "fewer_than_3_usable_observations", STATE_DEGENERATE: "degenerate_or_ill_conditioned",
                   STATE_FACING_AWAY: "facing_away_nz_at_most_0", STATE_UNLIT: "albedo_below_1/255"}


def tile_fields(model: str, channels: int) -> list[tuple[str, int]]:
    """The (name, width) fields packed in a tile block, in order.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo.tiles import tile_fields
    >>> [name for name, width in tile_fields("lambertian-robust", 3)]
    ['normals', 'albedo', 'residual', 'state']
    """
    fields = [("normals", 3), ("albedo", channels), ("residual", 1), ("state", 1)]
    if model == "lambertian":  # each pixel's observations above 1, which the baseline clips at 1
        fields.append(("clipped", 1))
    if model in ROUGH_MODELS:
        fields += [("roughness", 1), ("uncertainty", 1), ("iterations", 1), ("converged", 1)]
    return fields


@solver_threads()
def solve_tile(band: ImageStack, model: str, *, roughness_mode: str = "scene", max_iter: int | None = None,
               scene_roughness: float | None = None, scene_exposure: float | None = None,
               noise=None) -> np.ndarray:
    """Fit one band and pack the result.

    Parameters
    ----------
    band : ImageStack
        (K, h, W, C) images of the band and its (h, W) mask.
    model, roughness_mode, max_iter :
        As :func:`photostereo.estimate.estimate_normals`.
    scene_roughness : float, optional
        The shared roughness of the rough models (required for them).
    scene_exposure : float, optional
        The exposure of the models not linear in albedo (:func:`resolve_model`'s
        ``info["exposure"]``), so that every band shares one.
    noise : photostereo.noise.NoiseModel, optional
        The stack's noise model (:func:`resolve_model`); for the rough models it
        decides which observations are dark, as in memory.

    Returns
    -------
    block : (h, W, F) float32
        The fields of :func:`tile_fields`; NaN outside the mask (``state`` 0 there).

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> from photostereo.tiles import solve_tile, stack_band, tile_fields
    >>> block = solve_tile(stack_band(stack, 8, 16), "lambertian-robust")
    >>> block.shape == (8, 24, sum(width for _, width in tile_fields("lambertian-robust", 1)))
    True
    """
    fields = tile_fields(model, band.num_channels)
    h, w = band.shape
    block = np.full((h, w, sum(width for _, width in fields)), np.nan, dtype=np.float32)
    columns = _field_columns(fields)
    block[:, :, columns["state"]] = STATE_OUTSIDE
    if not band.mask.any():
        return block
    if model in ROUGH_MODELS and scene_roughness is None:
        raise PhotostereoError("scene_roughness: tiles of a rough model need the shared roughness")
    intensities, usable = masked_observations(band)
    if noise is not None and model in ROUGH_MODELS:
        usable = noise.usable(intensities, band.saturated[:, band.mask], unmeasured=usable)
    elif model == "lambertian-robust":
        usable = stack_unshadowed(band, intensities)
    colour = band.images[:, band.mask, :]
    fit, albedo, _ = fit_observations(intensities, usable, colour, band.light_directions, model,
                                      roughness_mode=roughness_mode, max_iter=max_iter,
                                      scene_roughness=scene_roughness, scene_exposure=scene_exposure,
                                      noise=noise if model in ROUGH_MODELS else None)
    few = usable.sum(axis=0) < MIN_OBSERVATIONS if model != "lambertian" else np.zeros(fit.valid.shape, bool)
    facing_away, unlit = distrust_unseen_and_unlit(fit, albedo, model, float(np.max(band.light_intensities)))
    state = np.select([fit.valid, few, facing_away, unlit],
                      [STATE_VALID, STATE_FEW, STATE_FACING_AWAY, STATE_UNLIT], STATE_DEGENERATE)
    values = {
        "normals": np.where(fit.valid[:, None], fit.normals, np.nan),
        "albedo": albedo,
        "residual": fit.residual,
        "state": state,
    }
    if model == "lambertian":
        values["clipped"] = np.count_nonzero(intensities > 1.0, axis=0)
    if model in ROUGH_MODELS:
        values.update(roughness=fit.roughness, uncertainty=fit.uncertainty, iterations=fit.iterations,
                      converged=fit.converged)
    pixels = block[band.mask]
    for name, _ in fields:
        column = values[name]
        pixels[:, columns[name]] = column if np.ndim(column) == 2 else np.asarray(column)[:, None]
    block[band.mask] = pixels
    return block


def _field_columns(fields) -> dict[str, slice]:
    columns, start = {}, 0
    for name, width in fields:
        columns[name] = slice(start, start + width)
        start += width
    return columns


def unpack_tiles(blocks: np.ndarray, mask: np.ndarray, model: str, channels: int, num_lights: int,
                 info: dict | None = None) -> NormalEstimate:
    """The NormalEstimate of all tiles.

    Parameters
    ----------
    blocks : (H, W, F) float32
        Every tile's block (:func:`solve_tile`) in place.
    mask : (H, W) bool
    model : str
    channels, num_lights : int
    info : dict, optional
        Merged into the estimate's ``info``.

    Returns
    -------
    estimate : NormalEstimate
        ``info`` holds ``invalid_pixels`` and ``invalid_reasons`` counted from the tiles.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> import numpy as np
    >>> from photostereo.estimate import estimate_normals
    >>> from photostereo.tiles import solve_tile, stack_band, unpack_tiles
    >>> blocks = np.concatenate([solve_tile(stack_band(stack, r, r + 8), "lambertian-robust") for r in (0, 8, 16)])
    >>> est = unpack_tiles(blocks, stack.mask, "lambertian-robust", 1, stack.num_lights)
    >>> whole = estimate_normals(stack, "lambertian-robust")
    >>> bool(np.allclose(est.normals, whole.normals, equal_nan=True, atol=1e-6))
    True
    """
    fields = tile_fields(model, channels)
    columns = _field_columns(fields)

    def take(name, dtype=np.float32):
        return np.ascontiguousarray(blocks[:, :, columns[name]].squeeze(axis=2) if columns[name].stop
                                    - columns[name].start == 1 else blocks[:, :, columns[name]], dtype=dtype)

    state = take("state", np.int8)
    valid = state == STATE_VALID
    reasons = {word: int((state == code).sum()) for code, word in INVALID_REASONS.items()}
    estimate_info = {"model": model, "pixels": int(mask.sum()), "lights": int(num_lights),
                     "invalid_pixels": int((mask & ~valid).sum()), "invalid_reasons": reasons, **(info or {})}
    rough = model in ROUGH_MODELS
    if rough:
        converged = take("converged") == 1
        estimate_info["converged_pixels"] = int(converged.sum())
    if model == "lambertian":  # the warning of the in-memory baseline, once for all the tiles
        estimate_info["clipped_observations"] = int(np.nansum(take("clipped", np.float64)))
        warn_clipped_at_one(estimate_info["clipped_observations"], int(num_lights) * estimate_info["pixels"])
    return NormalEstimate(
        normals=take("normals"),
        albedo=take("albedo") if channels > 1 else take("albedo")[:, :, None],
        valid=valid,
        residual=take("residual"),
        roughness=take("roughness") if rough else None,
        uncertainty=take("uncertainty") if rough else None,
        iterations=np.nan_to_num(take("iterations")).astype(np.int32) if rough else None,
        converged=converged if rough else None,
        info=estimate_info,
    )


# ------------------------------------------------------------------ the driver


def bands_of(height: int, rows: int) -> list[tuple[int, int]]:
    """Row ranges ``(first, stop)`` of height/rows bands."""
    return [(first, min(height, first + rows)) for first in range(0, height, rows)]


def get_band(source, first: int, stop: int) -> ImageStack:
    """A band of an ImageStack or a LazyStack."""
    return stack_band(source, first, stop) if isinstance(source, ImageStack) else source.band(first, stop)


def read_sample_rows(source, count: int = 64):
    """Observations of evenly spaced rows of the mask, read one band each.

    Returns
    -------
    intensities : (K, P) float32, usable : (K, P) bool, saturated : (K, P) bool, colour : (K, P, C) float32
        Of the P mask pixels of the rows.
    layout : (2 R - 1, W) bool
        Where those pixels are: the R rows with an empty row between two, so
        that no pixels of different rows are neighbours; where the mask spans
        at most ``count`` rows, all of them as they are, (R, W).
    """
    rows_with_mask = np.flatnonzero(source.mask.any(axis=1))
    if rows_with_mask.size <= count:
        # All of them: read as one band, the rows are the image's and so are their neighbours (the noise
        # model's runs down the columns), so the fits on them are the in-memory ones.
        band = get_band(source, int(rows_with_mask[0]), int(rows_with_mask[-1]) + 1)
        grey, usable = masked_observations(band)
        return grey, usable, band.saturated[:, band.mask], band.images[:, band.mask, :], band.mask
    picks = rows_with_mask[np.linspace(0, rows_with_mask.size - 1, min(count, rows_with_mask.size)).astype(int)]
    picks = np.unique(picks)
    grey, usable, saturated, colour = [], [], [], []
    layout = np.zeros((2 * picks.size - 1, source.mask.shape[1]), dtype=bool)
    for i, row in enumerate(picks):
        band = get_band(source, int(row), int(row) + 1)
        g, u = masked_observations(band)
        grey.append(g)
        usable.append(u)
        saturated.append(band.saturated[:, band.mask])
        colour.append(band.images[:, band.mask, :])
        layout[2 * i] = band.mask[0]
    return (np.concatenate(grey, axis=1), np.concatenate(usable, axis=1), np.concatenate(saturated, axis=1),
            np.concatenate(colour, axis=1), layout)


def fit_scene_roughness(source, model: str, *, roughness_mode: str = "scene", max_iter: int | None = None,
                        sample_rows: int = 64, noise=None,
                        roughness_evidence: bool = True) -> tuple[float, float | None, dict | None]:
    """The shared roughness of a rough model, and its exposure, fitted on evenly spaced rows of the mask.

    Parameters
    ----------
    source : ImageStack or LazyStack
    model : str
        One of the rough models.
    sample_rows : int
        Rows read (one band each) for the fit.
    noise : photostereo.noise.NoiseModel, optional
        Decides which observations are dark (else the loader's flags); in scene
        mode, also whether the fitted roughness is evidence of roughness (else it
        is 0), as in memory (:func:`photostereo.estimate.fit_observations`).
    roughness_evidence : bool
        False keeps the fitted roughness unjudged.

    Returns
    -------
    roughness : float
        Oren-Nayar sigma (radians) or Fujii/EON r.
    exposure : float or None
        The exposure of the models not linear in albedo
        (:func:`photostereo.estimate.oren_nayar.fit_oren_nayar`); None for the others.
    evidence : dict or None
        :func:`photostereo.estimate.select.scene_roughness_evidence` of the sample
        rows' fit, where it was judged.
    """
    grey, usable, saturated, colour, _ = read_sample_rows(source, sample_rows)
    if noise is not None:
        usable = noise.usable(grey, saturated, unmeasured=usable)
    # A per-pixel roughness takes the scene value as its prior's centre, unjudged.
    fit, _, _ = fit_observations(grey, usable, colour, source.light_directions, model, roughness_mode="scene",
                                 max_iter=max_iter, noise=noise if roughness_mode == "scene" else None,
                                 roughness_evidence=roughness_evidence)
    return float(fit.info["roughness"]), fit.info.get("exposure"), fit.info.get("roughness_evidence")


def stack_noise(source):
    """The noise model of a stack, from the residuals of a robust Lambertian fit on sample rows
    (:func:`photostereo.estimate.lambertian.observation_noise`)."""
    grey, usable, _, _, layout = read_sample_rows(source)
    return observation_noise(grey, source.light_directions, usable, layout)


def strided_substack(source, stride: int) -> ImageStack:
    """Every ``stride``-th row and column of a stack, read one row at a time.

    Keeps the image's layout (for decisions that look at neighbours) at a
    ``stride**2``-th of the pixels.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> from photostereo.tiles import strided_substack
    >>> strided_substack(stack, 3).shape
    (8, 8)
    """
    rows = np.arange(stride // 2, source.shape[0], stride)
    bands = [get_band(source, int(r), int(r) + 1) for r in rows]
    cols = slice(stride // 2, None, stride)
    return ImageStack(
        images=np.concatenate([b.images[:, :, cols] for b in bands], axis=1),
        light_directions=source.light_directions, light_intensities=source.light_intensities,
        mask=np.concatenate([b.mask[:, cols] for b in bands], axis=0),
        saturated=np.concatenate([b.saturated[:, :, cols] for b in bands], axis=1),
        dark=np.concatenate([b.dark[:, :, cols] for b in bands], axis=1),
    )


DECISION_SUBIMAGE_PIXELS = 16384
"""Mask pixels of the strided sub-image on which ``--model auto`` decides in bands
(the selection thins it further to its own decision grid)."""


BANDS_SKIP_NON_DIFFUSE = "not in banded estimation"
"""Why ``--model auto`` in bands records its test for light that is not all diffuse as not run."""


def decide_model(source, *, max_iter: int | None = None, noise=None):
    """``--model auto`` for bands: :func:`photostereo.estimate.select.select_model` on a strided sub-image.

    ``noise`` (the stack's noise model) decides which observations the decision uses.

    Returns
    -------
    selection : photostereo.estimate.select.Selection
        The decision only (``final_fit=False``); where it needs no roughness, its ``info["trimming"]``
        and summary line say that the test for light that is not all diffuse was not run.
    """
    from photostereo.estimate.select import select_model

    stride = max(1, int(np.sqrt(source.mask.sum() / DECISION_SUBIMAGE_PIXELS)))
    sub = strided_substack(source, stride)
    intensities, usable = masked_observations(sub)
    base, _, _ = fit_observations(intensities, usable, sub.images[:, sub.mask, :], sub.light_directions,
                                  "lambertian-robust")
    decided = usable if noise is None else noise.usable(intensities, sub.saturated[:, sub.mask],
                                                        unmeasured=usable)
    selection = select_model(intensities, sub.light_directions, decided, sub.mask, base, max_iter=max_iter,
                             final_fit=False, noise=noise)
    selection.info["decision_stride"] = stride
    trimming = None  # as in memory, where a rough decision is not tested for non-diffuse light either
    if selection.roughness_mode is None:
        # In memory auto would now ask whether trimming predicts held-out lights better and fit specular lobes
        # (photostereo.estimate.select.fit_auto); the bands fit neither, which the record says rather than
        # letting the light pass for all diffuse.
        trimming = {"tested": False, "why_not": BANDS_SKIP_NON_DIFFUSE}
        selection.info["summary"] += (f"; not tested for light that is not all diffuse (trimming, specular lobes): "
                                      f"{BANDS_SKIP_NON_DIFFUSE}")
    selection.info["trimming"] = trimming
    return selection


def resolve_model(source, model: str, roughness_mode: str, max_iter: int | None, *,
                  roughness_evidence: bool = True):
    """What the bands fit: the model, its roughness mode and the shared roughness.

    ``"auto"`` is decided on a strided sub-image (:func:`decide_model`); a decision
    for one roughness per region is fitted per pixel in bands (the regions live on
    the decision grid), with the regions' median as the prior centre. A rough
    model's shared roughness is fitted on sample rows (:func:`fit_scene_roughness`),
    and in scene mode kept only as evidence of roughness unless ``roughness_evidence``
    is False (``info["roughness_evidence"]``).
    For the rough models and ``"auto"`` the noise model is estimated once, on the
    sample rows (:func:`stack_noise`); the bands take it from ``info["noise"]``.

    Returns
    -------
    model : str
    roughness_mode : str
    scene_roughness : float or None
    info : dict
        ``selection`` (the evidence) for ``"auto"``; ``noise`` (the noise model,
        :meth:`photostereo.noise.NoiseModel.as_dict`) for the rough models;
        ``exposure`` for the models not linear in albedo (the bands' ``scene_exposure``).

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).
    .. [2] Schwarz, G. (1978). Estimating the dimension of a model. The Annals of
           Statistics, 6(2), 461-464.

    Examples
    --------
    >>> from photostereo import synthetic
    >>> stack = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0)).to_stack()
    >>> from photostereo.tiles import resolve_model
    >>> model, mode, roughness, info = resolve_model(stack, "lambertian-robust", "scene", None)
    >>> model, mode, roughness, sorted(info)
    ('lambertian-robust', 'scene', None, [])
    """
    info: dict = {}
    scene_roughness = None
    noise = stack_noise(source) if model in ROUGH_MODELS + (AUTO,) else None
    if model == AUTO:
        selection = decide_model(source, max_iter=max_iter, noise=noise)
        decision = selection.info["decision"]
        info["selection"] = {k: v for k, v in selection.info.items() if k != "region_map"}
        model = selection.model
        if selection.roughness_mode is not None:
            value = decision["roughness"]
            if isinstance(value, dict):
                value = value.get("median", np.median(list(value.values())))
            scene_roughness = float(value)
            roughness_mode = "scene" if selection.roughness_mode == "scene" else "pixel"
            info["selection"]["banded_roughness_mode"] = roughness_mode
    check_tiled_model(model)
    if model in ROUGH_MODELS and scene_roughness is None:
        scene_roughness, exposure, evidence = fit_scene_roughness(source, model, roughness_mode=roughness_mode,
                                                                  max_iter=max_iter, noise=noise,
                                                                  roughness_evidence=roughness_evidence)
        if exposure is not None:
            info["exposure"] = exposure
        if evidence is not None:
            info["roughness_evidence"] = evidence
    if scene_roughness is not None:
        info.update(roughness=scene_roughness, roughness_mode=roughness_mode)
    if model in ROUGH_MODELS:
        info["noise"] = noise.as_dict()
    return model, roughness_mode, scene_roughness, info


def band_noise(info: dict):
    """The noise model the bands of a rough model use (None for the Lambertian models), from
    :func:`resolve_model`'s ``info``.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo.noise import NoiseModel
    >>> from photostereo.tiles import band_noise
    >>> noise = NoiseModel(offset=1e-6, gain=1e-4, black_level=0.0, observations=100)
    >>> band_noise({}) is None, band_noise({"noise": noise.as_dict()}).gain
    (True, 0.0001)
    """
    from photostereo.noise import NoiseModel

    return NoiseModel.from_dict(info["noise"]) if "noise" in info else None


def check_tiled_model(model: str) -> None:
    """Raise for a model that is not fitted pixel by pixel (``auto`` is resolved before).

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).

    Examples
    --------
    >>> from photostereo.errors import PhotostereoError
    >>> from photostereo.tiles import check_tiled_model
    >>> check_tiled_model("oren-nayar")
    >>> try:
    ...     check_tiled_model("not-a-model")
    ... except PhotostereoError as error:
    ...     print(type(error).__name__)
    PhotostereoError
    """
    if model not in MODELS:
        raise PhotostereoError(f"model: unknown model {model!r} (choose from {', '.join(MODELS)})")
    if model not in LAMBERTIAN_MODELS + ROUGH_MODELS:
        raise PhotostereoError(f"--model {model}: banded estimation (--memory, --tile-rows, --dask) needs a model "
                               f"fitted pixel by pixel ({', '.join(LAMBERTIAN_MODELS + ROUGH_MODELS)} or auto); "
                               "give more --memory or choose one of those")


@solver_threads()
def estimate_in_tiles(
    source,
    model: str = "lambertian-robust",
    *,
    rows: int,
    roughness_mode: str = "scene",
    max_iter: int | None = None,
    progress=None,
    roughness_evidence: bool = True,
) -> NormalEstimate:
    """Estimate normals band by band; peak memory is one band plus the output maps.

    Parameters
    ----------
    source : ImageStack or LazyStack
    model, roughness_mode, max_iter, roughness_evidence :
        As :func:`photostereo.estimate.estimate_normals` (roughness_mode "scene" or "pixel";
        ``"auto"`` is decided first, :func:`resolve_model`; the scene roughness is
        judged on the sample rows, :func:`fit_scene_roughness`).
    rows : int
        Rows per band (:func:`plan_rows`).
    progress : callable, optional
        ``progress(done, total)`` after each band.

    Returns
    -------
    estimate : NormalEstimate
        ``info`` adds ``tiles``, ``rows_per_tile``, for rough models ``roughness``, and
        for ``"auto"`` the ``selection``; ``info["model"]`` is the model fitted.

    References
    ----------
    .. [1] The banded estimation of the README, section "Using it" (``--memory``: large
           stacks kept on disk, estimated in bands of rows).
    .. [2] Oren, M., & Nayar, S. K. (1994). Generalization of Lambert's reflectance
           model. Proceedings of SIGGRAPH '94, 239-246.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo import synthetic
    >>> from photostereo.io import find_stack_files
    >>> from photostereo.tiles import open_lazy_stack
    >>> tmp = tempfile.TemporaryDirectory()
    >>> scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(8, polar_deg=45.0))
    >>> lazy = open_lazy_stack(find_stack_files(synthetic.write_scene(scene, Path(tmp.name) / "s")), tmp.name)
    >>> from photostereo.estimate import estimate_normals
    >>> from photostereo.tiles import estimate_in_tiles
    >>> banded = estimate_in_tiles(lazy, "lambertian-robust", rows=8)
    >>> whole = estimate_normals(lazy.band(0, 24), "lambertian-robust")  # all rows at once
    >>> banded.info["tiles"], bool(np.array_equal(banded.normals, whole.normals, equal_nan=True))
    (3, True)
    >>> tmp.cleanup()
    """
    if rows < 1:
        raise PhotostereoError(f"rows: must be at least 1, got {rows}")
    check_model_keywords(model, {"roughness_mode": roughness_mode, "max_iter": max_iter,
                                 "roughness_evidence": roughness_evidence})
    start = time.perf_counter()
    model, roughness_mode, scene_roughness, info = resolve_model(source, model, roughness_mode, max_iter,
                                                                 roughness_evidence=roughness_evidence)
    noise = band_noise(info)
    timings = {"decision": time.perf_counter() - start}
    h, w = source.shape
    fields = tile_fields(model, source.num_channels)
    blocks = np.empty((h, w, sum(width for _, width in fields)), dtype=np.float32)
    bands = bands_of(h, rows)
    for i, (first, stop) in enumerate(bands):
        blocks[first:stop] = solve_tile(get_band(source, first, stop), model, roughness_mode=roughness_mode,
                                        max_iter=max_iter, scene_roughness=scene_roughness,
                                        scene_exposure=info.get("exposure"), noise=noise)
        if progress is not None:
            progress(i + 1, len(bands))
    timings["total"] = time.perf_counter() - start
    info.update(tiles=len(bands), rows_per_tile=int(rows), timings=timings)
    return unpack_tiles(blocks, source.mask, model, source.num_channels, source.num_lights, info)
