"""The fast everyday paths (issue #20) against slow references kept here: loading
converted in the decode threads, and the plain Lambertian baseline."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from photostereo import io as ps_io
from photostereo import synthetic as sy
from photostereo.conventions import to_grey
from photostereo.errors import PhotostereoError
from photostereo.estimate import estimate_normals, masked_colour
from photostereo.estimate.lambertian import official_baseline
from photostereo.evaluate import evaluate_normals
from photostereo.io import full_scale, load_stack, read_images, write_diligent, write_image

DARK_FRACTION = 1.0 / 255.0


def _reference_convert(raw, intensities, srgb=False):
    """The conversion as it was before it moved into the decode threads: one frame at a time, after decoding."""
    scale = full_scale(raw.dtype)
    brightest = raw.max(axis=-1)
    saturated = np.zeros(brightest.shape, dtype=bool) if raw.dtype.kind == "f" else brightest >= scale
    dark = brightest <= scale * DARK_FRACTION
    frame = raw.astype(np.float32) / np.float32(scale)
    if srgb:
        frame = np.where(frame <= 0.04045, frame / 12.92, ((frame + 0.055) / 1.055) ** 2.4).astype(np.float32)
    np.maximum(frame, 0.0, out=frame)
    frame /= np.asarray(intensities).astype(np.float32)
    return frame, saturated, dark


def _assert_bit_identical(stack, srgb=False, frames=None):
    """The stack's frames (all, or those listed) are the reference's, bit for bit."""
    frames = range(stack.num_lights) if frames is None else frames
    raw = read_images([stack.source["images"][i] for i in frames])
    parts = [_reference_convert(r, stack.light_intensities[i], srgb) for r, i in zip(raw, frames)]
    images, saturated, dark = (np.stack(p) for p in zip(*parts))
    assert stack.images.dtype == np.float32
    assert np.array_equal(stack.images[frames].view(np.uint32), images.view(np.uint32))
    assert np.array_equal(stack.saturated[frames], saturated) and np.array_equal(stack.dark[frames], dark)


def _scene(bit_depth, channels=3):
    surf = sy.sphere((40, 36))
    lights = sy.ring_lights(12, 40.0)
    inten = np.linspace(0.4, 1.6, 12 * channels).reshape(12, channels)
    # Albedo 0.9 under intensities up to 1.6: some observations reach full scale (saturated).
    return sy.render(surf, lights, albedo=0.9, intensities=inten, bit_depth=bit_depth, channels=channels)


@pytest.mark.parametrize("bit_depth, channels", [(16, 3), (8, 3), (16, 1)])
def test_loading_in_the_decode_threads_is_bit_identical(tmp_path, bit_depth, channels):
    scene = _scene(bit_depth, channels)
    write_diligent(tmp_path, scene.raw_images, scene.light_directions, scene.light_intensities, scene.mask)
    stack = load_stack(tmp_path)
    assert stack.saturated.any() and stack.dark.any()  # both flags are exercised
    _assert_bit_identical(stack)


def test_srgb_and_float_images_load_bit_identical(tmp_path):
    scene = _scene(8)
    srgb_folder = tmp_path / "srgb"
    write_diligent(srgb_folder, scene.raw_images, scene.light_directions, scene.light_intensities, scene.mask)
    _assert_bit_identical(load_stack(srgb_folder, srgb=True), srgb=True)
    hdr = tmp_path / "hdr"
    hdr.mkdir()
    noise = np.random.default_rng(0).normal(0.0, 0.01, scene.raw_images.shape)
    for i, raw in enumerate(scene.raw_images):
        write_image(hdr / f"{i:03d}.tiff", (raw / 255.0 + noise[i]).astype(np.float32))  # some negative
    np.savetxt(hdr / "light_directions.txt", scene.light_directions)
    stack = load_stack(hdr)
    assert stack.images.min() == 0.0
    _assert_bit_identical(stack)


def test_frames_are_converted_in_the_decode_threads(tmp_path, monkeypatch):
    scene = _scene(16)
    write_diligent(tmp_path, scene.raw_images, scene.light_directions, scene.light_intensities, scene.mask)
    converting = []
    convert = ps_io._convert_frame

    def recording(*args, **kwargs):
        converting.append(threading.current_thread() is threading.main_thread())
        return convert(*args, **kwargs)

    monkeypatch.setattr(ps_io, "_convert_frame", recording)
    load_stack(tmp_path)
    assert len(converting) == 12 and not any(converting)  # every frame in a decoding thread


def _random_raw(rng, dtype, shape):
    """Random raw values of ``shape`` (H, W, C), a third of them and a quarter of the whole pixels
    set to full scale, the dark threshold and its neighbours, zero (and -0.0 and tiny ones for float)."""
    if np.dtype(dtype).kind == "f":
        raw = rng.normal(0.3, 0.5, shape).astype(np.float32)
        edge = np.float32(DARK_FRACTION)
        specials = np.array([0.0, -0.0, edge, np.nextafter(edge, 1), np.nextafter(edge, 0), 1.0, 2.0, -1e-30, 1e-45],
                            np.float32)
    else:
        top = np.iinfo(dtype).max
        raw = rng.integers(0, top + 1, shape).astype(dtype)
        specials = np.array([0, 1, top // 255, top // 255 + 1, top - 1, top], dtype)
    values = rng.integers(0, raw.size, raw.size // 3)
    raw.reshape(-1)[values] = rng.choice(specials, values.size)
    pixels = rng.integers(0, shape[0] * shape[1], shape[0] * shape[1] // 4)
    raw.reshape(-1, shape[2])[pixels] = rng.choice(specials, pixels.size)[:, None]
    return raw


def _frame_outputs(convert, raw, intensities, srgb, mask, mask_arg):
    h, w, _ = raw.shape
    out = (np.empty(raw.shape, np.float32), np.empty((h, w), bool), np.empty((h, w), bool),
           np.empty(int(mask.sum()), bool))
    counts = convert(raw, intensities, srgb, mask_arg, *out)
    return out, counts


@pytest.mark.parametrize("dtype, srgb", [(np.uint8, False), (np.uint8, True), (np.uint16, False), (np.uint16, True),
                                         (np.float32, False)])
@pytest.mark.parametrize("channels", [1, 3])
def test_the_compiled_conversion_is_numpys_bit_for_bit(dtype, srgb, channels):
    rng = np.random.default_rng(channels)
    for shape, intensities in [((7, 13), np.ones(channels)), ((64, 61), rng.uniform(0.05, 3.0, channels)),
                               ((3, 1), np.full(channels, 0.7)), ((5, 40), rng.uniform(1e-3, 1e3, channels))]:
        raw = _random_raw(rng, dtype, (*shape, channels))
        mask = rng.random(shape) < 0.6
        fast, fast_counts = _frame_outputs(ps_io._convert_frame, raw, intensities, srgb, mask, mask)
        slow, slow_counts = _frame_outputs(ps_io._reference_frame, raw, intensities, srgb, mask, np.flatnonzero(mask))
        assert np.array_equal(fast[0].view(np.uint32), slow[0].view(np.uint32))  # -0.0 and +0.0 told apart
        for got, expected in zip(fast[1:], slow[1:]):
            assert np.array_equal(got, expected)
        assert fast_counts == slow_counts
        if raw.size > 100:  # both flags exercised where they exist
            assert slow[1].any() == (dtype != np.float32) and slow[2].any()


@pytest.mark.parametrize("dtype, white", [(np.uint8, None), (np.uint16, None), (np.uint16, 4095.0),
                                          (np.uint16, 4095.5), (np.float32, None), (np.int32, None)])
@pytest.mark.parametrize("channels", [1, 3])
def test_the_banded_loaders_flags_and_peak_are_raw_flags_and_the_max(dtype, white, channels):
    """flag_frame (the banded cache's flags, by convert_frame's compiled row pass) against raw_flags
    and raw.max(), which the banded loader took before as a pass of its own per frame; int32 (a
    build_stack type the kernel does not compile) takes the NumPy path."""
    rng = np.random.default_rng(channels)
    for shape in ((7, 13), (64, 61), (3, 1)):
        raw = (_random_raw(rng, np.int32, (*shape, channels)) if dtype == np.int32
               else _random_raw(rng, dtype, (*shape, channels)))
        if dtype == np.int32:
            raw = raw % 70000 - 100
        mask = rng.random(shape) < 0.6
        usable = np.empty(int(mask.sum()), bool)
        dark_inside, saturated_inside, peak = ps_io.flag_frame(raw, mask, usable, white)
        saturated, dark = ps_io.raw_flags(raw, white=white)
        assert np.array_equal(usable, ~(saturated | dark)[mask])
        assert (dark_inside, saturated_inside) == (int(dark[mask].sum()), int(saturated[mask].sum()))
        assert peak == (int(max(raw.max(), 0)) if np.dtype(dtype).kind in "ui" else 0)


def test_a_float_frame_that_overflows_when_divided_is_named():
    raw = [np.full((4, 4, 1), value, np.float32) for value in (0.2, 0.4, 0.6, 3e38)]
    lights = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [-0.6, 0.0, 0.8]]
    with pytest.raises(PhotostereoError, match=r"^image 4: values not finite after dividing by its light "
                                               r"intensities \[0\.5\]$"):
        ps_io.build_stack(raw, lights, light_intensities=np.full((4, 1), 0.5))


def test_pixel_types_that_are_not_compiled_convert_as_before():
    raw = [np.full((3, 2, 1), value, np.float64) for value in (0.2, 0.4, 0.6, 0.0)]
    stack = ps_io.build_stack(raw, [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [-0.6, 0.0, 0.8]])
    assert stack.images[:, 0, 0, 0].tolist() == np.float32([0.2, 0.4, 0.6, 0.0]).tolist()
    assert stack.dark[3].all() and not stack.dark[:3].any() and not stack.saturated.any()


@pytest.mark.parametrize("kind", ["8-bit", "16-bit", "transparent colour", "EXIF orientation"])
def test_an_rgb_png_decoded_in_rgb_order_is_the_unchanged_decoding_reversed(tmp_path, kind):
    import cv2
    from PIL import Image

    rng = np.random.default_rng(0)
    image = rng.integers(0, 65536 if kind == "16-bit" else 256, (13, 17, 3)).astype(
        np.uint16 if kind == "16-bit" else np.uint8)
    path = tmp_path / "a.png"
    if kind in ("8-bit", "16-bit"):
        cv2.imwrite(str(path), image[:, :, ::-1])
    elif kind == "transparent colour":  # a tRNS chunk: OpenCV's unchanged decoding adds an alpha channel
        Image.fromarray(image).save(path, transparency=tuple(int(v) for v in image[0, 0]))
    else:  # an eXIf chunk that OpenCV would turn the pixels by, but for IMREAD_IGNORE_ORIENTATION
        exif = Image.Exif()
        exif[0x0112] = 6
        Image.fromarray(image).save(path, exif=exif)
    unchanged = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    decoded = ps_io.decode_image(path)
    assert decoded.dtype == image.dtype and decoded.flags.c_contiguous
    assert np.array_equal(decoded, unchanged[:, :, 2::-1]) and np.array_equal(decoded, image)


def test_the_banded_loader_fills_its_cache_in_the_decode_threads(tmp_path, monkeypatch):
    from photostereo import tiles

    scene = _scene(16)
    folder = tmp_path / "stack"
    write_diligent(folder, scene.raw_images, scene.light_directions, scene.light_intensities, scene.mask)
    flagging, progress = [], []
    flags = tiles.flag_frame

    def recording(raw, *args, **kwargs):
        flagging.append(threading.current_thread() is threading.main_thread())
        return flags(raw, *args, **kwargs)

    monkeypatch.setattr(tiles, "flag_frame", recording)
    files = ps_io.find_stack_files(folder)
    lazy = tiles.open_lazy_stack(files, tmp_path, threads=3,
                                 progress=lambda done, total: progress.append((done, total, threading.current_thread()
                                                                               is threading.main_thread())))
    assert len(flagging) == 12 and not any(flagging)  # every image in a decoding thread
    assert progress == [(i + 1, 12, True) for i in range(12)]  # each image, from the caller's thread
    stack = load_stack(folder)
    assert np.array_equal(lazy.band(0, stack.shape[0]).images, stack.images)
    assert lazy.counts == {"saturated_observations": int(stack.saturated[:, stack.mask].sum()),
                           "dark_observations": int(stack.dark[:, stack.mask].sum())}


@pytest.fixture(scope="module")
def ball():
    """The 16-bit DiLiGenT ball, loaded once for this module's tests."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from conftest import data_root

    return load_stack(data_root() / "DiLiGenT/pmsData/ballPNG")


@pytest.mark.realdata
def test_ball_16bit_loads_bit_identical(ball):
    stack = ball
    assert stack.bit_depth == 16 and stack.images.shape == (96, 512, 612, 3)
    _assert_bit_identical(stack, frames=[0, 1, 50, 95])  # a few frames keep the test short


@pytest.mark.parametrize("broken", [0, 5])
def test_an_undecodable_image_is_named_and_nothing_waits_for_it(tmp_path, broken):
    scene = _scene(16)
    write_diligent(tmp_path, scene.raw_images, scene.light_directions, scene.light_intensities, scene.mask)
    path = tmp_path / sorted(p.name for p in tmp_path.glob("0*.png"))[broken]
    path.write_bytes(path.read_bytes()[:60])  # truncated: the other frames must not wait for its layout
    with pytest.raises(PhotostereoError, match=path.name):
        load_stack(tmp_path)


def _reference_baseline(grey, colour, lights):
    """The official baseline as it was, in float64: G = pinv(L) I, and the per-channel albedo under max(0, n.l)."""
    obs = np.minimum(grey, 1.0).astype(np.float64)
    g = np.linalg.pinv(lights) @ obs  # (3, P)
    albedo = np.linalg.norm(g, axis=0)
    with np.errstate(invalid="ignore"):  # unlit pixels: NaN, as the baseline leaves them
        normals = (g / albedo).T
    residual = np.sqrt(((lights @ g - obs) ** 2).mean(axis=0))
    shading = np.maximum(lights @ normals.T, 0.0)
    albedo_c = np.einsum("kp,kpc->pc", shading, colour.astype(np.float64)) / (shading ** 2).sum(axis=0)[:, None]
    return normals, albedo, residual, albedo_c


def _angles_deg(a, b):
    """Angles between rows, without arccos's loss of precision near 0."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(axis=-1)))


def test_float32_baseline_agrees_with_the_float64_one():
    rng = np.random.default_rng(3)
    scene = sy.render(sy.sphere((48, 40)), sy.ring_lights(16, 45.0), albedo=0.7, bit_depth=16, channels=3,
                      intensities=np.linspace(0.6, 1.4, 48).reshape(16, 3))
    stack = scene.to_stack()
    colour = masked_colour(stack) + rng.normal(0, 0.01, (16, int(stack.mask.sum()), 3)).astype(np.float32)
    grey = to_grey(colour, clip=False)
    fit, albedo_c = official_baseline(np.minimum(grey, np.float32(1.0)), colour, stack.light_directions)
    normals, albedo, residual, albedo_ref = _reference_baseline(grey, colour, stack.light_directions)
    assert fit.valid.all() and fit.normals.dtype == np.float32 and albedo_c.dtype == np.float32
    # float32 throughout: within 1e-3 degrees and 1e-5 relative of float64 (1e-4 for the residual's RMS).
    assert _angles_deg(fit.normals.astype(np.float64), normals).max() < 1e-3
    assert np.allclose(fit.albedo, albedo, rtol=1e-5)
    assert np.allclose(fit.residual, residual, rtol=1e-4)
    assert np.allclose(albedo_c, albedo_ref, rtol=1e-5)


def test_the_baseline_by_blocks_has_the_normals_of_one_product_over_every_pixel():
    from photostereo.estimate.lambertian import BLOCK_PIXELS

    scene = sy.render(sy.sphere((120, 100)), sy.ring_lights(16, 45.0), albedo=0.7, bit_depth=16, channels=3,
                      intensities=np.linspace(0.6, 1.4, 48).reshape(16, 3))
    stack = scene.to_stack()
    colour = masked_colour(stack)
    assert colour.shape[1] > 2 * BLOCK_PIXELS  # several blocks, the last one short
    grey = to_grey(colour, clip=True)
    g = np.linalg.pinv(stack.light_directions).astype(np.float32) @ grey
    expected = g.T * (np.float32(1.0) / np.sqrt(np.einsum("ip,ip->p", g, g)))[:, None]
    fits = [official_baseline(given, colour, stack.light_directions) for given in (grey, None)]
    for fit, _ in fits:
        assert np.array_equal(fit.normals.view(np.uint32), expected.view(np.uint32))
    (given, albedo_given), (converted, albedo_converted) = fits
    assert np.array_equal(given.residual, converted.residual) and np.array_equal(albedo_given, albedo_converted)


@pytest.mark.realdata
def test_official_baseline_figures_are_the_float64_ones(data, ball):
    """Ball 16-bit (4.096 degrees) and a crop, to the printed precision and within 1e-4 degrees
    (benchmarks/bench_speed.py checks all ten crops)."""
    for stack, printed in [(ball, "4.096"), (load_stack(data / "DiLiGenT/pmsData_crop/catPNG"), "8.76")]:
        est = estimate_normals(stack, "lambertian")
        mean = evaluate_normals(est.normals, stack.normals_gt, stack.mask)["mean"]
        normals, *_ = _reference_baseline(stack.grey(clip=False)[:, stack.mask], masked_colour(stack),
                                          stack.light_directions)
        reference = np.full(stack.mask.shape + (3,), np.nan)
        reference[stack.mask] = normals
        expected = evaluate_normals(reference, stack.normals_gt, stack.mask)["mean"]
        decimals = len(printed.split(".")[1])
        assert f"{mean:.{decimals}f}" == printed == f"{expected:.{decimals}f}", printed
        assert abs(mean - expected) < 1e-4, printed


def test_solver_threads_limit_blas_and_numba_and_restore_them():
    numba = pytest.importorskip("numba")
    from threadpoolctl import threadpool_info

    from photostereo.threads import solver_threads

    def blas_threads():
        return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]

    before, numba_before = blas_threads(), numba.get_num_threads()
    assert before  # NumPy's BLAS is loaded
    with solver_threads(blas=1, numba_threads=1):
        assert blas_threads() == [1] * len(before) and numba.get_num_threads() == 1
    assert blas_threads() == before and numba.get_num_threads() == numba_before


def test_solver_threads_inspect_the_libraries_again_only_after_an_import(monkeypatch):
    import types

    from photostereo import threads

    with threads.solver_threads(blas=2):
        pass
    first = threads._controller()
    assert threads._controller() is first
    monkeypatch.setitem(sys.modules, "photostereo_test_imported", types.ModuleType("photostereo_test_imported"))
    assert threads._controller() is not first


def test_estimate_normals_solves_with_one_blas_thread(monkeypatch):
    from threadpoolctl import threadpool_info

    import photostereo.estimate as estimate

    seen = []
    baseline = estimate.official_baseline

    def recording(*args):
        seen.extend(pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas")
        return baseline(*args)

    monkeypatch.setattr(estimate, "official_baseline", recording)
    estimate_normals(_scene(16).to_stack(), "lambertian")
    assert seen and set(seen) == {1}


@pytest.mark.parametrize("shape, channels, fill", [((17, 23), 3, 0.5), ((9, 8), 1, 0.3), ((6, 5), 3, 0.0),
                                                   ((6, 5), 3, 1.0)])
def test_the_compiled_gather_of_the_mask_is_numpys_take(shape, channels, fill):
    """masked_colour's parallel copy against np.take: the same bits (-0.0 and a subnormal included;
    a stack holds no NaN), for a part of the image, all of it and none; float64 and non-contiguous
    images take np.take."""
    from photostereo.stack import ImageStack

    rng = np.random.default_rng(7)
    k = 5
    images = rng.uniform(-1.0, 2.0, (k,) + shape + (channels,)).astype(np.float32)
    images[0, 0, 0, 0], images[1, -1, -1, -1] = -0.0, np.float32(1e-40)
    mask = rng.uniform(size=shape) < fill
    mask[0, 0] = mask[-1, -1] = fill > 0  # both inside (unless the mask is empty)
    lights = sy.ring_lights(k)
    flags = np.zeros((k,) + shape, dtype=bool)
    for planes in (images, images.astype(np.float64), images[:, :, ::-1]):
        stack = ImageStack(np.asarray(planes), lights, np.ones((k, channels)), mask, flags, flags)
        reference = np.take(stack.images.reshape(k, -1, channels), np.flatnonzero(mask), axis=1)
        colour = masked_colour(stack)
        assert colour.dtype == reference.dtype and colour.shape == (k, int(mask.sum()), channels)
        assert colour.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(colour.view(np.uint8), reference.view(np.uint8))


@pytest.mark.parametrize("fill", [0.0, 0.4, 1.0])
def test_the_masked_flags_are_the_boolean_index_light_major(fill):
    """estimate_normals' flags of the masked pixels: the values of ``flags[:, mask]``, light-major
    (C-contiguous), for a part of the mask, all of it and none."""
    from photostereo.estimate import _masked_flags
    from photostereo.stack import ImageStack

    rng = np.random.default_rng(3)
    k, shape = 4, (7, 9)
    mask = rng.uniform(size=shape) < fill
    dark, saturated = rng.uniform(size=(k,) + shape) < 0.3, rng.uniform(size=(k,) + shape) < 0.2
    stack = ImageStack(np.full((k,) + shape + (1,), 0.5, np.float32), sy.ring_lights(k), np.ones((k, 1)), mask,
                       saturated, dark)
    for flags in (stack.valid_observations(), stack.saturated):
        masked = _masked_flags(stack, flags)
        assert masked.flags["C_CONTIGUOUS"] and masked.dtype == bool
        np.testing.assert_array_equal(masked, flags[:, mask])


# ------------------------------------------------------------------ the rough models' fast paths


def _positive_definite(rng, count, size):
    factors = rng.normal(size=(count, size, size + 3))
    return factors @ factors.transpose(0, 2, 1)


def test_the_damped_2x2_solve_is_lapacks():
    """The rough pixel stage's 2x2 damped systems are solved by elimination instead of
    ``np.linalg.solve``: the same steps to rounding, and a zero Hessian (albedo 0) takes a zero
    step, not a NaN (its 1e-300 floor squared would underflow in Cramer's rule)."""
    from photostereo.estimate import oren_nayar as on

    rng = np.random.default_rng(5)
    hessian, rhs = _positive_definite(rng, 500, 2), rng.normal(size=(500, 2))
    lam = 10.0 ** rng.uniform(-9, 3, 500)
    diag = np.diagonal(hessian, axis1=1, axis2=2)
    floor = np.maximum(1e-12 * diag.max(axis=1), 1e-300)
    damped = hessian + (lam[:, None] * diag + floor[:, None])[:, :, None] * np.eye(2)
    reference = np.linalg.solve(damped, rhs[..., None])[..., 0]
    step = on._damped_solve(hessian, rhs, lam)
    np.testing.assert_allclose(step, reference, rtol=1e-10, atol=1e-13 * np.abs(reference).max())
    assert np.all(on._damped_solve(np.zeros((3, 2, 2)), np.zeros((3, 2)), np.ones(3)) == 0.0)


def test_the_2x2_uncertainty_is_the_inverses_trace():
    """The normal's uncertainty of a 2x2 Hessian (albedo projected out) from the inverse's
    trace by elimination, against ``np.linalg.inv``; a zero Hessian's is NaN as before."""
    from photostereo.estimate import oren_nayar as on

    rng = np.random.default_rng(6)
    hessian = _positive_definite(rng, 400, 2)
    cost, counts = rng.uniform(0.01, 1.0, 400), np.full(400, 12)
    diag = np.diagonal(hessian, axis1=1, axis2=2)
    inverse = np.linalg.inv(hessian + 1e-12 * diag.max(axis=1)[:, None, None] * np.eye(2))
    reference = np.degrees(np.sqrt(cost / (12 - 3) * (inverse[:, 0, 0] + inverse[:, 1, 1])))
    eq = on._Equations(cost, hessian, np.zeros((400, 2)), np.ones(400))
    np.testing.assert_allclose(on._uncertainty_deg(eq, counts, 3), reference, rtol=1e-10)
    zero = on._Equations(np.zeros(1), np.zeros((1, 2, 2)), np.zeros((1, 2)), np.ones(1))
    assert np.isnan(on._uncertainty_deg(zero, np.full(1, 12), 3)[0])


@pytest.mark.parametrize("model", ["oren-nayar", "fujii", "lambertian"])  # the models linear in albedo
def test_the_tangent_kernel_is_the_general_one_with_the_albedo_projected(model):
    """``_equations`` at a fixed roughness with the albedo projected out runs the kernel that
    takes the tangent columns alone: the general kernel's cost, gradient and albedo bit for
    bit, its Hessian to the last bits (the general kernel's fast-math sums are not symmetric)."""
    from photostereo.estimate import _kernels, oren_nayar as on

    rng = np.random.default_rng(7)
    lights = sy.ring_lights(16, polar_deg=40.0)
    normals = rng.normal(size=(300, 3)) * [0.4, 0.4, 1.0]
    normals[:, 2] = np.abs(normals[:, 2])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    obs, used = rng.uniform(0.0, 0.8, (300, 16)), rng.uniform(size=(300, 16)) < 0.8
    obs[~used] = 0.0
    rough, albedo = rng.uniform(0.0, 0.6, 300), np.ones(300)
    tangent = on._equations(model, obs, used, lights, normals, albedo, rough, False, True)
    general = on._Equations(np.empty(300), np.empty((300, 2, 2)), np.empty((300, 2)), np.empty(300))
    _kernels.normal_equations(_kernels.MODEL_CODES[model], obs, used, lights, normals, albedo, rough, False, True,
                              False, general.cost, general.hessian, general.gradient, general.albedo)
    for name in ("cost", "gradient", "albedo"):
        np.testing.assert_array_equal(getattr(tangent, name), getattr(general, name))
    np.testing.assert_allclose(tangent.hessian, general.hessian, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("shape", [(96, 45200), (5, 1), (3, 2049), (0, 7)])
def test_the_compiled_observation_counts_are_numpys_sum(shape):
    from photostereo.estimate.observations import observation_counts

    flags = np.random.default_rng(8).uniform(size=shape) < 0.6
    counts = observation_counts(flags)
    assert counts.dtype == np.int64
    np.testing.assert_array_equal(counts, flags.sum(axis=0))
    np.testing.assert_array_equal(observation_counts(np.asfortranarray(flags)), flags.sum(axis=0))
    weights = np.where(flags, 0.5, 0.0)
    np.testing.assert_array_equal(observation_counts(weights), weights.sum(axis=0))


def test_the_noise_models_order_statistics_are_the_same_with_int32_tables():
    """Below 2^31 levels the radix tables are int32 (half the fresh memory): the same values
    and counts below as with int64 tables."""
    from photostereo import _noise_kernels

    rng = np.random.default_rng(9)
    level = np.concatenate((rng.uniform(0.001, 1.0, 200_000), np.full(30_000, 0.25)))
    rng.shuffle(level)
    ranks = np.unique(rng.integers(0, level.size, 40))
    size = 1 << _noise_kernels._RADIX_BITS
    wide = _noise_kernels._order_statistics(level, ranks, *(np.empty(size, np.int64) for _ in range(3)))
    narrow = _noise_kernels.order_statistics(level, ranks)
    for a, b in zip(wide, narrow):
        np.testing.assert_array_equal(a, b)
    ordered = np.sort(level)
    np.testing.assert_array_equal(narrow[0], ordered[ranks])
    np.testing.assert_array_equal(narrow[1], np.searchsorted(ordered, ordered[ranks], side="left"))


@pytest.mark.parametrize("model", ["oren-nayar", "oren-nayar-full", "fujii+specular"])
def test_the_channel_albedo_by_blocks_is_the_one_of_the_whole_shading(model, monkeypatch):
    """The rough models' per-channel albedo, its shading computed a block of pixels at a time,
    is bit for bit the albedo of the whole (K, P) shading at once."""
    import photostereo.estimate as est

    rng = np.random.default_rng(10)
    k, p = 12, 1000
    lights = sy.ring_lights(k, polar_deg=35.0)
    normals = rng.normal(size=(p, 3)) * [0.5, 0.5, 1.0]
    normals[:, 2] = np.abs(normals[:, 2])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals[::97] = np.nan
    colour = rng.uniform(0.0, 1.0, (k, p, 3)).astype(np.float32)
    used = rng.uniform(size=(k, p)) < 0.8
    rough = rng.uniform(0.0, 0.5, p)
    whole = est.channel_albedo(colour, est._unit_shading(model, normals, lights, rough), used)
    monkeypatch.setattr(est, "SHADING_BLOCK", 128)
    blocked = est._shaded_channel_albedo(colour, model, normals, lights, rough, used)
    np.testing.assert_array_equal(blocked, whole)
    np.testing.assert_array_equal(est._shaded_channel_albedo(colour, model, normals, lights, rough, None),
                                  est.channel_albedo(colour, est._unit_shading(model, normals, lights, rough), None))


def test_scratch_buffers_are_handed_out_once_at_a_time_and_only_in_their_thread():
    """photostereo.scratch: a buffer is reused only when nothing made from it is alive, only
    inside its scope and only by the thread that opened it; estimate_normals gives the same
    maps inside another scope as outside."""
    import contextvars
    import threading

    from photostereo.scratch import scratch_array, scratch_scope

    with scratch_scope():
        first = scratch_array("test", 100).reshape(10, 10)
        assert not np.shares_memory(first, scratch_array("test", 100))  # still alive: fresh
        address = first.ctypes.data
        del first
        again = scratch_array("test", 50)
        assert again.ctypes.data == address  # released: reused
        context = contextvars.copy_context()
        found = []
        worker = threading.Thread(target=lambda: found.append(context.run(scratch_array, "other", 10)))
        worker.start()
        worker.join()
        assert found[0].base is None  # another thread got fresh memory, not the scope's
        del again
    stack = sy.render(sy.sphere((24, 24)), sy.ring_lights(12, polar_deg=45.0), model="oren-nayar",
                      roughness=0.4, noise=0.002, seed=4).to_stack()
    plain = estimate_normals(stack, "oren-nayar")
    with scratch_scope():
        scoped = estimate_normals(stack, "oren-nayar")
        twice = estimate_normals(stack, "oren-nayar")
    for other in (scoped, twice):
        np.testing.assert_array_equal(other.normals, plain.normals)
        np.testing.assert_array_equal(other.albedo, plain.albedo)
