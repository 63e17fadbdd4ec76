"""The fast everyday paths (issue #20) against slow references kept here: loading
converted in the decode threads, and the plain Lambertian baseline."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from photostereo import io as ps_io
from photostereo import synthetic as sy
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
    convert = ps_io.convert_raw

    def recording(*args, **kwargs):
        converting.append(threading.current_thread() is threading.main_thread())
        return convert(*args, **kwargs)

    monkeypatch.setattr(ps_io, "convert_raw", recording)
    load_stack(tmp_path)
    # The first image fixes the stack's layout (converted by the caller); the other 11 as they arrive.
    assert len(converting) == 12 and sum(converting) == 1


@pytest.mark.realdata
def test_ball_16bit_loads_bit_identical(data):
    stack = load_stack(data / "DiLiGenT/pmsData/ballPNG")
    assert stack.bit_depth == 16 and stack.images.shape == (96, 512, 612, 3)
    _assert_bit_identical(stack, frames=[0, 1, 50, 95])  # a few frames keep the test short
