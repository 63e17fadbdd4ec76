"""Tests of photostereo.integrate.perspective: log-depth, lsq and bilateral under a pinhole camera, K."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from photostereo.conventions import gradients_to_normals
from photostereo.errors import PhotostereoError
from photostereo.integrate import (
    backproject,
    check_camera_matrix,
    integrate,
    integrate_bilateral,
    integrate_perspective,
    integrate_perspective_bilateral,
    log_depth_gradients,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from integrate_helpers import grid_xy, irregular_mask, reference_bilateral, sphere_in_front_of_a_camera  # noqa: E402


class TestPerspective:
    def test_sphere_depth(self):
        K, depth_true, normals, mask, _ = sphere_in_front_of_a_camera()
        depth, result = integrate_perspective(normals, mask, K, mean_depth=depth_true[mask].mean())
        assert result.method == "perspective"
        error = (depth - depth_true)[mask]
        assert np.sqrt(np.mean(error**2)) <= 0.005 * np.ptp(depth_true[mask])
        assert np.all(np.isnan(depth[~mask]))

    def test_log_depth_gradients_match_finite_differences(self):
        K, depth_true, normals, mask, _ = sphere_in_front_of_a_camera()
        g_col, g_row = log_depth_gradients(normals, K)
        log_depth = np.log(np.where(mask, depth_true, np.nan))
        fd_col = (log_depth[:, 2:] - log_depth[:, :-2]) / 2
        fd_row = (log_depth[2:] - log_depth[:-2]) / 2
        # Central differences are second order: compare where the curvature is mild.
        inner = (mask & (normals[..., 2] > 0.8))[1:-1, 1:-1]
        assert np.abs(g_col).max() > 0.01
        np.testing.assert_allclose(fd_col[1:-1][inner], g_col[1:-1, 1:-1][inner], atol=5e-5)
        np.testing.assert_allclose(fd_row[:, 1:-1][inner], g_row[1:-1, 1:-1][inner], atol=5e-5)

    def test_fronto_parallel_normals_give_constant_depth_fx_by_default(self):
        K = np.array([[300.0, 0, 20], [0, 300.0, 15], [0, 0, 1]])
        n = np.dstack([np.zeros((30, 40, 2)), np.ones((30, 40))])
        depth, _ = integrate_perspective(n, np.ones((30, 40), bool), K)
        np.testing.assert_allclose(depth, 300.0, rtol=1e-5)

    def test_backprojection_of_the_sphere(self):
        K, depth_true, _, mask, points_true = sphere_in_front_of_a_camera()
        points = backproject(depth_true, K)
        np.testing.assert_allclose(points[mask], points_true[mask], rtol=1e-5, atol=1e-5)
        # Camera frame: right of the centre x > 0, above it (smaller row) y > 0, z = -depth.
        centre_row, centre_col = 48, 64
        assert points[centre_row, centre_col + 5, 0] > 0
        assert points[centre_row - 5, centre_col, 1] > 0
        np.testing.assert_allclose(points[..., 2][mask], -depth_true[mask], rtol=1e-6)

    @pytest.mark.parametrize(
        "K, message",
        [
            (np.eye(2), "K"),
            (np.array([[100.0, 0, 10], [0, 100, 10], [0, 0, 2]]), "K: expected"),
            (np.array([[-100.0, 0, 10], [0, 100, 10], [0, 0, 1]]), "K: focal"),
            (np.array([[100.0, 0, 306], [0, 100, 256], [0, 0, 1]]), "principal point"),
        ],
    )
    def test_bad_camera_matrix(self, K, message):
        with pytest.raises(PhotostereoError, match=message):
            check_camera_matrix(K, (20, 30))


def planes_seen_through_a_pinhole(h=48, w=72, f=200.0, edge=36):
    """Two tilted planes side by side, at different depths, through a pinhole camera.

    Left of column ``edge`` the plane through (0, 0, 10), right of it the one
    through (0, 0, 12) (OpenCV camera frame); the depth jump along the edge varies
    with the row because the planes tilt differently. Returns K, the depth, the
    normals (photostereo's frame), the full mask and the (H, W) segment of each pixel.
    """
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([cols, rows, np.ones((h, w))], axis=-1) @ np.linalg.inv(K).T
    segment = (cols >= edge).astype(int)
    depth, normals = np.zeros((h, w)), np.zeros((h, w, 3))
    for part, direction, centre in ((0, (0.3, 0.2, -1.0), 10.0), (1, (-0.2, -0.4, -1.0), 12.0)):
        m = np.array(direction) / np.linalg.norm(direction)
        # m . (t ray) = m . (0, 0, centre); the ray's z is 1, so t is the depth.
        t = m[2] * centre / (rays @ m)
        depth[segment == part] = t[segment == part]
        normals[segment == part] = m * np.array([1.0, -1.0, -1.0])
    return K, depth, normals, np.ones((h, w), bool), segment


def per_segment_depth_error(depth, depth_true, segment):
    """(S,) RMS depth error of each segment after removing the segment's own scale (log-depth offset)."""
    out = []
    for part in np.unique(segment):
        inside = segment == part
        log_error = np.log(depth[inside]) - np.log(depth_true[inside])
        out.append(float(np.sqrt(np.mean((log_error - log_error.mean()) ** 2)) * depth_true[inside].mean()))
    return np.array(out)


class TestPerspectiveBilateral:
    def test_keeps_the_jump_between_two_planes(self):
        K, depth_true, normals, mask, segment = planes_seen_through_a_pinhole()
        lsq, _ = integrate_perspective(normals, mask, K)
        depth, result = integrate_perspective_bilateral(normals, mask, K)
        lsq_error = per_segment_depth_error(lsq, depth_true, segment)
        error = per_segment_depth_error(depth, depth_true, segment)
        assert np.all(error <= lsq_error / 3), (error, lsq_error)
        assert result.method == "perspective-bilateral" and result.converged
        # The weights cut the edge: the left plane's last column drops its right equation.
        assert np.median(result.weights["x+"][:, 35]) < 0.05
        assert np.median(result.weights["x-"][:, 36]) < 0.05

    def test_sphere_depth_as_accurate_as_least_squares(self):
        K, depth_true, normals, mask, _ = sphere_in_front_of_a_camera()
        mean_depth = depth_true[mask].mean()
        depth, _ = integrate_perspective_bilateral(normals, mask, K, mean_depth=mean_depth)
        lsq, _ = integrate_perspective(normals, mask, K, mean_depth=mean_depth)
        rmse = np.sqrt(np.mean((depth - depth_true)[mask] ** 2))
        assert rmse <= 0.005 * np.ptp(depth_true[mask])
        assert rmse <= 1.5 * np.sqrt(np.mean((lsq - depth_true)[mask] ** 2)) + 1e-4 * np.ptp(depth_true[mask])
        assert np.all(np.isnan(depth[~mask])) and np.all(depth[mask] > 0)

    def test_mean_depth_sets_the_scale_only(self):
        K, _, normals, mask, _ = planes_seen_through_a_pinhole()
        near, _ = integrate_perspective_bilateral(normals, mask, K, mean_depth=1.0)
        far, _ = integrate_perspective_bilateral(normals, mask, K, mean_depth=250.0)
        assert np.mean(near[mask]) == pytest.approx(1.0, rel=1e-5)
        np.testing.assert_allclose(far, 250.0 * near, rtol=1e-4)

    def test_is_the_orthographic_machinery_on_scaled_log_depth(self):
        # The unknown is fx log(depth): its one-sided equations are integrate_bilateral's
        # on the log-depth gradients times fx, with the viewing-ray cosine as n_z.
        K, _, normals, mask, _ = sphere_in_front_of_a_camera(h=40, w=48, f=60.0)
        depth, result = integrate_perspective_bilateral(normals, mask, K, grazing_cos=0.0, k=2.0, max_iter=3,
                                                        tol=1e-30, cg_maxiter=None, cg_rtol=1e-12)
        g_col, g_row = log_depth_gradients(np.where(mask[..., None], normals, 0.0), K)
        fx = K[0, 0]
        height, expected = integrate_bilateral(gradients_to_normals(fx * g_col, -fx * g_row), mask, grazing_nz=0.0, k=2.0,
                                               max_iter=3, tol=1e-30, cg_maxiter=None, cg_rtol=1e-12,
                                               weights_from="differences")
        log_depth = np.log(depth[mask]) - np.log(depth[mask]).mean()
        np.testing.assert_allclose(fx * log_depth, height[mask] - height[mask].mean(), atol=1e-4)
        np.testing.assert_allclose(result.weights["x+"][mask], expected.weights["x+"][mask], atol=1e-5)

    @pytest.mark.parametrize("option", [{"k": -1.0}, {"grazing_cos": 2.0}, {"mean_depth": 0.0},
                                        {"weights_from": "depth"}])
    def test_bad_options(self, option):
        K, _, normals, mask, _ = planes_seen_through_a_pinhole(h=8, w=10, edge=5)
        with pytest.raises(PhotostereoError, match=next(iter(option))):
            integrate_perspective_bilateral(normals, mask, K, **option)

    def test_dispatcher_takes_K(self):
        K, _, normals, mask, _ = planes_seen_through_a_pinhole(h=16, w=20, edge=10)
        _, bilateral = integrate(normals, mask, "bilateral", K=K)
        _, lsq = integrate(normals, mask, "lsq", K=K)
        assert (bilateral.method, lsq.method) == ("perspective-bilateral", "perspective")
        with pytest.raises(PhotostereoError, match="'fc' with a camera matrix"):
            integrate(normals, mask, "fc", K=K)


def test_weights_from_differences_agree_with_the_dense_reference():
    rng = np.random.default_rng(10)
    mask = irregular_mask(11, 13, seed=3)
    mask[:, -3:] = False  # one component keeps the comparison offset-free
    x, y = grid_xy(11, 13)
    p = 1.5 * np.sin(x / 3) + 0.05 * rng.normal(size=x.shape)
    q = 1.2 * np.cos(y / 4) + 0.05 * rng.normal(size=x.shape)
    normals = gradients_to_normals(p, q)
    scale = np.minimum(normals[..., 2] / 0.8, 1.0) ** 2
    expected, w_plus = reference_bilateral(p, q, mask, k=2.0, steps=3, scale=scale, from_differences=True)
    from_misfits, _ = reference_bilateral(p, q, mask, k=2.0, steps=3, scale=scale)
    height, result = integrate_bilateral(normals, mask, k=2.0, max_iter=3, tol=1e-30, cg_rtol=1e-12,
                                         cg_maxiter=None, grazing_nz=0.8, weights_from="differences")
    np.testing.assert_allclose(height[mask], expected[mask], atol=1e-5)
    np.testing.assert_allclose(result.weights["x+"][mask], w_plus["x"], atol=1e-5)
    np.testing.assert_allclose(result.weights["y+"][mask], w_plus["y"], atol=1e-5)
    # The choice matters here: weights from misfits give a measurably different height.
    assert np.max(np.abs(from_misfits[mask] - expected[mask])) > 1e-2


def test_cli_integrates_a_perspective_camera_with_bilateral(tmp_path):
    from photostereo.cli.main import main

    K, depth_true, normals, mask, segment = planes_seen_through_a_pinhole()
    np.save(tmp_path / "normals.npy", normals)
    np.save(tmp_path / "mask.npy", mask)
    np.savetxt(tmp_path / "K.txt", K)
    out = tmp_path / "out"
    assert main([str(a) for a in ("integrate", tmp_path / "normals.npy", "--mask", tmp_path / "mask.npy",
                                  "--K", tmp_path / "K.txt", "--method", "bilateral", "-o", out, "--quiet")]) == 0
    depth = np.load(out / "depth.npy")
    lsq, _ = integrate_perspective(normals, mask, K)
    assert np.all(per_segment_depth_error(depth, depth_true, segment)
                  <= per_segment_depth_error(lsq, depth_true, segment) / 3)
    report = json.loads((out / "report.json").read_text())
    assert report["method"] == "perspective-bilateral" and report["K"] == K.tolist()
    assert np.load(out / "weights.npy").shape == (4, *mask.shape)


def test_depth_benchmark_scores_as_the_paper_defines():
    from benchmarks.bench_depth import affine_mae, made

    mask = np.ones((2, 2), bool)
    depth_gt = np.array([[1.0, 2.0], [3.0, 4.0]])
    # depth_gt / z = 2, 2, 2, 4/3: the median scale is 2, and only the last pixel misses, by 6 - 4.
    assert made(np.array([[0.5, 1.0], [1.5, 3.0]]), depth_gt, mask) == pytest.approx(0.5)
    # A height toward the camera is an affine function of depth: no error once fitted.
    assert affine_mae(7.0 - 3.0 * depth_gt, depth_gt, mask) == pytest.approx(0.0, abs=1e-12)
    assert affine_mae(np.array([[0.0, 1.0], [2.0, 2.0]]), depth_gt, mask) > 0.1


@pytest.fixture(scope="module")
def sphere_stack(tmp_path_factory):
    from photostereo import synthetic

    folder = tmp_path_factory.mktemp("stack")
    scene = synthetic.render(synthetic.sphere((40, 36)), synthetic.grid_lights(6, 4), albedo=0.6)
    synthetic.write_scene(scene, folder)
    return folder


def test_reconstruct_with_a_camera_matrix(sphere_stack, tmp_path):
    from photostereo.cli.main import main
    from photostereo.mesh import load_mesh

    np.savetxt(tmp_path / "K.txt", [[5000.0, 0, 17.5], [0, 5000.0, 19.5], [0, 0, 1]])
    out = tmp_path / "out"
    assert main(["reconstruct", str(sphere_stack), "-o", str(out), "--integrator", "bilateral",
                 "--K", str(tmp_path / "K.txt"), "--mean-depth", "100", "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["integration"]["method"] == "perspective-bilateral"
    height = np.load(out / "height.npy")
    valid = np.load(out / "valid.npy")
    # Camera-frame z of the back-projected depth: the surface lies near z = -100.
    np.testing.assert_array_equal(np.isfinite(height), valid)
    assert np.mean(height[valid]) == pytest.approx(-100.0, rel=1e-3)
    assert len(load_mesh(out / "mesh.ply").vertices) == valid.sum()


@pytest.mark.parametrize("case", ["principal point", "fc"])
def test_reconstruct_refuses_a_bad_camera_option(sphere_stack, tmp_path, capsys, case):
    from photostereo.cli.main import main

    np.savetxt(tmp_path / "K.txt", [[5000.0, 0, 500.0 if case == "principal point" else 17.5], [0, 5000.0, 19.5],
                                    [0, 0, 1]])
    integrator = "fc" if case == "fc" else "bilateral"
    out = tmp_path / "out"
    assert main(["reconstruct", str(sphere_stack), "-o", str(out), "--integrator", integrator,
                 "--K", str(tmp_path / "K.txt"), "--quiet"]) == 2
    assert {"principal point": "K.txt: principal point", "fc": "--integrator fc"}[case] in capsys.readouterr().err
    assert not out.exists()


def run_with_a_camera(command, sphere_stack, tmp_path, *options):
    """Run ``reconstruct`` on the sphere, or ``integrate`` on its normals, with --K (fx 5000).

    Returns what report.json says of the integration (reconstruct's ``integration``,
    integrate's whole report; ``extras`` flattened in) and height.npy as float64.
    """
    from photostereo.cli.main import main

    np.savetxt(tmp_path / "K.txt", [[5000.0, 0, 17.5], [0, 5000.0, 19.5], [0, 0, 1]])
    out = tmp_path / "out"
    if command == "reconstruct":
        argv = ["reconstruct", str(sphere_stack), "--model", "lambertian-robust"]
    else:
        first = tmp_path / "first"
        assert main(["reconstruct", str(sphere_stack), "-o", str(first), "--model", "lambertian-robust",
                     "--quiet"]) == 0
        argv = ["integrate", str(first / "normals.npy")]
    assert main([*argv, "-o", str(out), "--K", str(tmp_path / "K.txt"), *options, "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    integration = report["integration"] if command == "reconstruct" else report
    return {**integration, **integration.get("extras", {})}, np.load(out / "height.npy").astype(np.float64)


@pytest.mark.parametrize("command", ["reconstruct", "integrate"])
def test_the_reported_height_range_is_that_of_the_written_height(sphere_stack, tmp_path, command):
    """With --K, height.npy holds camera-frame z (= -depth): report.json's height range must be its range,
    not the depth's (which has the other sign), and the depth's range is given under its own name."""
    integration, height = run_with_a_camera(command, sphere_stack, tmp_path, "--mean-depth", "100")
    values = height[np.isfinite(height)]
    assert values.max() < -90.0  # the surface lies near z = -100
    assert integration["height_range"]["min"] == pytest.approx(values.min(), abs=1e-4)
    assert integration["height_range"]["max"] == pytest.approx(values.max(), abs=1e-4)
    assert integration["height_range"]["p50"] == pytest.approx(np.median(values), abs=1e-4)
    assert integration["depth_range"]["min"] == pytest.approx(-values.max(), abs=1e-4)
    assert integration["depth_range"]["max"] == pytest.approx(-values.min(), abs=1e-4)


@pytest.mark.parametrize("command", ["reconstruct", "integrate"])
def test_the_report_gives_the_mean_depth_used_also_by_default(sphere_stack, tmp_path, command):
    """The height's scale under --K is the mean depth, fx unless given: report.json says which was used."""
    integration, height = run_with_a_camera(command, sphere_stack, tmp_path)
    assert integration["mean_depth"] == 5000.0
    assert np.nanmean(height) == pytest.approx(-5000.0, rel=1e-3)
