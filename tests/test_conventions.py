import numpy as np
import pytest

from photostereo.conventions import (
    check_array, gradients_to_normals, normals_to_gradients, normals_to_rgb16, pixel_to_camera_xy,
    rgb16_to_normals, to_grey,
)
from photostereo.errors import PhotostereoError


def test_check_array_named_dimensions_must_agree():
    dims = {}
    check_array("a", np.zeros((4, 3)), ("K", 3), dims=dims)
    assert dims == {"K": 4}
    with pytest.raises(PhotostereoError, match="b: dimension 0 \\(K\\) is 5, expected 4"):
        check_array("b", np.zeros((5, 2)), ("K", None), dims=dims)
    with pytest.raises(PhotostereoError, match="c: expected 2 dimensions"):
        check_array("c", np.zeros(3), ("K", 3))
    with pytest.raises(PhotostereoError, match="d: contains NaN"):
        check_array("d", np.array([[np.nan, 0, 0]]), (1, 3), finite=True)
    with pytest.raises(PhotostereoError, match="dtype"):
        check_array("e", np.zeros((2, 2), int), (2, 2), dtype_kind="b")


def test_y_is_up():
    x, y = pixel_to_camera_xy([0, 9], [0, 3], height=10)
    assert list(y) == [9.0, 0.0]  # row 0 is the top, the largest y
    assert list(x) == [0.0, 3.0]


def test_gradients_round_trip_and_sign():
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(2, 5, 6))
    n = gradients_to_normals(p, q)
    assert np.allclose(np.linalg.norm(n, axis=-1), 1)
    p2, q2 = normals_to_gradients(n)
    assert np.allclose(p, p2) and np.allclose(q, q2)
    # A surface rising to the right (+x) tilts its normal toward -x.
    assert gradients_to_normals(np.array([[1.0]]), np.array([[0.0]]))[0, 0, 0] < 0


def test_rgb16_round_trip():
    n = gradients_to_normals(np.array([[0.3, -2.0]]), np.array([[0.1, 0.5]]))
    rgb = normals_to_rgb16(n)
    assert rgb.dtype == np.uint16
    back = rgb16_to_normals(rgb).astype(np.float64)
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(back, n), axis=-1), (back * n).sum(-1)))
    assert angle.max() < 0.01


def test_grey_bt601_and_clip():
    img = np.array([[[1.0, 0.0, 0.0], [2.0, 2.0, 2.0]]], np.float32)
    g = to_grey(img)
    assert g[0, 0] == pytest.approx(0.2989, abs=1e-6)
    assert g[0, 1] == 1.0  # clipped at 1 as rgb2gray does
    assert to_grey(img, clip=False)[0, 1] == pytest.approx(2 * 0.9999, abs=1e-5)
