"""Bad input and faults through the command line: one line, exit 2, nothing half-written.

Every case runs ``photostereo reconstruct`` through :func:`photostereo.cli.main.main`
with file-descriptor capture (the C decoders write to fd 2 directly), and checks the
exit status, that stderr is exactly one ``photostereo: error:`` line naming the file
or parameter, and that neither OUTDIR nor a temporary folder beside it is left.
"""

import importlib
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from photostereo import synthetic as sy
from photostereo.cli.main import main
from photostereo.io import write_image

SHAPE = (24, 20)
LIGHTS = 8


@pytest.fixture(scope="module")
def good_stack(tmp_path_factory):
    folder = tmp_path_factory.mktemp("good")
    scene = sy.render(sy.sphere(SHAPE), sy.ring_lights(LIGHTS, 35.0), albedo=0.6, channels=3,
                      intensities=np.linspace(0.6, 1.2, LIGHTS * 3).reshape(LIGHTS, 3))
    sy.write_scene(scene, folder)
    return folder


@pytest.fixture
def stack(good_stack, tmp_path):
    """A fresh copy of the good stack to spoil."""
    return shutil.copytree(good_stack, tmp_path / "stack")


def reconstruct(capfd, stack, out, *extra):
    code = main(["reconstruct", str(stack), "-o", str(out), "--quiet", *map(str, extra)])
    captured = capfd.readouterr()
    return code, captured.err


def leftovers(out):
    return sorted(p.name for p in out.parent.glob(f".{out.name}.*"))


def assert_rejected(code, err, out, *words):
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("photostereo: error: ") and "Traceback" not in err
    for word in words:
        assert word in lines[0], lines[0]
    assert not out.exists()
    assert leftovers(out) == []


def write_lights(stack, rows):
    np.savetxt(stack / "light_directions.txt", np.asarray(rows, dtype=float), fmt="%.8f")


def lights_of(stack):
    return np.loadtxt(stack / "light_directions.txt")


def raw_of(stack, name="003.png"):
    return cv2.imread(str(stack / name), cv2.IMREAD_UNCHANGED)


# ---------------------------------------------------------------------- images


def test_missing_image(stack, tmp_path, capfd):
    (stack / "003.png").unlink()
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "003.png", "not found")


def test_unreadable_image_a_folder_in_its_place(stack, tmp_path, capfd):
    (stack / "003.png").unlink()
    (stack / "003.png").mkdir()
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "003.png", "not a regular file")


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their permissions")
def test_unreadable_image_without_permission(stack, tmp_path, capfd):
    (stack / "003.png").chmod(0)
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "003.png", "cannot read")


@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_truncated_png(stack, tmp_path, capfd, keep):
    data = (stack / "003.png").read_bytes()
    (stack / "003.png").write_bytes(data[: int(len(data) * keep)])
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "003.png", "cannot decode")


def test_corrupt_png_bad_checksum(stack, tmp_path, capfd):
    data = bytearray((stack / "003.png").read_bytes())
    middle = len(data) // 2
    data[middle : middle + 16] = bytes(16)
    (stack / "003.png").write_bytes(bytes(data))
    out = tmp_path / "out"
    code, err = reconstruct(capfd, stack, out)
    assert_rejected(code, err, out, "003.png", "cannot decode")
    assert "libpng" in err  # the decoder's own words, inside our one line


def test_truncated_tiff_in_a_generic_folder(good_stack, tmp_path, capfd):
    folder = tmp_path / "tiffs"
    folder.mkdir()
    for i in range(LIGHTS):
        cv2.imwrite(str(folder / f"img{i:02d}.tif"), raw_of(good_stack, f"{i + 1:03d}.png"))
    shutil.copy(good_stack / "light_directions.txt", folder / "lights.txt")
    data = (folder / "img04.tif").read_bytes()
    (folder / "img04.tif").write_bytes(data[: len(data) // 3])
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, folder, out), out, "img04.tif", "cannot decode")


def test_image_of_another_size(stack, tmp_path, capfd):
    cv2.imwrite(str(stack / "003.png"), raw_of(stack)[:-2])
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "003.png", "size 20x22", "001.png")


def test_image_with_other_channel_count(stack, tmp_path, capfd):
    cv2.imwrite(str(stack / "003.png"), raw_of(stack)[:, :, 0])
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "003.png", "channel")


def test_image_of_other_bit_depth(stack, tmp_path, capfd):
    cv2.imwrite(str(stack / "003.png"), (raw_of(stack) // 257).astype(np.uint8))
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "003.png", "8-bit", "16-bit")


# ---------------------------------------------------------------------- lights


@pytest.mark.parametrize("change", ["fewer", "more"])
def test_light_count_differs_from_image_count(stack, tmp_path, capfd, change):
    rows = lights_of(stack)
    write_lights(stack, rows[:-1] if change == "fewer" else np.vstack([rows, rows[:1]]))
    out = tmp_path / "out"
    expected = f"{LIGHTS - 1 if change == 'fewer' else LIGHTS + 1} lights for {LIGHTS} images"
    assert_rejected(*reconstruct(capfd, stack, out), out, "light_directions.txt", expected)


def test_non_finite_light(stack, tmp_path, capfd):
    text = (stack / "light_directions.txt").read_text().splitlines()
    text[2] = "nan 0.1 0.9"
    (stack / "light_directions.txt").write_text("\n".join(text) + "\n")
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "light_directions.txt", "NaN or infinite")


def test_zero_length_light(stack, tmp_path, capfd):
    rows = lights_of(stack)
    rows[4] = 0.0
    write_lights(stack, rows)
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "light_directions.txt", "light 5 has zero length")


def test_light_below_the_horizon(stack, tmp_path, capfd):
    rows = lights_of(stack)
    rows[1, 2] = -0.2
    write_lights(stack, rows)
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "light_directions.txt", "light 2", "below the horizon")


def test_non_unit_lights_are_normalised_with_a_warning(good_stack, stack, tmp_path, capfd):
    write_lights(stack, lights_of(stack) * np.linspace(0.5, 2.0, LIGHTS)[:, None])
    out, ref = tmp_path / "out", tmp_path / "ref"
    code, err = reconstruct(capfd, stack, out)
    assert code == 0
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("photostereo: warning: ")
    assert "light_directions.txt" in lines[0] and "normalised" in lines[0]
    assert reconstruct(capfd, good_stack, ref) == (0, "")
    assert np.allclose(np.load(out / "normals.npy"), np.load(ref / "normals.npy"), atol=1e-6, equal_nan=True)


def test_coplanar_lights_report_the_condition_number(stack, tmp_path, capfd):
    angles = np.linspace(0, np.pi, LIGHTS + 2)[1:-1]
    write_lights(stack, np.stack([np.cos(angles), np.zeros(LIGHTS), np.sin(angles)], axis=1))
    out = tmp_path / "out"
    code, err = reconstruct(capfd, stack, out)
    assert_rejected(code, err, out, "light_directions.txt", "rank-deficient or nearly coplanar",
                    "condition number")


def test_nearly_coplanar_lights_report_the_condition_number(stack, tmp_path, capfd):
    write_lights(stack, sy.ring_lights(LIGHTS, 0.5))  # all within half a degree of the view axis
    out = tmp_path / "out"
    code, err = reconstruct(capfd, stack, out)
    assert_rejected(code, err, out, "light_directions.txt", "condition number 162,")


def test_intensities_of_another_count(stack, tmp_path, capfd):
    np.savetxt(stack / "light_intensities.txt", np.ones((LIGHTS - 2, 3)))
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "light_intensities.txt", f"for {LIGHTS} lights")


# ---------------------------------------------------------------- masks, data


def test_empty_mask(stack, tmp_path, capfd):
    write_image(stack / "mask.png", np.zeros(SHAPE, np.uint8))
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "mask.png", "mask is empty")


def test_mask_of_another_size(stack, tmp_path, capfd):
    write_image(stack / "mask.png", np.full((SHAPE[0] + 3, SHAPE[1]), 255, np.uint8))
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "mask.png", "mask is 20x27, images are 20x24")


@pytest.mark.parametrize("value, words", [(0, "dark"), (65535, "saturated")])
def test_all_dark_or_all_saturated_stack(stack, tmp_path, capfd, value, words):
    for i in range(LIGHTS):
        cv2.imwrite(str(stack / f"{i + 1:03d}.png"), np.full(SHAPE + (3,), value, np.uint16))
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, str(stack), f"every observation inside the mask is {words}")


def test_wrong_key_in_the_mat_file(stack, tmp_path, capfd):
    scipy.io.savemat(stack / "Normal_gt.mat", {"normals": np.zeros(SHAPE + (3,))})
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, stack, out), out, "Normal_gt.mat", "no key 'Normal_gt'", "keys: normals")


# ------------------------------------------------------------------ output


def test_output_below_a_file_cannot_be_written(good_stack, tmp_path, capfd):
    (tmp_path / "afile").write_text("x")
    out = tmp_path / "afile" / "out"
    code, err = reconstruct(capfd, good_stack, out)
    assert code == 2 and err.count("\n") == 1
    assert f"{out}: cannot write output folder" in err and "afile is not a folder" in err
    assert (tmp_path / "afile").read_text() == "x"


def test_output_in_a_folder_that_refuses_writes(good_stack, capfd):
    out = "/proc/photostereo-out"  # the kernel refuses new entries there, root or not
    code, err = reconstruct(capfd, good_stack, out)
    assert code == 2 and err.count("\n") == 1 and f"{out}: cannot write output folder" in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_output_in_a_read_only_folder(good_stack, tmp_path, capfd):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    out = parent / "out"
    assert_rejected(*reconstruct(capfd, good_stack, out), out, "cannot write output folder")


@pytest.mark.parametrize("option, value, words", [
    ("--memory", "lots", "--memory: cannot read 'lots'"),
    ("--memory", "-3G", "--memory: cannot read '-3G'"),
    ("--memory", "1M", "--memory: 1.0 MiB is too little"),
    ("--tile-rows", "0", "--tile-rows: must be at least 1"),
    ("--max-iter", "0", "--max-iter: must be at least 1"),
])
def test_bad_options(good_stack, tmp_path, capfd, option, value, words):
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, good_stack, out, f"{option}={value}"), out, words)


@pytest.mark.parametrize("options, words", [
    (["--roughness-mode", "pixel"], "--roughness-mode: sets the roughness of the rough models"),  # auto's own
    (["--model", "lambertian-robust", "--roughness-mode", "scene"], "--model lambertian-robust fits none"),
    # it fits one roughness for the scene (the message said it fitted none)
    (["--model", "fujii+specular", "--roughness-mode", "pixel"],
     "--model fujii+specular always fits one for the scene"),
    (["--model", "lambertian", "--max-iter", "5"], "--max-iter: --model lambertian takes no iteration limit"),
    (["--model", "lambertian+specular", "--max-iter", "5"], "--model lambertian+specular takes no iteration"),
    (["--mean-depth", "5"], "--mean-depth: sets the depth of a perspective camera; give --K too"),
    (["--roughness-evidence", "ignored"], "--roughness-evidence: judges the one roughness for the scene"),
    (["--model", "lambertian-robust", "--roughness-evidence", "required"], "--model lambertian-robust fits none"),
    (["--model", "fujii", "--roughness-mode", "pixel", "--roughness-evidence", "ignored"],
     "--roughness-mode pixel fits one per pixel"),
    (["--model", "lambertian+specular", "--roughness-evidence", "ignored"],
     "--model lambertian+specular fits none"),
])
def test_options_the_model_would_ignore_are_refused(good_stack, tmp_path, capfd, options, words):
    """An option that would change nothing is an error, not silently dropped."""
    out = tmp_path / "out"
    assert_rejected(*reconstruct(capfd, good_stack, out, *options), out, words)


def test_options_the_model_uses_are_taken(tmp_path, capfd):
    """The same options where they apply: the iteration limit reaches the robust loss's report."""
    folder = Path(__file__).resolve().parents[1] / "examples" / "rough_bumpy_sphere"  # rough: the loss reweights
    most = {}
    for limit in ([], ["--max-iter", "1"]):
        out = tmp_path / f"out{len(limit)}"
        code, err = reconstruct(capfd, folder, out, "--model", "lambertian-robust", "--loss", "cauchy", *limit)
        assert code == 0, err
        most[len(limit)] = json.loads((out / "report.json").read_text())["estimation"]["iterations_max"]
    assert most[0] > 1 and most[2] == 1, most


# -------------------------------------------------------------- interruption


@pytest.mark.parametrize("banded", [False, True])
def test_ctrl_c_leaves_nothing_partial(good_stack, tmp_path, capfd, monkeypatch, banded):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module("photostereo.integrate"), "integrate", interrupted)
    out = tmp_path / "out"
    extra = ["--tile-rows", "5"] if banded else []
    code, err = reconstruct(capfd, good_stack, out, *extra)
    assert code == 130 and err.splitlines() == ["photostereo: interrupted; no partial output was left"]
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_ctrl_c_with_force_keeps_the_old_outdir(good_stack, tmp_path, capfd, monkeypatch):
    out = tmp_path / "out"
    assert reconstruct(capfd, good_stack, out)[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module("photostereo.integrate"), "integrate", interrupted)
    assert reconstruct(capfd, good_stack, out, "--force")[0] == 130
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert leftovers(out) == []


# ------------------------------------------------ validity and reproducibility


def test_pixels_without_enough_observations_are_flagged_not_nan_in_silence(stack, tmp_path, capfd):
    # A 4x4 patch left with 2 lit images: no normal can be fitted there.
    patch = (slice(10, 14), slice(8, 12))
    for i in range(2, LIGHTS):
        raw = raw_of(stack, f"{i + 1:03d}.png")
        raw[patch] = 0
        cv2.imwrite(str(stack / f"{i + 1:03d}.png"), raw)
    out = tmp_path / "out"
    code, err = reconstruct(capfd, stack, out)
    assert code == 0, err
    valid = np.load(out / "valid.npy")
    normals = np.load(out / "normals.npy")
    assert not valid[patch].any() and valid.sum() > 200
    assert np.isnan(normals[~valid]).all() and np.isfinite(normals[valid]).all()
    report = json.loads((out / "report.json").read_text())
    assert report["pixels"]["invalid"] == 16
    assert report["pixels"]["invalid_reasons"]["fewer_than_3_usable_observations"] == 16
    assert report["pixels"]["valid"] == int(valid.sum())


@pytest.fixture(scope="module")
def larger_stack(tmp_path_factory):
    """Big enough (1600 mask pixels) for the integrator's multigrid hierarchy to have levels."""
    folder = tmp_path_factory.mktemp("larger")
    sy.write_scene(sy.render(sy.sphere((50, 44)), sy.grid_lights(4, 3), albedo=0.5, channels=3, noise=0.002), folder)
    return folder


@pytest.mark.parametrize("extra", [[], ["--tile-rows", "9"]])
def test_same_input_same_output_bit_for_bit(larger_stack, tmp_path, capfd, extra):
    first, second = tmp_path / "a", tmp_path / "b"
    np.random.seed(1)  # as if in two processes: the global random state differs
    assert reconstruct(capfd, larger_stack, first, *extra)[0] == 0
    np.random.seed(2)
    assert reconstruct(capfd, larger_stack, second, *extra)[0] == 0
    for name in ("normals.npy", "albedo.npy", "height.npy", "valid.npy", "normals.png", "mesh.ply"):
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


def test_an_integrator_too_heavy_for_the_budget_is_announced_before_the_work(good_stack, tmp_path, capfd,
                                                                            monkeypatch):
    import photostereo.cli.reconstruct as cli

    monkeypatch.setitem(cli.INTEGRATION_BYTES_PER_PIXEL, "lsq", 10**7)  # as if the stack had 10^4 times more pixels
    out = tmp_path / "out"
    code, err = reconstruct(capfd, good_stack, out, "--memory", "2G")
    lines = err.splitlines()
    assert code == 0 and len(lines) == 1
    assert lines[0].startswith("photostereo: warning: --integrator lsq:") and "--integrator dct needs about" in lines[0]
