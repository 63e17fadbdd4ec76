"""The comparison figures: valid PNGs, one colour scale where maps are compared, named errors."""

import numpy as np
import pytest

from photostereo import figures
from photostereo.errors import PhotostereoError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def hemisphere(h=30, w=40):
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    x = (cols - (w - 1) / 2) / 12.0
    y = ((h - 1 - rows) - (h - 1) / 2) / 12.0
    inside = x**2 + y**2 < 1
    nz = np.sqrt(np.clip(1 - x**2 - y**2, 0, 1))
    normals = np.where(inside[..., None], np.stack([x, y, nz], axis=-1), np.nan)
    return normals, inside


def assert_valid_png(path, min_side=150):
    import cv2

    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and min(image.shape[:2]) >= min_side
    assert image.std() > 10          # drawn, not blank
    assert [p.name for p in path.parent.iterdir() if p.name.startswith(".")] == []  # no temporaries
    return image


def test_normal_maps(tmp_path):
    normals, _ = hemisphere()
    path = figures.plot_normal_maps({"lambertian": normals, "oren-nayar": normals * [1, 1, 1]},
                                    tmp_path / "normals.png", ground_truth=normals)
    image = assert_valid_png(path)
    assert image.shape[1] > 2.5 * image.shape[0]  # three panels side by side


def test_normals_to_display():
    normals = np.array([[[0.0, 0.0, 1.0], [np.nan, np.nan, np.nan]], [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]])
    rgba = figures.normals_to_display(normals)
    np.testing.assert_allclose(rgba[0, 0], [0.5, 0.5, 1.0, 1.0])
    assert rgba[0, 1, 3] == 0.0
    np.testing.assert_allclose(rgba[1, 0], [1.0, 0.5, 0.5, 1.0])
    np.testing.assert_allclose(rgba[1, 1], [0.5, 0.0, 0.5, 1.0])


def test_error_maps_share_one_scale(tmp_path):
    _, inside = hemisphere()
    rng = np.random.default_rng(0)
    small = np.where(inside, rng.uniform(0, 2, inside.shape), np.nan)
    large = np.where(inside, rng.uniform(0, 20, inside.shape), np.nan)
    low, high = figures.plot_error_maps({"a": small, "b": large}, tmp_path / "err.png",
                                        stats={"a": {"mean": 1.0, "median": 1.0}, "b": {"mean": 10.0, "median": 10.0}})
    assert_valid_png(tmp_path / "err.png")
    pooled = np.concatenate([small[inside], large[inside]])
    assert low == 0.0
    assert high == pytest.approx(np.percentile(pooled, 99))
    assert high > np.nanmax(small)  # the small-error map is drawn on the large one's scale
    assert figures.plot_error_maps({"a": small}, tmp_path / "err45.png", max_deg=45) == (0.0, 45.0)


def test_scalar_maps_and_range(tmp_path):
    _, inside = hemisphere()
    residual = np.where(inside, 0.01, np.nan)
    low, high = figures.plot_maps({"a": residual, "b": residual * 2}, tmp_path / "res.png",
                                  "RMS residual", "Residual", floor=0.0)
    assert_valid_png(tmp_path / "res.png")
    assert (low, high) == (0.0, pytest.approx(0.02))
    constant = figures.shared_range([np.full((3, 3), 0.5)])
    assert constant[1] > constant[0] == 0.5
    assert figures.shared_range([np.full((2, 2), np.nan)], floor=0.0) == (0.0, 1.0)


def test_relighting(tmp_path):
    normals, inside = hemisphere()
    light = np.array([0.6, 0.0, 0.8])
    real = np.maximum(np.nan_to_num(normals) @ light, 0)
    renders = {"lambertian": real * 1.2, "oren-nayar": real + 0.01}
    low, high = figures.plot_relighting(real, renders, tmp_path / "relight.png", light, inside, "light 3 of 12")
    assert_valid_png(tmp_path / "relight.png")
    # One diverging scale for every model's difference, symmetric, covering the larger one.
    assert low == -high
    pooled = np.concatenate([np.abs(real * 0.2)[inside], np.full(inside.sum(), 0.01)])
    assert high == pytest.approx(np.percentile(pooled, 99), rel=1e-6)


def test_speed_accuracy(tmp_path):
    points = [{"model": "lambertian", "seconds": 0.01, "value": 6.5},
              {"model": "oren-nayar", "seconds": 0.2, "value": 0.3, "max_iter": 2},
              {"model": "oren-nayar", "seconds": 0.5, "value": 0.1, "label": "default"}]
    assert_valid_png(figures.plot_speed_accuracy(points, tmp_path / "speed.png", "mean angular error (deg)"))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda p: figures.plot_maps({}, p / "x.png", "l", "t"), "nothing to draw"),
        (lambda p: figures.plot_maps({"a": np.zeros((3, 3)), "b": np.zeros((3, 4))}, p / "x.png", "l", "t"), r"maps\['b'\]"),
        (lambda p: figures.plot_normal_maps({"a": np.zeros((3, 3))}, p / "x.png"), r"normal_maps\['a'\]"),
        (lambda p: figures.plot_maps({"a": np.zeros((3, 3))}, p / "x.jpg", "l", "t"), r"x\.jpg.*PNG"),
        (lambda p: figures.plot_relighting(np.zeros((3, 3)), {"a": np.zeros((3, 4))}, p / "x.png", (0, 0, 1)), "renders"),
        (lambda p: figures.plot_speed_accuracy([], p / "x.png", "m"), "nothing to draw"),
        (lambda p: figures.plot_speed_accuracy([{"model": "a", "seconds": 0.0, "value": 1.0}], p / "x.png", "m"), "seconds"),
        (lambda p: figures.plot_speed_accuracy([{"model": "a", "value": 1.0}], p / "x.png", "m"), "seconds"),
    ],
)
def test_bad_input_is_named(tmp_path, call, match):
    with pytest.raises(PhotostereoError, match=match):
        call(tmp_path)
    assert not any(tmp_path.iterdir())


def test_speed_accuracy_labels_do_not_overlap(tmp_path):
    from photostereo.figures import LABEL_OFFSETS

    # Five labelled points nearly on top of one another.
    points = [{"model": "m", "seconds": 0.30 + 0.002 * i, "value": 1.0 + 0.01 * i, "max_iter": i + 1} for i in range(5)]
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.8), dpi=110)
    ax = fig.subplots()
    ax.set_xscale("log")
    ax.plot([p["seconds"] for p in points], [p["value"] for p in points], "o")
    figures._annotate_apart(ax, [(f"{p['max_iter']} it", p["seconds"], p["value"]) for p in points], fontsize=8)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    boxes = [text.get_window_extent() for text in ax.texts]
    assert len(boxes) == 5 and len(LABEL_OFFSETS) >= 5
    for i in range(5):
        for j in range(i + 1, 5):
            assert not boxes[i].overlaps(boxes[j]), (i, j)
    figures.plot_speed_accuracy(points, tmp_path / "sa.png", "error (deg)")
    assert_valid_png(tmp_path / "sa.png")


def test_the_least_overlapping_label_box_is_the_first_free_one():
    from photostereo.labels import least_overlapping, overlap_area

    taken = [(0, 0, 10, 10)]
    assert overlap_area((5, 5, 15, 15), taken) == 25
    assert least_overlapping([(5, 5, 15, 15), (20, 0, 30, 10), (40, 0, 50, 10)], taken) == 1
    assert least_overlapping([(5, 5, 15, 15), (8, 8, 18, 18)], taken) == 1  # least overlap when none is free
