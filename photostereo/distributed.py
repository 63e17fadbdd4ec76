"""The tile API of :mod:`photostereo.tiles` on a Dask cluster (``photostereo[dask]``).

The raw image cache becomes a ``dask.array`` of row bands, (K, rows, W, C) chunks,
and ``dask.array.map_blocks`` runs :func:`photostereo.tiles.solve_tile` on each
band; the blocks come back as the same (H, W, F) array that the local loop fills,
so the results are identical to a single-process run with the same bands.

Workers read the bands from the cache file themselves: they must see the same
file system as the client (a local cluster, or ``--cache-dir`` on a shared
folder), and have photostereo installed.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np

from photostereo.errors import PhotostereoError
from photostereo.estimate import NormalEstimate, check_model_keywords
from photostereo.tiles import LazyStack, band_noise, band_stack, resolve_model, solve_tile, tile_fields, unpack_tiles

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["connect", "tile_array", "estimate_on_dask"]


CONNECT_TIMEOUT_S = 20

WORKER_WAIT_S = 60
"""How long a scheduler without workers is given for one to join before the run stops:
without the wait's end, the bands queued on it waited for ever with nothing said."""


def _require_dask():
    try:
        import dask.array  # noqa: F401
        import distributed  # noqa: F401
    except ImportError:
        raise PhotostereoError("--dask: needs the optional extra: pip install 'photostereo[dask]'") from None


def connect(address: str):
    """A ``distributed.Client`` for a scheduler address (``tcp://host:8786``, ``inproc://...``).

    References
    ----------
    .. [1] Dask and dask.distributed (https://docs.dask.org): ``dask.array.map_blocks`` over
           row bands on a cluster.

    Examples
    --------
    Not run with the tests (``+SKIP``): it needs a running Dask scheduler.

    >>> from photostereo.distributed import connect
    >>> client = connect("tcp://scheduler:8786")  # doctest: +SKIP
    """
    _require_dask()
    from distributed import Client

    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        raise PhotostereoError(f"--dask {address}: cannot reach the scheduler ({exc})") from None


def _tile_of_block(raw, mask, *, light_directions, light_intensities, srgb, white, model, roughness_mode, max_iter,
                   scene_roughness, scene_exposure, noise):
    """map_blocks function: a raw (K, h, W, C) block and its (1, h, W, 1) mask to an (h, W, F) block."""
    band = band_stack(raw, mask[0, :, :, 0], light_directions, light_intensities, srgb, white)
    return solve_tile(band, model, roughness_mode=roughness_mode, max_iter=max_iter,
                      scene_roughness=scene_roughness, scene_exposure=scene_exposure, noise=noise)


def tile_array(stack: LazyStack, model: str, *, rows: int, roughness_mode: str = "scene",
               max_iter: int | None = None, scene_roughness: float | None = None,
               scene_exposure: float | None = None, noise=None):
    """The lazy (H, W, F) float32 dask array of every tile's block.

    Parameters
    ----------
    stack : LazyStack
    model, roughness_mode, max_iter :
        As :func:`photostereo.tiles.estimate_in_tiles`.
    rows : int
        Rows per band (one chunk, one task).
    scene_roughness : float, optional
        The shared roughness of a rough model.
    scene_exposure : float, optional
        The exposure of a model not linear in albedo (:func:`photostereo.tiles.resolve_model`).
    noise : photostereo.noise.NoiseModel, optional
        The noise model of a rough model's bands (:func:`photostereo.tiles.band_noise`).

    References
    ----------
    .. [1] Dask and dask.distributed (https://docs.dask.org): ``dask.array.map_blocks``
           over row bands on a cluster.
    .. [2] The banded estimation of the README, section "Using it" (``--memory``: large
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
    >>> from photostereo.distributed import tile_array
    >>> blocks = tile_array(lazy, "lambertian-robust", rows=8)
    >>> blocks.shape[:2], blocks.numblocks[0]
    ((24, 24), 3)
    >>> tmp.cleanup()
    """
    _require_dask()
    import dask.array as da

    k, h, w, c = stack.cache.shape
    raw = da.from_array(stack.cache, chunks=(k, rows, w, c), meta=np.empty((0, 0, 0, 0), stack.cache.dtype),
                        name=f"photostereo-raw-{stack.cache.path.name}-{abs(hash(str(stack.cache.path)))}")
    mask = da.from_array(stack.mask[None, :, :, None], chunks=(1, rows, w, 1))
    width = sum(n for _, n in tile_fields(model, c))
    return da.map_blocks(
        _tile_of_block, raw, mask, dtype=np.float32, drop_axis=[0, 3], new_axis=[2],
        chunks=(raw.chunks[1], (w,), (width,)), meta=np.empty((0, 0, 0), np.float32),
        light_directions=stack.light_directions, light_intensities=stack.light_intensities, srgb=stack.srgb, white=stack.white,
        model=model, roughness_mode=roughness_mode, max_iter=max_iter, scene_roughness=scene_roughness,
        scene_exposure=scene_exposure, noise=noise,
    )


def _wait_for_a_worker(client) -> None:
    """Raise unless the scheduler has a worker, or gets one within :data:`WORKER_WAIT_S`."""
    if client.scheduler_info().get("workers"):
        return
    try:
        client.wait_for_workers(1, timeout=WORKER_WAIT_S)
    except (TimeoutError, OSError):
        raise PhotostereoError(f"--dask {client.scheduler.address}: the scheduler has no workers (none joined in "
                               f"{WORKER_WAIT_S:g} s); start some with `dask worker {client.scheduler.address}`"
                               ) from None


def _cancel(client, futures) -> None:
    """Cancel the bands still running after one failed; a scheduler already gone cannot be told (CommClosedError
    is an OSError), and the error that follows matters more."""
    with contextlib.suppress(OSError, TimeoutError):
        client.cancel(futures)


def _band_block(future, client, futures, first: int, stop: int, cache_path) -> np.ndarray:
    """The (stop - first, W, F) block of the band of rows ``first:stop``, from its finished future.

    Where every worker that ran the band died (killed for memory, say), distributed's
    ``KilledWorker`` would leave the CLI as a traceback, as would its ``FutureCancelledError``
    where the band was cancelled (the scheduler lost: "scheduler-connection-lost"); and where
    the workers cannot open ``cache_path`` (another machine's folder) their bare ``No such
    file or directory`` would not say why. Each becomes a
    :class:`~photostereo.errors.PhotostereoError` naming the scheduler, and the other bands
    are cancelled rather than left running on the cluster.
    """
    from concurrent.futures import CancelledError

    from distributed.scheduler import KilledWorker

    address = client.scheduler.address
    try:
        return future.result()
    except CancelledError:
        _cancel(client, futures)
        raise PhotostereoError(f"--dask {address}: rows {first}-{stop - 1}: cancelled on the cluster (was the "
                               "scheduler stopped or restarted?)") from None
    except KilledWorker:
        _cancel(client, futures)
        raise PhotostereoError(f"--dask {address}: rows {first}-{stop - 1}: every worker that fitted them died "
                               "(out of memory? see the workers' logs)") from None
    except OSError as exc:
        if exc.filename != str(cache_path):
            raise
        _cancel(client, futures)
        raise PhotostereoError(f"--dask {address}: the workers cannot read the image cache {cache_path} "
                               f"({exc.strerror or exc}); give --cache-dir a folder that they share with this "
                               "machine") from None


def estimate_on_dask(
    stack: LazyStack,
    model: str = "lambertian-robust",
    *,
    client,
    rows: int,
    roughness_mode: str = "scene",
    max_iter: int | None = None,
    progress=None,
    roughness_evidence: bool = True,
) -> NormalEstimate:
    """:func:`photostereo.tiles.estimate_in_tiles` with the bands computed on a Dask cluster.

    Parameters
    ----------
    stack : LazyStack
    model, rows, roughness_mode, max_iter, progress, roughness_evidence :
        As :func:`photostereo.tiles.estimate_in_tiles`.
    client : distributed.Client or str
        A client, or a scheduler address for :func:`connect`.

    Returns
    -------
    estimate : NormalEstimate
        ``info["dask"]`` holds the scheduler address and the worker count.

    References
    ----------
    .. [1] Dask and dask.distributed (https://docs.dask.org): ``dask.array.map_blocks`` over
           row bands on a cluster.
    .. [2] The banded estimation of the README, section "Using it" (``--dask ADDRESS``).

    Examples
    --------
    Not run with the tests (``+SKIP``): it needs a running Dask scheduler, and a stack on
    disk (:func:`photostereo.tiles.open_lazy_stack`) that its workers can read.

    >>> from photostereo.distributed import connect, estimate_on_dask
    >>> from photostereo.io import find_stack_files
    >>> from photostereo.tiles import open_lazy_stack
    >>> lazy = open_lazy_stack(find_stack_files("examples/rough_bumpy_sphere"), "cache")  # doctest: +SKIP
    >>> client = connect("tcp://scheduler:8786")  # doctest: +SKIP
    >>> estimate = estimate_on_dask(lazy, "lambertian-robust", client=client, rows=64)  # doctest: +SKIP
    """
    if rows < 1:
        raise PhotostereoError(f"rows: must be at least 1, got {rows}")
    check_model_keywords(model, {"roughness_mode": roughness_mode, "max_iter": max_iter,
                                 "roughness_evidence": roughness_evidence})
    own = isinstance(client, str)
    client = connect(client) if own else client
    try:
        from distributed import as_completed

        _wait_for_a_worker(client)

        start = time.perf_counter()
        model, roughness_mode, scene_roughness, info = resolve_model(stack, model, roughness_mode, max_iter,
                                                                     roughness_evidence=roughness_evidence)
        timings = {"decision": time.perf_counter() - start}
        blocks_lazy = tile_array(stack, model, rows=rows, roughness_mode=roughness_mode, max_iter=max_iter,
                                 scene_roughness=scene_roughness, scene_exposure=info.get("exposure"),
                                 noise=band_noise(info))
        pieces = blocks_lazy.to_delayed().ravel()
        starts = np.concatenate([[0], np.cumsum(blocks_lazy.chunks[0])])
        futures = client.compute(list(pieces))
        where = {f.key: i for i, f in enumerate(futures)}
        blocks = np.empty(blocks_lazy.shape, dtype=np.float32)
        # Each band fetched in turn as it finishes: as_completed(with_results=True) gathers them
        # concurrently, and once in our test suite that spun without end with every band done
        # (dask/distributed#7331 reports the same loop).
        for done, future in enumerate(as_completed(futures), start=1):
            i = where[future.key]
            blocks[starts[i]:starts[i + 1]] = _band_block(future, client, futures, starts[i], starts[i + 1],
                                                          stack.cache.path)
            if progress is not None:
                progress(done, len(futures))
        timings["total"] = time.perf_counter() - start
        info.update(tiles=len(futures), rows_per_tile=int(rows), timings=timings,
                    dask={"scheduler": client.scheduler.address,
                          "workers": len(client.scheduler_info().get("workers", {}))})
        return unpack_tiles(blocks, stack.mask, model, stack.num_channels, stack.num_lights, info)
    finally:
        if own:
            client.close()
