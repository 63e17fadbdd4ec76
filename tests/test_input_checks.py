"""Inputs that lie or are not what they seem: each is refused or warned about, by name."""

import json
import os
import re
import signal
import struct
import subprocess
import sys
import warnings
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from photostereo import synthetic as sy
from photostereo.cli.main import main
from photostereo.errors import PhotostereoError, PhotostereoWarning
from photostereo.estimate import estimate_normals, fit_lambertian
from photostereo.evaluate import evaluate_normals
from photostereo.io import (
    build_stack, check_light_directions, load_folder, load_stack, read_image, read_mask, write_diligent,
)

REPO = Path(__file__).resolve().parents[1]


def small_scene(channels=1, shape=(24, 20), lights=6):
    return sy.render(sy.sphere(shape), sy.ring_lights(lights, 35.0), albedo=0.6, channels=channels)


def diligent_folder(folder: Path, channels=1) -> Path:
    scene = small_scene(channels)
    write_diligent(folder, scene.raw_images, scene.light_directions, scene.light_intensities, scene.mask,
                   np.nan_to_num(scene.normals))
    return folder


def run_cli(*args, timeout=60):
    """The command in a fresh process, so that a hang is a timeout, not a hung test run."""
    return subprocess.run([sys.executable, "-m", "photostereo.cli.main", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO)


class Blocked(Exception):
    """Raised by :func:`no_hang` (not an OSError, which readers catch to try another name)."""


@pytest.fixture
def no_hang():
    """Turn a read that blocks for 20 s into :class:`Blocked` in this (the main) thread, every 2 s after."""

    def expire(signum, frame):
        raise Blocked("blocked reading a file")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, 20.0, 2.0)
    yield
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    signal.signal(signal.SIGALRM, previous)


# ------------------------------------------------------------- 1. not a regular file


def test_fifo_listing_exits_2_instead_of_hanging(tmp_path):
    folder = diligent_folder(tmp_path / "s")
    (folder / "filenames.txt").unlink()
    os.mkfifo(folder / "filenames.txt")
    done = run_cli("reconstruct", folder, "-o", tmp_path / "out", "--quiet")
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "filenames.txt: image listing is a FIFO" in done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name,what", [("Normal_gt.mat", "MATLAB file"),
                                       ("light_intensities.txt", "light intensities file"),
                                       ("light_directions.txt", "light directions file"),
                                       ("mask.png", "image file"), ("002.png", "image file")])
def test_every_stack_file_is_checked_before_it_is_opened(tmp_path, no_hang, name, what):
    folder = diligent_folder(tmp_path)
    (folder / name).unlink()
    os.mkfifo(folder / name)
    with pytest.raises(PhotostereoError, match=f"{name}: {what} is a FIFO"):
        load_stack(folder)


def test_fifo_normals_for_evaluate_and_integrate(tmp_path, no_hang, capsys):
    folder = diligent_folder(tmp_path / "s")
    os.mkfifo(tmp_path / "normals.npy")
    assert main(["evaluate", str(tmp_path / "normals.npy"), str(folder)]) == 2
    assert "normals.npy: normals file is a FIFO" in capsys.readouterr().err
    assert main(["integrate", str(tmp_path / "normals.npy"), "-o", str(tmp_path / "out")]) == 2
    assert "normals.npy: normals file is a FIFO" in capsys.readouterr().err
    np.save(tmp_path / "n.npy", np.dstack([np.zeros((24, 20, 2)), np.ones((24, 20))]))
    (folder / "Normal_gt.mat").unlink()
    os.mkfifo(folder / "Normal_gt.mat")
    assert main(["evaluate", str(tmp_path / "n.npy"), str(folder)]) == 2
    assert "Normal_gt.mat: ground-truth normals is a FIFO" in capsys.readouterr().err


# ---------------------------------------------------------------- 2. lying headers


def png_claiming(width: int, height: int) -> bytes:
    """A tiny PNG whose IHDR (with a valid CRC) claims width x height 8-bit grey pixels."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + chunk(b"IEND", b""))


def test_huge_header_is_one_line_naming_the_claimed_size(tmp_path):
    (tmp_path / "bomb.png").write_bytes(png_claiming(100000, 100000))
    with pytest.raises(PhotostereoError, match=r"bomb.png: the header claims 100000x100000 pixels \(1e\+10"):
        read_image(tmp_path / "bomb.png")
    folder = diligent_folder(tmp_path / "s")
    (folder / "003.png").write_bytes(png_claiming(100000, 100000))
    done = run_cli("reconstruct", folder, "-o", tmp_path / "out", "--quiet")
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "003.png: the header claims 100000x100000 pixels" in done.stderr


# ------------------------------------------------------------------ 3. memory limits


def test_default_budget_follows_ulimit_v():
    script = ("import resource; from photostereo import tiles; "
              "mapped = int(open('/proc/self/statm').read().split()[0]) * resource.getpagesize(); "
              "resource.setrlimit(resource.RLIMIT_AS, (mapped + 2**31, resource.getrlimit(resource.RLIMIT_AS)[1])); "
              "print(tiles.default_memory_budget(), tiles.memory_limit())")
    budget, limit = map(int, subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                                            check=True, timeout=60).stdout.split())
    assert budget <= 2**31 and limit <= 2**31
    # What the plan counts as already there, plus half of what is left.
    from photostereo.tiles import BASELINE_BYTES
    assert budget >= BASELINE_BYTES + 2**30 - 2**28


@pytest.mark.parametrize("version", [1, 2])
def test_default_budget_follows_a_cgroup_limit(tmp_path, monkeypatch, version):
    from photostereo import tiles

    proc = tmp_path / "proc"
    proc.mkdir()
    if version == 2:
        (proc / "cgroup").write_text("0::/job/step\n")
        limit_file = tmp_path / "cg" / "job" / "memory.max"
    else:
        (proc / "cgroup").write_text("4:memory:/job/step\n1:cpu:/job\n")
        limit_file = tmp_path / "cg" / "memory" / "job" / "memory.limit_in_bytes"
    limit_file.parent.mkdir(parents=True)
    limit_file.write_text(f"{2**30}\n")  # on the parent: it binds the child too
    (limit_file.parent / "step").mkdir()
    (limit_file.parent / "step" / limit_file.name).write_text("max\n" if version == 2 else f"{2**62}\n")
    monkeypatch.setattr(tiles, "CGROUP_ROOT", tmp_path / "cg")
    monkeypatch.setattr(tiles, "PROC_SELF", proc)
    assert tiles.cgroup_memory_limit() == 2**30
    assert tiles.default_memory_budget() == int(tiles.DEFAULT_MEMORY_FRACTION * 2**30)


# ----------------------------------------------------------------- 4. evaluate input


@pytest.mark.parametrize("array,words", [
    (np.full((24, 20, 3), "0.5"), r"got strings \(<U3\) of shape \(24, 20, 3\)"),
    (np.empty((24, 20, 3), dtype=object), "holds pickled Python objects, not an array of numbers"),
    (np.zeros((24, 20)), r"got numbers \(float64\) of shape \(24, 20\)"),
])
def test_evaluate_refuses_arrays_that_are_not_normals(tmp_path, capsys, array, words):
    folder = diligent_folder(tmp_path / "s")
    np.save(tmp_path / "n.npy", array, allow_pickle=True)
    assert main(["evaluate", str(tmp_path / "n.npy"), str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "n.npy: " in err
    assert re.search(words, err), err


@pytest.mark.parametrize("command", ["evaluate", "integrate"])
def test_normals_that_are_no_npy_file_are_named_for_what_they_are(tmp_path, capsys, command):
    """An .npz archive was returned by np.load as an NpzFile and ended in a traceback
    (AttributeError: 'NpzFile' object has no attribute 'ndim'); the normals.png preview
    was said to hold pickled Python objects."""
    folder = diligent_folder(tmp_path / "s")
    normals = small_scene().normals
    np.savez(tmp_path / "normals.npz", normals=normals)
    cv2.imwrite(str(tmp_path / "normals.png"), np.zeros((24, 20, 3), np.uint16))
    for name, words in (("normals.npz", r"an \.npz archive \(normals\), not a \.npy file"),
                        ("normals.png", r"not a NumPy \.npy file \(a PNG image\?\)")):
        args = [str(tmp_path / name), str(folder)] if command == "evaluate" else \
            [str(tmp_path / name), "-o", str(tmp_path / f"out_{name}"), "--quiet"]
        assert main([command, *args]) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and re.search(rf"{name}: {words}", err[-1]), err
    assert not (tmp_path / "out_normals.npz").exists()


# ------------------------------------------------- 5. intensities below 1 not clipped


def test_intensity_scale_does_not_change_the_robust_normals():
    scene = small_scene(channels=3, shape=(40, 40), lights=8)
    raw = list(scene.raw_images)
    gt = scene.normals.astype(np.float32)
    errors, albedo = {}, {}
    for scale in (1.0, 0.25):
        stack = build_stack(raw, scene.light_directions, scene.light_intensities * scale, scene.mask, gt)
        assert not stack.saturated.any()
        est = estimate_normals(stack, "lambertian-robust")
        errors[scale] = evaluate_normals(est.normals, gt, scene.mask)["mean"]
        albedo[scale] = np.nanmedian(est.albedo)
        if scale == 0.25:
            assert stack.images.max() > 2  # values above 1 are real observations of dimmer lights
            # The DiLiGenT baseline still clips the divided grey values at 1, as the official code does,
            # and says so
            with pytest.warns(PhotostereoWarning, match=r"^lambertian: \d+ of 8160 observations .* clipped at 1"):
                base = estimate_normals(stack, "lambertian")
            reference = fit_lambertian(np.minimum(stack.grey(clip=False)[:, stack.mask], 1.0), stack.light_directions)
            assert np.array_equal(base.normals[stack.mask], reference.normals.astype(np.float32))
    assert abs(errors[0.25] - errors[1.0]) < 0.05, errors
    assert albedo[0.25] == pytest.approx(4 * albedo[1.0], rel=1e-4)


# ----------------------------------------------------------- 6. extreme intensities


@pytest.mark.parametrize("value", [1e-300, 1e300])
def test_extreme_intensities_are_refused_by_name(tmp_path, value):
    scene = small_scene()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no unnamed numpy overflow warning on the way
        said = re.escape(f"intensity {value:.3g} of light 1 is outside 1e-12 to 1e+12")
        with pytest.raises(PhotostereoError, match=said):
            build_stack(list(scene.raw_images), scene.light_directions, np.full((6, 1), value), scene.mask)
        folder = diligent_folder(tmp_path)
        np.savetxt(folder / "light_intensities.txt", np.full((6, 1), value))
        with pytest.raises(PhotostereoError, match="light_intensities.txt: intensity .* is outside 1e-12 to 1e"):
            load_stack(folder)


@pytest.mark.parametrize("model", ["lambertian-robust", "auto"])
def test_intensities_in_another_unit_leave_the_pixels_valid(tmp_path, model):
    """Intensities of 300 (a light meter's units) divide every albedo below 1/255: the unlit rule,
    measuring the albedo against 1/255 alone, made every pixel invalid (and this test asserted the
    error that said so). The rule is the albedo times the brightest intensity, the raw reading:
    the same pixels as with intensities of 1."""
    scene = small_scene(shape=(40, 40), lights=8)
    valid = []
    for unit in (1.0, 300.0):
        folder = tmp_path / f"stack{unit:g}"
        write_diligent(folder, scene.raw_images, scene.light_directions, np.full((8, 1), unit), scene.mask,
                       np.nan_to_num(scene.normals))
        assert main(["reconstruct", str(folder), "-o", str(tmp_path / f"out{unit:g}"), "--model", model,
                     "--quiet"]) == 0
        valid.append(np.load(tmp_path / f"out{unit:g}" / "valid.npy"))
    assert np.array_equal(valid[0], valid[1]) and valid[1].sum() > 0.9 * scene.mask.sum()


def test_a_stack_with_no_albedo_above_the_dark_level_is_named():
    """Every pixel read under 1/255 of full scale even by its brightest light (a stack built without
    the loader's dark flags): the run ended in the integrator's 'mask: no pixel is set'."""
    from photostereo.pipeline import reconstruct
    from photostereo.stack import ImageStack

    scene = small_scene(shape=(40, 40), lights=8)
    stack = scene.to_stack()
    dim = ImageStack(images=stack.images * np.float32(0.002), light_directions=stack.light_directions,
                     light_intensities=stack.light_intensities * 2.0, mask=stack.mask, saturated=stack.saturated,
                     dark=np.zeros_like(stack.dark), bit_depth=32)
    with pytest.raises(PhotostereoError, match=r"no pixel of the mask could be estimated \(\d+ albedo below "
                                               r"1/255\).*light intensities, which reach 2\b"):
        reconstruct(dim, "lambertian-robust")


# ------------------------------------------------------------- 7. camera and depth


def test_camera_and_depth_range_checks(tmp_path, capsys):
    from photostereo.calibration import calibrate
    from photostereo.integrate import check_camera_matrix, integrate_perspective

    K = np.array([[1e-12, 0, 9.5], [0, 1e-12, 11.5], [0, 0, 1]])
    with pytest.raises(PhotostereoError, match=r"K: focal lengths fx=1e-12, fy=1e-12 put the rays .* 90.00 degrees"):
        check_camera_matrix(K, (24, 20))
    normals = np.dstack([np.zeros((24, 20, 2)), np.ones((24, 20))])
    good_K = np.array([[500.0, 0, 9.5], [0, 500.0, 11.5], [0, 0, 1]])
    with pytest.raises(PhotostereoError, match=r"mean_depth: must be a number from 1e-12 to 1e\+12.*1e-300"):
        integrate_perspective(normals, np.ones((24, 20), bool), good_K, mean_depth=1e-300)
    np.save(tmp_path / "n.npy", normals)
    np.savetxt(tmp_path / "K.txt", good_K)
    assert main(["integrate", str(tmp_path / "n.npy"), "--K", str(tmp_path / "K.txt"), "--mean-depth", "1e-300",
                 "-o", str(tmp_path / "out")]) == 2
    assert "--mean-depth: must be a number from 1e-12" in capsys.readouterr().err
    images = np.zeros((3, 24, 20, 1), np.float32)
    with pytest.raises(PhotostereoError, match="camera: focal lengths fx=1e-09"):
        calibrate(images, np.zeros((3, 24, 20), bool), None,
                  camera=np.array([[1e-9, 0, 9.5], [0, 1e-9, 11.5], [0, 0, 1]]))


def test_integrate_refuses_options_its_method_ignores_and_names_a_bad_camera_file_once(tmp_path, capsys):
    normals = np.dstack([np.zeros((24, 20, 2)), np.ones((24, 20))])
    np.save(tmp_path / "n.npy", normals)
    (tmp_path / "K.txt").write_text("1 2\n")
    cases = {("--k", "3"): "--k: the sharpness of --method bilateral; --method lsq has none",
             ("--K", str(tmp_path / "K.txt")): f"{tmp_path / 'K.txt'}: expected a 3x3 camera matrix"}
    for options, said in cases.items():
        assert main(["integrate", str(tmp_path / "n.npy"), *options, "-o", str(tmp_path / "out"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.splitlines() == [f"photostereo: error: {err.split('error: ', 1)[1].strip()}"], err
        assert said in err and err.count(str(tmp_path / "K.txt")) <= 1, err
        assert not (tmp_path / "out").exists()
    assert main(["integrate", str(tmp_path / "n.npy"), "--method", "bilateral", "--k", "3", "-o",
                 str(tmp_path / "out"), "--quiet"]) == 0
    assert json.loads((tmp_path / "out" / "report.json").read_text())["options"]["k"] == 3.0


def test_integrate_refuses_a_key_for_normals_that_are_not_a_mat_file(tmp_path, capsys):
    """``--key`` names a variable of a .mat file; with a .npy NORMALS it was ignored without a word."""
    import scipy.io

    normals = np.dstack([np.zeros((24, 20, 2)), np.ones((24, 20))])
    np.save(tmp_path / "n.npy", normals)
    assert main(["integrate", str(tmp_path / "n.npy"), "--key", "N", "-o", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err == f"photostereo: error: --key N: names a variable of a .mat file; {tmp_path / 'n.npy'} is not one\n"
    assert not (tmp_path / "out").exists()
    tilted = normals.copy()
    tilted[..., 0] = 0.5  # dz/dx = -0.5: tells which variable was integrated
    scipy.io.savemat(tmp_path / "n.mat", {"N": tilted, "Normal_gt": normals})
    for key, slope in (("N", -0.5), (None, 0.0)):  # the given variable, else Normal_gt
        out = tmp_path / f"out{key}"
        assert main(["integrate", str(tmp_path / "n.mat"), *(["--key", key] if key else []), "-o", str(out),
                     "--quiet"]) == 0
        height = np.load(out / "height.npy")
        assert np.nanmean(np.diff(height, axis=1)) == pytest.approx(slope, abs=1e-3)


def test_refining_a_light_far_from_the_chrome_direction_warns():
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from calibration_scenes import render_matte

    from photostereo.calibration import fit_matte, sphere_from_mask, sphere_normals

    lights = sy.ring_lights(6, 40.0)
    raw, mask = render_matte(lights, np.ones((6, 3)), shape=(100, 110), centre=(48.0, 56.0), radius=40.0)
    images = raw.astype(np.float32) / 65535
    normals = sphere_normals(sphere_from_mask(mask), mask.shape, 0.9)
    start = lights.copy()
    start[2] = lights[3]  # the chrome sphere's direction of the next light
    turn = np.degrees(np.arccos(lights[2] @ lights[3]))
    with pytest.warns(PhotostereoWarning, match=r"turns 1 light\(s\) more than 10 degrees") as record:
        fit = fit_matte(images, np.ones(images.shape[:3], bool), normals, start, refine_directions=True)
    said = float(re.search(r"image 3: (\d+\.\d) degrees", str(record[0].message)).group(1))
    assert said == pytest.approx(turn, abs=1.0) and np.degrees(np.arccos(fit.directions[2] @ lights[2])) < 1


# ------------------------------------------------------------------------ 8. masks


def test_jpeg_mask_is_thresholded_at_half_scale_with_a_warning(tmp_path):
    rr, cc = np.mgrid[:120, :100]
    disk = (rr - 60) ** 2 + (cc - 50) ** 2 < 40**2
    rng = np.random.default_rng(0)
    noisy = np.clip(np.where(disk, 255, 0) + rng.integers(-12, 13, disk.shape), 0, 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "mask.jpg"), noisy, [cv2.IMWRITE_JPEG_QUALITY, 60])
    stored = read_image(tmp_path / "mask.jpg")[..., 0]
    between = int(((stored > 0) & (stored < 255)).sum())
    with pytest.warns(PhotostereoWarning, match=rf"mask.jpg: {between} mask pixel\(s\) .* are neither 0 nor 255"):
        mask = read_mask(tmp_path / "mask.jpg")
    assert np.mean(mask != disk) < 0.001


def test_stray_full_scale_pixel_does_not_shrink_the_mask(tmp_path):
    folder = diligent_folder(tmp_path)
    scene = small_scene()
    grey = np.where(scene.mask, 254, 0).astype(np.uint8)
    grey[0, 0] = 255  # in the black background: dark in every image
    cv2.imwrite(str(folder / "mask.png"), grey)
    with pytest.warns(PhotostereoWarning, match="neither 0 nor 255"):
        stack = load_stack(folder)
    assert np.array_equal(stack.mask[1:], scene.mask[1:]) and stack.mask.sum() == scene.mask.sum() + 1


@pytest.mark.parametrize("suffix", ["png", "tga"])
def test_a_mask_drawn_on_a_transparent_layer_is_its_opaque_part(tmp_path, suffix):
    """A mask exported from a layer: white everywhere, the object opaque and the rest
    transparent. Its alpha was dropped, so every pixel of the frame was inside."""
    disk = np.hypot(*np.mgrid[-10:10, -15:15]) < 8
    white_layer = np.dstack([np.full(disk.shape + (3,), 255, np.uint8), np.where(disk, 255, 0).astype(np.uint8)])
    Image.fromarray(white_layer, "RGBA").save(tmp_path / f"mask.{suffix}")
    assert np.array_equal(read_mask(tmp_path / f"mask.{suffix}"), disk)
    grey_layer = np.dstack([np.where(disk, 255, 0), np.where(disk, 255, 0)]).astype(np.uint8)
    Image.fromarray(grey_layer, "LA").save(tmp_path / "mask_la.png")  # grey + alpha, black and transparent outside
    assert np.array_equal(read_mask(tmp_path / "mask_la.png"), disk)
    opaque = white_layer.copy()
    opaque[..., :3] = np.where(disk, 255, 0)[..., None]
    opaque[..., 3] = 255
    Image.fromarray(opaque, "RGBA").save(tmp_path / "mask_opaque.png")  # an alpha that hides nothing changes nothing
    assert np.array_equal(read_mask(tmp_path / "mask_opaque.png"), disk)


@pytest.mark.parametrize("channels", ["equal", "unequal"])
def test_an_eight_bit_grey_mask_stored_as_rgb_reads_as_its_float_grey(tmp_path, channels):
    """Equal channels (DiLiGenT's masks) are looked up in a table of the 256 levels'
    grey: every level, soft edges and the warning as the float64 rgb2gray gives them."""
    rng = np.random.default_rng(1)
    levels = rng.permutation(np.repeat(np.arange(256, dtype=np.uint8), 4)).reshape(32, 32)
    rgb = np.repeat(levels[..., None], 3, axis=2)
    if channels == "unequal":
        rgb[5, 7] = (255, 0, 128)
    cv2.imwrite(str(tmp_path / "mask.png"), rgb[..., ::-1])
    from photostereo.io import _mask_grey, _rounded_grey

    assert np.array_equal(_mask_grey(rgb), _rounded_grey(rgb)) and _mask_grey(rgb).dtype == np.float32
    with pytest.warns(PhotostereoWarning, match=r"mask.png: \d+ mask pixel"):
        mask = read_mask(tmp_path / "mask.png")
    assert np.array_equal(mask, _rounded_grey(rgb) >= 127.5)


# --------------------------------------------------------------- 9. bit depth words


def test_srgb_is_for_integer_images_and_float_images_have_no_saturation():
    scene = small_scene()
    assert scene.raw_images.dtype == np.uint16
    hdr = [img.astype(np.float32) / 65535 * 3 for img in scene.raw_images]  # linear, up to 3 x "full scale"
    with pytest.raises(PhotostereoError, match=r"srgb \(--srgb\): image 1 is float \(float32\); sRGB"):
        build_stack(hdr, scene.light_directions, None, scene.mask, srgb=True)
    assert max(float(img.max()) for img in hdr) > 1.5
    stack = build_stack(hdr, scene.light_directions, None, scene.mask)
    assert not stack.saturated.any()


# --------------------------------------------------------------- 10. misleading words


def test_huge_light_vector_is_normalised_not_below_the_horizon():
    lights = sy.ring_lights(4, 35.0)
    with pytest.warns(PhotostereoWarning, match="light 1 has length 1e\\+200"):
        unit = check_light_directions(lights * np.array([[1e200], [1], [1], [1]]), "lights")
    assert np.allclose(unit, lights)


def test_bom_in_listing_and_light_file(tmp_path):
    folder = diligent_folder(tmp_path)
    for name in ("filenames.txt", "light_directions.txt"):
        (folder / name).write_bytes(b"\xef\xbb\xbf" + (folder / name).read_bytes())
    stack = load_stack(folder)
    assert stack.source["images"][0].endswith("001.png")


def test_exif_orientation_is_named(tmp_path):
    scene = small_scene()
    for i, img in enumerate(scene.raw_images):
        exif = Image.Exif()
        exif[0x0112] = 6
        Image.fromarray((img[..., 0] >> 8).astype(np.uint8)).save(tmp_path / f"{i:03d}.jpg", quality=95,
                                                                   exif=exif.tobytes())
    np.savetxt(tmp_path / "lights.txt", scene.light_directions)
    with pytest.warns(PhotostereoWarning, match="000.jpg: EXIF orientation 6 .* is ignored"):
        stack = load_folder(tmp_path)
    assert stack.shape == (24, 20)  # as stored, not turned


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


@pytest.mark.parametrize("where", ["jpeg", "png before IDAT", "png after IDAT"])
def test_exif_orientation_is_named_on_any_image_of_the_stack(tmp_path, where):
    # Only the first image (and the mask) was looked at, and a PNG's eXIf never: image 4 of 6 turned
    # 180 degrees for display loaded as stored with nothing said, while its siblings were not turned.
    scene = small_scene()
    exif = Image.Exif()
    exif[0x0112] = 3
    for i, img in enumerate(scene.raw_images):
        grey = Image.fromarray((img[..., 0] >> 8).astype(np.uint8))
        if where == "jpeg":
            grey.save(tmp_path / f"{i:03d}.jpg", quality=95, **({"exif": exif.tobytes()} if i == 3 else {}))
            continue
        grey.save(tmp_path / f"{i:03d}.png")
        if i == 3:
            png = (tmp_path / f"{i:03d}.png").read_bytes()
            at = png.index(b"IDAT") - 4 if where == "png before IDAT" else len(png) - 12  # before IEND
            (tmp_path / f"{i:03d}.png").write_bytes(png[:at] + _png_chunk(b"eXIf", exif.tobytes()) + png[at:])
    np.savetxt(tmp_path / "lights.txt", scene.light_directions)
    suffix = "jpg" if where == "jpeg" else "png"
    with pytest.warns(PhotostereoWarning, match=rf"003\.{suffix}: EXIF orientation 3 \(rotated 180 degrees for "
                                                rf"display\) is ignored \(1 of 6 images carries one\)"):
        stack = load_folder(tmp_path)
    stored = np.asarray(Image.open(tmp_path / f"003.{suffix}"))  # Pillow does not turn it either
    assert stack.shape == (24, 20) and np.array_equal(np.rint(stack.images[3, ..., 0] * 255), stored)


def test_one_pixel_tall_stack_is_named_as_such():
    from photostereo.mesh import height_to_mesh

    with pytest.raises(PhotostereoError, match="height: the map is 7x1 pixels, one pixel tall; .* at least 2x2"):
        height_to_mesh(np.zeros((1, 7)))
    with pytest.raises(PhotostereoError, match="one pixel wide"):
        height_to_mesh(np.zeros((7, 1)))


@pytest.mark.parametrize("command", ["evaluate", "integrate"])
def test_integer_normals_are_refused_as_an_encoded_image(tmp_path, capsys, command):
    """A normal map saved as its 16-bit encoding ((n + 1) / 2 * 65535, uint16) was integrated as vectors of
    components 0-65535, all facing the camera: a mesh of nothing like the surface, without a word."""
    from photostereo.conventions import normals_to_rgb16

    folder = diligent_folder(tmp_path / "s")
    np.save(tmp_path / "n.npy", normals_to_rgb16(small_scene().normals))
    args = [str(tmp_path / "n.npy"), str(folder)] if command == "evaluate" else \
        [str(tmp_path / "n.npy"), "-o", str(tmp_path / "out"), "--quiet"]
    assert main([command, *args]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "n.npy: " in err[0] and "integers (uint16)" in err[0], err
    assert not (tmp_path / "out").exists()
