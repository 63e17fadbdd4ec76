"""Light calibration: sphere circles, chrome highlights, matte intensities, the calibrate command."""

from __future__ import annotations

import functools
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibration_scenes import (  # noqa: E402
    angular_errors_deg, random_lights, render_chrome, render_chrome_perspective, render_matte,
    render_matte_perspective, to_float,
)
from conftest import data_root  # noqa: E402

from photostereo.calibration import (  # noqa: E402
    HighlightOptions, Sphere, calibrate, chrome_directions, find_highlight, find_sphere, fit_circle,
    fit_circle_robust, fit_focal_length, fit_matte, mirror_directions, sphere_from_mask, sphere_normals,
)
from photostereo.calibration.sphere import check_camera, pixel_rays, sphere_centre_in_camera  # noqa: E402
from photostereo.cli.main import main  # noqa: E402
from photostereo.calibration.matte import MAX_MATTE_RESIDUAL  # noqa: E402
from photostereo.errors import PhotostereoError, PhotostereoWarning  # noqa: E402
from photostereo.io import (  # noqa: E402
    find_stack_files, load_stack, read_image, read_light_directions, read_light_intensities, write_image,
)

LIGHTS = random_lights(12, seed=5)


def disk_coverage(shape, centre, radius, supersample=4):
    """(H, W) float64: the fraction of each pixel inside a circle."""
    h, w = shape
    off = (np.arange(supersample) + 0.5) / supersample - 0.5
    rows = (np.arange(h)[:, None] + off).ravel()
    cols = (np.arange(w)[:, None] + off).ravel()
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    inside = (rr - centre[0]) ** 2 + (cc - centre[1]) ** 2 < radius**2
    return inside.reshape(h, supersample, w, supersample).mean(axis=(1, 3))


def make_sphere(centre, radius):
    return Sphere(centre=np.asarray(centre, float), radius=float(radius), residual=0.0,
                  num_edge_points=0, num_outliers=0, method="given")


# ---------------------------------------------------------------------- circles


def circle_reference(points):
    """Slow reference: geometric circle fit by a general-purpose optimiser."""
    from scipy.optimize import least_squares

    start = np.r_[points.mean(axis=0), np.linalg.norm(points - points.mean(axis=0), axis=1).mean()]
    fit = least_squares(lambda p: np.linalg.norm(points - p[:2], axis=1) - p[2], start, xtol=1e-14, ftol=1e-14)
    return fit.x[:2], fit.x[2]


def test_fit_circle_exact_on_a_short_arc():
    angles = np.linspace(0.3, 1.2, 30)
    points = np.column_stack([40 + 25 * np.sin(angles), -7 + 25 * np.cos(angles)])
    centre, radius = fit_circle(points)
    assert np.allclose(centre, [40, -7], atol=1e-8) and abs(radius - 25) < 1e-8


def test_fit_circle_agrees_with_reference_optimiser_and_is_stationary():
    rng = np.random.default_rng(1)
    angles = rng.uniform(0, 2 * np.pi, 200)
    points = np.column_stack([10 + 30 * np.sin(angles), 20 + 30 * np.cos(angles)]) + rng.normal(0, 0.5, (200, 2))
    centre, radius = fit_circle(points)
    ref_centre, ref_radius = circle_reference(points)
    assert np.allclose(centre, ref_centre, atol=1e-6) and abs(radius - ref_radius) < 1e-6

    def cost(p):
        return np.sum((np.linalg.norm(points - p[:2], axis=1) - p[2]) ** 2)

    best = np.r_[centre, radius]
    # Finite-difference gradient of the geometric cost vanishes at the fit.
    eps = 1e-5
    grad = [(cost(best + eps * e) - cost(best - eps * e)) / (2 * eps) for e in np.eye(3)]
    assert np.max(np.abs(grad)) < 1e-4 * cost(best)


def test_fit_circle_bad_input():
    with pytest.raises(PhotostereoError, match="at least 3"):
        fit_circle(np.zeros((2, 2)))
    with pytest.raises(PhotostereoError, match="points"):
        fit_circle(np.zeros((5, 3)))


def test_fit_circle_robust_trims_outliers():
    angles = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    points = np.column_stack([50 + 40 * np.sin(angles), 60 + 40 * np.cos(angles)])
    points[:40] += 6.0  # a stand or a highlight on the rim
    centre, radius, rms, inliers = fit_circle_robust(points)
    assert np.allclose(centre, [50, 60], atol=1e-6) and abs(radius - 40) < 1e-6
    assert inliers.sum() == 260 and not inliers[:40].any() and rms < 1e-6


@pytest.mark.parametrize("centre,radius", [((60.0, 70.0), 45.0), ((47.3, 88.6), 38.2), ((70.5, 40.25), 30.0)])
def test_sphere_circle_sub_pixel_from_mask_and_image(centre, radius):
    coverage = disk_coverage((130, 140), centre, radius)
    from_mask = sphere_from_mask(coverage >= 0.5)
    assert from_mask.method == "mask"
    assert np.abs(from_mask.centre - centre).max() < 0.1 and abs(from_mask.radius - radius) < 0.1
    from_image = find_sphere(0.05 + 0.6 * coverage)
    assert from_image.method == "threshold"
    assert np.abs(from_image.centre - centre).max() < 0.02 and abs(from_image.radius - radius) < 0.02


def test_sphere_on_a_stand_and_cut_by_the_border():
    coverage = disk_coverage((160, 140), (70.0, 62.0), 50.0)
    mask = coverage >= 0.5
    mask[110:160, 52:72] = True  # the stand, below the sphere
    sphere = sphere_from_mask(mask)
    assert np.abs(sphere.centre - [70, 62]).max() < 0.15 and abs(sphere.radius - 50) < 0.15
    assert sphere.num_edge_points + sphere.num_outliers < 700  # no rim where the stand joins
    cut = disk_coverage((100, 120), (60.0, 40.0), 45.0)  # runs off the left edge
    sphere = find_sphere(0.1 + 0.5 * cut)
    assert np.abs(sphere.centre - [60, 40]).max() < 0.05 and abs(sphere.radius - 45) < 0.05


@pytest.mark.parametrize("image", [
    np.random.default_rng(0).normal(0.1, 0.01, (120, 120)),
    np.random.default_rng(1).uniform(0.0, 1.0, (120, 120)),
    np.full((120, 120), 0.3),
    0.1 + 0.5 * disk_coverage((120, 120), (60.0, 60.0), 5.0),
])
def test_no_sphere_found(image):
    with pytest.raises(PhotostereoError, match="sphere"):
        find_sphere(image)


def test_tiny_or_empty_mask():
    with pytest.raises(PhotostereoError, match="mask"):
        sphere_from_mask(disk_coverage((60, 60), (30.0, 30.0), 4.0) >= 0.5)
    with pytest.raises(PhotostereoError, match="mask"):
        find_sphere(np.ones((10, 10)), np.zeros((10, 12), bool))


def test_sphere_normals_frame():
    normals = sphere_normals(make_sphere((20.0, 30.0), 10.0), (41, 61))
    inside = np.isfinite(normals[..., 0])
    assert np.allclose(np.linalg.norm(normals[inside], axis=1), 1)
    assert np.allclose(normals[20, 30], [0, 0, 1])
    assert normals[15, 30, 1] > 0.49 and normals[20, 35, 0] > 0.49  # y up (row 0 at the top), x right
    assert np.isnan(normals[0, 0]).all()
    assert np.isnan(sphere_normals(make_sphere((20.0, 30.0), 10.0), (41, 61), 0.5)[20, 37]).all()


# --------------------------------------------------------------------- chrome


def test_mirror_directions():
    n = np.array([[0, 0, 1], [np.sqrt(0.5), 0, np.sqrt(0.5)], [0, -np.sin(0.3), np.cos(0.3)]])
    l = mirror_directions(n)
    assert np.allclose(l[0], [0, 0, 1]) and np.allclose(l[1], [1, 0, 0])
    assert np.allclose(l[2], [0, -np.sin(0.6), np.cos(0.6)])
    assert np.allclose(np.linalg.norm(l, axis=1), 1)


@pytest.mark.parametrize("bits,centre,use_mask,light_deg", [
    (8, (100.0, 105.0), True, 1.5), (8, (100.0, 105.0), False, 4.0),
    (8, (83.3, 121.7), True, 4.0), (8, (83.3, 121.7), False, 1.5),
    (16, (100.0, 105.0), True, 4.0), (16, (100.0, 105.0), False, 1.5),
    (16, (83.3, 121.7), True, 1.5), (16, (83.3, 121.7), False, 4.0),
])
def test_chrome_directions_accuracy(bits, centre, use_mask, light_deg):
    # 8-bit highlights saturate (peak 1.4 of full scale), 16-bit ones do not.
    raw, mask = render_chrome(LIGHTS, shape=(200, 210), centre=centre, radius=80.0, bit_depth=bits,
                              peak=1.4 if bits == 8 else 0.7, light_radius_deg=light_deg, supersample=3)
    images, saturated = to_float(raw)
    cal = calibrate(images, saturated, mask if use_mask else None)
    assert cal.chrome.sphere.method == ("mask" if use_mask else "threshold")
    errors = angular_errors_deg(cal.directions, LIGHTS)
    assert errors.mean() <= 0.2 and errors.max() <= 0.5, errors
    assert cal.intensities is None and len(cal.chrome.highlights) == len(LIGHTS)
    assert (any(h.saturated > 0 for h in cal.chrome.highlights)) == (bits == 8)


def test_highlight_direction_matches_slow_reference():
    raw, mask = render_chrome(LIGHTS[:2], shape=(120, 120), centre=(60.0, 60.0), radius=50.0, supersample=2)
    images, saturated = to_float(raw)
    sphere = sphere_from_mask(mask)
    image = images[1].max(axis=-1)
    hl = find_highlight(image, saturated[1], sphere)
    # Reference: the definition, pixel by pixel. Blob at the level, grown by the skirt,
    # weights above the ring's median, reflected directions averaged.
    import cv2

    h, w = image.shape
    disk = np.zeros((h, w), bool)
    for r in range(h):
        for c in range(w):
            disk[r, c] = (c - sphere.centre[1]) ** 2 + (r - sphere.centre[0]) ** 2 <= sphere.radius**2
    median = np.median(image[disk])
    peak = image[disk].max()
    above = ((image >= median + 0.5 * (peak - median)) & disk).astype(np.uint8)
    _, labels = cv2.connectedComponents(above, connectivity=8)
    blob = labels == labels[np.unravel_index(np.argmax(np.where(disk, image, -1)), image.shape)]
    region = cv2.dilate(blob.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & disk
    ring = cv2.dilate(blob.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool) & disk & ~region
    local = np.median(image[ring])
    total = np.zeros(3)
    for r, c in zip(*np.nonzero(region)):
        x = (c - sphere.centre[1]) / sphere.radius
        y = (sphere.centre[0] - r) / sphere.radius
        n = np.array([x, y, np.sqrt(1 - x * x - y * y)])
        total += max(image[r, c] - local, 0.0) * (2 * n[2] * n - np.array([0, 0, 1]))
    assert np.allclose(hl.direction, total / np.linalg.norm(total), atol=1e-12)
    assert angular_errors_deg(hl.direction[None], LIGHTS[1:2])[0] < 0.3
    # The image-plane centroid, mapped through the normal there, tells nearly the same.
    x = (hl.position[1] - sphere.centre[1]) / sphere.radius
    y = (sphere.centre[0] - hl.position[0]) / sphere.radius
    n = np.array([x, y, np.sqrt(1 - x * x - y * y)])
    assert angular_errors_deg(mirror_directions(n)[None], hl.direction[None])[0] < 0.1


def test_coloured_light_is_found():
    raw, mask = render_chrome(LIGHTS[:3], shape=(120, 120), centre=(60.0, 60.0), radius=50.0, supersample=2,
                              bit_depth=16, peak=0.9)
    raw[..., :2] //= 8  # a blue light: red and green barely lit
    images, saturated = to_float(raw)
    cal = chrome_directions(images, saturated, sphere_from_mask(mask))
    assert angular_errors_deg(cal.directions, LIGHTS[:3]).max() < 0.3


def chrome_error(match, lights=LIGHTS[:2], **render):
    """Render two chrome images and expect calibrating them to fail with ``match``."""
    kwargs = dict(shape=(120, 120), centre=(60.0, 60.0), radius=50.0, supersample=2, **render)
    raw, mask = render_chrome(lights, **kwargs)
    images, saturated = to_float(raw)
    with pytest.raises(PhotostereoError, match=match):
        chrome_directions(images, saturated, sphere_from_mask(mask), names=["a.png", "b.png"])


def test_no_highlight():
    kwargs = dict(shape=(120, 120), centre=(60.0, 60.0), radius=50.0, supersample=2)
    lit, mask = render_chrome(LIGHTS[:1], **kwargs)
    unlit, _ = render_chrome(LIGHTS[1:2], peak=0.0, **kwargs)
    images, saturated = to_float(np.concatenate([lit, unlit]))
    with pytest.raises(PhotostereoError, match=r"b\.png: no highlight"):
        chrome_directions(images, saturated, sphere_from_mask(mask), names=["a.png", "b.png"])


def test_two_highlights():
    second = np.array([[0.3, -0.3, 0.905], [-0.4, 0.1, 0.911]])
    chrome_error(r"a\.png: 2 highlights", extra_lights=second / np.linalg.norm(second, axis=1)[:, None])


def test_highlight_on_the_rim():
    behind = np.array([0.0, np.sin(np.radians(165)), np.cos(np.radians(165))])
    chrome_error(r"a\.png: the highlight touches the sphere's rim", lights=np.array([behind, LIGHTS[0]]))


def test_highlight_cut_by_the_image_border():
    # A sphere running off the left edge, a light 70 deg out to the left: its highlight
    # lies across column 0, and what is left of it gave a direction 3.9 deg off.
    polar = np.radians(70.0)
    light = np.array([[-np.sin(polar), 0.0, np.cos(polar)]])
    kwargs = dict(shape=(200, 200), radius=80.0, bit_depth=16, peak=0.7, supersample=3, light_radius_deg=6.0)
    raw, mask = render_chrome(light, centre=(100.0, 44.0), **kwargs)
    images, saturated = to_float(raw)
    with pytest.raises(PhotostereoError, match=r"^a\.png: the highlight runs off the image \(at col 0\); "):
        chrome_directions(images, saturated, sphere_from_mask(mask), names=["a.png"])
    # The same sphere 16 px farther in: the highlight is whole, and right.
    raw, mask = render_chrome(light, centre=(100.0, 60.0), **kwargs)
    images, saturated = to_float(raw)
    found = chrome_directions(images, saturated, sphere_from_mask(mask)).directions
    assert angular_errors_deg(found, light)[0] < 0.1


def test_highlight_bloomed_down_its_column_is_warned_about():
    raw, mask = render_chrome(LIGHTS[:4], shape=(200, 210), centre=(100.0, 105.0), radius=80.0, supersample=3)
    images, saturated = to_float(raw)
    sphere = sphere_from_mask(mask)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # round highlights: no warning
        clean = chrome_directions(images, saturated, sphere, names=list("abcd"))
    assert max(h.elongation for h in clean.highlights) < 1.5
    # A sensor's bloom: the saturated core runs on 10 px down its column, in two images.
    for k in (1, 3):
        rows, cols = np.nonzero(saturated[k])
        raw[k, rows.max():rows.max() + 10, int(np.median(cols))] = 255
    images, saturated = to_float(raw)
    with pytest.warns(PhotostereoWarning, match=r"^chrome sphere: 2 highlight\(s\) more than 2\.5 times as long as "
                                                r"wide on the sky .*: b \(\d\.\d\), d \(\d\.\d\)$"):
        bloomed = chrome_directions(images, saturated, sphere, names=list("abcd"))
    assert angular_errors_deg(bloomed.directions, LIGHTS[:4])[[1, 3]].min() > 2.0  # why it is worth a word
    assert [h.elongation > 3.0 for h in bloomed.highlights] == [False, True, False, True]


def test_highlight_saturated_over_a_large_area():
    chrome_error(r"a\.png: the highlight is saturated over", light_radius_deg=25.0, peak=3.0)
    raw, mask = render_chrome(LIGHTS[:2], shape=(120, 120), centre=(60.0, 60.0), radius=50.0, supersample=2,
                              light_radius_deg=25.0, peak=3.0)
    images, saturated = to_float(raw)
    loose = HighlightOptions(max_saturated_fraction=0.2)
    assert chrome_directions(images, saturated, sphere_from_mask(mask), loose).directions.shape == (2, 3)


@pytest.mark.parametrize("perspective", [False, True])
def test_chrome_directions_are_each_images_find_highlight(perspective):
    """chrome_directions computes the sphere's normals, the view rays and the brightness once
    for all the images; find_highlight of each image alone is its reference, bit for bit."""
    if perspective:
        raw, mask = render_chrome_perspective(LIGHTS[:4], CAMERA, np.array([0.3, -0.2, 7.0]), shape=(220, 260),
                                              supersample=2)
    else:
        raw, mask = render_chrome(LIGHTS[:4], shape=(160, 170), centre=(80.0, 85.0), radius=60.0, supersample=2)
    images, saturated = to_float(raw)
    camera = CAMERA if perspective else None
    sphere = sphere_from_mask(mask)
    found = chrome_directions(images, saturated, sphere, camera=camera)
    for k, highlight in enumerate(found.highlights):
        alone = find_highlight(images[k].max(axis=-1), saturated[k], sphere, camera=camera)
        assert np.array_equal(alone.direction, highlight.direction)
        assert np.array_equal(alone.position, highlight.position) and alone.spread_deg == highlight.spread_deg


def test_chrome_image_not_finite_is_named():
    raw, mask = render_chrome(LIGHTS[:3], shape=(120, 120), centre=(60.0, 60.0), radius=45.0, supersample=2)
    images, saturated = to_float(raw)
    images = images.copy()
    images[1, 5, 7, 2] = np.nan
    with pytest.raises(PhotostereoError, match=r"^chrome 2\.png: contains NaN or infinite values$"):
        chrome_directions(images, saturated, sphere_from_mask(mask), names=["chrome 1.png", "chrome 2.png",
                                                                             "chrome 3.png"])


def test_chrome_bad_shapes():
    sphere = make_sphere((30.0, 30.0), 20.0)
    with pytest.raises(PhotostereoError, match="saturated"):
        chrome_directions(np.zeros((3, 60, 60, 3), np.float32), np.zeros((2, 60, 60), bool), sphere)
    with pytest.raises(PhotostereoError, match="images"):
        chrome_directions(np.zeros((3, 60, 60), np.float32), np.zeros((3, 60, 60), bool), sphere)


# ------------------------------------------------------------------ perspective

CAMERA = np.array([[500.0, 0.0, 129.5], [0.0, 500.0, 109.5], [0.0, 0.0, 1.0]])


def test_pixel_rays_and_camera_checks():
    rays = pixel_rays(np.array([109.5, 109.5, 9.5]), np.array([129.5, 629.5, 129.5]), CAMERA)
    assert np.allclose(rays[0], [0, 0, -1])
    assert np.allclose(rays[1], [np.sqrt(0.5), 0, -np.sqrt(0.5)])  # 500 px right: 45 deg, x right
    assert rays[2, 1] > 0  # a row above the centre looks up (y up)
    for bad in (np.eye(2), [[500, 0, 1], [0, -5, 1], [0, 0, 1]], [[500, 0, 1], [0, 500, 1], [0, 1, 1]]):
        with pytest.raises(PhotostereoError, match="camera"):
            check_camera(bad)


def test_sphere_centre_from_an_off_axis_rim():
    centre = np.array([1.1, -0.6, -6.0])
    # Rim rays make the angle asin(1 / |C|) with the ray to the centre; project them.
    axis = centre / np.linalg.norm(centre)
    half = np.arcsin(1 / np.linalg.norm(centre))
    u = np.cross(axis, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    rays = np.cos(half) * axis + np.sin(half) * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)
    cv = rays * np.array([1.0, -1.0, -1.0])
    pix = cv @ CAMERA.T
    points = np.column_stack([pix[:, 1] / pix[:, 2], pix[:, 0] / pix[:, 2]])
    sphere = Sphere(centre=points.mean(axis=0), radius=1.0, residual=0.0, num_edge_points=200,
                    num_outliers=0, method="given", edge_points=points)
    assert np.allclose(sphere_centre_in_camera(sphere, CAMERA), centre, atol=1e-9)


@pytest.mark.parametrize("centre,use_mask", [((0.0, 0.0, -7.0), True), ((0.5, 0.35, -7.0), False)])
def test_perspective_chrome_accuracy(centre, use_mask):
    lights = LIGHTS[:6]
    raw, mask = render_chrome_perspective(lights, CAMERA, np.array(centre), shape=(220, 260), supersample=2)
    images, saturated = to_float(raw)
    cal = calibrate(images, saturated, mask if use_mask else None, camera=CAMERA)
    errors = angular_errors_deg(cal.directions, lights)
    assert errors.mean() <= 0.2 and errors.max() <= 0.5, errors
    # The orthographic model is far off for a sphere this close (radius / distance = 1/7).
    ortho = angular_errors_deg(calibrate(images, saturated, mask if use_mask else None).directions, lights)
    assert ortho.mean() > 1.0


# ----------------------------------------------------------------------- matte


@functools.lru_cache(maxsize=None)
def matte_scene(ambient=0.0, bits=16, gloss=False):
    """A rendered matte sphere (cached: callers must not modify the arrays)."""
    intensities = np.random.default_rng(2).uniform(0.5, 1.0, (len(LIGHTS), 3))
    raw, mask = render_matte(LIGHTS, intensities, ambient=ambient, bit_depth=bits)
    if gloss:
        raw[:, 60:66, 100:106] = np.iinfo(raw.dtype).max  # a saturated gloss spot
    images, saturated = to_float(raw)
    normals = sphere_normals(sphere_from_mask(mask), mask.shape, 0.9)
    return images, saturated, normals, intensities


def relative(values):
    return values / values.mean()


@pytest.mark.parametrize("gloss", [False, True])
def test_matte_intensities(gloss):
    images, saturated, normals, truth = matte_scene(gloss=gloss)
    fit = fit_matte(images, ~saturated, normals, LIGHTS)
    assert fit.intensities.shape == (len(LIGHTS), 3) and abs(fit.intensities.mean() - 1) < 1e-12
    assert np.abs(fit.intensities / relative(truth) - 1).max() < 0.005
    assert fit.residual.max() < 0.02 and (fit.num_pixels > 1000).all()


def test_matte_agrees_with_slow_reference():
    images, saturated, normals, _ = matte_scene()
    fit = fit_matte(images, ~saturated, normals, LIGHTS)
    rows, cols = np.nonzero(np.isfinite(normals[..., 0]))
    chosen = [0, 5, 9]  # a few lights keep the pixel loop quick
    scales = []
    for k in chosen:
        shade, obs = [], []
        for r, c in zip(rows, cols):
            d = normals[r, c] @ LIGHTS[k]
            if d >= 0.2 and not saturated[k, r, c]:
                shade.append(d)
                obs.append(images[k, r, c])
        scales.append(np.linalg.lstsq(np.array(shade)[:, None], np.array(obs), rcond=None)[0][0])
    scales = np.array(scales)
    ours = fit.intensities[chosen]
    # Both are known up to one common scale.
    assert np.allclose(ours / ours.mean(), scales / scales.mean(), rtol=2e-3)


def test_matte_refines_directions():
    images, saturated, normals, truth = matte_scene()
    rng = np.random.default_rng(4)
    start = LIGHTS + rng.normal(0, 0.04, LIGHTS.shape)
    start /= np.linalg.norm(start, axis=1)[:, None]
    assert angular_errors_deg(start, LIGHTS).mean() > 1.0
    fit = fit_matte(images, ~saturated, normals, start, refine_directions=True)
    assert angular_errors_deg(fit.directions, LIGHTS).max() < 0.2
    assert np.abs(fit.intensities / relative(truth) - 1).max() < 0.005
    assert len(fit.info["direction_change_deg"]) == len(LIGHTS)


def test_a_mirror_sphere_given_as_the_matte_one_is_warned_about():
    raw, mask = render_chrome(LIGHTS)
    images, saturated = to_float(raw)
    normals = sphere_normals(sphere_from_mask(mask), mask.shape, 0.9)
    usable = ~saturated & (images > 0.01).any(axis=3)
    with pytest.warns(PhotostereoWarning, match=r"matte sphere: the Lambertian shading leaves .* on \d+ of 12 images"):
        fit_matte(images, usable, normals, LIGHTS)
    matte, matte_saturated, matte_normals, _ = matte_scene()
    with warnings.catch_warnings():
        warnings.simplefilter("error", PhotostereoWarning)  # a matte sphere's fit is not warned about
        assert fit_matte(matte, ~matte_saturated, matte_normals, LIGHTS).residual.max() < MAX_MATTE_RESIDUAL / 10


def test_matte_errors():
    images, saturated, normals, _ = matte_scene()
    with pytest.raises(PhotostereoError, match="directions"):
        fit_matte(images, ~saturated, normals, LIGHTS[:5])
    dark = np.zeros_like(saturated)
    with pytest.raises(PhotostereoError, match="image 1: only 0 usable lit pixels"):
        fit_matte(images, dark, normals, LIGHTS)


def test_calibrate_counts_must_agree():
    raw, mask = render_chrome(LIGHTS[:3], shape=(120, 120), centre=(60.0, 60.0), radius=50.0, supersample=2)
    images, saturated = to_float(raw)
    matte, matte_sat, _, _ = matte_scene()
    with pytest.raises(PhotostereoError, match="matte images: 12 images, the chrome sphere has 3"):
        calibrate(images, saturated, mask, matte, matte_sat)
    with pytest.raises(PhotostereoError, match="refine_directions"):
        calibrate(images, saturated, mask, refine_directions=True)


def test_calibrate_one_camera_needs_one_image_size():
    # The matte images' own size with the chrome images' camera matrix: the matte normals
    # came from rays through the wrong principal point, without a word.
    lights = LIGHTS[:3]
    raw, mask = render_chrome_perspective(lights, CAMERA, np.array([0.0, 0.0, -7.0]), shape=(220, 260),
                                          supersample=2)
    images, saturated = to_float(raw)
    matte_raw, _ = render_matte(lights, np.ones((3, 3)))
    matte, matte_saturated = to_float(matte_raw)
    with pytest.raises(PhotostereoError, match=r"^camera: the matte images are 200 x 220 pixels, the chrome "
                                               r"images 220 x 260; one camera matrix cannot serve both$"):
        calibrate(images, saturated, mask, matte, matte_saturated, camera=CAMERA)


# ------------------------------------------------------------------ command line


def write_folder(folder: Path, raw, mask=None, listing=True):
    folder.mkdir(parents=True)
    names = [f"img_{k:02d}.png" for k in range(len(raw))]
    for name, img in zip(names, raw):
        write_image(folder / name, img)
    if listing:
        # The listing's order is not the sorted order.
        names = names[1:] + names[:1]
        (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    if mask is not None:
        write_image(folder / "mask.png", np.where(mask, 255, 0).astype(np.uint8))
    return names


@pytest.fixture(scope="module")
def sphere_folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("spheres")
    raw, mask = render_chrome(LIGHTS, shape=(160, 170), centre=(78.0, 88.0), radius=66.0, bit_depth=16,
                              peak=0.9, supersample=2)
    names = write_folder(root / "chrome", raw, mask, listing=True)
    order = [int(n[4:6]) for n in names]
    intensities = np.random.default_rng(2).uniform(0.5, 1.0, (len(LIGHTS), 3))
    matte, _ = render_matte(LIGHTS, intensities)
    write_folder(root / "matte", matte[order], None, listing=False)
    return root, order, intensities[order]


def test_calibrate_command_end_to_end(sphere_folders, tmp_path, capsys):
    root, order, intensities = sphere_folders
    out = tmp_path / "cal"
    code = main(["calibrate", "--chrome", str(root / "chrome"), "--matte", str(root / "matte"),
                 "--object", str(root / "matte"), "-o", str(out)])
    assert code == 0, capsys.readouterr().err
    assert {p.name for p in out.iterdir()} == {"light_directions.txt", "light_intensities.txt",
                                               "calibration.json", "calibration.png", "calibration_matte.png"}
    lights = LIGHTS[order]
    directions = read_light_directions(out / "light_directions.txt")
    errors = angular_errors_deg(directions, lights)
    assert errors.mean() < 0.2 and errors.max() < 0.5
    read = read_light_intensities(out / "light_intensities.txt", len(lights))
    assert np.abs(read / relative(intensities) - 1).max() < 0.01
    report = json.loads((out / "calibration.json").read_text())
    assert report["num_lights"] == len(lights) and report["chrome"]["sphere"]["method"] == "mask"
    assert abs(report["chrome"]["sphere"]["radius"] - 66.0) < 0.1
    first = report["lights"][0]
    assert first["image"].endswith(f"img_{order[0]:02d}.png") and first["matte_image"].endswith("img_00.png")
    assert {"direction", "highlight_row", "highlight_col", "blob_area", "residual_deg", "intensity",
            "matte_residual"} <= set(first)
    png = read_image(out / "calibration.png")
    assert png.shape[2] == 3 and png.shape[0] >= 160 and png.dtype == np.uint8
    # The reconstruct side (`--lights OUTDIR`) reads the folder as it is.
    files = find_stack_files(root / "matte", lights=out)
    assert np.allclose(files.light_directions, directions)
    assert np.allclose(files.light_intensities, read)


def test_calibrate_command_12_bit_sensor_in_16_bit_files(sphere_folders, tmp_path, capsys):
    # A matte sphere from a 12-bit camera in 16-bit PNGs, bright enough to clip at 4095 on
    # 4.7% of its pixels: those were not flagged and the intensities came out 4.1% off.
    root, order, intensities = sphere_folders
    raw, _ = render_matte(LIGHTS, intensities[np.argsort(order)], albedo=1.2)
    twelve_bit = np.round(raw[order].astype(np.float64) * (4095 / 65535)).astype(np.uint16)
    assert (twelve_bit.max(axis=3) == 4095).sum() > 20000
    write_folder(tmp_path / "matte12", twelve_bit, None, listing=False)
    out = tmp_path / "cal"
    assert main(["calibrate", "--chrome", str(root / "chrome"), "--matte", str(tmp_path / "matte12"),
                 "-o", str(out), "--quiet"]) == 0
    warned = capsys.readouterr().err
    assert "matte12: 16-bit values top out at 4095, a sensor's full scale below 65535" in warned
    assert "(24796 pixels of 528000 flagged saturated)" in warned and warned.count("\n") == 1
    read = read_light_intensities(out / "light_intensities.txt", len(LIGHTS))
    assert np.abs(read / relative(intensities) - 1).max() < 0.01
    report = json.loads((out / "calibration.json").read_text())
    assert report["matte"]["white_level"] == 4095 and report["chrome"]["white_level"] == 65535


def test_a_12_bit_chrome_sphere_in_16_bit_files_calibrates_as_its_16_bit_twin(sphere_folders, tmp_path, capsys):
    # Its highlight peaks near 4095 / 65535 = 0.06 of the files' full scale: the contrast rule,
    # a fraction of 65535, refused it as "no highlight" until it counted the sensor's full scale.
    root, _, _ = sphere_folders
    raw, mask = render_chrome(LIGHTS, shape=(160, 170), centre=(78.0, 88.0), radius=66.0, bit_depth=16,
                              peak=0.9, supersample=2)
    twelve_bit = np.round(raw.astype(np.float64) * (4095 / 65535)).astype(np.uint16)
    assert twelve_bit.max() == 4095
    write_folder(tmp_path / "chrome12", twelve_bit, mask, listing=False)
    assert main(["calibrate", "--chrome", str(tmp_path / "chrome12"), "-o", str(tmp_path / "c12"), "--quiet"]) == 0
    assert main(["calibrate", "--chrome", str(root / "chrome"), "-o", str(tmp_path / "c16"), "--quiet"]) == 0
    capsys.readouterr()
    order = [int(n[4:6]) for n in (root / "chrome" / "filenames.txt").read_text().split()]
    twelve = read_light_directions(tmp_path / "c12" / "light_directions.txt")
    sixteen = read_light_directions(tmp_path / "c16" / "light_directions.txt")[np.argsort(order)]
    assert np.degrees(np.arccos(np.clip(np.sum(twelve * sixteen, axis=1), -1, 1))).max() < 0.2


def test_calibrate_command_srgb_encoded_8_bit_spheres(tmp_path, capsys):
    # A camera's 8-bit sRGB PNGs: read as linear, the matte sphere's intensities came
    # out compressed toward 1 (the encoding's gamma), with no way to say what they were.
    from photostereo.io import srgb_to_linear

    def encoded(raw):
        linear = raw.astype(np.float64) / 65535
        code = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
        assert np.allclose(srgb_to_linear(code.astype(np.float32)), linear, atol=1e-5)
        return np.round(code * 255).astype(np.uint8)

    lights = LIGHTS[:6]
    intensities = np.linspace(0.4, 1.0, 6)[:, None] * np.ones(3)
    chrome, mask = render_chrome(lights, shape=(160, 170), centre=(78.0, 88.0), radius=66.0, bit_depth=16,
                                 peak=0.9, supersample=2)
    matte, _ = render_matte(lights, intensities, albedo=0.9)
    write_folder(tmp_path / "chrome", encoded(chrome), mask, listing=False)
    write_folder(tmp_path / "matte", encoded(matte), None, listing=False)
    for extra, worst in (([], 0.15), (["--srgb"], 0.01)):
        out = tmp_path / f"cal{len(extra)}"
        assert main(["calibrate", "--chrome", str(tmp_path / "chrome"), "--matte", str(tmp_path / "matte"),
                     "-o", str(out), "--quiet", *extra]) == 0, capsys.readouterr().err
        error = np.abs(read_light_intensities(out / "light_intensities.txt", 6) / relative(intensities) - 1).max()
        assert (error < worst) == bool(extra), error
        assert angular_errors_deg(read_light_directions(out / "light_directions.txt"), lights).max() < 0.5
        report = json.loads((out / "calibration.json").read_text())
        assert report["chrome"]["srgb"] is report["matte"]["srgb"] is bool(extra)
    # an editor's 16-bit sRGB export: linearised as the 8-bit files are
    write_folder(tmp_path / "matte16", np.round(encoded(matte).astype(np.float64) * 257).astype(np.uint16), None,
                 listing=False)
    assert main(["calibrate", "--chrome", str(tmp_path / "chrome"), "--matte", str(tmp_path / "matte16"),
                 "-o", str(tmp_path / "cal16"), "--quiet", "--srgb"]) == 0, capsys.readouterr().err
    error = np.abs(read_light_intensities(tmp_path / "cal16" / "light_intensities.txt", 6) / relative(intensities) - 1)
    assert error.max() < 0.01, error


def test_calibrate_command_perspective(tmp_path):
    lights = LIGHTS[:4]
    raw, mask = render_chrome_perspective(lights, CAMERA, np.array([0.3, 0.2, -7.0]), shape=(220, 260),
                                          supersample=2)
    write_folder(tmp_path / "chrome", raw, mask, listing=False)
    camera_file = tmp_path / "K.txt"
    np.savetxt(camera_file, CAMERA)
    out = tmp_path / "cal"
    assert main(["calibrate", "--chrome", str(tmp_path / "chrome"), "--camera", str(camera_file),
                 "-o", str(out), "--quiet"]) == 0
    assert angular_errors_deg(read_light_directions(out / "light_directions.txt"), lights).max() < 0.5
    report = json.loads((out / "calibration.json").read_text())
    assert report["projection"] == "perspective" and np.allclose(report["camera"], CAMERA)
    # The principal point of this camera is the image centre: --focal-length says the same.
    out2 = tmp_path / "cal2"
    assert main(["calibrate", "--chrome", str(tmp_path / "chrome"), "--focal-length", "500",
                 "-o", str(out2), "--quiet"]) == 0
    assert np.allclose(read_light_directions(out2 / "light_directions.txt"),
                       read_light_directions(out / "light_directions.txt"), atol=1e-7)
    camera_file.write_text("500 0 1\n0 500 1\n")
    assert main(["calibrate", "--chrome", str(tmp_path / "chrome"), "--camera", str(camera_file),
                 "-o", str(tmp_path / "cal3"), "--quiet"]) == 2


@functools.lru_cache(maxsize=None)
def perspective_spheres():
    """A chrome and a matte sphere 7 and 6 radii from a camera of focal length 500 px (220 x 260)."""
    lights = LIGHTS[:8]
    chrome, chrome_mask = render_chrome_perspective(lights, CAMERA, np.array([0.3, 0.2, -7.0]), shape=(220, 260),
                                                    supersample=2)
    matte, matte_mask = render_matte_perspective(lights, CAMERA, np.array([-0.4, -0.1, -6.0]), shape=(220, 260))
    return lights, chrome, chrome_mask, matte, matte_mask


@pytest.mark.parametrize("ambient", [0.0, 0.05])
def test_fit_focal_length_recovers_the_camera(ambient):
    lights, chrome, chrome_mask, matte, matte_mask = perspective_spheres()
    images, saturated = to_float(chrome)
    matte_images, matte_saturated = to_float(matte)
    matte_images = np.where(matte_mask[None, :, :, None], matte_images + np.float32(ambient), matte_images)
    fit = fit_focal_length(images, saturated, chrome_mask, matte_images, matte_saturated, matte_mask)
    assert fit.focal_px is not None and abs(fit.focal_px / 500.0 - 1) < 0.03, fit
    assert fit.residual < 0.1 * fit.orthographic_residual
    camera = np.array([[fit.focal_px, 0, 129.5], [0, fit.focal_px, 109.5], [0, 0, 1.0]])
    fitted = calibrate(images, saturated, chrome_mask, matte_images, matte_saturated, matte_mask, camera=camera)
    assert angular_errors_deg(fitted.directions, lights).max() < 0.3
    orthographic = calibrate(images, saturated, chrome_mask, matte_images, matte_saturated, matte_mask)
    assert angular_errors_deg(orthographic.directions, lights).mean() > 1.0


@pytest.mark.parametrize("ambient,gamma", [(0.0, 1.0), (0.05, 1.0), (0.15, 1.0), (0.0, 0.8)])
def test_fit_focal_length_keeps_an_orthographic_scene_orthographic(ambient, gamma):
    # Ambient light on the matte sphere (or a camera response's curve) is no evidence of perspective:
    # fitted without an offset, ambient 0.05 drew the focal length to 2000 px and turned the directions 0.5 deg.
    lights = LIGHTS[:8]
    chrome, chrome_mask = render_chrome(lights, shape=(200, 220), centre=(100.0, 110.0), radius=80.0, supersample=2)
    matte, matte_mask = render_matte(lights, np.ones((8, 3)), shape=(200, 220), ambient=ambient)
    images, saturated = to_float(chrome)
    matte_images, matte_saturated = to_float(matte)
    matte_images = matte_images ** np.float32(gamma)
    fit = fit_focal_length(images, saturated, chrome_mask, matte_images, matte_saturated, matte_mask)
    assert fit.focal_px is None and fit.residual > (1 - 0.03) * fit.orthographic_residual, fit  # not even close
    assert fit.searched_px[0] < fit.best_px <= fit.searched_px[1] * 1.001 and fit.evaluations > 7
    with pytest.raises(PhotostereoError, match=r"^focal length: the matte images are 100 x 220 pixels"):
        fit_focal_length(images, saturated, chrome_mask, matte_images[:, :100], matte_saturated[:, :100])


def test_calibrate_command_fits_the_focal_length_with_a_matte_sphere(tmp_path):
    lights, chrome, chrome_mask, matte, matte_mask = perspective_spheres()
    write_folder(tmp_path / "chrome", chrome, chrome_mask, listing=False)
    write_folder(tmp_path / "matte", matte, matte_mask, listing=False)
    spheres = ["--chrome", str(tmp_path / "chrome"), "--matte", str(tmp_path / "matte"), "--quiet"]
    assert main(["calibrate", *spheres, "--focal-length", "auto", "-o", str(tmp_path / "auto")]) == 0
    report = json.loads((tmp_path / "auto" / "calibration.json").read_text())
    assert report["projection"] == "perspective"
    assert abs(report["focal_length_fit"]["focal_px"] / 500.0 - 1) < 0.03
    assert abs(report["camera"][0][0] - report["focal_length_fit"]["focal_px"]) < 1e-9
    assert angular_errors_deg(read_light_directions(tmp_path / "auto" / "light_directions.txt"),
                              lights).max() < 0.3
    for default in ([], ["--focal-length", "orthographic"]):
        out = tmp_path / f"ortho{len(default)}"
        assert main(["calibrate", *spheres, *default, "-o", str(out)]) == 0
        report = json.loads((out / "calibration.json").read_text())
        assert report["projection"].startswith("orthographic") and report["focal_length_fit"] is None
        assert angular_errors_deg(read_light_directions(out / "light_directions.txt"), lights).mean() > 1.0


@pytest.mark.parametrize("extra,message", [
    (["--focal-length", "auto"], "--focal-length auto: needs --matte (the focal length is fitted on the matte "
                                 "sphere's shading)"),
    (["--focal-length", "wide"], "--focal-length: expected a number of pixels, 'auto' or 'orthographic', "
                                 "got 'wide'"),
    (["--focal-length", "-3"], "--focal-length: must be a positive, finite number of pixels, got -3"),
    (["--focal-length", "inf"], "--focal-length: must be a positive, finite number of pixels, got inf"),
    (["--focal-length", "nan"], "--focal-length: must be a positive, finite number of pixels, got nan"),
])
def test_calibrate_command_focal_length_errors(tmp_path, capsys, extra, message):
    _, chrome, chrome_mask, _, _ = perspective_spheres()
    write_folder(tmp_path / "chrome", chrome, chrome_mask, listing=False)
    assert main(["calibrate", "--chrome", str(tmp_path / "chrome"), *extra, "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err == f"photostereo: error: {message}\n", err
    assert not (tmp_path / "out").exists()


def test_calibrate_command_chrome_only_without_mask(sphere_folders, tmp_path):
    root, order, _ = sphere_folders
    chrome = tmp_path / "chrome"
    chrome.mkdir()
    for p in (root / "chrome").iterdir():
        if p.name != "mask.png":
            (chrome / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "cal"
    assert main(["calibrate", "--chrome", str(chrome), "-o", str(out), "--quiet"]) == 0
    assert not (out / "light_intensities.txt").exists()
    report = json.loads((out / "calibration.json").read_text())
    assert report["chrome"]["sphere"]["method"] == "threshold" and report["matte"] is None
    assert angular_errors_deg(read_light_directions(out / "light_directions.txt"), LIGHTS[order]).max() < 0.5


def test_calibrate_command_takes_a_folder_mask_named_like_the_stacks_one(sphere_folders, tmp_path):
    # chrome_mask.png was kept out of the images as a mask, but not used as one: the
    # sphere was looked for in the images instead, and the report said mask null.
    root, order, _ = sphere_folders
    chrome = tmp_path / "chrome"
    chrome.mkdir()
    for p in (root / "chrome").iterdir():
        (chrome / ("chrome_mask.png" if p.name == "mask.png" else p.name)).write_bytes(p.read_bytes())
    out = tmp_path / "cal"
    assert main(["calibrate", "--chrome", str(chrome), "-o", str(out), "--quiet"]) == 0
    report = json.loads((out / "calibration.json").read_text())
    assert report["chrome"]["mask"] == str(chrome / "chrome_mask.png")
    assert report["chrome"]["sphere"]["method"] == "mask" and report["num_lights"] == len(LIGHTS)


def test_calibrate_command_errors(sphere_folders, tmp_path, capsys):
    root, _, _ = sphere_folders
    few = tmp_path / "few"
    raw, _ = render_matte(LIGHTS[:4], np.ones((4, 3)))
    write_folder(few, raw)
    out = tmp_path / "cal"
    cases = [
        (["--matte", str(few)], f"{few}: 4 images"),
        (["--object", str(few)], f"{few}: 4 images"),
        (["--refine-directions"], "--refine-directions: needs --matte"),
        (["--max-saturated", "0"], "--max-saturated"),
    ]
    for extra, message in cases:
        assert main(["calibrate", "--chrome", str(root / "chrome"), "-o", str(out), "--quiet", *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert not out.exists()
    # A dark image: the error names it, and OUTDIR is not left behind.
    dark = tmp_path / "dark"
    chrome_raw, mask = render_chrome(LIGHTS[:3], shape=(120, 120), centre=(60.0, 60.0), radius=50.0, supersample=2)
    chrome_raw[2] = chrome_raw[2] // 20
    write_folder(dark, chrome_raw, mask, listing=False)
    assert main(["calibrate", "--chrome", str(dark), "-o", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "img_02.png: no highlight" in err and not out.exists()
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(["calibrate", "--chrome", str(root / "chrome"), "-o", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["calibrate", "--chrome", str(root / "chrome"), "-o", str(out), "--quiet", "--force"]) == 0
    assert not (out / "keep.txt").exists() and (out / "light_directions.txt").exists()
    assert main(["calibrate", "--chrome", str(tmp_path / "nowhere"), "-o", str(tmp_path / "x"), "--quiet"]) == 2
    assert "no such file or folder" in capsys.readouterr().err


# --------------------------------------------------------------------- real data


def uw_gray_errors(stack, sphere):
    """Mean Lambertian least-squares error on UW gray against its analytic sphere."""
    from photostereo.estimate.lambertian import fit_lambertian

    truth = sphere_normals(sphere, stack.shape, 0.8)
    inner = np.isfinite(truth[..., 0]) & stack.mask
    fit = fit_lambertian(stack.grey()[:, inner], stack.light_directions)
    cos = np.clip(np.sum(fit.normals * truth[inner], axis=1), -1, 1)
    return float(np.degrees(np.arccos(cos)).mean())


@pytest.mark.realdata
def test_uw_chrome_and_gray(tmp_path):
    uw = data_root() / "UW_psmImages" / "psmImages"
    if not (uw / "chrome.txt").exists():
        pytest.skip(f"UW psmImages not found under {uw}")
    out = tmp_path / "uw"
    assert main(["calibrate", "--chrome", str(uw / "chrome.txt"), "--matte", str(uw / "gray.txt"),
                 "-o", str(out), "--quiet"]) == 0
    calibrated = read_light_directions(out / "light_directions.txt")
    reference = read_light_directions(uw / "lights.txt")
    diff = angular_errors_deg(calibrated, reference)
    # lights.txt was made with another (larger) sphere circle: a reference, not the truth.
    assert 2.0 < diff.mean() < 4.0 and diff.max() < 10.0
    gray = load_stack(uw / "gray.txt")
    sphere = sphere_from_mask(gray.mask)
    with_reference = uw_gray_errors(gray, sphere)
    with_calibration = uw_gray_errors(load_stack(uw / "gray.txt", lights=out), sphere)
    assert 4.0 < with_reference < 5.2
    assert with_calibration <= with_reference
    # Fitted on gray, the focal length explains nothing that an offset does not: orthographic kept (a
    # fit without the offset took 2102 px, as a synthetic sphere's ambient light also draws it).
    assert main(["calibrate", "--chrome", str(uw / "chrome.txt"), "--matte", str(uw / "gray.txt"),
                 "--focal-length", "auto", "-o", str(tmp_path / "auto"), "--quiet"]) == 0
    fit = json.loads((tmp_path / "auto" / "calibration.json").read_text())["focal_length_fit"]
    assert fit["focal_px"] is None and fit["residual"] > 0.97 * fit["orthographic_residual"], fit
    assert np.array_equal(read_light_directions(tmp_path / "auto" / "light_directions.txt"), calibrated)
