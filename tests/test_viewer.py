"""The viewer: scenes from OUTDIR / mesh / normals.npy, headless screenshots, keys, and the CLI."""

import argparse
import os

import numpy as np
import pytest

from photostereo.errors import PhotostereoError
from photostereo.mesh import export_mesh, height_to_mesh
from photostereo import viewer
from photostereo.viewer import (
    MeshViewer,
    angles_from_light,
    light_from_angles,
    load_scene,
    render_screenshot,
)

H, W = 40, 50
SIZE = (160, 120)


def sphere_maps():
    """A hemisphere of radius 16 px filling most of an (H, W) image: height, normals, mask."""
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    x = (cols - (W - 1) / 2) / 16.0
    y = ((H - 1 - rows) - (H - 1) / 2) / 16.0
    inside = x**2 + y**2 < 0.95
    nz = np.sqrt(np.clip(1 - x**2 - y**2, 0, 1))
    normals = np.where(inside[..., None], np.stack([x, y, nz], axis=-1), np.nan).astype(np.float32)
    height = np.where(inside, 16.0 * nz, np.nan).astype(np.float32)
    return height, normals, inside


@pytest.fixture(scope="module")
def outdir(tmp_path_factory):
    """What `photostereo reconstruct` writes, for a textured hemisphere (no error map)."""
    folder = tmp_path_factory.mktemp("outdir")
    height, normals, inside = sphere_maps()
    rows, cols = np.mgrid[0:H, 0:W]
    albedo = np.stack([0.4 + 0.3 * (cols % 10 < 5), np.full((H, W), 0.5), 0.3 + 0.4 * (rows % 8 < 4)], axis=-1)
    albedo = np.where(inside[..., None], albedo, np.nan).astype(np.float32)
    np.save(folder / "normals.npy", normals)
    np.save(folder / "height.npy", height)
    np.save(folder / "albedo.npy", albedo)
    np.save(folder / "roughness.npy", np.where(inside, 0.1 + 0.01 * cols, np.nan).astype(np.float32))
    (folder / "report.json").write_text('{"model": "oren-nayar", "info": {"roughness_unit": "sigma, rad"}}')
    return folder


def lit_halves(image, background):
    """Mean brightness of the left and right halves, top and bottom halves, over non-background pixels."""
    grey = image.astype(np.float64).mean(axis=2)
    fg = np.any(np.abs(image.astype(int) - np.asarray(background)) > 3, axis=2)
    h, w = grey.shape
    cols = np.arange(w)[None, :].repeat(h, 0)
    rows = np.arange(h)[:, None].repeat(w, 1)
    pick = lambda sel: grey[fg & sel].mean()
    return pick(cols < w / 2), pick(cols >= w / 2), pick(rows < h / 2), pick(rows >= h / 2)


def background_rgb():
    return np.round(np.asarray(viewer.BACKGROUND) * 255).astype(int)


def test_screenshot_is_a_nonblank_png_of_the_requested_size(outdir, tmp_path):
    import cv2

    path = tmp_path / "shot.png"
    image = render_screenshot(outdir, path, size=SIZE)
    assert image.shape == (SIZE[1], SIZE[0], 3) and image.dtype == np.uint8
    read = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
    np.testing.assert_array_equal(read, image)
    # Not blank: the surface covers a good part of the frame and has texture.
    fg = np.any(np.abs(image.astype(int) - background_rgb()) > 3, axis=2)
    assert 0.2 < fg.mean() < 0.95
    assert image[fg].std() > 5


def test_moving_the_light_relights_the_surface(outdir):
    scene = load_scene(outdir)
    bg = background_rgb()
    from_right = render_screenshot(scene, size=SIZE, color="height", light_direction=(1, 0, 0.3))
    from_left = render_screenshot(scene, size=SIZE, color="height", light_direction=(-1, 0, 0.3))
    from_top = render_screenshot(scene, size=SIZE, color="height", light_direction=(0, 1, 0.3))
    assert np.abs(from_right.astype(int) - from_left.astype(int)).mean() > 5
    left, right, top, bottom = lit_halves(from_right, bg)
    assert right > left + 20          # camera frame: +x is to the right of the image
    left, right, top, bottom = lit_halves(from_left, bg)
    assert left > right + 20
    left, right, top, bottom = lit_halves(from_top, bg)
    assert top > bottom + 20          # y up: +y is the top of the image


def test_flat_normal_map_is_shaded_by_its_normals(outdir):
    """A normals.npy alone is a flat plane; relighting it must still show the hemisphere."""
    scene = load_scene(outdir / "normals.npy")
    assert np.ptp(scene.mesh.vertices[:, 2]) == 0
    assert "height" not in scene.colorings and "albedo" in scene.colorings
    image = render_screenshot(scene, size=SIZE, light_direction=(1, 0, 0.3))
    left, right, _, _ = lit_halves(image, background_rgb())
    assert right > left + 20
    flat = render_screenshot(scene, size=SIZE, light_direction=(1, 0, 0.3), shading="mesh")
    left, right, _, _ = lit_halves(flat, background_rgb())
    assert abs(right - left) < 0.3 * abs(lit_halves(image, background_rgb())[1] - lit_halves(image, background_rgb())[0])


def test_keys_switch_colouring_light_and_save_screenshots(outdir, tmp_path):
    import cv2

    view = MeshViewer(load_scene(outdir), off_screen=True, size=SIZE, screenshot_dir=tmp_path)
    try:
        assert view.coloring == "albedo" and view.shading == "normals"
        albedo_image = view.image()
        assert view.press("2") and view.coloring == "height"
        height_image = view.image()
        assert np.abs(albedo_image.astype(int) - height_image.astype(int)).mean() > 3
        assert view.press("3") and view.coloring == "roughness"
        assert view.scene.title("roughness") == "roughness (sigma, rad)"
        assert not view.press("6") and view.coloring == "roughness"   # no error map: ignored
        assert not view.press("F12")
        before = view.light_direction.copy()
        assert view.press("l")
        azimuth, elevation = angles_from_light(view.light_direction)
        assert elevation == pytest.approx(90 - viewer.LIGHT_STEP_DEG, abs=1e-6)
        assert not np.allclose(before, view.light_direction)
        assert view.press("k")
        assert angles_from_light(view.light_direction)[1] == pytest.approx(90 - 2 * viewer.LIGHT_STEP_DEG, abs=1e-6)
        assert view.press("o")
        np.testing.assert_allclose(view.light_direction, [0, 0, 1])
        assert view.press("n") and view.shading == "mesh"
        (tmp_path / "photostereo_view_001.png").symlink_to("elsewhere.png")  # broken: exists() is False
        assert view.press("s") and view.press("s")
        saved = sorted(p.name for p in tmp_path.iterdir())
        assert saved == ["photostereo_view_001.png", "photostereo_view_002.png", "photostereo_view_003.png"]
        assert os.readlink(tmp_path / "photostereo_view_001.png") == "elsewhere.png"  # not replaced
        assert cv2.imread(str(tmp_path / "photostereo_view_003.png")).shape[2] == 3
        written = view.screenshot

        def full_disk(path):
            raise PhotostereoError(f"{path}: cannot write screenshot (No space left on device)")

        view.screenshot = full_disk
        with pytest.raises(PhotostereoError, match="photostereo_view_004.png: cannot write"):
            view.save_numbered_screenshot()
        assert not os.path.lexists(tmp_path / "photostereo_view_004.png")  # its empty claim is gone too
        view.screenshot = written
        view.plotter.camera.zoom(3.0)
        zoomed = view.image()
        assert view.press("r")
        np.testing.assert_array_equal(view.image().shape, zoomed.shape)
        assert np.abs(view.image().astype(int) - zoomed.astype(int)).mean() > 3
    finally:
        view.close()


def test_light_angles_round_trip():
    for azimuth, elevation in [(0, 90), (30, 45), (-120, 10), (180, 0)]:
        direction = light_from_angles(azimuth, elevation)
        assert np.linalg.norm(direction) == pytest.approx(1.0)
        back = angles_from_light(direction)
        assert back[1] == pytest.approx(elevation)
        if elevation < 90:
            assert np.cos(np.radians(back[0] - azimuth)) == pytest.approx(1.0)


def test_mesh_file_scene_has_its_vertex_colours(tmp_path):
    height, _, inside = sphere_maps()
    colors = np.zeros((H, W, 3))
    colors[..., 0] = 1.0
    path = export_mesh(height_to_mesh(height, inside, vertex_colors=colors), tmp_path / "m.glb")
    scene = load_scene(path)
    assert scene.colorings == ["albedo", "height"]
    np.testing.assert_allclose(scene.maps["albedo"][:, 0], 1.0)
    image = render_screenshot(scene, size=SIZE)
    fg = np.any(np.abs(image.astype(int) - background_rgb()) > 3, axis=2)
    assert image[fg][:, 0].mean() > 3 * image[fg][:, 1].mean()   # red surface


def test_outdir_with_only_a_mesh(tmp_path):
    height, _, inside = sphere_maps()
    export_mesh(height_to_mesh(height, inside), tmp_path / "mesh.ply")
    scene = load_scene(tmp_path)
    assert scene.colorings == ["height"] and scene.normals is None


def test_bad_input_is_named(outdir, tmp_path):
    with pytest.raises(PhotostereoError, match="no error map.*ground truth"):
        render_screenshot(outdir, size=SIZE, color="error")
    with pytest.raises(PhotostereoError, match="nowhere"):
        load_scene(tmp_path / "nowhere")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(PhotostereoError, match="notes.txt"):
        load_scene(tmp_path / "notes.txt")
    with pytest.raises(PhotostereoError, match="holds none of"):
        load_scene(tmp_path)
    np.save(tmp_path / "normals.npy", np.zeros((4, 5)))
    with pytest.raises(PhotostereoError, match=r"normals.npy.*\(H, W, 3\)"):
        load_scene(tmp_path / "normals.npy")
    with pytest.raises(PhotostereoError, match="size"):
        render_screenshot(outdir, size=(4, 4))
    with pytest.raises(PhotostereoError, match="light_direction"):
        render_screenshot(outdir, size=SIZE, light_direction=(0, 0, 0))
    with pytest.raises(PhotostereoError, match=r"shot.jpg.*PNG"):
        render_screenshot(outdir, tmp_path / "shot.jpg", size=SIZE)
    bad = tmp_path / "bad"
    bad.mkdir()
    np.save(bad / "height.npy", np.zeros((6, 6), np.float32))
    np.save(bad / "residual.npy", np.zeros((5, 6), np.float32))
    with pytest.raises(PhotostereoError, match="residual"):
        load_scene(bad)


def test_an_npz_archive_named_npy_is_named_not_a_traceback(tmp_path):
    """np.load gave the viewer an NpzFile, which failed on .ndim (AttributeError)."""
    np.savez(tmp_path / "archive.npz", normals=np.zeros((4, 5, 3)))
    (tmp_path / "archive.npz").rename(tmp_path / "normals.npy")
    with pytest.raises(PhotostereoError, match=r"normals.npy: an \.npz archive \(normals\), not a \.npy file"):
        load_scene(tmp_path / "normals.npy")
    with pytest.raises(PhotostereoError, match=r"normals.npy: an \.npz archive"):
        load_scene(tmp_path)


def test_missing_opengl_names_the_system_package(monkeypatch):
    monkeypatch.setattr(viewer, "_GL_CHECKED", {})
    monkeypatch.setattr(viewer, "_loadable", lambda *names: False)
    with pytest.raises(PhotostereoError, match="apt-get install -y libegl1 libgl1-mesa-dri"):
        viewer.check_opengl()


def test_interactive_window_needs_a_display(monkeypatch):
    monkeypatch.setattr(viewer, "_GL_CHECKED", {})
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(PhotostereoError, match="--screenshot"):
        viewer.check_opengl(interactive=True)


def cli(argv):
    from photostereo.cli import view

    parser = argparse.ArgumentParser(prog="photostereo")
    view.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_screenshot(outdir, tmp_path):
    import cv2

    path = tmp_path / "cli.png"
    assert cli(["view", str(outdir), "--color", "roughness", "--light", "0", "1", "1",
                "--screenshot", str(path), "--size", "96", "64"]) == 0
    image = cv2.imread(str(path))
    assert image.shape == (64, 96, 3)
    with pytest.raises(SystemExit):
        cli(["view", str(outdir), "--color", "shininess"])


def test_a_screenshot_does_not_overwrite_a_file_without_force(outdir, tmp_path):
    import shutil

    import cv2

    outputs = tmp_path / "out"
    shutil.copytree(outdir, outputs)
    normals_png = outputs / "normals.png"  # what reconstruct writes beside the arrays
    normals_png.write_bytes(b"a reconstruction's normal map")
    before = normals_png.read_bytes()
    with pytest.raises(PhotostereoError, match="normals.png: the file exists; give --force"):
        cli(["view", str(outputs), "--screenshot", str(normals_png), "--size", "96", "64"])
    assert normals_png.read_bytes() == before
    assert cli(["view", str(outputs), "--screenshot", str(normals_png), "--size", "96", "64", "--force"]) == 0
    assert cv2.imread(str(normals_png)).shape == (64, 96, 3)


def test_a_screenshot_never_replaces_what_appears_while_it_renders(outdir, tmp_path, monkeypatch):
    """The command checked that the file was absent, then rendered for seconds and renamed over
    the name: a file made meanwhile, or a broken link there all along (``exists()`` is False for
    one), was replaced without --force."""
    from photostereo import viewer

    target = tmp_path / "shot.png"
    rendered = viewer.MeshViewer.image

    def render_then_someone_writes(self):
        frame = rendered(self)
        target.write_bytes(b"written meanwhile")
        return frame

    monkeypatch.setattr(viewer.MeshViewer, "image", render_then_someone_writes)
    with pytest.raises(PhotostereoError, match="shot.png: the file exists; give --force"):
        cli(["view", str(outdir), "--screenshot", str(target), "--size", "96", "64"])
    assert target.read_bytes() == b"written meanwhile"
    monkeypatch.setattr(viewer.MeshViewer, "image", rendered)
    link = tmp_path / "link.png"
    link.symlink_to(tmp_path / "nowhere.png")
    with pytest.raises(PhotostereoError, match="link.png: the file exists; give --force"):
        cli(["view", str(outdir), "--screenshot", str(link), "--size", "96", "64"])
    assert link.is_symlink() and not (tmp_path / "nowhere.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.png", "shot.png"]  # no temporary left


def test_force_without_a_screenshot_is_refused(outdir, monkeypatch, capsys):
    """``--force`` only lets ``--screenshot`` overwrite a file; without it, it was ignored without a word."""
    from photostereo.cli.main import main

    monkeypatch.delenv("DISPLAY", raising=False)  # were it not refused, no window would open
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(outdir), "--force"]) == 2
    assert capsys.readouterr().err == ("photostereo: error: --force: overwrites an existing --screenshot file; "
                                       "without --screenshot there is none to overwrite (the window's s key "
                                       "writes a fresh name)\n")


def needle_mesh():
    """A flat square with one needle 30 px high in its middle: hidden from the top, plain from the side."""
    height = np.zeros((H, W), dtype=np.float32)
    height[H // 2, W // 2] = 30.0
    return height_to_mesh(height, np.ones((H, W), dtype=bool))


def test_oblique_view_shows_the_needle_a_top_view_hides():
    mesh = needle_mesh()
    flat = height_to_mesh(np.zeros((H, W), dtype=np.float32), np.ones((H, W), dtype=bool))

    def changed(view):
        with_needle = render_screenshot(mesh, size=SIZE, color="height", view=view).astype(int)
        without = render_screenshot(flat, size=SIZE, color="height", view=view).astype(int)
        return int((np.abs(with_needle - without).max(axis=2) > 30).sum())

    top, oblique = changed((0.0, 90.0)), changed("oblique")
    assert oblique > 5 * max(top, 1)
    assert changed((-90.0, 20.0)) > 5 * max(top, 1)


def test_view_angles_are_checked(outdir, tmp_path):
    with pytest.raises(PhotostereoError, match="elevation"):
        render_screenshot(outdir, size=SIZE, view=(0.0, 120.0))
    with pytest.raises(PhotostereoError, match="view"):
        render_screenshot(outdir, size=SIZE, view="sideways")
    with pytest.raises(PhotostereoError, match="--elevation 95: must be in 0..90"):
        cli(["view", str(outdir), "--screenshot", str(tmp_path / "a.png"), "--elevation", "95"])
    with pytest.raises(PhotostereoError, match="--view oblique"):
        cli(["view", str(outdir), "--screenshot", str(tmp_path / "a.png"), "--view", "oblique", "--azimuth", "10"])
    assert not (tmp_path / "a.png").exists()


def test_cli_oblique_screenshot_differs_from_the_top_view(outdir, tmp_path):
    import cv2

    top, side = tmp_path / "top.png", tmp_path / "side.png"
    assert cli(["view", str(outdir), "--screenshot", str(top), "--size", "96", "64"]) == 0
    assert cli(["view", str(outdir), "--screenshot", str(side), "--size", "96", "64",
                "--azimuth", "-90", "--elevation", "20"]) == 0
    difference = np.abs(cv2.imread(str(top)).astype(int) - cv2.imread(str(side)).astype(int)).max(axis=2)
    assert (difference > 30).mean() > 0.1


@pytest.mark.parametrize("command", ["integrate", "reconstruct"])
def test_a_pinhole_outdir_is_shown_with_its_back_projected_points(tmp_path, command):
    """An OUTDIR integrated under a pinhole camera (--K) holds the camera-frame z as height.npy
    and the back-projected points in the mesh; the viewer drew height.npy on the pixel grid,
    x = col and y = H - 1 - row, so that with --mean-depth 0.5 the 112-pixel sphere of the
    bundled example was a disc 0.03 deep, under the colour bar "height (px)". Now the mesh's points."""
    from pathlib import Path

    from photostereo.cli.main import main
    from photostereo.mesh import load_mesh

    example = Path(__file__).resolve().parents[1] / "examples" / "rough_bumpy_sphere"
    np.savetxt(tmp_path / "K.txt", [[500.0, 0, 56], [0, 500.0, 56], [0, 0, 1]])
    out = tmp_path / "out"
    camera = ["--K", str(tmp_path / "K.txt"), "--mean-depth", "0.5", "-o", str(out), "--quiet"]
    if command == "integrate":
        assert main(["reconstruct", str(example), "--model", "lambertian", "-o", str(tmp_path / "rec"), "--quiet"]) == 0
        assert main(["integrate", str(tmp_path / "rec" / "normals.npy"), *camera]) == 0
    else:
        assert main(["reconstruct", str(example), "--model", "lambertian", *camera]) == 0
    scene = load_scene(out)
    written = load_mesh(out / "mesh.ply")
    np.testing.assert_allclose(scene.mesh.vertices, written.vertices, rtol=1e-6)
    assert np.ptp(scene.mesh.vertices[:, 0]) < 0.2 and scene.title("height") == "camera z (mean depth 0.5)"
    (out / "mesh.ply").rename(out / "elsewhere.ply")
    with pytest.raises(PhotostereoError, match="pinhole camera .* no mesh.ply"):
        load_scene(out)
