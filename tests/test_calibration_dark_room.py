"""Chrome spheres photographed in a dark room, two spheres in view, weak highlights, labels."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibration_scenes import angular_errors_deg, random_lights, render_chrome, to_float  # noqa: E402

from photostereo.calibration.calibrate import calibrate
from photostereo.calibration.chrome import chrome_directions
from photostereo.calibration.files import _label_origin, draw_overlay
from photostereo.calibration.sphere import find_sphere
from photostereo.errors import PhotostereoWarning


def dark_room(seed=0, centre=(100.0, 180.0), radius=70.0):
    """20 small lights, the sphere's body at 2% of full scale, 16-bit, noise 0.05%, off centre."""
    lights = random_lights(20, 55, seed=seed)
    raw, _ = render_chrome(lights, shape=(240, 300), centre=centre, radius=radius, light_radius_deg=1.5,
                           room=0.02, background=0.0, bit_depth=16, noise=0.0005, seed=seed)
    return lights, *to_float(raw)


@pytest.mark.parametrize("seed, centre, radius", [(0, (100.0, 180.0), 70.0), (1, (140.0, 90.0), 60.0)])
def test_dark_room_chrome_sphere_calibrates_without_a_mask(seed, centre, radius):
    lights, images, saturated = dark_room(seed, centre, radius)
    cal = calibrate(images, saturated)
    errors = angular_errors_deg(cal.directions, lights)
    assert errors.mean() <= 0.2
    assert errors.max() <= 0.5
    assert np.hypot(*(cal.chrome.sphere.centre - np.array(centre))) < 0.5


def test_weak_highlights_are_named():
    lights, images, saturated = dark_room()
    images = images.copy()
    images[3] *= 0.2  # a light five times dimmer than the rest
    sphere = find_sphere(images.max(axis=(0, 3)))
    with pytest.warns(PhotostereoWarning, match=r"1 weak highlight.*image 4 \("):
        chrome_directions(images, saturated, sphere)


def test_two_spheres_in_view_says_which_was_used():
    lights = random_lights(8, 50, seed=4)
    big, _ = render_chrome(lights, shape=(200, 400), centre=(100.0, 110.0), radius=80.0, bit_depth=16, seed=1)
    small, _ = render_chrome(lights, shape=(200, 400), centre=(100.0, 300.0), radius=60.0, bit_depth=16, seed=2)
    images, _ = to_float(np.maximum(big, small))
    with pytest.warns(PhotostereoWarning, match=r"two spheres in view; used the larger at row 100, col 110"):
        sphere = find_sphere(images.max(axis=(0, 3)))
    assert abs(sphere.radius - 80.0) < 0.5


def test_labels_go_where_no_other_label_or_marker_is():
    taken = [(100, 80, 120, 100)]  # a label already right above and to the right of (96, 104)
    left, bottom = _label_origin(96, 104, 20, 12, 4, taken, (300, 300))
    box = (left, bottom - 12, left + 20, bottom)
    assert max(0, min(box[2], 120) - max(box[0], 100)) * max(0, min(box[3], 100) - max(box[1], 80)) == 0


def test_overlay_of_crowded_highlights_is_drawn():
    lights, images, saturated = dark_room()
    sphere = find_sphere(images.max(axis=(0, 3)))
    positions = np.array([[100.0, 180.0], [101.0, 182.0], [99.0, 181.0]])
    overlay = draw_overlay(images.max(axis=0), sphere, positions)
    assert overlay.dtype == np.uint8 and overlay.shape[2] == 3
    assert (overlay[..., 0] > 200).any()  # the yellow labels were drawn
