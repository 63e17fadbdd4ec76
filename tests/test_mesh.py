"""Height map to mesh: triangulation, winding, colours, and round trips through every format."""

import numpy as np
import pytest

from photostereo.errors import PhotostereoError
from photostereo.mesh import MESH_FORMATS, export_mesh, grid_triangles, height_to_mesh, load_mesh


def bumpy_height(h=7, w=9):
    """(H, W) float32: a smooth non-planar surface, and its analytic gradient in the camera frame."""
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    y = (h - 1) - rows
    z = 0.3 * cols + 0.1 * y + 0.05 * (cols - 4) ** 2
    return z.astype(np.float32)


def corner_map(mesh):
    """Sorted tuples of each face's corner coordinates (rounded), order-free within the mesh."""
    tris = np.round(mesh.vertices[mesh.faces], 5)
    # Rotate each face so its smallest corner comes first: same winding, canonical start.
    keys = []
    for tri in tris:
        start = min(range(3), key=lambda i: tuple(tri[i]))
        keys.append(tuple(map(tuple, np.roll(tri, -start, axis=0))))
    return sorted(keys)


def test_full_grid_cardinality_and_coordinates():
    height = bumpy_height()
    mesh = height_to_mesh(height)
    assert len(mesh.vertices) == 7 * 9
    assert len(mesh.faces) == 2 * 6 * 8
    # Vertex of pixel (row 0, col 2) is at x = 2, y = H - 1 = 6, z = height[0, 2].
    pix = mesh.metadata["vertex_pixels"]
    i = int(np.flatnonzero((pix[:, 0] == 0) & (pix[:, 1] == 2))[0])
    np.testing.assert_allclose(mesh.vertices[i], [2.0, 6.0, height[0, 2]], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(mesh.vertices[:, 0], pix[:, 1])
    np.testing.assert_array_equal(mesh.vertices[:, 1], 6 - pix[:, 0])


def test_flat_map_faces_the_camera():
    mesh = height_to_mesh(np.zeros((4, 5)))
    np.testing.assert_allclose(mesh.face_normals, np.tile([0.0, 0.0, 1.0], (len(mesh.faces), 1)), atol=1e-12)


def test_winding_follows_the_surface_gradient():
    """Face normals of a tilted plane z = a x + b y equal (-a, -b, 1)/|.| (y up)."""
    a, b = 0.4, -0.25
    rows, cols = np.mgrid[0:5, 0:6].astype(np.float64)
    z = a * cols + b * ((5 - 1) - rows)
    mesh = height_to_mesh(z)
    expected = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    np.testing.assert_allclose(mesh.face_normals, np.tile(expected, (len(mesh.faces), 1)), atol=1e-12)
    assert mesh.is_winding_consistent


def test_mask_and_nan_leave_pixels_out():
    height = bumpy_height(5, 5)
    mask = np.ones((5, 5), bool)
    mask[2, 2] = False            # removes the four quads around the centre
    height[0, 0] = np.nan         # removes the top-left quad
    mask[4, 4] = False            # removes the bottom-right quad
    mesh = height_to_mesh(height, mask)
    assert len(mesh.faces) == 2 * (16 - 4 - 1 - 1)
    pix = {tuple(p) for p in mesh.metadata["vertex_pixels"]}
    assert (2, 2) not in pix and (0, 0) not in pix and (4, 4) not in pix
    assert np.all(np.isfinite(mesh.vertices))
    # Every vertex is used by some face (isolated pixels are dropped, not left dangling).
    assert np.array_equal(np.unique(mesh.faces), np.arange(len(mesh.vertices)))


def test_isolated_pixels_make_no_vertices():
    mask = np.zeros((6, 6), bool)
    mask[0, 0] = True
    mask[3:5, 3:5] = True
    vertex_pixels, faces = grid_triangles(mask)
    assert len(faces) == 2
    assert sorted(map(tuple, vertex_pixels)) == [(3, 3), (3, 4), (4, 3), (4, 4)]


def test_points_replace_the_pixel_grid():
    rng = np.random.default_rng(1)
    h, w = 4, 5
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    points = np.stack([cols * 0.01, ((h - 1) - rows) * 0.01, 1.0 + 0.001 * rng.random((h, w))], axis=2)
    points[1, 1] = np.nan
    mesh = height_to_mesh(np.zeros((h, w)), points=points)
    pix = mesh.metadata["vertex_pixels"]
    np.testing.assert_allclose(mesh.vertices, points[pix[:, 0], pix[:, 1]])
    assert len(mesh.faces) == 2 * (12 - 4)
    assert np.all(mesh.face_normals[:, 2] > 0.9)


def test_vertex_colors_are_clipped_8bit_rgba():
    colors = np.zeros((3, 3, 3))
    colors[0, 0] = [1.0, 0.5, 0.0]
    colors[1, 1] = [2.0, -1.0, np.nan]
    mesh = height_to_mesh(np.zeros((3, 3)), vertex_colors=colors)
    vc = mesh.visual.vertex_colors
    assert vc.dtype == np.uint8 and vc.shape == (9, 4)
    np.testing.assert_array_equal(vc[0], [255, 128, 0, 255])
    np.testing.assert_array_equal(vc[4], [255, 0, 0, 255])
    grey = height_to_mesh(np.zeros((3, 3)), vertex_colors=np.full((3, 3), 0.2))
    np.testing.assert_array_equal(grey.visual.vertex_colors[0], [51, 51, 51, 255])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"height": np.zeros((3, 3, 1))}, "height"),
        ({"height": np.zeros((3, 3)), "mask": np.ones((3, 4), bool)}, "mask"),
        ({"height": np.zeros((3, 3)), "mask": np.ones((3, 3))}, "mask"),
        ({"height": np.zeros((3, 3)), "vertex_colors": np.zeros((3, 3, 2))}, "vertex_colors"),
        ({"height": np.zeros((3, 3)), "vertex_colors": np.zeros((2, 3, 3))}, "vertex_colors"),
        ({"height": np.zeros((3, 3)), "points": np.zeros((3, 3, 2))}, "points"),
        ({"height": np.full((3, 3), np.nan)}, r"no 2x2 block of valid pixels to triangulate \(0 valid"),
        ({"height": np.zeros((3, 3)), "mask": np.eye(3, dtype=bool)}, r"no 2x2 block .*\(3 valid pixels"),
    ],
)
def test_bad_input_is_named(kwargs, match):
    with pytest.raises(PhotostereoError, match=match):
        height_to_mesh(**kwargs)


@pytest.mark.parametrize("suffix", sorted(MESH_FORMATS))
def test_round_trip_every_format(tmp_path, suffix):
    height = bumpy_height()
    mask = np.ones(height.shape, bool)
    mask[3, 4] = False
    colors = np.random.default_rng(2).random(height.shape + (3,))
    mesh = height_to_mesh(height, mask, vertex_colors=colors)
    path = export_mesh(mesh, tmp_path / f"surface{suffix}")
    assert path.is_file() and path.stat().st_size > 0
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left behind
    loaded = load_mesh(path)
    assert len(loaded.vertices) == len(mesh.vertices)
    assert len(loaded.faces) == len(mesh.faces)
    # Same triangles with the same winding (STL may renumber vertices, so compare corners).
    assert corner_map(loaded) == corner_map(mesh)
    np.testing.assert_allclose(loaded.face_normals[:, 2] > 0, True)
    if suffix != ".stl":
        np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-5)
        np.testing.assert_array_equal(loaded.faces, mesh.faces)
        np.testing.assert_array_equal(loaded.visual.vertex_colors, mesh.visual.vertex_colors)


def test_ply_is_binary(tmp_path):
    path = export_mesh(height_to_mesh(np.zeros((3, 3))), tmp_path / "m.ply")
    header = path.read_bytes()[:200]
    assert b"format binary_little_endian" in header


def test_export_rejects_unknown_suffix_and_unwritable_path(tmp_path):
    mesh = height_to_mesh(np.zeros((3, 3)))
    with pytest.raises(PhotostereoError, match=r"m\.xyz.*unknown mesh format"):
        export_mesh(mesh, tmp_path / "m.xyz")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(PhotostereoError, match="cannot write mesh"):
        export_mesh(mesh, blocker / "m.ply")


def test_load_mesh_errors_name_the_file(tmp_path):
    with pytest.raises(PhotostereoError, match="missing.ply"):
        load_mesh(tmp_path / "missing.ply")
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"not a glb file at all")
    with pytest.raises(PhotostereoError, match="bad.glb"):
        load_mesh(bad)
