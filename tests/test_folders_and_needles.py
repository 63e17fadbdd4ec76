"""Generic folders pair the right images with the right lights; heights have no needles.

Issue 18 items 1 and 2, and issue 17's flipped-normals integration.
"""

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from photostereo import synthetic as sy
from photostereo.cli.main import main
from photostereo.conventions import gradients_to_normals
from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.estimate import estimate_normals
from photostereo.integrate import integrate, integrate_lsq, integrate_perspective
from photostereo.io import build_stack, find_folder_mask, list_folder_images, load_stack, write_image
from photostereo.pairing import check_pairing
from photostereo.pipeline import integration_weights, reconstruct

DATA = os.environ.get("PHOTOSTEREO_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data"))


def _angles_deg(a, b):
    """Angles between unit vectors, accurate near 0 (acos of a float32 dot product is off by 0.03 deg)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(2.0 * np.arcsin(np.clip(np.linalg.norm(a - b, axis=-1) / 2.0, 0.0, 1.0)))


# ------------------------------------------------------------ folder listing


def test_natural_order_mask_names_and_folders_named_like_images(tmp_path):
    tiny = np.full((4, 5), 128, dtype=np.uint8)
    for i in range(12):
        write_image(tmp_path / f"rock.{i}.png", tiny)
    write_image(tmp_path / "rock.mask.png", tiny)
    (tmp_path / "x.png").mkdir()  # a folder named like an image
    mask = find_folder_mask(tmp_path)
    assert mask.name == "rock.mask.png"
    names = [p.name for p in list_folder_images(tmp_path, mask)]
    assert names == [f"rock.{i}.png" for i in range(12)]
    # Without the mask named, its stem still keeps it out of the images; so do *_mask and MASK.
    write_image(tmp_path / "Object_MASK.png", tiny)
    assert [p.name for p in list_folder_images(tmp_path)] == names
    write_image(tmp_path / "mask.png", tiny)
    assert find_folder_mask(tmp_path).name == "mask.png"  # mask.png first


def test_names_that_sort_as_one_are_refused_naming_both(tmp_path, monkeypatch):
    # img1 and img01 have one natural key: sorted() kept them in the directory listing's order, so which
    # of the two went with light 1 and which with light 2 was the file system's choice, without a word.
    import photostereo.io as ps_io

    tiny = np.full((4, 5), 128, dtype=np.uint8)
    for name in ("img01.png", "img1.png", "img2.png", "img3.png"):
        write_image(tmp_path / name, tiny)
    listed = ps_io._image_files
    for order in (sorted, lambda paths: sorted(paths, reverse=True)):  # two listings of the same folder
        monkeypatch.setattr(ps_io, "_image_files", lambda folder, order=order: order(listed(folder)))
        with pytest.raises(PhotostereoError, match=r"^[^\n]*: img01\.png and img1\.png sort as one name "
                                                   r"\(digit runs by value, case aside\)[^\n]*filenames\.txt[^\n]*$"):
            list_folder_images(tmp_path)
    monkeypatch.setattr(ps_io, "_image_files", listed)
    (tmp_path / "img01.png").rename(tmp_path / "IMG2.png")  # another case of img2.png
    with pytest.raises(PhotostereoError, match=r": IMG2\.png and img2\.png sort as one name"):
        list_folder_images(tmp_path)
    # Listed in filenames.txt, the order is the user's: nothing to refuse.
    (tmp_path / "filenames.txt").write_text("img1.png\nIMG2.png\nimg2.png\nimg3.png\n")
    assert [p.name for p in list_folder_images(tmp_path)] == ["img1.png", "IMG2.png", "img2.png", "img3.png"]


def _diligent_folder(tmp_path):
    """A DiLiGenT-layout folder: the real ball crop copied when the data is here, else a synthetic one."""
    source = os.path.join(DATA, "DiLiGenT", "pmsData_crop", "ballPNG")
    folder = tmp_path / "diligent"
    if os.path.isdir(source):
        shutil.copytree(source, folder)
    else:  # 16 lights: the order matters as much as with 96
        scene = sy.render(sy.bumps((48, 48)), sy.grid_lights(4, 4), albedo=0.6, channels=3, bit_depth=8)
        sy.write_scene(scene, folder)
    return folder


def _generic_copy(diligent, folder, order=None):
    """The same images as ``img_1.png ... img_K.png`` with ``lights.txt`` and ``object.mask.png``.

    ``order``: the rows of the light files, default the images' order.
    """
    folder.mkdir()
    names = (diligent / "filenames.txt").read_text().split()
    for i, name in enumerate(names, start=1):
        shutil.copy(diligent / name, folder / f"img_{i}.png")
    shutil.copy(diligent / "mask.png", folder / "object.mask.png")
    rows = slice(None) if order is None else order
    np.savetxt(folder / "lights.txt", np.loadtxt(diligent / "light_directions.txt")[rows])
    if (diligent / "light_intensities.txt").exists():
        np.savetxt(folder / "light_intensities.txt", np.loadtxt(diligent / "light_intensities.txt")[rows])
    return names


def test_an_image_listed_for_two_different_lights_is_refused(tmp_path):
    # A copy-paste slip in filenames.txt (002.png listed as 001.png) paired one image with two lights.
    scene = sy.render(sy.sphere((24, 24)), sy.ring_lights(6, 35.0), albedo=0.6, bit_depth=16)
    folder = sy.write_scene(scene, tmp_path / "sphere")
    names = (folder / "filenames.txt").read_text().split()
    (folder / "filenames.txt").write_text("\n".join([names[0], names[0], *names[2:]]) + "\n")
    with pytest.raises(PhotostereoError, match=r"filenames\.txt: 001\.png is listed for lights 1 and 2"):
        load_stack(folder)
    # Listed twice with the same light twice: odd, not wrong; said with the count.
    lights = np.loadtxt(folder / "light_directions.txt")
    lights[1] = lights[0]
    np.savetxt(folder / "light_directions.txt", lights)
    with pytest.warns(PhotostereoWarning, match=r"1 image\(s\) listed more than once"):
        assert load_stack(folder).num_lights == 6


def test_a_mask_named_by_another_spelling_of_its_path_is_not_an_image(tmp_path, monkeypatch):
    # --mask /abs/stack/outline.png for the stack "stack": the mask was listed among the images too.
    scene = sy.render(sy.sphere((24, 24)), sy.ring_lights(6, 35.0), albedo=0.6, bit_depth=8)
    diligent = sy.write_scene(scene, tmp_path / "sphere")
    folder = tmp_path / "stack"
    _generic_copy(diligent, folder)
    (folder / "object.mask.png").rename(folder / "outline.png")
    monkeypatch.chdir(tmp_path)
    for mask in (str(folder / "outline.png"), "./stack/../stack/outline.png"):
        stack = load_stack("stack", mask=mask)
        assert stack.num_lights == 6 and np.array_equal(stack.mask, scene.mask)


def test_a_mask_that_is_one_of_the_listed_images_is_refused(tmp_path, monkeypatch):
    # --mask 001.png in a DiLiGenT-layout folder: the photograph, thresholded, became the mask and
    # stayed an image as well; a UW listing's images likewise.
    scene = sy.render(sy.sphere((24, 24)), sy.ring_lights(6, 35.0), albedo=0.6, bit_depth=8)
    folder = sy.write_scene(scene, tmp_path / "sphere")
    monkeypatch.chdir(tmp_path)
    for mask in (folder / "002.png", "./sphere/../sphere/002.png"):
        with pytest.raises(PhotostereoError, match=r"002\.png: the mask is image 2 of .*filenames\.txt"):
            load_stack(folder, mask=mask)
    assert np.array_equal(load_stack(folder, mask=folder / "mask.png").mask, scene.mask)
    names = (folder / "filenames.txt").read_text().split()
    lights = np.loadtxt(folder / "light_directions.txt")
    listing = tmp_path / "sphere.txt"
    # UW's paths are relative to the folder above the listing's
    listing.write_text("\n".join([str(len(names))] + [f"{tmp_path.name}/sphere/{n}" for n in names]
                                   + [f"{tmp_path.name}/sphere/mask.png"]) + "\n")
    (tmp_path / "lights.txt").write_text(f"{len(lights)}\n" + "\n".join(" ".join(f"{v:.9f}" for v in row)
                                                                          for row in lights) + "\n")
    assert load_stack(listing).num_lights == len(names)
    with pytest.raises(PhotostereoError, match=r"001\.png: the mask is image 1 of .*sphere\.txt"):
        load_stack(listing, mask=folder / "001.png")


def test_a_diligent_folder_finds_its_mask_as_a_generic_folder_does(tmp_path):
    # A DiLiGenT-layout folder whose mask is object_mask.png (or mask.tif) was read without one, every pixel in.
    scene = sy.render(sy.sphere((24, 24)), sy.ring_lights(6, 35.0), albedo=0.6, bit_depth=8)
    folder = sy.write_scene(scene, tmp_path / "sphere")
    (folder / "mask.png").rename(folder / "object_mask.png")
    stack = load_stack(folder)
    assert stack.source["layout"] == "diligent" and stack.source["mask"].endswith("object_mask.png")
    assert np.array_equal(stack.mask, scene.mask) and stack.mask.sum() < stack.mask.size
    # Two mask names and none is mask.*: --mask says which, as in a generic folder.
    write_image(folder / "old_mask.png", np.zeros(scene.mask.shape, np.uint8))
    with pytest.raises(PhotostereoError, match="several masks"):
        load_stack(folder)
    assert np.array_equal(load_stack(folder, mask=folder / "object_mask.png").mask, scene.mask)


def test_generic_folder_gives_the_diligent_layouts_normals_and_reports_the_pairing(tmp_path, capsys):
    diligent = _diligent_folder(tmp_path)
    generic = tmp_path / "generic"
    names = _generic_copy(diligent, generic)
    out = tmp_path / "out"
    assert main(["reconstruct", str(generic), "-o", str(out), "--model", "lambertian-robust"]) == 0
    err = capsys.readouterr().err
    k = len(names)
    assert "img_1.png <- light" in err and f"img_{k}.png <- light" in err and "warning" not in err
    reference = estimate_normals(load_stack(diligent), "lambertian-robust").normals
    normals = np.load(out / "normals.npy")
    assert np.array_equal(np.isfinite(normals), np.isfinite(reference))
    inside = np.isfinite(reference[..., 0])
    assert _angles_deg(normals[inside], reference[inside]).max() <= 0.01
    report = json.loads((out / "report.json").read_text())
    pairing = report["stack"]["pairing"]
    lights = np.loadtxt(diligent / "light_directions.txt")
    assert pairing["count"] == k and pairing["first"][0][0] == "img_1.png" and pairing["last"][-1][0] == f"img_{k}.png"
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    assert np.allclose(pairing["last"][-1][1], lights[-1], atol=1e-4)
    assert report["stack"]["mask"].endswith("object.mask.png")
    # The height's percentile range, as height.npy has it.
    height = np.load(out / "height.npy")
    values = height[np.isfinite(height)]
    span = report["integration"]["height_range"]
    assert span["p50"] == pytest.approx(np.percentile(values, 50), abs=1e-4)
    assert span["min"] == pytest.approx(values.min()) and span["max"] == pytest.approx(values.max())
    assert span["min"] <= span["p1"] < span["p99"] <= span["max"]


def test_lights_in_plain_text_order_are_warned_about_with_the_figures(tmp_path):
    diligent = _diligent_folder(tmp_path)
    k = len((diligent / "filenames.txt").read_text().split())
    plain = sorted(range(k), key=lambda i: f"img_{i + 1}.png")
    _generic_copy(diligent, tmp_path / "plain", order=plain)
    with pytest.warns(PhotostereoWarning, match=r"plain-text order .*median residual") as caught:
        check = check_pairing(load_stack(tmp_path / "plain"))
    assert check["plain_text_order_fits_better"]
    assert check["plain_text_order_residual"] < 0.5 * check["given_order_residual"]
    assert f"{check['plain_text_order_residual']:.4f}" in str(caught[0].message)
    _generic_copy(diligent, tmp_path / "right")
    with warnings.catch_warnings():
        warnings.simplefilter("error", PhotostereoWarning)
        check = check_pairing(load_stack(tmp_path / "right"))
    assert check["given_order_residual"] < 0.5 * check["plain_text_order_residual"]


# ------------------------------------------------------------ untrustworthy normals


def test_facing_away_and_unlit_pixels_are_invalid_with_their_reasons():
    lights = sy.grid_lights(6, 4)
    h, w = 6, 8
    normals = np.zeros((h, w, 3))
    normals[..., 2] = 1.0
    away = np.array([0.95, 0.0, -0.3]) / np.linalg.norm([0.95, 0.0, -0.3])
    normals[1, 1] = away  # lit by the lights on its side only: a fit finds it exactly
    albedo = np.full((h, w), 0.1)
    # below the dark level even under the brightest light along its normal: raw at most 0.8/255 of full
    # scale (0.3/255, read 2.4/255, was called unlit for the albedo alone, the intensities' units)
    albedo[3, 4] = 0.1 / 255
    intensities = np.full((len(lights), 1), 8.0)
    shading = np.maximum(np.einsum("hwc,kc->khw", normals, lights), 0.0)
    raw = np.round(np.clip(shading * albedo * 8.0, 0, 1) * 65535).astype(np.uint16)[..., None]
    stack = build_stack(list(raw), lights, intensities)
    est = estimate_normals(stack, "lambertian-robust")
    assert not est.valid[1, 1] and not est.valid[3, 4]
    assert est.valid.sum() == h * w - 2 and np.isnan(est.normals[1, 1]).all() and np.isnan(est.albedo[3, 4]).all()
    reasons = est.info["invalid_reasons"]
    assert reasons["facing_away_nz_at_most_0"] == 1 and reasons["albedo_below_1/255"] == 1
    # The official baseline stays as DiLiGenT defines it.
    assert estimate_normals(stack, "lambertian").valid[1, 1]


@pytest.mark.parametrize("model", ["lambertian-robust", "auto", "oren-nayar"])
def test_the_unlit_rule_does_not_depend_on_the_intensities_units(model):
    """The same raw images with every light intensity at 1 and at 10 (another unit): the albedo is
    a tenth, the normals and the valid pixels the same. The rule measured the divided albedo against
    1/255 alone, so at 10 every pixel under albedo 0.04 was invalid (a patch of 0.02, read at up to
    5/255 of full scale in 16 bits, was lost)."""
    surface = sy.sphere((32, 32))
    albedo = np.full(surface.mask.shape, 0.6)
    albedo[8:24, 8:24] = 0.02
    scene = sy.render(surface, sy.grid_lights(4, 3), albedo=albedo, noise=0.0005, seed=2)
    estimates = [estimate_normals(build_stack(list(scene.raw_images), scene.light_directions,
                                              np.full((12, 1), unit), scene.mask), model) for unit in (1.0, 10.0)]
    assert np.array_equal(estimates[0].valid, estimates[1].valid)
    assert estimates[0].valid[12:20, 12:20].all()  # the dim patch's middle, lit by most lights
    assert np.allclose(estimates[0].normals, estimates[1].normals, atol=1e-4, equal_nan=True)
    assert np.allclose(estimates[1].albedo * 10.0, estimates[0].albedo, rtol=1e-3, equal_nan=True)
    assert estimates[1].info["invalid_reasons"]["albedo_below_1/255"] == 0
    if model == "lambertian-robust":  # bands take the rule with their stack's intensities
        from photostereo.tiles import estimate_in_tiles

        banded = estimate_in_tiles(build_stack(list(scene.raw_images), scene.light_directions,
                                               np.full((12, 1), 10.0), scene.mask), model, rows=8)
        assert np.array_equal(banded.valid, estimates[1].valid)


def _flipped_patch_surface():
    rows, cols = np.mgrid[0:48, 0:64]
    z = 9.0 * np.sin(cols / 8.0) * np.cos(rows / 10.0) + 0.004 * (cols - 30.0) ** 2
    p, q = np.gradient(z, axis=1), -np.gradient(z, axis=0)
    normals = gradients_to_normals(p, q)
    flipped = normals.copy()
    flipped[18:28, 24:36] *= -1.0  # n_z < 0 on a 10 x 12 patch
    return z, flipped


@pytest.mark.parametrize("method", ["lsq", "dct", "fc", "bilateral"])
def test_integrators_leave_out_normals_that_face_away(method):
    z, flipped = _flipped_patch_surface()
    mask = np.ones(z.shape, dtype=bool)
    height, result = integrate(flipped, mask, method=method)
    assert result.facing_away == 120 and np.isnan(height[18:28, 24:36]).all()
    assert np.nanmax(height) - np.nanmin(height) <= 1.5 * np.ptp(z)
    assert result.height_range["max"] == pytest.approx(float(np.nanmax(height)))


def test_perspective_leaves_out_normals_that_face_away_from_their_ray():
    z, flipped = _flipped_patch_surface()
    K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    depth, result = integrate_perspective(flipped, np.ones(z.shape, bool), K)
    assert result.facing_away == 120 and np.isnan(depth[18:28, 24:36]).all() and np.isfinite(depth).sum() == 48 * 64 - 120


def test_integrate_command_leaves_out_a_flipped_patch(tmp_path, capsys):
    z, flipped = _flipped_patch_surface()
    np.save(tmp_path / "n.npy", flipped)
    out = tmp_path / "out"
    assert main(["integrate", str(tmp_path / "n.npy"), "-o", str(out), "--quiet"]) == 0
    assert "120 of 3072 pixels left out" in capsys.readouterr().err
    height = np.load(out / "height.npy")
    assert np.nanmax(height) - np.nanmin(height) <= 1.5 * np.ptp(z)
    report = json.loads((out / "report.json").read_text())
    assert report["facing_away"] == 120 and report["height_range"]["p99"] < report["height_range"]["max"]


def test_weighted_lsq_keeps_a_bad_normal_from_bending_its_neighbours():
    rows, cols = np.mgrid[0:32, 0:32]
    z = 0.2 * cols + 0.1 * rows
    normals = gradients_to_normals(np.gradient(z, axis=1), -np.gradient(z, axis=0))
    normals[16, 16] = np.array([0.7, 0.0, 0.3]) / np.linalg.norm([0.7, 0.0, 0.3])  # slope 2.3 instead of 0.2
    mask = np.ones(z.shape, dtype=bool)
    plain, _ = integrate_lsq(normals, mask)
    weights = np.ones(z.shape)
    weights[16, 16] = 1e-3
    weighted, _ = integrate_lsq(normals, mask, weights=weights)
    truth = z - z.mean()

    def neighbour_error(height):
        return np.abs((height - np.nanmean(height)) - truth)[15:18, 14:19].max()

    assert neighbour_error(weighted) < 0.1 * neighbour_error(plain)
    # Equal weights are plain least squares.
    same, _ = integrate_lsq(normals, mask, weights=np.full(z.shape, 3.0))
    assert np.allclose(same, plain, atol=1e-4)


def test_reconstruct_weights_the_integration_by_confidence(monkeypatch):
    import importlib

    integrate_module = importlib.import_module("photostereo.integrate")  # the attribute is the function

    scene = sy.render(sy.sphere((40, 40)), sy.grid_lights(6, 4), albedo=0.6)
    stack = build_stack(list(scene.raw_images), scene.light_directions, scene.light_intensities, scene.mask)
    seen = {}
    original = integrate_module.integrate

    def spy(normals, mask, method="lsq", **options):
        seen.update(options)
        return original(normals, mask, method=method, **options)

    monkeypatch.setattr(integrate_module, "integrate", spy)
    result = reconstruct(stack, "lambertian-robust", make_mesh=False)
    weights = seen["weights"]
    nz = result.estimate.normals[..., 2]
    grazing = result.estimate.valid & (nz < 0.15)
    assert grazing.any()
    assert np.allclose(weights[grazing], np.maximum((nz[grazing] / 0.3) ** 4, 1e-4))
    assert np.all(weights[result.estimate.valid & (nz >= 0.3)] == 1.0)
    assert np.array_equal(weights, integration_weights(result.estimate))


@pytest.mark.parametrize("name", ["owl", "horse"])
def test_uw_owl_and_horse_have_no_needles(data, name):
    # lambertian-robust: what the default model, auto, chooses on both (it takes 5-8 s here, this 1-2 s).
    stack = load_stack(data / "UW_psmImages" / "psmImages" / f"{name}.txt")
    result = reconstruct(stack, "lambertian-robust", make_mesh=False)
    est = result.estimate
    assert not (est.valid & ~(est.normals[..., 2] > 0)).any()
    span = result.integration.height_range
    assert span["max"] - span["min"] <= 3.0 * (span["p99"] - span["p1"])


def test_a_pixel_without_a_per_channel_albedo_is_not_valid():
    """A fit whose grey albedo is fine but whose per-channel albedo could not be formed (NaN: a
    robust loss left weight only on the observations its normal does not see; on the bundled
    example with ``--loss tukey`` one pixel of 7,900) was kept valid, its albedo.npy NaN beside a
    valid.npy True. It is unlit by the rule: its albedo is not at least 1/255."""
    from photostereo.estimate import PixelFit, distrust_unseen_and_unlit

    fit = PixelFit(normals=np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]), albedo=np.array([0.5, 0.5]),
                   valid=np.ones(2, bool), residual=np.zeros(2))
    albedo = np.array([[0.5, 0.4, 0.3], [0.5, np.nan, 0.3]])
    facing_away, unlit = distrust_unseen_and_unlit(fit, albedo, "lambertian-robust")
    assert fit.valid.tolist() == [True, False] and unlit.tolist() == [False, True] and not facing_away.any()
    assert np.isnan(fit.normals[1]).all() and np.isnan(albedo[1]).all() and np.isfinite(albedo[0]).all()
    assert fit.info["invalid_reasons"]["albedo_below_1/255"] == 1
