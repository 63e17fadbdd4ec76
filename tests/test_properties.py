"""Property-based tests (hypothesis) of the loaders and solvers.

Random valid scenes must reproduce their ground truth; random corruptions of a
valid stack on disk must be rejected with a one-line error naming the right file.
"""

import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from photostereo.errors import PhotostereoError
from photostereo.estimate import estimate_normals, fit_lambertian, fit_lambertian_robust
from photostereo.io import (
    MAX_LIGHT_CONDITION,
    PhotostereoWarning,
    build_stack,
    load_stack,
    read_image,
    read_light_directions,
    write_diligent,
    write_image,
)
from photostereo.tiles import estimate_in_tiles, format_bytes, parse_memory

FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def cone_directions(rng, count, max_polar_deg):
    """Unit vectors within ``max_polar_deg`` of +z (uniform in solid angle)."""
    cos_max = np.cos(np.radians(max_polar_deg))
    z = rng.uniform(cos_max, 1.0, count)
    phi = rng.uniform(0, 2 * np.pi, count)
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def well_conditioned_lights(rng, count):
    while True:
        lights = cone_directions(rng, count, 55.0)
        if np.linalg.cond(lights) < 10:
            return lights


# ------------------------------------------------------------------- solvers


@FAST
@given(seed=st.integers(0, 2**32 - 1), lights=st.integers(3, 24), pixels=st.integers(1, 300))
def test_lambertian_reproduces_random_scenes(seed, lights, pixels):
    rng = np.random.default_rng(seed)
    light_dirs = well_conditioned_lights(rng, lights)
    # Normals within 30 deg and lights within 55 deg of the view: every pixel is lit by every light.
    normals = cone_directions(rng, pixels, 30.0)
    albedo = rng.uniform(0.05, 1.0, pixels)
    observed = albedo * (light_dirs @ normals.T)
    for fit in (fit_lambertian(observed, light_dirs),
                fit_lambertian_robust(observed, light_dirs, np.ones(observed.shape, bool))):
        assert fit.valid.all()
        tol = 1e-9 if fit.normals.dtype == np.float64 else 1e-4  # the plain baseline runs in float32
        assert np.allclose(fit.normals, normals, atol=tol)
        assert np.allclose(fit.albedo, albedo, rtol=tol)
        assert np.all(fit.residual < tol)


@FAST
@given(seed=st.integers(0, 2**32 - 1), lights=st.integers(4, 16), keep=st.integers(0, 2))
def test_pixels_with_fewer_than_three_usable_lights_are_invalid_never_nan_in_silence(seed, lights, keep):
    rng = np.random.default_rng(seed)
    light_dirs = well_conditioned_lights(rng, lights)
    normals = cone_directions(rng, 50, 30.0)
    observed = 0.5 * (light_dirs @ normals.T)
    usable = np.ones(observed.shape, bool)
    starved = rng.random(50) < 0.3
    for p in np.flatnonzero(starved):
        usable[rng.permutation(lights)[keep:], p] = False
    fit = fit_lambertian_robust(observed, light_dirs, usable)
    assert not fit.valid[starved].any() and fit.valid[~starved].all()
    assert np.isnan(fit.normals[~fit.valid]).all() and np.isfinite(fit.normals[fit.valid]).all()
    assert np.allclose(fit.normals[fit.valid], normals[fit.valid], atol=1e-9)


@FAST
@given(seed=st.integers(0, 2**32 - 1), lights=st.integers(3, 12), height=st.integers(1, 14),
       width=st.integers(1, 9), channels=st.sampled_from([1, 3]), depth=st.sampled_from([np.uint8, np.uint16]),
       rows=st.integers(1, 15))
def test_stacks_built_from_random_raw_images_estimate_the_same_in_bands(seed, lights, height, width, channels,
                                                                        depth, rows):
    rng = np.random.default_rng(seed)
    scale = np.iinfo(depth).max
    raw = rng.integers(scale // 8, scale // 2, (lights, height, width, channels)).astype(depth)
    intensities = rng.uniform(0.5, 2.0, (lights, channels))
    stack = build_stack(list(raw), well_conditioned_lights(rng, lights), intensities)
    assert np.array_equal(stack.images, (raw.astype(np.float32) / np.float32(scale))
                          / intensities.astype(np.float32)[:, None, None, :])
    whole = estimate_normals(stack, "lambertian-robust")
    banded = estimate_in_tiles(stack, "lambertian-robust", rows=rows)
    assert np.array_equal(banded.valid, whole.valid)
    assert np.allclose(banded.normals, whole.normals, atol=1e-6, equal_nan=True)


# ------------------------------------------------------------------- loaders


@FAST
@given(seed=st.integers(0, 2**32 - 1), height=st.integers(1, 40), width=st.integers(1, 40),
       channels=st.sampled_from([1, 3]), depth=st.sampled_from([np.uint8, np.uint16]),
       suffix=st.sampled_from([".png", ".tif"]))
def test_images_round_trip_exactly(seed, height, width, channels, depth, suffix):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, np.iinfo(depth).max, (height, width, channels), endpoint=True).astype(depth)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"x{suffix}"
        write_image(path, image if channels == 3 else image[:, :, 0])
        back = read_image(path)
    assert back.dtype == depth and np.array_equal(back, image)


@FAST
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(3, 40), stretch=st.floats(0.2, 5.0))
def test_light_files_round_trip_and_non_unit_vectors_are_normalised_with_a_warning(seed, count, stretch):
    rng = np.random.default_rng(seed)
    lights = well_conditioned_lights(rng, count)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "lights.txt"
        np.savetxt(path, lights * stretch, fmt="%.12f")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            back = read_light_directions(path)
    assert np.allclose(back, lights, atol=1e-9)
    normalised = [w for w in caught if issubclass(w.category, PhotostereoWarning)]
    assert len(normalised) == (1 if abs(stretch - 1) > 1e-3 else 0)


@FAST
@given(number=st.floats(0.5, 1000.0), unit=st.sampled_from(["M", "MiB", "G", "gb", "GiB", "T"]))
def test_memory_sizes_parse_back(number, unit):
    size = parse_memory(f"{number:.3f}{unit}")
    back = parse_memory(format_bytes(size).replace(" ", ""))  # one decimal kept: within 5%
    assert size > 0 and abs(back - size) <= 0.05 * size


# --------------------------------------------------------------- corruptions

K, SHAPE = 6, (12, 10)


def write_valid_stack(folder: Path, rng) -> None:
    lights = well_conditioned_lights(rng, K)
    raw = rng.integers(8000, 40000, (K,) + SHAPE + (3,)).astype(np.uint16)
    mask = np.ones(SHAPE, bool)
    write_diligent(folder, raw, lights, np.ones((K, 3)), mask)


def corrupt(folder: Path, kind: str, index: int, fraction: float, rng) -> str:
    """Spoil the stack one way; return the file name the error must name."""
    image = folder / f"{index + 1:03d}.png"
    lights = np.loadtxt(folder / "light_directions.txt")
    if kind == "truncate":
        data = image.read_bytes()
        image.write_bytes(data[: int(len(data) * fraction)])
    elif kind == "scribble":
        data = bytearray(image.read_bytes())
        start = 40 + int((len(data) - 60) * fraction)  # inside the compressed pixel data
        data[start : start + 4] = bytes((b ^ 0xFF) for b in data[start : start + 4])
        image.write_bytes(bytes(data))
    elif kind == "delete":
        image.unlink()
    elif kind == "resize":
        cv2.imwrite(str(image), np.zeros((SHAPE[0] + 1 + int(fraction * 5), SHAPE[1], 3), np.uint16))
    elif kind == "eight_bit":
        cv2.imwrite(str(image), np.full(SHAPE + (3,), 100, np.uint8))
    elif kind == "grey":
        cv2.imwrite(str(image), np.full(SHAPE, 20000, np.uint16))
    elif kind == "drop_light":
        np.savetxt(folder / "light_directions.txt", np.delete(lights, index, axis=0))
        return "light_directions.txt"
    elif kind == "below_horizon":
        lights[index, 2] = -fraction
        np.savetxt(folder / "light_directions.txt", lights)
        return "light_directions.txt"
    elif kind == "nan_light":
        lights[index, int(fraction * 2.99)] = np.nan
        np.savetxt(folder / "light_directions.txt", lights)
        return "light_directions.txt"
    elif kind == "coplanar":
        lights[:, 1] = fraction * 1e-4  # all lights in (nearly) one plane through the view axis
        np.savetxt(folder / "light_directions.txt", lights)
        return "light_directions.txt"
    elif kind == "mask_size":
        write_image(folder / "mask.png", np.full((SHAPE[0], SHAPE[1] + 1 + int(fraction * 5)), 255, np.uint8))
        return "mask.png"
    elif kind == "dark":
        for i in range(K):
            cv2.imwrite(str(folder / f"{i + 1:03d}.png"), np.full(SHAPE + (3,), int(fraction * 200), np.uint16))
        return folder.name
    return image.name


CORRUPTIONS = ["truncate", "scribble", "delete", "resize", "eight_bit", "grey", "drop_light", "below_horizon",
               "nan_light", "coplanar", "mask_size", "dark"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(CORRUPTIONS), index=st.integers(0, K - 1),
       fraction=st.floats(0.05, 0.95))
def test_random_corruptions_are_rejected_naming_the_file(seed, kind, index, fraction):
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "stack"
        write_valid_stack(folder, rng)
        load_stack(folder)  # valid before
        culprit = corrupt(folder, kind, index, fraction, rng)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", PhotostereoWarning)
                load_stack(folder)
        except PhotostereoError as exc:
            message = str(exc)
        else:
            raise AssertionError(f"{kind} at {index} ({fraction:.2f}) was accepted")
    assert "\n" not in message and culprit in message, message
    if kind == "coplanar":
        assert "condition number" in message and float(message.split("condition number ")[1].split(",")[0]) > \
            MAX_LIGHT_CONDITION
