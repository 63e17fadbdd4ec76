"""Banded estimation: the raw cache, the lazy stack, the tile API and the memory plan."""

import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from photostereo import synthetic as sy
from photostereo.cli.main import main
from photostereo.errors import PhotostereoError
from photostereo.estimate import estimate_normals
from photostereo.io import find_stack_files, load_files
from photostereo.tiles import (
    BASELINE_BYTES,
    RawCache,
    bytes_per_band_pixel,
    bytes_per_image_pixel,
    check_tiled_model,
    estimate_in_tiles,
    in_memory_bytes,
    open_lazy_stack,
    parse_memory,
    plan_rows,
    solve_tile,
    stack_band,
    strided_substack,
    tile_fields,
    unpack_tiles,
)

MODELS = ["lambertian", "lambertian-robust"]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scene")
    scene = sy.render(sy.bumps((45, 38), count=5, amplitude=8.0, width=6.0), sy.grid_lights(5, 3, max_polar_deg=65),
                      channels=3, albedo=sy.textured_albedo((45, 38)), shadows="cast", noise=0.002)
    sy.write_scene(scene, folder)
    return folder


@pytest.fixture(scope="module")
def stacks(scene_dir, tmp_path_factory):
    """The same stack in memory and on disk."""
    files = find_stack_files(scene_dir)
    return load_files(files), open_lazy_stack(files, tmp_path_factory.mktemp("cache"))


def test_raw_cache_round_trip_and_slicing(tmp_path):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 65535, (5, 9, 7, 3), dtype=np.uint16)
    cache = RawCache.create(tmp_path, images.shape, np.uint16)
    for i, image in enumerate(images):
        cache.write_image(i, image)
    assert (tmp_path / "raw.bin").stat().st_size == images.nbytes
    assert np.array_equal(cache.read_band(2, 6), images[:, 2:6])
    assert np.array_equal(cache.read_band(7, 99), images[:, 7:])
    assert cache.read_band(4, 4).shape == (5, 0, 7, 3)
    assert np.array_equal(cache[:, 1:8:3, 2:5, 1:], images[:, 1:8:3, 2:5, 1:])
    assert np.array_equal(cache[1:3, 4], images[1:3, 4])


def test_raw_cache_refuses_a_disk_that_is_too_full(tmp_path, monkeypatch):
    import shutil

    monkeypatch.setattr(shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**6, 10**6 - 10, 10))
    with pytest.raises(PhotostereoError, match="image cache needs 6.4 GiB, only 10 B free.*--cache-dir"):
        RawCache.create(tmp_path, (96, 4000, 3000, 3), np.uint16)


def test_lazy_bands_equal_the_in_memory_stack_bit_for_bit(stacks):
    stack, lazy = stacks
    assert lazy.shape == stack.shape and lazy.num_lights == stack.num_lights and lazy.bit_depth == 16
    assert np.array_equal(lazy.mask, stack.mask) and np.array_equal(lazy.normals_gt, stack.normals_gt)
    band, ref = lazy.band(11, 23), stack_band(stack, 11, 23)
    for name in ("images", "saturated", "dark", "mask"):
        assert np.array_equal(getattr(band, name), getattr(ref, name)), name
    assert lazy.counts == {"saturated_observations": int(stack.saturated[:, stack.mask].sum()),
                           "dark_observations": int(stack.dark[:, stack.mask].sum())}
    assert lazy.counts["dark_observations"] > 0  # the cast shadows are counted


@pytest.mark.parametrize("model", MODELS)
def test_one_band_is_exactly_the_whole_image_estimate(stacks, model):
    stack, lazy = stacks
    whole = estimate_normals(stack, model)
    tiled = estimate_in_tiles(lazy, model, rows=stack.shape[0])
    for name in ("normals", "albedo", "valid", "residual"):
        assert np.array_equal(getattr(tiled, name), getattr(whole, name), equal_nan=True), name
    assert tiled.info["tiles"] == 1


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("rows", [1, 4, 13])
def test_bands_agree_with_the_whole_image(stacks, model, rows):
    stack, lazy = stacks
    whole = estimate_normals(stack, model)
    tiled = estimate_in_tiles(lazy, model, rows=rows)
    in_memory = estimate_in_tiles(stack, model, rows=rows)
    # Same bands, same bits, whether the images are in memory or on disk.
    assert np.array_equal(tiled.normals, in_memory.normals, equal_nan=True)
    assert np.array_equal(tiled.albedo, in_memory.albedo, equal_nan=True)
    # Other bands differ at most in the last bits (vectorised sums see other lengths).
    assert np.array_equal(tiled.valid, whole.valid)
    assert np.allclose(tiled.normals, whole.normals, atol=1e-6, equal_nan=True)
    assert np.allclose(tiled.albedo, whole.albedo, rtol=1e-5, equal_nan=True)
    assert tiled.info["tiles"] == -(-stack.shape[0] // rows)
    assert tiled.info["invalid_pixels"] == whole.info["invalid_pixels"]


def test_tile_blocks_pack_and_unpack(stacks):
    stack, _ = stacks
    band = stack_band(stack, 5, 17)
    block = solve_tile(band, "lambertian-robust")
    width = sum(n for _, n in tile_fields("lambertian-robust", 3))
    assert block.shape == (12, 38, width) and block.dtype == np.float32
    est = unpack_tiles(block, band.mask, "lambertian-robust", 3, stack.num_lights)
    ref = estimate_normals(band, "lambertian-robust")
    assert np.array_equal(est.normals, ref.normals, equal_nan=True)
    assert np.array_equal(est.valid, ref.valid)
    assert np.isnan(block[~band.mask, :3]).all() and (block[~band.mask, width - 1] == 0).all()


def test_bands_outside_the_mask_are_skipped(stacks):
    stack, _ = stacks
    mask = stack.mask.copy()
    mask[:9] = False
    cropped = type(stack)(**{**stack.__dict__, "mask": mask})
    block = solve_tile(stack_band(cropped, 0, 9), "lambertian")
    # normals, albedo (3), residual, state, then the baseline's count of observations clipped at 1
    assert block.shape == (9, 38, 9) and np.isnan(block[:, :, :7]).all() and (block[:, :, 7] == 0).all()
    assert np.isnan(block[:, :, 8]).all()
    est = estimate_in_tiles(cropped, "lambertian", rows=9)
    assert not est.valid[:9].any() and est.valid[9:].all()
    assert solve_tile(stack_band(stack, 0, 0), "lambertian").shape == (0, 38, 9)


def test_pixels_with_too_few_observations_have_a_reason(stacks):
    stack, _ = stacks
    dark = stack.dark.copy()
    dark[2:, 20:22, 10:14] = True  # only two usable lights left there
    spoiled = type(stack)(**{**stack.__dict__, "dark": dark})
    est = estimate_in_tiles(spoiled, "lambertian-robust", rows=7)
    assert not est.valid[20:22, 10:14].any()
    assert est.info["invalid_reasons"]["fewer_than_3_usable_observations"] == 8
    assert np.isnan(est.normals[20:22, 10:14]).all()


def test_memory_sizes_parse():
    assert parse_memory("8G") == 8 * 2**30
    assert parse_memory("512MiB") == 512 * 2**20
    assert parse_memory("1.5g") == int(1.5 * 2**30)
    assert parse_memory("4096") == 4096
    for bad in ("", "G", "8X", "-1G", "0", "nan"):
        with pytest.raises(PhotostereoError, match="--memory"):
            parse_memory(bad)


def test_the_plan_fits_the_budget_and_says_when_nothing_fits():
    shape, k, c = (4000, 3000), 96, 3
    budget = 8 * 2**30
    rows = plan_rows(shape, k, c, 2, "lambertian-robust", budget, with_truth=True)
    used = BASELINE_BYTES + shape[0] * shape[1] * bytes_per_image_pixel(c, "lambertian-robust", True) \
        + rows * shape[1] * bytes_per_band_pixel(k, c, 2, "lambertian-robust")
    assert 1 <= rows < shape[0] and used <= budget
    assert in_memory_bytes(k, shape, c, 2, shape[0] * shape[1], "lambertian-robust") > 4 * budget
    with pytest.raises(PhotostereoError, match="--memory: 512.0 MiB is too little for a 3000x4000 stack"):
        plan_rows(shape, k, c, 2, "lambertian-robust", 512 * 2**20)


FIXED_ALLOWANCE = 512 * 2**10


@pytest.mark.parametrize("model", MODELS)
def test_band_memory_stays_within_the_model(stacks, model):
    """tracemalloc sees NumPy's allocations: one band's peak is within what the plan assumes."""
    _, lazy = stacks
    h, w = lazy.shape
    peaks = {}
    for rows in (3, h):
        tracemalloc.start()
        estimate_in_tiles(lazy, model, rows=rows)
        peaks[rows] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        planned = h * w * bytes_per_image_pixel(3, model, False) + rows * w * bytes_per_band_pixel(
            lazy.num_lights, 3, 2, model)
        # Plus a fixed allowance, inside the plan's BASELINE_BYTES: each band's thread-pool
        # limit (threadpoolctl) inspects the loaded libraries, ~230 KB once trimesh is loaded.
        assert peaks[rows] <= planned + FIXED_ALLOWANCE, (rows, peaks[rows], planned)
    assert peaks[3] < peaks[h] / 4 + FIXED_ALLOWANCE / 2  # the fixed part is in both


def test_auto_decides_on_a_strided_subimage_then_fits_the_bands(stacks):
    stack, lazy = stacks
    est = estimate_in_tiles(lazy, "auto", rows=10)
    selection = est.info["selection"]
    assert selection["decision"]["model"] == "lambertian-robust"  # a Lambertian render needs no roughness
    assert est.info["model"] == "lambertian-robust" and selection["decision_stride"] == 1
    same = estimate_in_tiles(lazy, "lambertian-robust", rows=10)
    assert np.array_equal(est.normals, same.normals, equal_nan=True)



def test_auto_in_bands_says_that_it_did_not_test_for_non_diffuse_light(stacks):
    """In memory, auto without roughness asks whether trimming predicts held-out lights better (and then fits
    specular lobes); in bands it does not, and its summary line and report said nothing of it, as if the
    light had been found all diffuse. Now both say the test was not run, and why."""
    stack, lazy = stacks
    memory = estimate_normals(stack, "auto").info["selection"]
    assert memory["decision"]["model"] == "lambertian-robust" and memory["trimming"] is not None
    selection = estimate_in_tiles(lazy, "auto", rows=10).info["selection"]
    assert selection["trimming"] == {"tested": False, "why_not": "not in banded estimation"}
    assert selection["summary"].endswith("; not tested for light that is not all diffuse (trimming, specular "
                                         "lobes): not in banded estimation")

def test_strided_subimage_keeps_the_layout(stacks):
    stack, lazy = stacks
    sub = strided_substack(lazy, 3)
    assert np.array_equal(sub.images, stack.images[:, 1::3, 1::3])
    assert np.array_equal(sub.mask, stack.mask[1::3, 1::3]) and np.array_equal(sub.dark, stack.dark[:, 1::3, 1::3])


def test_models_the_bands_cannot_fit_are_refused_clearly():
    with pytest.raises(PhotostereoError, match="unknown model"):
        check_tiled_model("phong")



@pytest.mark.parametrize("model, options, name", [
    ("lambertian-robust", {"roughness_mode": "pixel"}, "roughness_mode"),
    ("auto", {"roughness_mode": "pixel"}, "roughness_mode"),
    ("lambertian", {"max_iter": 5}, "max_iter"),
    ("lambertian-robust", {"roughness_evidence": False}, "roughness_evidence"),
])
def test_options_the_model_would_ignore_are_refused_in_bands_too(stacks, model, options, name):
    """estimate_in_tiles(lazy, "lambertian-robust", roughness_mode="pixel") returned the plain
    banded estimate, as estimate_normals did before it refused such options (the CLI refuses them)."""
    from photostereo.tiles import estimate_in_tiles

    with pytest.raises(PhotostereoError, match=rf"^{name}: "):
        estimate_in_tiles(stacks[1], model, rows=16, **options)

def test_a_model_the_bands_cannot_fit_is_refused_before_the_images_are_decoded(scene_dir, tmp_path, capsys):
    """``--model lambertian+specular`` in bands was refused only after every image had been decoded into the
    image cache (on 96 lights of 4000x3000, the minute of bench_memory's load); now before any work."""
    out = tmp_path / "out"
    assert main(["reconstruct", str(scene_dir), "-o", str(out), "--model", "lambertian+specular",
                 "--tile-rows", "6"]) == 2
    err = capsys.readouterr().err
    assert "decoding" not in err and "images decoded" not in err, err
    line = err.splitlines()[-1]
    assert line.startswith("photostereo: error: --model lambertian+specular: ") and "--memory" in line, line
    assert list(tmp_path.iterdir()) == []

def test_cli_bands_match_the_in_memory_run(scene_dir, tmp_path, capsys):
    whole, banded = tmp_path / "whole", tmp_path / "banded"
    assert main(["reconstruct", str(scene_dir), "-o", str(whole), "--quiet"]) == 0
    assert main(["reconstruct", str(scene_dir), "-o", str(banded), "--tile-rows", "6"]) == 0
    err = capsys.readouterr().err
    assert "estimating in bands of 6 rows locally" in err and "bands 100%" in err and "images decoded 100%" in err
    a, b = np.load(whole / "normals.npy"), np.load(banded / "normals.npy")
    assert np.allclose(a, b, atol=1e-6, equal_nan=True)
    report = json.loads((banded / "report.json").read_text())
    assert report["parameters"]["tile_rows"] == 6 and report["estimation"]["tiles"] == 8
    assert report["stack"]["dark_observations"] == json.loads((whole / "report.json").read_text())["stack"][
        "dark_observations"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["banded", "whole"]  # no cache left
    assert not [p for p in banded.iterdir() if p.name.startswith(".")]



def test_cli_bands_take_shape_aware_off_as_memory_does(scene_dir, tmp_path):
    """``--shape-aware off`` did not reach the bands: their report.json recorded auto's decision, declined
    ("needs the whole stack in memory"), for a run that had asked for none; in memory it records none."""
    reports = {}
    for name, extra in (("memory", []), ("bands", ["--tile-rows", "6"])):
        out = tmp_path / name
        assert main(["reconstruct", str(scene_dir), "-o", str(out), "--model", "lambertian-robust", "--quiet",
                     "--shape-aware", "off", *extra]) == 0
        reports[name] = json.loads((out / "report.json").read_text())
    for report in reports.values():
        assert report["parameters"]["shape_aware"] == "off" and "shape_aware" not in report["estimation"]


def test_a_banded_report_names_no_file_that_the_run_removed(scene_dir, tmp_path):
    """report.json's ``stack`` named the image cache (``cache``: .../.OUTDIR.PID-XXXXXXXX.part/.photostereo-cache-
    .../raw.bin), a file in a folder that is gone once the run ends; every path it names now exists."""
    out = tmp_path / "out"
    assert main(["reconstruct", str(scene_dir), "-o", str(out), "--model", "lambertian-robust", "--quiet",
                 "--tile-rows", "6"]) == 0
    stack = json.loads((out / "report.json").read_text())["stack"]
    paths = [value for value in stack.values() if isinstance(value, str) and value.startswith("/")]
    assert paths and [path for path in paths if not Path(path).exists()] == []


def test_tile_rows_beyond_the_memory_given_are_warned_about(scene_dir, tmp_path, capsys):
    """``--memory`` with ``--tile-rows`` was ignored without a word: bands of 45 rows ran under a --memory
    that holds bands of 2. Now a warning says what the bands need and how many rows fit."""
    budget = "401M"
    fits = plan_rows((45, 38), 15, 3, 2, "lambertian-robust", parse_memory(budget), with_truth=True)
    assert 1 <= fits < 45
    out = tmp_path / "out"
    assert main(["reconstruct", str(scene_dir), "-o", str(out), "--model", "lambertian-robust", "--quiet",
                 "--memory", budget, "--tile-rows", "45"]) == 0
    err = capsys.readouterr().err
    assert (f"photostereo: warning: --tile-rows 45: bands of 45 rows need about " in err
            and f"more than the 401.0 MiB of --memory (--tile-rows {fits} fits)" in err), err
    assert main(["reconstruct", str(scene_dir), "-o", str(tmp_path / "fits"), "--model", "lambertian-robust",
                 "--quiet", "--memory", budget, "--tile-rows", str(fits)]) == 0
    assert "warning" not in capsys.readouterr().err

def test_rough_models_in_bands_share_one_roughness(tmp_path):
    from photostereo.evaluate import angular_error

    scene = sy.render(sy.sphere((48, 40)), sy.grid_lights(5, 4, max_polar_deg=60), model="oren-nayar",
                      roughness=0.4, albedo=0.6, channels=3)
    sy.write_scene(scene, tmp_path / "rough")
    files = find_stack_files(tmp_path / "rough")
    lazy = open_lazy_stack(files, tmp_path)
    est = estimate_in_tiles(lazy, "oren-nayar", rows=9)
    assert est.info["roughness"] == pytest.approx(0.4, abs=0.03)
    error = angular_error(est.normals, scene.normals, lazy.mask)[est.valid]
    assert np.mean(error) < 1.0
    whole = estimate_normals(load_files(files), "oren-nayar")
    assert np.nanmean(np.abs(est.normals - whole.normals)) < 1e-3


def test_bands_judge_the_scene_roughness_as_in_memory(tmp_path):
    """The rendered sigma 0.4 is evidence in bands too; UW gray's sigma (which only lowers the
    misfit) is declined in bands as in memory, so both fit it at 0."""
    from tests.conftest import data_root

    scene = sy.render(sy.sphere((48, 40)), sy.grid_lights(5, 4, max_polar_deg=60), model="oren-nayar",
                      roughness=0.4, albedo=0.6, channels=3, noise=0.005, seed=4)
    sy.write_scene(scene, tmp_path / "rough")
    banded = estimate_in_tiles(open_lazy_stack(find_stack_files(tmp_path / "rough"), tmp_path), "oren-nayar", rows=9)
    assert banded.info["roughness_evidence"]["admitted"] and banded.info["roughness"] > 0.35
    uw = data_root() / "UW_psmImages" / "psmImages"
    if not (uw / "gray.txt").exists():
        pytest.skip(f"UW psmImages not found under {uw}")
    files = find_stack_files(uw / "gray.txt")
    banded = estimate_in_tiles(open_lazy_stack(files, tmp_path), "oren-nayar", rows=64)
    whole = estimate_normals(load_files(files), "oren-nayar")
    for estimate in (banded, whole):
        assert not estimate.info["roughness_evidence"]["admitted"] and estimate.info["roughness"] == 0.0
    assert banded.info["roughness_evidence"]["fitted_roughness"] > 0.1
    kept = estimate_in_tiles(open_lazy_stack(files, tmp_path), "oren-nayar", rows=64, roughness_evidence=False)
    assert kept.info["roughness"] == pytest.approx(banded.info["roughness_evidence"]["fitted_roughness"])
    assert "roughness_evidence" not in kept.info


def test_cli_bands_take_the_roughness_evidence_option(tmp_path, capsys):
    """``--roughness-evidence`` reaches the bands, and its verdict the report, as in memory."""
    scene = sy.render(sy.sphere((40, 36)), sy.grid_lights(5, 4, max_polar_deg=60), model="oren-nayar",
                      roughness=0.4, noise=0.003, seed=5)
    folder = sy.write_scene(scene, tmp_path / "rough")
    reports = {}
    for name, extra in (("judged", []), ("ignored", ["--roughness-evidence", "ignored"])):
        out = tmp_path / name
        assert main(["reconstruct", str(folder), "-o", str(out), "--model", "oren-nayar", "--tile-rows", "7",
                     "--quiet", *extra]) == 0
        reports[name] = json.loads((out / "report.json").read_text())["estimation"]
    assert reports["judged"]["roughness_evidence"]["admitted"] and reports["judged"]["roughness_evidence"]["judged"]
    assert "roughness_evidence" not in reports["ignored"]
    assert reports["judged"]["roughness"] == pytest.approx(reports["ignored"]["roughness"])


def test_auto_in_bands_picks_a_rough_model_for_a_rough_scene(tmp_path):
    from photostereo.evaluate import angular_error

    scene = sy.render(sy.sphere((48, 40)), sy.grid_lights(5, 4, max_polar_deg=60), model="oren-nayar",
                      roughness=0.5, albedo=0.6, channels=3, noise=0.001)
    sy.write_scene(scene, tmp_path / "rough")
    lazy = open_lazy_stack(find_stack_files(tmp_path / "rough"), tmp_path)
    est = estimate_in_tiles(lazy, "auto", rows=9)
    assert est.info["selection"]["decision"]["model"] != "lambertian-robust"
    assert est.info["model"] == est.info["selection"]["decision"]["model"] and est.roughness is not None
    assert np.mean(angular_error(est.normals, scene.normals, lazy.mask)[est.valid]) < 1.5


def test_bands_flag_a_twelve_bit_sensors_clipped_light_as_memory_does(tmp_path):
    from tests.test_io import twelve_bit_folder

    folder, _ = twelve_bit_folder(tmp_path, 0)
    files = find_stack_files(folder)
    with pytest.warns(UserWarning, match="top out at 4095"):
        whole = load_files(files)
    with pytest.warns(UserWarning, match="top out at 4095"):
        lazy = open_lazy_stack(files, tmp_path)
    assert lazy.white == 4095 and lazy.source["white_level"] == whole.source["white_level"]
    assert lazy.counts["saturated_observations"] == int(whole.saturated[:, whole.mask].sum()) > 0
    band = lazy.band(0, lazy.shape[0])
    assert np.array_equal(band.saturated, whole.saturated)
    estimate = estimate_in_tiles(lazy, "lambertian-robust", rows=9)
    memory = estimate_normals(whole, "lambertian-robust")
    assert np.array_equal(estimate.valid, memory.valid)
    assert np.nanmax(np.abs(estimate.normals - memory.normals)) < 1e-5


def test_a_short_mask_gives_the_bands_the_in_memory_noise_model():
    """A mask of at most 64 rows is read whole for the bands' noise model and shared roughness: read a row at a
    time, its runs down the columns were lost (9,211 differences for 18,605), and the dark threshold moved
    (0.0107 for 0.0114), so that 132 of 1,020 pixels of --roughness-mode pixel came out otherwise than in memory."""
    scene = sy.render(sy.sphere((48, 40)), sy.grid_lights(4, 3, max_polar_deg=60), model="oren-nayar",
                      roughness=0.4, noise=0.003)
    stack = scene.to_stack()
    whole = estimate_normals(stack, "oren-nayar", roughness_mode="pixel")
    tiled = estimate_in_tiles(stack, "oren-nayar", rows=12, roughness_mode="pixel")
    assert tiled.info["noise"] == whole.info["noise"]
    assert tiled.info["roughness"] == whole.info["roughness"]
