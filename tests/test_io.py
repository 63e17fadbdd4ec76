"""Loaders for every layout, real data included, and the safe writers."""

import io
import json
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from photostereo import synthetic as sy
from photostereo.errors import PhotostereoError
from photostereo.io import (
    atomic_directory, atomic_path, load_diligent, load_folder, load_stack, load_uw, read_image,
    read_light_directions, write_diligent,
)


def small_scene(bit_depth=16, channels=3):
    surf = sy.sphere((24, 20))
    lights = sy.ring_lights(6, 35.0)
    inten = np.linspace(0.5, 1.5, 6 * channels).reshape(6, channels)
    return sy.render(surf, lights, albedo=0.6, intensities=inten, bit_depth=bit_depth, channels=channels)


@pytest.mark.parametrize("bit_depth", [8, 16])
def test_diligent_round_trip_divides_intensities(tmp_path, bit_depth):
    scene = small_scene(bit_depth)
    write_diligent(tmp_path, scene.raw_images, scene.light_directions, scene.light_intensities,
                   scene.mask, np.nan_to_num(scene.normals))
    stack = load_diligent(tmp_path)
    assert stack.images.shape == (6, 24, 20, 3) and stack.images.dtype == np.float32
    assert stack.bit_depth == bit_depth
    assert np.array_equal(stack.mask, scene.mask)
    # With the intensities divided out, every channel sees the same shading.
    m = stack.mask & (stack.images[0, :, :, 0] > 0.2)
    ratio = stack.images[0, m, 2] / stack.images[0, m, 0]
    assert np.allclose(ratio, 1.0, atol=0.05 if bit_depth == 8 else 1e-3)
    assert np.allclose(stack.light_directions, scene.light_directions, atol=1e-7)
    assert stack.normals_gt is not None


def test_sixteen_bit_precision_is_kept(tmp_path):
    img = (np.arange(12 * 10 * 3, dtype=np.uint16).reshape(12, 10, 3) * 37 + 1).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "a.png"), img[:, :, ::-1])
    back = read_image(tmp_path / "a.png")
    assert back.dtype == np.uint16 and np.array_equal(back, img)


def _png_with_chunk(png: bytes, kind: bytes, data: bytes) -> bytes:
    """``png`` with an ancillary chunk inserted after its IHDR (8 signature + 25 bytes)."""
    chunk = struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return png[:33] + chunk + png[33:]


def _opencv_pixels(png: bytes) -> np.ndarray:
    """OpenCV's reading of a PNG as decode_image made it before imagecodecs: RGB order, alpha dropped."""
    flags = cv2.IMREAD_COLOR_RGB | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION
    grey = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    return grey[:, :, None] if grey.ndim == 2 else cv2.imdecode(np.frombuffer(png, np.uint8), flags)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [1, 3])
def test_pngs_decode_to_opencvs_pixels_through_imagecodecs(tmp_path, monkeypatch, dtype, channels):
    import imagecodecs

    calls = []
    decode = imagecodecs.png_decode
    monkeypatch.setattr(imagecodecs, "png_decode", lambda data: calls.append(1) or decode(data))
    rng = np.random.default_rng(channels)
    image = rng.integers(0, np.iinfo(dtype).max + 1, (9, 11, channels) if channels == 3 else (9, 11), dtype=dtype)
    png = cv2.imencode(".png", image)[1].tobytes()
    first = image.reshape(-1, channels)[0]
    variants = {  # chunks a decoder could apply: neither decoder does
        "plain": png,
        "gAMA": _png_with_chunk(png, b"gAMA", struct.pack(">I", 100000)),
        "sBIT": _png_with_chunk(png, b"sBIT", bytes([np.iinfo(dtype).bits - 4] * channels)),
        "tRNS": _png_with_chunk(png, b"tRNS", struct.pack(f">{channels}H", *(int(v) for v in first))),
    }
    for name, data in variants.items():
        (tmp_path / f"{name}.png").write_bytes(data)
        got = read_image(tmp_path / f"{name}.png")
        expected = _opencv_pixels(data)
        assert got.dtype == dtype and got.flags.c_contiguous and np.array_equal(got, expected), name
    assert len(calls) == len(variants)  # every one decoded by imagecodecs, none fell back


def test_a_png_imagecodecs_refuses_is_opencvs_to_judge(tmp_path, monkeypatch):
    import imagecodecs

    def refuse(data):
        raise imagecodecs.PngError("refused")

    image = np.arange(60, dtype=np.uint8).reshape(5, 4, 3)
    cv2.imwrite(str(tmp_path / "a.png"), image[:, :, ::-1])
    monkeypatch.setattr(imagecodecs, "png_decode", refuse)
    assert np.array_equal(read_image(tmp_path / "a.png"), image)  # OpenCV decoded it
    (tmp_path / "b.png").write_bytes((tmp_path / "a.png").read_bytes()[:45])
    with pytest.raises(PhotostereoError, match="b.png: cannot decode"):
        read_image(tmp_path / "b.png")


@pytest.mark.parametrize("compressed", [True, False])
def test_mat_files_read_through_zlib_ng_as_loadmat_reads_them(tmp_path, monkeypatch, compressed):
    import scipy.io

    from photostereo import io as ps_io

    rng = np.random.default_rng(3)
    normals = rng.normal(size=(13, 11, 3))
    variables = {"Normal_gt": normals, "other": rng.integers(0, 9, (4, 5)), "note": "x"}
    scipy.io.savemat(tmp_path / "n.mat", variables, do_compression=compressed)
    data = (tmp_path / "n.mat").read_bytes()
    inflated = ps_io._inflated_mat(data)
    assert (inflated is not None) == compressed  # an uncompressed element: loadmat reads the file itself
    if compressed:
        ours, theirs = scipy.io.loadmat(io.BytesIO(inflated)), scipy.io.loadmat(tmp_path / "n.mat")
        assert sorted(k for k in ours if not k.startswith("__")) == ["Normal_gt", "note", "other"]  # every element
        for key in ("Normal_gt", "other", "note"):
            assert ours[key].dtype == theirs[key].dtype and np.array_equal(ours[key], theirs[key])
    assert np.array_equal(ps_io.read_normals_mat(tmp_path / "n.mat"), normals.astype(np.float32))
    if compressed:  # a corrupt stream: loadmat's own error, in one line naming the file
        (tmp_path / "bad.mat").write_bytes(data[:200] + bytes(64) + data[264:])
        assert ps_io._inflated_mat((tmp_path / "bad.mat").read_bytes()) is None
        with pytest.raises(PhotostereoError, match="bad.mat: cannot read MATLAB file"):
            ps_io.read_normals_mat(tmp_path / "bad.mat")


def test_level_4_and_truncated_mat_files_are_left_to_loadmat(tmp_path):
    import scipy.io

    from photostereo import io as ps_io

    scipy.io.savemat(tmp_path / "v4.mat", {"a": np.ones((2, 3))}, format="4")
    assert ps_io._inflated_mat((tmp_path / "v4.mat").read_bytes()) is None
    scipy.io.savemat(tmp_path / "v5.mat", {"a": np.ones((2, 3))}, do_compression=True)
    data = (tmp_path / "v5.mat").read_bytes()
    assert ps_io._inflated_mat(data) is not None and ps_io._inflated_mat(data[:-3]) is None


def test_generic_folder_tga_json_and_grey(tmp_path):
    scene = small_scene(8, channels=1)
    for i, raw in enumerate(scene.raw_images):
        Image.fromarray(raw[:, :, 0]).save(tmp_path / f"img_{i:02d}.tga")
    Image.fromarray(np.where(scene.mask, 255, 0).astype(np.uint8)).save(tmp_path / "mask.tga")
    (tmp_path / "lights.json").write_text(json.dumps({"directions": scene.light_directions.tolist()}))
    stack = load_folder(tmp_path)
    assert stack.images.shape == (6, 24, 20, 1) and stack.bit_depth == 8
    assert np.array_equal(stack.mask, scene.mask)
    assert np.allclose(stack.images[:, :, :, 0] * 255, scene.raw_images[:, :, :, 0])


def test_generic_folder_csv_with_srgb(tmp_path):
    scene = small_scene(8, channels=3)
    for i, raw in enumerate(scene.raw_images):
        cv2.imwrite(str(tmp_path / f"{i:02d}.png"), raw[:, :, ::-1])
    np.savetxt(tmp_path / "lights.csv", scene.light_directions, delimiter=",")
    linear = load_folder(tmp_path)
    srgb = load_folder(tmp_path, srgb=True)
    v = linear.images[linear.images > 0.2]
    w = srgb.images[linear.images > 0.2]
    assert np.all(w < v)  # the sRGB curve lifts mid-tones; undoing it lowers them


def test_sixteen_bit_srgb_images_are_linearised(tmp_path):
    # an editor's 16-bit sRGB export: the curve undone, the values are the linear ones to 16-bit precision
    scene = small_scene(16, channels=3)
    linear = scene.raw_images.astype(np.float64) / 65535
    code = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    encoded = np.round(code * 65535).astype(np.uint16)
    for folder, images in (("linear", scene.raw_images), ("srgb", encoded)):
        (tmp_path / folder).mkdir()
        for i, raw in enumerate(images):
            cv2.imwrite(str(tmp_path / folder / f"{i:02d}.png"), raw[:, :, ::-1])
        np.savetxt(tmp_path / folder / "lights.csv", scene.light_directions, delimiter=",")
    expected, read_as_linear = load_folder(tmp_path / "linear"), load_folder(tmp_path / "srgb")
    got = load_folder(tmp_path / "srgb", srgb=True)
    assert got.bit_depth == 16
    assert np.abs(got.images - expected.images).max() < 2e-4
    assert np.abs(read_as_linear.images - expected.images).max() > 0.1


def _uw_ball(tmp_path):
    """``small_scene(8)`` as UW psmImages: ``psmImages/ball/ball.{i}.tga``, its mask and ``lights.txt``,
    and the listing ``psmImages/ball.txt`` of them. Returns the scene, the image lines and the listing."""
    scene = small_scene(8)
    obj = tmp_path / "psmImages" / "ball"
    obj.mkdir(parents=True)
    names = []
    for i, raw in enumerate(scene.raw_images):
        Image.fromarray(raw).save(obj / f"ball.{i}.tga")
        names.append(f"psmImages/ball/ball.{i}.tga")
    Image.fromarray(np.where(scene.mask, 255, 0).astype(np.uint8)).convert("RGB").save(obj / "ball.mask.tga")
    listing = tmp_path / "psmImages" / "ball.txt"
    listing.write_text("6\n" + "\n".join(names) + "\npsmImages/ball/ball.mask.tga\n")
    (tmp_path / "psmImages" / "lights.txt").write_text(
        "6\n" + "\n".join(" ".join(f"{v:.6f}" for v in row) for row in scene.light_directions) + "\n")
    return scene, names, listing


def test_uw_listing_relative_paths(tmp_path):
    scene, _, listing = _uw_ball(tmp_path)
    stack = load_stack(listing)
    assert stack.source["layout"] == "uw" and stack.num_lights == 6
    assert np.array_equal(stack.mask, scene.mask)


def test_uw_listing_whose_count_line_disagrees_with_its_lines(tmp_path):
    # The last image's line deleted, the count kept: the mask was read as the 6th image, under light 6, and
    # the stack had no mask; with one line too many, the 6th image was read as the mask.
    scene, names, listing = _uw_ball(tmp_path)
    listing.write_text("6\n" + "\n".join(names[:5]) + "\npsmImages/ball/ball.mask.tga\n")
    with pytest.raises(PhotostereoError, match=r"ball\.txt: image 6 of the 6 the count line says, "
                                               r"psmImages/ball/ball\.mask\.tga, is named as a mask"):
        load_stack(listing)
    listing.write_text("5\n" + "\n".join(names) + "\npsmImages/ball/ball.mask.tga\n")
    np.savetxt(tmp_path / "five.txt", scene.light_directions[:5])
    with pytest.raises(PhotostereoError, match=r"ball\.txt: 7 lines follow the count line, which says 5"):
        load_stack(listing, lights=tmp_path / "five.txt")
    listing.write_text("6\n" + "\n".join(names) + "\npsmImages/ball/ball.mask.tga\n")
    assert np.array_equal(load_stack(listing).mask, scene.mask)


def test_with_lights_checks_the_lights_as_the_loaders_do():
    # A ring 0.1 deg above the horizon (condition number 406; a lights file is refused above 100) was taken.
    stack = small_scene(16).to_stack()
    flat = stack.light_directions * [1.0, 1.0, 0.0] + [0.0, 0.0, 1e-3]
    flat /= np.linalg.norm(flat, axis=1, keepdims=True)
    with pytest.raises(PhotostereoError, match="light_directions: the light set is rank-deficient or nearly coplanar"):
        stack.with_lights(flat)
    with pytest.raises(PhotostereoError, match="light_intensities: intensity 1e-30 of light 1 is outside"):
        stack.with_lights(stack.light_directions, [1e-30, 1, 1, 1, 1, 1])
    # (K,) intensities, as from_arrays takes them: each light's, over its three channels.
    halved = stack.with_lights(stack.light_directions, np.full(6, 0.5))
    assert np.allclose(halved.images, stack.images * (stack.light_intensities / 0.5)[:, None, None, :], rtol=1e-6)


@pytest.mark.realdata
def test_real_diligent_ball_16bit(data):
    stack = load_stack(data / "DiLiGenT/pmsData/ballPNG")
    assert stack.images.shape == (96, 512, 612, 3)
    assert stack.bit_depth == 16
    assert int(stack.mask.sum()) == 15791
    assert stack.normals_gt.shape == (512, 612, 3)
    # The light intensities were divided out: blue was 1.5-1.9x red before.
    raw_ratio = stack.light_intensities[:, 2] / stack.light_intensities[:, 0]
    assert raw_ratio.min() > 1.4


EXPECTED_MASK = {"ballPNG": 15791, "catPNG": 45200, "pot1PNG": 57721, "bearPNG": 41512, "pot2PNG": 35278,
                 "buddhaPNG": 44864, "gobletPNG": 26193, "readingPNG": 27654, "cowPNG": 26421, "harvestPNG": 57342}


@pytest.mark.realdata
@pytest.mark.parametrize("name", sorted(EXPECTED_MASK))
def test_real_diligent_crops(data, name):
    stack = load_stack(data / "DiLiGenT/pmsData_crop" / name)
    assert stack.num_lights == 96 and stack.bit_depth == 8
    assert int(stack.mask.sum()) == EXPECTED_MASK[name]


@pytest.mark.realdata
def test_real_uw_gray_and_lights_y_up(data):
    listing = data / "UW_psmImages/psmImages/gray.txt"
    stack = load_uw(listing)
    assert stack.images.shape == (12, 340, 512, 3) and stack.bit_depth == 8
    first = read_light_directions(data / "UW_psmImages/psmImages/lights.txt")
    assert np.allclose(first[0], [0.403259, 0.480808, 0.778592], atol=1e-6)
    # Light 1 comes from the upper right (+x, +y): the sphere is brightest up and right.
    img = stack.grey()[0]
    rows, cols = np.nonzero(stack.mask)
    r0, c0 = rows.mean(), cols.mean()
    peak = np.unravel_index(np.argmax(np.where(stack.mask, img, 0)), img.shape)
    assert peak[0] < r0 and peak[1] > c0


def test_bad_inputs_name_the_file(tmp_path):
    scene = small_scene(16)
    write_diligent(tmp_path, scene.raw_images, scene.light_directions, scene.light_intensities, scene.mask)
    (tmp_path / "003.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(PhotostereoError, match="003.png: cannot decode"):
        load_diligent(tmp_path)
    with pytest.raises(PhotostereoError, match="nope: no such file"):
        load_stack(tmp_path / "nope")


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "x.npy"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_directory_refuses_non_empty_without_force(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(PhotostereoError, match="not empty"):
        with atomic_directory(out):
            pass
    with atomic_directory(out, force=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_the_white_level_is_a_sensors_full_scale_below_65535():
    from photostereo.io import white_level

    for bits in (10, 12, 14):
        assert white_level(2 ** bits - 1, np.uint16) == 2 ** bits - 1  # stored as they are
        assert white_level(65536 - 2 ** (16 - bits), np.uint16) == 65536 - 2 ** (16 - bits)  # shifted up
    for peak in (65535, 4000, 4093, 40000, 0, 127):  # full scale, unclipped, or too few bits
        assert white_level(peak, np.uint16) == 65535.0
    assert white_level(127, np.uint8) == 255.0 and white_level(0.5, np.float32) == 1.0


def test_contiguous_bits_neither_low_aligned_nor_in_the_top_bits_are_no_white_level():
    """32766 (0x7FFE) and 32764 (0x7FFC) have 14 and 13 contiguous set bits, but no sensor of b bits
    stores them: its full scale is 2^b - 1 or 65536 - 2^(16 - b). Taken for white levels, a random
    16-bit image whose largest value was one of them warned and lost its brightest observations."""
    from photostereo.io import white_level

    for peak in (32766, 32764, 0x3FF0, 0x0FF0, 0x7F80):  # contiguous runs ending neither at bit 0 nor at bit 15
        assert white_level(peak, np.uint16) == 65535.0
    for bits in (9, 15):  # the shortest and longest sensors both ways (8 bits low-aligned, 255, is dark)
        assert white_level(2 ** bits - 1, np.uint16) == 2 ** bits - 1
        assert white_level(65536 - 2 ** (16 - bits), np.uint16) == 65536 - 2 ** (16 - bits)
    assert white_level(65280, np.uint16) == 65280.0 and white_level(255, np.uint16) == 65535.0


def twelve_bit_folder(tmp_path, shift):
    """A 16-bit RGB scene re-quantised to a 12-bit sensor that clips (exposure x1.6), stored
    as it is (shift 0) or in the top bits (shift 4); its unclipped twin's normals."""
    scene = sy.render(sy.sphere((40, 40)), sy.cone_lights(12, 40), albedo=0.9, channels=3)
    folder = sy.write_scene(scene, tmp_path / f"scene{shift}")
    for path in sorted(folder.glob("[0-9]*.png")):
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64)
        twelve = np.clip(np.round(raw / 65535 * 4095 * 1.6), 0, 4095).astype(np.uint16)
        cv2.imwrite(str(path), twelve << shift)
    return folder, scene


@pytest.mark.parametrize("shift", [0, 4])
def test_a_twelve_bit_sensor_in_sixteen_bit_files_clips_at_its_own_full_scale(tmp_path, shift):
    from photostereo.estimate import estimate_normals
    from photostereo.evaluate import evaluate_normals
    from photostereo.io import PhotostereoWarning, convert_raw, find_stack_files, load_files

    folder, scene = twelve_bit_folder(tmp_path, shift)
    level = (4095 << shift) + 0.0
    with pytest.warns(PhotostereoWarning, match=f"top out at {level:g}"):
        stack = load_files(find_stack_files(folder))
    assert stack.source["white_level"] == level
    # the flags are raw_flags' at the white level, computed on the raw values
    raw = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED)[..., ::-1] for p in sorted(folder.glob("[0-9]*.png"))])
    _, saturated, _ = convert_raw(raw, stack.light_intensities[:, None, None, :], white=level)
    assert np.array_equal(stack.saturated, saturated) and 0.2 < saturated[:, stack.mask].mean() < 0.6
    assert not (stack.valid_observations() & saturated).any()
    estimate = estimate_normals(stack, "lambertian-robust")
    # clipped light read as light bent these normals by 9 deg; flagged, what is left is exact
    assert evaluate_normals(estimate.normals, scene.normals, scene.mask & estimate.valid)["mean"] < 0.05


def test_sixteen_bit_data_that_reach_full_scale_keep_it(tmp_path):
    from photostereo.io import find_stack_files, load_files

    scene = small_scene(16)
    folder = sy.write_scene(scene, tmp_path / "s")
    stack = load_files(find_stack_files(folder))
    assert "white_level" not in stack.source


def test_a_given_white_level_flags_what_reaches_it_and_a_bad_one_is_named(tmp_path):
    from photostereo.io import convert_raw, find_stack_files, load_files
    from photostereo.tiles import open_lazy_stack

    folder, _ = twelve_bit_folder(tmp_path, 0)
    raw = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED)[..., ::-1] for p in sorted(folder.glob("[0-9]*.png"))])
    files = find_stack_files(folder, white_level=4000)  # a black level of 95 taken off a 12-bit sensor's 4095
    stack, lazy = load_files(files), open_lazy_stack(files, tmp_path)
    _, saturated, _ = convert_raw(raw, stack.light_intensities[:, None, None, :], white=4000)
    assert np.array_equal(stack.saturated, saturated) and saturated.sum() > (raw.max(axis=-1) == 4095).sum()
    assert stack.source["white_level"] == 4000 and lazy.white == 4000
    assert np.array_equal(lazy.band(0, lazy.shape[0]).saturated, saturated)
    for level, message in ((70000, "16-bit, whose values run to 65535"), (100, "at or below the dark level"),
                           (float("nan"), "white_level")):
        with pytest.raises(PhotostereoError, match=message):
            load_files(find_stack_files(folder, white_level=level))


def test_a_given_white_level_of_srgb_images_flags_their_raw_values(tmp_path):
    from photostereo.io import convert_raw, find_stack_files, load_files

    scene = sy.render(sy.sphere((24, 24)), sy.cone_lights(8, 40), albedo=0.9, bit_depth=8, channels=3)
    folder = sy.write_scene(scene, tmp_path / "s")
    raw = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED)[..., ::-1] for p in sorted(folder.glob("[0-9]*.png"))])
    stack = load_files(find_stack_files(folder, srgb=True, white_level=200.5))  # raw 201 and up
    _, saturated, _ = convert_raw(raw, stack.light_intensities[:, None, None, :], srgb=True, white=201)
    assert np.array_equal(stack.saturated, saturated) and saturated.any()


def test_light_files_with_a_header_line_are_read_and_garbage_is_one_line(tmp_path):
    """A spreadsheet's CSV names its columns on its first line: that line is skipped when it holds no
    number and names as many columns as the table has; any other line that is not numbers is an
    error naming the file, in one line (a header line was refused as such before)."""
    from photostereo.io import read_light_intensities

    directions = tmp_path / "light_directions.csv"
    directions.write_text("x,y,z\n0,0,1\n0.6,0,0.8\n0,0.6,0.8\n")
    assert np.allclose(read_light_directions(directions), [[0, 0, 1], [0.6, 0, 0.8], [0, 0.6, 0.8]])
    intensities = tmp_path / "light_intensities.csv"
    intensities.write_text("r, g, b\n1, 1, 1\n0.5, 0.6, 0.7\n")
    assert read_light_intensities(intensities, 2).tolist() == [[1, 1, 1], [0.5, 0.6, 0.7]]
    for garbage in ("light x y z\n0 0 1\n0.6 0 0.8\n0 0.6 0.8\n", "x y z\n0 0 1\nzero 0 0.8\n0 0.6 0.8\n",
                    "x y z\nu v w\n0 0 1\n"):
        directions.write_text(garbage)
        with pytest.raises(PhotostereoError, match=r"^[^\n]*light_directions.csv: cannot parse light directions"
                                                   r" \([^\n]*\)$"):
            read_light_directions(directions)


def test_light_file_columns_named_in_another_order_are_read_by_their_names(tmp_path):
    # A header "b,g,r" or "z,y,x" was skipped and its columns read as r, g, b and x, y, z.
    from photostereo.io import read_light_intensities

    intensities = tmp_path / "light_intensities.csv"
    intensities.write_text("b,g,r\n0.7,0.6,0.5\n1,2,3\n")
    assert read_light_intensities(intensities, 2).tolist() == [[0.5, 0.6, 0.7], [3, 2, 1]]
    intensities.write_text("Blue Green Red\n0.7 0.6 0.5\n1 2 3\n")
    assert read_light_intensities(intensities, 2).tolist() == [[0.5, 0.6, 0.7], [3, 2, 1]]
    directions = tmp_path / "lights.csv"
    directions.write_text("lz,ly,lx\n1,0,0\n0.8,0,0.6\n0.8,0.6,0\n")
    assert np.allclose(read_light_directions(directions), [[0, 0, 1], [0.6, 0, 0.8], [0, 0.6, 0.8]])


@pytest.mark.parametrize("count", [6, 8])
def test_the_pairing_shows_the_first_and_last_images_with_their_lights(tmp_path, count):
    from photostereo.io import find_stack_files

    scene = sy.render(sy.sphere((8, 8)), sy.ring_lights(count, 35.0), bit_depth=8)
    files = find_stack_files(sy.write_scene(scene, tmp_path / "scene"))
    pairs = [[p.name, [round(float(v), 4) for v in light]] for p, light in zip(files.image_paths, files.light_directions)]
    shown = (pairs, []) if count <= 2 * 3 else (pairs[:3], pairs[-3:])  # PAIRING_SHOWN at each end
    assert files.source["pairing"] == {"count": count, "first": shown[0], "last": shown[1]}


def test_numbers_python_reads_loosely_are_refused_naming_the_file_line_and_token(tmp_path):
    # float("1_5") is 15 and int("1_2") is 12: a light at x = 1_5 was read as 15 (then normalised, a
    # light 86 degrees off the one meant), a UW count line "1_2" as 12, a JSON string "0.5" as 0.5.
    from photostereo.calibration.files import read_camera
    from photostereo.io import read_light_intensities, read_uw_listing

    directions = tmp_path / "lights.txt"
    directions.write_text("0 0 1\n1_5 0 0.8\n0 0.6 0.8\n")
    with pytest.raises(PhotostereoError, match=r"^[^\n]*lights\.txt: cannot parse light directions "
                                               r"\(line 2: '1_5' is not a number\)$"):
        read_light_directions(directions)
    directions.write_text("# comment\n3\n0 0 1\n0.6 0 0.8\n0 \uff10.6 0.8\n")  # a full-width zero
    with pytest.raises(PhotostereoError, match=r"lights\.txt: cannot parse light directions \(line 5: '\uff10.6'"):
        read_light_directions(directions)
    intensities = tmp_path / "light_intensities.csv"
    intensities.write_text("1,1,1\n0.5,0_6,0.7\n")
    with pytest.raises(PhotostereoError, match=r"light_intensities\.csv: cannot parse light intensities "
                                               r"\(line 2: '0_6' is not a number\)"):
        read_light_intensities(intensities, 2)
    as_json = tmp_path / "lights.json"
    as_json.write_text(json.dumps({"directions": [[0, 0, 1], [0.6, 0, "0.8"], [0, 0.6, 0.8]]}))
    with pytest.raises(PhotostereoError, match=r"lights\.json: cannot parse light directions "
                                               r"\(directions\[1\]\[2\]: '0.8' is not a number\)"):
        read_light_directions(as_json)
    as_json.write_text(json.dumps([[0, 0, 1], [True, 0, 0.8], [0, 0.6, 0.8]]))
    with pytest.raises(PhotostereoError, match=r"lights\.json: cannot parse light directions \(\[1\]\[0\]: True"):
        read_light_directions(as_json)
    listing = tmp_path / "psm" / "ball.txt"
    listing.parent.mkdir()
    listing.write_text("1_2\n" + "".join(f"ball/{i}.png\n" for i in range(12)))
    with pytest.raises(PhotostereoError, match=r"ball\.txt: first line must be the image count, not '1_2'"):
        read_uw_listing(listing)
    camera = tmp_path / "K.txt"
    camera.write_text("5_00 0 320\n0 500 240\n0 0 1\n")
    with pytest.raises(PhotostereoError, match=r"K\.txt: cannot parse the camera matrix \(line 1: '5_00' is not"):
        read_camera(camera)
    # What they are meant to read still reads: signs, exponents, a point at either end, a count line.
    directions.write_text("3\n+0 -0. 1e0\n.6 0 8E-1\n0 0.6 0.8\n")
    assert np.allclose(read_light_directions(directions), [[0, 0, 1], [0.6, 0, 0.8], [0, 0.6, 0.8]])


def _folder_with_json_lights(tmp_path, scene, intensities):
    """``scene``'s images as ``img_{i}.png`` and a ``lights.json`` with its directions and ``intensities``."""
    folder = tmp_path / "json_lights"
    folder.mkdir()
    for i, raw in enumerate(scene.raw_images):
        cv2.imwrite(str(folder / f"img_{i}.png"), raw[:, :, ::-1])
    lights = {"directions": scene.light_directions.tolist()}
    if intensities is not None:
        lights["intensities"] = np.asarray(intensities).tolist()
    (folder / "lights.json").write_text(json.dumps(lights))
    return folder


def test_a_lights_jsons_intensities_are_divided_out_and_a_disagreeing_file_is_refused(tmp_path):
    # {"directions": ..., "intensities": ...} was read for its directions only: the intensities (0.5 to 1.5)
    # were left in the images, and the albedo came out 0.5 to 1.5 times what it is, unless the same file
    # was also given as --intensities.
    from photostereo.io import find_stack_files

    scene = small_scene(16)
    folder = _folder_with_json_lights(tmp_path, scene, scene.light_intensities)
    stack = load_folder(folder)
    assert np.allclose(stack.light_intensities, scene.light_intensities)
    assert stack.source["light_intensities"] == str(folder / "lights.json")
    same = load_folder(folder, intensities=folder / "lights.json")
    assert np.array_equal(same.images, stack.images)
    # Intensities given besides: the same values are fine, others are refused naming both files.
    np.savetxt(tmp_path / "same.txt", scene.light_intensities)
    assert np.array_equal(load_folder(folder, intensities=tmp_path / "same.txt").images, stack.images)
    np.savetxt(tmp_path / "other.txt", scene.light_intensities * [[1.0, 1.0, 2.0]])
    with pytest.raises(PhotostereoError, match=r"^[^\n]*lights\.json: its intensities differ from those of "
                                               r"[^\n]*other\.txt \(light 1: "):
        find_stack_files(folder, intensities=tmp_path / "other.txt")
    # Found beside it in the folder, they are the stack's own too: the same check.
    np.savetxt(folder / "light_intensities.txt", scene.light_intensities * 2)
    with pytest.raises(PhotostereoError, match=r"lights\.json: its intensities differ from those of "
                                               r"[^\n]*light_intensities\.txt"):
        find_stack_files(folder)
    # Given with --lights, they replace the stack's own, as a calibration folder's do.
    diligent = tmp_path / "diligent"
    write_diligent(diligent, scene.raw_images, scene.light_directions, np.ones((6, 3)), scene.mask)
    replaced = load_stack(diligent, lights=folder / "lights.json")
    assert np.allclose(replaced.light_intensities, scene.light_intensities)
    assert np.allclose(replaced.images, stack.images, rtol=1e-6)
    # An intensities file that is a JSON of directions alone was read as intensities.
    (tmp_path / "directions.json").write_text(json.dumps({"directions": scene.light_directions.tolist()}))
    with pytest.raises(PhotostereoError, match=r"directions\.json: cannot parse light intensities \(no "
                                               r"'intensities' key; keys: directions\)"):
        load_folder(folder, intensities=tmp_path / "directions.json")
