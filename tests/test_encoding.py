"""What image headers say of their tone encoding, and the loaders' warnings when it contradicts the reading."""

import struct
import warnings
import zlib

import numpy as np
import pytest
from PIL import Image

from photostereo import synthetic as sy
from photostereo.calibration.files import read_sphere_images
from photostereo.encoding import DISPLAY, LINEAR, tone_encoding, warn_tone_encoding
from photostereo.errors import PhotostereoWarning
from photostereo.estimate import estimate_normals
from photostereo.evaluate import evaluate_normals
from photostereo.io import find_stack_files, load_stack, srgb_to_linear
from photostereo.tiles import open_lazy_stack


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def with_chunk(path, kind: bytes, data: bytes) -> None:
    """Insert a chunk right after a PNG's IHDR (where sRGB, gAMA and iCCP go)."""
    raw = path.read_bytes()
    at = 8 + 8 + struct.unpack(">I", raw[8:12])[0] + 4
    path.write_bytes(raw[:at] + png_chunk(kind, data) + raw[at:])


def icc_profile(curve, tags=(b"rTRC", b"gTRC", b"bTRC")) -> bytes:
    """A minimal ICC profile: the 128-byte header, a tag table, and one tone curve shared by ``tags``
    (or ``curve``, a dict, gives each tag its own)."""
    curves = curve if isinstance(curve, dict) else dict.fromkeys(tags, curve)
    offset, entries, data = 128 + 4 + 12 * len(curves), [], b""
    for tag, element in curves.items():
        entries.append(struct.pack(">4sII", tag, offset + len(data), len(element)))
        data += element
    body = struct.pack(">I", len(curves)) + b"".join(entries) + data
    return struct.pack(">I", 128 + len(body)) + b"\x00" * 124 + body


def curv(values=()) -> bytes:
    return b"curv" + b"\x00" * 4 + struct.pack(">I", len(values)) + b"".join(struct.pack(">H", v) for v in values)


def para(function: int, *params: float) -> bytes:
    return (b"para" + b"\x00" * 4 + struct.pack(">HH", function, 0)
            + b"".join(struct.pack(">i", round(p * 65536)) for p in params))


SRGB_PARA = para(3, 2.4, 1 / 1.055, 0.055 / 1.055, 1 / 12.92, 0.04045)
SRGB_TABLE = curv([round(65535 * float(v)) for v in srgb_to_linear(np.linspace(0.0, 1.0, 1024))])


def grey_png(path, **save) -> None:
    Image.fromarray(np.full((4, 5), 100, np.uint8)).save(path, **save)


@pytest.mark.parametrize("kind, data, expected", [
    (b"sRGB", b"\x00", (DISPLAY, "an sRGB chunk")),
    (b"gAMA", struct.pack(">I", 45455), (DISPLAY, "gamma 0.45455 (gAMA chunk)")),
    (b"gAMA", struct.pack(">I", 100000), (LINEAR, "gamma 1 (gAMA chunk)")),
])
def test_png_chunks(tmp_path, kind, data, expected):
    path = tmp_path / "a.png"
    grey_png(path)
    assert tone_encoding(path) is None
    with_chunk(path, kind, data)
    assert tone_encoding(path) == expected


@pytest.mark.parametrize("curve, word", [
    (curv(), LINEAR), (curv([256]), LINEAR), (curv([563]), DISPLAY),  # gamma 1 twice, then 2.2 (u8.8)
    (para(0, 1.0), LINEAR), (para(0, 1.8), DISPLAY), (SRGB_PARA, DISPLAY), (SRGB_TABLE, DISPLAY),
    (curv([0, 65535]), LINEAR),
])
def test_icc_tone_curves_in_png_and_tiff(tmp_path, curve, word):
    profile = icc_profile(curve)
    grey_png(tmp_path / "a.png", icc_profile=profile)
    Image.fromarray(np.full((4, 5), 1000, np.uint16)).save(tmp_path / "a.tif", icc_profile=profile)
    for name in ("a.png", "a.tif"):
        found = tone_encoding(tmp_path / name)
        assert found is not None and found[0] == word, name


def test_srgb_curves_map_half_where_srgb_does(tmp_path):
    grey_png(tmp_path / "p.png", icc_profile=icc_profile(SRGB_PARA))
    grey_png(tmp_path / "t.png", icc_profile=icc_profile(SRGB_TABLE))
    half = float(srgb_to_linear(np.array([0.5]))[0])  # 0.214
    for name in ("p.png", "t.png"):
        word, what = tone_encoding(tmp_path / name)
        assert what == f"an ICC profile whose tone curve maps 0.5 to {half:.2f}"


def test_grey_curve_decides_before_colour_and_a_lut_profile_says_nothing(tmp_path):
    both = icc_profile({b"rTRC": SRGB_PARA, b"kTRC": curv()})
    grey_png(tmp_path / "k.png", icc_profile=both)
    assert tone_encoding(tmp_path / "k.png")[0] == LINEAR
    grey_png(tmp_path / "lut.png", icc_profile=icc_profile(b"mft2" + b"\x00" * 60, (b"A2B0",)))
    assert tone_encoding(tmp_path / "lut.png") is None


def test_jpeg_exif_colour_space(tmp_path):
    image = Image.fromarray(np.full((4, 5, 3), 100, np.uint8))
    image.save(tmp_path / "plain.jpg")
    assert tone_encoding(tmp_path / "plain.jpg") is None
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA001] = 1
    image.save(tmp_path / "camera.jpg", exif=exif.tobytes())
    assert tone_encoding(tmp_path / "camera.jpg") == (DISPLAY, "EXIF colour space sRGB")
    exif.get_ifd(0x8769)[0xA001] = 0xFFFF  # uncalibrated: says nothing of the curve
    image.save(tmp_path / "other.jpg", exif=exif.tobytes())
    assert tone_encoding(tmp_path / "other.jpg") is None


def test_unreadable_or_other_files_say_nothing(tmp_path):
    (tmp_path / "cut.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    (tmp_path / "noise.jpg").write_bytes(b"not a jpeg")
    (tmp_path / "a.bmp").write_bytes(b"BM")
    for name in ("cut.png", "noise.jpg", "a.bmp", "missing.png"):
        assert tone_encoding(tmp_path / name) is None


def caught_warnings(function):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = function()
    return result, [str(w.message) for w in caught if issubclass(w.category, PhotostereoWarning)]


def srgb_stack(tmp_path, chunk=(b"sRGB", b"\x00")):
    """A Lambertian sphere's 8-bit images, sRGB-encoded, in the DiLiGenT layout, each PNG saying so."""
    scene = sy.render(sy.sphere((32, 32)), sy.grid_lights(4, 3), albedo=0.7, bit_depth=16)
    encoded = [np.round(255 * np.clip(raw / 65535.0, 0, 1) ** (1 / 2.2)).astype(np.uint8)
               for raw in scene.raw_images]
    folder = sy.write_scene(scene, tmp_path / "srgb")
    names = (folder / "filenames.txt").read_text().split()
    import cv2

    for name, image in zip(names, encoded):
        cv2.imwrite(str(folder / name), image[..., ::-1])
        if chunk is not None:
            with_chunk(folder / name, *chunk)
    return folder, scene


def test_load_stack_warns_of_display_encoded_images_once(tmp_path):
    folder, scene = srgb_stack(tmp_path)
    stack, messages = caught_warnings(lambda: load_stack(folder))
    first = folder / (folder / "filenames.txt").read_text().split()[0]
    assert messages == [m for m in messages if m.startswith(f"{first}: its header declares a display tone curve")]
    assert len(messages) == 1 and "give --srgb (srgb=True)" in messages[0]
    # what the warning is about: read as linear, the normals are degrees off; linearised, they are not
    truth = stack.normals_gt if stack.normals_gt is not None else np.nan_to_num(scene.normals)
    as_linear = evaluate_normals(estimate_normals(stack, "lambertian").normals, truth, stack.mask)["mean"]
    linearised, messages = caught_warnings(lambda: load_stack(folder, srgb=True))
    assert messages == []
    fixed = evaluate_normals(estimate_normals(linearised, "lambertian").normals, truth, stack.mask)["mean"]
    assert as_linear > 5.0 and fixed < as_linear / 5


def test_linear_images_linearised_again_are_warned(tmp_path):
    folder, _ = srgb_stack(tmp_path, chunk=(b"gAMA", struct.pack(">I", 100000)))
    _, messages = caught_warnings(lambda: load_stack(folder, srgb=True))
    assert len(messages) == 1 and "declares linear values (gamma 1 (gAMA chunk))" in messages[0]
    _, messages = caught_warnings(lambda: load_stack(folder))
    assert messages == []


def test_sixteen_bit_display_images_are_told_of_srgb_and_float_ones_that_it_does_not_serve(tmp_path):
    scene = sy.render(sy.sphere((16, 16)), sy.ring_lights(6), bit_depth=16)
    folder = sy.write_scene(scene, tmp_path / "s16")
    for name in (folder / "filenames.txt").read_text().split():
        with_chunk(folder / name, b"sRGB", b"\x00")
    _, messages = caught_warnings(lambda: load_stack(folder))
    assert len(messages) == 1 and "give --srgb (srgb=True)" in messages[0]
    _, messages = caught_warnings(lambda: load_stack(folder, srgb=True))
    assert messages == []
    Image.fromarray(np.full((4, 5), 0.5, np.float32)).save(tmp_path / "f.tif", icc_profile=icc_profile(SRGB_PARA))
    _, messages = caught_warnings(lambda: warn_tone_encoding(tmp_path / "f.tif", srgb=False))
    assert len(messages) == 1 and "--srgb linearises 8- and 16-bit images only" in messages[0]


def test_banded_loader_and_calibration_warn_too(tmp_path):
    folder, _ = srgb_stack(tmp_path)
    _, messages = caught_warnings(lambda: open_lazy_stack(find_stack_files(folder), tmp_path))
    assert len(messages) == 1 and "display tone curve (an sRGB chunk)" in messages[0]
    sphere = tmp_path / "sphere"
    sphere.mkdir()
    for k in range(3):
        grey_png(sphere / f"chrome_{k}.png")
    with_chunk(sphere / "chrome_0.png", b"gAMA", struct.pack(">I", 45455))
    _, messages = caught_warnings(lambda: read_sphere_images(sphere))
    assert len(messages) == 1 and "gamma 0.45455 (gAMA chunk)" in messages[0]
    _, messages = caught_warnings(lambda: read_sphere_images(sphere, srgb=True))
    assert messages == []


def test_warn_tone_encoding_is_silent_on_files_that_say_nothing(tmp_path):
    grey_png(tmp_path / "a.png")
    _, messages = caught_warnings(lambda: (warn_tone_encoding(tmp_path / "a.png", False),
                                           warn_tone_encoding(tmp_path / "a.png", True)))
    assert messages == []


def test_real_stacks_say_nothing_of_their_encoding(data):
    for folder in (data / "DiLiGenT" / "pmsData" / "ballPNG", data / "DiLiGenT" / "pmsData_crop" / "catPNG"):
        first = folder / (folder / "filenames.txt").read_text().split()[0]
        assert tone_encoding(first) is None
