import json

import numpy as np
import pytest

from photostereo.conventions import normalize
from photostereo.errors import PhotostereoError
from photostereo.evaluate import angular_error, error_map_rgb, error_statistics


def test_known_angles_and_protocol_edge_cases():
    gt = np.zeros((1, 4, 3))
    gt[0, :, 2] = 1
    gt[0, 3] = 0  # zero-length ground truth: 90 deg by the official protocol
    est = normalize(np.array([[[0, 0, 1], [np.sin(0.1), 0, np.cos(0.1)], [np.nan] * 3, [0, 0, 1]]], float))
    mask = np.array([[True, True, True, True]])
    err = angular_error(est, gt, mask)
    assert err[0, 0] == pytest.approx(0, abs=1e-9)
    assert err[0, 1] == pytest.approx(np.degrees(0.1), rel=1e-9)
    assert err[0, 2] == 90 and err[0, 3] == 90
    mask[0, 0] = False
    assert np.isnan(angular_error(est, gt, mask)[0, 0])


def test_statistics():
    s = error_statistics(np.array([5.0, 20.0, 40.0, 50.0, np.nan]))
    assert s["mean"] == pytest.approx(28.75) and s["median"] == pytest.approx(30.0)
    assert (s["under_11.25"], s["under_30"], s["under_45"]) == (0.25, 0.5, 0.75)
    assert s["pixels"] == 4


def test_bad_shapes_and_colour_map():
    with pytest.raises(PhotostereoError, match="normals_gt"):
        angular_error(np.zeros((2, 2, 3)), np.zeros((2, 3, 3)), np.ones((2, 2), bool))
    rgb = error_map_rgb(np.array([[0.0, 45.0, np.nan]]))
    assert rgb.shape == (1, 3, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 2] == 0).all() and not np.array_equal(rgb[0, 0], rgb[0, 1])


def test_non_finite_vectors_score_90_and_count_as_missing():
    """A normal with any NaN or infinite component has no direction: before, [nan, 0, 1] was
    scored 0 deg as if it were (0, 0, 1) and [inf, 0, 1] scored 90 deg without being counted
    missing; a NaN ground-truth normal left the figures (648 pixels scored as 598)."""
    import warnings

    from photostereo.evaluate import missing_normals

    gt = np.zeros((1, 4, 3))
    gt[..., 2] = 1
    est = gt.copy()
    est[0, 0] = [np.nan, 0, 1]
    est[0, 1] = [np.inf, 0, 1]
    gt_with_nan = gt.copy()
    gt_with_nan[0, 2] = [np.nan, 0, 1]
    mask = np.ones((1, 4), bool)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warning from the infinite component
        assert angular_error(est, gt, mask)[0].tolist() == [90.0, 90.0, 0.0, 0.0]
        assert missing_normals(est, mask) == 2
        err = angular_error(gt, gt_with_nan, mask)
    assert err[0].tolist() == [0.0, 0.0, 90.0, 0.0]
    assert error_statistics(err)["pixels"] == 4


def test_ground_truth_facing_away_from_the_camera_is_refused(tmp_path, capsys):
    """Ground truth in a frame whose z points away from the camera (here the DiLiGenT
    normals negated) was scored as given: `evaluate` of the true normals reported a mean of
    180 deg with exit 0, and `compare` ranked models by it. Now a one-line error naming the
    file, exit 2, from `evaluate` and from the loader that `compare` and `reconstruct` use."""
    import scipy.io

    from photostereo import synthetic
    from photostereo.cli.main import main
    from photostereo.io import load_stack

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    folder = synthetic.write_scene(scene, tmp_path / "sphere")
    truth = scipy.io.loadmat(folder / "Normal_gt.mat")["Normal_gt"]
    np.save(tmp_path / "normals.npy", truth)
    scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": -truth})
    assert main(["evaluate", str(tmp_path / "normals.npy"), str(folder)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert "Normal_gt.mat" in captured.err and "away from the camera" in captured.err, captured.err
    with pytest.raises(PhotostereoError, match="Normal_gt.mat.*away from the camera"):
        load_stack(folder)


@pytest.mark.parametrize("flip, axis", [([1, -1, 1], "n_y"), ([-1, 1, 1], "n_x"), ([-1, -1, 1], "n_x and n_y"),
                                        ([1, 1, -1], "n_z"), ([1, -1, -1], "n_y and n_z"),
                                        ([-1, 1, -1], "n_x and n_z"), ([-1, -1, -1], "n_x, n_y and n_z")])
def test_evaluate_warns_when_the_estimate_fits_far_better_mirrored(tmp_path, capsys, flip, axis):
    """Normals saved in a y-down frame (image rows down, as OpenCV has it) against ground truth
    in this package's y-up frame: before, `evaluate` printed the sphere's mean of 53.7 deg and
    nothing else; now the same figures with a warning that negating n_y makes them 0 deg.
    Normals with z away from the camera (OpenCV's camera frame, y down and z away; or inward
    normals, all three negated) were scored 90 to 180 deg with nothing said, the ground truth so
    saved being refused: the warning covers them too."""
    from photostereo import synthetic
    from photostereo.cli.main import main
    from photostereo.io import read_normals_mat

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    folder = synthetic.write_scene(scene, tmp_path / "sphere")
    truth = read_normals_mat(folder / "Normal_gt.mat")
    np.save(tmp_path / "mirrored.npy", truth * np.array(flip, np.float32))
    np.save(tmp_path / "right.npy", truth)
    assert main(["evaluate", str(tmp_path / "mirrored.npy"), str(folder)]) == 0
    captured = capsys.readouterr()
    warning = [line for line in captured.err.splitlines() if "warning" in line]
    assert len(warning) == 1 and f"with {axis} negated" in warning[0], captured.err
    assert "mean 0.00 deg" in warning[0] and "y up" in warning[0]
    assert main(["evaluate", str(tmp_path / "right.npy"), str(folder)]) == 0
    assert "warning" not in capsys.readouterr().err


def test_evaluate_says_how_many_mask_pixels_have_no_ground_truth(tmp_path, capsys):
    """Mask pixels whose ground truth is zero-length score 90 deg (the DiLiGenT protocol; pot2
    has 73), like missing estimates, but only the missing estimates were counted: a mask wider
    than the truth (here the whole 24x24 image, 208 pixels without truth) raised the mean from
    0 to 32.5 deg with nothing said. Now `evaluate` prints and its JSON holds ``no_truth``."""
    import cv2

    from photostereo import synthetic
    from photostereo.cli.main import main
    from photostereo.io import read_normals_mat

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    folder = synthetic.write_scene(scene, tmp_path / "sphere")
    truth = read_normals_mat(folder / "Normal_gt.mat")
    without_truth = np.linalg.norm(truth, axis=2) == 0
    np.save(tmp_path / "normals.npy", np.where(without_truth[..., None], np.float32([0, 0, 1]), truth))
    cv2.imwrite(str(tmp_path / "all.png"), np.full((24, 24), 255, np.uint8))
    without = int(without_truth.sum())
    assert main(["evaluate", str(tmp_path / "normals.npy"), str(folder), "--mask", str(tmp_path / "all.png"),
                 "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["no_truth"] == without > 0 and stats["missing"] == 0 and stats["pixels"] == 24 * 24
    assert main(["evaluate", str(tmp_path / "normals.npy"), str(folder), "--mask", str(tmp_path / "all.png")]) == 0
    assert f"no truth    {without} (zero-length ground truth: scored 90 deg)" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "normals.npy"), str(folder), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["no_truth"] == 0


def test_evaluate_takes_a_npy_mask_as_integrate_does(tmp_path, capsys):
    """reconstruct writes its mask of valid pixels as valid.npy and integrate takes a .npy
    --mask, but evaluate read --mask as an image only: 'valid.npy: cannot decode image'."""
    from photostereo import synthetic
    from photostereo.cli.main import main
    from photostereo.io import read_normals_mat

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    folder = synthetic.write_scene(scene, tmp_path / "sphere")
    truth = read_normals_mat(folder / "Normal_gt.mat")
    np.save(tmp_path / "normals.npy", truth)
    half = np.linalg.norm(truth, axis=2) > 0
    half[:12] = False
    np.save(tmp_path / "valid.npy", half)
    assert main(["evaluate", str(tmp_path / "normals.npy"), str(folder), "--mask", str(tmp_path / "valid.npy"),
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pixels"] == int(half.sum())
    np.save(tmp_path / "small.npy", half[:10])
    assert main(["evaluate", str(tmp_path / "normals.npy"), str(folder), "--mask", str(tmp_path / "small.npy")]) == 2
    assert "small.npy" in capsys.readouterr().err


def test_evaluate_scores_float64_normals_at_their_own_precision(tmp_path, capsys):
    """evaluate cast the normals to float32 before scoring: an estimate 1e-7 rad off the truth
    (5.7e-6 deg about the y axis) was scored with float32 rounding errors of the same size."""
    from photostereo import synthetic
    from photostereo.cli.main import main
    from photostereo.evaluate import evaluate_normals
    from photostereo.io import read_normals_mat

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    folder = synthetic.write_scene(scene, tmp_path / "sphere")
    truth = read_normals_mat(folder / "Normal_gt.mat")
    mask = np.linalg.norm(truth, axis=2) > 0
    turn = 1e-7  # radians about the y axis
    rotation = np.array([[np.cos(turn), 0, np.sin(turn)], [0, 1, 0], [-np.sin(turn), 0, np.cos(turn)]])
    np.save(tmp_path / "normals.npy", truth @ rotation.T)
    assert main(["evaluate", str(tmp_path / "normals.npy"), str(folder), "--json"]) == 0
    mean = json.loads(capsys.readouterr().out)["mean"]
    n_y = truth[mask][:, 1] / np.linalg.norm(truth[mask], axis=1)
    assert mean == pytest.approx(np.degrees(turn * np.sqrt(1 - n_y**2)).mean(), rel=1e-6)  # turned about y
    assert mean == evaluate_normals(truth @ rotation.T, truth, mask)["mean"]


def test_ground_truth_facing_away_is_refused_by_the_banded_loader_too(tmp_path, capsys):
    """reconstruct in bands (--tile-rows) reads the ground truth through its own loader, which
    took negated ground truth and reported a mean error of about 180 deg; now exit 2, as the
    whole-stack loader does, and no OUTDIR."""
    import scipy.io

    from photostereo import synthetic
    from photostereo.cli.main import main

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    folder = synthetic.write_scene(scene, tmp_path / "sphere")
    truth = scipy.io.loadmat(folder / "Normal_gt.mat")["Normal_gt"]
    scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": -truth})
    out = tmp_path / "out"
    assert main(["reconstruct", str(folder), "-o", str(out), "--model", "lambertian-robust", "--tile-rows", "8",
                 "--quiet"]) == 2
    assert "away from the camera" in capsys.readouterr().err and not out.exists()
