"""Tests of photostereo.integrate.integrate, every method through it: signs, analytic accuracy, the CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from photostereo.conventions import gradients_to_normals
from photostereo.integrate import METHODS, integrate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from integrate_helpers import grid_xy, rmse_best_offset, sphere_in_front_of_a_camera  # noqa: E402


# ------------------------------------------------------------------------------ signs


def cap_normals(size: int, rim: float, radius: float):
    """The normals (size, size, 3) of a sphere cap (radius in px) over a centred disc, and that disc's mask."""
    x, y = grid_xy(size, size)
    centre = (size - 1) / 2
    r2 = (x - centre) ** 2 + (y - centre) ** 2
    z = np.sqrt(np.maximum(radius**2 - r2, 1.0))
    return gradients_to_normals(-(x - centre) / z, -(y - centre) / z), r2 < rim**2


@pytest.mark.parametrize("method", METHODS)
class TestSigns:
    def test_plane_with_positive_p_rises_to_the_right(self, method):
        n = np.broadcast_to(gradients_to_normals(np.array(0.3), np.array(0.0)), (20, 30, 3))
        height, _ = integrate(n, np.ones((20, 30), bool), method=method)
        assert np.all(np.diff(height, axis=1) > 0.29)
        np.testing.assert_allclose(np.diff(height, axis=1), 0.3, atol=1e-4)

    def test_plane_with_positive_q_rises_toward_row_zero(self, method):
        n = np.broadcast_to(gradients_to_normals(np.array(0.0), np.array(0.2)), (20, 30, 3))
        height, _ = integrate(n, np.ones((20, 30), bool), method=method)
        np.testing.assert_allclose(np.diff(height, axis=0), -0.2, atol=1e-4)

    def test_sphere_cap_is_highest_in_the_middle(self, method):
        n, mask = cap_normals(41, rim=15.0, radius=30.0)
        height, _ = integrate(n, mask, method=method)
        assert height[20, 20] == pytest.approx(np.nanmax(height), abs=1e-3)
        assert height[20, 20] - height[20, 6] > 3.0


# --------------------------------------------------------------- analytic accuracy

SURFACE_SHAPE = (64, 80)


def _centred_grid():
    h, w = SURFACE_SHAPE
    x, y = grid_xy(h, w)
    return x, y, x - (w - 1) / 2, y - (h - 1) / 2


def sphere_cap(rectangle):
    """Cap of a sphere (R 30 px) over a disc of radius 21 px; on a rectangle, set in a plane."""
    _, _, X, Y = _centred_grid()
    radius, rim = 30.0, 21.0
    r2 = X**2 + Y**2
    inside = r2 < rim**2
    dome = np.sqrt(np.maximum(radius**2 - r2, 1e-9))
    z = np.where(inside, dome - np.sqrt(radius**2 - rim**2), 0.0)
    p = np.where(inside, -X / dome, 0.0)
    q = np.where(inside, -Y / dome, 0.0)
    return z, p, q, np.ones(SURFACE_SHAPE, bool) if rectangle else inside


def gaussian_bumps(rectangle):
    """Three Gaussian bumps and dips; on an ellipse, or the whole (nearly periodic) box."""
    _, _, X, Y = _centred_grid()
    z, p, q = (np.zeros(SURFACE_SHAPE) for _ in range(3))
    for bx, by, s, amplitude in [(-12, 5, 7, 8.0), (15, -8, 9, -6.0), (5, 14, 5, 4.0)]:
        g = amplitude * np.exp(-((X - bx) ** 2 + (Y - by) ** 2) / (2 * s * s))
        z, p, q = z + g, p - g * (X - bx) / s**2, q - g * (Y - by) / s**2
    mask = np.ones(SURFACE_SHAPE, bool) if rectangle else (X / 38) ** 2 + (Y / 30) ** 2 < 1
    return z, p, q, mask


def tilted_plane(rectangle):
    x, y, X, Y = _centred_grid()
    mask = np.ones(SURFACE_SHAPE, bool) if rectangle else X**2 + Y**2 < 28**2
    return 0.4 * x - 0.25 * y, np.full(SURFACE_SHAPE, 0.4), np.full(SURFACE_SHAPE, -0.25), mask


def vase(rectangle):
    """A surface of revolution about the y axis, radius 18 + 5 sin(y / 9) px.

    The mask stops at 90% of the radius (the slope there is about 2); on a rectangle
    it is a box inside the narrowest part.
    """
    _, _, X, Y = _centred_grid()
    radius = 18 + 5 * np.sin(Y / 9.0)
    slope = 5 / 9.0 * np.cos(Y / 9.0)
    inside = np.abs(X) < 0.9 * radius
    body = np.sqrt(np.maximum(radius**2 - X**2, 1e-9))
    z = np.where(inside, body, 0.0)
    p = np.where(inside, -X / body, 0.0)
    q = np.where(inside, radius * slope / body, 0.0)
    mask = (np.abs(X) < 11) & (np.abs(Y) < 28) if rectangle else inside
    return z, p, q, mask


SURFACES = {"sphere cap": sphere_cap, "gaussian bumps": gaussian_bumps,
            "tilted plane": tilted_plane, "vase": vase}


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("surface", SURFACES)
def test_analytic_surface_within_half_a_percent_of_its_range(surface, method):
    # FC and DCT work on rectangles; lsq and bilateral on the surface's own mask.
    z, p, q, mask = SURFACES[surface](rectangle=method in ("dct", "fc"))
    height, result = integrate(gradients_to_normals(p, q), mask, method=method)
    assert result.method == method
    assert rmse_best_offset(height, z, mask) <= 0.005 * np.ptp(z[mask])


# ------------------------------------------------------------------------------ CLI


def cap_normals_files(folder):
    """normals.npy (NaN outside) and mask.png of a sphere cap; returns their paths and the height."""
    import cv2

    z, p, q, mask = sphere_cap(rectangle=False)
    normals = gradients_to_normals(p, q).astype(np.float32)
    normals[~mask] = np.nan
    np.save(folder / "normals.npy", normals)
    cv2.imwrite(str(folder / "mask.png"), (mask * 255).astype(np.uint8))
    return folder / "normals.npy", folder / "mask.png", z, mask


class TestCli:
    def run(self, *argv):
        from photostereo.cli.main import main

        return main([str(a) for a in argv])

    @pytest.mark.parametrize("method", METHODS)
    def test_writes_height_mesh_and_report(self, tmp_path, method):
        import json

        from photostereo.mesh import load_mesh

        normals, mask_path, z, mask = cap_normals_files(tmp_path)
        out = tmp_path / "out"
        assert self.run("integrate", normals, "--mask", mask_path, "--method", method, "-o", out, "--quiet") == 0
        height = np.load(out / "height.npy")
        assert height.dtype == np.float32 and np.all(np.isnan(height[~mask]))
        assert rmse_best_offset(height, z, mask) <= 0.005 * np.ptp(z[mask])
        mesh = load_mesh(out / "mesh.ply")
        assert len(mesh.vertices) == mask.sum()
        report = json.loads((out / "report.json").read_text())
        assert report["method"] == method and report["pixels"] == int(mask.sum())
        assert (out / "weights.npy").exists() == (method == "bilateral")

    def test_mask_defaults_to_the_finite_normals(self, tmp_path):
        normals, _, z, mask = cap_normals_files(tmp_path)
        assert self.run("integrate", normals, "-o", tmp_path / "out", "--quiet") == 0
        height = np.load(tmp_path / "out" / "height.npy")
        np.testing.assert_array_equal(np.isfinite(height), mask)

    def test_perspective_camera(self, tmp_path):
        K, depth_true, normals, mask, _ = sphere_in_front_of_a_camera()
        normals = np.where(mask[..., None], normals, np.nan)
        np.save(tmp_path / "normals.npy", normals)
        np.save(tmp_path / "mask.npy", mask)
        np.savetxt(tmp_path / "K.txt", K)
        out = tmp_path / "out"
        assert self.run("integrate", tmp_path / "normals.npy", "--mask", tmp_path / "mask.npy",
                        "--K", tmp_path / "K.txt", "--mean-depth", depth_true[mask].mean(),
                        "-o", out, "--quiet") == 0
        depth = np.load(out / "depth.npy")
        assert np.sqrt(np.nanmean((depth - depth_true)[mask] ** 2)) <= 0.005 * np.ptp(depth_true[mask])
        np.testing.assert_allclose(np.load(out / "height.npy")[mask], -depth[mask], rtol=1e-6)

    @pytest.mark.parametrize("case", ["missing normals", "bad K", "K with fc", "mask size", "not empty"])
    def test_bad_input_exits_2_naming_the_problem(self, tmp_path, capsys, case):
        normals, mask_path, _, _ = cap_normals_files(tmp_path)
        np.savetxt(tmp_path / "K.txt", [[100.0, 0, 500], [0, 100, 30], [0, 0, 1]])
        np.save(tmp_path / "small.npy", np.ones((3, 3), bool))
        (tmp_path / "full").mkdir()
        (tmp_path / "full" / "x").write_text("x")
        argv, expected = {
            "missing normals": ((tmp_path / "none.npy",), "none.npy"),
            "bad K": ((normals, "--K", tmp_path / "K.txt"), "K.txt: principal point"),
            "K with fc": ((normals, "--K", tmp_path / "K.txt", "--method", "fc"), "--method fc"),
            "mask size": ((normals, "--mask", tmp_path / "small.npy"), "small.npy"),
            "not empty": ((normals,), "not empty"),
        }[case]
        out = tmp_path / "full" if case == "not empty" else tmp_path / "out"
        assert self.run("integrate", *argv, "-o", out, "--quiet") == 2
        assert expected in capsys.readouterr().err
        assert not (tmp_path / "out").exists()

    def test_report_says_the_frame_and_units_of_the_height_and_mesh(self, tmp_path):
        """integrate's report.json said neither the axes nor the units of height.npy and the mesh
        (reconstruct's has "frame"): with --K the height is camera-frame z in the units of the mean
        depth, not pixels, and the mesh vertices back-projected points. Now "frame", as reconstruct's."""
        from photostereo.conventions import FRAME

        K, depth_true, normals, mask, _ = sphere_in_front_of_a_camera()
        np.save(tmp_path / "normals.npy", np.where(mask[..., None], normals, np.nan))
        np.savetxt(tmp_path / "K.txt", K)
        for name, camera in (("ortho", ()), ("pinhole", ("--K", tmp_path / "K.txt"))):
            assert self.run("integrate", tmp_path / "normals.npy", *camera, "-o", tmp_path / name, "--quiet") == 0
        ortho, pinhole = (json.loads((tmp_path / name / "report.json").read_text())["frame"]
                          for name in ("ortho", "pinhole"))
        assert ortho == FRAME and "heights in pixels along +z" in ortho
        assert pinhole.startswith(FRAME + "; ") and "units of the mean depth (mean_depth)" in pinhole

    def test_the_separate_parts_warning_names_integrates_own_report_key(self, tmp_path, capsys):
        """integrate's warning on separate parts sent the reader to "report.json:
        integration.components", reconstruct's key; integrate's report has "components" at the top."""
        normals, mask, sizes = separate_parts_of_a_plane()
        np.save(tmp_path / "normals.npy", np.where(mask[..., None], normals, np.nan))
        assert self.run("integrate", tmp_path / "normals.npy", "-o", tmp_path / "out", "--quiet") == 0
        warning = [line for line in capsys.readouterr().err.splitlines() if "separate parts" in line]
        assert len(warning) == 1 and warning[0].endswith("report.json: components)"), warning
        report = json.loads((tmp_path / "out" / "report.json").read_text())
        assert report["components"] == len(sizes) and "integration" not in report

    @pytest.mark.parametrize("command", ["integrate", "evaluate"])
    def test_a_map_given_as_mask_is_refused(self, tmp_path, capsys, command):
        """``--mask height.npy`` (reconstruct's height map, NaN outside) was read as ``height != 0``:
        every pixel of the image, NaN counting as inside, with nothing said; evaluate then scored
        the whole image against the truth. A .npy mask holds booleans or two values now."""
        import scipy.io

        normals, _, z, mask = cap_normals_files(tmp_path)
        np.save(tmp_path / "height.npy", np.where(mask, z, np.nan).astype(np.float32))
        truth = tmp_path / "Normal_gt.mat"
        scipy.io.savemat(truth, {"Normal_gt": np.nan_to_num(np.load(normals)).astype(np.float64)})
        where = [truth] if command == "evaluate" else ["-o", tmp_path / "out", "--quiet"]
        assert self.run(command, normals, *where, "--mask", tmp_path / "height.npy") == 2
        assert "height.npy: not a mask: holds" in capsys.readouterr().err
        assert not (tmp_path / "out").exists()
        for value, dtype in ((1, np.float32), (255, np.uint8), (True, bool)):  # two-valued masks read as before
            np.save(tmp_path / "two.npy", np.where(mask, value, 0).astype(dtype))
            out = tmp_path / f"out{value}"
            assert self.run("integrate", normals, "-o", out, "--mask", tmp_path / "two.npy", "--quiet") == 0
            np.testing.assert_array_equal(np.isfinite(np.load(out / "height.npy")), mask)


# ------------------------------------------------------------------ separate parts


def separate_parts_of_a_plane(shape=(24, 40)):
    """A tilted plane seen through a mask of two blocks (one with a hole) and an isolated pixel.

    Returns normals (H, W, 3), mask (H, W) and the part sizes, largest first.
    """
    normals = np.broadcast_to(gradients_to_normals(np.array(0.3), np.array(-0.2)), (*shape, 3)).copy()
    mask = np.zeros(shape, bool)
    mask[2:20, 2:15] = True
    mask[10, 8] = False  # a hole does not split its block
    mask[2:20, 20:38] = True
    mask[22, 30] = True
    return normals, mask, (18 * 18, 18 * 13 - 1, 1)


@pytest.mark.parametrize("method", [*METHODS, "perspective lsq", "perspective bilateral"])
def test_the_result_counts_the_separate_parts_of_the_mask(method):
    """The normals cannot tell how high separate parts lie relative to one another: the result says
    how many there are and how large, rather than leaving their offsets silently arbitrary."""
    normals, mask, sizes = separate_parts_of_a_plane()
    if method.startswith("perspective"):
        K = np.array([[60.0, 0.0, 19.5], [0.0, 60.0, 11.5], [0.0, 0.0, 1.0]])
        _, result = integrate(normals, mask, method=method.split()[1], K=K)
    else:
        _, result = integrate(normals, mask, method=method)
    assert result.components == 3
    assert result.component_pixels == sizes


def test_one_part_is_one_component():
    normals, mask, _ = separate_parts_of_a_plane()
    mask[:] = False
    mask[2:20, 2:38] = True
    _, result = integrate(normals, mask)
    assert result.components == 1 and result.component_pixels == (18 * 36,)


@pytest.mark.parametrize("command", ["integrate", "reconstruct"])
def test_the_commands_warn_of_separate_parts_and_report_them(tmp_path, capsys, command):
    import json

    from photostereo import synthetic
    from photostereo.cli.main import main

    normals, mask, sizes = separate_parts_of_a_plane()
    out = tmp_path / "out"
    if command == "integrate":
        np.save(tmp_path / "normals.npy", np.where(mask[..., None], normals, np.nan))
        argv = ["integrate", str(tmp_path / "normals.npy")]
    else:
        surface = synthetic.Surface(height=np.zeros(mask.shape), normals=np.where(mask[..., None], normals, np.nan),
                                    mask=mask)
        synthetic.write_scene(synthetic.render(surface, synthetic.ring_lights(8, 35.0), albedo=0.6), tmp_path / "s")
        argv = ["reconstruct", str(tmp_path / "s"), "--model", "lambertian-robust", "--shape-aware", "off"]
    assert main(argv + ["-o", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "3 separate parts" in err and "324, 233, 1 pixels" in err and err.count("\n") == 1
    report = json.loads((out / "report.json").read_text())
    integration = report["integration"] if command == "reconstruct" else report
    assert integration["components"] == 3 and integration["component_pixels"] == list(sizes)


@pytest.mark.parametrize("method", [*METHODS, "perspective lsq", "perspective bilateral"])
def test_normals_of_other_lengths_integrate_as_their_directions(method):
    """A normals file need not hold unit vectors (an albedo-scaled or 8-bit-decoded map): every method must
    integrate the directions. The bilateral weights read n_z (the cosine to the view) as if unit."""
    normals, mask = cap_normals(40, rim=16.0, radius=22.0)
    lengths = np.random.default_rng(0).uniform(0.3, 1.0, (*mask.shape, 1))
    options = {}
    if method.startswith("perspective"):
        options["K"] = np.array([[80.0, 0.0, 19.5], [0.0, 80.0, 19.5], [0.0, 0.0, 1.0]])
    unit, _ = integrate(normals, mask, method=method.split()[-1], **options)
    scaled, _ = integrate(normals * lengths, mask, method=method.split()[-1], **options)
    np.testing.assert_allclose(scaled[mask], unit[mask], rtol=1e-5, atol=1e-4)
