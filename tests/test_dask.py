"""The tile API on Dask: map_blocks over row bands on a local cluster gives the local bits."""

import os
import sys

import numpy as np
import pytest

pytest.importorskip("dask.array", reason="dask is not installed (the optional extra: pip install 'photostereo[dask]')")
import dask  # noqa: E402  (dask.array is importable, so dask is)
distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed "
                                  "(the optional extra: pip install 'photostereo[dask]')")

from photostereo import synthetic as sy  # noqa: E402
from photostereo.cli.main import main  # noqa: E402
from photostereo.errors import PhotostereoError  # noqa: E402
from photostereo.io import find_stack_files  # noqa: E402
from photostereo.tiles import RawCache, estimate_in_tiles, open_lazy_stack  # noqa: E402

ROWS = 7


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scene")
    scene = sy.render(sy.sphere((40, 33)), sy.grid_lights(4, 3, max_polar_deg=60), channels=3,
                      albedo=sy.textured_albedo((40, 33)), shadows="cast", noise=0.003)
    sy.write_scene(scene, folder)
    return folder


@pytest.fixture(scope="module")
def lazy(scene_dir, tmp_path_factory):
    return open_lazy_stack(find_stack_files(scene_dir), tmp_path_factory.mktemp("cache"))


HANG_S = 180
"""A test of this module that takes longer has hung (they take seconds): it fails instead."""


@pytest.fixture(autouse=True)
def no_hang():
    """Fail a test that hangs on the cluster rather than block the suite (SIGALRM interrupts the wait)."""
    import signal

    def hung(signum, frame):
        raise TimeoutError(f"a Dask test ran past {HANG_S} s")

    before = signal.signal(signal.SIGALRM, hung)
    signal.alarm(HANG_S)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, before)


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2,
                                  dashboard_address=":0") as cluster, distributed.Client(cluster) as c:
        yield c


def assert_same_bits(a, b):
    for name in ("normals", "albedo", "valid", "residual"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert a.info["invalid_reasons"] == b.info["invalid_reasons"]


@pytest.mark.parametrize("model", ["lambertian", "lambertian-robust"])
def test_dask_gives_the_single_process_bits(lazy, client, model):
    from photostereo.distributed import estimate_on_dask

    seen = []
    local = estimate_in_tiles(lazy, model, rows=ROWS)
    remote = estimate_on_dask(lazy, model, client=client, rows=ROWS, progress=lambda done, total: seen.append(done))
    assert_same_bits(remote, local)
    assert remote.info["tiles"] == 6 and remote.info["dask"]["workers"] == 1
    assert seen == list(range(1, 7))
    assert np.isfinite(remote.normals[lazy.mask]).mean() > 0.99


def test_the_tiles_are_a_map_blocks_array(lazy):
    from photostereo.distributed import tile_array

    blocks = tile_array(lazy, "lambertian-robust", rows=ROWS)
    assert blocks.shape == (40, 33, 8) and blocks.chunks[0] == (7, 7, 7, 7, 7, 5)
    local = estimate_in_tiles(lazy, "lambertian-robust", rows=ROWS)
    values = blocks.compute(scheduler="sync")
    assert np.array_equal(values[:, :, :3], local.normals, equal_nan=True)


def test_worker_processes_read_the_cache_themselves(lazy):
    from photostereo.distributed import estimate_on_dask

    with distributed.LocalCluster(processes=True, n_workers=1, threads_per_worker=1,
                                  dashboard_address=":0") as cluster:
        remote = estimate_on_dask(lazy, "lambertian-robust", client=cluster.scheduler_address, rows=ROWS)
    assert_same_bits(remote, estimate_in_tiles(lazy, "lambertian-robust", rows=ROWS))



class DyingCache(RawCache):
    """A cache whose reader kills the worker process that reads it (as the kernel's OOM killer would)."""

    def read_band(self, first, stop):
        os._exit(1)


def test_a_band_whose_workers_die_is_one_line_naming_it(lazy):
    """Every worker that read a band died: distributed's KilledWorker came out of reconstruct --dask as
    a traceback; now a PhotostereoError (one line, exit 2) that names the scheduler and the band."""
    import dataclasses

    from photostereo.distributed import estimate_on_dask

    dying = dataclasses.replace(lazy, cache=DyingCache(lazy.cache.path, lazy.cache.shape, lazy.cache.dtype))
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), distributed.LocalCluster(
            processes=True, n_workers=1, threads_per_worker=1, dashboard_address=":0") as cluster:
        with pytest.raises(PhotostereoError) as caught:
            estimate_on_dask(dying, "lambertian-robust", client=cluster.scheduler_address, rows=ROWS)
    message = str(caught.value)
    assert message.startswith(f"--dask {cluster.scheduler_address}: rows ") and "died" in message, message
    assert "\n" not in message


def test_workers_that_cannot_see_the_image_cache_are_told_to_share_it(lazy, client, tmp_path):
    """Workers on other machines that do not see the cache (the default one is in the run's temporary folder):
    the error was the worker's bare "[Errno 2] No such file or directory: '.../raw.bin'"; now it says that the
    workers cannot read the cache, and that --cache-dir must be a folder they share."""
    import dataclasses

    from photostereo.distributed import estimate_on_dask

    elsewhere = RawCache(tmp_path / "not-on-the-workers" / "raw.bin", lazy.cache.shape, lazy.cache.dtype)
    with pytest.raises(PhotostereoError) as caught:
        estimate_on_dask(dataclasses.replace(lazy, cache=elsewhere), "lambertian-robust", client=client, rows=ROWS)
    message = str(caught.value)
    assert message.startswith(f"--dask {client.scheduler.address}: the workers cannot read the image cache "
                              f"{elsewhere.path} (") and "--cache-dir" in message, message


def test_bands_cancelled_on_the_cluster_are_one_line(lazy, client, monkeypatch):
    """A scheduler that goes away mid-run (killed: the client's futures are cancelled, "scheduler-connection-
    lost") let distributed's FutureCancelledError out of reconstruct --dask as a traceback; now it is a
    PhotostereoError naming the scheduler and the band. Here the futures are cancelled as that does."""
    from photostereo.distributed import estimate_on_dask

    original = distributed.as_completed

    def cancelled_first(futures, **options):
        client.cancel(futures)
        return original(futures, **options)

    monkeypatch.setattr(distributed, "as_completed", cancelled_first)
    with pytest.raises(PhotostereoError) as caught:
        estimate_on_dask(lazy, "lambertian-robust", client=client, rows=ROWS)
    message = str(caught.value)
    assert message.startswith(f"--dask {client.scheduler.address}: rows ") and "cancelled" in message, message

def test_cli_dask_output_is_identical(scene_dir, client, tmp_path, capsys):
    local, remote = tmp_path / "local", tmp_path / "remote"
    address = client.scheduler.address
    assert main(["reconstruct", str(scene_dir), "-o", str(local), "--tile-rows", str(ROWS), "--quiet"]) == 0
    assert main(["reconstruct", str(scene_dir), "-o", str(remote), "--tile-rows", str(ROWS),
                 "--dask", address]) == 0
    assert f"on Dask at {address}" in capsys.readouterr().err
    for name in ("normals.npy", "albedo.npy", "valid.npy", "height.npy"):
        assert (local / name).read_bytes() == (remote / name).read_bytes(), name


@pytest.mark.parametrize("address, words", [("nonsense://x", "cannot reach the scheduler"),
                                            ("tcp://127.0.0.1:9", "cannot reach the scheduler")])
def test_an_unreachable_scheduler_is_one_line(scene_dir, tmp_path, capsys, monkeypatch, address, words):
    import photostereo.distributed

    monkeypatch.setattr(photostereo.distributed, "CONNECT_TIMEOUT_S", 1)
    out = tmp_path / "out"
    assert main(["reconstruct", str(scene_dir), "-o", str(out), "--dask", address, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--dask {address}: {words}" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_a_scheduler_without_workers_is_one_line(lazy, monkeypatch):
    """A scheduler that no worker has joined: the bands queued on it and the run waited with nothing said
    (g16 saw it); now, after WORKER_WAIT_S with none joining, one line naming the scheduler."""
    import photostereo.distributed
    from photostereo.distributed import estimate_on_dask

    monkeypatch.setattr(photostereo.distributed, "WORKER_WAIT_S", 1, raising=False)  # before the fix: a hang
    with distributed.LocalCluster(processes=False, n_workers=0, dashboard_address=":0") as cluster:
        with pytest.raises(PhotostereoError) as caught:
            estimate_on_dask(lazy, "lambertian-robust", client=cluster.scheduler_address, rows=ROWS)
    message = str(caught.value)
    assert message == (f"--dask {cluster.scheduler_address}: the scheduler has no workers (none joined in 1 s); "
                       f"start some with `dask worker {cluster.scheduler_address}`"), message


def test_options_the_model_would_ignore_are_refused_before_the_cluster_works(lazy, client):
    """estimate_on_dask(lazy, "lambertian", max_iter=5) fitted the bands without the limit, as
    estimate_in_tiles did; the CLI refuses --max-iter for --model lambertian."""
    from photostereo.distributed import estimate_on_dask

    with pytest.raises(PhotostereoError, match=r"^max_iter: model='lambertian' takes no iteration limit"):
        estimate_on_dask(lazy, "lambertian", client=client, rows=ROWS, max_iter=5)

def test_without_dask_the_error_names_the_extra(monkeypatch):
    from photostereo.distributed import connect

    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(PhotostereoError, match=r"--dask: needs the optional extra: pip install 'photostereo\[dask\]'"):
        connect("tcp://127.0.0.1:8786")


def test_rough_model_bands_on_dask_give_the_single_process_bits(tmp_path, client):
    from photostereo.distributed import estimate_on_dask

    scene = sy.render(sy.sphere((30, 26)), sy.grid_lights(4, 3, max_polar_deg=60), model="oren-nayar",
                      roughness=0.35, albedo=0.6, channels=3)
    sy.write_scene(scene, tmp_path / "rough")
    lazy = open_lazy_stack(find_stack_files(tmp_path / "rough"), tmp_path)
    local = estimate_in_tiles(lazy, "oren-nayar", rows=ROWS)
    remote = estimate_on_dask(lazy, "oren-nayar", client=client, rows=ROWS)
    assert_same_bits(remote, local)
    assert np.array_equal(remote.roughness, local.roughness, equal_nan=True)
    assert remote.info["roughness"] == local.info["roughness"]
